/*
 * nRF24L01(+) driver over hal.h (SPI + CE/CSN): register access, PTX with one packet in flight (so that a
 * packet that exhausts its retries is dropped alone), PRX reading with dynamic payloads.
 */
#ifndef IG_NRF24_H
#define IG_NRF24_H

#include <stdint.h>

/* Commands */
#define NRF_R_REGISTER 0x00u
#define NRF_W_REGISTER 0x20u
#define NRF_R_RX_PAYLOAD 0x61u
#define NRF_W_TX_PAYLOAD 0xA0u
#define NRF_FLUSH_TX 0xE1u
#define NRF_FLUSH_RX 0xE2u
#define NRF_REUSE_TX_PL 0xE3u
#define NRF_ACTIVATE 0x50u /* nRF24L01 (non-plus): followed by 0x73 to unlock FEATURE/DYNPD */
#define NRF_R_RX_PL_WID 0x60u
#define NRF_NOP 0xFFu

/* Registers */
#define NRF_CONFIG 0x00u
#define NRF_EN_AA 0x01u
#define NRF_EN_RXADDR 0x02u
#define NRF_SETUP_AW 0x03u
#define NRF_SETUP_RETR 0x04u
#define NRF_RF_CH 0x05u
#define NRF_RF_SETUP 0x06u
#define NRF_STATUS 0x07u
#define NRF_OBSERVE_TX 0x08u
#define NRF_RPD 0x09u
#define NRF_RX_ADDR_P0 0x0Au
#define NRF_RX_ADDR_P1 0x0Bu
#define NRF_RX_ADDR_P2 0x0Cu
#define NRF_TX_ADDR 0x10u
#define NRF_RX_PW_P0 0x11u
#define NRF_FIFO_STATUS 0x17u
#define NRF_DYNPD 0x1Cu
#define NRF_FEATURE 0x1Du

/* CONFIG bits */
#define NRF_MASK_RX_DR 0x40u
#define NRF_MASK_TX_DS 0x20u
#define NRF_MASK_MAX_RT 0x10u
#define NRF_EN_CRC 0x08u
#define NRF_CRCO 0x04u
#define NRF_PWR_UP 0x02u
#define NRF_PRIM_RX 0x01u
/* STATUS bits */
#define NRF_RX_DR 0x40u
#define NRF_TX_DS 0x20u
#define NRF_MAX_RT 0x10u
#define NRF_RX_P_NO_MASK 0x0Eu
#define NRF_RX_P_NO_EMPTY 0x0Eu
#define NRF_TX_FULL_ST 0x01u
/* FIFO_STATUS bits */
#define NRF_FIFO_TX_REUSE 0x40u
#define NRF_FIFO_TX_FULL 0x20u
#define NRF_FIFO_TX_EMPTY 0x10u
#define NRF_FIFO_RX_FULL 0x02u
#define NRF_FIFO_RX_EMPTY 0x01u
/* RF_SETUP */
#define NRF_RF_DR_LOW 0x20u
#define NRF_RF_DR_HIGH 0x08u
#define NRF_RF_PWR_0DBM 0x06u
/* FEATURE */
#define NRF_EN_DPL 0x04u

#define NRF_ADDR_LEN 5u
#define NRF_MAX_PAYLOAD 32u

typedef struct {
    uint8_t channel;           /* RF_CH 0..125 */
    uint8_t addr[NRF_ADDR_LEN]; /* PTX: destination; PRX: pipe 1 (node 0), LSB first */
    uint8_t rx_pipes;          /* PRX: number of nodes, pipes 1..rx_pipes (LSB addr[0] + i) */
    uint8_t ard;               /* PTX: auto-retransmit delay code (250 us * (ard + 1)) */
    uint8_t arc;               /* PTX: auto-retransmit count 0..15 */
} nrf_config_t;

/* Result of nrf_tx_poll */
#define NRF_TX_BUSY 1   /* still in flight */
#define NRF_TX_SENT 2   /* acknowledged: TX_DS cleared */
#define NRF_TX_FAILED 3 /* no ACK after the last retry: flushed, MAX_RT cleared */

uint8_t nrf_read_reg(uint8_t reg);
void nrf_write_reg(uint8_t reg, uint8_t value);
/* Multi-byte transfers after a full command byte (e.g. NRF_W_REGISTER | NRF_TX_ADDR, NRF_R_RX_PAYLOAD). */
void nrf_read_buf(uint8_t cmd, uint8_t *buf, uint8_t len);
void nrf_write_buf(uint8_t cmd, const uint8_t *buf, uint8_t len);
uint8_t nrf_command(uint8_t cmd); /* single-byte command; returns STATUS */
uint8_t nrf_status(void);

/* Configure as PTX (2 Mbps, 0 dBm, CRC 2 bytes, 5-byte address, auto-ack on pipe 0, dynamic payloads, retries),
 * power up and leave CE high (standby-II: a payload written is sent at once). Returns 0 if the chip answered
 * (register read-back matches), 1 otherwise. */
uint8_t nrf_init_ptx(const nrf_config_t *cfg);
/* Configure as PRX listening on pipes 1..cfg->rx_pipes with auto-ack and dynamic payloads, CE high. */
uint8_t nrf_init_prx(const nrf_config_t *cfg);

/* PTX: start sending one payload (1..32 bytes). The caller keeps one packet in flight: call again only after
 * nrf_tx_poll() said SENT or FAILED, so that a failure drops exactly that packet. */
void nrf_tx_start(const uint8_t *buf, uint8_t len);
/* PTX: poll the packet in flight (one STATUS read, plus the flag clear when it finished). */
uint8_t nrf_tx_poll(void);

/* CONFIG register value in PRX mode (powered up, CRC 2 bytes, IRQs masked) */
#define NRF_PRX_CONFIG \
    (NRF_MASK_RX_DR | NRF_MASK_TX_DS | NRF_MASK_MAX_RT | NRF_EN_CRC | NRF_CRCO | NRF_PWR_UP | NRF_PRIM_RX)

/* PRX: if a payload is waiting, read it into buf (32 bytes) and return its length (1..32); return 0 if the RX
 * FIFO is empty; return 0xFF if the payload width was invalid (the RX FIFO is flushed, per the datasheet).
 * *pipe gets the pipe number. */
#define NRF_RX_BAD 0xFFu
uint8_t nrf_rx_read(uint8_t *buf, uint8_t *pipe);

#endif
