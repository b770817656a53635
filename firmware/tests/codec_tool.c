/*
 * The C codec on stdin/stdout, for comparing it with the Python codec on many frames.
 * Each input line is one request, answered by one output line:
 *   D <hex frame without its 00>  ->  OK <TYPE> seq=<n> <field>=<value> ...  |  ERR <Class>
 *   E <TYPE> seq=<n> <field>=<value> ...  ->  <hex wire frame with its 00>  |  ERR <why>
 * Field syntax as in test/data/device_protocol_vectors.txt.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/cip_codec.h"
#include "msgfields.h"

static void decode_line(const char *hex)
{
    unsigned char frame[2048];
    char text[1024];
    cip_msg_t m;
    int n = hex_decode(hex, frame, sizeof frame);
    if (n < 0) {
        puts("ERR bad-hex");
        return;
    }
    cip_err_t err = cip_decode(frame, (size_t)n, &m);
    if (err != CIP_OK) {
        printf("ERR %s\n", cip_err_name(err));
        return;
    }
    if (msg_format(&m, text, sizeof text) < 0) {
        puts("ERR format");
        return;
    }
    printf("OK %s\n", text);
}

static void encode_line(char *line)
{
    cip_msg_t m;
    size_t count;
    unsigned char wire[CIP_MAX_WIRE_BYTES];
    char hex[2 * CIP_MAX_WIRE_BYTES + 1];
    char *tok = strtok(line, " ");
    int type = tok ? msg_type_from_name(tok) : -1;
    if (type < 0) {
        puts("ERR type");
        return;
    }
    memset(&m, 0, sizeof m);
    m.version = CIP_PROTOCOL_VERSION;
    m.type = (uint8_t)type;
    const msg_field_t *f = msg_fields(m.type, &count);
    while ((tok = strtok(NULL, " ")) != NULL) {
        char *eq = strchr(tok, '=');
        if (!eq) {
            puts("ERR token");
            return;
        }
        *eq = 0;
        if (strcmp(tok, "seq") == 0) {
            m.seq = (uint32_t)strtoll(eq + 1, NULL, 10);
            continue;
        }
        size_t j;
        for (j = 0; j < count && strcmp(f[j].name, tok) != 0; j++)
            ;
        if (j == count) {
            puts("ERR field");
            return;
        }
        if (f[j].kind == F_STR16) {
            if (hex_decode(eq + 1, msg_text(&m, &f[j]), 16) != 16) {
                puts("ERR text");
                return;
            }
        } else {
            msg_set(&m, &f[j], strtoll(eq + 1, NULL, 10));
        }
    }
    size_t n = cip_encode(&m, wire, sizeof wire);
    hex_encode(wire, n, hex);
    puts(hex);
}

int main(void)
{
    static char line[8192];
    while (fgets(line, sizeof line, stdin)) {
        line[strcspn(line, "\r\n")] = 0;
        if (line[0] == 'D' && line[1] == ' ')
            decode_line(line + 2);
        else if (line[0] == 'D' && line[1] == 0)
            decode_line("");
        else if (line[0] == 'E' && line[1] == ' ')
            encode_line(line + 2);
        else
            puts("ERR request");
    }
    return 0;
}
