/*
 * Frames of the device protocol (docs/device_protocol.md, section 2):
 *   wire frame = COBS(payload || CRC16(payload) little-endian) || 0x00
 * with CRC-16/IBM-3740 (poly 0x1021, init 0xFFFF, no reflection, no final xor).
 * Decoding checks in the spec's order and returns the first failure.
 */
#ifndef CIP_CODEC_H
#define CIP_CODEC_H

#include <stddef.h>
#include <stdint.h>

#include "cip_proto.h"

/* Error classes, numbered by the decoding order of section 2. */
typedef enum {
    CIP_OK = 0,
    CIP_E_FRAMING = 1,      /* COBS invalid, encoded > 127 bytes, decoded not in 8..126 */
    CIP_E_CRC = 2,          /* CRC of the payload does not match the trailer */
    CIP_E_VERSION = 3,      /* header version is not the receiver's */
    CIP_E_UNKNOWN_TYPE = 4, /* header type is not one of the protocol's */
    CIP_E_LENGTH = 5,       /* payload length is not the type's */
    CIP_E_FIELD = 6,        /* a field value is invalid (IDENTITY firmware_id) */
    CIP_E_SPACE = 7         /* encoding: the output buffer is too small */
} cip_err_t;

const char *cip_err_name(cip_err_t err); /* "FramingError", ... as in the vector file */

uint16_t cip_crc16(const uint8_t *p, size_t n);

/* COBS-encode n bytes into out (capacity cap); returns the encoded length, or 0 when it
 * does not fit. Encoded length is n + 1 + n / 254 at most. No delimiter is appended. */
size_t cip_cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* COBS-decode n bytes (no delimiter) into out (capacity cap); CIP_E_FRAMING when a code
 * asks for more bytes than remain, the input holds a 0x00, or the output would exceed
 * cap. An empty input decodes to nothing. */
cip_err_t cip_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap,
                          size_t *out_n);

/* Payload length of a type (header included), 0 for a type the protocol lacks. */
size_t cip_payload_size(uint8_t type);

/* 1 for COMMAND, IDENTIFY, CONFIG, ARM, DISARM, PING. */
int cip_is_host_type(uint8_t type);

/* The payload of msg (its version, type, seq and fields) into out, which holds at least
 * CIP_MAX_PAYLOAD_BYTES; returns its length, 0 for an unknown type. */
size_t cip_encode_payload(const cip_msg_t *msg, uint8_t *out);

/* Wire frame of a payload (COBS, CRC, trailing 0x00) into wire (capacity cap); returns
 * the wire length, 0 when the payload is not 6..124 bytes or cap is too small. */
size_t cip_frame_payload(const uint8_t *payload, size_t n, uint8_t *wire, size_t cap);

/* cip_encode_payload then cip_frame_payload. */
size_t cip_encode(const cip_msg_t *msg, uint8_t *wire, size_t cap);

/* Steps 1-3 of the decoding order on one frame (the bytes between delimiters): writes
 * the payload (without CRC, at most CIP_MAX_PAYLOAD_BYTES + 2 bytes of scratch are used)
 * and its length. */
cip_err_t cip_unframe(const uint8_t *frame, size_t n, uint8_t payload[CIP_MAX_DECODED_BYTES],
                      size_t *payload_n);

/* Steps 4-7 on a CRC-checked payload. The header (version, type, seq) is written to msg
 * whatever the result, so a receiver can name the frame it refuses. */
cip_err_t cip_decode_payload(const uint8_t *payload, size_t n, uint8_t version,
                             cip_msg_t *msg);

/* Steps 1-7 on one frame. */
cip_err_t cip_decode(const uint8_t *frame, size_t n, cip_msg_t *msg);

/* Little-endian field access, byte by byte (fields are unaligned). */
static inline uint16_t cip_get_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (uint16_t)p[1] << 8);
}
static inline uint32_t cip_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static inline void cip_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void cip_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

#endif
