/*
 * Start-up code of both STM32F4 boards: the vector table (placed at the start of flash by
 * stm32f4.ld), the reset handler (FPU on, .data copied from flash, .bss zeroed, then
 * main) and weak handlers a board overrides. An unexpected exception spins in
 * Default_Handler: on the Nucleo the independent watchdog then resets the MCU.
 */
#include <stdint.h>

#include "stm32f4.h"

/* Linker symbols (stm32f4.ld). The stack top is declared as a function so that the vector
 * table, an array of handlers, holds it without a cast between object and function. */
extern void _estack(void);
extern uint32_t _sidata[], _sdata[], _edata[], _sbss[], _ebss[];

int main(void);
void Reset_Handler(void);
void Default_Handler(void);
void NMI_Handler(void) __attribute__((weak, alias("Default_Handler")));
void HardFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void SysTick_Handler(void) __attribute__((weak, alias("Default_Handler")));
void USART1_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void TIM6_DAC_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));

#define N_IRQ 97u /* the F446's; the F405 has 82 */

typedef void (*vector_t)(void);

__attribute__((section(".isr_vector"), used)) const vector_t vectors[16u + N_IRQ] = {
    [0] = _estack,
    [1] = Reset_Handler,
    [2] = NMI_Handler,
    [3] = HardFault_Handler,
    [4] = Default_Handler, /* MemManage */
    [5] = Default_Handler, /* BusFault */
    [6] = Default_Handler, /* UsageFault */
    [11] = Default_Handler, /* SVCall */
    [12] = Default_Handler, /* DebugMon */
    [14] = Default_Handler, /* PendSV */
    [15] = SysTick_Handler,
    [16u + IRQ_USART1] = USART1_IRQHandler,
    [16u + IRQ_TIM6_DAC] = TIM6_DAC_IRQHandler,
};

void Default_Handler(void)
{
    for (;;) {
    }
}

void Reset_Handler(void)
{
    uint32_t *src = _sidata, *dst = _sdata;
    SCB_CPACR |= 0xFu << 20; /* CP10, CP11: full access to the FPU */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    while (dst < _edata) {
        *dst++ = *src++;
    }
    for (dst = _sbss; dst < _ebss; dst++) {
        *dst = 0u;
    }
    (void)main();
    Default_Handler();
}
