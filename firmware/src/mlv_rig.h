/*
 * The rig's firmware core: the watchdog, when a COMMAND takes effect, saturation and
 * slew of the coil-driver input, sampling, STATUS, and the pairing of every COMMAND with
 * the SAMPLE it names (sample-to-command latency, sample age, odd answers counted).
 *
 * Portable C99 behind a small board interface (mlv_board_t): an ADC read, a DAC write,
 * a byte transport (tx here, rx fed in by mlv_rig_rx) and a microsecond clock; the board
 * calls mlv_rig_tick() every settings.tick_us from its periodic timer. No allocation,
 * no floating point, no I/O of its own.
 *
 * Rules (docs/serial-protocol.md, sections 4 and 4a):
 *  - Boot: not armed; the DAC holds settings.boot_u (a real rig: the safe value).
 *  - A valid COMMAND takes effect on receipt: it restarts the watchdog and sets the
 *    target (ARM: u saturated to [u_min, u_max]; no ARM: disarm, target = safe). The
 *    DAC output moves toward the target from the next tick at slew_lsb_per_s (50 V/s:
 *    0.05 V per 1 ms tick), so the firmware enforces the slew whatever the driver does.
 *  - Watchdog: once a first valid COMMAND arrived, no valid COMMAND for more than
 *    watchdog_ms (checked every tick) trips it: disarm, target = safe, WATCHDOG latched
 *    in every SAMPLE/STATUS, a STATUS at once; later COMMANDs are counted but ignored
 *    until one carries CLEAR_WATCHDOG.
 *  - A valid CONFIG sets watchdog_ms from then on (STATUS watchdog_ms acknowledges it).
 *  - Pairing (section 4a): a valid COMMAND names the SAMPLE it was computed from. 0: no
 *    sample, not counted; the sample the previous answer named: answers_duplicate; an
 *    older one: answers_reordered; otherwise the first answer to that sample, counted in
 *    answers_stale when a newer sample had been sent or the sample is not among the last
 *    MLV_PAIR_HISTORY (then not paired); when remembered, paired: latency (SAMPLE sent ->
 *    COMMAND received) and age (sampling instant -> COMMAND received) go into the
 *    histograms and the next STATUS. Every valid COMMAND is applied as before.
 *
 * Concurrency: mlv_rig_rx() and mlv_rig_tick() must not preempt each other (call both
 * from the main loop, or from interrupts of the same priority; see PORTING.md).
 */
#ifndef MLV_RIG_H
#define MLV_RIG_H

#include <stddef.h>
#include <stdint.h>

#include "mlv_proto.h"

#define MLV_FW_MAJOR 2u
#define MLV_FW_MINOR 0u

/* adc_read's return value for an unusable reading (sets SENSOR_FAULT). */
#define MLV_ADC_FAULT INT32_MIN

/* Samples remembered for pairing commands with them (a power of two: 80 ms at 5 ms). */
#define MLV_PAIR_HISTORY 16u

/* Sample-to-command latency histogram: 10 us bins up to 10.24 ms, plus overflow. */
#define MLV_LAT_BIN_US 10u
#define MLV_LAT_BINS 1024u

typedef struct {
    /* Sensor voltage y in 0.5 mV LSB (clipped to +-10 V by the core), or MLV_ADC_FAULT. */
    int32_t (*adc_read)(void *ctx);
    /* Coil-driver input in 0.5 mV LSB, already saturated and slewed. */
    void (*dac_write)(void *ctx, int32_t u_lsb);
    /* Send n bytes (one complete frame) on the transport; must not block for long. */
    void (*tx)(void *ctx, const uint8_t *buf, size_t n);
    /* Free-running microsecond clock (wraps at 2^32). */
    uint32_t (*now_us)(void *ctx);
    /* Optional (may be NULL): the watchdog tripped, us after the last valid command,
     * while armed (1) or disarmed (0, the coil was already at the safe value). */
    void (*on_trip)(void *ctx, uint32_t us_since_command, int was_armed);
    void *ctx;
} mlv_board_t;

typedef struct {
    uint32_t tick_us;            /* period of mlv_rig_tick (1000) */
    uint32_t ticks_per_sample;   /* SAMPLE every this many ticks (5: 5 ms) */
    uint32_t samples_per_status; /* STATUS every this many samples (20: 100 ms) */
    uint32_t watchdog_ms;        /* until a CONFIG sets it (100) */
    int32_t boot_u_lsb;          /* DAC at boot (-6000 = -3 V, the safe value) */
    int32_t safe_u_lsb;          /* -6000 = -3 V: no coil current */
    int32_t u_min_lsb;           /* -6000 = -3 V */
    int32_t u_max_lsb;           /* 10000 = +5 V */
    int32_t slew_lsb_per_s;      /* 100000 = 50 V/s */
} mlv_settings_t;

typedef struct {
    uint32_t bins[MLV_LAT_BINS];
    uint32_t overflow;
    uint32_t count;
    uint32_t max_us;
} mlv_latency_t;

typedef struct {
    uint32_t seq[MLV_PAIR_HISTORY]; /* by seq % MLV_PAIR_HISTORY */
    uint32_t t_sampled_us[MLV_PAIR_HISTORY];
    uint32_t t_sent_us[MLV_PAIR_HISTORY];
    uint32_t last; /* the sample the last paired answer named */
    int have_last;
    uint32_t paired, duplicate, stale, reordered;
    uint32_t s2c_us, age_us; /* of the last paired command */
} mlv_pairing_t;

typedef struct {
    mlv_board_t board;
    mlv_settings_t set;
    mlv_decoder_t dec;
    int armed;
    int tripped;
    int commanded; /* a first valid COMMAND arrived */
    int32_t target_lsb;
    int32_t out_lsb;
    int32_t step_lsb; /* slew per tick */
    uint32_t watchdog_ms;
    uint32_t boot_us;
    uint32_t last_cmd_us;
    uint32_t tick_in_sample;
    uint32_t samples_since_status;
    uint32_t sample_seq;
    uint32_t status_seq;
    uint32_t watchdog_trips;
    uint32_t commands_ok;
    uint32_t configs_ok;
    uint32_t last_cmd_seq;
    uint32_t ignored; /* valid frames of a type the rig does not take (SAMPLE, STATUS) */
    uint32_t samples_sent;
    mlv_pairing_t pair;
    mlv_latency_t latency; /* paired commands: SAMPLE sent -> COMMAND received, us */
    mlv_latency_t age;     /* paired commands: sampling instant -> COMMAND received, us */
} mlv_rig_t;

void mlv_settings_default(mlv_settings_t *s);
/* Initialise the rig (writes boot_u to the DAC). Returns 0, or -1 if a setting is invalid. */
int mlv_rig_init(mlv_rig_t *r, const mlv_board_t *board, const mlv_settings_t *set);
/* Bytes received on the transport (any chunking). */
void mlv_rig_rx(mlv_rig_t *r, const uint8_t *data, size_t n);
/* Every set.tick_us: watchdog, slew, and every ticks_per_sample a SAMPLE (and STATUS). */
void mlv_rig_tick(mlv_rig_t *r);
/* Current rig state flags. */
uint8_t mlv_rig_flags(const mlv_rig_t *r);

/* Latency histogram: add one value; q-quantile in us (upper bin edge; the maximum for q >= 1). */
void mlv_latency_add(mlv_latency_t *h, uint32_t us);
uint32_t mlv_latency_quantile_us(const mlv_latency_t *h, uint32_t q_permille);

#endif
