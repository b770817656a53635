/* Field names of every message, as the vector file spells them, for tests and tools. */
#ifndef CIP_MSGFIELDS_H
#define CIP_MSGFIELDS_H

#include <stddef.h>

#include "../core/cip_proto.h"

enum { F_U8, F_U16, F_U32, F_I32, F_STR16 };

typedef struct {
    uint8_t type;
    const char *name;
    size_t offset; /* in cip_msg_t */
    int kind;
} msg_field_t;

/* "COMMAND", ... or NULL. */
const char *msg_type_name(uint8_t type);
/* The type byte of a name, or -1. */
int msg_type_from_name(const char *name);
/* The fields of a type after the header, in table order; *count set. */
const msg_field_t *msg_fields(uint8_t type, size_t *count);
/* Integer field value (not STR16). */
long long msg_get(const cip_msg_t *m, const msg_field_t *f);
void msg_set(cip_msg_t *m, const msg_field_t *f, long long v);
/* The bytes of a STR16 field. */
uint8_t *msg_text(cip_msg_t *m, const msg_field_t *f);

/* "<TYPE> seq=<n> <field>=<value> ..." as in the vector file (no name, no frame). */
int msg_format(const cip_msg_t *m, char *out, size_t cap);

/* Hex helpers: returns bytes written, -1 on a bad digit or overflow. */
int hex_decode(const char *hex, unsigned char *out, size_t cap);
void hex_encode(const unsigned char *in, size_t n, char *out);

#endif
