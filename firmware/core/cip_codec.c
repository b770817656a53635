#include "cip_codec.h"

#include <string.h>

const char *cip_err_name(cip_err_t err)
{
    switch (err) {
    case CIP_OK: return "OK";
    case CIP_E_FRAMING: return "FramingError";
    case CIP_E_CRC: return "CrcError";
    case CIP_E_VERSION: return "VersionError";
    case CIP_E_UNKNOWN_TYPE: return "UnknownTypeError";
    case CIP_E_LENGTH: return "LengthError";
    case CIP_E_FIELD: return "FieldError";
    case CIP_E_SPACE: return "SpaceError";
    }
    return "?";
}

/* Table-driven CRC-16/IBM-3740, one table lookup per byte; the table is the bitwise
 * algorithm of section 2 applied to each byte value (checked against it in the tests). */
static const uint16_t crc_table[256] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7, 0x8108, 0x9129, 0xA14A,
    0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF, 0x1231, 0x0210, 0x3273, 0x2252, 0x52B5, 0x4294,
    0x72F7, 0x62D6, 0x9339, 0x8318, 0xB37B, 0xA35A, 0xD3BD, 0xC39C, 0xF3FF, 0xE3DE, 0x2462,
    0x3443, 0x0420, 0x1401, 0x64E6, 0x74C7, 0x44A4, 0x5485, 0xA56A, 0xB54B, 0x8528, 0x9509,
    0xE5EE, 0xF5CF, 0xC5AC, 0xD58D, 0x3653, 0x2672, 0x1611, 0x0630, 0x76D7, 0x66F6, 0x5695,
    0x46B4, 0xB75B, 0xA77A, 0x9719, 0x8738, 0xF7DF, 0xE7FE, 0xD79D, 0xC7BC, 0x48C4, 0x58E5,
    0x6886, 0x78A7, 0x0840, 0x1861, 0x2802, 0x3823, 0xC9CC, 0xD9ED, 0xE98E, 0xF9AF, 0x8948,
    0x9969, 0xA90A, 0xB92B, 0x5AF5, 0x4AD4, 0x7AB7, 0x6A96, 0x1A71, 0x0A50, 0x3A33, 0x2A12,
    0xDBFD, 0xCBDC, 0xFBBF, 0xEB9E, 0x9B79, 0x8B58, 0xBB3B, 0xAB1A, 0x6CA6, 0x7C87, 0x4CE4,
    0x5CC5, 0x2C22, 0x3C03, 0x0C60, 0x1C41, 0xEDAE, 0xFD8F, 0xCDEC, 0xDDCD, 0xAD2A, 0xBD0B,
    0x8D68, 0x9D49, 0x7E97, 0x6EB6, 0x5ED5, 0x4EF4, 0x3E13, 0x2E32, 0x1E51, 0x0E70, 0xFF9F,
    0xEFBE, 0xDFDD, 0xCFFC, 0xBF1B, 0xAF3A, 0x9F59, 0x8F78, 0x9188, 0x81A9, 0xB1CA, 0xA1EB,
    0xD10C, 0xC12D, 0xF14E, 0xE16F, 0x1080, 0x00A1, 0x30C2, 0x20E3, 0x5004, 0x4025, 0x7046,
    0x6067, 0x83B9, 0x9398, 0xA3FB, 0xB3DA, 0xC33D, 0xD31C, 0xE37F, 0xF35E, 0x02B1, 0x1290,
    0x22F3, 0x32D2, 0x4235, 0x5214, 0x6277, 0x7256, 0xB5EA, 0xA5CB, 0x95A8, 0x8589, 0xF56E,
    0xE54F, 0xD52C, 0xC50D, 0x34E2, 0x24C3, 0x14A0, 0x0481, 0x7466, 0x6447, 0x5424, 0x4405,
    0xA7DB, 0xB7FA, 0x8799, 0x97B8, 0xE75F, 0xF77E, 0xC71D, 0xD73C, 0x26D3, 0x36F2, 0x0691,
    0x16B0, 0x6657, 0x7676, 0x4615, 0x5634, 0xD94C, 0xC96D, 0xF90E, 0xE92F, 0x99C8, 0x89E9,
    0xB98A, 0xA9AB, 0x5844, 0x4865, 0x7806, 0x6827, 0x18C0, 0x08E1, 0x3882, 0x28A3, 0xCB7D,
    0xDB5C, 0xEB3F, 0xFB1E, 0x8BF9, 0x9BD8, 0xABBB, 0xBB9A, 0x4A75, 0x5A54, 0x6A37, 0x7A16,
    0x0AF1, 0x1AD0, 0x2AB3, 0x3A92, 0xFD2E, 0xED0F, 0xDD6C, 0xCD4D, 0xBDAA, 0xAD8B, 0x9DE8,
    0x8DC9, 0x7C26, 0x6C07, 0x5C64, 0x4C45, 0x3CA2, 0x2C83, 0x1CE0, 0x0CC1, 0xEF1F, 0xFF3E,
    0xCF5D, 0xDF7C, 0xAF9B, 0xBFBA, 0x8FD9, 0x9FF8, 0x6E17, 0x7E36, 0x4E55, 0x5E74, 0x2E93,
    0x3EB2, 0x0ED1, 0x1EF0};

