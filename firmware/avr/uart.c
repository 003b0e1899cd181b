#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "config.h"

#if (UART_TX_RING & (UART_TX_RING - 1)) != 0
#error "UART_TX_RING must be a power of two"
#endif
#define RING_MASK (UART_TX_RING - 1u)

static uint8_t ring[UART_TX_RING];
static volatile uint16_t head; /* written by uart_write */
static volatile uint16_t tail; /* written by the ISR */

ISR(USART_UDRE_vect)
{
    uint16_t t = tail;
    if (t != head) {
        UDR0 = ring[t];
        tail = (uint16_t)((t + 1u) & RING_MASK);
    } else {
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
    }
}

void uart_init(uint32_t baud)
{
    /* U2X: baud = F_CPU / (8 (UBRR + 1)); 1,000,000 -> UBRR 1 (exact), 115,200 -> 16 (+2.1 %).
     * U2X is set before UBRR so that a simulator computing the rate on the UBRR write sees it. */
    uint16_t ubrr = (uint16_t)((F_CPU + 4u * baud) / (8u * baud) - 1u);
    UCSR0A = (1 << U2X0);
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    UCSR0B = (1 << TXEN0);
}

uint16_t uart_free(void)
{
    uint16_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        t = tail;
    }
    return (uint16_t)((t - head - 1u) & RING_MASK);
}

uint8_t uart_write(const uint8_t *buf, uint8_t len)
{
    uint16_t h = head;
    uint8_t i;
    if (uart_free() < len) {
        return 0;
    }
    for (i = 0; i < len; i++) {
        ring[h] = buf[i];
        h = (uint16_t)((h + 1u) & RING_MASK);
    }
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        head = h;
        UCSR0B |= (1 << UDRIE0);
    }
    return 1;
}

void uart_puts(const char *s)
{
    uint8_t n = 0;
    while (s[n] && n < 255u) {
        n++;
    }
    (void)uart_write((const uint8_t *)s, n);
}
