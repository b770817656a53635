#include "cip_device.h"

#include <string.h>

#include "cip_codec.h"

int cip_board_check(const cip_board_t *b)
{
    size_t end = 16;
    while (end > 0 && b->firmware_id[end - 1] == 0)
        end--;
    for (size_t i = 0; i < end; i++)
        if (b->firmware_id[i] < 0x20 || b->firmware_id[i] > 0x7E)
            return 1;
    if (b->max_rate_millisteps_s < 1u || b->max_rate_millisteps_s > CIP_RATE_CEILING)
        return 2;
    if (b->max_accel_steps_s2 < 1u)
        return 3;
    if (b->min_command_timeout_us < CIP_MIN_COMMAND_TIMEOUT_FLOOR_US ||
        b->max_command_timeout_us < b->min_command_timeout_us ||
        b->max_command_timeout_us > 0x7FFFFFFFu)
        return 4;
    if (!(b->end_stop_modes & (1u << CIP_END_STOP_STOP)))
        return 5;
    return 0;
}

void cip_device_init(cip_device_t *d, const cip_board_t *board)
{
    memset(d, 0, sizeof *d);
    d->board = board;
    d->config.max_rate_millisteps_s = CIP_DEFAULT_MAX_RATE_MILLISTEPS_S;
    d->config.accel_steps_s2 = CIP_DEFAULT_ACCEL_STEPS_S2;
    d->config.decel_steps_s2 = CIP_DEFAULT_DECEL_STEPS_S2;
    d->config.command_timeout_us = CIP_DEFAULT_COMMAND_TIMEOUT_US;
    d->config.end_stop_mode = CIP_DEFAULT_END_STOP_MODE;
    d->mode = CIP_MODE_DISARMED;
    d->faults = CIP_FA_POWER_ON;
    cip_stepgen_init(&d->gen);
}

void cip_device_receive(cip_device_t *d, const uint8_t *frame, size_t n, uint32_t rx_us)
{
    if (d->rx_count >= CIP_RX_QUEUE_FRAMES || n > CIP_MAX_ENCODED_BYTES) {
        d->rx_errors++;
        return;
    }
    cip_rx_slot_t *s = &d->rx[d->rx_count++];
    s->rx_us = rx_us;
    s->len = (uint8_t)n;
    memcpy(s->frame, frame, n);
}

void cip_device_rx_error(cip_device_t *d)
{
    d->rx_errors++;
}

static void send(cip_device_t *d, cip_txbuf_t *tx, cip_msg_t *m)
{
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    m->version = CIP_PROTOCOL_VERSION;
    m->seq = d->tx_seq++; /* spent even when the frame is dropped (section 1) */
    size_t n = cip_encode(m, wire, sizeof wire);
    if (n)
        cip_txbuf_put(tx, wire, n);
}

static void nak(cip_device_t *d, cip_txbuf_t *tx, uint32_t seq, uint8_t type, uint8_t reason,
                uint32_t detail, uint8_t field_offset)
{
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_NAK;
    m.u.nak.request_seq = seq;
    m.u.nak.request_type = type;
    m.u.nak.reason = reason;
    m.u.nak.field_offset = field_offset;
    m.u.nak.detail = detail;
    send(d, tx, &m);
}

static void ack(cip_device_t *d, cip_txbuf_t *tx, uint32_t seq, uint8_t type, uint32_t rx_us)
{
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_ACK;
    m.u.ack.request_seq = seq;
    m.u.ack.request_type = type;
    m.u.ack.rx_us = rx_us;
    send(d, tx, &m);
}

static void identity(cip_device_t *d, cip_txbuf_t *tx, uint32_t seq)
{
    const cip_board_t *b = d->board;
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_IDENTITY;
    cip_identity_t *id = &m.u.identity;
    id->request_seq = seq;
    memcpy(id->firmware_id, b->firmware_id, sizeof id->firmware_id);
    id->firmware_version = b->firmware_version;
    id->tick_us = CIP_TICK_US;
    id->cart_counts_per_m = b->cart_counts_per_m;
    id->pendulum_counts_per_rev = b->pendulum_counts_per_rev;
    id->steps_per_m = b->steps_per_m;
    id->max_rate_millisteps_s = b->max_rate_millisteps_s;
    id->max_accel_steps_s2 = b->max_accel_steps_s2;
    id->min_command_timeout_us = b->min_command_timeout_us;
    id->max_command_timeout_us = b->max_command_timeout_us;
    id->end_stop_modes = b->end_stop_modes;
    send(d, tx, &m);
}

