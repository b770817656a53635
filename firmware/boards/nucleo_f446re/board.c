/*
 * The firmware on a NUCLEO-F446RE (STM32F446RE, Cortex-M4F): hal.h on the chip's
 * peripherals, and the main loop that calls cip_fw_poll as fast as it can.
 *
 * Pins (Arduino header name in brackets; docs/board.md has the wiring):
 *   PA0 [A0], PA1 [A1]   TIM2_CH1/CH2 (AF1)  cart encoder A/B, 32-bit counter
 *   PA6 [D12], PA7 [D11] TIM3_CH1/CH2 (AF2)  pendulum encoder A/B, 16-bit counter
 *   PA8 [D7]             TIM1_CH1 (AF1)      STEP, active high
 *   PA9 [D8]             output              DIR, high = positive (towards END_STOP_POS)
 *   PA10 [D2]            output              ENABLE, active low (driver off while high)
 *   PC7 [D9], PB6 [D10]  inputs, pull-up     END_STOP_NEG, END_STOP_POS: normally
 *                                            closed to GND, high = active (or a broken wire)
 *   PB10 [D6]            input, pull-up      driver fault, low = fault (open drain)
 *   PA2, PA3             USART2 TX/RX (AF7)  ST-LINK virtual COM port, 2 Mbaud 8N1
 *
 * Clocks (RM0390 6.2): the ST-LINK's 8 MHz MCO on OSC_IN (HSE bypass), PLL M = 4
 * (2 MHz into the VCO), N = 180 (VCO 360 MHz), P = 2: SYSCLK = HCLK = 180 MHz;
 * APB1 = 45 MHz (timers 90 MHz), APB2 = 90 MHz (timers 180 MHz). Over-drive is needed
 * above 168 MHz (RM0390 5.1.4), flash 5 wait states at 150-180 MHz and 2.7-3.6 V
 * (RM0390 3.4.1, Table 5). USART2 runs on APB1: 45 MHz / 16 / 2 Mbaud = 1.40625 is not
 * a multiple of 1/16, so the rate is 45 MHz / 23 = 1.9565 Mbaud (-2.2 %, within the
 * receivers' tolerance of RM0390 25.4.5); build with -DSYSCLK_MHZ=176 for an exact
 * 2 Mbaud at 176 MHz.
 *
 * Time: TIM5, 32 bits at 1 MHz, is hal_time_us. Steps: TIM1 in one-pulse mode with its
 * repetition counter emits the pulses of a tick as one burst, started by a TIM5 compare
 * interrupt STEP_PHASE_US after each tick's t_k, so that bursts tile the ticks whatever
 * the tick's own run time. SysTick (1 kHz) debounces the switches and the fault input.
 * The IWDG resets the chip when the loop stops refreshing it for about 100 ms.
 */
#include <stdint.h>
#include <string.h>

#include "../../core/cip_firmware.h"
#include "../../hal.h"
#include "../stm32f4_regs.h"
#include "../stm32f4_startup.h"
#include "../stm32f4_usart.h"

#ifndef SYSCLK_MHZ
#define SYSCLK_MHZ 180u
#endif
#define PLL_M 4u                    /* 2 MHz VCO input (RM0390 6.3.2: 1-2 MHz) */
#define PLL_N (SYSCLK_MHZ)          /* VCO = 2 MHz x N; 360 MHz (100-432 MHz) */
#define PLL_Q 8u                    /* 48 MHz domain unused; Q must be 2-15 */
#define PLL_R 2u
#define APB1_HZ (SYSCLK_MHZ * 1000000u / 4u)
#define APB1_TIMER_HZ (2u * APB1_HZ) /* x2 when the APB1 prescaler is not 1 (6.2) */
#define APB2_TIMER_HZ (SYSCLK_MHZ * 1000000u)
#define BAUD 2000000u

