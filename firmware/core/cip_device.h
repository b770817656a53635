/*
 * The device of docs/device_protocol.md, section 6: the ARM / DISARM state machine, the
 * request handlers, the COMMAND rules, the command timeout and its stop ramp, the end
 * stops, and the STATE of every tick. No hardware: cip_firmware.c feeds it what the HAL
 * reads and applies what it returns, so every rule is testable tick by tick.
 */
#ifndef CIP_DEVICE_H
#define CIP_DEVICE_H

#include <stddef.h>
#include <stdint.h>

#include "cip_proto.h"
#include "cip_stepgen.h"
#include "cip_txbuf.h"

#ifndef CIP_RX_QUEUE_FRAMES
#define CIP_RX_QUEUE_FRAMES 16u /* frames held for one tick (the spec asks for at least 8) */
#endif

/* What the board is and what its step generator can do: IDENTITY reports it and CONFIG
 * is checked against it. */
typedef struct {
    uint8_t firmware_id[16]; /* printable ASCII, NUL-padded */
    uint32_t firmware_version; /* major * 65536 + minor * 256 + patch */
    uint32_t cart_counts_per_m;
    uint32_t pendulum_counts_per_rev;
    uint32_t steps_per_m;
    uint32_t max_rate_millisteps_s; /* 1 to CIP_RATE_CEILING */
    uint32_t max_accel_steps_s2;    /* >= 1 */
    uint32_t min_command_timeout_us; /* >= 2000 */
    uint32_t max_command_timeout_us; /* >= min_command_timeout_us */
    uint8_t end_stop_modes;          /* bit m: end-stop mode m supported; bit 0 required */
} cip_board_t;

/* 0 when the board description is usable, else the number of its first bad field
 * (1 firmware_id, 2 max_rate, 3 max_accel, 4 timeouts, 5 end_stop_modes). */
int cip_board_check(const cip_board_t *board);

/* Step 1 of the tick: what the hardware says at t_k. */
typedef struct {
    uint32_t t_us;           /* t_k */
    int32_t cart_counts;     /* extended to 32 bits */
    int32_t pendulum_counts; /* extended to 32 bits */
    uint8_t end_stop_neg;
    uint8_t end_stop_pos;
    uint8_t driver_fault;
    uint8_t late; /* the tick started late */
} cip_inputs_t;

/* Step 8: what the outputs do from t_k to t_(k+1). */
typedef struct {
    int32_t rate_millisteps_s;
    int32_t steps; /* pulses to issue over the tick, signed (direction) */
    uint8_t outputs_enabled;
} cip_outputs_t;

typedef struct {
    uint32_t rx_us;
    uint8_t len;
    uint8_t frame[CIP_MAX_ENCODED_BYTES];
} cip_rx_slot_t;

typedef struct {
    const cip_board_t *board;
    cip_config_t config;
    uint8_t configured;
    uint8_t mode;
    uint16_t faults;
    int32_t rate;   /* millisteps/s from this tick to the next */
    int32_t target; /* rate of the COMMAND in force */
    cip_stepgen_t gen;
    uint32_t command_seq;
    uint32_t command_rx_us;
    uint32_t command_state_seq; /* its state_seq: a port's diagnostics can time 7.6 */
    uint32_t reference_seq; /* the one COMMAND reference (6.4): the seq of the last ARM
                               accepted or COMMAND applied; a COMMAND must be newer */
    uint32_t deadline_us;
    uint16_t rx_errors;
    uint16_t commands_dropped;
    uint32_t tx_seq;
    size_t rx_count;
    cip_rx_slot_t rx[CIP_RX_QUEUE_FRAMES];
} cip_device_t;

/* Boot: DISARMED, not configured, CONFIG defaults, faults POWER_ON, sequence 0. */
void cip_device_init(cip_device_t *d, const cip_board_t *board);

/* Queue one received frame (the bytes between delimiters) that completed at rx_us; it is
 * handled at the next tick. A full queue drops it and counts it in rx_errors. */
void cip_device_receive(cip_device_t *d, const uint8_t *frame, size_t n, uint32_t rx_us);

/* A too-long frame was dropped by the receiver (rx_errors + 1). */
void cip_device_rx_error(cip_device_t *d);

/* Steps 2-8 of tick k: handles the queued frames, runs the safety logic and the rate,
 * appends the replies and STATE k to tx, and returns the outputs for the coming tick. */
void cip_device_tick(cip_device_t *d, const cip_inputs_t *in, cip_txbuf_t *tx,
                     cip_outputs_t *out);

#endif