uint16_t cip_crc16(const uint8_t *p, size_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--)
        crc = (uint16_t)(crc << 8) ^ crc_table[(uint8_t)(crc >> 8) ^ *p++];
    return crc;
}

size_t cip_cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    size_t code_at = 0, w = 1;
    uint8_t code = 1;
    if (cap == 0)
        return 0;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code = 1;
            code_at = w++;
            if (w > cap)
                return 0;
            continue;
        }
        if (w >= cap)
            return 0;
        out[w++] = in[i];
        if (++code == 0xFF) {
            out[code_at] = code;
            code = 1;
            code_at = w;
            /* A full block at the very end needs no further code byte. */
            if (i + 1 == n)
                return w;
            if (++w > cap)
                return 0;
        }
    }
    out[code_at] = code;
    return w;
}

cip_err_t cip_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap,
                          size_t *out_n)
{
    size_t r = 0, w = 0;
    while (r < n) {
        uint8_t code = in[r++];
        if (code == 0)
            return CIP_E_FRAMING;
        size_t len = (size_t)code - 1u;
        if (len > n - r)
            return CIP_E_FRAMING; /* the code asks for more bytes than remain */
        if (w + len > cap)
            return CIP_E_FRAMING;
        for (size_t i = 0; i < len; i++) {
            uint8_t b = in[r++];
            if (b == 0)
                return CIP_E_FRAMING;
            out[w++] = b;
        }
        if (code != 0xFF && r < n) {
            if (w >= cap)
                return CIP_E_FRAMING;
            out[w++] = 0;
        }
    }
    *out_n = w;
    return CIP_OK;
}

size_t cip_payload_size(uint8_t type)
{
    switch (type) {
    case CIP_T_COMMAND: return CIP_LEN_COMMAND;
    case CIP_T_IDENTIFY: return CIP_LEN_IDENTIFY;
    case CIP_T_CONFIG: return CIP_LEN_CONFIG;
    case CIP_T_ARM: return CIP_LEN_ARM;
    case CIP_T_DISARM: return CIP_LEN_DISARM;
    case CIP_T_PING: return CIP_LEN_PING;
    case CIP_T_STATE: return CIP_LEN_STATE;
    case CIP_T_IDENTITY: return CIP_LEN_IDENTITY;
    case CIP_T_ACK: return CIP_LEN_ACK;
    case CIP_T_NAK: return CIP_LEN_NAK;
    default: return 0;
    }
}

int cip_is_host_type(uint8_t type)
{
    return type >= CIP_T_COMMAND && type <= CIP_T_PING;
}