/* 6.6 CONFIG: the first field out of range, in payload order, is named. */
static void configure(cip_device_t *d, cip_txbuf_t *tx, const cip_msg_t *m, uint32_t rx_us)
{
    const cip_board_t *b = d->board;
    const cip_config_t *c = &m->u.config;
    struct {
        uint32_t value, low, high;
        uint8_t offset;
    } checks[4] = {
        {c->max_rate_millisteps_s, 1u, b->max_rate_millisteps_s, CIP_OFF_CONFIG_MAX_RATE},
        {c->accel_steps_s2, 1u, b->max_accel_steps_s2, CIP_OFF_CONFIG_ACCEL},
        {c->decel_steps_s2, 1u, b->max_accel_steps_s2, CIP_OFF_CONFIG_DECEL},
        {c->command_timeout_us, b->min_command_timeout_us, b->max_command_timeout_us,
         CIP_OFF_CONFIG_TIMEOUT},
    };
    if (d->mode == CIP_MODE_ARMED || d->mode == CIP_MODE_RAMPING) {
        nak(d, tx, m->seq, CIP_T_CONFIG, CIP_NAK_BAD_STATE, d->mode, 0);
        return;
    }
    for (size_t i = 0; i < 4; i++) {
        if (checks[i].value < checks[i].low) {
            nak(d, tx, m->seq, CIP_T_CONFIG, CIP_NAK_BAD_VALUE, checks[i].low, checks[i].offset);
            return;
        }
        if (checks[i].value > checks[i].high) {
            nak(d, tx, m->seq, CIP_T_CONFIG, CIP_NAK_BAD_VALUE, checks[i].high,
                checks[i].offset);
            return;
        }
    }
    if (c->end_stop_mode > 7u || !((b->end_stop_modes >> c->end_stop_mode) & 1u)) {
        nak(d, tx, m->seq, CIP_T_CONFIG, CIP_NAK_BAD_VALUE, b->end_stop_modes,
            CIP_OFF_CONFIG_END_STOP_MODE);
        return;
    }
    d->config = *c;
    d->configured = 1;
    ack(d, tx, m->seq, CIP_T_CONFIG, rx_us);
}

/* 6.6 ARM, checked in the spec's order. */
static void arm(cip_device_t *d, cip_txbuf_t *tx, const cip_msg_t *m, uint32_t rx_us,
                const cip_inputs_t *in)
{
    if (d->mode == CIP_MODE_ARMED || d->mode == CIP_MODE_RAMPING) {
        nak(d, tx, m->seq, CIP_T_ARM, CIP_NAK_BAD_STATE, d->mode, 0);
        return;
    }
    /* FAULT leaves only to DISARMED (step 3), so the mode refuses as the input does. */
    if (in->driver_fault || d->mode == CIP_MODE_FAULT) {
        nak(d, tx, m->seq, CIP_T_ARM, CIP_NAK_FAULT_ACTIVE, CIP_ST_DRIVER_FAULT, 0);
        return;
    }
    if (!d->configured) {
        nak(d, tx, m->seq, CIP_T_ARM, CIP_NAK_NOT_CONFIGURED, 0, 0);
        return;
    }
    int32_t age = cip_diff_u32(rx_us, m->u.arm.state_t_us);
    if (age < 0 || age > CIP_ARM_MAX_AGE_US) {
        nak(d, tx, m->seq, CIP_T_ARM, CIP_NAK_STALE_STATE, rx_us - m->u.arm.state_t_us, 0);
        return;
    }
    d->mode = CIP_MODE_ARMED;
    d->faults = 0;
    d->rate = 0;
    d->target = 0;
    d->reference_seq = m->seq;
    d->deadline_us = in->t_us + d->config.command_timeout_us;
    ack(d, tx, m->seq, CIP_T_ARM, rx_us);
}

