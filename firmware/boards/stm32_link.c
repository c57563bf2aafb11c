/* The host link on USART1, the TIM2 microsecond clock, text lines (see stm32_link.h). */
#include "stm32_link.h"

#include "stm32f4.h"

#define RX_RING 256u /* a power of two: the uint8_t indices wrap with it */

typedef struct {
    uint32_t usart_base;
    uint8_t *buf;
    uint16_t mask; /* size - 1, a power of two */
    uint16_t head, tail; /* main loop only */
    uint32_t dropped;
} txq_t;

static volatile uint8_t rx_ring[RX_RING];
static volatile uint8_t rx_head, rx_tail; /* the interrupt writes head, the main loop tail */
static uint8_t link_buf[256], text_buf[512];
static txq_t link_q = {USART1_BASE, link_buf, sizeof link_buf - 1u, 0, 0, 0};
static txq_t text_q = {0u, text_buf, sizeof text_buf - 1u, 0, 0, 0};
static volatile link_counters_t counters;

/* Queue n bytes whole, or drop them (counted) if they do not fit. */
static void txq_put(txq_t *q, const uint8_t *data, size_t n)
{
    size_t used = (uint16_t)(q->head - q->tail) & q->mask, i;
    if (q->usart_base == 0u || n > (size_t)q->mask - used) {
        q->dropped++;
        return;
    }
    for (i = 0; i < n; i++) {
        q->buf[q->head] = data[i];
        q->head = (uint16_t)((q->head + 1u) & q->mask);
    }
}

static void txq_pump(txq_t *q)
{
    while (q->tail != q->head && (USART_SR(q->usart_base) & USART_SR_TXE)) {
        USART_DR(q->usart_base) = q->buf[q->tail];
        q->tail = (uint16_t)((q->tail + 1u) & q->mask);
    }
}

static uint32_t brr(uint32_t pclk_hz, uint32_t baud)
{
    /* 16x oversampling: BRR = USARTDIV * 16 = pclk / baud (90 MHz / 1 Mbaud: 90, exact) */
    return (pclk_hz + baud / 2u) / baud;
}

void link_init(uint32_t pclk_hz, uint32_t baud)
{
    /* PA9 TX, PA10 RX: alternate function 7, a pull-up on RX (idle high, no cable) */
    GPIOA_MODER = (GPIOA_MODER & ~(0xFu << 18)) | (0xAu << 18);
    GPIOA_AFRH = (GPIOA_AFRH & ~(0xFFu << 4)) | (0x77u << 4);
    GPIOA_PUPDR = (GPIOA_PUPDR & ~(0x3u << 20)) | (0x1u << 20);
    USART_BRR(USART1_BASE) = brr(pclk_hz, baud);
    USART_CR1(USART1_BASE) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    nvic_enable(IRQ_USART1);
}

void USART1_IRQHandler(void);
void USART1_IRQHandler(void)
{
    uint32_t sr = USART_SR(USART1_BASE);
    uint8_t byte = (uint8_t)USART_DR(USART1_BASE); /* SR then DR: also clears an overrun */
    uint8_t next = (uint8_t)(rx_head + 1u);
    if (sr & USART_SR_ORE) {
        counters.rx_overrun++;
    }
    if (!(sr & USART_SR_RXNE)) {
        return;
    }
    if (next == rx_tail) {
        counters.rx_dropped++;
        return;
    }
    rx_ring[rx_head] = byte;
    rx_head = next;
}

size_t link_rx(uint8_t *buf, size_t cap)
{
    size_t n = 0;
    while (n < cap && rx_tail != rx_head) {
        buf[n++] = rx_ring[rx_tail];
        rx_tail = (uint8_t)(rx_tail + 1u);
    }
    return n;
}

int link_rx_empty(void) { return rx_tail == rx_head; }

void link_tx(const uint8_t *buf, size_t n)
{
    txq_put(&link_q, buf, n);
    txq_pump(&link_q);
}

void link_pump(void)
{
    txq_pump(&link_q);
    if (text_q.usart_base != 0u) {
        txq_pump(&text_q);
    }
}

const link_counters_t *link_counters(void)
{
    counters.tx_dropped = link_q.dropped;
    return (const link_counters_t *)&counters;
}

void clock_us_init(uint32_t tim_clk_hz)
{
    TIM_PSC(TIM2_BASE) = tim_clk_hz / 1000000u - 1u;
    TIM_ARR(TIM2_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM2_BASE) = 1u; /* UG: load the prescaler, counter to 0 */
    TIM_CR1(TIM2_BASE) = 1u; /* CEN */
}

uint32_t clock_us(void) { return TIM_CNT(TIM2_BASE); }

void text_init(uint32_t usart_base, uint32_t pclk_hz, uint32_t baud)
{
    USART_BRR(usart_base) = brr(pclk_hz, baud);
    USART_CR1(usart_base) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE;
    text_q.usart_base = usart_base;
}

void text_write(const char *s)
{
    size_t n = 0;
    while (s[n]) {
        n++;
    }
    txq_put(&text_q, (const uint8_t *)s, n);
    txq_pump(&text_q);
}

int text_getc(void)
{
    if (text_q.usart_base == 0u || !(USART_SR(text_q.usart_base) & USART_SR_RXNE)) {
        return -1;
    }
    return (int)(USART_DR(text_q.usart_base) & 0xFFu);
}

void text_append(char *dst, size_t cap, const char *s)
{
    size_t n = 0;
    while (n < cap && dst[n]) {
        n++;
    }
    while (*s && n + 1u < cap) {
        dst[n++] = *s++;
    }
    if (n < cap) {
        dst[n] = '\0';
    }
}

void text_append_u32(char *dst, size_t cap, uint32_t v)
{
    char digits[11];
    size_t i = sizeof digits - 1u;
    digits[i] = '\0';
    do {
        digits[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    text_append(dst, cap, &digits[i]);
}
