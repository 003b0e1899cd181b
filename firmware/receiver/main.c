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

/* Timer2 compare match every 50 us: the radio half. Nearly every tick finds the radio's RX FIFO empty, so that
 * case is done here with the SPI registers (CSN low, a NOP returns STATUS, CSN high: about 100 cycles with the
 * ISR's entry and exit); through rx_radio_poll -> nrf_status -> nrf_command -> hal calls it took about 270, which
 * at 20,000 ticks a second was a third of the CPU (simavr profile), the largest fixed cost of the receiver. */
ISR(TIMER2_COMPA_vect)
{
    uint8_t st;
    if (rx.radio_ok && !rx.check_config) {
        PORTB &= (uint8_t)~(1 << PB2);
        SPDR = NRF_NOP;
        while (!(SPSR & (1 << SPIF))) {
        }
        st = SPDR;
        PORTB |= (1 << PB2);
        if ((st & NRF_RX_P_NO_MASK) == NRF_RX_P_NO_EMPTY) {
            return;
        }
    }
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
