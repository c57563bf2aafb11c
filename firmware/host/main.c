/*
 * Host build of the reference firmware: the firmware core (src/) on Linux, on a new
 * pty, with the simulated plant (plant.c, the one hal/_simplant.c compiles in) behind the
 * board interface, in real time: the nominal rig of plant.c (plant_nominal: PlantParams'), K times
 * --k-scale, the input held between DAC writes (the firmware slews it in 1 ms steps).
 *
 * First stdout line: the URL `maglev-rt run --device` takes (serial:///dev/pts/N).
 * stderr: one line per rig event ("watchdog tripped ...", "config: watchdog N ms") and,
 * at exit (SIGTERM, SIGINT or --duration-s), the counters and, from every COMMAND paired
 * with the SAMPLE it names, the rig-side sample-to-command latency
 * ("sample_to_command_us p50 X p99 Y max Z (N commands)"), the sample age
 * ("sample_age_us ...") and the answers ("answers N paired, D duplicate, S stale, R
 * reordered").
 *
 * Board glue here: the tick is a 1 ms absolute-deadline timer (CLOCK_MONOTONIC); between
 * ticks the pty is polled so that a COMMAND is applied on receipt. Fault knobs on the
 * outgoing frames: --corrupt-rate (one byte XOR-ed), --drop-rate, --seed.
 *
 * Boot: the sphere on its support (y = 2.5 V) with the coil at the boot value -3 V, as
 * docs/serial-protocol.md says; --initial-y-v V starts it at rest at V with the nominal
 * equilibrium input (0: levitating). --link models the rig -> host byte stream as the
 * emulator's hal.emulator.links.LinkModel does (ideal, uart at --baudrate, ftdi16/ftdi1:
 * 62-byte packets, the latency timer's short packet, ftdi_sio's 512-byte URB; usb-fs: 1 ms
 * USB frames); host -> rig bytes arrive at once.
 */
#define _GNU_SOURCE

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "mlv_rig.h"
#include "plant.h"

enum { LINK_IDEAL, LINK_UART, LINK_FTDI, LINK_USB_FS };
#define LINK_RING 16384 /* bytes queued rig -> host (a power of two) */
#define FTDI_PACKET 62  /* user bytes per 64-byte FTDI USB packet */
#define URB_PACKETS 8   /* full packets that complete ftdi_sio's 512-byte read URB */

typedef struct { /* one FIFO: [head, +urb) in the URB, [+urb, +chip) in the chip, rest on the line */
    int kind;
    double byte_s, latency_s, line_free_s, last_send_s;
    uint8_t buf[LINK_RING];
    double at[LINK_RING]; /* when each byte reaches the chip (or the host: uart, usb-fs) */
    size_t head, n, urb, chip, packets;
    uint32_t releases, overflow;
} link_t;

typedef struct {
    int master;
    link_t link;
    plant_t plant;
    double u_v; /* the coil driver's input, held between DAC writes */
    int started; /* the plant runs from the first command (the sphere is held until then) */
    double t_plant_s;
    double noise_std_v;
    double corrupt_rate, drop_rate;
    uint64_t rng;
    uint32_t tx_dropped, tx_corrupted, tx_overflow;
    mlv_rig_t *rig;
} host_t;

static volatile sig_atomic_t g_stop = 0;

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

static double mono_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static uint32_t now_us(void *ctx)
{
    struct timespec ts;
    (void)ctx;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u);
}

static double rnd(host_t *h) /* xorshift64*, uniform in [0, 1) */
{
    h->rng ^= h->rng >> 12;
    h->rng ^= h->rng << 25;
    h->rng ^= h->rng >> 27;
    return (double)((h->rng * 2685821657736338717ull) >> 11) * (1.0 / 9007199254740992.0);
}

static double gauss(host_t *h)
{
    double u1 = rnd(h), u2 = rnd(h);
    if (u1 < 1e-300) {
        u1 = 1e-300;
    }
    return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}

static void advance(host_t *h)
{
    double t = mono_s();
    if (h->started && t > h->t_plant_s) {
        plant_integrate(&h->plant, t - h->t_plant_s, h->u_v, 0.0);
    }
    h->t_plant_s = t;
}

static int32_t adc_read(void *ctx)
{
    host_t *h = ctx;
    double y;
    advance(h);
    y = h->plant.y + (h->noise_std_v > 0.0 ? h->noise_std_v * gauss(h) : 0.0);
    return (int32_t)lround(y / 0.0005);
}

static void dac_write(void *ctx, int32_t u_lsb)
{
    host_t *h = ctx;
    advance(h);
    h->u_v = u_lsb * 0.0005;
}

