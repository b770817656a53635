/*
 * The transmit buffer: a byte ring that takes whole frames or nothing (section 1: a
 * frame that does not fit is dropped whole, never blocking the loop).
 */
#ifndef CIP_TXBUF_H
#define CIP_TXBUF_H

#include <stddef.h>
#include <stdint.h>

#ifndef CIP_TX_BUFFER_BYTES
#define CIP_TX_BUFFER_BYTES 1024u /* about 20 STATEs: what a host that stops reading gets */
#endif

typedef struct {
    uint8_t buf[CIP_TX_BUFFER_BYTES];
    size_t head; /* next byte to send */
    size_t used;
    uint32_t frames_dropped;
} cip_txbuf_t;

void cip_txbuf_init(cip_txbuf_t *t);

/* Append a whole frame; 0 (and frames_dropped + 1) when it does not fit. */
int cip_txbuf_put(cip_txbuf_t *t, const uint8_t *frame, size_t n);

/* The oldest contiguous pending bytes (length returned, 0 when empty). */
size_t cip_txbuf_peek(const cip_txbuf_t *t, const uint8_t **data);

/* Forget n bytes that were sent (n <= what peek returned). */
void cip_txbuf_consume(cip_txbuf_t *t, size_t n);

#endif
