/* hal.h on the ATmega328P: our register-level drivers. nRF24L01 CE on PB1 (D9), CSN on PB2 (D10). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/delay.h>

#include "adc.h"
#include "clock.h"
#include "config.h"
#include "hal.h"
#include "spi.h"
#include "twi.h"
#include "uart.h"

uint32_t hal_micros(void)
{
    return clock_micros();
}

void hal_delay_us(uint16_t us)
{
    while (us--) {
        _delay_us(1);
    }
    wdt_reset();
}

void hal_delay_ms(uint16_t ms)
{
    while (ms--) {
        _delay_ms(1);
        wdt_reset();
    }
}

uint8_t hal_irq_save(void)
{
    uint8_t sreg = SREG;
    cli();
    return sreg;
}

void hal_irq_restore(uint8_t state)
{
    SREG = state;
}

uint8_t hal_i2c_xfer(uint8_t addr, const uint8_t *w, uint8_t wlen, uint8_t *r, uint8_t rlen)
{
    return twi_xfer(addr, w, wlen, r, rlen);
}

uint8_t hal_spi_xfer(uint8_t out)
{
    return spi_xfer(out);
}

void hal_nrf_csn(uint8_t high)
{
    if (high) {
        PORTB |= (1 << PB2);
    } else {
        PORTB &= (uint8_t)~(1 << PB2);
    }
}

void hal_nrf_ce(uint8_t high)
{
    DDRB |= (1 << PB1);
    if (high) {
        PORTB |= (1 << PB1);
    } else {
        PORTB &= (uint8_t)~(1 << PB1);
    }
}

/* Vbat = counts / 1024 * Vref * (R_TOP + R_BOTTOM) / R_BOTTOM, averaged over four conversions. */
#define BATT_SCALE ((ADC_VREF_MV * (BATT_R_TOP_OHM + BATT_R_BOTTOM_OHM) + BATT_R_BOTTOM_OHM / 2u) / BATT_R_BOTTOM_OHM)

uint16_t hal_battery_mv(void)
{
    uint16_t sum = 0;
    uint8_t i;
    for (i = 0; i < 4; i++) {
        sum = (uint16_t)(sum + adc_read(BATT_ADC_CHANNEL));
    }
    return (uint16_t)(((uint32_t)sum * BATT_SCALE + 2048u) / 4096u);
}

uint8_t hal_serial_write(const uint8_t *buf, uint8_t len)
{
    return uart_write(buf, len);
}
