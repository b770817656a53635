#include "rig.h"

#include "../paper_board.h"

#include <string.h>

void rig_init(rig_t *r, uint32_t start_us)
{
    memset(r, 0, sizeof *r);
    cip_paper_board(&r->board, "cip-fw-test");
    r->board.firmware_version = 0x000100;
    cip_device_init(&r->dev, &r->board);
    cip_txbuf_init(&r->tx);
    r->in.t_us = start_us;
}

uint32_t rig_send_version(rig_t *r, cip_msg_t *m, uint32_t rx_before_us, uint8_t version)
{
    uint8_t wire[CIP_MAX_WIRE_BYTES];
    m->version = version;
    m->seq = r->host_seq++;
    size_t n = cip_encode(m, wire, sizeof wire);
    rig_raw(r, wire, n - 1, r->in.t_us - rx_before_us);
    return m->seq;
}

uint32_t rig_send(rig_t *r, cip_msg_t *m, uint32_t rx_before_us)
{
    return rig_send_version(r, m, rx_before_us, CIP_PROTOCOL_VERSION);
}

void rig_raw(rig_t *r, const uint8_t *frame, size_t n, uint32_t rx_us)
{
    cip_device_receive(&r->dev, frame, n, rx_us);
}

void rig_tick(rig_t *r)
{
    cip_framer_t f;
    const uint8_t *data;
    size_t n;
    int got_state = 0;
    cip_device_tick(&r->dev, &r->in, &r->tx, &r->out);
    r->rate_sum += r->out.rate_millisteps_s;
    r->n_replies = 0;
    cip_framer_init(&f);
    while ((n = cip_txbuf_peek(&r->tx, &data)) != 0) {
        for (size_t i = 0; i < n; i++) {
            if (cip_framer_push(&f, data[i]) != CIP_FRAMER_FRAME)
                continue;
            cip_msg_t m;
            if (cip_decode(f.buf, f.done, &m) != CIP_OK) {
                r->bad_frames++;
                continue;
            }
            if (m.type == CIP_T_STATE) {
                r->state = m.u.state;
                r->state_seq = m.seq;
                r->state_t_us = m.u.state.t_us;
                got_state++;
            } else if (r->n_replies < RIG_MAX_REPLIES) {
                if (got_state)
                    r->bad_frames++; /* replies must precede STATE */
                r->replies[r->n_replies++] = m;
            }
        }
        cip_txbuf_consume(&r->tx, n);
    }
    if (got_state != 1)
        r->bad_frames++;
    r->in.t_us += CIP_TICK_US;
}

cip_msg_t rig_request(rig_t *r, cip_msg_t *m)
{
    cip_msg_t none;
    uint32_t seq = rig_send(r, m, 500);
    rig_tick(r);
    memset(&none, 0, sizeof none);
    if (r->n_replies != 1)
        return none;
    const cip_msg_t *rep = &r->replies[0];
    uint32_t named = rep->type == CIP_T_ACK        ? rep->u.ack.request_seq
                     : rep->type == CIP_T_NAK      ? rep->u.nak.request_seq
                     : rep->type == CIP_T_IDENTITY ? rep->u.identity.request_seq
                                                   : seq + 1;
    return named == seq ? *rep : none;
}

cip_msg_t msg_config(uint32_t max_rate, uint32_t accel, uint32_t decel, uint32_t timeout,
                     uint8_t mode)
{
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_CONFIG;
    m.u.config.max_rate_millisteps_s = max_rate;
    m.u.config.accel_steps_s2 = accel;
    m.u.config.decel_steps_s2 = decel;
    m.u.config.command_timeout_us = timeout;
    m.u.config.end_stop_mode = mode;
    return m;
}

cip_msg_t msg_arm(uint32_t state_t_us)
{
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_ARM;
    m.u.arm.state_t_us = state_t_us;
    return m;
}

cip_msg_t msg_simple(uint8_t type)
{
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = type;
    return m;
}

cip_msg_t msg_command(int32_t rate, uint32_t expires_us, uint32_t state_seq)
{
    cip_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = CIP_T_COMMAND;
    m.u.command.rate_millisteps_s = rate;
    m.u.command.expires_us = expires_us;
    m.u.command.state_seq = state_seq;
    return m;
}

int rig_configure(rig_t *r, uint32_t max_rate, uint32_t accel, uint32_t decel,
                  uint32_t timeout, uint8_t mode)
{
    cip_msg_t m = msg_config(max_rate, accel, decel, timeout, mode);
    return rig_request(r, &m).type == CIP_T_ACK;
}

int rig_arm(rig_t *r)
{
    cip_msg_t m = msg_arm(r->state_t_us);
    return rig_request(r, &m).type == CIP_T_ACK;
}

void rig_command_tick(rig_t *r, int32_t rate, uint32_t valid_us)
{
    cip_msg_t m = msg_command(rate, r->state_t_us + valid_us, r->state_seq);
    rig_send(r, &m, 500);
    rig_tick(r);
}
