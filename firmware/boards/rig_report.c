/* The rig's text lines (see rig_report.h). */
#include "rig_report.h"

#include "stm32_link.h"

#define LINE 160u

static void start(const rig_report_t *rep, char *line)
{
    line[0] = '\0';
    text_append(line, LINE, rep->name);
    text_append(line, LINE, ": ");
}

/* v / 10 with one decimal, e.g. -30 -> "-3.0" */
static void append_tenths(char *line, int32_t v)
{
    if (v < 0) {
        text_append(line, LINE, "-");
    }
    text_append_u32(line, LINE, (uint32_t)(v < 0 ? -v : v) / 10u);
    text_append(line, LINE, ".");
    text_append_u32(line, LINE, (uint32_t)(v < 0 ? -v : v) % 10u);
}

/* "<label> p50 X p99 Y max Z (N <what>)" */
static void append_quantiles(char *line, const char *label, const mlv_latency_t *h,
                             const char *what)
{
    text_append(line, LINE, label);
    text_append(line, LINE, " p50 ");
    text_append_u32(line, LINE, mlv_latency_quantile_us(h, 500));
    text_append(line, LINE, " p99 ");
    text_append_u32(line, LINE, mlv_latency_quantile_us(h, 990));
    text_append(line, LINE, " max ");
    text_append_u32(line, LINE, h->max_us);
    text_append(line, LINE, " (");
    text_append_u32(line, LINE, h->count);
    text_append(line, LINE, what);
}

void report_line(const rig_report_t *rep, const char *text)
{
    char line[LINE];
    start(rep, line);
    text_append(line, LINE, text);
    text_append(line, LINE, "\n");
    text_write(line);
}

void report_trip(rig_report_t *rep, uint32_t us_since_command, int was_armed)
{
    char line[LINE];
    start(rep, line);
    text_append(line, LINE, "watchdog tripped ");
    append_tenths(line, (int32_t)((us_since_command + 50u) / 100u));
    text_append(line, LINE, " ms after the last valid command (");
    text_append(line, LINE, was_armed ? "while armed" : "disarmed");
    text_append(line, LINE, "); coil driven to ");
    append_tenths(line, rep->rig->set.safe_u_lsb / 200); /* 0.5 mV LSB -> 0.1 V */
    text_append(line, LINE, " V\n");
    text_write(line);
}

static void summary(const rig_report_t *rep)
{
    const mlv_rig_t *r = rep->rig;
    const link_counters_t *c = link_counters();
    const uint32_t counts[] = {r->samples_sent, r->commands_ok, r->configs_ok,
                               r->watchdog_trips, mlv_decoder_frames_bad(&r->dec),
                               c->rx_overrun, c->rx_dropped, c->tx_dropped};
    static const char *const names[] = {" samples, ", " commands, ", " configs, ",
                                        " watchdog trips, ", " frames bad, rx overrun ",
                                        " dropped ", ", tx dropped ", "\n"};
    char line[LINE];
    size_t i;
    start(rep, line);
    for (i = 0; i < sizeof counts / sizeof counts[0]; i++) {
        text_append_u32(line, LINE, counts[i]);
        text_append(line, LINE, names[i]);
    }
    text_write(line);
    start(rep, line);
    append_quantiles(line, "sample_to_command_us", &r->latency, " commands)\n");
    text_write(line);
    start(rep, line);
    append_quantiles(line, "sample_age_us", &r->age, " commands)\n");
    text_write(line);
    {
        const uint32_t pairs[] = {r->pair.paired, r->pair.duplicate, r->pair.stale,
                                  r->pair.reordered};
        static const char *const what[] = {" paired, ", " duplicate, ", " stale, ",
                                           " reordered\n"};
        start(rep, line);
        text_append(line, LINE, "answers ");
        for (i = 0; i < sizeof pairs / sizeof pairs[0]; i++) {
            text_append_u32(line, LINE, pairs[i]);
            text_append(line, LINE, what[i]);
        }
        text_write(line);
    }
    if (rep->tick_late != NULL) {
        start(rep, line);
        append_quantiles(line, "tick_late_us", rep->tick_late, " ticks)\n");
        text_write(line);
    }
}

void report_poll(rig_report_t *rep)
{
    if (rep->rig->configs_ok != rep->configs_seen) {
        char line[LINE];
        rep->configs_seen = rep->rig->configs_ok;
        start(rep, line);
        text_append(line, LINE, "config: watchdog ");
        text_append_u32(line, LINE, rep->rig->watchdog_ms);
        text_append(line, LINE, " ms\n");
        text_write(line);
    }
    if (text_getc() == 'S') {
        summary(rep);
    }
}

void board_tx(void *ctx, const uint8_t *buf, size_t n)
{
    (void)ctx;
    link_tx(buf, n);
}

uint32_t board_now_us(void *ctx)
{
    (void)ctx;
    return clock_us();
}

void board_on_trip(void *ctx, uint32_t us, int was_armed)
{
    report_trip(ctx, us, was_armed);
}
