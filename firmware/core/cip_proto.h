/*
 * The cip_ros device protocol, version 1 (docs/device_protocol.md): constants, codes
 * and the fields of every message. Integers only; no hardware, no allocation.
 */
#ifndef CIP_PROTO_H
#define CIP_PROTO_H

#include <stdint.h>

#define CIP_PROTOCOL_VERSION 1u
#define CIP_HEADER_BYTES 6u
#define CIP_CRC_BYTES 2u
#define CIP_MAX_PAYLOAD_BYTES 124u
#define CIP_MAX_DECODED_BYTES (CIP_MAX_PAYLOAD_BYTES + CIP_CRC_BYTES)   /* 126 */
#define CIP_MIN_DECODED_BYTES (CIP_HEADER_BYTES + CIP_CRC_BYTES)        /* 8 */
#define CIP_MAX_ENCODED_BYTES (CIP_MAX_DECODED_BYTES + 1u)              /* 127 */
#define CIP_MAX_WIRE_BYTES (CIP_MAX_ENCODED_BYTES + 1u)                 /* 128 */

#define CIP_TICK_US 1000u
#define CIP_ARM_MAX_AGE_US 50000
#define CIP_MIN_COMMAND_TIMEOUT_FLOOR_US 2000u /* IDENTITY min_command_timeout_us >= this */

/* Message types (header byte 1). */
enum {
    CIP_T_COMMAND = 0x01,
    CIP_T_IDENTIFY = 0x02,
    CIP_T_CONFIG = 0x03,
    CIP_T_ARM = 0x04,
    CIP_T_DISARM = 0x05,
    CIP_T_PING = 0x06,
    CIP_T_STATE = 0x81,
    CIP_T_IDENTITY = 0x82,
    CIP_T_ACK = 0x83,
    CIP_T_NAK = 0x84
};

/* Payload lengths (header included). */
enum {
    CIP_LEN_COMMAND = 18,
    CIP_LEN_IDENTIFY = 6,
    CIP_LEN_CONFIG = 23,
    CIP_LEN_ARM = 10,
    CIP_LEN_DISARM = 6,
    CIP_LEN_PING = 6,
    CIP_LEN_STATE = 43,
    CIP_LEN_IDENTITY = 63,
    CIP_LEN_ACK = 15,
    CIP_LEN_NAK = 17
};

/* Payload offsets of the CONFIG fields (NAK BAD_VALUE names them). */
enum {
    CIP_OFF_CONFIG_MAX_RATE = 6,
    CIP_OFF_CONFIG_ACCEL = 10,
    CIP_OFF_CONFIG_DECEL = 14,
    CIP_OFF_CONFIG_TIMEOUT = 18,
    CIP_OFF_CONFIG_END_STOP_MODE = 22
};

/* 5.1 DeviceMode */
enum { CIP_MODE_DISARMED = 0, CIP_MODE_ARMED = 1, CIP_MODE_RAMPING = 2, CIP_MODE_FAULT = 3 };

/* 5.2 Status bits (this tick only) */
enum {
    CIP_ST_OUTPUTS_ENABLED = 1u << 0,
    CIP_ST_CONFIGURED = 1u << 1,
    CIP_ST_END_STOP_NEG = 1u << 2,
    CIP_ST_END_STOP_POS = 1u << 3,
    CIP_ST_DRIVER_FAULT = 1u << 4,
    CIP_ST_COMMAND_APPLIED = 1u << 5,
    CIP_ST_RATE_LIMITED = 1u << 6,
    CIP_ST_ACCEL_LIMITED = 1u << 7,
    CIP_ST_DIRECTION_BLOCKED = 1u << 8,
    CIP_ST_COMMAND_STALE = 1u << 9,
    CIP_ST_LATE_TICK = 1u << 10
};

/* 5.3 Fault bits (latched until an accepted ARM) */
enum {
    CIP_FA_COMMAND_TIMEOUT = 1u << 0,
    CIP_FA_END_STOP = 1u << 1,
    CIP_FA_DRIVER_FAULT = 1u << 2,
    CIP_FA_POWER_ON = 1u << 3
};