size_t cip_encode_payload(const cip_msg_t *m, uint8_t *p)
{
    size_t n = cip_payload_size(m->type);
    if (n == 0)
        return 0;
    p[0] = m->version;
    p[1] = m->type;
    cip_put_u32(p + 2, m->seq);
    switch (m->type) {
    case CIP_T_COMMAND:
        cip_put_u32(p + 6, (uint32_t)m->u.command.rate_millisteps_s);
        cip_put_u32(p + 10, m->u.command.expires_us);
        cip_put_u32(p + 14, m->u.command.state_seq);
        break;
    case CIP_T_CONFIG:
        cip_put_u32(p + 6, m->u.config.max_rate_millisteps_s);
        cip_put_u32(p + 10, m->u.config.accel_steps_s2);
        cip_put_u32(p + 14, m->u.config.decel_steps_s2);
        cip_put_u32(p + 18, m->u.config.command_timeout_us);
        p[22] = m->u.config.end_stop_mode;
        break;
    case CIP_T_ARM:
        cip_put_u32(p + 6, m->u.arm.state_t_us);
        break;
    case CIP_T_STATE: {
        const cip_state_t *s = &m->u.state;
        cip_put_u32(p + 6, s->t_us);
        cip_put_u32(p + 10, (uint32_t)s->cart_counts);
        cip_put_u32(p + 14, (uint32_t)s->pendulum_counts);
        cip_put_u32(p + 18, (uint32_t)s->steps_total);
        cip_put_u32(p + 22, (uint32_t)s->rate_millisteps_s);
        cip_put_u32(p + 26, s->command_seq);
        cip_put_u32(p + 30, s->command_rx_us);
        p[34] = s->mode;
        cip_put_u16(p + 35, s->status);
        cip_put_u16(p + 37, s->faults);
        cip_put_u16(p + 39, s->rx_errors);
        cip_put_u16(p + 41, s->commands_dropped);
        break;
    }
    case CIP_T_IDENTITY: {
        const cip_identity_t *d = &m->u.identity;
        cip_put_u32(p + 6, d->request_seq);
        memcpy(p + 10, d->firmware_id, 16);
        cip_put_u32(p + 26, d->firmware_version);
        cip_put_u32(p + 30, d->tick_us);
        cip_put_u32(p + 34, d->cart_counts_per_m);
        cip_put_u32(p + 38, d->pendulum_counts_per_rev);
        cip_put_u32(p + 42, d->steps_per_m);
        cip_put_u32(p + 46, d->max_rate_millisteps_s);
        cip_put_u32(p + 50, d->max_accel_steps_s2);
        cip_put_u32(p + 54, d->min_command_timeout_us);
        cip_put_u32(p + 58, d->max_command_timeout_us);
        p[62] = d->end_stop_modes;
        break;
    }
    case CIP_T_ACK:
        cip_put_u32(p + 6, m->u.ack.request_seq);
        p[10] = m->u.ack.request_type;
        cip_put_u32(p + 11, m->u.ack.rx_us);
        break;
    case CIP_T_NAK:
        cip_put_u32(p + 6, m->u.nak.request_seq);
        p[10] = m->u.nak.request_type;
        p[11] = m->u.nak.reason;
        p[12] = m->u.nak.field_offset;
        cip_put_u32(p + 13, m->u.nak.detail);
        break;
    default: /* IDENTIFY, DISARM, PING: the header only */
        break;
    }
    return n;
}

size_t cip_frame_payload(const uint8_t *payload, size_t n, uint8_t *wire, size_t cap)
{
    uint8_t raw[CIP_MAX_DECODED_BYTES];
    if (n < CIP_HEADER_BYTES || n > CIP_MAX_PAYLOAD_BYTES || cap < 2)
        return 0;
    memcpy(raw, payload, n);
    cip_put_u16(raw + n, cip_crc16(payload, n));
    size_t w = cip_cobs_encode(raw, n + CIP_CRC_BYTES, wire, cap - 1);
    if (w == 0)
        return 0;
    wire[w] = 0;
    return w + 1;
}

size_t cip_encode(const cip_msg_t *msg, uint8_t *wire, size_t cap)
{
    uint8_t payload[CIP_MAX_PAYLOAD_BYTES];
    size_t n = cip_encode_payload(msg, payload);
    return n ? cip_frame_payload(payload, n, wire, cap) : 0;
}

cip_err_t cip_unframe(const uint8_t *frame, size_t n, uint8_t payload[CIP_MAX_DECODED_BYTES],
                      size_t *payload_n)
{
    size_t m = 0;
    if (n > CIP_MAX_ENCODED_BYTES)
        return CIP_E_FRAMING;
    /* An encoded frame of at most 127 bytes decodes to at most 126. */
    if (cip_cobs_decode(frame, n, payload, CIP_MAX_DECODED_BYTES, &m) != CIP_OK)
        return CIP_E_FRAMING;
    if (m < CIP_MIN_DECODED_BYTES || m > CIP_MAX_DECODED_BYTES)
        return CIP_E_FRAMING;
    m -= CIP_CRC_BYTES;
    if (cip_crc16(payload, m) != cip_get_u16(payload + m))
        return CIP_E_CRC;
    *payload_n = m;
    return CIP_OK;
}

