/* The device of section 6, tick by tick, against closed forms of the spec. */
#include <string.h>

#include "check.h"
#include "rig.h"

#define R80M 80000000 /* 1 m/s at 80000 steps/m */
#define A16 1600000u  /* 20 m/s^2 */

static rig_t rig;

static void test_power_on_stream(void)
{
    rig_init(&rig, 0);
    for (uint32_t k = 0; k < 5; k++) {
        rig_tick(&rig);
        CHECK_EQ(rig.state_seq, k);
        CHECK_EQ(rig.state.t_us, k * 1000u);
        CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
        CHECK_EQ(rig.state.status, 0);
        CHECK_EQ(rig.state.faults, CIP_FA_POWER_ON);
        CHECK_EQ(rig.state.rate_millisteps_s, 0);
        CHECK_EQ(rig.state.command_seq, 0);
        CHECK_EQ(rig.n_replies, 0);
        CHECK_EQ(rig.out.outputs_enabled, 0);
    }
    CHECK_EQ(rig.bad_frames, 0);
}

static void test_identify(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    cip_msg_t m = msg_simple(CIP_T_IDENTIFY);
    cip_msg_t id = rig_request(&rig, &m);
    CHECK_EQ(id.type, CIP_T_IDENTITY);
    CHECK_EQ(id.seq, 1); /* STATE 0 took seq 0 */
    CHECK_EQ(rig.state_seq, 2); /* the reply precedes STATE 1 */
    CHECK_EQ(id.u.identity.tick_us, 1000);
    CHECK_EQ(id.u.identity.cart_counts_per_m, 80000);
    CHECK_EQ(id.u.identity.pendulum_counts_per_rev, 1024);
    CHECK_EQ(id.u.identity.steps_per_m, 80000);
    CHECK_EQ(id.u.identity.max_rate_millisteps_s, 400000000);
    CHECK_EQ(id.u.identity.min_command_timeout_us, 2000);
    CHECK_EQ(id.u.identity.end_stop_modes, 3);
    CHECK(memcmp(id.u.identity.firmware_id, "cip-fw-test\0\0\0\0\0", 16) == 0);
}

static void test_config_ranges(void)
{
    struct {
        uint32_t v[4];
        uint8_t mode;
        uint8_t offset;
        uint32_t limit;
    } cases[] = {
        {{0, A16, A16, 20000}, 0, 6, 1},
        {{400000001u, A16, A16, 20000}, 0, 6, 400000000u},
        {{R80M, 0, A16, 20000}, 0, 10, 1},
        {{R80M, 16000001u, A16, 20000}, 0, 10, 16000000u},
        {{R80M, A16, 0, 20000}, 0, 14, 1},
        {{R80M, A16, 16000001u, 20000}, 0, 14, 16000000u},
        {{R80M, A16, A16, 1999}, 0, 18, 2000},
        {{R80M, A16, A16, 1000001}, 0, 18, 1000000},
        {{R80M, A16, A16, 20000}, 2, 22, 3},
        {{R80M, A16, A16, 20000}, 255, 22, 3},
        /* several out of range: the first in payload order is named */
        {{0, 0, 0, 0}, 9, 6, 1},
        {{R80M, 0, 0, 0}, 9, 10, 1},
    };
    rig_init(&rig, 0);
    rig_tick(&rig);
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        cip_msg_t m = msg_config(cases[i].v[0], cases[i].v[1], cases[i].v[2], cases[i].v[3],
                                 cases[i].mode);
        cip_msg_t nak = rig_request(&rig, &m);
        CHECK_EQ(nak.type, CIP_T_NAK);
        CHECK_EQ(nak.u.nak.request_type, CIP_T_CONFIG);
        CHECK_EQ(nak.u.nak.reason, CIP_NAK_BAD_VALUE);
        CHECK_EQ(nak.u.nak.field_offset, cases[i].offset);
        CHECK_EQ(nak.u.nak.detail, cases[i].limit);
        CHECK(!(rig.state.status & CIP_ST_CONFIGURED));
        CHECK_EQ(rig.dev.config.max_rate_millisteps_s, CIP_DEFAULT_MAX_RATE_MILLISTEPS_S);
    }
    /* the extremes of every range are accepted */
    CHECK(rig_configure(&rig, 400000000u, 16000000u, 1, 1000000, 1));
    CHECK(rig.state.status & CIP_ST_CONFIGURED);
    CHECK(rig_configure(&rig, 1, 1, 16000000u, 2000, 0));
    CHECK_EQ(rig.dev.config.command_timeout_us, 2000);
    /* the ACK names the request and its arrival */
    cip_msg_t m = msg_config(R80M, A16, A16, 20000, 1);
    uint32_t seq = rig_send(&rig, &m, 300);
    uint32_t t_k = rig.in.t_us;
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, 1);
    CHECK_EQ(rig.replies[0].type, CIP_T_ACK);
    CHECK_EQ(rig.replies[0].u.ack.request_seq, seq);
    CHECK_EQ(rig.replies[0].u.ack.request_type, CIP_T_CONFIG);
    CHECK_EQ(rig.replies[0].u.ack.rx_us, t_k - 300);
    CHECK_EQ(rig.dev.config.end_stop_mode, 1);
}