typedef struct {
    int have;
    cip_command_t cmd;
    uint32_t seq;
    uint32_t rx_us;
} candidate_t;

/* 6.4: a COMMAND handled at step 2 becomes the candidate or is dropped. */
static void command(cip_device_t *d, const cip_msg_t *m, uint32_t rx_us, candidate_t *c,
                    uint16_t *status)
{
    if (d->mode != CIP_MODE_ARMED || cip_diff_u32(m->seq, d->reference_seq) <= 0) {
        d->commands_dropped++;
        return;
    }
    if (cip_diff_u32(m->u.command.expires_us, rx_us) <= 0) {
        d->commands_dropped++;
        *status |= CIP_ST_COMMAND_STALE;
        return;
    }
    if (c->have) {
        d->commands_dropped++; /* one of the two is not the newest */
        if (cip_diff_u32(m->seq, c->seq) <= 0)
            return;
    }
    c->have = 1;
    c->cmd = m->u.command;
    c->seq = m->seq;
    c->rx_us = rx_us;
}

/* One queued frame: decoding order, receive errors (6.8), requests (6.6). */
static void handle(cip_device_t *d, const cip_rx_slot_t *s, const cip_inputs_t *in,
                   cip_txbuf_t *tx, candidate_t *cand, uint16_t *status)
{
    uint8_t payload[CIP_MAX_DECODED_BYTES];
    size_t n = 0;
    cip_msg_t m;
    if (cip_unframe(s->frame, s->len, payload, &n) != CIP_OK) {
        d->rx_errors++; /* steps 1-3: nothing in it can be trusted */
        return;
    }
    cip_err_t err = cip_decode_payload(payload, n, CIP_PROTOCOL_VERSION, &m);
    if (err == CIP_E_VERSION) {
        nak(d, tx, m.seq, m.type, CIP_NAK_WRONG_VERSION, CIP_PROTOCOL_VERSION, 0);
        return;
    }
    if (err == CIP_E_UNKNOWN_TYPE || !cip_is_host_type(m.type)) {
        nak(d, tx, m.seq, m.type, CIP_NAK_UNKNOWN_TYPE, m.type, 0);
        return;
    }
    if (err != CIP_OK) { /* LengthError: host types have no field that can fail step 7 */
        nak(d, tx, m.seq, m.type, CIP_NAK_BAD_LENGTH, (uint32_t)cip_payload_size(m.type), 0);
        return;
    }
    switch (m.type) {
    case CIP_T_COMMAND:
        command(d, &m, s->rx_us, cand, status);
        break;
    case CIP_T_IDENTIFY:
        identity(d, tx, m.seq);
        break;
    case CIP_T_CONFIG:
        configure(d, tx, &m, s->rx_us);
        break;
    case CIP_T_ARM:
        arm(d, tx, &m, s->rx_us, in);
        break;
    case CIP_T_DISARM:
        if (d->mode == CIP_MODE_ARMED)
            d->mode = d->rate != 0 ? CIP_MODE_RAMPING : CIP_MODE_DISARMED;
        ack(d, tx, m.seq, CIP_T_DISARM, s->rx_us);
        break;
    default: /* PING */
        ack(d, tx, m.seq, CIP_T_PING, s->rx_us);
        break;
    }
}

static int outputs_on(uint8_t mode)
{
    return mode == CIP_MODE_ARMED || mode == CIP_MODE_RAMPING;
}