static void link_put(link_t *l, const uint8_t *b, size_t n, double now)
{
    size_t i;
    for (i = 0; i < n; i++) {
        size_t j = (l->head + l->n) & (LINK_RING - 1);
        double t;
        if (l->n == LINK_RING) {
            l->overflow++;
            return;
        }
        if (l->kind == LINK_USB_FS) { /* out on the next 1 ms frame */
            t = (floor(now * 1e3) + 1.0) * 1e-3;
        } else {
            t = (now > l->line_free_s ? now : l->line_free_s) + l->byte_s;
            l->line_free_s = t;
        }
        l->buf[j] = b[i];
        l->at[j] = t;
        l->n++;
    }
}

static void link_write(host_t *h, size_t k) /* the first k queued bytes reach the host */
{
    link_t *l = &h->link;
    while (k > 0) {
        size_t run = LINK_RING - l->head < k ? LINK_RING - l->head : k;
        if (write(h->master, l->buf + l->head, run) != (ssize_t)run) {
            h->tx_overflow++;
        }
        l->head = (l->head + run) & (LINK_RING - 1);
        l->n -= run;
        k -= run;
    }
    l->releases++;
}

static void link_short_packet(host_t *h, double t) /* the FTDI timer: whatever it holds */
{
    link_t *l = &h->link;
    l->urb += l->chip;
    l->chip = 0;
    l->last_send_s = t;
    if (l->urb > 0) { /* a short packet completes the URB */
        link_write(h, l->urb);
        l->urb = 0;
        l->packets = 0;
    }
}

/* Deliver what the link has delivered by now; the next instant something may be due. */
static double link_run(host_t *h, double now)
{
    link_t *l = &h->link;
    size_t k = 0;
    if (l->kind != LINK_FTDI) {
        while (k < l->n && l->at[(l->head + k) & (LINK_RING - 1)] <= now) {
            k++;
        }
        if (k > 0) {
            link_write(h, k);
        }
        return l->n ? l->at[l->head] : INFINITY;
    }
    for (;;) { /* the events in time order: bytes reaching the chip, timer expiries */
        size_t next = l->urb + l->chip;
        double t_byte = next < l->n ? l->at[(l->head + next) & (LINK_RING - 1)] : INFINITY;
        double t_timer = l->last_send_s + l->latency_s;
        if (t_timer <= now && t_timer <= t_byte) {
            link_short_packet(h, t_timer);
            continue;
        }
        if (t_byte > now) {
            break;
        }
        if (++l->chip == FTDI_PACKET) { /* a full packet: into the URB, timer restarts */
            l->urb += l->chip;
            l->chip = 0;
            l->last_send_s = t_byte;
            if (++l->packets == URB_PACKETS) {
                link_write(h, l->urb);
                l->urb = 0;
                l->packets = 0;
            }
        }
    }
    {
        size_t fill = l->urb + l->chip + (FTDI_PACKET - l->chip) - 1;
        double t_full = fill < l->n ? l->at[(l->head + fill) & (LINK_RING - 1)] : INFINITY;
        double t_timer = l->last_send_s + l->latency_s;
        return t_full < t_timer ? t_full : t_timer;
    }
}

static void tx(void *ctx, const uint8_t *buf, size_t n)
{
    host_t *h = ctx;
    uint8_t frame[MLV_FRAME_BUF];
    if (h->drop_rate > 0.0 && rnd(h) < h->drop_rate) {
        h->tx_dropped++;
        return;
    }
    memcpy(frame, buf, n);
    if (h->corrupt_rate > 0.0 && rnd(h) < h->corrupt_rate && n > 1) {
        frame[(size_t)(rnd(h) * (double)(n - 1))] ^= (uint8_t)(1 + (int)(rnd(h) * 255.0));
        h->tx_corrupted++;
    }
    if (h->link.kind == LINK_IDEAL) {
        if (write(h->master, frame, n) != (ssize_t)n) {
            h->tx_overflow++; /* nobody reads the other side: the pty buffer is full */
        }
        return;
    }
    link_put(&h->link, frame, n, mono_s());
}

static void on_trip(void *ctx, uint32_t us, int was_armed)
{
    (void)ctx;
    fprintf(stderr, "fw-host: watchdog tripped %.1f ms after the last valid command (%s); "
            "coil driven to -3.0 V\n", us / 1000.0, was_armed ? "while armed" : "disarmed");
}

static void usage(FILE *f)
{
    fprintf(f, "usage: maglev-fw-host [--watchdog-ms N] [--duration-s S] [--noise-std-v V]\n"
               "                      [--k-scale K] [--corrupt-rate R] [--drop-rate R] [--seed N]\n"
               "                      [--initial-y-v V] [--link ideal|uart|ftdi16|ftdi1|usb-fs]\n"
               "                      [--baudrate B]\n"
               "The reference firmware on a new pty with a simulated plant; prints\n"
               "serial:///dev/pts/N (for maglev-rt run --device) as its first line.\n");
}