#define LATE_AFTER_US 100u
#define STEP_PHASE_US 100u  /* burst start after t_k */
#define STEP_WINDOW_US 990u /* a burst ends this long after its start, at most */
#define STEP_PULSE_NS 2000u /* high time of a STEP pulse (drivers need 1-2 us) */
#define DIR_SETUP_US 5u     /* DIR stable before the first STEP edge */
#define MAX_BURST 256u      /* TIM1_RCR is 8 bits (RM0390 16.4.13) */
#define DEBOUNCE_MS 3u      /* samples in a row that change a debounced input */
#define ENABLE_ACTIVE_LOW 1

/* pins */
#define STEP_PORT GPIOA
#define STEP_PIN 8u
#define DIR_PORT GPIOA
#define DIR_PIN 9u
#define ENABLE_PORT GPIOA
#define ENABLE_PIN 10u
#define END_NEG_PORT GPIOC
#define END_NEG_PIN 7u
#define END_POS_PORT GPIOB
#define END_POS_PIN 6u
#define FAULT_PORT GPIOB
#define FAULT_PIN 10u

static cip_fw_t fw;
static cip_board_t board;
static usart_port_t link;

/* ---- clocks, RM0390 5.1.4 and 6.3 ----------------------------------------------------- */

static void clock_init(void)
{
    RCC->APB1ENR |= RCC_APB1ENR_PWR;
    (void)RCC->APB1ENR; /* the clock is on two cycles after the write (RM0390 6.3.13) */
    PWR->CR |= PWR_CR_VOS_SCALE1;

    RCC->CR |= RCC_CR_HSEBYP; /* HSEBYP before HSEON (6.3.1) */
    RCC->CR |= RCC_CR_HSEON;
    while (!(RCC->CR & RCC_CR_HSERDY)) {
    }
    /* PLLP = 00: P = 2 (6.3.2) */
    RCC->PLLCFGR = PLL_M | PLL_N << 6 | RCC_PLLCFGR_SRC_HSE | PLL_Q << 24 | PLL_R << 28;
    RCC->CR |= RCC_CR_PLLON;

    /* Over-drive (5.1.4 steps 3-5) while the PLL locks. */
    PWR->CR |= PWR_CR_ODEN;
    while (!(PWR->CSR & PWR_CSR_ODRDY)) {
    }
    PWR->CR |= PWR_CR_ODSWEN;
    while (!(PWR->CSR & PWR_CSR_ODSWRDY)) {
    }

    /* Wait states before the faster clock (3.4.1), then the prescalers. */
    FLASH->ACR = 5u | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    while ((FLASH->ACR & 0xFu) != 5u) {
    }
    RCC->CFGR = RCC_CFGR_PPRE1_DIV4 | RCC_CFGR_PPRE2_DIV2; /* HPRE = 1 */

    while (!(RCC->CR & RCC_CR_PLLRDY)) {
    }
    while (!(PWR->CSR & PWR_CSR_VOSRDY)) {
    }
    RCC->CFGR |= RCC_CFGR_SW_PLL;
    while ((RCC->CFGR & RCC_CFGR_SWS_MASK) != RCC_CFGR_SWS_PLL) {
    }
}

/* ---- the watchdog, RM0390 19.3 -------------------------------------------------------- */

static void watchdog_start(void)
{
    /* LSI (17-47 kHz, 32 kHz typical) / 8 = 4 kHz; 400 counts: 100 ms (68-188 ms). Started
     * first, so that a clock set-up that hangs (no HSE) resets too. */
    IWDG->KR = 0xCCCCu;
    IWDG->KR = 0x5555u;
    IWDG->PR = 1u;
    IWDG->RLR = 400u;
    while (IWDG->SR != 0) {
    }
    IWDG->KR = 0xAAAAu;
}

void hal_watchdog_kick(void)
{
    IWDG->KR = 0xAAAAu;
}

/* ---- pins ----------------------------------------------------------------------------- */