static void test_arm_checks_in_order(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    cip_msg_t m = msg_arm(rig.state_t_us);
    cip_msg_t r = rig_request(&rig, &m);
    CHECK_EQ(r.type, CIP_T_NAK);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_NOT_CONFIGURED);
    CHECK_EQ(r.u.nak.detail, 0);
    /* a driver fault is named before the missing CONFIG */
    rig.in.driver_fault = 1;
    m = msg_arm(rig.state_t_us);
    r = rig_request(&rig, &m);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_FAULT_ACTIVE);
    CHECK_EQ(r.u.nak.detail, CIP_ST_DRIVER_FAULT);
    CHECK_EQ(rig.state.mode, CIP_MODE_FAULT);
    rig.in.driver_fault = 0;
    rig_tick(&rig);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    /* STALE_STATE: age = rx - state_t_us outside [0, 50000] */
    uint32_t t_next = rig.in.t_us, rx = t_next - 500;
    m = msg_arm(rx - 50001);
    r = rig_request(&rig, &m);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_STALE_STATE);
    CHECK_EQ(r.u.nak.detail, 50001);
    rx = rig.in.t_us - 500;
    m = msg_arm(rx + 7); /* from the future: age -7 */
    r = rig_request(&rig, &m);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_STALE_STATE);
    CHECK_EQ(r.u.nak.detail, 0xFFFFFFF9u);
    rx = rig.in.t_us - 500;
    m = msg_arm(rx - 50000); /* exactly 50 ms old: accepted */
    r = rig_request(&rig, &m);
    CHECK_EQ(r.type, CIP_T_ACK);
    CHECK_EQ(r.u.ack.request_type, CIP_T_ARM);
    CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    CHECK_EQ(rig.state.faults, 0); /* POWER_ON cleared by the ARM */
    CHECK(rig.state.status & CIP_ST_OUTPUTS_ENABLED);
    CHECK_EQ(rig.out.outputs_enabled, 1);
    /* armed: ARM and CONFIG are refused with the mode */
    m = msg_arm(rig.state_t_us);
    r = rig_request(&rig, &m);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_BAD_STATE);
    CHECK_EQ(r.u.nak.detail, CIP_MODE_ARMED);
    m = msg_config(R80M, A16, A16, 20000, 0);
    r = rig_request(&rig, &m);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_BAD_STATE);
    CHECK_EQ(r.u.nak.request_type, CIP_T_CONFIG);
}

/* An ARM without COMMANDs times out at t_arm + timeout (6.5). */
static void test_arm_without_commands_times_out(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, A16, 5000, 0));
    uint32_t t_arm = rig.in.t_us;
    CHECK(rig_arm(&rig));
    for (int k = 1; k < 5; k++) {
        rig_tick(&rig);
        CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    }
    rig_tick(&rig); /* t_arm + 5000 */
    CHECK_EQ(rig.state.t_us, t_arm + 5000);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED); /* at rest: the ramp ends at once */
    CHECK_EQ(rig.state.faults, CIP_FA_COMMAND_TIMEOUT);
    CHECK_EQ(rig.out.outputs_enabled, 0);
}

