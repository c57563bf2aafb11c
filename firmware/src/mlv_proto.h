/*
 * maglev rig protocol, version 2: COBS framing, CRC-16/CCITT-FALSE, the messages.
 *
 * Written from docs/serial-protocol.md (sections 1-3 and 5), independently of the
 * host's Python implementation (hal/protocol.py), so that the cross-implementation
 * tests catch a misreading of the document on either side.
 *
 * Portable C99, no allocation, no floating point, no I/O. Every multi-byte field is
 * little-endian on the wire whatever the CPU's byte order (explicit shifts).
 */
#ifndef MLV_PROTO_H
#define MLV_PROTO_H

#include <stddef.h>
#include <stdint.h>

/* Version 2: COMMAND names the SAMPLE it was computed from, STATUS reports the pairing. */
#define MLV_PROTOCOL_VERSION 2u

#define MLV_TYPE_SAMPLE 0x01u  /* rig -> host */
#define MLV_TYPE_COMMAND 0x02u /* host -> rig */
#define MLV_TYPE_STATUS 0x03u  /* rig -> host */
#define MLV_TYPE_CONFIG 0x04u  /* host -> rig */

/* Rig state flags (SAMPLE and STATUS). */
#define MLV_FLAG_ARMED 0x01u
#define MLV_FLAG_WATCHDOG 0x02u
#define MLV_FLAG_SENSOR_FAULT 0x04u
#define MLV_RIG_FLAGS_MASK 0x07u

/* COMMAND flags. */
#define MLV_CMD_ARM 0x01u
#define MLV_CMD_CLEAR_WATCHDOG 0x02u
#define MLV_CMD_FLAGS_MASK 0x03u

/* Voltage fields: signed 16 bit, 0.5 mV per LSB, valid within +-10 V. */
#define MLV_VOLT_MAX_RAW 20000

/* CONFIG watchdog_ms bounds (outside: bad_field). */
#define MLV_WATCHDOG_MS_MIN 1u
#define MLV_WATCHDOG_MS_MAX 60000u

/* Payload lengths (version | type | body | crc). */
#define MLV_LEN_SAMPLE 17u
#define MLV_LEN_COMMAND 15u
#define MLV_LEN_STATUS 41u
#define MLV_LEN_CONFIG 11u
#define MLV_MAX_PAYLOAD 41u
/* Longest run of bytes between delimiters the receiver buffers (section 3). */
#define MLV_MAX_FRAME 64u
/* Room for the longest encoded frame: COBS adds one byte, plus the 0x00 delimiter. */
#define MLV_FRAME_BUF (MLV_MAX_PAYLOAD + 2u)

typedef struct {
    uint32_t seq;
    uint32_t t_us;
    int16_t y;         /* 0.5 mV LSB */
    int16_t u_applied; /* 0.5 mV LSB */
    uint8_t flags;
} mlv_sample_t;

typedef struct {
    uint32_t seq;
    uint32_t sample_seq; /* the SAMPLE this command was computed from (0: none) */
    int16_t u;           /* 0.5 mV LSB */
    uint8_t flags;
} mlv_command_t;

typedef struct {
    uint32_t seq;
    uint32_t uptime_ms;
    uint8_t fw_major;
    uint8_t fw_minor;
    uint8_t flags;
    uint16_t watchdog_ms;
    uint16_t watchdog_trips;
    uint32_t commands_ok;
    uint32_t frames_bad;
    uint32_t last_cmd_seq;
    uint16_t s2c_us;        /* last paired COMMAND: its SAMPLE sent -> received, us */
    uint16_t sample_age_us; /* last paired COMMAND: its SAMPLE sampled -> received, us */
    uint16_t answers_duplicate;
    uint16_t answers_stale;
    uint16_t answers_reordered;
} mlv_status_t;

typedef struct {
    uint32_t seq;
    uint16_t watchdog_ms;
    uint8_t flags; /* reserved, 0 */
} mlv_config_msg_t;

typedef struct {
    uint8_t type; /* MLV_TYPE_* */
    union {
        mlv_sample_t sample;
        mlv_command_t command;
        mlv_status_t status;
        mlv_config_msg_t config;
    } m;
} mlv_msg_t;

/* Rejection reasons, counted by the first failing check in this order (section 3). */
typedef enum {
    MLV_REJ_BAD_COBS = 0,
    MLV_REJ_BAD_LENGTH,
    MLV_REJ_BAD_CRC,
    MLV_REJ_BAD_VERSION,
    MLV_REJ_UNKNOWN_TYPE,
    MLV_REJ_BAD_FIELD,
    MLV_REJ_COUNT
} mlv_reject_t;

typedef struct {
    uint8_t frame[MLV_MAX_FRAME];
    size_t n;
    int overflow;
    uint32_t frames_ok;
    uint32_t rejected[MLV_REJ_COUNT];
} mlv_decoder_t;

/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0): "123456789" -> 0x29B1. */
uint16_t mlv_crc16(const uint8_t *data, size_t n);

/* COBS-encode n bytes into dst (no delimiter); returns the encoded length (n + 1 for n < 254). */
size_t mlv_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst);
/* COBS-decode n bytes (no delimiter) into dst; returns the length, or -1 if not valid COBS
 * or longer than cap. */
int mlv_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap);

/* Each encoder writes a complete frame, COBS and the 0x00 delimiter, into out
 * (MLV_FRAME_BUF bytes) and returns its length. Voltages are clipped to +-10 V. */
size_t mlv_encode_sample(const mlv_sample_t *s, uint8_t *out);
size_t mlv_encode_status(const mlv_status_t *s, uint8_t *out);
size_t mlv_encode_command(const mlv_command_t *c, uint8_t *out);
size_t mlv_encode_config(const mlv_config_msg_t *c, uint8_t *out);

void mlv_decoder_init(mlv_decoder_t *d);
/* Take one received byte. Returns 1 when it completed a valid message (written to *out),
 * else 0; a rejected frame is counted in d->rejected and never reaches *out. */
int mlv_decoder_push(mlv_decoder_t *d, uint8_t byte, mlv_msg_t *out);
/* Total rejected frames. */
uint32_t mlv_decoder_frames_bad(const mlv_decoder_t *d);

#endif
