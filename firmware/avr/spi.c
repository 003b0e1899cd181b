#include "spi.h"

#include <avr/io.h>

void spi_init(void)
{
    PORTB |= (1 << PB2); /* CSN high before it becomes an output */
    DDRB |= (1 << PB2) | (1 << PB3) | (1 << PB5);
    DDRB &= (uint8_t)~(1 << PB4);
    SPCR = (1 << SPE) | (1 << MSTR);
    SPSR = (1 << SPI2X);
}

uint8_t spi_xfer(uint8_t out)
{
    SPDR = out;
    while (!(SPSR & (1 << SPIF))) {
    }
    return SPDR;
}