/* Ramp up at the acceleration limit, timeout, ramp down at the deceleration limit. */
static void check_timeout_ramp(uint32_t decel)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, decel, 20000, 0));
    CHECK(rig_arm(&rig));
    for (int32_t n = 1; n <= 60; n++) {
        rig_command_tick(&rig, R80M, 1000000);
        int32_t want = n * (int32_t)A16 < R80M ? n * (int32_t)A16 : R80M;
        CHECK_EQ(rig.state.rate_millisteps_s, want);
        CHECK_EQ(!!(rig.state.status & CIP_ST_ACCEL_LIMITED), n < 50);
        CHECK(rig.state.status & CIP_ST_COMMAND_APPLIED);
    }
    uint32_t rx_last = rig.state.command_rx_us;
    uint32_t t_last = rig.state.t_us;
    CHECK_EQ(rx_last, t_last - 500);
    /* no more COMMANDs: the rate is held until rx + timeout */
    int ticks = 0;
    while (rig.state.mode == CIP_MODE_ARMED && ticks < 100) {
        rig_tick(&rig);
        ticks++;
        if (rig.state.mode == CIP_MODE_ARMED)
            CHECK_EQ(rig.state.rate_millisteps_s, R80M);
    }
    /* first tick with t_k >= rx + 20000 */
    CHECK_EQ(rig.state.t_us, t_last + 20000);
    CHECK_EQ(rig.state.mode, CIP_MODE_RAMPING);
    CHECK(rig.state.faults & CIP_FA_COMMAND_TIMEOUT);
    uint32_t t_timeout = rig.state.t_us;
    int32_t expect = R80M - (int32_t)decel;
    CHECK_EQ(rig.state.rate_millisteps_s, expect);
    while (rig.state.mode == CIP_MODE_RAMPING) {
        CHECK(rig.out.outputs_enabled);
        rig_tick(&rig);
        expect = expect > (int32_t)decel ? expect - (int32_t)decel : 0;
        CHECK_EQ(rig.state.rate_millisteps_s, expect);
    }
    uint32_t ramp_ticks = (R80M + decel - 1) / decel;
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
    CHECK(!(rig.state.status & CIP_ST_OUTPUTS_ENABLED));
    CHECK_EQ(rig.out.outputs_enabled, 0);
    CHECK_EQ(rig.state.t_us, t_timeout + (ramp_ticks - 1) * 1000);
    /* the bound of 6.5: rx + timeout + 1 tick + ceil(rate / decel) ticks */
    CHECK(cip_diff_u32(rig.state.t_us, rx_last + 20000 + 1000 + ramp_ticks * 1000) <= 0);
    /* later COMMANDs are not applied */
    rig_command_tick(&rig, R80M, 1000000);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
}

static void test_timeout_ramp(void)
{
    check_timeout_ramp(A16);     /* 50 ticks */
    check_timeout_ramp(1500000); /* 53.3: 54 ticks */
    check_timeout_ramp(15999999); /* 5.0000003: 6 ticks */
}

static void test_command_deadline_is_earlier_of_expiry_and_timeout(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    CHECK(rig_arm(&rig));
    rig_command_tick(&rig, 1000, 3000); /* expires 3 ms after the STATE it answers */
    uint32_t t_state = rig.state.t_us - 1000;
    CHECK_EQ(rig.dev.deadline_us, t_state + 3000);
    rig_tick(&rig);
    CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    rig_tick(&rig); /* t_k == expires: must not hold the rate at this time */
    CHECK_EQ(rig.state.t_us, t_state + 3000);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK(rig.state.faults & CIP_FA_COMMAND_TIMEOUT);
}