static int parse_num(const char *name, const char *text, double lo, double hi, double *out)
{
    char *end;
    double v;
    errno = 0;
    v = strtod(text, &end);
    if (errno || *end || end == text || !(v >= lo && v <= hi)) {
        fprintf(stderr, "maglev-fw-host: %s %s: expected a number in [%g, %g]\n", name, text, lo, hi);
        return -1;
    }
    *out = v;
    return 0;
}

int main(int argc, char **argv)
{
    host_t h;
    mlv_rig_t rig;
    mlv_board_t board;
    mlv_settings_t set;
    double watchdog_ms = 100.0, duration_s = -1.0, k_scale = 1.0, seed = 0.0, t_end;
    double initial_y_v = NAN, baudrate = 1e6, due_s = INFINITY;
    int i, slave, bad = 0;
    struct timespec next;
    struct sigaction sa;
    struct termios tio;
    char *slave_name;

    memset(&h, 0, sizeof h);
    for (i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
            usage(stdout);
            return 0;
        }
        if (v == NULL) {
            fprintf(stderr, "maglev-fw-host: %s needs a value\n", a);
            usage(stderr);
            return 2;
        }
        if (!strcmp(a, "--watchdog-ms")) {
            bad |= parse_num(a, v, MLV_WATCHDOG_MS_MIN, MLV_WATCHDOG_MS_MAX, &watchdog_ms);
        } else if (!strcmp(a, "--duration-s")) {
            bad |= parse_num(a, v, 0.0, 1e9, &duration_s);
        } else if (!strcmp(a, "--noise-std-v")) {
            bad |= parse_num(a, v, 0.0, 10.0, &h.noise_std_v);
        } else if (!strcmp(a, "--k-scale")) {
            bad |= parse_num(a, v, 1e-3, 1e3, &k_scale);
        } else if (!strcmp(a, "--corrupt-rate")) {
            bad |= parse_num(a, v, 0.0, 1.0, &h.corrupt_rate);
        } else if (!strcmp(a, "--drop-rate")) {
            bad |= parse_num(a, v, 0.0, 1.0, &h.drop_rate);
        } else if (!strcmp(a, "--seed")) {
            bad |= parse_num(a, v, 0.0, 4294967295.0, &seed);
        } else if (!strcmp(a, "--initial-y-v")) {
            bad |= parse_num(a, v, -7.4, 2.5, &initial_y_v);
        } else if (!strcmp(a, "--baudrate")) {
            bad |= parse_num(a, v, 300.0, 1e8, &baudrate);
        } else if (!strcmp(a, "--link")) {
            if (!strcmp(v, "ideal") || !strcmp(v, "uart") || !strcmp(v, "usb-fs")) {
                h.link.kind = !strcmp(v, "ideal") ? LINK_IDEAL
                              : !strcmp(v, "uart") ? LINK_UART : LINK_USB_FS;
            } else if (!strcmp(v, "ftdi16") || !strcmp(v, "ftdi1")) {
                h.link.kind = LINK_FTDI;
                h.link.latency_s = !strcmp(v, "ftdi16") ? 0.016 : 0.001;
            } else {
                fprintf(stderr, "maglev-fw-host: --link %s: expected ideal, uart, ftdi16, "
                        "ftdi1 or usb-fs\n", v);
                bad = 1;
            }
        } else {
            fprintf(stderr, "maglev-fw-host: unknown option %s\n", a);
            usage(stderr);
            return 2;
        }
        i++;
    }
    if (bad) {
        return 2;
    }
    h.rng = 0x9E3779B97F4A7C15ull ^ (uint64_t)seed;

    /* before the URL is printed: a caller may signal as soon as it has read it */
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    h.master = posix_openpt(O_RDWR | O_NOCTTY);
    if (h.master < 0 || grantpt(h.master) || unlockpt(h.master)
        || (slave_name = ptsname(h.master)) == NULL) {
        perror("maglev-fw-host: pty");
        return 1;
    }
    /* keep the slave open (the master never reads EIO while no host is connected) and
     * raw before anyone writes: no echo, no line editing, no CR/LF mapping */
    slave = open(slave_name, O_RDWR | O_NOCTTY);
    if (slave < 0 || tcgetattr(slave, &tio)) {
        perror("maglev-fw-host: pty slave");
        return 1;
    }
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    fcntl(h.master, F_SETFL, fcntl(h.master, F_GETFL) | O_NONBLOCK);
    printf("serial://%s\n", slave_name);
    fflush(stdout);

    plant_nominal(&h.plant, k_scale);
    mlv_settings_default(&set);
    set.watchdog_ms = (uint32_t)watchdog_ms;
    if (isnan(initial_y_v) || initial_y_v == h.plant.floor_v) {
        /* as a rig boots: the sphere on its support, the coil at the boot value (-3 V) */
        h.plant.y = h.plant.floor_v;
        h.plant.on_floor = 1;
    } else { /* held at rest at V until the first command, the equilibrium input on */
        h.plant.y = initial_y_v;
        set.boot_u_lsb = (int32_t)lround(plant_nominal_u(initial_y_v) / 0.0005);
    }
    h.u_v = set.boot_u_lsb * 0.0005;
    h.t_plant_s = mono_s();
    h.rig = &rig;
    h.link.byte_s = h.link.kind == LINK_UART || h.link.kind == LINK_FTDI ? 10.0 / baudrate : 0.0;
    h.link.last_send_s = h.link.line_free_s = mono_s();
    board.adc_read = adc_read;
    board.dac_write = dac_write;
    board.tx = tx;
    board.now_us = now_us;
    board.on_trip = on_trip;
    board.ctx = &h;
    if (mlv_rig_init(&rig, &board, &set)) {
        fprintf(stderr, "maglev-fw-host: invalid settings\n");
        return 2;
    }

    t_end = duration_s >= 0.0 ? mono_s() + duration_s : INFINITY;
    clock_gettime(CLOCK_MONOTONIC, &next);
    while (!g_stop && mono_s() < t_end) {
        struct timespec now;
        long wait_ns;
        uint32_t configs = rig.configs_ok;
        if (h.link.kind != LINK_IDEAL) {
            due_s = link_run(&h, mono_s());
        }
        clock_gettime(CLOCK_MONOTONIC, &now);
        wait_ns = (next.tv_sec - now.tv_sec) * 1000000000L + (next.tv_nsec - now.tv_nsec);
        if (wait_ns <= 0) {
            mlv_rig_tick(&rig);
            next.tv_nsec += (long)set.tick_us * 1000L;
            if (next.tv_nsec >= 1000000000L) {
                next.tv_nsec -= 1000000000L;
                next.tv_sec++;
            }
            if (wait_ns < -10L * (long)set.tick_us * 1000L) {
                next = now; /* far behind (suspended): resynchronise, do not burst */
            }
            continue;
        }
        {
            struct pollfd pfd = {h.master, POLLIN, 0};
            struct timespec to;
            double link_ns = (due_s - ((double)now.tv_sec + (double)now.tv_nsec * 1e-9)) * 1e9;
            if (link_ns < (double)wait_ns) {
                wait_ns = link_ns > 0.0 ? (long)link_ns + 1 : 0;
            }
            to.tv_sec = 0;
            to.tv_nsec = wait_ns;
            int n = ppoll(&pfd, 1, &to, NULL);
            if (n > 0 && (pfd.revents & POLLIN)) {
                uint8_t buf[512];
                ssize_t got = read(h.master, buf, sizeof buf);
                if (got > 0) {
                    mlv_rig_rx(&rig, buf, (size_t)got);
                    if (!h.started && rig.commanded) {
                        h.t_plant_s = mono_s();
                        h.started = 1;
                    }
                }
            } else if (n > 0) {
                struct timespec nap = {0, 1000000L}; /* POLLHUP: no host; keep ticking */
                nanosleep(&nap, NULL);
            }
        }
        if (rig.configs_ok != configs) {
            fprintf(stderr, "fw-host: config: watchdog %u ms\n", (unsigned)rig.watchdog_ms);
        }
    }
    fprintf(stderr, "fw-host: exit 0: %u samples, %u commands, %u configs, %u watchdog trips, "
            "%u frames bad, tx dropped %u corrupted %u, link releases %u\n",
            (unsigned)rig.samples_sent, (unsigned)rig.commands_ok, (unsigned)rig.configs_ok,
            (unsigned)rig.watchdog_trips, (unsigned)mlv_decoder_frames_bad(&rig.dec),
            (unsigned)h.tx_dropped, (unsigned)h.tx_corrupted, (unsigned)h.link.releases);
    fprintf(stderr, "fw-host: sample_to_command_us p50 %u p99 %u max %u (%u commands)\n",
            (unsigned)mlv_latency_quantile_us(&rig.latency, 500),
            (unsigned)mlv_latency_quantile_us(&rig.latency, 990),
            (unsigned)rig.latency.max_us, (unsigned)rig.latency.count);
    fprintf(stderr, "fw-host: sample_age_us p50 %u p99 %u max %u\n",
            (unsigned)mlv_latency_quantile_us(&rig.age, 500),
            (unsigned)mlv_latency_quantile_us(&rig.age, 990), (unsigned)rig.age.max_us);
    fprintf(stderr, "fw-host: answers %u paired, %u duplicate, %u stale, %u reordered\n",
            (unsigned)rig.pair.paired, (unsigned)rig.pair.duplicate, (unsigned)rig.pair.stale,
            (unsigned)rig.pair.reordered);
    close(slave);
    close(h.master);
    return 0;
}
