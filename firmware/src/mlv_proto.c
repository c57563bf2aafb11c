/* maglev rig protocol, version 2 (see mlv_proto.h and docs/serial-protocol.md). */
#include "mlv_proto.h"

#include <string.h>

uint16_t mlv_crc16(const uint8_t *data, size_t n)
{
    /* Bitwise MSB-first form: 8 shifts per byte, no 512-byte table (small MCUs). */
    uint16_t crc = 0xFFFFu;
    size_t i;
    int b;
    for (i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8; b++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t mlv_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst)
{
    size_t code_at = 0, o = 1, i;
    uint8_t code = 1;
    for (i = 0; i < n; i++) {
        if (src[i] == 0) {
            dst[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            dst[o++] = src[i];
            if (++code == 0xFFu) { /* a full 254-byte block: no implied zero follows */
                dst[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    return o;
}

int mlv_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap)
{
    size_t i = 0, o = 0, k;
    while (i < n) {
        uint8_t code = src[i];
        size_t end;
        if (code == 0) {
            return -1;
        }
        end = i + code;
        if (end > n || o + (size_t)(code - 1u) > cap) {
            return -1;
        }
        for (k = i + 1; k < end; k++) {
            if (src[k] == 0) {
                return -1;
            }
            dst[o++] = src[k];
        }
        i = end;
        if (code != 0xFFu && i < n) {
            if (o >= cap) {
                return -1;
            }
            dst[o++] = 0;
        }
    }
    return (int)o;
}

static void put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static uint16_t get16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (uint16_t)(p[1] << 8));
}

static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static int16_t clip_volt(int16_t raw)
{
    if (raw > MLV_VOLT_MAX_RAW) {
        return MLV_VOLT_MAX_RAW;
    }
    if (raw < -MLV_VOLT_MAX_RAW) {
        return -MLV_VOLT_MAX_RAW;
    }
    return raw;
}

static int volt_ok(int16_t raw)
{
    return raw >= -MLV_VOLT_MAX_RAW && raw <= MLV_VOLT_MAX_RAW;
}

/* payload[0..len-3] filled by the caller; adds the CRC, COBS, delimiter. */
static size_t seal(uint8_t *payload, size_t len, uint8_t *out)
{
    size_t n;
    put16(payload + len - 2u, mlv_crc16(payload, len - 2u));
    n = mlv_cobs_encode(payload, len, out);
    out[n] = 0;
    return n + 1u;
}

size_t mlv_encode_sample(const mlv_sample_t *s, uint8_t *out)
{
    uint8_t p[MLV_LEN_SAMPLE];
    p[0] = MLV_PROTOCOL_VERSION;
    p[1] = MLV_TYPE_SAMPLE;
    put32(p + 2, s->seq);
    put32(p + 6, s->t_us);
    put16(p + 10, (uint16_t)clip_volt(s->y));
    put16(p + 12, (uint16_t)clip_volt(s->u_applied));
    p[14] = s->flags;
    return seal(p, sizeof p, out);
}

size_t mlv_encode_status(const mlv_status_t *s, uint8_t *out)
{
    uint8_t p[MLV_LEN_STATUS];
    p[0] = MLV_PROTOCOL_VERSION;
    p[1] = MLV_TYPE_STATUS;
    put32(p + 2, s->seq);
    put32(p + 6, s->uptime_ms);
    p[10] = s->fw_major;
    p[11] = s->fw_minor;
    p[12] = s->flags;
    put16(p + 13, s->watchdog_ms);
    put16(p + 15, s->watchdog_trips);
    put32(p + 17, s->commands_ok);
    put32(p + 21, s->frames_bad);
    put32(p + 25, s->last_cmd_seq);
    put16(p + 29, s->s2c_us);
    put16(p + 31, s->sample_age_us);
    put16(p + 33, s->answers_duplicate);
    put16(p + 35, s->answers_stale);
    put16(p + 37, s->answers_reordered);
    return seal(p, sizeof p, out);
}

size_t mlv_encode_command(const mlv_command_t *c, uint8_t *out)
{
    uint8_t p[MLV_LEN_COMMAND];
    p[0] = MLV_PROTOCOL_VERSION;
    p[1] = MLV_TYPE_COMMAND;
    put32(p + 2, c->seq);
    put32(p + 6, c->sample_seq);
    put16(p + 10, (uint16_t)clip_volt(c->u));
    p[12] = c->flags;
    return seal(p, sizeof p, out);
}

size_t mlv_encode_config(const mlv_config_msg_t *c, uint8_t *out)
{
    uint8_t p[MLV_LEN_CONFIG];
    p[0] = MLV_PROTOCOL_VERSION;
    p[1] = MLV_TYPE_CONFIG;
    put32(p + 2, c->seq);
    put16(p + 6, c->watchdog_ms);
    p[8] = c->flags;
    return seal(p, sizeof p, out);
}

void mlv_decoder_init(mlv_decoder_t *d)
{
    memset(d, 0, sizeof *d);
}

uint32_t mlv_decoder_frames_bad(const mlv_decoder_t *d)
{
    uint32_t total = 0;
    int i;
    for (i = 0; i < MLV_REJ_COUNT; i++) {
        total += d->rejected[i];
    }
    return total;
}

static size_t type_len(uint8_t type)
{
    switch (type) {
    case MLV_TYPE_SAMPLE: return MLV_LEN_SAMPLE;
    case MLV_TYPE_COMMAND: return MLV_LEN_COMMAND;
    case MLV_TYPE_STATUS: return MLV_LEN_STATUS;
    case MLV_TYPE_CONFIG: return MLV_LEN_CONFIG;
    default: return 0;
    }
}

/* The checks of section 3, in order; returns -1 when valid, else the reason. */
static int check(const uint8_t *p, int len, mlv_msg_t *out)
{
    size_t expected;
    if (len < 0) {
        return MLV_REJ_BAD_COBS;
    }
    if (len < 4 || len > (int)MLV_MAX_PAYLOAD) {
        return MLV_REJ_BAD_LENGTH;
    }
    if (mlv_crc16(p, (size_t)len - 2u) != get16(p + len - 2)) {
        return MLV_REJ_BAD_CRC;
    }
    if (p[0] != MLV_PROTOCOL_VERSION) {
        return MLV_REJ_BAD_VERSION;
    }
    expected = type_len(p[1]);
    if (expected == 0) {
        return MLV_REJ_UNKNOWN_TYPE;
    }
    if ((size_t)len != expected) {
        return MLV_REJ_BAD_LENGTH;
    }
    out->type = p[1];
    switch (p[1]) {
    case MLV_TYPE_SAMPLE: {
        mlv_sample_t *s = &out->m.sample;
        s->seq = get32(p + 2);
        s->t_us = get32(p + 6);
        s->y = (int16_t)get16(p + 10);
        s->u_applied = (int16_t)get16(p + 12);
        s->flags = p[14];
        return volt_ok(s->y) && volt_ok(s->u_applied) && !(s->flags & ~MLV_RIG_FLAGS_MASK)
            ? -1 : MLV_REJ_BAD_FIELD;
    }
    case MLV_TYPE_COMMAND: {
        mlv_command_t *c = &out->m.command;
        c->seq = get32(p + 2);
        c->sample_seq = get32(p + 6);
        c->u = (int16_t)get16(p + 10);
        c->flags = p[12];
        return volt_ok(c->u) && !(c->flags & ~MLV_CMD_FLAGS_MASK) ? -1 : MLV_REJ_BAD_FIELD;
    }
    case MLV_TYPE_STATUS: {
        mlv_status_t *s = &out->m.status;
        s->seq = get32(p + 2);
        s->uptime_ms = get32(p + 6);
        s->fw_major = p[10];
        s->fw_minor = p[11];
        s->flags = p[12];
        s->watchdog_ms = get16(p + 13);
        s->watchdog_trips = get16(p + 15);
        s->commands_ok = get32(p + 17);
        s->frames_bad = get32(p + 21);
        s->last_cmd_seq = get32(p + 25);
        s->s2c_us = get16(p + 29);
        s->sample_age_us = get16(p + 31);
        s->answers_duplicate = get16(p + 33);
        s->answers_stale = get16(p + 35);
        s->answers_reordered = get16(p + 37);
        return !(s->flags & ~MLV_RIG_FLAGS_MASK) ? -1 : MLV_REJ_BAD_FIELD;
    }
    default: {
        mlv_config_msg_t *c = &out->m.config;
        c->seq = get32(p + 2);
        c->watchdog_ms = get16(p + 6);
        c->flags = p[8];
        return c->watchdog_ms >= MLV_WATCHDOG_MS_MIN && c->watchdog_ms <= MLV_WATCHDOG_MS_MAX
            && c->flags == 0 ? -1 : MLV_REJ_BAD_FIELD;
    }
    }
}

int mlv_decoder_push(mlv_decoder_t *d, uint8_t byte, mlv_msg_t *out)
{
    uint8_t payload[MLV_MAX_FRAME];
    int len, reason;
    if (byte != 0) {
        if (d->n < MLV_MAX_FRAME) {
            d->frame[d->n++] = byte;
        } else {
            d->overflow = 1;
        }
        return 0;
    }
    if (d->overflow) { /* a run longer than any frame: one bad_length, resync here */
        d->overflow = 0;
        d->n = 0;
        d->rejected[MLV_REJ_BAD_LENGTH]++;
        return 0;
    }
    if (d->n == 0) { /* empty frame: a sender flushing the line, not an error */
        return 0;
    }
    len = mlv_cobs_decode(d->frame, d->n, payload, sizeof payload);
    d->n = 0;
    reason = check(payload, len, out);
    if (reason >= 0) {
        d->rejected[reason]++;
        return 0;
    }
    d->frames_ok++;
    return 1;
}
