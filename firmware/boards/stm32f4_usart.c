#include "stm32f4_usart.h"

void usart_init(usart_port_t *p, usart_t *regs, uint32_t brr)
{
    p->regs = regs;
    p->rx_head = p->rx_tail = p->tx_head = p->tx_tail = 0;
    p->rx_lost = 0;
    regs->CR1 = 0;
    regs->BRR = brr;
    regs->CR2 = 0; /* 1 stop bit */
    regs->CR3 = 0; /* no flow control */
    regs->CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
}

size_t usart_read(usart_port_t *p, uint8_t *buf, size_t cap)
{
    size_t n = 0;
    uint32_t tail = p->rx_tail;
    uint32_t head = p->rx_head;
    while (n < cap && tail != head)
        buf[n++] = p->rx[tail++ & (USART_RX_RING - 1u)];
    p->rx_tail = tail;
    return n;
}

int usart_rx_pending(const usart_port_t *p)
{
    return p->rx_head != p->rx_tail;
}

size_t usart_write(usart_port_t *p, const uint8_t *buf, size_t n)
{
#ifdef USART_TX_SYNC
    /* QEMU's model sends each byte as DR is written and keeps TXE set; every SR read
     * there also wakes QEMU's I/O thread (qemu_chr_fe_accept_input), which then
     * contends with the CPU thread for QEMU's global lock, byte by byte. */
    for (size_t i = 0; i < n; i++)
        p->regs->DR = buf[i];
    return n;
#else
    size_t i = 0;
    /* With the ring empty and TXEIE off the interrupt does not touch the transmitter, so
     * the data register is written without masking interrupts (on QEMU's model these
     * writes are host I/O: masking would hold off reception meanwhile). */
    if (p->tx_head == p->tx_tail && !(p->regs->CR1 & USART_CR1_TXEIE)) {
        while (i < n && (p->regs->SR & USART_SR_TXE))
            p->regs->DR = buf[i++];
    }
    if (i == n)
        return n;
    uint32_t key = irq_save(); /* the interrupt also reads the ring and writes CR1 */
    while (i < n && p->tx_head - p->tx_tail < USART_TX_RING)
        p->tx[p->tx_head++ & (USART_TX_RING - 1u)] = buf[i++];
    p->regs->CR1 |= USART_CR1_TXEIE;
    irq_restore(key);
    return i;
#endif
}

void usart_isr(usart_port_t *p)
{
    uint32_t sr = p->regs->SR;
    /* Every byte that is there: a byte may follow at once as DR is read (QEMU's mux
     * chardev hands over the next one inside the read, with no new edge of the
     * interrupt line). */
    while (sr & (USART_SR_RXNE | USART_SR_ORE)) {
        /* Reading SR then DR clears RXNE and ORE (RM0390 25.6.1). */
        uint8_t byte = (uint8_t)p->regs->DR;
        if (sr & USART_SR_ORE)
            p->rx_lost++;
        if (p->rx_head - p->rx_tail < USART_RX_RING)
            p->rx[p->rx_head++ & (USART_RX_RING - 1u)] = byte;
        else
            p->rx_lost++;
        sr = p->regs->SR;
    }
    if ((p->regs->CR1 & USART_CR1_TXEIE) && (sr & USART_SR_TXE)) {
        if (p->tx_tail != p->tx_head)
            p->regs->DR = p->tx[p->tx_tail++ & (USART_TX_RING - 1u)];
        else
            p->regs->CR1 &= ~USART_CR1_TXEIE;
    }
}