static void test_command_rules(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    /* a COMMAND while DISARMED is dropped */
    rig_command_tick(&rig, 1000, 100000);
    CHECK_EQ(rig.state.commands_dropped, 1);
    CHECK(!(rig.state.status & CIP_ST_COMMAND_APPLIED));
    /* a COMMAND numbered before the ARM, arriving after it, is dropped */
    cip_msg_t early = msg_command(5000, rig.state_t_us + 100000, rig.state_seq);
    uint8_t early_wire[CIP_MAX_WIRE_BYTES];
    early.version = 1;
    early.seq = rig.host_seq++;
    size_t early_n = cip_encode(&early, early_wire, sizeof early_wire);
    CHECK(rig_arm(&rig));
    rig_raw(&rig, early_wire, early_n - 1, rig.in.t_us - 100);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 2);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
    /* applied: command_seq and command_rx_us report it */
    cip_msg_t c = msg_command(3000, rig.state_t_us + 100000, rig.state_seq);
    uint32_t seq = rig_send(&rig, &c, 250);
    uint32_t rx = rig.in.t_us - 250;
    rig_tick(&rig);
    CHECK_EQ(rig.state.command_seq, seq);
    CHECK_EQ(rig.state.command_rx_us, rx);
    CHECK_EQ(rig.state.rate_millisteps_s, 3000);
    CHECK(rig.state.status & CIP_ST_COMMAND_APPLIED);
    /* a duplicate (same seq) is dropped */
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    c.u.command.rate_millisteps_s = 4000;
    size_t n = cip_encode(&c, wire, sizeof wire);
    rig_raw(&rig, wire, n - 1, rig.in.t_us - 100);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 3);
    CHECK_EQ(rig.state.rate_millisteps_s, 3000);
    CHECK(!(rig.state.status & CIP_ST_COMMAND_APPLIED));
    /* expired on arrival: dropped, COMMAND_STALE */
    c = msg_command(6000, rig.in.t_us - 600, rig.state_seq);
    rig_send(&rig, &c, 500); /* rx = t - 500, expires = t - 600 */
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 4);
    CHECK(rig.state.status & CIP_ST_COMMAND_STALE);
    CHECK_EQ(rig.state.rate_millisteps_s, 3000);
    c = msg_command(6000, rig.in.t_us - 500, rig.state_seq); /* expires == rx: stale */
    rig_send(&rig, &c, 500);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 5);
    CHECK(rig.state.status & CIP_ST_COMMAND_STALE);
    /* two in one tick: the newest is applied, whatever the arrival order */
    cip_msg_t a = msg_command(7000, rig.state_t_us + 100000, rig.state_seq);
    cip_msg_t b = msg_command(8000, rig.state_t_us + 100000, rig.state_seq);
    uint32_t seq_a = rig_send(&rig, &a, 400);
    uint32_t seq_b = rig_send(&rig, &b, 300);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 6);
    CHECK_EQ(rig.state.command_seq, seq_b);
    CHECK_EQ(rig.state.rate_millisteps_s, 8000);
    (void)seq_a;
    uint8_t wa[CIP_MAX_WIRE_BYTES], wb[CIP_MAX_WIRE_BYTES];
    a = msg_command(9000, rig.state_t_us + 100000, rig.state_seq);
    b = msg_command(10000, rig.state_t_us + 100000, rig.state_seq);
    a.version = b.version = 1;
    a.seq = rig.host_seq++;
    b.seq = rig.host_seq++;
    size_t na = cip_encode(&a, wa, sizeof wa), nb = cip_encode(&b, wb, sizeof wb);
    rig_raw(&rig, wb, nb - 1, rig.in.t_us - 400); /* newer first */
    rig_raw(&rig, wa, na - 1, rig.in.t_us - 300);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 7);
    CHECK_EQ(rig.state.command_seq, b.seq);
    CHECK_EQ(rig.state.rate_millisteps_s, 10000);
    /* the reordered older one arriving a tick later is dropped too */
    rig_raw(&rig, wa, na - 1, rig.in.t_us - 300);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 8);
    CHECK_EQ(rig.state.rate_millisteps_s, 10000);
    /* a COMMAND then a DISARM in the same tick: the COMMAND is not applied */
    c = msg_command(20000, rig.state_t_us + 100000, rig.state_seq);
    rig_send(&rig, &c, 400);
    cip_msg_t d = msg_simple(CIP_T_DISARM);
    rig_send(&rig, &d, 300);
    rig_tick(&rig);
    CHECK_EQ(rig.state.commands_dropped, 9);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED); /* 10000 <= decel: one ramp tick */
    CHECK_EQ(rig.n_replies, 1);
    CHECK_EQ(rig.replies[0].type, CIP_T_ACK);
}

/* 7.2: the first COMMAND may follow the ARM at once, before its ACK. The device handles
 * both at the same tick in arrival order, so it applies the COMMAND behind an accepted
 * ARM (its seq is newer than the ARM's, the one reference of 6.4) and drops the one
 * behind a refused ARM. */
static void test_command_right_behind_the_arm(void)
{
    rig_init(&rig, 1000000);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    cip_msg_t a = msg_arm(rig.state_t_us);
    uint32_t arm_seq = rig_send(&rig, &a, 400);
    cip_msg_t c = msg_command(5000, rig.state_t_us + 100000, rig.state_seq);
    uint32_t seq = rig_send(&rig, &c, 360);
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, 1);
    CHECK_EQ(rig.replies[0].type, CIP_T_ACK);
    CHECK_EQ(rig.replies[0].u.ack.request_seq, arm_seq);
    CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    CHECK_EQ(rig.state.command_seq, seq);
    CHECK(rig.state.status & CIP_ST_COMMAND_APPLIED);
    CHECK_EQ(rig.state.rate_millisteps_s, 5000);
    cip_msg_t d = msg_simple(CIP_T_DISARM);
    CHECK_EQ(rig_request(&rig, &d).type, CIP_T_ACK);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED); /* 5000 <= decel: at rest at once */
    uint16_t dropped = rig.state.commands_dropped;
    a = msg_arm(rig.state_t_us - 60000u); /* stale: refused */
    rig_send(&rig, &a, 400);
    c = msg_command(5000, rig.state_t_us + 100000, rig.state_seq);
    seq = rig_send(&rig, &c, 360);
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, 1);
    CHECK_EQ(rig.replies[0].type, CIP_T_NAK);
    CHECK_EQ(rig.replies[0].u.nak.reason, CIP_NAK_STALE_STATE);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.commands_dropped, dropped + 1);
    CHECK(rig.state.command_seq != seq);
}