static void driver_line(int on)
{
    gpio_write(ENABLE_PORT, ENABLE_PIN, ENABLE_ACTIVE_LOW ? !on : on);
}

static void pins_init(void)
{
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIOA | RCC_AHB1ENR_GPIOB | RCC_AHB1ENR_GPIOC;
    (void)RCC->AHB1ENR;
    /* ENABLE: the disabled level in ODR before the pin becomes an output; from reset to
     * here it floats, so the board needs a pull resistor to the disabled level. */
    driver_line(0);
    gpio_mode(ENABLE_PORT, ENABLE_PIN, 1u, 0u);
    gpio_write(DIR_PORT, DIR_PIN, 0);
    gpio_mode(DIR_PORT, DIR_PIN, 1u, 0u);
    gpio_speed_high(STEP_PORT, STEP_PIN);
    gpio_mode(STEP_PORT, STEP_PIN, 2u, 1u); /* TIM1_CH1 */
    /* encoders, pulled up for open-collector outputs */
    gpio_pullup(GPIOA, 0u);
    gpio_pullup(GPIOA, 1u);
    gpio_pullup(GPIOA, 6u);
    gpio_pullup(GPIOA, 7u);
    gpio_mode(GPIOA, 0u, 2u, 1u); /* TIM2_CH1 */
    gpio_mode(GPIOA, 1u, 2u, 1u); /* TIM2_CH2 */
    gpio_mode(GPIOA, 6u, 2u, 2u); /* TIM3_CH1 */
    gpio_mode(GPIOA, 7u, 2u, 2u); /* TIM3_CH2 */
    /* switches and fault */
    gpio_pullup(END_NEG_PORT, END_NEG_PIN);
    gpio_pullup(END_POS_PORT, END_POS_PIN);
    gpio_pullup(FAULT_PORT, FAULT_PIN);
    gpio_mode(END_NEG_PORT, END_NEG_PIN, 0u, 0u);
    gpio_mode(END_POS_PORT, END_POS_PIN, 0u, 0u);
    gpio_mode(FAULT_PORT, FAULT_PIN, 0u, 0u);
    /* USART2 */
    gpio_mode(GPIOA, 2u, 2u, 7u);
    gpio_mode(GPIOA, 3u, 2u, 7u);
    gpio_pullup(GPIOA, 3u);
}

/* ---- inputs, debounced in SysTick ----------------------------------------------------- */

typedef struct {
    uint8_t state; /* debounced: 1 active */
    uint8_t run;   /* samples in a row that differ from state */
} debounce_t;

static volatile debounce_t end_neg, end_pos, fault;

static void debounce(volatile debounce_t *d, int active)
{
    if ((uint8_t)active == d->state) {
        d->run = 0;
    } else if (++d->run >= DEBOUNCE_MS) {
        d->state = (uint8_t)active;
        d->run = 0;
    }
}

void SysTick_Handler(void)
{
    debounce(&end_neg, gpio_read(END_NEG_PORT, END_NEG_PIN));
    debounce(&end_pos, gpio_read(END_POS_PORT, END_POS_PIN));
    debounce(&fault, !gpio_read(FAULT_PORT, FAULT_PIN));
}

int hal_end_stop_neg(void)
{
    return end_neg.state;
}

int hal_end_stop_pos(void)
{
    return end_pos.state;
}

int hal_driver_fault(void)
{
    return fault.state;
}

/* ---- time and encoders, RM0390 17.3.16 (encoder interface mode) ------------------------ */

