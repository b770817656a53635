#include "cip_firmware.h"

#include "../hal.h"

#define RX_CHUNK 64u

void cip_fw_init(cip_fw_t *fw, const cip_board_t *board, uint32_t late_after_us)
{
    static const uint8_t delimiter = 0;
    hal_driver_enable(0);
    hal_step_output(0, 0);
    cip_device_init(&fw->dev, board);
    cip_framer_init(&fw->framer);
    cip_txbuf_init(&fw->tx);
    cip_encoder_init(&fw->cart, hal_encoder_bits(HAL_ENCODER_CART),
                     hal_encoder_read(HAL_ENCODER_CART));
    cip_encoder_init(&fw->pendulum, hal_encoder_bits(HAL_ENCODER_PENDULUM),
                     hal_encoder_read(HAL_ENCODER_PENDULUM));
    cip_txbuf_put(&fw->tx, &delimiter, 1);
    fw->late_after_us = late_after_us;
    fw->ticks = 0;
    fw->late_ticks = 0;
    fw->frames_rx = 0;
    fw->tx_frames_dropped = 0;
    fw->next_tick_us = hal_time_us();
}

static void receive(cip_fw_t *fw)
{
    uint8_t buf[RX_CHUNK];
    size_t n;
    do {
        n = hal_uart_read(buf, sizeof buf);
        uint32_t rx_us = hal_time_us(); /* a frame is stamped when its delimiter is seen */
        for (size_t i = 0; i < n; i++) {
            cip_framer_event_t ev = cip_framer_push(&fw->framer, buf[i]);
            if (ev == CIP_FRAMER_FRAME) {
                fw->frames_rx++;
                cip_device_receive(&fw->dev, fw->framer.buf, fw->framer.done, rx_us);
            } else if (ev == CIP_FRAMER_TOO_LONG) {
                cip_device_rx_error(&fw->dev);
            }
        }
    } while (n == sizeof buf);
}

static void tick(cip_fw_t *fw, uint32_t now)
{
    cip_inputs_t in;
    cip_outputs_t out;
    in.t_us = fw->next_tick_us;
    in.cart_counts = cip_encoder_update(&fw->cart, hal_encoder_read(HAL_ENCODER_CART));
    in.pendulum_counts =
        cip_encoder_update(&fw->pendulum, hal_encoder_read(HAL_ENCODER_PENDULUM));
    in.end_stop_neg = (uint8_t)(hal_end_stop_neg() != 0);
    in.end_stop_pos = (uint8_t)(hal_end_stop_pos() != 0);
    in.driver_fault = (uint8_t)(hal_driver_fault() != 0);
    in.late = (uint8_t)((uint32_t)cip_diff_u32(now, in.t_us) > fw->late_after_us);
    fw->late_ticks += in.late;
    cip_device_tick(&fw->dev, &in, &fw->tx, &out);
    if (out.outputs_enabled) {
        hal_driver_enable(1);
        hal_step_output(out.steps, out.rate_millisteps_s);
    } else {
        hal_step_output(0, 0);
        hal_driver_enable(0);
    }
    fw->ticks++;
    fw->next_tick_us += CIP_TICK_US;
}

static void transmit(cip_fw_t *fw)
{
    const uint8_t *data;
    size_t n;
    while ((n = cip_txbuf_peek(&fw->tx, &data)) != 0) {
        size_t sent = hal_uart_write(data, n);
        cip_txbuf_consume(&fw->tx, sent);
        if (sent < n)
            break;
    }
}

void cip_fw_poll(cip_fw_t *fw)
{
    receive(fw);
    uint32_t now = hal_time_us();
    if (cip_diff_u32(now, fw->next_tick_us) >= 0) /* late ticks run back to back */
        tick(fw, now);
    fw->tx_frames_dropped = fw->tx.frames_dropped;
    transmit(fw);
    hal_watchdog_kick();
}

int32_t cip_fw_until_tick(const cip_fw_t *fw)
{
    return cip_diff_u32(fw->next_tick_us, hal_time_us());
}

size_t cip_fw_tx_pending(const cip_fw_t *fw)
{
    return fw->tx.used;
}
