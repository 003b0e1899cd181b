/*
 * Register-level fake of the nRF24L01+ (optionally the original nRF24L01, whose FEATURE/DYNPD need ACTIVATE):
 * SPI command decoding (R/W_REGISTER, R_RX_PAYLOAD, W_TX_PAYLOAD, FLUSH_*, R_RX_PL_WID, ACTIVATE, NOP), STATUS and
 * FIFO_STATUS flags, 3-deep TX and RX FIFOs, PTX auto-retransmit timing, and an "air" that carries a PTX's
 * packets to a PRX fake when their configurations match (channel, rate, CRC, address, auto-ack, dynamic payload).
 */
#ifndef IG_FAKE_NRF24_H
#define IG_FAKE_NRF24_H

#include <stdint.h>

#include "fake_hal.h"

typedef struct fake_nrf {
    uint8_t regs[0x20];
    uint8_t addr_p0[5], addr_p1[5], tx_addr[5];
    uint8_t original_chip; /* nRF24L01 (non-plus): FEATURE/DYNPD locked until ACTIVATE 0x73 */
    uint8_t activated;
    uint8_t ce, csn;
    /* current SPI command */
    uint8_t cmd;
    uint8_t nbytes; /* bytes after the command byte */
    uint8_t buf[32];
    /* FIFOs */
    uint8_t tx[3][32], txlen[3], tx_count;
    uint8_t rx[3][32], rxlen[3], rxpipe[3], rx_count;
    /* PTX air model */
    uint8_t tx_busy;            /* 0 idle, else the phase of the attempt in progress */
    uint64_t tx_done_ns;        /* end of that phase */
    uint8_t tx_result_attempts; /* retries so far */
    uint64_t kick_ns, last_tick_ns; /* last SPI command / CE change, last clock tick */
    struct fake_nrf *peer;      /* PRX that hears us */
    double first_try_loss;      /* probability that an attempt is lost (collision), each retry independent */
    uint8_t outage;             /* while set, every attempt is lost */
    uint32_t rng;
    fake_ticker_t ticker;
    /* counters / log */
    uint32_t attempts, acked, failed, spi_errors, rx_lost_full;
    uint32_t delivered;         /* PRX: packets accepted into the RX FIFO */
    /* PRX: called for every packet accepted into the RX FIFO (the simavr harness logs arrival times) */
    void (*on_receive)(struct fake_nrf *rx, const uint8_t *p, uint8_t len, void *ctx);
    void *on_receive_ctx;
} fake_nrf_t;

void fake_nrf_init(fake_nrf_t *f, uint32_t seed);
uint8_t fake_nrf_spi(fake_nrf_t *f, uint8_t mosi);
void fake_nrf_set_csn(fake_nrf_t *f, uint8_t high);
void fake_nrf_set_ce(fake_nrf_t *f, uint8_t high);
/* A packet on the air for this (PRX) chip: accepted (and acknowledged) if it is listening on that address with
 * a matching configuration and the RX FIFO has room. from = the sender's registers (for the match). */
uint8_t fake_nrf_air_receive(fake_nrf_t *rx, const fake_nrf_t *from, const uint8_t *p, uint8_t len);
/* Test hook: put a raw payload (any width, even an invalid one) into the RX FIFO on a pipe. */
void fake_nrf_inject(fake_nrf_t *f, uint8_t pipe, const uint8_t *p, uint8_t len);
uint8_t fake_nrf_status(const fake_nrf_t *f);

#endif
