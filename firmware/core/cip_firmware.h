/*
 * The firmware's main loop around the device core: the only code that calls hal.h. A
 * port's main() initialises its hardware, calls cip_fw_init once and cip_fw_poll
 * forever (from the idle loop; it never blocks).
 */
#ifndef CIP_FIRMWARE_H
#define CIP_FIRMWARE_H

#include <stdint.h>

#include "cip_device.h"
#include "cip_encoder.h"
#include "cip_framer.h"
#include "cip_txbuf.h"

typedef struct {
    cip_device_t dev;
    cip_framer_t framer;
    cip_txbuf_t tx;
    cip_encoder_t cart;
    cip_encoder_t pendulum;
    uint32_t next_tick_us; /* t_k of the next tick */
    uint32_t late_after_us; /* a tick starting later than this after t_k is LATE_TICK */
    uint32_t ticks;
    uint32_t late_ticks;
    uint32_t frames_rx;
    uint32_t tx_frames_dropped;
} cip_fw_t;

/* Boot: outputs off, encoders referenced, a lone 0x00 queued (section 2), the first tick
 * due now. */
void cip_fw_init(cip_fw_t *fw, const cip_board_t *board, uint32_t late_after_us);

/* Read the link, run the tick when it is due, write what the link takes. */
void cip_fw_poll(cip_fw_t *fw);

/* Microseconds until the next tick is due (<= 0: due now). */
int32_t cip_fw_until_tick(const cip_fw_t *fw);

/* Bytes waiting for the transmitter. */
size_t cip_fw_tx_pending(const cip_fw_t *fw);

#endif
