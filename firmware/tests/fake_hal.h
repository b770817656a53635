/* hal.h implemented on variables that a test sets and reads. */
#ifndef CIP_FAKE_HAL_H
#define CIP_FAKE_HAL_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint32_t time_us;
    uint32_t enc_raw[2];
    unsigned enc_bits[2];
    int32_t steps;     /* last hal_step_output */
    int32_t rate;
    long long steps_sum; /* all steps output */
    int enabled;
    int enabled_while_stepping_ok; /* 0 once a pulse was requested with the driver off */
    int neg, pos, fault;
    uint8_t rx[4096];
    size_t rx_len, rx_pos;
    uint8_t tx[1 << 16];
    size_t tx_len;
    size_t tx_accept; /* bytes the UART takes per write call */
    long watchdog;
} fake_hal_t;

extern fake_hal_t fake_hal;

void fake_hal_reset(void);
void fake_hal_rx(const uint8_t *data, size_t n);

#endif
