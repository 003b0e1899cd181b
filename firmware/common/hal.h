/*
 * Thin hardware-abstraction layer between the device drivers / application logic (portable C) and the
 * hardware. On the ATmega328P it is implemented by avr/hal_avr.c over our register-level drivers; on the host,
 * the tests implement it with register-level fakes of the LSM6DS33, L3GD20H and nRF24L01 and a simulated clock.
 */
#ifndef IG_HAL_H
#define IG_HAL_H

#include <stdint.h>

/* Microseconds since boot, wrapping at 2^32 (71.6 min). */
uint32_t hal_micros(void);
/* Busy wait (also kicks the watchdog on the AVR). */
void hal_delay_us(uint16_t us);
void hal_delay_ms(uint16_t ms);

/* I2C: write wlen bytes to 7-bit address addr, then (if rlen > 0) a repeated start and read rlen bytes.
 * Returns 0 on success, non-zero on NACK, bus error or timeout. */
uint8_t hal_i2c_xfer(uint8_t addr, const uint8_t *w, uint8_t wlen, uint8_t *r, uint8_t rlen);

/* SPI (mode 0, MSB first) and the nRF24L01 control pins. */
uint8_t hal_spi_xfer(uint8_t out);
void hal_nrf_csn(uint8_t high);
void hal_nrf_ce(uint8_t high);

/* Interrupts off / back to how they were (the receiver's radio half runs from an interrupt). */
uint8_t hal_irq_save(void);
void hal_irq_restore(uint8_t state);

/* Battery voltage in mV (wheel node: ADC through the divider of config.h). */
uint16_t hal_battery_mv(void);

/* Serial out (receiver): queue all len bytes or none. Returns 1 if queued, 0 if there is no room. */
uint8_t hal_serial_write(const uint8_t *buf, uint8_t len);

#endif