void cip_device_tick(cip_device_t *d, const cip_inputs_t *in, cip_txbuf_t *tx,
                     cip_outputs_t *out)
{
    uint16_t status = 0;
    candidate_t cand;
    uint32_t steps_at_k = d->gen.steps_total;
    memset(&cand, 0, sizeof cand);

    /* 2: the frames of this tick in arrival order; replies go out before STATE. */
    for (size_t i = 0; i < d->rx_count; i++)
        handle(d, &d->rx[i], in, tx, &cand, &status);
    d->rx_count = 0;

    /* 3: the driver's fault input. */
    if (in->driver_fault) {
        status |= CIP_ST_DRIVER_FAULT;
        if (d->mode != CIP_MODE_FAULT) {
            d->faults |= CIP_FA_DRIVER_FAULT;
            d->mode = CIP_MODE_FAULT;
            d->rate = 0;
            d->target = 0;
        }
    } else if (d->mode == CIP_MODE_FAULT) {
        d->mode = CIP_MODE_DISARMED;
    }

    /* 4: the newest valid COMMAND, or the command timeout (6.5). */
    if (cand.have && d->mode != CIP_MODE_ARMED) {
        d->commands_dropped++;
        cand.have = 0;
    }
    if (d->mode == CIP_MODE_ARMED) {
        if (cand.have) {
            uint32_t latest = cand.rx_us + d->config.command_timeout_us;
            d->command_seq = cand.seq;
            d->command_rx_us = cand.rx_us;
            d->command_state_seq = cand.cmd.state_seq;
            d->reference_seq = cand.seq;
            d->target = cand.cmd.rate_millisteps_s;
            d->deadline_us =
                cip_diff_u32(cand.cmd.expires_us, latest) < 0 ? cand.cmd.expires_us : latest;
            status |= CIP_ST_COMMAND_APPLIED;
        } else if (cip_diff_u32(in->t_us, d->deadline_us) >= 0) {
            d->faults |= CIP_FA_COMMAND_TIMEOUT;
            d->mode = CIP_MODE_RAMPING;
        }
    }

    /* 5: end stops (6.7), against the rate of the previous tick. */
    if (outputs_on(d->mode) &&
        ((in->end_stop_neg && d->rate < 0) || (in->end_stop_pos && d->rate > 0))) {
        d->faults |= CIP_FA_END_STOP;
        if (d->config.end_stop_mode == CIP_END_STOP_STOP) {
            d->rate = 0;
            d->mode = CIP_MODE_DISARMED;
        } else {
            d->mode = CIP_MODE_RAMPING;
        }
    }

    /* 6: the rate from t_k to t_(k+1). */
    if (d->mode == CIP_MODE_ARMED) {
        d->rate = cip_slew(d->rate, d->target, d->config.max_rate_millisteps_s,
                           d->config.accel_steps_s2, in->end_stop_neg, in->end_stop_pos,
                           &status);
    } else if (d->mode == CIP_MODE_RAMPING) {
        int stopped = 0;
        d->rate = cip_ramp(d->rate, d->config.decel_steps_s2, &stopped);
        if (stopped)
            d->mode = CIP_MODE_DISARMED;
    } else {
        d->rate = 0;
    }

    /* 7: STATE k (the replies of step 2 are already queued before it). */
    if (outputs_on(d->mode))
        status |= CIP_ST_OUTPUTS_ENABLED;
    if (d->configured)
        status |= CIP_ST_CONFIGURED;
    if (in->end_stop_neg)
        status |= CIP_ST_END_STOP_NEG;
    if (in->end_stop_pos)
        status |= CIP_ST_END_STOP_POS;
    if (in->late)
        status |= CIP_ST_LATE_TICK;

    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_STATE;
    cip_state_t *s = &m.u.state;
    s->t_us = in->t_us;
    s->cart_counts = in->cart_counts;
    s->pendulum_counts = in->pendulum_counts;
    s->steps_total = cip_u32_to_i32(steps_at_k);
    s->rate_millisteps_s = d->rate;
    s->command_seq = d->command_seq;
    s->command_rx_us = d->command_rx_us;
    s->mode = d->mode;
    s->status = status;
    s->faults = d->faults;
    s->rx_errors = d->rx_errors;
    s->commands_dropped = d->commands_dropped;
    send(d, tx, &m);

    /* 8: the steps of the coming tick. */
    out->rate_millisteps_s = d->rate;
    out->outputs_enabled = (uint8_t)outputs_on(d->mode);
    out->steps = out->outputs_enabled ? cip_stepgen_advance(&d->gen, d->rate) : 0;
}
