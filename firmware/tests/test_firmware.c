/* The main loop (core/cip_firmware.c) on a fake HAL: clock, encoders, UART, outputs. */
#include <string.h>

#include "../core/cip_codec.h"
#include "../core/cip_firmware.h"
#include "../paper_board.h"
#include "check.h"
#include "fake_hal.h"

static cip_fw_t fw;
static cip_board_t board;
static size_t tx_read; /* bytes of fake_hal.tx already parsed */
static cip_framer_t tx_framer;

typedef struct {
    int n;
    cip_msg_t m[256];
} frames_t;

static void boot(uint32_t t0)
{
    fake_hal_reset();
    fake_hal.time_us = t0;
    cip_paper_board(&board, "cip-fw-glue");
    CHECK_EQ(cip_board_check(&board), 0);
    cip_fw_init(&fw, &board, 100);
    tx_read = 0;
    cip_framer_init(&tx_framer);
}

static frames_t sent(void)
{
    frames_t f;
    f.n = 0;
    for (; tx_read < fake_hal.tx_len; tx_read++) {
        if (cip_framer_push(&tx_framer, fake_hal.tx[tx_read]) != CIP_FRAMER_FRAME)
            continue;
        if (f.n < 256 && cip_decode(tx_framer.buf, tx_framer.done, &f.m[f.n]) == CIP_OK)
            f.n++;
    }
    return f;
}

static void host_send(cip_msg_t *m, uint32_t seq)
{
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    m->version = 1;
    m->seq = seq;
    size_t n = cip_encode(m, wire, sizeof wire);
    fake_hal_rx(wire, n);
}

static void test_boot_and_tick_schedule(void)
{
    boot(5000);
    CHECK_EQ(fake_hal.enabled, 0);
    cip_fw_poll(&fw);
    CHECK_EQ(fake_hal.tx[0], 0); /* a lone delimiter first */
    frames_t f = sent();
    CHECK_EQ(f.n, 1);
    CHECK_EQ(f.m[0].type, CIP_T_STATE);
    CHECK_EQ(f.m[0].u.state.t_us, 5000);
    CHECK_EQ(f.m[0].u.state.status & CIP_ST_LATE_TICK, 0);
    fake_hal.time_us = 5999;
    cip_fw_poll(&fw);
    CHECK_EQ(sent().n, 0); /* not due */
    CHECK_EQ(cip_fw_until_tick(&fw), 1);
    fake_hal.time_us = 6100; /* 100 us after t_k: not late (late means > 100) */
    cip_fw_poll(&fw);
    f = sent();
    CHECK_EQ(f.n, 1);
    CHECK_EQ(f.m[0].u.state.t_us, 6000);
    CHECK_EQ(f.m[0].u.state.status & CIP_ST_LATE_TICK, 0);
    fake_hal.time_us = 9500; /* 2.5 ticks late: ticks 7000, 8000, 9000 back to back */
    cip_fw_poll(&fw);
    cip_fw_poll(&fw);
    cip_fw_poll(&fw);
    cip_fw_poll(&fw);
    f = sent();
    CHECK_EQ(f.n, 3);
    CHECK_EQ(f.m[0].u.state.t_us, 7000);
    CHECK_EQ(f.m[2].u.state.t_us, 9000);
    CHECK(f.m[0].u.state.status & CIP_ST_LATE_TICK);
    CHECK(f.m[2].u.state.status & CIP_ST_LATE_TICK);
    CHECK_EQ(f.m[2].seq, f.m[0].seq + 2);
    CHECK_EQ(fw.late_ticks, 3);
    CHECK_EQ(fake_hal.watchdog, 7);
}

static void test_encoders_extended(void)
{
    boot(0);
    fake_hal.enc_raw[1] = 0xFFFE; /* 16-bit pendulum counter at power-on: -2 */
    fake_hal.enc_raw[0] = 0xFFFFFFF0u;
    cip_fw_init(&fw, &board, 100);
    fake_hal.tx_len = 0;
    cip_fw_poll(&fw);
    frames_t f = sent();
    CHECK_EQ(f.m[f.n - 1].u.state.pendulum_counts, -2);
    CHECK_EQ(f.m[f.n - 1].u.state.cart_counts, -16);
    long long truth = -2;
    for (int k = 1; k <= 100; k++) {
        truth += 1000; /* 100000 counts: the 16-bit counter wraps once */
        fake_hal.enc_raw[1] = (uint32_t)(truth & 0xFFFF);
        fake_hal.time_us = (uint32_t)k * 1000u;
        cip_fw_poll(&fw);
    }
    f = sent();
    CHECK_EQ(f.m[f.n - 1].u.state.pendulum_counts, truth);
}

