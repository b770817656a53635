/*
 * Splits the received byte stream into frames on 0x00 (section 2). A frame that reaches
 * 128 bytes without a delimiter is too long: it is dropped with everything up to the
 * next 0x00 and reported once. Empty frames (two delimiters in a row) are skipped.
 */
#ifndef CIP_FRAMER_H
#define CIP_FRAMER_H

#include <stddef.h>
#include <stdint.h>

#include "cip_proto.h"

typedef enum {
    CIP_FRAMER_NONE = 0,    /* byte taken, nothing complete */
    CIP_FRAMER_FRAME = 1,   /* a frame is complete: cip_framer_frame() */
    CIP_FRAMER_TOO_LONG = 2 /* a too-long frame was dropped (count it once) */
} cip_framer_event_t;

typedef struct {
    uint8_t buf[CIP_MAX_ENCODED_BYTES];
    size_t len;
    size_t done; /* length of the frame just completed */
    int discarding;
} cip_framer_t;

void cip_framer_init(cip_framer_t *f);

/* Feed one byte; on CIP_FRAMER_FRAME the frame (without the delimiter) is in f->buf with
 * length f->done, valid until the next call. */
cip_framer_event_t cip_framer_push(cip_framer_t *f, uint8_t byte);

#endif
