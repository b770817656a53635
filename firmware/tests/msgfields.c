#include "msgfields.h"

#include <stdio.h>
#include <string.h>

#define F(t, member, name, kind) {t, name, offsetof(cip_msg_t, u.member), kind}

static const msg_field_t fields[] = {
    F(CIP_T_COMMAND, command.rate_millisteps_s, "rate_millisteps_s", F_I32),
    F(CIP_T_COMMAND, command.expires_us, "expires_us", F_U32),
    F(CIP_T_COMMAND, command.state_seq, "state_seq", F_U32),
    F(CIP_T_CONFIG, config.max_rate_millisteps_s, "max_rate_millisteps_s", F_U32),
    F(CIP_T_CONFIG, config.accel_steps_s2, "accel_steps_s2", F_U32),
    F(CIP_T_CONFIG, config.decel_steps_s2, "decel_steps_s2", F_U32),
    F(CIP_T_CONFIG, config.command_timeout_us, "command_timeout_us", F_U32),
    F(CIP_T_CONFIG, config.end_stop_mode, "end_stop_mode", F_U8),
    F(CIP_T_ARM, arm.state_t_us, "state_t_us", F_U32),
    F(CIP_T_STATE, state.t_us, "t_us", F_U32),
    F(CIP_T_STATE, state.cart_counts, "cart_counts", F_I32),
    F(CIP_T_STATE, state.pendulum_counts, "pendulum_counts", F_I32),
    F(CIP_T_STATE, state.steps_total, "steps_total", F_I32),
    F(CIP_T_STATE, state.rate_millisteps_s, "rate_millisteps_s", F_I32),
    F(CIP_T_STATE, state.command_seq, "command_seq", F_U32),
    F(CIP_T_STATE, state.command_rx_us, "command_rx_us", F_U32),
    F(CIP_T_STATE, state.mode, "mode", F_U8),
    F(CIP_T_STATE, state.status, "status", F_U16),
    F(CIP_T_STATE, state.faults, "faults", F_U16),
    F(CIP_T_STATE, state.rx_errors, "rx_errors", F_U16),
    F(CIP_T_STATE, state.commands_dropped, "commands_dropped", F_U16),
    F(CIP_T_IDENTITY, identity.request_seq, "request_seq", F_U32),
    F(CIP_T_IDENTITY, identity.firmware_id, "firmware_id", F_STR16),
    F(CIP_T_IDENTITY, identity.firmware_version, "firmware_version", F_U32),
    F(CIP_T_IDENTITY, identity.tick_us, "tick_us", F_U32),
    F(CIP_T_IDENTITY, identity.cart_counts_per_m, "cart_counts_per_m", F_U32),
    F(CIP_T_IDENTITY, identity.pendulum_counts_per_rev, "pendulum_counts_per_rev", F_U32),
    F(CIP_T_IDENTITY, identity.steps_per_m, "steps_per_m", F_U32),
    F(CIP_T_IDENTITY, identity.max_rate_millisteps_s, "max_rate_millisteps_s", F_U32),
    F(CIP_T_IDENTITY, identity.max_accel_steps_s2, "max_accel_steps_s2", F_U32),
    F(CIP_T_IDENTITY, identity.min_command_timeout_us, "min_command_timeout_us", F_U32),
    F(CIP_T_IDENTITY, identity.max_command_timeout_us, "max_command_timeout_us", F_U32),
    F(CIP_T_IDENTITY, identity.end_stop_modes, "end_stop_modes", F_U8),
    F(CIP_T_ACK, ack.request_seq, "request_seq", F_U32),
    F(CIP_T_ACK, ack.request_type, "request_type", F_U8),
    F(CIP_T_ACK, ack.rx_us, "rx_us", F_U32),
    F(CIP_T_NAK, nak.request_seq, "request_seq", F_U32),
    F(CIP_T_NAK, nak.request_type, "request_type", F_U8),
    F(CIP_T_NAK, nak.reason, "reason", F_U8),
    F(CIP_T_NAK, nak.field_offset, "field_offset", F_U8),
    F(CIP_T_NAK, nak.detail, "detail", F_U32),
};

