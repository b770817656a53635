#include "cip_encoder.h"

#include "cip_proto.h"

static uint32_t sign_extend(const cip_encoder_t *e, uint32_t v)
{
    v &= e->mask;
    return (v & e->sign) ? (v | ~e->mask) : v;
}

void cip_encoder_init(cip_encoder_t *e, unsigned bits, uint32_t raw)
{
    if (bits < 2u)
        bits = 2u;
    if (bits > 32u)
        bits = 32u;
    e->mask = bits == 32u ? 0xFFFFFFFFu : ((1u << bits) - 1u);
    e->sign = 1u << (bits - 1u);
    e->last_raw = raw & e->mask;
    e->count = sign_extend(e, raw);
}

int32_t cip_encoder_update(cip_encoder_t *e, uint32_t raw)
{
    raw &= e->mask;
    e->count += sign_extend(e, raw - e->last_raw);
    e->last_raw = raw;
    return cip_u32_to_i32(e->count);
}
