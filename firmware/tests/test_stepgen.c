/* Step generator, slew and ramp, encoder extension, framer and transmit buffer. */
#include <string.h>

#include "../core/cip_encoder.h"
#include "../core/cip_framer.h"
#include "../core/cip_stepgen.h"
#include "../core/cip_txbuf.h"
#include "check.h"

/* floor(a / b) for b > 0, computed independently of the generator */
static long long floor_div(long long a, long long b)
{
    long long q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

static int32_t as_i32(uint32_t u)
{
    return cip_u32_to_i32(u);
}

/* 10^6 ticks at a constant rate: steps == round(N R / 10^6) exactly, no drift. */
static void test_no_drift_constant_rates(void)
{
    const int32_t rates[] = {1, 999, 1000, 333333, 1000000, 1234567, 80000000, -7,
                             -1500001, -80000000, 399999999, -399999999};
    for (size_t i = 0; i < sizeof rates / sizeof rates[0]; i++) {
        cip_stepgen_t g;
        long long issued = 0;
        int32_t lo = INT32_MAX, hi = INT32_MIN;
        cip_stepgen_init(&g);
        for (long k = 1; k <= 1000000; k++) {
            int32_t s = cip_stepgen_advance(&g, rates[i]);
            issued += s;
            lo = s < lo ? s : lo;
            hi = s > hi ? s : hi;
        }
        long long want = floor_div(1000000LL * rates[i] + 500000, 1000000);
        CHECK_EQ(issued, want);
        CHECK_EQ(as_i32(g.steps_total), (int32_t)(uint32_t)(unsigned long long)want);
        /* per tick the count is floor or ceil of R / 10^6 */
        CHECK(hi - lo <= 1);
        CHECK(floor_div(rates[i], 1000000) <= lo && hi <= floor_div(rates[i], 1000000) + 1);
    }
}

/* A random rate sequence: after every tick, steps == round(sum of rates / 10^6). */
static void test_no_drift_random_rates(void)
{
    cip_stepgen_t g;
    long long sum = 0, issued = 0;
    uint32_t x = 7;
    cip_stepgen_init(&g);
    for (long k = 0; k < 1000000; k++) {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        int32_t rate = (int32_t)(x % 800000001u) - 400000000;
        if (k % 1000 == 0)
            rate = INT32_MIN + (int32_t)(x & 1); /* extremes of the field */
        issued += cip_stepgen_advance(&g, rate);
        sum += rate;
        if (k % 997 == 0 || k == 999999)
            CHECK_EQ(issued, floor_div(sum + 500000, 1000000));
    }
    CHECK_EQ(issued, floor_div(sum + 500000, 1000000));
    CHECK(g.phase >= -500000 && g.phase < 500000);
}

static void test_slew(void)
{
    uint16_t st = 0;
    /* towards the target by at most accel per tick */
    CHECK_EQ(cip_slew(0, 1000, 5000, 300, 0, 0, &st), 300);
    CHECK_EQ(st, CIP_ST_ACCEL_LIMITED);
    st = 0;
    CHECK_EQ(cip_slew(900, 1000, 5000, 300, 0, 0, &st), 1000);
    CHECK_EQ(st, 0);
    st = 0;
    CHECK_EQ(cip_slew(700, 1000, 5000, 300, 0, 0, &st), 1000); /* exactly accel: no flag */
    CHECK_EQ(st, 0);
    st = 0;
    CHECK_EQ(cip_slew(-100, -10000, 5000, 300, 0, 0, &st), -400);
    CHECK_EQ(st, CIP_ST_ACCEL_LIMITED | CIP_ST_RATE_LIMITED);
    st = 0;
    CHECK_EQ(cip_slew(5000, INT32_MAX, 5000, 300, 0, 0, &st), 5000);
    CHECK_EQ(st, CIP_ST_RATE_LIMITED);
    st = 0; /* end stops block motion towards them only */
    CHECK_EQ(cip_slew(0, 1000, 5000, 300, 0, 1, &st), 0);
    CHECK_EQ(st, CIP_ST_DIRECTION_BLOCKED);
    st = 0;
    CHECK_EQ(cip_slew(1000, 1000, 5000, 300, 0, 1, &st), 700); /* decelerates to 0 */
    CHECK_EQ(st, CIP_ST_DIRECTION_BLOCKED | CIP_ST_ACCEL_LIMITED);
    st = 0;
    CHECK_EQ(cip_slew(0, -1000, 5000, 2000, 0, 1, &st), -1000);
    CHECK_EQ(st, 0);
    st = 0;
    CHECK_EQ(cip_slew(0, -1000, 5000, 2000, 1, 0, &st), 0);
    CHECK_EQ(st, CIP_ST_DIRECTION_BLOCKED);
    /* the widest swing: -ceiling to +ceiling in one step with a huge accel */
    st = 0;
    CHECK_EQ(cip_slew(-(int32_t)CIP_RATE_CEILING, INT32_MAX, CIP_RATE_CEILING, 0xFFFFFFFFu, 0,
                      0, &st),
             (int32_t)CIP_RATE_CEILING);
    st = 0;
    CHECK_EQ(cip_slew(-(int32_t)CIP_RATE_CEILING, INT32_MAX, CIP_RATE_CEILING, 16000000u, 0, 0,
                      &st),
             -(int32_t)CIP_RATE_CEILING + 16000000);
}

/* The ramp from R at decel D reaches 0 after ceil(|R| / D) ticks. */
static void test_ramp_length(void)
{
    const int32_t rates[] = {80000000, -80000000, 1, -1, 1600000, 1600001, 399999999};
    const uint32_t decels[] = {1600000, 1500000, 1, 16000000, 80000000};
    for (size_t i = 0; i < sizeof rates / sizeof rates[0]; i++) {
        for (size_t j = 0; j < sizeof decels / sizeof decels[0]; j++) {
            int32_t r = rates[i];
            long long mag = r < 0 ? -(long long)r : r;
            long long want = (mag + decels[j] - 1) / decels[j];
            long long ticks = 0;
            int stopped = 0;
            if (want > 100000)
                continue;
            while (!stopped) {
                int32_t next = cip_ramp(r, decels[j], &stopped);
                ticks++;
                /* monotone towards 0, never past it */
                CHECK(r > 0 ? (next >= 0 && next < r) : (next <= 0 && next > r));
                r = next;
            }
            CHECK_EQ(r, 0);
            CHECK_EQ(ticks, want);
        }
    }
}

static void test_encoder_16_bit_wrap(void)
{
    cip_encoder_t e;
    long long truth = 0, peak = 0;
    uint32_t x = 1;
    cip_encoder_init(&e, 16, 0);
    /* up to +-32767 counts between reads, across many wraps of the 16-bit counter and of
     * the 32-bit count itself */
    for (long k = 0; k < 400000; k++) {
        x = x * 1103515245u + 12345u;
        int32_t step = (int32_t)((x >> 8) % 65535u) - 32767;
        if (k < 200000)
            step = step / 2 + 16000; /* drift upwards past 2^31 */
        truth += step;
        peak = truth > peak ? truth : peak;
        int32_t got = cip_encoder_update(&e, (uint32_t)(truth & 0xFFFF));
        if (k % 1000 == 0)
            CHECK_EQ(got, (int32_t)(uint32_t)(truth & 0xFFFFFFFFLL));
    }
    CHECK(peak > 0x80000000LL); /* the i32 count itself wrapped */
    CHECK_EQ(cip_encoder_update(&e, (uint32_t)(truth & 0xFFFF)),
             (int32_t)(uint32_t)(truth & 0xFFFFFFFFLL));
}

static void test_encoder_32_bit_and_power_on(void)
{
    cip_encoder_t e;
    cip_encoder_init(&e, 32, 0xFFFFFFFEu); /* power-on value kept, as i32 */
    CHECK_EQ(cip_encoder_update(&e, 0xFFFFFFFEu), -2);
    CHECK_EQ(cip_encoder_update(&e, 0x00000001u), 1);
    CHECK_EQ(cip_encoder_update(&e, 0x7FFFFFFFu), INT32_MAX);
    CHECK_EQ(cip_encoder_update(&e, 0x80000001u), INT32_MIN + 1); /* the i32 count wraps */
    cip_encoder_init(&e, 16, 0xFFF0u);
    CHECK_EQ(cip_encoder_update(&e, 0xFFF0u), -16);
    CHECK_EQ(cip_encoder_update(&e, 0x0010u), 16);
    CHECK_EQ(cip_encoder_update(&e, 0x8010u), 16 - 32768); /* half range: read as backwards */
    cip_encoder_init(&e, 16, 0x12345u); /* bits above the width are ignored */
    CHECK_EQ(cip_encoder_update(&e, 0x2345u), 0x2345);
}

static void feed(cip_framer_t *f, const uint8_t *b, size_t n, int *frames, int *too_long,
                 size_t *last_len)
{
    for (size_t i = 0; i < n; i++) {
        cip_framer_event_t ev = cip_framer_push(f, b[i]);
        if (ev == CIP_FRAMER_FRAME) {
            (*frames)++;
            *last_len = f->done;
        } else if (ev == CIP_FRAMER_TOO_LONG) {
            (*too_long)++;
        }
    }
}

static void test_framer(void)
{
    cip_framer_t f;
    uint8_t buf[400];
    int frames = 0, too_long = 0;
    size_t len = 0;
    cip_framer_init(&f);
    const uint8_t empties[] = {0, 0, 0, 5, 6, 0, 0};
    feed(&f, empties, sizeof empties, &frames, &too_long, &len);
    CHECK_EQ(frames, 1);
    CHECK_EQ(len, 2);
    /* 127 bytes then the delimiter: the longest frame */
    memset(buf, 0x11, sizeof buf);
    buf[127] = 0;
    feed(&f, buf, 128, &frames, &too_long, &len);
    CHECK_EQ(frames, 2);
    CHECK_EQ(len, 127);
    CHECK_EQ(too_long, 0);
    /* 128 bytes: too long, reported once, dropped up to the next 0x00 */
    buf[127] = 0x11;
    buf[300] = 0;
    feed(&f, buf, 301, &frames, &too_long, &len);
    CHECK_EQ(frames, 2);
    CHECK_EQ(too_long, 1);
    /* and the stream resynchronises at once */
    const uint8_t next[] = {3, 1, 2, 0};
    feed(&f, next, sizeof next, &frames, &too_long, &len);
    CHECK_EQ(frames, 3);
    CHECK_EQ(len, 3);
    CHECK(memcmp(f.buf, next, 3) == 0);
}

static void test_txbuf(void)
{
    static cip_txbuf_t t;
    uint8_t frame[100], out[CIP_TX_BUFFER_BYTES];
    const uint8_t *p;
    size_t got = 0, n;
    cip_txbuf_init(&t);
    for (int i = 0; i < 100; i++)
        frame[i] = (uint8_t)i;
    for (int i = 0; i < 10; i++)
        CHECK(cip_txbuf_put(&t, frame, 100));
    CHECK(!cip_txbuf_put(&t, frame, 25)); /* 1000 used: 25 do not fit, none is written */
    CHECK(cip_txbuf_put(&t, frame, 24));
    CHECK_EQ(t.used, 1024);
    CHECK_EQ(t.frames_dropped, 1);
    n = cip_txbuf_peek(&t, &p);
    CHECK_EQ(n, 1024);
    cip_txbuf_consume(&t, 950);
    CHECK(cip_txbuf_put(&t, frame, 100)); /* wraps around the end */
    while ((n = cip_txbuf_peek(&t, &p)) != 0) {
        memcpy(out + got, p, n);
        got += n;
        cip_txbuf_consume(&t, n);
    }
    CHECK_EQ(got, 174);
    CHECK_EQ(out[0], 50); /* byte 950 of the stream: frame 9 at 50 */
    CHECK_EQ(out[50], 0);  /* the 24-byte frame */
    CHECK_EQ(out[74], 0);  /* the wrapped frame, in order */
    CHECK_EQ(out[173], 99);
}

const test_case_t stepgen_tests[] = {
    {"stepgen_no_drift_constant_rates_1e6_ticks", test_no_drift_constant_rates},
    {"stepgen_no_drift_random_rates_1e6_ticks", test_no_drift_random_rates},
    {"stepgen_slew_limits", test_slew},
    {"stepgen_ramp_length", test_ramp_length},
    {"encoder_16_bit_wrap", test_encoder_16_bit_wrap},
    {"encoder_32_bit_and_power_on", test_encoder_32_bit_and_power_on},
    {"framer_delimiters_and_too_long", test_framer},
    {"txbuf_whole_frames", test_txbuf},
    {0, 0},
};
