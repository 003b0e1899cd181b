/* Host hal.h: see fake_hal.h. */
#include "fake_hal.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fake_nrf24.h"

uint64_t fake_now_ns;
uint8_t fake_bus_timing = 1;
uint32_t fake_micros_base;
fake_i2c_bus_t *fake_i2c_current;
struct fake_nrf *fake_nrf_current;
uint8_t fake_spi_idle = 0xFF;
fake_serial_t *fake_serial_current;
uint16_t fake_battery_mv = 3700;

static fake_ticker_t *tickers;

void fake_add_ticker(fake_ticker_t *t)
{
    t->next = tickers;
    tickers = t;
}

void fake_reset_world(void)
{
    tickers = NULL;
    fake_now_ns = 0;
    fake_micros_base = 0;
    fake_i2c_current = NULL;
    fake_nrf_current = NULL;
    fake_serial_current = NULL;
    fake_spi_idle = 0xFF;
}

void fake_advance_ns(uint64_t ns)
{
    fake_ticker_t *t;
    fake_now_ns += ns;
    for (t = tickers; t; t = t->next) {
        t->tick(t->ctx, fake_now_ns);
    }
}

uint32_t hal_micros(void)
{
    return fake_micros_base + (uint32_t)(fake_now_ns / 1000u);
}

void hal_delay_us(uint16_t us)
{
    if (fake_bus_timing) {
        fake_advance_ns((uint64_t)us * 1000u);
    }
}

void hal_delay_ms(uint16_t ms)
{
    uint16_t i;
    for (i = 0; i < ms && fake_bus_timing; i++) {
        fake_advance_ns(1000000u);
    }
}

void fake_i2c_attach(fake_i2c_bus_t *bus, fake_i2c_dev_t *dev)
{
    dev->next = bus->devs;
    bus->devs = dev;
}

/* 400 kHz, 9 clocks per byte (8 data + ACK): 22.5 us; start/repeated start/stop about 2.5 us each. */
#define I2C_BYTE_NS 22500u
#define I2C_COND_NS 2500u

uint8_t hal_i2c_xfer(uint8_t addr, const uint8_t *w, uint8_t wlen, uint8_t *r, uint8_t rlen)
{
    fake_i2c_dev_t *d;
    fake_i2c_bus_t *bus = fake_i2c_current;
    if (!bus) {
        return 1;
    }
    bus->transfers++;
    for (d = bus->devs; d; d = d->next) {
        if (d->addr == addr) {
            break;
        }
    }
    fake_advance_ns(I2C_COND_NS + I2C_BYTE_NS); /* start + address */
    if (!d || d->nack) {
        if (d && d->nack) {
            d->nack--;
        }
        bus->nacks++;
        fake_advance_ns(I2C_COND_NS);
        return 1;
    }
    if (wlen) {
        fake_advance_ns((uint64_t)wlen * I2C_BYTE_NS);
        d->write(d->ctx, w, wlen);
        bus->bytes += wlen;
    }
    if (rlen) {
        if (wlen) {
            fake_advance_ns(I2C_COND_NS + I2C_BYTE_NS); /* repeated start + address */
        }
        /* The device latches the first byte as it starts shifting out; the rest follow. */
        d->read(d->ctx, r, rlen);
        fake_advance_ns((uint64_t)rlen * I2C_BYTE_NS);
        bus->bytes += rlen;
    }
    fake_advance_ns(I2C_COND_NS);
    return 0;
}

uint8_t hal_spi_xfer(uint8_t out)
{
    uint8_t in = fake_spi_idle;
    if (fake_bus_timing) {
        fake_advance_ns(1500u); /* 8 bits at 8 MHz plus the AVR's load/poll overhead */
    }
    if (fake_nrf_current) {
        in = fake_nrf_spi(fake_nrf_current, out);
    }
    return in;
}

void hal_nrf_csn(uint8_t high)
{
    if (fake_bus_timing) {
        fake_advance_ns(125u);
    }
    if (fake_nrf_current) {
        fake_nrf_set_csn(fake_nrf_current, high);
    }
}

void hal_nrf_ce(uint8_t high)
{
    if (fake_bus_timing) {
        fake_advance_ns(125u);
    }
    if (fake_nrf_current) {
        fake_nrf_set_ce(fake_nrf_current, high);
    }
}

uint8_t hal_irq_save(void)
{
    return 0; /* the host tests call both halves from one thread */
}

void hal_irq_restore(uint8_t state)
{
    (void)state;
}

uint16_t hal_battery_mv(void)
{
    fake_advance_ns(420000u); /* four ADC conversions */
    return fake_battery_mv;
}

static void serial_tick(void *ctx, uint64_t now_ns)
{
    fake_serial_t *s = (fake_serial_t *)ctx;
    s->pending -= (double)(now_ns - s->last_ns) * s->bytes_per_ns;
    if (s->pending < 0) {
        s->pending = 0;
    }
    s->last_ns = now_ns;
}

void fake_serial_init(fake_serial_t *s, uint8_t *buf, uint32_t cap, uint32_t ring_size, uint32_t baud)
{
    memset(s, 0, sizeof *s);
    s->buf = buf;
    s->cap = cap;
    s->ring_size = ring_size;
    s->bytes_per_ns = (double)baud / 10.0 / 1e9;
    s->last_ns = fake_now_ns;
    s->ticker.tick = serial_tick;
    s->ticker.ctx = s;
    fake_add_ticker(&s->ticker);
}

uint8_t hal_serial_write(const uint8_t *buf, uint8_t len)
{
    fake_serial_t *s = fake_serial_current;
    fake_advance_ns((uint64_t)len * 400u); /* copying into the ring */
    if (!s) {
        return 0;
    }
    /* The ring keeps one slot free (head == tail means empty), as avr/uart.c does. */
    if (s->pending + len > (double)(s->ring_size - 1u)) {
        s->rejected++;
        return 0;
    }
    if (s->len + len > s->cap) {
        fprintf(stderr, "fake serial capture buffer full\n");
        exit(1);
    }
    memcpy(s->buf + s->len, buf, len);
    s->len += len;
    s->pending += len;
    return 1;
}
