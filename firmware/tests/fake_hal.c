#include "fake_hal.h"

#include <string.h>

#include "../hal.h"

fake_hal_t fake_hal;

void fake_hal_reset(void)
{
    memset(&fake_hal, 0, sizeof fake_hal);
    fake_hal.enc_bits[0] = 32;
    fake_hal.enc_bits[1] = 16;
    fake_hal.tx_accept = (size_t)-1;
    fake_hal.enabled_while_stepping_ok = 1;
}

void fake_hal_rx(const uint8_t *data, size_t n)
{
    if (fake_hal.rx_pos == fake_hal.rx_len)
        fake_hal.rx_pos = fake_hal.rx_len = 0;
    memcpy(fake_hal.rx + fake_hal.rx_len, data, n);
    fake_hal.rx_len += n;
}

uint32_t hal_time_us(void) { return fake_hal.time_us; }
uint32_t hal_encoder_read(hal_encoder_t which) { return fake_hal.enc_raw[which]; }
unsigned hal_encoder_bits(hal_encoder_t which) { return fake_hal.enc_bits[which]; }

void hal_step_output(int32_t steps, int32_t rate_millisteps_s)
{
    if (steps != 0 && !fake_hal.enabled)
        fake_hal.enabled_while_stepping_ok = 0;
    fake_hal.steps = steps;
    fake_hal.rate = rate_millisteps_s;
    fake_hal.steps_sum += steps;
}

void hal_driver_enable(int on) { fake_hal.enabled = on; }
int hal_end_stop_neg(void) { return fake_hal.neg; }
int hal_end_stop_pos(void) { return fake_hal.pos; }
int hal_driver_fault(void) { return fake_hal.fault; }

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    size_t n = fake_hal.rx_len - fake_hal.rx_pos;
    if (n > cap)
        n = cap;
    memcpy(buf, fake_hal.rx + fake_hal.rx_pos, n);
    fake_hal.rx_pos += n;
    return n;
}

size_t hal_uart_write(const uint8_t *buf, size_t n)
{
    size_t room = sizeof fake_hal.tx - fake_hal.tx_len;
    if (n > fake_hal.tx_accept)
        n = fake_hal.tx_accept;
    if (n > room)
        n = room;
    memcpy(fake_hal.tx + fake_hal.tx_len, buf, n);
    fake_hal.tx_len += n;
    return n;
}

void hal_watchdog_kick(void) { fake_hal.watchdog++; }