static void test_outputs_follow_mode(void)
{
    boot(0);
    cip_fw_poll(&fw);
    frames_t f = sent();
    uint32_t seq = 0, t = 0;
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_CONFIG;
    m.u.config.max_rate_millisteps_s = 80000000;
    m.u.config.accel_steps_s2 = 1600000;
    m.u.config.decel_steps_s2 = 1600000;
    m.u.config.command_timeout_us = 20000;
    host_send(&m, seq++);
    fake_hal.time_us = t += 1000;
    cip_fw_poll(&fw);
    f = sent();
    CHECK_EQ(f.n, 2);
    CHECK_EQ(f.m[0].type, CIP_T_ACK);
    uint32_t state_t = f.m[1].u.state.t_us;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_ARM;
    m.u.arm.state_t_us = state_t;
    fake_hal.time_us = t + 300;
    host_send(&m, seq++);
    cip_fw_poll(&fw); /* stamps the ARM at t + 300 */
    fake_hal.time_us = t += 1000;
    cip_fw_poll(&fw);
    f = sent();
    CHECK_EQ(f.m[0].type, CIP_T_ACK);
    CHECK_EQ(f.m[0].u.ack.rx_us, state_t + 300);
    CHECK_EQ(fake_hal.enabled, 1);
    long long rate_sum = 0;
    for (int k = 0; k < 200; k++) {
        memset(&m, 0, sizeof m);
        m.type = CIP_T_COMMAND;
        m.u.command.rate_millisteps_s = 33333333; /* 33333.333 steps/s */
        m.u.command.expires_us = t + 20000;
        host_send(&m, seq++);
        fake_hal.time_us = t += 1000;
        cip_fw_poll(&fw);
        rate_sum += fake_hal.rate;
        CHECK(fake_hal.enabled);
    }
    f = sent();
    /* steps output == the rounded integral of the rates */
    CHECK_EQ(fake_hal.steps_sum, (rate_sum + 500000) / 1000000);
    CHECK_EQ(fake_hal.rate, 33333333);
    /* stop commanding: timeout, ramp, outputs off */
    for (int k = 0; k < 60; k++) {
        fake_hal.time_us = t += 1000;
        cip_fw_poll(&fw);
    }
    f = sent();
    CHECK_EQ(f.m[f.n - 1].u.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(fake_hal.enabled, 0);
    CHECK_EQ(fake_hal.steps, 0);
    CHECK(fake_hal.enabled_while_stepping_ok);
    CHECK_EQ(f.m[f.n - 1].u.state.steps_total, fake_hal.steps_sum);
}

static void test_uart_backpressure_and_errors(void)
{
    boot(0);
    fake_hal.tx_accept = 0; /* the host is not reading */
    for (int k = 0; k < 40; k++) {
        fake_hal.time_us = (uint32_t)k * 1000u;
        cip_fw_poll(&fw);
    }
    CHECK_EQ(fw.tx.used, 1 + 21 * 47); /* the boot delimiter and 21 whole STATEs */
    CHECK_EQ(fw.tx_frames_dropped, 19);
    fake_hal.tx_accept = 5; /* a slow UART: a few bytes per poll */
    for (int k = 0; k < 400; k++)
        cip_fw_poll(&fw);
    frames_t f = sent();
    CHECK_EQ(f.n, 21);
    CHECK_EQ(f.m[20].seq, 20); /* the dropped STATEs spent seq 21..39 */
    /* a too-long frame is one rx error */
    uint8_t junk[300];
    memset(junk, 0x55, sizeof junk);
    junk[299] = 0;
    fake_hal_rx(junk, sizeof junk);
    fake_hal.tx_accept = (size_t)-1;
    fake_hal.time_us = 40000;
    cip_fw_poll(&fw);
    f = sent();
    CHECK_EQ(f.m[f.n - 1].seq, 40);
    CHECK_EQ(f.m[f.n - 1].u.state.rx_errors, 1);
}

const test_case_t firmware_tests[] = {
    {"firmware_boot_and_tick_schedule", test_boot_and_tick_schedule},
    {"firmware_encoders_extended", test_encoders_extended},
    {"firmware_outputs_follow_mode", test_outputs_follow_mode},
    {"firmware_uart_backpressure_and_errors", test_uart_backpressure_and_errors},
    {0, 0},
};
