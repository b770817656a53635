/* The codec against the spec's examples, known COBS vectors and the golden vector file. */
#include <stdlib.h>
#include <string.h>

#include "../core/cip_codec.h"
#include "check.h"
#include "msgfields.h"

/* The bitwise CRC of the spec, section 2. */
static uint16_t crc_bitwise(const uint8_t *p, size_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--) {
        crc = (uint16_t)(crc ^ (uint16_t)(*p++ << 8));
        for (int i = 0; i < 8; i++)
            crc = (uint16_t)((crc & 0x8000) ? (crc << 1) ^ 0x1021 : crc << 1);
    }
    return crc;
}

static void test_crc(void)
{
    const uint8_t check[] = "123456789";
    uint8_t buf[300];
    uint32_t x = 12345;
    CHECK_EQ(cip_crc16(check, 9), 0x29B1);
    CHECK_EQ(cip_crc16(check, 0), 0xFFFF);
    for (int b = 0; b < 256; b++) {
        uint8_t byte = (uint8_t)b;
        CHECK_EQ(cip_crc16(&byte, 1), crc_bitwise(&byte, 1));
    }
    for (int trial = 0; trial < 200; trial++) {
        size_t n = (size_t)trial + 1;
        for (size_t i = 0; i < n; i++) {
            x = x * 1103515245u + 12345u;
            buf[i] = (uint8_t)(x >> 16);
        }
        CHECK_EQ(cip_crc16(buf, n), crc_bitwise(buf, n));
    }
}

static void check_cobs(const char *in_hex, const char *out_hex)
{
    unsigned char in[400], want[400], got[400], back[400];
    int n = hex_decode(in_hex, in, sizeof in), m = hex_decode(out_hex, want, sizeof want);
    size_t w, r = 0;
    CHECK(n >= 0 && m >= 0);
    w = cip_cobs_encode(in, (size_t)n, got, sizeof got);
    CHECK_EQ(w, m);
    CHECK(w == (size_t)m && memcmp(got, want, w) == 0);
    CHECK_EQ(cip_cobs_decode(want, (size_t)m, back, sizeof back, &r), CIP_OK);
    CHECK_EQ(r, n);
    CHECK(r == (size_t)n && memcmp(back, in, r) == 0);
}

static void repeat_hex(char *out, int from, int to)
{
    static const char digits[] = "0123456789abcdef";
    for (int v = from; v <= to; v++) {
        *out++ = digits[(v >> 4) & 15];
        *out++ = digits[v & 15];
    }
    *out = 0;
}

/* The examples of Cheshire and Baker's paper as commonly tabulated. */
static void test_cobs_known(void)
{
    char a[600], b[600];
    check_cobs("", "01");
    check_cobs("00", "0101");
    check_cobs("0000", "010101");
    check_cobs("00110000", "0102110101");
    check_cobs("11220033", "0311220233");
    check_cobs("11223344", "0511223344");
    check_cobs("11000000", "0211010101");
    repeat_hex(a, 1, 254); /* 01..FE: one full block */
    strcpy(b, "ff");
    strcat(b, a);
    check_cobs(a, b);
    strcpy(b, "00");
    strcat(b, a);
    char c[600] = "01ff";
    strcat(c, a);
    check_cobs(b, c); /* 00 01..FE */
    /* The worked example of section 2. */
    check_cobs("010601000000" "81f0", "0401060101010381f0");
}

static void test_cobs_errors(void)
{
    const uint8_t past_end[] = {0x05, 0x01, 0x02, 0x03};
    const uint8_t zero_inside[] = {0x03, 0x01, 0x00, 0x01};
    const uint8_t lone_zero_code[] = {0x00};
    uint8_t out[16];
    size_t n = 0;
    CHECK_EQ(cip_cobs_decode(past_end, 4, out, sizeof out, &n), CIP_E_FRAMING);
    CHECK_EQ(cip_cobs_decode(zero_inside, 4, out, sizeof out, &n), CIP_E_FRAMING);
    CHECK_EQ(cip_cobs_decode(lone_zero_code, 1, out, sizeof out, &n), CIP_E_FRAMING);
    CHECK_EQ(cip_cobs_decode(past_end, 4, out, 2, &n), CIP_E_FRAMING); /* no room */
    /* encoding into too small a buffer fails instead of overrunning */
    CHECK_EQ(cip_cobs_encode(past_end, 4, out, 4), 0);
    CHECK_EQ(cip_cobs_encode(past_end, 4, out, 5), 5);
}

static void test_worked_example(void)
{
    cip_msg_t m;
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    const uint8_t want[] = {0x04, 0x01, 0x06, 0x01, 0x01, 0x01, 0x03, 0x81, 0xF0, 0x00};
    memset(&m, 0, sizeof m);
    m.version = 1;
    m.type = CIP_T_PING;
    m.seq = 1;
    size_t n = cip_encode(&m, wire, sizeof wire);
    CHECK_EQ(n, sizeof want);
    CHECK(memcmp(wire, want, sizeof want) == 0);
    CHECK_EQ(cip_encode(&m, wire, 9), 0); /* one byte short */
    cip_msg_t back;
    CHECK_EQ(cip_decode(want, sizeof want - 1, &back), CIP_OK);
    CHECK_EQ(back.type, CIP_T_PING);
    CHECK_EQ(back.seq, 1);
}

