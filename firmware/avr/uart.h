/* USART0 transmitter with an interrupt-driven ring buffer (8N1, U2X). */
#ifndef IG_UART_H
#define IG_UART_H
#include <stdint.h>
void uart_init(uint32_t baud);
/* Queue all len bytes or none: 1 if queued, 0 if the ring has no room. */
uint8_t uart_write(const uint8_t *buf, uint8_t len);
void uart_puts(const char *s);  /* best effort (debug) */
uint16_t uart_free(void);
#endif
