/*
 * The STM32F4 registers the ports use, and nothing more: the NUCLEO-F446RE board port
 * (RM0390, STM32F446xx reference manual, rev 6) and the QEMU netduinoplus2 image
 * (STM32F405, RM0090; every block used here has the same layout on both). Core
 * peripherals from the ARMv7-M Architecture Reference Manual (ARM DDI 0403) and the
 * Cortex-M4 programming manual PM0214. Each block is a struct of volatile words at its
 * base address, with the offsets of the manual; reserved words are padding.
 */
#ifndef CIP_STM32F4_REGS_H
#define CIP_STM32F4_REGS_H

#include <stdint.h>

#define REG32 volatile uint32_t

/* ---- RCC, RM0390 6.3 (map 6.3.28) ------------------------------------------------------ */
typedef struct {
    REG32 CR;         /* 0x00 6.3.1 */
    REG32 PLLCFGR;    /* 0x04 6.3.2 */
    REG32 CFGR;       /* 0x08 6.3.3 */
    REG32 CIR;        /* 0x0C */
    REG32 AHB1RSTR;   /* 0x10 */
    REG32 AHB2RSTR;   /* 0x14 */
    REG32 AHB3RSTR;   /* 0x18 */
    REG32 reserved0;  /* 0x1C */
    REG32 APB1RSTR;   /* 0x20 */
    REG32 APB2RSTR;   /* 0x24 */
    REG32 reserved1[2];
    REG32 AHB1ENR;    /* 0x30 6.3.10 */
    REG32 AHB2ENR;    /* 0x34 */
    REG32 AHB3ENR;    /* 0x38 */
    REG32 reserved2;
    REG32 APB1ENR;    /* 0x40 6.3.13 */
    REG32 APB2ENR;    /* 0x44 6.3.14 */
    REG32 reserved3[2];
    REG32 AHB1LPENR;  /* 0x50 */
    REG32 AHB2LPENR;
    REG32 AHB3LPENR;
    REG32 reserved4;
    REG32 APB1LPENR;  /* 0x60 */
    REG32 APB2LPENR;
    REG32 reserved5[2];
    REG32 BDCR;       /* 0x70 */
    REG32 CSR;        /* 0x74 6.3.21: reset flags */
} rcc_t;
#define RCC ((rcc_t *)0x40023800u)

#define RCC_CR_HSEON (1u << 16)
#define RCC_CR_HSERDY (1u << 17)
#define RCC_CR_HSEBYP (1u << 18)
#define RCC_CR_PLLON (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_PLLCFGR_SRC_HSE (1u << 22)
#define RCC_CFGR_SW_PLL 2u            /* SW[1:0] = 10: PLL_P */
#define RCC_CFGR_SWS_MASK (3u << 2)
#define RCC_CFGR_SWS_PLL (2u << 2)
#define RCC_CFGR_PPRE1_DIV4 (5u << 10) /* APB1 = HCLK / 4 */
#define RCC_CFGR_PPRE2_DIV2 (4u << 13) /* APB2 = HCLK / 2 */
#define RCC_AHB1ENR_GPIOA (1u << 0)
#define RCC_AHB1ENR_GPIOB (1u << 1)
#define RCC_AHB1ENR_GPIOC (1u << 2)
#define RCC_APB1ENR_TIM2 (1u << 0)
#define RCC_APB1ENR_TIM3 (1u << 1)
#define RCC_APB1ENR_TIM5 (1u << 3)
#define RCC_APB1ENR_USART2 (1u << 17)
#define RCC_APB1ENR_PWR (1u << 28)
#define RCC_APB2ENR_TIM1 (1u << 0)
#define RCC_APB2ENR_USART1 (1u << 4)
#define RCC_CSR_RMVF (1u << 24)
#define RCC_CSR_IWDGRSTF (1u << 29)

/* ---- PWR, RM0390 5.4 ------------------------------------------------------------------ */
typedef struct {
    REG32 CR;  /* 0x00 5.4.1 */
    REG32 CSR; /* 0x04 5.4.2 */
} pwr_t;
#define PWR ((pwr_t *)0x40007000u)

#define PWR_CR_VOS_SCALE1 (3u << 14)
#define PWR_CR_ODEN (1u << 16)
#define PWR_CR_ODSWEN (1u << 17)
#define PWR_CSR_VOSRDY (1u << 14)
#define PWR_CSR_ODRDY (1u << 16)
#define PWR_CSR_ODSWRDY (1u << 17)

