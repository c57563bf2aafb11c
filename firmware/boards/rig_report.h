/*
 * The rig's text lines on the text USART (stm32_link.h), the same on both STM32 boards
 * (QEMU's USART2, the Nucleo's USART2 = the ST-LINK's virtual COM port): one line per
 * watchdog trip and per CONFIG, and on receiving 'S' the counters and the rig-side
 * sample-to-command latency, each line starting with the board's name, e.g.
 *   fw-qemu: watchdog tripped 50.4 ms after the last valid command (while armed); coil driven to -3.0 V
 *   fw-qemu: config: watchdog 50 ms
 *   fw-qemu: 1097 samples, 890 commands, ... tx dropped 0
 *   fw-qemu: sample_to_command_us p50 900 p99 2160 max 3645 (888 commands)
 *   fw-qemu: tick_late_us p50 60 p99 110 max 710 (5487 ticks)     (if the board measures it)
 * Written through text_write() (stm32_link.h: queued, never waiting for the line).
 */
#ifndef RIG_REPORT_H
#define RIG_REPORT_H

#include <stdint.h>

#include "mlv_rig.h"

typedef struct {
    const char *name;             /* "fw-qemu" */
    const mlv_rig_t *rig;
    const mlv_latency_t *tick_late; /* how late ticks ran (us), or NULL */
    uint32_t configs_seen;
} rig_report_t;

/* The board's on_trip: the trip line. */
void report_trip(rig_report_t *rep, uint32_t us_since_command, int was_armed);

/* The board interface's callbacks both STM32 boards share (ctx: the rig_report_t): frames
 * to USART1's queue, the TIM2 clock, a watchdog trip reported on the text USART. */
void board_tx(void *ctx, const uint8_t *buf, size_t n);
uint32_t board_now_us(void *ctx);
void board_on_trip(void *ctx, uint32_t us, int was_armed);
/* From the main loop: a line per new CONFIG; the summary if 'S' arrived. */
void report_poll(rig_report_t *rep);
/* A line "<name>: <text>\n". */
void report_line(const rig_report_t *rep, const char *text);

#endif
