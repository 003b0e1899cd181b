/* TWI (I2C) master, polled, with timeouts. */
#ifndef IG_TWI_H
#define IG_TWI_H
#include <stdint.h>
void twi_init(uint32_t scl_hz);
/* Write w (wlen bytes), then repeated start and read rlen bytes (either may be 0). 0 = ok, else error. */
uint8_t twi_xfer(uint8_t addr, const uint8_t *w, uint8_t wlen, uint8_t *r, uint8_t rlen);
#endif
