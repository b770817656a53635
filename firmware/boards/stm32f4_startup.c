#include <stdint.h>

#include "stm32f4_regs.h"
#include "stm32f4_startup.h"

/* Symbols of stm32f4.ld. */
extern uint32_t _estack, _sidata, _sdata, _edata, _sbss, _ebss;

typedef void (*handler_t)(void);

/* The handlers a port does not define run default_handler. */
void hard_fault_handler(void) __attribute__((weak, alias("default_handler")));
void SysTick_Handler(void) __attribute__((weak, alias("default_handler")));
void TIM2_IRQHandler(void) __attribute__((weak, alias("default_handler")));
void TIM3_IRQHandler(void) __attribute__((weak, alias("default_handler")));
void TIM5_IRQHandler(void) __attribute__((weak, alias("default_handler")));
void USART1_IRQHandler(void) __attribute__((weak, alias("default_handler")));
void USART2_IRQHandler(void) __attribute__((weak, alias("default_handler")));

void default_handler(void)
{
    for (;;) {
    }
}

#define D default_handler
#define D4 D, D, D, D
#define D8 D4, D4

/* ARMv7-M B1.5.3: word 0 the initial stack pointer, then the exceptions 1-15, then the
 * IRQs. 97 IRQs cover the F446 (RM0390 Table 38, the last is FMPI2C1_ER, 96); the F405
 * has 82 and QEMU's model 96. */
typedef struct {
    const uint32_t *initial_sp;
    handler_t exceptions[15];
    handler_t irq[97];
} vector_table_t;

__attribute__((section(".isr_vector"), used)) const vector_table_t vector_table = {
    &_estack,
    {reset_handler, D /* NMI */, hard_fault_handler, D /* MemManage */, D /* BusFault */,
     D /* UsageFault */, 0, 0, 0, 0, D /* SVCall */, D /* DebugMon */, 0, D /* PendSV */,
     SysTick_Handler},
    {D8, D8, D8,                                             /* 0-23 */
     D4,                                                     /* 24-27 */
     TIM2_IRQHandler, TIM3_IRQHandler, D, D,                 /* 28-31 */
     D4,                                                     /* 32-35 */
     D, USART1_IRQHandler, USART2_IRQHandler, D,             /* 36-39 */
     D8,                                                     /* 40-47 */
     D, D, TIM5_IRQHandler, D,                               /* 48-51 */
     D4, D8, D8, D8, D8, D8,                                 /* 52-95 */
     D},                                                     /* 96 */
};

void reset_handler(void)
{
    /* The FPU first (ARMv7-M B3.2.20): the images are built for the hard-float ABI. */
    SCB_CPACR |= 0xFu << 20;
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    const uint32_t *src = &_sidata;
    for (uint32_t *dst = &_sdata; dst < &_edata;)
        *dst++ = *src++;
    for (uint32_t *dst = &_sbss; dst < &_ebss;)
        *dst++ = 0;
    (void)main();
    for (;;) {
    }
}