/* ---- Flash interface, RM0390 3.8 ------------------------------------------------------ */
typedef struct {
    REG32 ACR; /* 0x00 3.8.1 */
} flash_t;
#define FLASH ((flash_t *)0x40023C00u)

#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN (1u << 9)
#define FLASH_ACR_DCEN (1u << 10)

/* ---- GPIO, RM0390 7.4 ----------------------------------------------------------------- */
typedef struct {
    REG32 MODER;   /* 0x00 7.4.1: 00 input, 01 output, 10 alternate */
    REG32 OTYPER;  /* 0x04 */
    REG32 OSPEEDR; /* 0x08 */
    REG32 PUPDR;   /* 0x0C 7.4.4: 01 pull-up */
    REG32 IDR;     /* 0x10 */
    REG32 ODR;     /* 0x14 */
    REG32 BSRR;    /* 0x18 7.4.7: set in [15:0], reset in [31:16] */
    REG32 LCKR;    /* 0x1C */
    REG32 AFR[2];  /* 0x20, 0x24 7.4.9-10 */
} gpio_t;
#define GPIOA ((gpio_t *)0x40020000u)
#define GPIOB ((gpio_t *)0x40020400u)
#define GPIOC ((gpio_t *)0x40020800u)

/* ---- Timers: TIM1/TIM8 RM0390 16.4, TIM2-TIM5 17.4 (same offsets) ---------------------- */
typedef struct {
    REG32 CR1;   /* 0x00 */
    REG32 CR2;   /* 0x04 */
    REG32 SMCR;  /* 0x08: SMS[2:0] = 011 encoder mode 3 */
    REG32 DIER;  /* 0x0C */
    REG32 SR;    /* 0x10 */
    REG32 EGR;   /* 0x14 */
    REG32 CCMR1; /* 0x18 */
    REG32 CCMR2; /* 0x1C */
    REG32 CCER;  /* 0x20 */
    REG32 CNT;   /* 0x24 */
    REG32 PSC;   /* 0x28 */
    REG32 ARR;   /* 0x2C */
    REG32 RCR;   /* 0x30, TIM1/TIM8 only: 8-bit repetition counter */
    REG32 CCR[4]; /* 0x34-0x40 */
    REG32 BDTR;  /* 0x44, TIM1/TIM8 only: MOE */
    REG32 DCR;   /* 0x48 */
    REG32 DMAR;  /* 0x4C */
    REG32 OR;    /* 0x50, TIM2/TIM5 */
} tim_t;
#define TIM1 ((tim_t *)0x40010000u)
#define TIM2 ((tim_t *)0x40000000u)
#define TIM3 ((tim_t *)0x40000400u)
#define TIM5 ((tim_t *)0x40000C00u)

#define TIM_CR1_CEN (1u << 0)
#define TIM_CR1_URS (1u << 2)
#define TIM_CR1_OPM (1u << 3)
#define TIM_CR1_ARPE (1u << 7)
#define TIM_DIER_CC2IE (1u << 2)
#define TIM_SR_CC2IF (1u << 2)
#define TIM_EGR_UG (1u << 0)
#define TIM_BDTR_MOE (1u << 15)

/* ---- USART, RM0390 25.6 --------------------------------------------------------------- */
typedef struct {
    REG32 SR;   /* 0x00 25.6.1 */
    REG32 DR;   /* 0x04 */
    REG32 BRR;  /* 0x08 25.6.3 */
    REG32 CR1;  /* 0x0C 25.6.4 */
    REG32 CR2;  /* 0x10 */
    REG32 CR3;  /* 0x14 */
    REG32 GTPR; /* 0x18 */
} usart_t;
#define USART1 ((usart_t *)0x40011000u)
#define USART2 ((usart_t *)0x40004400u)

#define USART_SR_ORE (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TXE (1u << 7)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE (1u << 7)
#define USART_CR1_UE (1u << 13)
#define USART_CR1_OVER8 (1u << 15)

