/* A device core with a scripted host: frames in between ticks, replies and STATE out. */
#ifndef CIP_TEST_RIG_H
#define CIP_TEST_RIG_H

#include "../core/cip_codec.h"
#include "../core/cip_device.h"
#include "../core/cip_framer.h"

#define RIG_MAX_REPLIES 40

typedef struct {
    cip_board_t board;
    cip_device_t dev;
    cip_txbuf_t tx;
    cip_inputs_t in; /* inputs of the next tick; in.t_us is its t_k */
    cip_outputs_t out;
    uint32_t host_seq;
    cip_msg_t replies[RIG_MAX_REPLIES];
    size_t n_replies;
    cip_state_t state; /* STATE of the last tick */
    uint32_t state_seq;
    uint32_t state_t_us;
    int bad_frames;     /* device frames that failed to decode */
    long long rate_sum; /* sum of the rates of the ticks run (millisteps/s) */
} rig_t;

void rig_init(rig_t *r, uint32_t start_us);
/* Encode m with the next host seq and queue it as arriving rx_before_us before the next
 * tick; returns the seq used. */
uint32_t rig_send(rig_t *r, cip_msg_t *m, uint32_t rx_before_us);
uint32_t rig_send_version(rig_t *r, cip_msg_t *m, uint32_t rx_before_us, uint8_t version);
void rig_raw(rig_t *r, const uint8_t *frame, size_t n, uint32_t rx_us);
/* Run one tick at in.t_us, decode what it sent, advance in.t_us by 1000. */
void rig_tick(rig_t *r);
/* Send m, tick, expect exactly one reply: returns it (type 0 when not exactly one). */
cip_msg_t rig_request(rig_t *r, cip_msg_t *m);

cip_msg_t msg_config(uint32_t max_rate, uint32_t accel, uint32_t decel, uint32_t timeout,
                     uint8_t mode);
cip_msg_t msg_arm(uint32_t state_t_us);
cip_msg_t msg_simple(uint8_t type);
cip_msg_t msg_command(int32_t rate, uint32_t expires_us, uint32_t state_seq);

/* configure, then arm on the last STATE; 1 when both are ACKed */
int rig_configure(rig_t *r, uint32_t max_rate, uint32_t accel, uint32_t decel,
                  uint32_t timeout, uint8_t mode);
int rig_arm(rig_t *r);
/* One COMMAND answering the last STATE (arrives 500 us before the next tick, valid for
 * valid_us), then a tick. */
void rig_command_tick(rig_t *r, int32_t rate, uint32_t valid_us);

#endif
