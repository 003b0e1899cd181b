/*
 * Receiver firmware (ATmega328P, 16 MHz, e.g. Arduino Nano on the gateway's USB): nRF24L01 PRX on SPI, RADIO and
 * RECEIVER_STATUS frames out of the UART at RECEIVER_BAUD (default 1,000,000, U2X). See firmware/README.md.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "clock.h"
#include "config.h"
#include "hal.h"
#include "rx.h"
#include "spi.h"
#include "uart.h"

static rx_t rx;

/* Timer2 compare match every 50 us: the radio half (nothing but one STATUS read when no packet waits). */
ISR(TIMER2_COMPA_vect)
{
    rx_radio_poll(&rx);
}

static void radio_timer(uint8_t on)
{
    TCCR2A = (1 << WGM21);             /* CTC */
    TCCR2B = (1 << CS21);              /* clk/8: 0.5 us */
    OCR2A = 99;                        /* 100 ticks = 50 us */
    TIMSK2 = on ? (1 << OCIE2A) : 0;
}

int main(void)
{
    nrf_config_t cfg;
    clock_init();
    spi_init();
    uart_init(RECEIVER_BAUD);
    sei();
    wdt_enable(WDTO_500MS);
    hal_delay_ms(100); /* nRF24L01 power-on reset */

    cfg.channel = NRF_CHANNEL;
    cfg.addr[0] = (uint8_t)NRF_ADDR_NODE0_LSB;
    cfg.addr[1] = (uint8_t)(NRF_ADDR_BASE);
    cfg.addr[2] = (uint8_t)(NRF_ADDR_BASE >> 8);
    cfg.addr[3] = (uint8_t)(NRF_ADDR_BASE >> 16);
    cfg.addr[4] = (uint8_t)(NRF_ADDR_BASE >> 24);
    cfg.rx_pipes = NRF_NODES;
    cfg.ard = 0;
    cfg.arc = 0;
    rx_init(&rx, &cfg);
    radio_timer(1);

    for (;;) {
        wdt_reset();
        if (rx_poll(&rx)) {
            radio_timer(0); /* the SPI is the radio half's while it runs */
            rx_reinit(&rx);
            radio_timer(1);
        }
    }
}
