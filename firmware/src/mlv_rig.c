/* The rig's firmware core (see mlv_rig.h). */
#include "mlv_rig.h"

#include <string.h>

void mlv_settings_default(mlv_settings_t *s)
{
    s->tick_us = 1000u;
    s->ticks_per_sample = 5u;
    s->samples_per_status = 20u;
    s->watchdog_ms = 100u;
    s->boot_u_lsb = -6000;
    s->safe_u_lsb = -6000;
    s->u_min_lsb = -6000;
    s->u_max_lsb = 10000;
    s->slew_lsb_per_s = 100000;
}

static int32_t clamp(int32_t v, int32_t lo, int32_t hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

int mlv_rig_init(mlv_rig_t *r, const mlv_board_t *board, const mlv_settings_t *set)
{
    int64_t step;
    if (set->tick_us == 0u || set->ticks_per_sample == 0u || set->samples_per_status == 0u
        || set->watchdog_ms < MLV_WATCHDOG_MS_MIN || set->watchdog_ms > MLV_WATCHDOG_MS_MAX
        || set->u_min_lsb >= set->u_max_lsb || set->slew_lsb_per_s <= 0
        || set->u_min_lsb < -MLV_VOLT_MAX_RAW || set->u_max_lsb > MLV_VOLT_MAX_RAW
        || set->safe_u_lsb < set->u_min_lsb || set->safe_u_lsb > set->u_max_lsb
        || board->adc_read == NULL || board->dac_write == NULL || board->tx == NULL
        || board->now_us == NULL) {
        return -1;
    }
    memset(r, 0, sizeof *r);
    r->board = *board;
    r->set = *set;
    mlv_decoder_init(&r->dec);
    step = (int64_t)set->slew_lsb_per_s * (int64_t)set->tick_us / 1000000;
    r->step_lsb = step < 1 ? 1 : (int32_t)step;
    r->watchdog_ms = set->watchdog_ms;
    r->out_lsb = clamp(set->boot_u_lsb, -MLV_VOLT_MAX_RAW, MLV_VOLT_MAX_RAW);
    r->target_lsb = r->out_lsb;
    r->boot_us = board->now_us(board->ctx);
    board->dac_write(board->ctx, r->out_lsb);
    return 0;
}

uint8_t mlv_rig_flags(const mlv_rig_t *r)
{
    return (uint8_t)((r->armed ? MLV_FLAG_ARMED : 0u) | (r->tripped ? MLV_FLAG_WATCHDOG : 0u));
}

void mlv_latency_add(mlv_latency_t *h, uint32_t us)
{
    uint32_t bin = us / MLV_LAT_BIN_US;
    if (bin < MLV_LAT_BINS) {
        h->bins[bin]++;
    } else {
        h->overflow++;
    }
    h->count++;
    if (us > h->max_us) {
        h->max_us = us;
    }
}

uint32_t mlv_latency_quantile_us(const mlv_latency_t *h, uint32_t q_permille)
{
    uint32_t need, seen = 0, i;
    if (h->count == 0u) {
        return 0u;
    }
    if (q_permille >= 1000u) {
        return h->max_us;
    }
    /* the smallest bin edge with at least ceil(q * count) values at or below it */
    need = (uint32_t)(((uint64_t)h->count * q_permille + 999u) / 1000u);
    if (need == 0u) {
        need = 1u;
    }
    for (i = 0; i < MLV_LAT_BINS; i++) {
        seen += h->bins[i];
        if (seen >= need) {
            uint32_t edge = (i + 1u) * MLV_LAT_BIN_US;
            return edge < h->max_us ? edge : h->max_us;
        }
    }
    return h->max_us;
}

static void send_status(mlv_rig_t *r, uint32_t now)
{
    uint8_t buf[MLV_FRAME_BUF];
    mlv_status_t s;
    s.seq = ++r->status_seq;
    s.uptime_ms = (now - r->boot_us) / 1000u;
    s.fw_major = MLV_FW_MAJOR;
    s.fw_minor = MLV_FW_MINOR;
    s.flags = mlv_rig_flags(r);
    s.watchdog_ms = (uint16_t)r->watchdog_ms;
    s.watchdog_trips = (uint16_t)r->watchdog_trips;
    s.commands_ok = r->commands_ok;
    s.frames_bad = mlv_decoder_frames_bad(&r->dec);
    s.last_cmd_seq = r->last_cmd_seq;
    s.s2c_us = (uint16_t)(r->pair.s2c_us > 0xFFFFu ? 0xFFFFu : r->pair.s2c_us);
    s.sample_age_us = (uint16_t)(r->pair.age_us > 0xFFFFu ? 0xFFFFu : r->pair.age_us);
    s.answers_duplicate = (uint16_t)r->pair.duplicate;
    s.answers_stale = (uint16_t)r->pair.stale;
    s.answers_reordered = (uint16_t)r->pair.reordered;
    r->samples_since_status = 0;
    r->board.tx(r->board.ctx, buf, mlv_encode_status(&s, buf));
}

/* The pairing rules of mlv_rig.h for a COMMAND naming sample s, received at now. */
static void pair_answer(mlv_rig_t *r, uint32_t s, uint32_t now)
{
    mlv_pairing_t *p = &r->pair;
    uint32_t d = r->sample_seq - s, i = s % MLV_PAIR_HISTORY;
    if (s == 0u) {
        return;
    }
    if (p->have_last) {
        if (s == p->last) {
            p->duplicate++;
            return;
        }
        if (s - p->last > 0x7FFFFFFFu) { /* before the last answer's sample */
            p->reordered++;
            return;
        }
    }
    if (d >= MLV_PAIR_HISTORY || p->seq[i] != s) {
        p->stale++; /* not a sample remembered (a rig restart, or very late) */
        return;
    }
    p->last = s;
    p->have_last = 1;
    if (d != 0u) {
        p->stale++;
    }
    p->s2c_us = now - p->t_sent_us[i];
    p->age_us = now - p->t_sampled_us[i];
    p->paired++;
    mlv_latency_add(&r->latency, p->s2c_us);
    mlv_latency_add(&r->age, p->age_us);
}

static void on_command(mlv_rig_t *r, const mlv_command_t *c, uint32_t now)
{
    r->commands_ok++;
    r->last_cmd_us = now;
    r->last_cmd_seq = c->seq;
    r->commanded = 1;
    pair_answer(r, c->sample_seq, now);
    if (r->tripped) {
        if (!(c->flags & MLV_CMD_CLEAR_WATCHDOG)) {
            return; /* latched: counted, ignored */
        }
        r->tripped = 0;
    }
    if (c->flags & MLV_CMD_ARM) {
        r->armed = 1;
        r->target_lsb = clamp(c->u, r->set.u_min_lsb, r->set.u_max_lsb);
    } else {
        r->armed = 0;
        r->target_lsb = r->set.safe_u_lsb;
    }
}

void mlv_rig_rx(mlv_rig_t *r, const uint8_t *data, size_t n)
{
    mlv_msg_t msg;
    size_t i;
    for (i = 0; i < n; i++) {
        if (!mlv_decoder_push(&r->dec, data[i], &msg)) {
            continue;
        }
        if (msg.type == MLV_TYPE_COMMAND) {
            on_command(r, &msg.m.command, r->board.now_us(r->board.ctx));
        } else if (msg.type == MLV_TYPE_CONFIG) {
            r->configs_ok++;
            r->watchdog_ms = msg.m.config.watchdog_ms;
        } else {
            r->ignored++;
        }
    }
}

static void take_sample(mlv_rig_t *r, uint32_t now)
{
    uint8_t buf[MLV_FRAME_BUF];
    mlv_sample_t s;
    int32_t y = r->board.adc_read(r->board.ctx);
    s.flags = mlv_rig_flags(r);
    if (y == MLV_ADC_FAULT) {
        y = 0;
        s.flags |= MLV_FLAG_SENSOR_FAULT;
    }
    s.seq = ++r->sample_seq;
    s.t_us = now - r->boot_us;
    s.y = (int16_t)clamp(y, -MLV_VOLT_MAX_RAW, MLV_VOLT_MAX_RAW);
    s.u_applied = (int16_t)r->out_lsb;
    r->board.tx(r->board.ctx, buf, mlv_encode_sample(&s, buf));
    r->samples_sent++;
    r->pair.seq[s.seq % MLV_PAIR_HISTORY] = s.seq;
    r->pair.t_sampled_us[s.seq % MLV_PAIR_HISTORY] = now;
    r->pair.t_sent_us[s.seq % MLV_PAIR_HISTORY] = r->board.now_us(r->board.ctx);
    if (++r->samples_since_status >= r->set.samples_per_status) {
        send_status(r, now);
    }
}

void mlv_rig_tick(mlv_rig_t *r)
{
    uint32_t now = r->board.now_us(r->board.ctx);
    if (r->commanded && !r->tripped
        && now - r->last_cmd_us > r->watchdog_ms * 1000u) {
        int was_armed = r->armed;
        r->tripped = 1;
        r->armed = 0;
        r->watchdog_trips++;
        r->target_lsb = r->set.safe_u_lsb;
        if (r->board.on_trip != NULL) {
            r->board.on_trip(r->board.ctx, now - r->last_cmd_us, was_armed);
        }
        send_status(r, now);
    }
    if (r->out_lsb != r->target_lsb) {
        r->out_lsb = clamp(r->target_lsb, r->out_lsb - r->step_lsb, r->out_lsb + r->step_lsb);
        r->board.dac_write(r->board.ctx, r->out_lsb);
    }
    if (++r->tick_in_sample >= r->set.ticks_per_sample) {
        r->tick_in_sample = 0;
        take_sample(r, now);
    }
}
