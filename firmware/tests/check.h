/* A minimal test harness: CHECK macros that count and report, a table of tests. */
#ifndef CIP_CHECK_H
#define CIP_CHECK_H

#include <stdio.h>

extern int check_failed; /* checks failed in the current test */
extern long check_total;

#define CHECK(cond)                                                                     \
    do {                                                                                \
        check_total++;                                                                  \
        if (!(cond)) {                                                                  \
            check_failed++;                                                             \
            fprintf(stderr, "%s:%d: CHECK(%s) failed\n", __FILE__, __LINE__, #cond);    \
        }                                                                               \
    } while (0)

#define CHECK_EQ(a, b)                                                                  \
    do {                                                                                \
        long long check_a_ = (long long)(a), check_b_ = (long long)(b);                 \
        check_total++;                                                                  \
        if (check_a_ != check_b_) {                                                     \
            check_failed++;                                                             \
            fprintf(stderr, "%s:%d: CHECK_EQ(%s, %s) failed: %lld != %lld\n", __FILE__, \
                    __LINE__, #a, #b, check_a_, check_b_);                              \
        }                                                                               \
    } while (0)

typedef void (*test_fn)(void);
typedef struct {
    const char *name;
    test_fn fn;
} test_case_t;

/* Path of test/data/device_protocol_vectors.txt (set from the command line). */
extern const char *vectors_path;

/* Each test file exports its table, ended by {0, 0}. */
extern const test_case_t codec_tests[];
extern const test_case_t fuzz_tests[];
extern const test_case_t device_tests[];
extern const test_case_t stepgen_tests[];
extern const test_case_t firmware_tests[];

#endif
