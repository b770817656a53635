#include "cip_framer.h"

void cip_framer_init(cip_framer_t *f)
{
    f->len = 0;
    f->done = 0;
    f->discarding = 0;
}

cip_framer_event_t cip_framer_push(cip_framer_t *f, uint8_t byte)
{
    if (byte == 0) {
        size_t n = f->len;
        int was_discarding = f->discarding;
        f->len = 0;
        f->discarding = 0;
        if (was_discarding || n == 0)
            return CIP_FRAMER_NONE;
        f->done = n;
        return CIP_FRAMER_FRAME;
    }
    if (f->discarding)
        return CIP_FRAMER_NONE;
    if (f->len == CIP_MAX_ENCODED_BYTES) {
        /* The 128th byte without a delimiter: no valid frame is this long. */
        f->len = 0;
        f->discarding = 1;
        return CIP_FRAMER_TOO_LONG;
    }
    f->buf[f->len++] = byte;
    return CIP_FRAMER_NONE;
}
