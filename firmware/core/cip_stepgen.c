#include "cip_stepgen.h"

#include "cip_proto.h"

void cip_stepgen_init(cip_stepgen_t *g)
{
    g->phase = 0;
    g->steps_total = 0;
}

int32_t cip_stepgen_advance(cip_stepgen_t *g, int32_t rate)
{
    /* rate = whole * 10^6 + part with |part| < 10^6, so phase + part stays in i32. */
    int32_t whole = rate / CIP_STEP_UNITS;
    int32_t phase = g->phase + (rate - whole * CIP_STEP_UNITS);
    if (phase >= CIP_STEP_UNITS / 2) {
        phase -= CIP_STEP_UNITS;
        whole += 1;
    } else if (phase < -CIP_STEP_UNITS / 2) {
        phase += CIP_STEP_UNITS;
        whole -= 1;
    }
    g->phase = phase;
    g->steps_total += (uint32_t)whole;
    return whole;
}

static uint32_t magnitude(int32_t v)
{
    return v < 0 ? 0u - (uint32_t)v : (uint32_t)v;
}

int32_t cip_slew(int32_t rate, int32_t target, uint32_t max_rate, uint32_t accel,
                 int block_neg, int block_pos, uint16_t *status)
{
    int32_t limit = (int32_t)max_rate;
    if (target > limit) {
        target = limit;
        *status |= CIP_ST_RATE_LIMITED;
    } else if (target < -limit) {
        target = -limit;
        *status |= CIP_ST_RATE_LIMITED;
    }
    if ((block_neg && target < 0) || (block_pos && target > 0)) {
        target = 0;
        *status |= CIP_ST_DIRECTION_BLOCKED;
    }
    /* |target - rate| <= 2 * CIP_RATE_CEILING < 2^31 */
    int32_t delta = target - rate;
    if (magnitude(delta) <= accel)
        return target;
    *status |= CIP_ST_ACCEL_LIMITED;
    /* accel < |delta| <= 2^31 - 1 here */
    return delta > 0 ? rate + (int32_t)accel : rate - (int32_t)accel;
}

int32_t cip_ramp(int32_t rate, uint32_t decel, int *stopped)
{
    if (magnitude(rate) <= decel) {
        *stopped = 1;
        return 0;
    }
    *stopped = 0;
    return rate > 0 ? rate - (int32_t)decel : rate + (int32_t)decel;
}