static void test_rate_and_accel_limits(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, 1000000, 300000, 300000, 20000, 0));
    CHECK(rig_arm(&rig));
    int32_t want[] = {300000, 600000, 900000, 1000000, 1000000};
    for (int i = 0; i < 5; i++) {
        rig_command_tick(&rig, 2000000000, 100000);
        CHECK_EQ(rig.state.rate_millisteps_s, want[i]);
        CHECK(rig.state.status & CIP_ST_RATE_LIMITED);
        CHECK_EQ(!!(rig.state.status & CIP_ST_ACCEL_LIMITED), i < 3);
    }
    /* the most negative rate a COMMAND can carry: clamped, then slewed */
    rig_command_tick(&rig, INT32_MIN, 100000);
    CHECK_EQ(rig.state.rate_millisteps_s, 700000);
    CHECK(rig.state.status & CIP_ST_RATE_LIMITED);
    for (int i = 0; i < 8; i++)
        rig_command_tick(&rig, INT32_MIN, 100000);
    CHECK_EQ(rig.state.rate_millisteps_s, -1000000);
    rig_command_tick(&rig, -999999, 100000);
    CHECK_EQ(rig.state.rate_millisteps_s, -999999);
    CHECK_EQ(rig.state.status & (CIP_ST_RATE_LIMITED | CIP_ST_ACCEL_LIMITED), 0);
}

static void test_disarm(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    cip_msg_t d = msg_simple(CIP_T_DISARM);
    cip_msg_t r = rig_request(&rig, &d); /* DISARMED: ACK, nothing changes */
    CHECK_EQ(r.type, CIP_T_ACK);
    CHECK_EQ(r.u.ack.request_type, CIP_T_DISARM);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    CHECK(rig_arm(&rig));
    r = rig_request(&rig, &d); /* ARMED at rest: DISARMED at once */
    CHECK_EQ(r.type, CIP_T_ACK);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.faults, 0);
    CHECK(rig_arm(&rig));
    for (int i = 0; i < 10; i++)
        rig_command_tick(&rig, 5 * (int32_t)A16, 100000);
    CHECK_EQ(rig.state.rate_millisteps_s, 5 * (int32_t)A16);
    r = rig_request(&rig, &d); /* moving: the stop ramp */
    CHECK_EQ(r.type, CIP_T_ACK);
    CHECK_EQ(rig.state.mode, CIP_MODE_RAMPING);
    CHECK_EQ(rig.state.rate_millisteps_s, 4 * (int32_t)A16);
    r = rig_request(&rig, &d); /* RAMPING: ACK, the ramp goes on */
    CHECK_EQ(r.type, CIP_T_ACK);
    CHECK_EQ(rig.state.rate_millisteps_s, 3 * (int32_t)A16);
    rig_command_tick(&rig, R80M, 100000); /* not applied while RAMPING */
    CHECK_EQ(rig.state.rate_millisteps_s, 2 * (int32_t)A16);
    rig_tick(&rig);
    CHECK_EQ(rig.state.mode, CIP_MODE_RAMPING);
    rig_tick(&rig);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
    CHECK_EQ(rig.state.faults, 0); /* a DISARM is not a fault */
}

static void test_ping(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    cip_msg_t p = msg_simple(CIP_T_PING);
    uint32_t seq = rig_send(&rig, &p, 123);
    uint32_t rx = rig.in.t_us - 123;
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, 1);
    CHECK_EQ(rig.replies[0].type, CIP_T_ACK);
    CHECK_EQ(rig.replies[0].u.ack.request_seq, seq);
    CHECK_EQ(rig.replies[0].u.ack.request_type, CIP_T_PING);
    CHECK_EQ(rig.replies[0].u.ack.rx_us, rx);
}

static void arm_moving(int32_t rate, uint8_t mode)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, mode));
    CHECK(rig_arm(&rig));
    for (int i = 0; i < 10; i++)
        rig_command_tick(&rig, rate, 100000);
}

static void test_end_stop_stop_mode(void)
{
    arm_moving(8 * (int32_t)A16, CIP_END_STOP_STOP);
    CHECK_EQ(rig.state.rate_millisteps_s, 8 * (int32_t)A16);
    rig.in.end_stop_neg = 1; /* the switch behind the cart: no effect */
    rig_command_tick(&rig, 8 * (int32_t)A16, 100000);
    CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    CHECK(rig.state.status & CIP_ST_END_STOP_NEG);
    rig.in.end_stop_neg = 0;
    rig.in.end_stop_pos = 1;
    rig_command_tick(&rig, 8 * (int32_t)A16, 100000);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
    CHECK_EQ(rig.state.faults, CIP_FA_END_STOP);
    CHECK(rig.state.status & CIP_ST_END_STOP_POS);
    CHECK_EQ(rig.out.outputs_enabled, 0);
    CHECK_EQ(rig.out.steps, 0);
    /* ARM on the switch is accepted; moving into it is blocked, away is allowed */
    CHECK(rig_arm(&rig));
    CHECK_EQ(rig.state.faults, 0);
    rig_command_tick(&rig, 1000000, 100000);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
    CHECK(rig.state.status & CIP_ST_DIRECTION_BLOCKED);
    CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    rig_command_tick(&rig, -1000000, 100000);
    CHECK_EQ(rig.state.rate_millisteps_s, -1000000);
    CHECK(!(rig.state.status & CIP_ST_DIRECTION_BLOCKED));
    rig.in.end_stop_pos = 0;
}

