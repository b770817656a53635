/*
 * A hardware encoder counter of 16 or 32 bits extended to the protocol's wrapping i32
 * count (section 3): each read adds the signed difference from the previous read, so
 * the count stays exact while the counter moves less than half its range between reads
 * (32767 counts per tick for a 16-bit timer: 32.8 m/s at 80000 counts/m).
 */
#ifndef CIP_ENCODER_H
#define CIP_ENCODER_H

#include <stdint.h>

typedef struct {
    uint32_t last_raw;
    uint32_t count; /* two's complement bit pattern of the i32 count */
    uint32_t mask;
    uint32_t sign;
} cip_encoder_t;

/* bits: the counter width, 2 to 32. The count starts at the counter's power-on value,
 * sign-extended (0 for a timer that resets to 0). */
void cip_encoder_init(cip_encoder_t *e, unsigned bits, uint32_t raw);

/* The count after reading raw from the counter. */
int32_t cip_encoder_update(cip_encoder_t *e, uint32_t raw);

#endif
