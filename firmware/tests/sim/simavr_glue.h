/*
 * Shared simavr plumbing for the firmware simulations: load an image on a 16 MHz ATmega328P, wire a fake
 * nRF24L01 (tests/host/fake_nrf24.c) to its SPI pins, capture the UART, keep the fakes' clock on the simulated
 * cycles. All times are simulated.
 */
#ifndef IG_SIMAVR_GLUE_H
#define IG_SIMAVR_GLUE_H

#include <stddef.h>
#include <stdint.h>

#include "sim_avr.h"

#include "fake_nrf24.h"

#define GLUE_F_HZ 16000000.0

extern avr_t *glue_avr;

/* Load the ELF, set the clock, switch off simavr's UART echo. Exits on failure. */
avr_t *glue_load(const char *elf_path);
/* nRF24L01 on SPI (MOSI/MISO), CSN = PB2, CE = PB1. Also makes a SPI byte take 16 cycles (see the .c). */
void glue_attach_nrf(fake_nrf_t *radio);
/* Every byte the AVR sends on USART0 is appended to buf (exits when cap is reached). */
void glue_capture_uart(uint8_t *buf, size_t cap, size_t *len);
/* Simulated time, ns; advances the fakes' clock (fake_now_ns and their tickers) to it. */
uint64_t glue_now_ns(void);
void glue_sync_clock(void);
/* Run until the cycle count reaches `cycles`; returns 0, or 1 if the firmware stopped or crashed. */
int glue_run_until(uint64_t cycles);

#endif