static void test_end_stop_ramp_mode(void)
{
    arm_moving(-8 * (int32_t)A16, CIP_END_STOP_RAMP);
    rig.in.end_stop_neg = 1;
    rig_command_tick(&rig, -8 * (int32_t)A16, 100000);
    CHECK_EQ(rig.state.mode, CIP_MODE_RAMPING);
    CHECK_EQ(rig.state.rate_millisteps_s, -7 * (int32_t)A16);
    CHECK_EQ(rig.state.faults, CIP_FA_END_STOP);
    int ticks = 1;
    while (rig.state.mode == CIP_MODE_RAMPING && ticks < 100) {
        rig_tick(&rig);
        ticks++;
    }
    CHECK_EQ(ticks, 8); /* ceil(8 A / A) ticks */
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    rig.in.end_stop_neg = 0;
}

static void test_driver_fault(void)
{
    arm_moving(8 * (int32_t)A16, CIP_END_STOP_STOP);
    rig.in.driver_fault = 1;
    rig_command_tick(&rig, 8 * (int32_t)A16, 100000);
    CHECK_EQ(rig.state.mode, CIP_MODE_FAULT);
    CHECK_EQ(rig.state.rate_millisteps_s, 0); /* at once, no ramp */
    CHECK_EQ(rig.state.faults, CIP_FA_DRIVER_FAULT);
    CHECK(rig.state.status & CIP_ST_DRIVER_FAULT);
    CHECK_EQ(rig.out.outputs_enabled, 0);
    CHECK_EQ(rig.state.commands_dropped, 1); /* the COMMAND of that tick */
    cip_msg_t m = msg_arm(rig.state_t_us);
    cip_msg_t r = rig_request(&rig, &m);
    CHECK_EQ(r.u.nak.reason, CIP_NAK_FAULT_ACTIVE);
    /* CONFIG is accepted in FAULT (not ARMED or RAMPING) */
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    rig.in.driver_fault = 0;
    rig_tick(&rig);
    CHECK_EQ(rig.state.mode, CIP_MODE_DISARMED);
    CHECK_EQ(rig.state.faults, CIP_FA_DRIVER_FAULT); /* latched until ARM */
    CHECK(!(rig.state.status & CIP_ST_DRIVER_FAULT));
    CHECK(rig_arm(&rig));
    CHECK_EQ(rig.state.faults, 0);
    /* a fault while RAMPING also stops at once */
    for (int i = 0; i < 5; i++)
        rig_command_tick(&rig, 8 * (int32_t)A16, 100000);
    cip_msg_t d = msg_simple(CIP_T_DISARM);
    rig_request(&rig, &d);
    CHECK_EQ(rig.state.mode, CIP_MODE_RAMPING);
    rig.in.driver_fault = 1;
    rig_tick(&rig);
    CHECK_EQ(rig.state.mode, CIP_MODE_FAULT);
    CHECK_EQ(rig.state.rate_millisteps_s, 0);
    rig.in.driver_fault = 0;
}