/* ---- IWDG, RM0390 19.4 ---------------------------------------------------------------- */
typedef struct {
    REG32 KR;  /* 0x00: 0xCCCC start, 0x5555 unlock PR/RLR, 0xAAAA refresh */
    REG32 PR;  /* 0x04: LSI / (4 << PR) */
    REG32 RLR; /* 0x08: 12 bits */
    REG32 SR;  /* 0x0C: PVU, RVU */
} iwdg_t;
#define IWDG ((iwdg_t *)0x40003000u)

/* ---- Cortex-M4 core: SysTick (ARMv7-M B3.3), NVIC (B3.4), SCB (B3.2) ------------------- */
typedef struct {
    REG32 CTRL; /* 0xE000E010: ENABLE, TICKINT, CLKSOURCE (1: processor clock) */
    REG32 LOAD;
    REG32 VAL;
    REG32 CALIB;
} systick_t;
#define SYSTICK ((systick_t *)0xE000E010u)
#define SYSTICK_CTRL_ENABLE (1u << 0)
#define SYSTICK_CTRL_TICKINT (1u << 1)
#define SYSTICK_CTRL_CLKSOURCE (1u << 2)

#define NVIC_ISER ((REG32 *)0xE000E100u)      /* set-enable, one bit per IRQ */
#define NVIC_IPR ((volatile uint8_t *)0xE000E400u) /* priority, one byte per IRQ */

typedef struct {
    REG32 CPUID; /* 0xE000ED00 */
    REG32 ICSR;
    REG32 VTOR;
    REG32 AIRCR; /* 0x0C B3.2.6: VECTKEY 0x05FA in [31:16], SYSRESETREQ bit 2 */
    REG32 SCR;
    REG32 CCR;
    REG32 SHPR[3];
} scb_t;
#define SCB ((scb_t *)0xE000ED00u)
#define SCB_AIRCR_SYSRESETREQ (0x05FA0000u | (1u << 2))
#define SCB_CPACR (*(REG32 *)0xE000ED88u) /* B3.2.20: CP10/CP11 full access = FPU on */

/* DWT cycle counter (C1.8) and its enable in DEMCR (C1.6.5). */
#define DWT_CTRL (*(REG32 *)0xE0001000u)
#define DWT_CYCCNT (*(REG32 *)0xE0001004u)
#define DEMCR (*(REG32 *)0xE000EDFCu)
#define DEMCR_TRCENA (1u << 24)

/* IRQ numbers of the vector table (RM0390 Table 38; the same on the F405, RM0090 Table 61). */
enum {
    IRQ_TIM2 = 28,
    IRQ_TIM3 = 29,
    IRQ_USART1 = 37,
    IRQ_USART2 = 38,
    IRQ_TIM5 = 50
};

static inline void nvic_enable(unsigned irq, uint8_t priority)
{
    NVIC_IPR[irq] = (uint8_t)(priority << 4); /* 4 priority bits, the high nibble */
    NVIC_ISER[irq >> 5] = 1u << (irq & 31u);
}

/* GPIO pin set-up: mode 0 input, 1 output, 2 alternate function af. */
static inline void gpio_mode(gpio_t *port, unsigned pin, uint32_t mode, uint32_t af)
{
    port->AFR[pin >> 3] = (port->AFR[pin >> 3] & ~(0xFu << ((pin & 7u) * 4u))) |
                          af << ((pin & 7u) * 4u);
    port->MODER = (port->MODER & ~(3u << (pin * 2u))) | mode << (pin * 2u);
}

static inline void gpio_pullup(gpio_t *port, unsigned pin)
{
    port->PUPDR = (port->PUPDR & ~(3u << (pin * 2u))) | 1u << (pin * 2u);
}

static inline void gpio_speed_high(gpio_t *port, unsigned pin)
{
    port->OSPEEDR |= 3u << (pin * 2u);
}

static inline void gpio_write(gpio_t *port, unsigned pin, int high)
{
    port->BSRR = high ? 1u << pin : 1u << (pin + 16u);
}

static inline int gpio_read(const gpio_t *port, unsigned pin)
{
    return (int)(port->IDR >> pin & 1u);
}

/* PRIMASK: interrupts off and on around what an ISR also touches. */
static inline uint32_t irq_save(void)
{
    uint32_t primask;
    __asm__ volatile("mrs %0, primask\n\tcpsid i" : "=r"(primask) : : "memory");
    return primask;
}

static inline void irq_restore(uint32_t primask)
{
    __asm__ volatile("msr primask, %0" : : "r"(primask) : "memory");
}

#endif
