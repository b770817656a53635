/*
 * cip_bench: the work of the firmware core per 1 ms tick, natively.
 *
 * One tick here is what the firmware does for one tick of a closed loop: the 22 bytes
 * of one COMMAND through the frame splitter into the receive queue, then the tick
 * (decode the COMMAND, the state machine, the slew or the stop ramp, the step
 * generator, encode STATE into the transmit buffer), then draining the transmit
 * buffer (no UART). A cycle of 2000 ticks repeats: an ARM, 1500 ticks of COMMANDs
 * with a triangle-wave target of +-1 m/s (the acceleration limit acts on the turns),
 * then 500 ticks without COMMANDs (timeout, ramp to rest, DISARMED). A second
 * measurement is the worst tick: 16 COMMANDs (a full receive queue) in every tick.
 *
 *   cip_bench [--ticks N] [--runs R]
 * prints median, p99 and max ns per tick of each run and the median over the runs;
 *   cip_bench --quiet [--worst] [--ticks N]
 * runs the typical (or the worst-case) cycle untimed, for callgrind.
 * Under valgrind --tool=callgrind --toggle-collect=bench_tick it counts instructions
 * of bench_tick alone (see the Makefile's callgrind target).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "../core/cip_codec.h"
#include "../core/cip_device.h"
#include "../core/cip_framer.h"
#include "../paper_board.h"

#define MAX_TICKS 2000000L
#define CYCLE 2000L

static cip_board_t board;
static cip_device_t dev;
static cip_framer_t framer;
static cip_txbuf_t tx;
static cip_inputs_t in;
static uint32_t host_seq;
static uint32_t last_state_seq;
static long long sink;

static size_t host_frame(cip_msg_t *m, uint8_t *wire)
{
    m->version = 1;
    m->seq = host_seq++;
    return cip_encode(m, wire, CIP_MAX_WIRE_BYTES);
}

static size_t command_frame(long k, uint8_t *wire)
{
    cip_msg_t m;
    long phase = k % 400; /* triangle: 0 -> +1 m/s -> 0 -> -1 m/s over 400 ticks */
    long tri = phase < 200 ? phase - 100 : 300 - phase;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_COMMAND;
    m.u.command.rate_millisteps_s = (int32_t)(tri * 800000L);
    m.u.command.expires_us = in.t_us + 20000u;
    m.u.command.state_seq = last_state_seq;
    return host_frame(&m, wire);
}

/* One tick of work; not inlined so that callgrind can count it alone. */
__attribute__((noinline)) void bench_tick(const uint8_t *rx, size_t rx_n);
__attribute__((noinline)) void bench_tick(const uint8_t *rx, size_t rx_n)
{
    cip_outputs_t out;
    const uint8_t *data;
    size_t n;
    for (size_t i = 0; i < rx_n; i++)
        if (cip_framer_push(&framer, rx[i]) == CIP_FRAMER_FRAME)
            cip_device_receive(&dev, framer.buf, framer.done, in.t_us - 300u);
    cip_device_tick(&dev, &in, &tx, &out);
    while ((n = cip_txbuf_peek(&tx, &data)) != 0) {
        sink += data[n - 1];
        cip_txbuf_consume(&tx, n);
    }
    sink += out.steps;
}

static void setup(void)
{
    cip_msg_t m;
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    cip_paper_board(&board, "cip-bench");
    cip_device_init(&dev, &board);
    cip_framer_init(&framer);
    cip_txbuf_init(&tx);
    memset(&in, 0, sizeof in);
    host_seq = 0;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_CONFIG;
    m.u.config.max_rate_millisteps_s = 84000000u;
    m.u.config.accel_steps_s2 = 1680000u;
    m.u.config.decel_steps_s2 = 1680000u;
    m.u.config.command_timeout_us = 20000u;
    size_t n = host_frame(&m, wire);
    bench_tick(wire, n);
    in.t_us += 1000u;
}

static int cmp_long(const void *a, const void *b)
{
    long x = *(const long *)a, y = *(const long *)b;
    return (x > y) - (x < y);
}

static long now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1000000000L + ts.tv_nsec;
}

static long durations[MAX_TICKS];

/* Run ticks of the cycle; durations[] filled when timed. Returns ARMED ticks. */
static long run(long ticks, int timed, int worst)
{
    uint8_t wire[CIP_MAX_WIRE_BYTES * 16];
    long armed = 0;
    setup();
    for (long k = 0; k < ticks; k++) {
        long c = k % CYCLE;
        size_t n = 0;
        if (c == 0) {
            cip_msg_t m;
            memset(&m, 0, sizeof m);
            m.type = CIP_T_ARM;
            m.u.arm.state_t_us = in.t_us - 1000u;
            n = host_frame(&m, wire);
        } else if (c < 1500 || worst) {
            int count = worst ? 16 : 1;
            for (int i = 0; i < count; i++)
                n += command_frame(k, wire + n);
        }
        long t0 = timed ? now_ns() : 0;
        bench_tick(wire, n);
        if (timed)
            durations[k] = now_ns() - t0;
        last_state_seq = dev.tx_seq - 1u;
        armed += dev.mode == CIP_MODE_ARMED;
        in.t_us += 1000u;
    }
    return armed;
}

static void report(const char *what, long ticks, long *median_out)
{
    qsort(durations, (size_t)ticks, sizeof durations[0], cmp_long);
    long median = durations[ticks / 2];
    long p99 = durations[(ticks * 99 + 99) / 100 - 1]; /* nearest rank */
    printf("%s: %ld ticks, median %ld ns, p99 %ld ns, max %ld ns\n", what, ticks, median,
           p99, durations[ticks - 1]);
    *median_out = median;
}

int main(int argc, char **argv)
{
    long ticks = 200000, runs = 5;
    int quiet = 0, worst_only = 0;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--ticks") == 0 && i + 1 < argc)
            ticks = strtol(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--runs") == 0 && i + 1 < argc)
            runs = strtol(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--quiet") == 0)
            quiet = 1;
        else if (strcmp(argv[i], "--worst") == 0)
            worst_only = 1;
        else {
            fprintf(stderr, "usage: cip_bench [--ticks N] [--runs R] [--quiet [--worst]]\n");
            return 2;
        }
    }
    if (ticks < 100 || ticks > MAX_TICKS || runs < 1 || runs > 99) {
        fprintf(stderr, "cip_bench: --ticks must be in [100, %ld], --runs in [1, 99]\n",
                MAX_TICKS);
        return 2;
    }
    if (quiet) { /* for callgrind: the typical (or the worst) cycle, untimed */
        long armed = run(ticks, 0, worst_only);
        printf("ticks %ld armed %ld sink %lld\n", ticks, armed, sink);
        return 0;
    }
    long medians[99], worst[99];
    for (long r = 0; r < runs; r++) {
        long armed = run(ticks, 1, 0);
        char what[64];
        snprintf(what, sizeof what, "run %ld typical (%ld armed)", r + 1, armed);
        report(what, ticks, &medians[r]);
    }
    for (long r = 0; r < runs; r++) {
        run(ticks / 10, 1, 1);
        char what[64];
        snprintf(what, sizeof what, "run %ld worst (16 COMMANDs per tick)", r + 1);
        report(what, ticks / 10, &worst[r]);
    }
    qsort(medians, (size_t)runs, sizeof medians[0], cmp_long);
    qsort(worst, (size_t)runs, sizeof worst[0], cmp_long);
    printf("median over %ld runs: typical %ld ns per tick, worst case %ld ns per tick "
           "(sink %lld)\n", runs, medians[runs / 2], worst[runs / 2], sink);
    return 0;
}
