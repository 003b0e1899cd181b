/*
 * Host implementation of hal.h for the driver tests: one simulated clock (nanoseconds) that every bus operation
 * advances by its real duration (I2C 400 kHz, SPI 8 MHz), I2C buses with register-level fake devices, the SPI
 * bus wired to one fake nRF24L01 at a time, a serial sink, a battery value. Several simulated MCUs share the
 * clock: the test selects whose buses are "current" before running that MCU's loop.
 */
#ifndef IG_FAKE_HAL_H
#define IG_FAKE_HAL_H

#include <stdint.h>

#include "hal.h"

extern uint64_t fake_now_ns;     /* simulated time */
extern uint8_t fake_bus_timing;  /* 1: bus operations advance the clock (0: someone else owns the clock) */
extern uint32_t fake_micros_base; /* hal_micros() = base + now / 1000 (set near 2^32 to test the wrap) */

/* Something that evolves with time (sensor ODR, radio air time): called on every clock advance. */
typedef struct fake_ticker {
    void (*tick)(void *ctx, uint64_t now_ns);
    void *ctx;
    struct fake_ticker *next;
} fake_ticker_t;
void fake_add_ticker(fake_ticker_t *t);
void fake_advance_ns(uint64_t ns);
void fake_reset_world(void);

/* An I2C device: write() gets every data byte written after the address, read() fills the bytes read. */
typedef struct fake_i2c_dev {
    uint8_t addr;
    void (*write)(void *ctx, const uint8_t *w, uint8_t n);
    void (*read)(void *ctx, uint8_t *r, uint8_t n);
    void *ctx;
    uint8_t nack; /* test hook: NACK the next transfers while non-zero (decremented) */
    struct fake_i2c_dev *next;
} fake_i2c_dev_t;
typedef struct {
    fake_i2c_dev_t *devs;
    uint32_t transfers, bytes, nacks;
} fake_i2c_bus_t;
void fake_i2c_attach(fake_i2c_bus_t *bus, fake_i2c_dev_t *dev);
extern fake_i2c_bus_t *fake_i2c_current;

/* SPI: the selected nRF24L01 fake (NULL = nothing on the bus: MISO reads fake_spi_idle). */
struct fake_nrf;
extern struct fake_nrf *fake_nrf_current;
extern uint8_t fake_spi_idle;

/* Serial port model: a ring of ring_size bytes in the MCU drained by the UART at baud (8N1, 10 bits a byte);
 * everything accepted is appended to buf (what the host would receive). */
typedef struct {
    uint8_t *buf;
    uint32_t len, cap;
    uint32_t ring_size;
    double pending; /* bytes still in the ring */
    double bytes_per_ns;
    uint64_t last_ns;
    uint32_t rejected;
    fake_ticker_t ticker;
} fake_serial_t;
void fake_serial_init(fake_serial_t *s, uint8_t *buf, uint32_t cap, uint32_t ring_size, uint32_t baud);
extern fake_serial_t *fake_serial_current;

extern uint16_t fake_battery_mv;

#endif