/* 5.4 end_stop_mode */
enum { CIP_END_STOP_STOP = 0, CIP_END_STOP_RAMP = 1 };

/* 5.5 NAK reasons */
enum {
    CIP_NAK_UNKNOWN_TYPE = 1,
    CIP_NAK_WRONG_VERSION = 2,
    CIP_NAK_BAD_LENGTH = 3,
    CIP_NAK_BAD_VALUE = 4,
    CIP_NAK_BAD_STATE = 5,
    CIP_NAK_FAULT_ACTIVE = 6,
    CIP_NAK_NOT_CONFIGURED = 7,
    CIP_NAK_STALE_STATE = 8
};

/* Power-on defaults of CONFIG (the paper's rig). */
#define CIP_DEFAULT_MAX_RATE_MILLISTEPS_S 80000000u
#define CIP_DEFAULT_ACCEL_STEPS_S2 1600000u
#define CIP_DEFAULT_DECEL_STEPS_S2 1600000u
#define CIP_DEFAULT_COMMAND_TIMEOUT_US 20000u
#define CIP_DEFAULT_END_STOP_MODE CIP_END_STOP_STOP

typedef struct {
    int32_t rate_millisteps_s;
    uint32_t expires_us;
    uint32_t state_seq;
} cip_command_t;

typedef struct {
    uint32_t max_rate_millisteps_s;
    uint32_t accel_steps_s2;
    uint32_t decel_steps_s2;
    uint32_t command_timeout_us;
    uint8_t end_stop_mode;
} cip_config_t;

typedef struct {
    uint32_t state_t_us;
} cip_arm_t;

typedef struct {
    uint32_t t_us;
    int32_t cart_counts;
    int32_t pendulum_counts;
    int32_t steps_total;
    int32_t rate_millisteps_s;
    uint32_t command_seq;
    uint32_t command_rx_us;
    uint8_t mode;
    uint16_t status;
    uint16_t faults;
    uint16_t rx_errors;
    uint16_t commands_dropped;
} cip_state_t;

typedef struct {
    uint32_t request_seq;
    uint8_t firmware_id[16]; /* printable ASCII padded with 0x00 */
    uint32_t firmware_version;
    uint32_t tick_us;
    uint32_t cart_counts_per_m;
    uint32_t pendulum_counts_per_rev;
    uint32_t steps_per_m;
    uint32_t max_rate_millisteps_s;
    uint32_t max_accel_steps_s2;
    uint32_t min_command_timeout_us;
    uint32_t max_command_timeout_us;
    uint8_t end_stop_modes;
} cip_identity_t;

typedef struct {
    uint32_t request_seq;
    uint8_t request_type;
    uint32_t rx_us;
} cip_ack_t;

typedef struct {
    uint32_t request_seq;
    uint8_t request_type;
    uint8_t reason;
    uint8_t field_offset;
    uint32_t detail;
} cip_nak_t;

/* Any message: the header, and the fields of its type (IDENTIFY, DISARM, PING: none). */
typedef struct {
    uint8_t version;
    uint8_t type;
    uint32_t seq;
    union {
        cip_command_t command;
        cip_config_t config;
        cip_arm_t arm;
        cip_state_t state;
        cip_identity_t identity;
        cip_ack_t ack;
        cip_nak_t nak;
    } u;
} cip_msg_t;

/* Signed difference a - b of two wrapping u32 values (sequence numbers, device times),
 * without relying on implementation-defined conversions. */
static inline int32_t cip_diff_u32(uint32_t a, uint32_t b)
{
    uint32_t d = a - b;
    return d <= 0x7FFFFFFFu ? (int32_t)d : (int32_t)(d - 0x80000000u) - 0x7FFFFFFF - 1;
}

/* A u32 bit pattern as i32 (two's complement), portably. */
static inline int32_t cip_u32_to_i32(uint32_t u)
{
    return u <= 0x7FFFFFFFu ? (int32_t)u : (int32_t)(u - 0x80000000u) - 0x7FFFFFFF - 1;
}

#endif
