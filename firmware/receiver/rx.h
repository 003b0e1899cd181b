/*
 * Receiver application logic, portable over hal.h, in two halves:
 *  - rx_radio_poll(): polls the nRF24L01 (one STATUS read when idle) and moves every waiting payload into a RAM
 *    queue together with micros() at the poll that found it. On the AVR it runs from a 50 us timer interrupt,
 *    so a packet is timestamped 0..50 us after it arrived, however busy the main loop is with framing.
 *  - rx_poll(): the main loop: validates queued packets, writes RADIO frames to the serial port,
 *    RECEIVER_STATUS once a second, and the counters of docs/protocol.md.
 * The queue has one producer (rx_radio_poll) and one consumer (rx_poll) and 8-bit indices, so it needs no lock.
 */
#ifndef IG_RX_H
#define IG_RX_H

#include <stdint.h>

#include "nrf24.h"
#include "protocol.h"

#define RX_QUEUE 8u /* power of two */

typedef struct {
    uint32_t t_us;
    uint8_t len; /* 0xFF: the radio reported an invalid width */
    uint8_t data[NRF_MAX_PAYLOAD];
} rx_packet_t;

typedef struct {
    /* written by rx_radio_poll (interrupt) */
    rx_packet_t q[RX_QUEUE];
    volatile uint8_t q_head;
    volatile uint32_t packets_rx;
    volatile uint16_t rx_overflows;
    volatile uint16_t queue_drops;  /* queue full: the main loop fell behind (reported as serial_drops) */
    volatile uint8_t check_config;  /* main -> poll: verify the radio's CONFIG */
    volatile uint8_t config_lost;   /* poll -> main: it was not ours any more */
    /* main loop */
    volatile uint8_t q_tail;
    proto_receiver_status_t st; /* counters (uptime_ms filled when a status frame is made) */
    uint8_t radio_ok;
    uint32_t last_status_us;
    uint32_t uptime_last_us;
    uint32_t uptime_rem_us;
    uint8_t status_pending;
    uint32_t frames_out; /* RADIO frames queued to the serial port */
    uint16_t radio_reinits;
    nrf_config_t cfg;
} rx_t;

/* Set up the radio (PRX) and the state. The caller starts calling rx_radio_poll afterwards. */
void rx_init(rx_t *rx, const nrf_config_t *cfg);
/* Radio half (from the timer interrupt on the AVR). */
void rx_radio_poll(rx_t *rx);
/* Main-loop half. Returns 1 if the radio must be set up again (checked once a second): call rx_reinit with
 * rx_radio_poll stopped. */
uint8_t rx_poll(rx_t *rx);
void rx_reinit(rx_t *rx);

#endif
