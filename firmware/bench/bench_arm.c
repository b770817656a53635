/*
 * Instructions per tick of the firmware core in Thumb-2, counted under qemu-arm (user
 * mode): a freestanding program built with arm-none-eabi-gcc for the Cortex-M4. It
 * prepares the host's frames of PREPARED ticks first, then runs the tick loop of
 * bench.c (one COMMAND per tick, or 16 with -DWORST) for TICKS ticks and exits through
 * the Linux exit system call (memcpy and memset come from newlib). Two builds that differ only in TICKS execute the same
 * preparation, so the difference of their instruction counts is the work of the extra
 * ticks alone (see the Makefile's thumb-count target).
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "../core/cip_codec.h"
#include "../core/cip_device.h"
#include "../core/cip_framer.h"
#include "../paper_board.h"

#ifndef TICKS
#define TICKS 200
#endif
#ifndef WORST
#define WORST 0
#endif
#define PREPARED 400
#define PER_TICK (WORST ? 16 : 1)

static cip_board_t board;
static cip_device_t dev;
static cip_framer_t framer;
static cip_txbuf_t tx;
static cip_inputs_t in;
static uint8_t frames[PREPARED][PER_TICK * 24];
static uint16_t frame_len[PREPARED];
static volatile int32_t sink;

static void tick(const uint8_t *rx, size_t rx_n)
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

static void prepare(void)
{
    uint32_t seq = 1; /* seq 0: the CONFIG */
    for (int k = 0; k < PREPARED; k++) {
        cip_msg_t m;
        size_t n = 0;
        uint32_t t = (uint32_t)(k + 1) * 1000u;
        memset(&m, 0, sizeof m);
        m.version = 1;
        if (k == 0) {
            m.type = CIP_T_ARM;
            m.seq = seq++;
            m.u.arm.state_t_us = t - 1000u;
            n = cip_encode(&m, frames[k], sizeof frames[k]);
        } else {
            for (int i = 0; i < PER_TICK; i++) {
                long phase = k % 400, tri = phase < 200 ? phase - 100 : 300 - phase;
                m.type = CIP_T_COMMAND;
                m.seq = seq++;
                m.u.command.rate_millisteps_s = (int32_t)(tri * 800000L);
                m.u.command.expires_us = t + 20000u;
                n += cip_encode(&m, frames[k] + n, sizeof frames[k] - n);
            }
        }
        frame_len[k] = (uint16_t)n;
    }
}

static void sys_exit(int code)
{
    register int r0 __asm__("r0") = code;
    register int r7 __asm__("r7") = 1; /* Linux EABI exit */
    __asm__ volatile("svc 0" : : "r"(r0), "r"(r7));
    for (;;)
        ;
}

void _start(void);
void _start(void)
{
    cip_msg_t m;
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    cip_paper_board(&board, "cip-bench");
    cip_device_init(&dev, &board);
    cip_framer_init(&framer);
    cip_txbuf_init(&tx);
    memset(&m, 0, sizeof m);
    m.version = 1;
    m.type = CIP_T_CONFIG;
    m.u.config.max_rate_millisteps_s = 84000000u;
    m.u.config.accel_steps_s2 = 1680000u;
    m.u.config.decel_steps_s2 = 1680000u;
    m.u.config.command_timeout_us = 20000u;
    tick(wire, cip_encode(&m, wire, sizeof wire));
    in.t_us += 1000u;
    prepare();
    for (int k = 0; k < TICKS; k++) {
        tick(frames[k], frame_len[k]);
        in.t_us += 1000u;
    }
    sys_exit(dev.mode == CIP_MODE_ARMED ? 0 : 1);
}