static const struct {
    uint8_t type;
    const char *name;
} types[] = {
    {CIP_T_COMMAND, "COMMAND"}, {CIP_T_IDENTIFY, "IDENTIFY"}, {CIP_T_CONFIG, "CONFIG"},
    {CIP_T_ARM, "ARM"},         {CIP_T_DISARM, "DISARM"},     {CIP_T_PING, "PING"},
    {CIP_T_STATE, "STATE"},     {CIP_T_IDENTITY, "IDENTITY"}, {CIP_T_ACK, "ACK"},
    {CIP_T_NAK, "NAK"},
};

const char *msg_type_name(uint8_t type)
{
    for (size_t i = 0; i < sizeof types / sizeof types[0]; i++)
        if (types[i].type == type)
            return types[i].name;
    return NULL;
}

int msg_type_from_name(const char *name)
{
    for (size_t i = 0; i < sizeof types / sizeof types[0]; i++)
        if (strcmp(types[i].name, name) == 0)
            return types[i].type;
    return -1;
}

const msg_field_t *msg_fields(uint8_t type, size_t *count)
{
    const msg_field_t *first = NULL;
    size_t n = 0;
    for (size_t i = 0; i < sizeof fields / sizeof fields[0]; i++) {
        if (fields[i].type != type)
            continue;
        if (!first)
            first = &fields[i];
        n++;
    }
    *count = n;
    return first ? first : fields;
}

long long msg_get(const cip_msg_t *m, const msg_field_t *f)
{
    const unsigned char *p = (const unsigned char *)m + f->offset;
    switch (f->kind) {
    case F_U8: return *(const uint8_t *)p;
    case F_U16: return *(const uint16_t *)(const void *)p;
    case F_U32: return *(const uint32_t *)(const void *)p;
    case F_I32: return *(const int32_t *)(const void *)p;
    default: return 0;
    }
}

void msg_set(cip_msg_t *m, const msg_field_t *f, long long v)
{
    unsigned char *p = (unsigned char *)m + f->offset;
    switch (f->kind) {
    case F_U8: *(uint8_t *)p = (uint8_t)v; break;
    case F_U16: *(uint16_t *)(void *)p = (uint16_t)v; break;
    case F_U32: *(uint32_t *)(void *)p = (uint32_t)v; break;
    case F_I32: *(int32_t *)(void *)p = (int32_t)v; break;
    default: break;
    }
}

uint8_t *msg_text(cip_msg_t *m, const msg_field_t *f)
{
    return (uint8_t *)m + f->offset;
}

int msg_format(const cip_msg_t *m, char *out, size_t cap)
{
    const char *name = msg_type_name(m->type);
    size_t count, used;
    int w;
    if (!name)
        return -1;
    w = snprintf(out, cap, "%s seq=%lu", name, (unsigned long)m->seq);
    if (w < 0 || (size_t)w >= cap)
        return -1;
    used = (size_t)w;
    const msg_field_t *f = msg_fields(m->type, &count);
    for (size_t i = 0; i < count; i++) {
        if (f[i].kind == F_STR16) {
            char hex[33];
            hex_encode((const unsigned char *)m + f[i].offset, 16, hex);
            w = snprintf(out + used, cap - used, " %s=%s", f[i].name, hex);
        } else {
            w = snprintf(out + used, cap - used, " %s=%lld", f[i].name, msg_get(m, &f[i]));
        }
        if (w < 0 || (size_t)w >= cap - used)
            return -1;
        used += (size_t)w;
    }
    return (int)used;
}

static int nibble(char c)
{
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

int hex_decode(const char *hex, unsigned char *out, size_t cap)
{
    size_t n = strlen(hex);
    if (n % 2 || n / 2 > cap)
        return -1;
    for (size_t i = 0; i < n / 2; i++) {
        int hi = nibble(hex[2 * i]), lo = nibble(hex[2 * i + 1]);
        if (hi < 0 || lo < 0)
            return -1;
        out[i] = (unsigned char)(hi << 4 | lo);
    }
    return (int)(n / 2);
}

void hex_encode(const unsigned char *in, size_t n, char *out)
{
    static const char digits[] = "0123456789abcdef";
    for (size_t i = 0; i < n; i++) {
        out[2 * i] = digits[in[i] >> 4];
        out[2 * i + 1] = digits[in[i] & 15];
    }
    out[2 * n] = 0;
}
