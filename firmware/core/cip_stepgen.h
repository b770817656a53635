/*
 * Step-rate logic of the tick (sections 6.3-6.5), integers only:
 * - cip_slew: ARMED, the rate towards the target within the rate limit, the end stops
 *   and the acceleration limit (6.4 step 6);
 * - cip_ramp: RAMPING, the rate towards 0 at the deceleration limit (6.5);
 * - cip_stepgen_advance: the whole steps to issue over one tick at a rate, with the
 *   fraction carried in a phase accumulator so that steps never drift.
 * With the 1000 us tick, A steps/s^2 is A millisteps/s per tick and R millisteps/s is
 * R millionths of a step per tick.
 */
#ifndef CIP_STEPGEN_H
#define CIP_STEPGEN_H

#include <stdint.h>

/* Largest max_rate_millisteps_s a board may declare (1 M steps/s): keeps every rate
 * difference of the tick within i32. */
#define CIP_RATE_CEILING 1000000000u
#define CIP_STEP_UNITS 1000000 /* phase units per step */

typedef struct {
    int32_t phase;        /* millionths of a step, in [-500000, 500000) */
    uint32_t steps_total; /* steps issued since power-on, wraps (i32 bit pattern) */
} cip_stepgen_t;

void cip_stepgen_init(cip_stepgen_t *g);

/* Steps to issue over the coming tick at rate (millisteps/s), signed; adds them to
 * steps_total. Over any number of ticks, steps_total equals the integral of the rates
 * rounded to the nearest step (half up): floor((sum of rates + 500000) / 10^6). */
int32_t cip_stepgen_advance(cip_stepgen_t *g, int32_t rate_millisteps_s);

/* ARMED: the rate of the coming tick from the previous rate and the target. max_rate
 * <= CIP_RATE_CEILING and |rate| <= max_rate. block_neg / block_pos: that end-stop
 * switch is active. Adds RATE_LIMITED, DIRECTION_BLOCKED, ACCEL_LIMITED to *status. */
int32_t cip_slew(int32_t rate, int32_t target, uint32_t max_rate, uint32_t accel,
                 int block_neg, int block_pos, uint16_t *status);

/* RAMPING: the rate moved towards 0 by decel; *stopped = 1 at the tick where
 * |rate| <= decel (the rate becomes 0). */
int32_t cip_ramp(int32_t rate, uint32_t decel, int *stopped);

#endif