static void test_receive_errors(void)
{
    uint8_t payload[CIP_MAX_PAYLOAD_BYTES], wire[CIP_MAX_WIRE_BYTES];
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    CHECK(rig_arm(&rig));
    for (int i = 0; i < 5; i++)
        rig_command_tick(&rig, 5 * (int32_t)A16, 100000);
    uint32_t deadline = rig.dev.deadline_us;
    int32_t rate = rig.state.rate_millisteps_s;
    /* wrong version: NAK naming the frame's seq and type, detail the device's version */
    cip_msg_t p = msg_simple(CIP_T_PING);
    uint32_t seq = rig_send_version(&rig, &p, 100, 2);
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, 1);
    CHECK_EQ(rig.replies[0].u.nak.reason, CIP_NAK_WRONG_VERSION);
    CHECK_EQ(rig.replies[0].u.nak.request_seq, seq);
    CHECK_EQ(rig.replies[0].u.nak.request_type, CIP_T_PING);
    CHECK_EQ(rig.replies[0].u.nak.detail, 1);
    /* unknown type and a device-to-host type (of the right and a wrong length) */
    const uint8_t types[] = {0x00, 0x07, 0x7F, 0x80, 0xFF, CIP_T_STATE, CIP_T_NAK};
    const size_t lens[] = {6, 6, 10, 6, 6, CIP_LEN_STATE, 9};
    for (size_t i = 0; i < sizeof types; i++) {
        memset(payload, 0, sizeof payload);
        payload[0] = 1;
        payload[1] = types[i];
        cip_put_u32(payload + 2, 0xA5A50000u + (uint32_t)i);
        size_t n = cip_frame_payload(payload, lens[i], wire, sizeof wire);
        rig_raw(&rig, wire, n - 1, rig.in.t_us - 100);
        rig_tick(&rig);
        CHECK_EQ(rig.n_replies, 1);
        CHECK_EQ(rig.replies[0].type, CIP_T_NAK);
        CHECK_EQ(rig.replies[0].u.nak.reason, CIP_NAK_UNKNOWN_TYPE);
        CHECK_EQ(rig.replies[0].u.nak.request_type, types[i]);
        CHECK_EQ(rig.replies[0].u.nak.request_seq, 0xA5A50000u + i);
        CHECK_EQ(rig.replies[0].u.nak.detail, types[i]);
    }
    /* wrong length for the type, a COMMAND too */
    const uint8_t ltypes[] = {CIP_T_COMMAND, CIP_T_IDENTIFY, CIP_T_CONFIG, CIP_T_ARM};
    const size_t llens[] = {17, 7, 24, 6};
    const uint32_t want[] = {18, 6, 23, 10};
    for (size_t i = 0; i < sizeof ltypes; i++) {
        memset(payload, 0, sizeof payload);
        payload[0] = 1;
        payload[1] = ltypes[i];
        size_t n = cip_frame_payload(payload, llens[i], wire, sizeof wire);
        rig_raw(&rig, wire, n - 1, rig.in.t_us - 100);
        rig_tick(&rig);
        CHECK_EQ(rig.n_replies, 1);
        CHECK_EQ(rig.replies[0].u.nak.reason, CIP_NAK_BAD_LENGTH);
        CHECK_EQ(rig.replies[0].u.nak.detail, want[i]);
        CHECK_EQ(rig.replies[0].u.nak.field_offset, 0);
    }
    /* CRC error, COBS error, too short: counted, not answered */
    uint16_t errors = rig.state.rx_errors;
    cip_msg_t c = msg_command(0, rig.state_t_us + 100000, rig.state_seq);
    c.version = 1;
    c.seq = rig.host_seq++;
    size_t n = cip_encode(&c, wire, sizeof wire);
    wire[3] ^= 0x10;
    rig_raw(&rig, wire, n - 1, rig.in.t_us - 100);
    const uint8_t cobs_bad[] = {0x09, 0x01, 0x02};
    rig_raw(&rig, cobs_bad, sizeof cobs_bad, rig.in.t_us - 90);
    const uint8_t short_frame[] = {0x04, 0x01, 0x06, 0x01};
    rig_raw(&rig, short_frame, sizeof short_frame, rig.in.t_us - 80);
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, 0);
    CHECK_EQ(rig.state.rx_errors, errors + 3);
    /* none of these changed the mode, the rate or the deadline */
    CHECK_EQ(rig.state.mode, CIP_MODE_ARMED);
    CHECK_EQ(rig.state.rate_millisteps_s, rate);
    CHECK_EQ(rig.dev.deadline_us, deadline);
    CHECK_EQ(rig.state.commands_dropped, 0);
}

static void test_rx_queue_overflow(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    for (unsigned i = 0; i < CIP_RX_QUEUE_FRAMES + 3; i++) {
        cip_msg_t p = msg_simple(CIP_T_PING);
        rig_send(&rig, &p, 200);
    }
    rig_tick(&rig);
    CHECK_EQ(rig.n_replies, CIP_RX_QUEUE_FRAMES);
    CHECK_EQ(rig.state.rx_errors, 3);
    /* the oldest are kept: the newest were dropped */
    CHECK_EQ(rig.replies[0].u.ack.request_seq, 0);
    CHECK_EQ(rig.replies[CIP_RX_QUEUE_FRAMES - 1].u.ack.request_seq, CIP_RX_QUEUE_FRAMES - 1);
}

