/*
 * The firmware on an ST Nucleo-F446RE: the design of firmware/PORTING.md, register level.
 * The core (src/) unchanged; the host link on USART1 at 1 Mbaud and the TIM2 microsecond
 * clock from stm32_link.c and the text lines from rig_report.c (the code QEMU's
 * netduinoplus2 board runs); here in addition:
 *  - clocks: HSE 8 MHz from the ST-LINK's MCO (bypass) -> PLL 180 MHz (over-drive on),
 *    APB1 45 MHz (its timers 90 MHz), APB2 90 MHz (USART1: 90 MHz / 1 Mbaud, exact);
 *  - the tick: TIM6's update interrupt at 1 kHz only counts; rx and tick run in the main
 *    loop, which spins (a COMMAND is applied within microseconds of its last byte);
 *  - the sensor: ADC1 IN0 (PA0) converting continuously (144-cycle sampling at 22.5 MHz,
 *    6.9 us each), DMA2 stream 0 writing the last 16 results round a buffer; a sample is
 *    their mean, converted with the front end's two-point calibration; an ADC overrun is
 *    MLV_ADC_FAULT (and restarts the conversions);
 *  - the coil: DAC channel 1 (PA4, output buffer on) into the difference amplifier;
 *  - the independent watchdog: about 20 ms, refreshed after each tick, so that a hung loop
 *    or a dead tick resets the MCU (and the DAC node's pull-down holds the coil off until
 *    the firmware runs again: PORTING.md, "Reset safety");
 *  - USART2 (PA2/PA3, the ST-LINK's virtual COM port, 115200 baud): the text lines.
 */
#include "mlv_rig.h"
#include "rig_report.h"
#include "stm32_link.h"
#include "stm32f4.h"

#define PCLK1_HZ 45000000u
#define PCLK2_HZ 90000000u
#define TIMCLK1_HZ 90000000u /* APB1 timers: twice PCLK1, as its prescaler is not 1 */
#define ADC_AVG 16u

/* Front end (PORTING.md, "Level shifting"), nominal: V_adc = 1.650 V - 0.165 y, 12 bits on
 * 3.3 V. Replace with the two-point calibration (the sums of 16 codes at -5 V and +5 V). */
#define CAL_SUM_AT_0V 32760 /* 16 x 2047.5 */
/* y in 0.5 mV per 16 codes: 3.3 V / 4095 / 0.165 / 0.5 mV / 16 = 0.6105 ~ 625 / 1024 */
#define CAL_NUM 625
#define CAL_SHIFT 10
/* DAC code = (u_lsb + 11000) * 0.19389 ~ 397 / 2048: u = 3.2 V_dac - 5.5 V, 12 bits on 3.3 V */
#define DAC_OFFSET_LSB 11000
#define DAC_NUM 397
#define DAC_SHIFT 11

static mlv_rig_t rig;
static volatile uint16_t adc_buf[ADC_AVG];
static volatile uint32_t ticks_pending;

static void clocks_init(void)
{
    RCC_APB1ENR |= 1u << 28;                   /* PWREN */
    PWR_CR |= 3u << 14;                        /* VOS: scale 1 */
    RCC_CR |= (1u << 18) | (1u << 16);         /* HSEBYP, HSEON */
    while (!(RCC_CR & (1u << 17))) {           /* HSERDY */
    }
    /* PLLM 4 (2 MHz), PLLN 180 (360 MHz), PLLP 2 (180 MHz), source HSE, PLLQ 8, PLLR 2 */
    RCC_PLLCFGR = 4u | (180u << 6) | (0u << 16) | (1u << 22) | (8u << 24) | (2u << 28);
    RCC_CR |= 1u << 24;                        /* PLLON */
    while (!(RCC_CR & (1u << 25))) {           /* PLLRDY */
    }
    PWR_CR |= 1u << 16;                        /* ODEN: over-drive, needed above 168 MHz */
    while (!(PWR_CSR & (1u << 16))) {
    }
    PWR_CR |= 1u << 17;                        /* ODSWEN */
    while (!(PWR_CSR & (1u << 17))) {
    }
    FLASH_ACR = 5u | (1u << 8) | (1u << 9) | (1u << 10); /* 5 wait states, prefetch, caches */
    RCC_CFGR = (5u << 10) | (4u << 13) | 2u;   /* APB1 /4, APB2 /2, SYSCLK = PLL */
    while (((RCC_CFGR >> 2) & 3u) != 2u) {
    }
    RCC_AHB1ENR |= (1u << 0) | (1u << 22);                            /* GPIOA, DMA2 */
    RCC_APB1ENR |= (1u << 0) | (1u << 4) | (1u << 17) | (1u << 29);   /* TIM2, TIM6, USART2, DAC */
    RCC_APB2ENR |= (1u << 4) | (1u << 8);                             /* USART1, ADC1 */
}

