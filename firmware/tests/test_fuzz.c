/* Random and corrupted frames into the decoder, the frame splitter and the device, under
 * the sanitizers, with a fixed seed and a bounded number of iterations. */
#include <string.h>

#include "../core/cip_codec.h"
#include "../core/cip_framer.h"
#include "check.h"
#include "msgfields.h"
#include "rig.h"

#define DECODER_ITERATIONS 200000L
#define STREAM_TICKS 30000L

static uint64_t rng_state = 0x9E3779B97F4A7C15ull;

static uint32_t rnd(void)
{
    /* xorshift64* */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (uint32_t)((rng_state * 0x2545F4914F6CDD1Dull) >> 32);
}

static uint32_t below(uint32_t n)
{
    return n ? rnd() % n : 0;
}

static const uint8_t all_types[] = {1, 2, 3, 4, 5, 6, 0x81, 0x82, 0x83, 0x84};

static void random_message(cip_msg_t *m)
{
    size_t count;
    memset(m, 0, sizeof *m);
    m->version = 1;
    m->type = all_types[below(sizeof all_types)];
    m->seq = rnd();
    const msg_field_t *f = msg_fields(m->type, &count);
    for (size_t i = 0; i < count; i++) {
        if (f[i].kind == F_STR16) {
            uint8_t *t = msg_text(m, &f[i]);
            size_t len = below(17);
            for (size_t j = 0; j < len; j++)
                t[j] = (uint8_t)(0x20 + below(95));
        } else {
            uint32_t v = rnd();
            if (below(4) == 0) /* values with zero bytes stress COBS */
                v &= 0xFF00FF00u >> below(9);
            msg_set(m, &f[i], (long long)(f[i].kind == F_I32 ? (long long)cip_u32_to_i32(v) : v));
        }
    }
}

/* Decode, and if the frame is accepted, it must be the canonical encoding of what it
 * decoded to (COBS frames of v1 sizes have exactly one encoding). */
static int decode_checked(const uint8_t *frame, size_t n, cip_msg_t *out)
{
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    cip_err_t err = cip_decode(frame, n, out);
    if (err == CIP_OK) {
        size_t w = cip_encode(out, wire, sizeof wire);
        CHECK(w == n + 1 && memcmp(wire, frame, n) == 0);
    }
    return (int)err;
}

static void test_decoder_fuzz(void)
{
    uint8_t wire[CIP_MAX_WIRE_BYTES], frame[300], raw[CIP_MAX_DECODED_BYTES];
    long undetected = 0, crc_errors = 0, accepted = 0;
    cip_msg_t m, d;
    for (long it = 0; it < DECODER_ITERATIONS; it++) {
        random_message(&m);
        size_t n = cip_encode(&m, wire, sizeof wire) - 1;
        /* a clean frame round-trips */
        CHECK_EQ(decode_checked(wire, n, &d), CIP_OK);
        CHECK(d.type == m.type && d.seq == m.seq);
        memcpy(frame, wire, n);
        size_t len = n;
        switch (below(7)) {
        case 0: { /* one bit flipped in payload or CRC, before COBS: the CRC catches it */
            uint8_t payload[CIP_MAX_PAYLOAD_BYTES];
            size_t pn = cip_encode_payload(&m, payload);
            memcpy(raw, payload, pn);
            cip_put_u16(raw + pn, cip_crc16(payload, pn));
            raw[below((uint32_t)pn + 2)] ^= (uint8_t)(1u << below(8));
            len = cip_cobs_encode(raw, pn + 2, frame, sizeof frame);
            CHECK_EQ(cip_decode(frame, len, &d), CIP_E_CRC);
            continue;
        }
        case 1: /* bits flipped in the encoded frame */
            for (uint32_t k = 0, flips = 1 + below(3); k < flips; k++)
                frame[below((uint32_t)len)] ^= (uint8_t)(1u << below(8));
            break;
        case 2: /* a byte replaced */
            frame[below((uint32_t)len)] = (uint8_t)rnd();
            break;
        case 3: /* a byte inserted */
            if (len < sizeof frame - 1) {
                size_t at = below((uint32_t)len + 1);
                memmove(frame + at + 1, frame + at, len - at);
                frame[at] = (uint8_t)rnd();
                len++;
            }
            break;
        case 4: /* a byte deleted */
        {
            size_t at = below((uint32_t)len);
            memmove(frame + at, frame + at + 1, len - at - 1);
            len--;
            break;
        }
        case 5: /* truncated */
            len = below((uint32_t)len);
            break;
        default: /* garbage of any length up to 2 x the maximum */
            len = below(2 * CIP_MAX_WIRE_BYTES);
            for (size_t i = 0; i < len; i++)
                frame[i] = (uint8_t)rnd();
            break;
        }
        int err = decode_checked(frame, len, &d);
        crc_errors += err == CIP_E_CRC;
        if (err == CIP_OK) {
            accepted++;
            uint8_t a[CIP_MAX_PAYLOAD_BYTES], b[CIP_MAX_PAYLOAD_BYTES];
            size_t na = cip_encode_payload(&m, a), nb = cip_encode_payload(&d, b);
            undetected += na != nb || memcmp(a, b, na) != 0;
        }
    }
    /* About 1 in 65536 random corruptions passes a CRC-16; 200k iterations give a few. */
    CHECK(crc_errors > DECODER_ITERATIONS / 4);
    CHECK(undetected < 50);
    printf("decoder fuzz: %ld iterations, %ld CRC errors, %ld accepted (%ld corrupted)\n",
           DECODER_ITERATIONS, crc_errors, accepted, undetected);
}

