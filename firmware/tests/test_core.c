/*
 * Unit tests of the firmware core with a tiny runner: each TEST is a function, CHECK
 * records a failure with its line and goes on; exit status 0 only if every check held.
 * Run by `make -C firmware test` and from pytest (tests/test_firmware.py). The expected
 * frames are the examples printed in docs/serial-protocol.md.
 */
#include <stdio.h>
#include <string.h>

#include "mlv_proto.h"
#include "mlv_rig.h"

static int g_failed, g_checks;
#define CHECK(cond) do { g_checks++; if (!(cond)) { g_failed++; \
    printf("  FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond); } } while (0)
#define RUN(fn) do { int before = g_failed; fn(); \
    printf("%s %s\n", g_failed == before ? "ok  " : "FAIL", #fn); } while (0)

/* ------------------------------------------------------------------ a mock board */
typedef struct {
    uint32_t t_us;
    int32_t adc;
    int32_t dac;
    int dac_writes;
    uint8_t tx[4096];
    size_t tx_n;
    int trips;
    int tripped_armed;
} mock_t;

static int32_t m_adc(void *c) { return ((mock_t *)c)->adc; }
static void m_dac(void *c, int32_t u) { ((mock_t *)c)->dac = u; ((mock_t *)c)->dac_writes++; }
static uint32_t m_now(void *c) { return ((mock_t *)c)->t_us; }
static void m_trip(void *c, uint32_t us, int was_armed)
{
    (void)us;
    ((mock_t *)c)->trips++;
    ((mock_t *)c)->tripped_armed = was_armed;
}
static void m_tx(void *c, const uint8_t *b, size_t n)
{
    mock_t *m = c;
    if (m->tx_n + n <= sizeof m->tx) {
        memcpy(m->tx + m->tx_n, b, n);
        m->tx_n += n;
    }
}

static void setup(mlv_rig_t *r, mock_t *m)
{
    mlv_board_t b = {m_adc, m_dac, m_tx, m_now, m_trip, NULL};
    mlv_settings_t s;
    memset(m, 0, sizeof *m);
    b.ctx = m;
    mlv_settings_default(&s);
    CHECK(mlv_rig_init(r, &b, &s) == 0);
}

static void tick_ms(mlv_rig_t *r, mock_t *m, int n)
{
    int i;
    for (i = 0; i < n; i++) {
        m->t_us += 1000u;
        mlv_rig_tick(r);
    }
}

/* A COMMAND naming sample_seq. */
static void answer(mlv_rig_t *r, uint32_t seq, uint32_t sample_seq, int16_t u, uint8_t flags)
{
    uint8_t f[MLV_FRAME_BUF];
    mlv_command_t c;
    c.seq = seq;
    c.sample_seq = sample_seq;
    c.u = u;
    c.flags = flags;
    mlv_rig_rx(r, f, mlv_encode_command(&c, f));
}

/* A COMMAND answering the newest sample, as a host in step with the rig. */
static void send_cmd(mlv_rig_t *r, uint32_t seq, int16_t u, uint8_t flags)
{
    answer(r, seq, r->sample_seq, u, flags);
}

/* Decode everything the rig sent; return the number of messages of `type`, last in *out. */
static int sent(const mock_t *m, uint8_t type, mlv_msg_t *out)
{
    mlv_decoder_t d;
    mlv_msg_t msg;
    size_t i;
    int count = 0;
    mlv_decoder_init(&d);
    for (i = 0; i < m->tx_n; i++) {
        if (mlv_decoder_push(&d, m->tx[i], &msg) && msg.type == type) {
            count++;
            *out = msg;
        }
    }
    return count;
}

/* ------------------------------------------------------------------ protocol */
static void test_crc16_check_value(void)
{
    CHECK(mlv_crc16((const uint8_t *)"123456789", 9) == 0x29B1u);
}

static void test_document_examples(void)
{
    static const uint8_t sample[] = {0x04, 0x02, 0x01, 0x2a, 0x01, 0x01, 0x04, 0x40, 0xe2, 0x01,
                                     0x08, 0x0c, 0xfe, 0x88, 0x13, 0x01, 0x6e, 0xae, 0x00};
    static const uint8_t command[] = {0x04, 0x02, 0x02, 0x01, 0x01, 0x01, 0x02, 0x2a, 0x01,
                                      0x01, 0x06, 0xd0, 0x07, 0x03, 0xb1, 0x2d, 0x00};
    static const uint8_t config[] = {0x04, 0x02, 0x04, 0x01, 0x01, 0x01, 0x02, 0x32, 0x01,
                                     0x03, 0xdc, 0xc2, 0x00};
    static const uint8_t status[] = {0x04, 0x02, 0x03, 0x07, 0x01, 0x01, 0x04, 0x40, 0xe2, 0x01,
                                     0x02, 0x02, 0x03, 0x01, 0x32, 0x01, 0x01, 0x03, 0xb0, 0x04,
                                     0x01, 0x02, 0x03, 0x01, 0x01, 0x03, 0xaf, 0x04, 0x01, 0x02,
                                     0xb4, 0x02, 0xe6, 0x02, 0x02, 0x02, 0x01, 0x01, 0x01, 0x03,
                                     0x2b, 0x7a, 0x00};
    uint8_t f[MLV_FRAME_BUF];
    mlv_sample_t s = {42, 123456, -500, 5000, MLV_FLAG_ARMED};
    mlv_command_t c = {1, 42, 2000, MLV_CMD_ARM | MLV_CMD_CLEAR_WATCHDOG};
    mlv_config_msg_t g = {1, 50, 0};
    mlv_status_t st = {7, 123456, 2, 0, MLV_FLAG_ARMED, 50, 0, 1200, 3, 1199, 180, 230, 2, 1, 0};
    CHECK(mlv_encode_sample(&s, f) == sizeof sample && !memcmp(f, sample, sizeof sample));
    CHECK(mlv_encode_command(&c, f) == sizeof command && !memcmp(f, command, sizeof command));
    CHECK(mlv_encode_config(&g, f) == sizeof config && !memcmp(f, config, sizeof config));
    CHECK(mlv_encode_status(&st, f) == sizeof status && !memcmp(f, status, sizeof status));
}

static void test_cobs_round_trip_with_zeros_and_long_runs(void)
{
    uint8_t src[300], enc[310], dec[300];
    size_t i, n;
    for (i = 0; i < sizeof src; i++) {
        src[i] = (uint8_t)(i % 7 == 0 ? 0 : i);
    }
    n = mlv_cobs_encode(src, sizeof src, enc);
    for (i = 0; i < n; i++) {
        CHECK(enc[i] != 0);
    }
    CHECK(mlv_cobs_decode(enc, n, dec, sizeof dec) == (int)sizeof src);
    CHECK(!memcmp(src, dec, sizeof src));
    memset(src, 0x55, sizeof src); /* a 300-byte run: a 0xFF block, no implied zero */
    n = mlv_cobs_encode(src, sizeof src, enc);
    CHECK(enc[0] == 0xFF && n == sizeof src + 2);
    CHECK(mlv_cobs_decode(enc, n, dec, sizeof dec) == (int)sizeof src);
    enc[0] = 0x30; /* a block running past the end */
    CHECK(mlv_cobs_decode(enc, 5, dec, sizeof dec) == -1);
}

static int push_all(mlv_decoder_t *d, const uint8_t *f, size_t n, mlv_msg_t *m)
{
    size_t i;
    int got = 0;
    for (i = 0; i < n; i++) {
        got += mlv_decoder_push(d, f[i], m);
    }
    return got;
}

static void test_decoder_rejects_in_order(void)
{
    mlv_decoder_t d;
    mlv_msg_t m;
    uint8_t f[MLV_FRAME_BUF], p[40], junk[70];
    mlv_command_t c = {5, 0, 1000, MLV_CMD_ARM};
    size_t n;
    mlv_decoder_init(&d);
    n = mlv_encode_command(&c, f);
    CHECK(push_all(&d, f, n, &m) == 1 && m.type == MLV_TYPE_COMMAND && m.m.command.u == 1000);
    f[n - 2] ^= 0x10; /* one corrupted byte (of the CRC) */
    CHECK(push_all(&d, f, n, &m) == 0 && d.rejected[MLV_REJ_BAD_CRC] == 1);
    {   /* bad version (a version 1 COMMAND), unknown type: valid CRC, wrong content */
        static const uint8_t hdr[][2] = {{1, 0x02}, {2, 0x7F}};
        int k;
        for (k = 0; k < 2; k++) {
            uint16_t crc;
            memset(p, 0, sizeof p);
            p[0] = hdr[k][0];
            p[1] = hdr[k][1];
            crc = mlv_crc16(p, 9);
            p[9] = (uint8_t)(crc & 0xFF);
            p[10] = (uint8_t)(crc >> 8);
            n = mlv_cobs_encode(p, 11, f);
            f[n++] = 0;
            CHECK(push_all(&d, f, n, &m) == 0);
        }
        CHECK(d.rejected[MLV_REJ_BAD_VERSION] == 1 && d.rejected[MLV_REJ_UNKNOWN_TYPE] == 1);
    }
    c.u = 20001; /* outside +-10 V: the encoder clips, so build it by hand */
    n = mlv_encode_command(&c, f);
    CHECK(push_all(&d, f, n, &m) == 1 && m.m.command.u == 20000);
    c.u = 0;
    c.flags = 0x80; /* a reserved flag */
    n = mlv_encode_command(&c, f);
    CHECK(push_all(&d, f, n, &m) == 0 && d.rejected[MLV_REJ_BAD_FIELD] == 1);
    memset(junk, 0x11, sizeof junk); /* 70 bytes without a delimiter, then one */
    junk[69] = 0;
    CHECK(push_all(&d, junk, sizeof junk, &m) == 0 && d.rejected[MLV_REJ_BAD_LENGTH] == 1);
    f[0] = 0x02; f[1] = 0x11; f[2] = 0; /* decodes to 1 byte: too short */
    CHECK(push_all(&d, f, 3, &m) == 0 && d.rejected[MLV_REJ_BAD_LENGTH] == 2);
    f[0] = 0x09; f[1] = 0x11; f[2] = 0; /* a block running past the end */
    CHECK(push_all(&d, f, 3, &m) == 0 && d.rejected[MLV_REJ_BAD_COBS] == 1);
    f[0] = 0; f[1] = 0; /* empty frames are not errors */
    CHECK(push_all(&d, f, 2, &m) == 0 && mlv_decoder_frames_bad(&d) == 7);
    c.flags = MLV_CMD_ARM; /* and it resynchronises at once */
    n = mlv_encode_command(&c, f);
    CHECK(push_all(&d, f, n, &m) == 1);
}

/* ------------------------------------------------------------------ rig rules */
static void test_boot_samples_every_5_ticks_and_status_every_100_ms(void)
{
    mlv_rig_t r;
    mock_t m;
    mlv_msg_t msg;
    setup(&r, &m);
    m.adc = 1234;
    CHECK(m.dac == -6000 && !r.armed);
    tick_ms(&r, &m, 100);
    CHECK(sent(&m, MLV_TYPE_SAMPLE, &msg) == 20);
    CHECK(msg.m.sample.seq == 20 && msg.m.sample.y == 1234 && msg.m.sample.flags == 0);
    CHECK(msg.m.sample.u_applied == -6000 && msg.m.sample.t_us == 100000u);
    CHECK(sent(&m, MLV_TYPE_STATUS, &msg) == 1 && msg.m.status.watchdog_ms == 100);
    m.adc = MLV_ADC_FAULT;
    tick_ms(&r, &m, 5);
    CHECK(sent(&m, MLV_TYPE_SAMPLE, &msg) == 21 && (msg.m.sample.flags & MLV_FLAG_SENSOR_FAULT));
    m.adc = 30000; /* clipped to +10 V */
    tick_ms(&r, &m, 5);
    CHECK(sent(&m, MLV_TYPE_SAMPLE, &msg) == 22 && msg.m.sample.y == 20000);
}

static void test_command_saturates_and_slews_50_v_per_s(void)
{
    mlv_rig_t r;
    mock_t m;
    int i;
    setup(&r, &m);
    send_cmd(&r, 1, 20000, MLV_CMD_ARM); /* 10 V: saturated to 5 V */
    CHECK(r.armed && r.target_lsb == 10000);
    CHECK(m.dac == -6000); /* takes effect from the next tick */
    tick_ms(&r, &m, 1);
    CHECK(m.dac == -6000 + 100); /* 0.05 V per 1 ms tick = 50 V/s */
    for (i = 0; i < 200; i++) {
        send_cmd(&r, (uint32_t)(2 + i), 20000, MLV_CMD_ARM);
        tick_ms(&r, &m, 1);
    }
    CHECK(m.dac == 10000); /* -3 -> 5 V in 160 ms, then holds */
    send_cmd(&r, 300, -20000, MLV_CMD_ARM);
    tick_ms(&r, &m, 1);
    CHECK(r.target_lsb == -6000 && m.dac == 9900);
}

static void test_disarm_drives_the_safe_value(void)
{
    mlv_rig_t r;
    mock_t m;
    int i;
    setup(&r, &m);
    for (i = 0; i < 20; i++) {
        send_cmd(&r, (uint32_t)(i + 1), 2000, MLV_CMD_ARM);
        tick_ms(&r, &m, 5);
    }
    CHECK(m.dac == 2000);
    send_cmd(&r, 100, 2000, 0);
    CHECK(!r.armed && r.target_lsb == -6000);
    tick_ms(&r, &m, 80);
    CHECK(m.dac == -6000);
}

static void test_watchdog_trips_latches_and_clears(void)
{
    mlv_rig_t r;
    mock_t m;
    mlv_msg_t msg;
    setup(&r, &m);
    tick_ms(&r, &m, 500); /* no watchdog before the first command */
    CHECK(!r.tripped && m.trips == 0);
    send_cmd(&r, 1, 2000, MLV_CMD_ARM);
    tick_ms(&r, &m, 100);
    CHECK(!r.tripped); /* exactly 100 ms: not more than watchdog_ms yet */
    tick_ms(&r, &m, 1);
    CHECK(r.tripped && !r.armed && m.trips == 1 && r.target_lsb == -6000 && m.tripped_armed);
    CHECK(sent(&m, MLV_TYPE_STATUS, &msg) >= 1 && (msg.m.status.flags & MLV_FLAG_WATCHDOG));
    CHECK(msg.m.status.watchdog_trips == 1);
    send_cmd(&r, 2, 2000, MLV_CMD_ARM); /* latched: counted, ignored */
    CHECK(r.tripped && !r.armed && r.commands_ok == 2);
    tick_ms(&r, &m, 5);
    CHECK(sent(&m, MLV_TYPE_SAMPLE, &msg) > 0 && (msg.m.sample.flags & MLV_FLAG_WATCHDOG));
    send_cmd(&r, 3, 2000, MLV_CMD_ARM | MLV_CMD_CLEAR_WATCHDOG);
    CHECK(!r.tripped && r.armed && r.target_lsb == 2000);
}

static void test_config_sets_the_watchdog_and_status_reports_it(void)
{
    mlv_rig_t r;
    mock_t m;
    mlv_msg_t msg;
    uint8_t f[MLV_FRAME_BUF];
    mlv_config_msg_t g = {1, 50, 0};
    setup(&r, &m);
    mlv_rig_rx(&r, f, mlv_encode_config(&g, f));
    CHECK(r.watchdog_ms == 50 && r.configs_ok == 1);
    send_cmd(&r, 1, 0, MLV_CMD_ARM);
    tick_ms(&r, &m, 50);
    CHECK(!r.tripped);
    tick_ms(&r, &m, 1);
    CHECK(r.tripped);
    CHECK(sent(&m, MLV_TYPE_STATUS, &msg) >= 1 && msg.m.status.watchdog_ms == 50);
    g.watchdog_ms = 0; /* out of range: rejected, the watchdog unchanged */
    mlv_rig_rx(&r, f, mlv_encode_config(&g, f));
    CHECK(r.watchdog_ms == 50 && r.dec.rejected[MLV_REJ_BAD_FIELD] == 1);
}

static void test_sample_to_command_latency_from_the_named_sample(void)
{
    mlv_rig_t r;
    mock_t m;
    mlv_msg_t msg;
    int i;
    setup(&r, &m);
    for (i = 0; i < 100; i++) {
        tick_ms(&r, &m, 5); /* a SAMPLE at the 5th tick */
        m.t_us += (uint32_t)(i < 98 ? 200 : 3000);
        send_cmd(&r, (uint32_t)(i + 1), 0, MLV_CMD_ARM);
        send_cmd(&r, (uint32_t)(i + 1), 0, MLV_CMD_ARM); /* the same sample again */
    }
    CHECK(r.latency.count == 100 && r.age.count == 100 && r.pair.paired == 100);
    CHECK(mlv_latency_quantile_us(&r.latency, 500) == 210); /* the bin's upper edge */
    CHECK(mlv_latency_quantile_us(&r.latency, 990) == 3000);
    CHECK(r.latency.max_us == 3000);
    CHECK(r.pair.duplicate == 100 && r.pair.stale == 0 && r.pair.reordered == 0);
    tick_ms(&r, &m, 10); /* samples 101 and 102; the answer to 101 comes after 102 */
    m.t_us += 500;
    answer(&r, 200, 101, 0, MLV_CMD_ARM);
    CHECK(r.pair.paired == 101 && r.pair.stale == 1 && r.pair.s2c_us == 5500);
    answer(&r, 201, 100, 0, MLV_CMD_ARM); /* before the last answer's sample */
    answer(&r, 202, 0, 0, MLV_CMD_ARM);   /* names no sample: not counted */
    answer(&r, 203, 7, 0, MLV_CMD_ARM);   /* older still */
    CHECK(r.pair.reordered == 2 && r.pair.paired == 101 && r.pair.stale == 1);
    answer(&r, 204, 90000, 0, MLV_CMD_ARM); /* a sample never sent: stale, unpaired */
    CHECK(r.pair.stale == 2 && r.pair.paired == 101 && r.commands_ok == 205);
    answer(&r, 205, 102, 0, MLV_CMD_ARM); /* the newest sample: paired, not stale */
    CHECK(r.pair.paired == 102 && r.pair.stale == 2 && r.pair.age_us == 500u);
    tick_ms(&r, &m, 100);
    CHECK(sent(&m, MLV_TYPE_STATUS, &msg) >= 1 && msg.m.status.s2c_us == 500);
    CHECK(msg.m.status.sample_age_us == 500 && msg.m.status.answers_duplicate == 100);
    CHECK(msg.m.status.answers_stale == 2 && msg.m.status.answers_reordered == 2);
}

static void test_invalid_settings_are_refused(void)
{
    mlv_rig_t r;
    mock_t m;
    mlv_board_t b = {m_adc, m_dac, m_tx, m_now, NULL, NULL};
    mlv_settings_t s;
    b.ctx = &m;
    mlv_settings_default(&s);
    s.watchdog_ms = 0;
    CHECK(mlv_rig_init(&r, &b, &s) == -1);
    mlv_settings_default(&s);
    s.safe_u_lsb = 12000;
    CHECK(mlv_rig_init(&r, &b, &s) == -1);
    mlv_settings_default(&s);
    b.tx = NULL;
    CHECK(mlv_rig_init(&r, &b, &s) == -1);
}

int main(void)
{
    RUN(test_crc16_check_value);
    RUN(test_document_examples);
    RUN(test_cobs_round_trip_with_zeros_and_long_runs);
    RUN(test_decoder_rejects_in_order);
    RUN(test_boot_samples_every_5_ticks_and_status_every_100_ms);
    RUN(test_command_saturates_and_slews_50_v_per_s);
    RUN(test_disarm_drives_the_safe_value);
    RUN(test_watchdog_trips_latches_and_clears);
    RUN(test_config_sets_the_watchdog_and_status_reports_it);
    RUN(test_sample_to_command_latency_from_the_named_sample);
    RUN(test_invalid_settings_are_refused);
    printf("%d checks, %d failed\n", g_checks, g_failed);
    return g_failed ? 1 : 0;
}
