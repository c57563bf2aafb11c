/*
 * The firmware on QEMU's netduinoplus2 (an STM32F405 as `qemu-system-arm -M netduinoplus2`
 * models it): the core (src/) unchanged, the host link and the microsecond clock of
 * stm32_link.c (the Nucleo's code), and the simulated plant (host/plant.c, set up like the
 * host build) in place of the ADC and DAC, which QEMU does not model.
 *
 * Time base: ticks every settings.tick_us at deadlines on TIM2's counter (1 MHz from
 * QEMU's 1 GHz timer clock), which follows the host's clock. QEMU's SysTick is only the
 * alarm that wakes the CPU from WFI at the next deadline (its own period runs a few
 * percent slow; the tick never counts it). Between deadlines the CPU sleeps unless a byte
 * arrives (USART1's receive interrupt), so a COMMAND is applied on receipt.
 *
 * USART2 carries the text lines of rig_report.h ("fw-qemu: up" once running; the summary,
 * with how late the ticks ran, when it receives 'S': tools/qemu_rig.py asks at exit).
 */
#include <math.h>
#include <string.h>

#include "mlv_rig.h"
#include "plant.h"
#include "rig_report.h"
#include "stm32_link.h"
#include "stm32f4.h"

#define QEMU_TIMER_HZ 1000000000u /* QEMU's STM32 timers count at 1 GHz before the prescaler */
#define QEMU_SYSCLK_HZ 168000000u /* netduinoplus2's system clock, SysTick's source */
#define PCLK2_HZ 84000000u        /* nominal (QEMU's USART ignores the rate) */
#define PCLK1_HZ 42000000u
#define TEXT_USART USART2_BASE

static mlv_rig_t rig;
static mlv_latency_t tick_late; /* how late each tick ran after its deadline, us */
static plant_t plant;
static double u_v;   /* the coil driver's input, held between DAC writes */
static int started;  /* the plant runs from the first command (the sphere is held until then) */
static uint32_t t_plant_us;

static void advance(void)
{
    uint32_t now = clock_us();
    if (started && now != t_plant_us) {
        (void)plant_integrate(&plant, (double)(now - t_plant_us) * 1e-6, u_v, 0.0);
    }
    t_plant_us = now;
}

static int32_t adc_read(void *ctx)
{
    (void)ctx;
    advance();
    return (int32_t)lround(plant.y / 0.0005);
}

static void dac_write(void *ctx, int32_t u_lsb)
{
    (void)ctx;
    advance();
    u_v = (double)u_lsb * 0.0005;
}

void SysTick_Handler(void);
void SysTick_Handler(void) { SYST_CSR = 0u; } /* one shot: it only ends a WFI */

/* Sleep until deadline (TIM2 us) or a received byte, whichever comes first. */
static void sleep_until(uint32_t deadline)
{
    irq_disable(); /* no byte may arrive between the check and the WFI unnoticed */
    if (link_rx_empty()) {
        int32_t left_us = (int32_t)(deadline - clock_us());
        if (left_us > 0) {
            SYST_RVR = (uint32_t)(left_us < 50000 ? left_us : 50000)
                * (QEMU_SYSCLK_HZ / 1000000u) - 1u;
            SYST_CVR = 0u;
            SYST_CSR = 7u; /* enable, interrupt, processor clock */
            wait_for_interrupt(); /* a pending interrupt ends it even while masked */
        }
    }
    irq_enable();
}

int main(void)
{
    rig_report_t report = {"fw-qemu", &rig, &tick_late, 0};
    mlv_board_t board = {adc_read, dac_write, board_tx, board_now_us, board_on_trip, &report};
    mlv_settings_t set;
    uint8_t buf[64];
    uint32_t next;

    clock_us_init(QEMU_TIMER_HZ);
    link_init(PCLK2_HZ, 1000000u);
    text_init(TEXT_USART, PCLK1_HZ, 115200u);
    plant_nominal(&plant, 1.0); /* at rest at y = 0; held until the first command */
    u_v = plant_nominal_u(0.0);
    mlv_settings_default(&set);
    /* the sphere is held at rest at y = 0 until the first command (like the emulator and the
     * host build), with the nominal equilibrium input on the coil */
    set.boot_u_lsb = (int32_t)lround(u_v / 0.0005);
    if (mlv_rig_init(&rig, &board, &set)) {
        report_line(&report, "invalid settings");
        return 1;
    }
    report_line(&report, "up");
    next = clock_us() + set.tick_us;
    for (;;) {
        size_t n = link_rx(buf, sizeof buf);
        uint32_t now;
        if (n) {
            mlv_rig_rx(&rig, buf, n);
            if (!started && rig.commanded) {
                t_plant_us = clock_us();
                started = 1;
            }
        }
        now = clock_us();
        if ((int32_t)(now - next) >= 0) {
            mlv_latency_add(&tick_late, now - next);
            mlv_rig_tick(&rig);
            next += set.tick_us;
            if ((int32_t)(now - next) > 10 * (int32_t)set.tick_us) {
                next = now + set.tick_us; /* far behind (the emulator stalled): resynchronise */
            }
        }
        report_poll(&report);
        link_pump();
        sleep_until(next);
    }
}
