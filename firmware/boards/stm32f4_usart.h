/*
 * An STM32F4 USART with interrupt-driven ring buffers (RM0390 25.4): the receive
 * interrupt (RXNE) moves the bytes that are there into the receive ring; the
 * transmitter is fed from the transmit ring by the TXE interrupt. Writes that find the
 * transmitter idle go straight to the data register while TXE stays set, so the same
 * driver also runs on QEMU's model, whose transmitter is synchronous (TXE always set,
 * no TXE interrupt); built with USART_TX_SYNC (the QEMU image) it writes the data
 * register without reading SR.
 */
#ifndef CIP_STM32F4_USART_H
#define CIP_STM32F4_USART_H

#include <stddef.h>
#include <stdint.h>

#include "stm32f4_regs.h"

#define USART_RX_RING 512u /* powers of two */
#define USART_TX_RING 512u

typedef struct {
    usart_t *regs;
    volatile uint32_t rx_head; /* written by the interrupt */
    volatile uint32_t rx_tail;
    volatile uint32_t tx_head;
    volatile uint32_t tx_tail; /* written by the interrupt */
    volatile uint32_t rx_lost; /* overruns (ORE) and bytes beyond a full ring */
    uint8_t rx[USART_RX_RING];
    uint8_t tx[USART_TX_RING];
} usart_port_t;

/* 8N1, receiver and transmitter on, RXNE interrupt on; brr as RM0390 25.4.4 (OVER8 = 0:
 * the clock over the baud rate, 4 bits of fraction). The caller enables the IRQ. */
void usart_init(usart_port_t *p, usart_t *regs, uint32_t brr);

size_t usart_read(usart_port_t *p, uint8_t *buf, size_t cap);
size_t usart_write(usart_port_t *p, const uint8_t *buf, size_t n);
int usart_rx_pending(const usart_port_t *p);

/* The port's USARTx_IRQHandler calls this. */
void usart_isr(usart_port_t *p);

#endif