static void test_payload_sizes(void)
{
    CHECK_EQ(cip_payload_size(CIP_T_COMMAND), 18);
    CHECK_EQ(cip_payload_size(CIP_T_STATE), 43);
    CHECK_EQ(cip_payload_size(CIP_T_IDENTITY), 63);
    CHECK_EQ(cip_payload_size(0x00), 0);
    CHECK_EQ(cip_payload_size(0x07), 0);
    CHECK_EQ(cip_payload_size(0x80), 0);
    /* The field tables add up to the payload sizes. */
    static const uint8_t all[] = {1, 2, 3, 4, 5, 6, 0x81, 0x82, 0x83, 0x84};
    static const size_t width[] = {1, 2, 4, 4, 16};
    for (size_t i = 0; i < sizeof all; i++) {
        size_t count, sum = CIP_HEADER_BYTES;
        const msg_field_t *f = msg_fields(all[i], &count);
        for (size_t j = 0; j < count; j++)
            sum += width[f[j].kind];
        CHECK_EQ(sum, cip_payload_size(all[i]));
    }
    /* STATE on the wire: 47 bytes (section 1). */
    cip_msg_t m;
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    memset(&m, 0, sizeof m);
    m.version = 1;
    m.type = CIP_T_STATE;
    CHECK_EQ(cip_encode(&m, wire, sizeof wire), 47);
    m.type = CIP_T_COMMAND;
    CHECK_EQ(cip_encode(&m, wire, sizeof wire), 22);
}

/* One valid line: fields set from the line, encoded; the frame decoded, fields compared. */
static int vector_valid(const char *name, const char *type_name, char *rest, int *bad)
{
    int type = msg_type_from_name(type_name);
    cip_msg_t m, d;
    unsigned char frame[600], wire[CIP_MAX_WIRE_BYTES];
    int frame_n = -1;
    size_t count, seen = 0;
    const msg_field_t *f;
    int seq_seen = 0;
    if (type < 0) {
        fprintf(stderr, "vector %s: unknown type %s\n", name, type_name);
        return (*bad)++, 0;
    }
    memset(&m, 0, sizeof m);
    m.version = CIP_PROTOCOL_VERSION;
    m.type = (uint8_t)type;
    f = msg_fields((uint8_t)type, &count);
    long long values[32];
    for (char *tok = strtok(rest, " "); tok; tok = strtok(NULL, " ")) {
        char *eq = strchr(tok, '=');
        if (!eq) {
            fprintf(stderr, "vector %s: token %s has no '='\n", name, tok);
            return (*bad)++, 0;
        }
        *eq = 0;
        const char *key = tok, *value = eq + 1;
        if (strcmp(key, "frame") == 0) {
            frame_n = hex_decode(value, frame, sizeof frame);
            continue;
        }
        if (strcmp(key, "seq") == 0) {
            m.seq = (uint32_t)strtoll(value, NULL, 10);
            seq_seen = 1;
            continue;
        }
        size_t j;
        for (j = 0; j < count; j++)
            if (strcmp(f[j].name, key) == 0)
                break;
        if (j == count || j != seen) {
            fprintf(stderr, "vector %s: field %s unknown or out of table order\n", name, key);
            return (*bad)++, 0;
        }
        seen++;
        if (f[j].kind == F_STR16) {
            if (hex_decode(value, msg_text(&m, &f[j]), 16) != 16) {
                fprintf(stderr, "vector %s: %s is not 32 hex digits\n", name, key);
                return (*bad)++, 0;
            }
        } else {
            values[j] = strtoll(value, NULL, 10);
            msg_set(&m, &f[j], values[j]);
        }
    }
    if (!seq_seen || seen != count || frame_n < 1 || frame[frame_n - 1] != 0) {
        fprintf(stderr, "vector %s: incomplete line\n", name);
        return (*bad)++, 0;
    }
    size_t n = cip_encode(&m, wire, sizeof wire);
    if (n != (size_t)frame_n || memcmp(wire, frame, n) != 0) {
        fprintf(stderr, "vector %s: encoding differs from its frame\n", name);
        (*bad)++;
    }
    cip_err_t err = cip_decode(frame, (size_t)frame_n - 1, &d);
    if (err != CIP_OK) {
        fprintf(stderr, "vector %s: decoding failed with %s\n", name, cip_err_name(err));
        return (*bad)++, 1;
    }
    int ok = d.type == m.type && d.seq == m.seq && d.version == 1;
    for (size_t j = 0; j < count; j++) {
        if (f[j].kind == F_STR16)
            ok &= memcmp(msg_text(&d, &f[j]), msg_text(&m, &f[j]), 16) == 0;
        else
            ok &= msg_get(&d, &f[j]) == values[j];
    }
    if (!ok) {
        fprintf(stderr, "vector %s: decoded fields differ\n", name);
        (*bad)++;
    }
    return 1;
}

