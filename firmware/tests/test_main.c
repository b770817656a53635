/* Runs every C test; prints one line per failed test and "N passed, N failed". */
#include <stdio.h>
#include <string.h>

#include "check.h"

int check_failed;
long check_total;
const char *vectors_path = "../test/data/device_protocol_vectors.txt";

int main(int argc, char **argv)
{
    const test_case_t *tables[] = {codec_tests, fuzz_tests, device_tests, stepgen_tests,
                                   firmware_tests};
    const char *only = NULL;
    int passed = 0, failed = 0;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--vectors") == 0 && i + 1 < argc)
            vectors_path = argv[++i];
        else if (strcmp(argv[i], "--only") == 0 && i + 1 < argc)
            only = argv[++i];
        else {
            fprintf(stderr, "usage: %s [--vectors PATH] [--only SUBSTRING]\n", argv[0]);
            return 2;
        }
    }
    for (size_t t = 0; t < sizeof tables / sizeof tables[0]; t++) {
        for (const test_case_t *c = tables[t]; c->name; c++) {
            if (only && !strstr(c->name, only))
                continue;
            check_failed = 0;
            c->fn();
            if (check_failed) {
                failed++;
                printf("FAILED %s (%d checks)\n", c->name, check_failed);
            } else {
                passed++;
                printf("ok %s\n", c->name);
            }
        }
    }
    printf("%ld checks\n", check_total);
    printf("%d passed, %d failed\n", passed, failed);
    return failed ? 1 : 0;
}