static cip_err_t check_text(const uint8_t text[16])
{
    size_t end = 16;
    while (end > 0 && text[end - 1] == 0)
        end--;
    for (size_t i = 0; i < end; i++)
        if (text[i] < 0x20 || text[i] > 0x7E)
            return CIP_E_FIELD;
    return CIP_OK;
}

cip_err_t cip_decode_payload(const uint8_t *p, size_t n, uint8_t version, cip_msg_t *m)
{
    memset(m, 0, sizeof *m);
    m->version = p[0];
    m->type = p[1];
    m->seq = cip_get_u32(p + 2);
    if (m->version != version)
        return CIP_E_VERSION;
    size_t want = cip_payload_size(m->type);
    if (want == 0)
        return CIP_E_UNKNOWN_TYPE;
    if (n != want)
        return CIP_E_LENGTH;
    switch (m->type) {
    case CIP_T_COMMAND:
        m->u.command.rate_millisteps_s = cip_u32_to_i32(cip_get_u32(p + 6));
        m->u.command.expires_us = cip_get_u32(p + 10);
        m->u.command.state_seq = cip_get_u32(p + 14);
        break;
    case CIP_T_CONFIG:
        m->u.config.max_rate_millisteps_s = cip_get_u32(p + 6);
        m->u.config.accel_steps_s2 = cip_get_u32(p + 10);
        m->u.config.decel_steps_s2 = cip_get_u32(p + 14);
        m->u.config.command_timeout_us = cip_get_u32(p + 18);
        m->u.config.end_stop_mode = p[22];
        break;
    case CIP_T_ARM:
        m->u.arm.state_t_us = cip_get_u32(p + 6);
        break;
    case CIP_T_STATE: {
        cip_state_t *s = &m->u.state;
        s->t_us = cip_get_u32(p + 6);
        s->cart_counts = cip_u32_to_i32(cip_get_u32(p + 10));
        s->pendulum_counts = cip_u32_to_i32(cip_get_u32(p + 14));
        s->steps_total = cip_u32_to_i32(cip_get_u32(p + 18));
        s->rate_millisteps_s = cip_u32_to_i32(cip_get_u32(p + 22));
        s->command_seq = cip_get_u32(p + 26);
        s->command_rx_us = cip_get_u32(p + 30);
        s->mode = p[34];
        s->status = cip_get_u16(p + 35);
        s->faults = cip_get_u16(p + 37);
        s->rx_errors = cip_get_u16(p + 39);
        s->commands_dropped = cip_get_u16(p + 41);
        break;
    }
    case CIP_T_IDENTITY: {
        cip_identity_t *d = &m->u.identity;
        d->request_seq = cip_get_u32(p + 6);
        memcpy(d->firmware_id, p + 10, 16);
        d->firmware_version = cip_get_u32(p + 26);
        d->tick_us = cip_get_u32(p + 30);
        d->cart_counts_per_m = cip_get_u32(p + 34);
        d->pendulum_counts_per_rev = cip_get_u32(p + 38);
        d->steps_per_m = cip_get_u32(p + 42);
        d->max_rate_millisteps_s = cip_get_u32(p + 46);
        d->max_accel_steps_s2 = cip_get_u32(p + 50);
        d->min_command_timeout_us = cip_get_u32(p + 54);
        d->max_command_timeout_us = cip_get_u32(p + 58);
        d->end_stop_modes = p[62];
        if (check_text(d->firmware_id) != CIP_OK)
            return CIP_E_FIELD;
        break;
    }
    case CIP_T_ACK:
        m->u.ack.request_seq = cip_get_u32(p + 6);
        m->u.ack.request_type = p[10];
        m->u.ack.rx_us = cip_get_u32(p + 11);
        break;
    case CIP_T_NAK:
        m->u.nak.request_seq = cip_get_u32(p + 6);
        m->u.nak.request_type = p[10];
        m->u.nak.reason = p[11];
        m->u.nak.field_offset = p[12];
        m->u.nak.detail = cip_get_u32(p + 13);
        break;
    default:
        break;
    }
    return CIP_OK;
}

cip_err_t cip_decode(const uint8_t *frame, size_t n, cip_msg_t *msg)
{
    uint8_t payload[CIP_MAX_DECODED_BYTES];
    size_t m = 0;
    cip_err_t err = cip_unframe(frame, n, payload, &m);
    if (err != CIP_OK)
        return err;
    return cip_decode_payload(payload, m, CIP_PROTOCOL_VERSION, msg);
}
