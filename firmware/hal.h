/*
 * The hardware abstraction a board port implements. Nothing else in the firmware touches
 * hardware: core/cip_firmware.c calls these and only these. Every function returns at
 * once (none may block the loop).
 */
#ifndef CIP_HAL_H
#define CIP_HAL_H

#include <stddef.h>
#include <stdint.h>

/* Device time: a free-running microsecond counter, u32, wrapping every 2^32 us. */
uint32_t hal_time_us(void);

typedef enum { HAL_ENCODER_CART = 0, HAL_ENCODER_PENDULUM = 1 } hal_encoder_t;

/* The raw count of a quadrature counter (timer in encoder mode, x4 edges), read now. */
uint32_t hal_encoder_read(hal_encoder_t which);

/* The counter's width in bits (16 for TIM3/TIM4, 32 for TIM2 on an STM32G4). */
unsigned hal_encoder_bits(hal_encoder_t which);

/*
 * From now until the next call (one tick, 1000 us): issue |steps| step pulses, evenly
 * spaced over the tick, with the direction line set by the sign (positive: towards the
 * END_STOP_POS switch, steps_total grows). rate_millisteps_s is the same request as a
 * frequency (steps differs from rate_millisteps_s / 10^6 by less than one), for ports
 * whose timer runs at a frequency rather than a count; such a port must still issue
 * exactly the steps asked for over time, or steps_total no longer tells where the cart
 * is. steps == 0: no pulses. The port keeps the driver's direction set-up time before
 * the first pulse.
 */
void hal_step_output(int32_t steps, int32_t rate_millisteps_s);

/* The driver's enable line: on (1) only while the mode is ARMED or RAMPING. */
void hal_driver_enable(int on);

/* Inputs, debounced by the port if the switches need it: 1 while active. */
int hal_end_stop_neg(void);
int hal_end_stop_pos(void);
int hal_driver_fault(void);

/* The serial link (UART or USB CDC). read: up to cap received bytes, 0 when none.
 * write: takes up to n bytes into the transmitter, returns how many it took. */
size_t hal_uart_read(uint8_t *buf, size_t cap);
size_t hal_uart_write(const uint8_t *buf, size_t n);

/* Refresh the independent watchdog (spec 6.1: a hung firmware must reset); a port
 * without one implements it empty. */
void hal_watchdog_kick(void);

#endif
