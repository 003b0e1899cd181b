/* SPI master, mode 0, F_CPU / 2 = 8 MHz (nRF24L01 maximum 10 MHz). SCK PB5 (D13), MISO PB4 (D12), MOSI PB3 (D11),
 * SS PB2 (D10, used as the nRF24L01 CSN; as an output it keeps the SPI in master mode). */
#ifndef IG_SPI_H
#define IG_SPI_H
#include <stdint.h>
void spi_init(void);
uint8_t spi_xfer(uint8_t out);
#endif
