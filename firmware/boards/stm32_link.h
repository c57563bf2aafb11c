/*
 * What both STM32 boards (QEMU's netduinoplus2 and the Nucleo-F446RE) run from the same
 * source: the host link on USART1 (PA9 TX, PA10 RX, 8N1, no flow control) with an
 * interrupt-driven receive into a ring and a transmit queue the main loop pumps, the
 * 32-bit TIM2 counting microseconds (the core's now_us), a text line on any USART, and the
 * start-up code's vector table (startup.c).
 *
 * Receive: USART1_IRQHandler moves each byte into a 256-byte ring (the only thing it does);
 * the main loop takes them out with link_rx() and gives them to mlv_rig_rx(), so rx and
 * tick never preempt each other (mlv_rig.h). Transmit, on the link and on the text USART:
 * link_tx() and text_write() queue what they are given whole or drop it (counted) when the
 * queue lacks room; they never wait for the line. link_pump() writes queued bytes of both
 * while the USARTs' data registers are empty; call it from the main loop (a frame of 19
 * bytes takes 190 us at 1 Mbaud, a text line 8 ms at 115200 baud).
 */
#ifndef STM32_LINK_H
#define STM32_LINK_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint32_t rx_overrun; /* bytes the USART lost before the interrupt read them */
    uint32_t rx_dropped; /* bytes lost because the ring was full */
    uint32_t tx_dropped; /* frames dropped because the queue was full */
} link_counters_t;

/* USART1 at baud from its bus clock pclk_hz, receive interrupt on. GPIOA's and USART1's
 * clocks must be on (RCC). */
void link_init(uint32_t pclk_hz, uint32_t baud);
/* Up to cap received bytes into buf; the number taken. */
size_t link_rx(uint8_t *buf, size_t cap);
/* 1 if no received byte waits. */
int link_rx_empty(void);
/* Queue one frame (the board's mlv_board_t.tx); dropped whole if it does not fit. */
void link_tx(const uint8_t *buf, size_t n);
/* Write queued bytes (the link's and the text's) while the transmitters have room. */
void link_pump(void);
const link_counters_t *link_counters(void);

/* TIM2 free-running at 1 MHz from its input clock tim_clk_hz (32 bit, wraps). */
void clock_us_init(uint32_t tim_clk_hz);
uint32_t clock_us(void);

/* Text on a USART other than the link: enable it at baud (TX and RX); queue a string
 * (512 bytes of queue); the received byte, or -1 if none (polled). */
void text_init(uint32_t usart_base, uint32_t pclk_hz, uint32_t baud);
void text_write(const char *s);
int text_getc(void);
/* Append the decimal v to the NUL-terminated string at dst (cap bytes in all). */
void text_append_u32(char *dst, size_t cap, uint32_t v);
void text_append(char *dst, size_t cap, const char *s);

#endif
