#include "cip_txbuf.h"

#include <string.h>

void cip_txbuf_init(cip_txbuf_t *t)
{
    t->head = 0;
    t->used = 0;
    t->frames_dropped = 0;
}

int cip_txbuf_put(cip_txbuf_t *t, const uint8_t *frame, size_t n)
{
    if (n > CIP_TX_BUFFER_BYTES - t->used) {
        t->frames_dropped++;
        return 0;
    }
    size_t at = (t->head + t->used) % CIP_TX_BUFFER_BYTES;
    size_t first = CIP_TX_BUFFER_BYTES - at; /* room before the end of the ring */
    if (first > n)
        first = n;
    memcpy(t->buf + at, frame, first);
    memcpy(t->buf, frame + first, n - first);
    t->used += n;
    return 1;
}

size_t cip_txbuf_peek(const cip_txbuf_t *t, const uint8_t **data)
{
    size_t run = CIP_TX_BUFFER_BYTES - t->head;
    *data = t->buf + t->head;
    return t->used < run ? t->used : run;
}

void cip_txbuf_consume(cip_txbuf_t *t, size_t n)
{
    if (n > t->used)
        n = t->used;
    t->used -= n;
    t->head = (t->head + n) % CIP_TX_BUFFER_BYTES;
    if (t->used == 0)
        t->head = 0;
}