static void timers_init(void)
{
    RCC->APB1ENR |= RCC_APB1ENR_TIM2 | RCC_APB1ENR_TIM3 | RCC_APB1ENR_TIM5;
    RCC->APB2ENR |= RCC_APB2ENR_TIM1;
    (void)RCC->APB2ENR;

    /* TIM5: free-running us. PSC is loaded at the update event UG forces (17.3.1). */
    TIM5->PSC = APB1_TIMER_HZ / 1000000u - 1u;
    TIM5->ARR = 0xFFFFFFFFu;
    TIM5->EGR = TIM_EGR_UG;
    TIM5->CR1 = TIM_CR1_CEN;

    /* TIM2 (32-bit) and TIM3 (16-bit): encoder mode 3, x4 (SMS = 011), TI1 and TI2
     * as inputs (CC1S = CC2S = 01), filter fCK_INT N = 8 (ICxF = 0011: 89 ns at 90 MHz),
     * both polarities non-inverted. */
    tim_t *const encoders[2] = {TIM2, TIM3};
    for (unsigned i = 0; i < 2; i++) {
        tim_t *t = encoders[i];
        t->CCMR1 = 1u << 0 | 3u << 4 | 1u << 8 | 3u << 12;
        t->CCER = 0;
        t->SMCR = 3u;
        t->ARR = i == 0 ? 0xFFFFFFFFu : 0xFFFFu;
        t->CNT = 0;
        t->CR1 = TIM_CR1_CEN;
    }

    /* TIM1 CH1: PWM mode 2 (OC1M = 111: high from CCR1 to ARR), preload on (OC1PE);
     * one-pulse mode stops the counter at the update event after RCR + 1 periods
     * (16.3.15); MOE connects the output (16.4.18). Idle: the counter stopped at 0, the
     * output low. */
    TIM1->CR1 = TIM_CR1_OPM | TIM_CR1_ARPE | TIM_CR1_URS;
    TIM1->CCMR1 = 7u << 4 | 1u << 3;
    TIM1->CCER = 1u << 0;
    TIM1->ARR = 0xFFFFu;
    TIM1->CCR[0] = 0xFFFFu;
    TIM1->BDTR = TIM_BDTR_MOE;
    TIM1->EGR = TIM_EGR_UG;

    /* SysTick: 1 kHz on the core clock (ARMv7-M B3.3). */
    SYSTICK->LOAD = SYSCLK_MHZ * 1000u - 1u;
    SYSTICK->VAL = 0;
    SYSTICK->CTRL = SYSTICK_CTRL_ENABLE | SYSTICK_CTRL_TICKINT | SYSTICK_CTRL_CLKSOURCE;
}

uint32_t hal_time_us(void)
{
    return TIM5->CNT;
}

uint32_t hal_encoder_read(hal_encoder_t which)
{
    return which == HAL_ENCODER_CART ? TIM2->CNT : TIM3->CNT & 0xFFFFu;
}

unsigned hal_encoder_bits(hal_encoder_t which)
{
    return which == HAL_ENCODER_CART ? 32u : 16u;
}

/* ---- steps ---------------------------------------------------------------------------- */

/* Steps asked for but not yet issued, signed (direction). The tick adds to it; the burst
 * interrupt takes up to MAX_BURST of it, so every step asked for is issued exactly once
 * even when a tick's outputs come after its burst slot (they go out one tick later). */
static volatile int32_t steps_owed;
static int dir_positive = 0;

static void burst_start(uint32_t n, int positive)
{
    uint32_t window = STEP_WINDOW_US * (APB2_TIMER_HZ / 1000000u); /* timer counts */
    uint32_t period = window / n;
    uint32_t psc = period / 65536u + 1u; /* ARR + 1 <= 65536 */
    uint32_t arr1 = period / psc;
    uint32_t high = STEP_PULSE_NS * (APB2_TIMER_HZ / 1000000u) / 1000u / psc;
    if (high > arr1 / 2u)
        high = arr1 / 2u;
    if (positive != dir_positive) {
        /* The first edge comes (arr1 - high) * psc counts after the start: wait for
         * the rest of the driver's set-up time if that is shorter. */
        gpio_write(DIR_PORT, DIR_PIN, positive);
        dir_positive = positive;
        uint32_t first_us = (arr1 - high) * psc / (APB2_TIMER_HZ / 1000000u);
        uint32_t t0 = TIM5->CNT;
        while (first_us < DIR_SETUP_US && TIM5->CNT - t0 < DIR_SETUP_US - first_us) {
        }
    }
    TIM1->PSC = psc - 1u;
    TIM1->ARR = arr1 - 1u;
    TIM1->CCR[0] = arr1 - high;
    TIM1->RCR = n - 1u;
    TIM1->EGR = TIM_EGR_UG; /* loads PSC, ARR, CCR1, RCR; URS: no update flag */
    TIM1->CR1 |= TIM_CR1_CEN;
}