static void adc_start(void)
{
    ADC1_CR2 = 0u;
    DMA2_S0CR = 0u;
    while (DMA2_S0CR & 1u) {
    }
    REG(0x40026408u) = 0x3Du;                  /* DMA2_LIFCR: clear stream 0's flags */
    DMA2_S0PAR = ADC1_DR_ADDR;
    DMA2_S0M0AR = (uint32_t)(uintptr_t)adc_buf;
    DMA2_S0NDTR = ADC_AVG;
    /* channel 0, 16-bit both sides, memory increment, circular, peripheral to memory, on */
    DMA2_S0CR = (1u << 13) | (1u << 11) | (1u << 10) | (1u << 8) | 1u;
    ADC1_SR = 0u;
    ADC1_CR2 = 1u | (1u << 1) | (1u << 8) | (1u << 9); /* ADON, CONT, DMA, DDS */
    for (volatile int i = 0; i < 1000; i++) {  /* t_STAB: 3 us */
    }
    ADC1_CR2 |= 1u << 30;                      /* SWSTART */
}

static void analog_init(void)
{
    GPIOA_MODER |= (3u << 0) | (3u << 8);      /* PA0, PA4: analog */
    ADC_CCR = 1u << 16;                        /* ADCPRE: PCLK2 / 4 = 22.5 MHz */
    ADC1_SMPR2 = 6u;                           /* channel 0: 144 cycles */
    ADC1_SQR1 = 0u;                            /* one conversion ... */
    ADC1_SQR3 = 0u;                            /* ... of IN0 */
    adc_start();
    DAC_CR = 1u;                               /* EN1, output buffer on; DHR 0: u = -5.5 V */
}

static int32_t adc_read(void *ctx)
{
    uint32_t sum = 0, i;
    (void)ctx;
    if (ADC1_SR & (1u << 5)) {                 /* OVR: the DMA lost a conversion */
        adc_start();
        return MLV_ADC_FAULT;
    }
    for (i = 0; i < ADC_AVG; i++) {
        sum += adc_buf[i];
    }
    return ((CAL_SUM_AT_0V - (int32_t)sum) * CAL_NUM) >> CAL_SHIFT;
}

static void dac_write(void *ctx, int32_t u_lsb)
{
    int32_t code = ((u_lsb + DAC_OFFSET_LSB) * DAC_NUM) >> DAC_SHIFT;
    (void)ctx;
    DAC_DHR12R1 = (uint32_t)(code < 0 ? 0 : code > 4095 ? 4095 : code);
}

void TIM6_DAC_IRQHandler(void);
void TIM6_DAC_IRQHandler(void)
{
    TIM_SR(TIM6_BASE) = 0u;
    ticks_pending++;
}

static void tick_init(uint32_t tick_us)
{
    TIM_PSC(TIM6_BASE) = TIMCLK1_HZ / 1000000u - 1u;
    TIM_ARR(TIM6_BASE) = tick_us - 1u;
    TIM_CR1(TIM6_BASE) = 1u << 2;              /* URS: only an overflow interrupts */
    TIM_EGR(TIM6_BASE) = 1u;                   /* load the prescaler */
    TIM_DIER(TIM6_BASE) = 1u;                  /* UIE */
    TIM_CR1(TIM6_BASE) |= 1u;                  /* CEN */
    nvic_enable(IRQ_TIM6_DAC);
}

static void iwdg_init(void)
{
    DBGMCU_APB1_FZ |= 1u << 12;                /* stopped while a debugger halts the core */
    IWDG_KR = 0xCCCCu;                         /* start (turns the LSI on) */
    IWDG_KR = 0x5555u;                         /* unlock PR and RLR */
    IWDG_PR = 0u;                              /* LSI 32 kHz / 4 */
    IWDG_RLR = 160u;                           /* 20 ms (12 to 38 ms over the LSI's spread) */
    while (IWDG_SR & 3u) {
    }
    IWDG_KR = 0xAAAAu;
}

int main(void)
{
    rig_report_t report = {"fw-nucleo", &rig, NULL, 0};
    mlv_board_t board = {adc_read, dac_write, board_tx, board_now_us, board_on_trip, &report};
    mlv_settings_t set;
    uint8_t buf[64];

    clocks_init();
    analog_init();                             /* the DAC first: the coil off while we start */
    clock_us_init(TIMCLK1_HZ);
    link_init(PCLK2_HZ, 1000000u);
    GPIOA_MODER = (GPIOA_MODER & ~(0xFu << 4)) | (0xAu << 4); /* PA2 TX, PA3 RX: AF7 */
    GPIOA_AFRL = (GPIOA_AFRL & ~(0xFFu << 8)) | (0x77u << 8);
    text_init(USART2_BASE, PCLK1_HZ, 115200u);
    mlv_settings_default(&set);                /* boots at the safe -3 V */
    if (mlv_rig_init(&rig, &board, &set)) {
        report_line(&report, "invalid settings");
        for (;;) {
        }
    }
    tick_init(set.tick_us);
    iwdg_init();
    report_line(&report, "up");
    for (;;) {
        size_t n = link_rx(buf, sizeof buf);
        if (n) {
            mlv_rig_rx(&rig, buf, n);
        }
        if (ticks_pending) {
            irq_disable();
            ticks_pending--;
            irq_enable();
            mlv_rig_tick(&rig);
            IWDG_KR = 0xAAAAu;
        }
        link_pump();
        report_poll(&report);
    }
}