static int vector_invalid(const char *name, char *rest, int *bad)
{
    char *cls = strtok(rest, " ");
    char *frame_tok = strtok(NULL, " ");
    unsigned char frame[600];
    cip_msg_t d;
    if (!cls || !frame_tok || strncmp(frame_tok, "frame=", 6) != 0) {
        fprintf(stderr, "vector %s: malformed ERROR line\n", name);
        return (*bad)++, 0;
    }
    int n = hex_decode(frame_tok + 6, frame, sizeof frame);
    if (n < 1 || frame[n - 1] != 0) {
        fprintf(stderr, "vector %s: frame does not end with 00\n", name);
        return (*bad)++, 0;
    }
    cip_err_t err = cip_decode(frame, (size_t)n - 1, &d);
    if (strcmp(cip_err_name(err), cls) != 0) {
        fprintf(stderr, "vector %s: got %s, want %s\n", name, cip_err_name(err), cls);
        (*bad)++;
    }
    return 1;
}

static void test_vector_file(void)
{
    FILE *fp = fopen(vectors_path, "r");
    char line[1100];
    int valid = 0, invalid = 0, bad = 0;
    CHECK(fp != NULL);
    if (!fp) {
        fprintf(stderr, "cannot open %s\n", vectors_path);
        return;
    }
    while (fgets(line, sizeof line, fp)) {
        line[strcspn(line, "\r\n")] = 0;
        if (line[0] == '#' || line[0] == 0)
            continue;
        char name[128], kind[32];
        int used = 0;
        if (sscanf(line, "%127s %31s %n", name, kind, &used) < 2) {
            fprintf(stderr, "malformed vector line: %s\n", line);
            bad++;
            continue;
        }
        if (strcmp(kind, "ERROR") == 0)
            invalid += vector_invalid(name, line + used, &bad);
        else
            valid += vector_valid(name, kind, line + used, &bad);
    }
    fclose(fp);
    CHECK_EQ(bad, 0);
    /* The file holds vectors of every kind: guard against reading an empty or cut file. */
    CHECK(valid >= 25);
    CHECK(invalid >= 25);
    printf("vectors: %d valid, %d invalid\n", valid, invalid);
}

/* The decoding order: a frame failing several checks names the first. */
static void test_decoding_order(void)
{
    uint8_t payload[CIP_MAX_PAYLOAD_BYTES], wire[CIP_MAX_WIRE_BYTES];
    cip_msg_t m;
    memset(payload, 0, sizeof payload);
    payload[0] = 2; /* wrong version, unknown type, wrong length */
    payload[1] = 0x7F;
    size_t n = cip_frame_payload(payload, 9, wire, sizeof wire);
    CHECK_EQ(cip_decode(wire, n - 1, &m), CIP_E_VERSION);
    CHECK_EQ(m.type, 0x7F); /* the header is reported for the NAK */
    payload[0] = 1;
    n = cip_frame_payload(payload, 9, wire, sizeof wire);
    CHECK_EQ(cip_decode(wire, n - 1, &m), CIP_E_UNKNOWN_TYPE);
    payload[1] = CIP_T_IDENTITY; /* right type, wrong length, bad text */
    payload[10] = 0x01;
    n = cip_frame_payload(payload, 62, wire, sizeof wire);
    CHECK_EQ(cip_decode(wire, n - 1, &m), CIP_E_LENGTH);
    n = cip_frame_payload(payload, 63, wire, sizeof wire);
    CHECK_EQ(cip_decode(wire, n - 1, &m), CIP_E_FIELD);
    /* all-NUL and full 16-character names are valid */
    payload[10] = 0;
    n = cip_frame_payload(payload, 63, wire, sizeof wire);
    CHECK_EQ(cip_decode(wire, n - 1, &m), CIP_OK);
    memset(payload + 10, 'A', 16);
    n = cip_frame_payload(payload, 63, wire, sizeof wire);
    CHECK_EQ(cip_decode(wire, n - 1, &m), CIP_OK);
    /* payload bounds of the framer of section 2 */
    CHECK_EQ(cip_frame_payload(payload, 5, wire, sizeof wire), 0);
    CHECK_EQ(cip_frame_payload(payload, 125, wire, sizeof wire), 0);
    CHECK(cip_frame_payload(payload, 124, wire, sizeof wire) > 0);
}

const test_case_t codec_tests[] = {
    {"crc16", test_crc},
    {"cobs_known_vectors", test_cobs_known},
    {"cobs_errors", test_cobs_errors},
    {"worked_example_ping", test_worked_example},
    {"payload_sizes", test_payload_sizes},
    {"golden_vector_file", test_vector_file},
    {"decoding_order", test_decoding_order},
    {0, 0},
};