/* A byte stream of valid, corrupted and random frames into the framer and the device. */
static void test_stream_fuzz(void)
{
    static rig_t rig;
    cip_framer_t f;
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    long frames = 0, armed_ticks = 0, too_long = 0;
    rig_init(&rig, 0xFFF00000u); /* crosses the 32-bit wrap of device time */
    cip_framer_init(&f);
    for (long k = 0; k < STREAM_TICKS; k++) {
        uint32_t burst = below(6);
        for (uint32_t b = 0; b < burst; b++) {
            cip_msg_t m;
            uint32_t pick = below(16);
            if (pick < 6) {
                m = msg_command((int32_t)rnd() % 500000000, rig.state_t_us + below(40000),
                                rig.state_seq);
            } else if (pick < 7) {
                m = msg_arm(rig.state_t_us - below(3) * 30000u);
            } else if (pick < 8) {
                m = msg_config(1 + below(500000000), 1 + below(20000000), 1 + below(20000000),
                               below(1200000), (uint8_t)below(3));
            } else if (pick < 9) {
                m = msg_simple((uint8_t)(2 + below(5)));
            } else {
                random_message(&m);
            }
            m.version = below(50) ? 1 : (uint8_t)rnd();
            m.seq = below(20) ? rig.host_seq++ : rnd();
            size_t n = cip_encode(&m, wire, sizeof wire);
            uint32_t damage = below(10);
            if (damage == 0)
                wire[below((uint32_t)n)] ^= (uint8_t)rnd();
            else if (damage == 1)
                n = below((uint32_t)n) + 1;
            for (size_t i = 0; i < n; i++) {
                cip_framer_event_t ev = cip_framer_push(&f, wire[i]);
                if (ev == CIP_FRAMER_FRAME) {
                    frames++;
                    rig_raw(&rig, f.buf, f.done, rig.in.t_us - below(1000));
                } else if (ev == CIP_FRAMER_TOO_LONG) {
                    too_long++;
                    cip_device_rx_error(&rig.dev);
                }
            }
            if (below(8) == 0) { /* raw noise, long runs without a delimiter too */
                for (uint32_t i = 0, len = below(300); i < len; i++) {
                    cip_framer_event_t ev = cip_framer_push(&f, (uint8_t)(rnd() | 1));
                    if (ev == CIP_FRAMER_TOO_LONG) {
                        too_long++;
                        cip_device_rx_error(&rig.dev);
                    }
                }
            }
        }
        rig.in.end_stop_neg = below(200) == 0;
        rig.in.end_stop_pos = below(200) == 0;
        rig.in.driver_fault = below(500) == 0;
        rig_tick(&rig);
        const cip_state_t *s = &rig.state;
        int on = s->mode == CIP_MODE_ARMED || s->mode == CIP_MODE_RAMPING;
        CHECK(s->mode <= CIP_MODE_FAULT);
        CHECK_EQ(rig.out.outputs_enabled, on);
        CHECK_EQ(!!(s->status & CIP_ST_OUTPUTS_ENABLED), on);
        if (!on)
            CHECK_EQ(s->rate_millisteps_s, 0);
        long long mag = s->rate_millisteps_s < 0 ? -(long long)s->rate_millisteps_s
                                                : s->rate_millisteps_s;
        CHECK(mag <= (long long)rig.board.max_rate_millisteps_s);
        if (rig.in.driver_fault)
            CHECK_EQ(s->mode, CIP_MODE_FAULT);
        armed_ticks += s->mode == CIP_MODE_ARMED;
    }
    CHECK_EQ(rig.bad_frames, 0);
    CHECK(armed_ticks > 100); /* the fuzz did reach the armed paths */
    CHECK(too_long > 0);
    printf("stream fuzz: %ld ticks, %ld frames, %ld too long, %ld armed ticks, rx_errors %u\n",
           STREAM_TICKS, frames, too_long, armed_ticks, (unsigned)rig.state.rx_errors);
}

const test_case_t fuzz_tests[] = {
    {"fuzz_decoder_200k", test_decoder_fuzz},
    {"fuzz_stream_into_device", test_stream_fuzz},
    {0, 0},
};