/* TIM5 CC2: the burst slot of each tick. */
void TIM5_IRQHandler(void)
{
    TIM5->SR = ~TIM_SR_CC2IF;
    TIM5->CCR[1] += CIP_TICK_US;
    int32_t owed = steps_owed;
    if (owed == 0 || (TIM1->CR1 & TIM_CR1_CEN))
        return; /* nothing to do, or the previous burst still runs */
    uint32_t n = owed > 0 ? (uint32_t)owed : (uint32_t)0 - (uint32_t)owed;
    if (n > MAX_BURST)
        n = MAX_BURST;
    steps_owed = owed > 0 ? owed - (int32_t)n : owed + (int32_t)n;
    burst_start(n, owed > 0);
}

static void steps_start(uint32_t t0_us)
{
    TIM5->CCR[1] = t0_us + STEP_PHASE_US;
    TIM5->SR = ~TIM_SR_CC2IF;
    TIM5->DIER |= TIM_DIER_CC2IE;
    nvic_enable(IRQ_TIM5, 0);
}

void hal_step_output(int32_t steps, int32_t rate_millisteps_s)
{
    (void)rate_millisteps_s; /* a count per tick, not a frequency */
    if (steps == 0)
        return;
    uint32_t key = irq_save();
    steps_owed += steps;
    irq_restore(key);
}

void hal_driver_enable(int on)
{
    if (!on) {
        /* Off at once: the burst of the last tick stops and nothing owed goes out. */
        uint32_t key = irq_save();
        TIM1->CR1 &= ~TIM_CR1_CEN;
        TIM1->CNT = 0;
        steps_owed = 0;
        irq_restore(key);
    }
    driver_line(on);
}

/* ---- the link ------------------------------------------------------------------------- */

void USART2_IRQHandler(void)
{
    usart_isr(&link);
}

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    return usart_read(&link, buf, cap);
}

size_t hal_uart_write(const uint8_t *buf, size_t n)
{
    return usart_write(&link, buf, n);
}

/* ---- main ----------------------------------------------------------------------------- */

int main(void)
{
    static const char id[] = "cip-fw-f446re";
    watchdog_start();
    pins_init();
    clock_init();
    timers_init();
    usart_init(&link, USART2, (APB1_HZ + BAUD / 2u) / BAUD);
    nvic_enable(IRQ_USART2, 1);

    memcpy(board.firmware_id, id, sizeof id - 1);
    board.firmware_version = (0u << 16) | (1u << 8) | 0u;
    board.cart_counts_per_m = 80000;
    board.pendulum_counts_per_rev = 1024;
    board.steps_per_m = 80000;
    /* At most MAX_BURST steps per tick in one burst: 250 k steps/s (3.1 m/s at 80000
     * steps/m) gives at most 251. */
    board.max_rate_millisteps_s = 250000000u;
    board.max_accel_steps_s2 = 16000000u;
    board.min_command_timeout_us = 2000;
    board.max_command_timeout_us = 1000000;
    board.end_stop_modes = 3;

    cip_fw_init(&fw, &board, LATE_AFTER_US);
    steps_start(fw.next_tick_us);
    for (;;)
        cip_fw_poll(&fw);
}