static void test_tx_overflow_spends_sequence_numbers(void)
{
    rig_init(&rig, 0);
    /* 1024 bytes hold 21 STATEs of 47 bytes: tick without reading the buffer */
    cip_outputs_t out;
    for (int k = 0; k < 30; k++) {
        cip_device_tick(&rig.dev, &rig.in, &rig.tx, &out);
        rig.in.t_us += 1000;
    }
    CHECK_EQ(rig.tx.used, 21 * 47);
    CHECK_EQ(rig.tx.frames_dropped, 9);
    CHECK_EQ(rig.dev.tx_seq, 30);
}

static void test_wraps(void)
{
    /* device time and both sequence numbers across 2^32 */
    rig_init(&rig, 0xFFFFF000u);
    rig.dev.tx_seq = 0xFFFFFFFEu;
    rig_tick(&rig);
    CHECK_EQ(rig.state_seq, 0xFFFFFFFEu);
    CHECK(rig_configure(&rig, R80M, A16, A16, 20000, 0));
    CHECK_EQ(rig.state_seq, 0u); /* ACK took 0xFFFFFFFF */
    rig.host_seq = 0xFFFFFFFEu;
    CHECK(rig_arm(&rig)); /* ARM seq 0xFFFFFFFE */
    rig_command_tick(&rig, 1000000, 100000); /* seq 0xFFFFFFFF */
    CHECK_EQ(rig.state.command_seq, 0xFFFFFFFFu);
    rig_command_tick(&rig, 2000000, 100000); /* seq 0: newer than 0xFFFFFFFF */
    CHECK_EQ(rig.state.command_seq, 0u);
    CHECK_EQ(rig.state.rate_millisteps_s, 2000000);
    uint32_t t0 = rig.state.t_us;
    /* the deadline wraps: hold until rx + 20000 across t = 2^32 */
    int ticks = 0;
    while (rig.state.mode == CIP_MODE_ARMED && ticks < 100) {
        rig_tick(&rig);
        ticks++;
    }
    CHECK_EQ(ticks, 20);
    CHECK_EQ(rig.state.t_us, t0 + 20000u);
    CHECK(rig.state.t_us < 0x10000u); /* the device time wrapped */
}

/* steps_total in STATE k is the steps issued up to t_k: the rounded integral of the rates. */
static void test_steps_total_follows_rates(void)
{
    rig_init(&rig, 0);
    rig_tick(&rig);
    CHECK(rig_configure(&rig, 400000000u, 16000000u, 16000000u, 20000, 0));
    CHECK(rig_arm(&rig));
    long long sum = 0; /* sum of rates of the ticks before the current STATE */
    int32_t prev_steps = rig.state.steps_total;
    int32_t prev_rate = rig.state.rate_millisteps_s;
    uint32_t x = 99;
    for (int k = 0; k < 3000; k++) {
        x = x * 1664525u + 1013904223u;
        int32_t rate = (int32_t)(x >> 8) % 300000000 - 150000000;
        rig_command_tick(&rig, rate, 100000);
        sum += prev_rate;
        long long shifted = sum + 500000, want;
        want = shifted >= 0 ? shifted / 1000000 : -((-shifted + 999999) / 1000000);
        CHECK_EQ(rig.state.steps_total, want);
        long long d = (long long)rig.state.steps_total - prev_steps;
        long long exact_x1e6 = prev_rate; /* rate(k) * 1 ms in millionths of a step */
        CHECK(d * 1000000 - exact_x1e6 < 1000000 && exact_x1e6 - d * 1000000 < 1000000);
        prev_steps = rig.state.steps_total;
        prev_rate = rig.state.rate_millisteps_s;
    }
}

const test_case_t device_tests[] = {
    {"device_power_on_stream", test_power_on_stream},
    {"device_identify", test_identify},
    {"device_config_ranges", test_config_ranges},
    {"device_arm_checks_in_order", test_arm_checks_in_order},
    {"device_arm_without_commands_times_out", test_arm_without_commands_times_out},
    {"device_timeout_ramp_closed_form", test_timeout_ramp},
    {"device_command_deadline", test_command_deadline_is_earlier_of_expiry_and_timeout},
    {"device_command_rules", test_command_rules},
    {"device_command_right_behind_the_arm", test_command_right_behind_the_arm},
    {"device_rate_and_accel_limits", test_rate_and_accel_limits},
    {"device_disarm", test_disarm},
    {"device_ping", test_ping},
    {"device_end_stop_stop_mode", test_end_stop_stop_mode},
    {"device_end_stop_ramp_mode", test_end_stop_ramp_mode},
    {"device_driver_fault", test_driver_fault},
    {"device_receive_errors", test_receive_errors},
    {"device_rx_queue_overflow", test_rx_queue_overflow},
    {"device_tx_overflow", test_tx_overflow_spends_sequence_numbers},
    {"device_wraps", test_wraps},
    {"device_steps_total_follows_rates", test_steps_total_follows_rates},
    {0, 0},
};
