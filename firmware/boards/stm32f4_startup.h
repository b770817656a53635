/*
 * Start-up of the STM32F4 images (the board and the QEMU image): the vector table, the
 * reset handler (FPU on, .data copied, .bss zeroed, then main) and the handlers a port
 * may define. Every handler a port does not define is default_handler, which spins: the
 * watchdog then resets the chip.
 */
#ifndef CIP_STM32F4_STARTUP_H
#define CIP_STM32F4_STARTUP_H

void reset_handler(void);
void default_handler(void);
void hard_fault_handler(void);
void SysTick_Handler(void);
void TIM2_IRQHandler(void);
void TIM3_IRQHandler(void);
void TIM5_IRQHandler(void);
void USART1_IRQHandler(void);
void USART2_IRQHandler(void);

int main(void);

#endif
