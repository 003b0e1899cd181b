/* nRF24L01+ model: see fake_nrf24.h. Timings from the product specification (2 Mbps). */
#include "fake_nrf24.h"

#include <string.h>

#include "nrf24.h"

#define T_SETTLE_NS 130000.0
#define T_AIR_NS(len) (((1.0 + 5.0 + (len) + 2.0) * 8.0 + 9.0) * 500.0) /* 2 Mbps */
#define T_ACK_NS (((1.0 + 5.0 + 2.0) * 8.0 + 9.0) * 500.0)

static uint32_t rnd(fake_nrf_t *f)
{
    f->rng = f->rng * 1664525u + 1013904223u;
    return f->rng >> 8;
}

static uint8_t powered(const fake_nrf_t *f)
{
    return (f->regs[NRF_CONFIG] & NRF_PWR_UP) != 0;
}

uint8_t fake_nrf_status(const fake_nrf_t *f)
{
    uint8_t st = (uint8_t)(f->regs[NRF_STATUS] & (NRF_RX_DR | NRF_TX_DS | NRF_MAX_RT));
    st |= f->rx_count ? (uint8_t)(f->rxpipe[0] << 1) : NRF_RX_P_NO_EMPTY;
    if (f->tx_count == 3) {
        st |= NRF_TX_FULL_ST;
    }
    return st;
}

static uint8_t fifo_status(const fake_nrf_t *f)
{
    uint8_t v = 0;
    if (f->tx_count == 3) v |= NRF_FIFO_TX_FULL;
    if (f->tx_count == 0) v |= NRF_FIFO_TX_EMPTY;
    if (f->rx_count == 3) v |= NRF_FIFO_RX_FULL;
    if (f->rx_count == 0) v |= NRF_FIFO_RX_EMPTY;
    return v;
}

static uint8_t *addr_reg(fake_nrf_t *f, uint8_t reg)
{
    if (reg == NRF_RX_ADDR_P0) return f->addr_p0;
    if (reg == NRF_RX_ADDR_P1) return f->addr_p1;
    if (reg == NRF_TX_ADDR) return f->tx_addr;
    return NULL;
}

static uint8_t read_reg_byte(fake_nrf_t *f, uint8_t reg, uint8_t i)
{
    uint8_t *a = addr_reg(f, reg);
    if (a) return i < 5 ? a[i] : 0;
    if (reg == NRF_STATUS) return fake_nrf_status(f);
    if (reg == NRF_FIFO_STATUS) return fifo_status(f);
    return i == 0 ? f->regs[reg] : 0;
}

static void write_reg_byte(fake_nrf_t *f, uint8_t reg, uint8_t i, uint8_t v)
{
    uint8_t *a = addr_reg(f, reg);
    if (a) {
        if (i < 5) a[i] = v;
        return;
    }
    if (i != 0) {
        f->spi_errors++;
        return;
    }
    if (reg == NRF_STATUS) {
        f->regs[NRF_STATUS] &= (uint8_t)~(v & (NRF_RX_DR | NRF_TX_DS | NRF_MAX_RT)); /* write 1 to clear */
        return;
    }
    if ((reg == NRF_FEATURE || reg == NRF_DYNPD) && f->original_chip && !f->activated) {
        return; /* locked */
    }
    if (reg == NRF_FIFO_STATUS || reg == NRF_OBSERVE_TX || reg == NRF_RPD) {
        f->spi_errors++; /* read-only */
        return;
    }
    f->regs[reg] = v;
}

uint8_t fake_nrf_spi(fake_nrf_t *f, uint8_t mosi)
{
    uint8_t miso = 0;
    if (f->csn) {
        f->spi_errors++; /* clocked while not selected */
        return 0xFF;
    }
    if (f->nbytes == 0xFF) {
        /* first byte: the command; the chip shifts out STATUS meanwhile */
        f->cmd = mosi;
        f->nbytes = 0;
        return fake_nrf_status(f);
    }
    if ((f->cmd & 0xE0u) == NRF_R_REGISTER) {
        miso = read_reg_byte(f, f->cmd & 0x1Fu, f->nbytes);
    } else if ((f->cmd & 0xE0u) == NRF_W_REGISTER) {
        write_reg_byte(f, f->cmd & 0x1Fu, f->nbytes, mosi);
    } else if (f->cmd == NRF_R_RX_PAYLOAD) {
        miso = f->rx_count && f->nbytes < 32 ? f->rx[0][f->nbytes] : 0;
    } else if (f->cmd == NRF_R_RX_PL_WID) {
        miso = f->rx_count ? f->rxlen[0] : 0;
    } else if (f->cmd == NRF_W_TX_PAYLOAD) {
        if (f->nbytes < 32) f->buf[f->nbytes] = mosi;
        else f->spi_errors++;
    } else if (f->cmd == NRF_ACTIVATE) {
        if (f->nbytes == 0 && mosi == 0x73u && f->original_chip) f->activated = !f->activated;
    } else {
        f->spi_errors++; /* unexpected data after a single-byte command */
    }
    if (f->nbytes < 0xFE) f->nbytes++;
    return miso;
}

static void end_command(fake_nrf_t *f)
{
    uint8_t i;
    f->kick_ns = fake_now_ns;
    if (f->nbytes == 0xFF) return; /* CSN toggled without a byte */
    switch (f->cmd) {
    case NRF_R_RX_PAYLOAD:
        if (!f->rx_count) {
            f->spi_errors++;
            break;
        }
        for (i = 1; i < f->rx_count; i++) {
            memcpy(f->rx[i - 1], f->rx[i], 32);
            f->rxlen[i - 1] = f->rxlen[i];
            f->rxpipe[i - 1] = f->rxpipe[i];
        }
        f->rx_count--;
        break;
    case NRF_W_TX_PAYLOAD:
        if (f->tx_count == 3 || f->nbytes == 0 || f->nbytes > 32) {
            f->spi_errors++;
            break;
        }
        memcpy(f->tx[f->tx_count], f->buf, 32);
        f->txlen[f->tx_count] = f->nbytes;
        f->tx_count++;
        break;
    case NRF_FLUSH_TX:
        f->tx_count = 0;
        f->tx_busy = 0;
        break;
    case NRF_FLUSH_RX:
        f->rx_count = 0;
        break;
    default:
        break;
    }
}

void fake_nrf_set_csn(fake_nrf_t *f, uint8_t high)
{
    if (high && !f->csn) {
        end_command(f);
    }
    if (!high && f->csn) {
        f->nbytes = 0xFF;
    }
    f->csn = high ? 1u : 0u;
}

void fake_nrf_set_ce(fake_nrf_t *f, uint8_t high)
{
    f->kick_ns = fake_now_ns;
    f->ce = high ? 1u : 0u;
}

/* Do two chips' settings let a packet from tx reach pipe `pipe` of rx and its ACK come back? */
static int link_ok(const fake_nrf_t *tx, const fake_nrf_t *rx, uint8_t pipe, uint8_t len)
{
    uint8_t crc_mask = NRF_EN_CRC | NRF_CRCO;
    uint8_t rate_mask = NRF_RF_DR_LOW | NRF_RF_DR_HIGH;
    if (tx->regs[NRF_RF_CH] != rx->regs[NRF_RF_CH]) return 0;
    if ((tx->regs[NRF_RF_SETUP] & rate_mask) != (rx->regs[NRF_RF_SETUP] & rate_mask)) return 0;
    if ((tx->regs[NRF_CONFIG] & crc_mask) != (rx->regs[NRF_CONFIG] & crc_mask)) return 0;
    if (tx->regs[NRF_SETUP_AW] != rx->regs[NRF_SETUP_AW]) return 0;
    /* dynamic payloads: both ends (the PTX on pipe 0, the PRX on the pipe) */
    if (!(tx->regs[NRF_FEATURE] & NRF_EN_DPL) || !(tx->regs[NRF_DYNPD] & 1u)) return 0;
    if (!(rx->regs[NRF_FEATURE] & NRF_EN_DPL) || !(rx->regs[NRF_DYNPD] & (1u << pipe))) return 0;
    /* auto-ack: PRX acks on the pipe; PTX receives the ACK on pipe 0 with RX_ADDR_P0 == TX_ADDR */
    if (!(rx->regs[NRF_EN_AA] & (1u << pipe)) || !(tx->regs[NRF_EN_AA] & 1u)) return 0;
    if (!(tx->regs[NRF_EN_RXADDR] & 1u) || memcmp(tx->addr_p0, tx->tx_addr, 5) != 0) return 0;
    return len >= 1 && len <= 32;
}

static int pipe_for(const fake_nrf_t *rx, const uint8_t addr[5])
{
    int p;
    if ((rx->regs[NRF_EN_RXADDR] & 0x01u) && memcmp(addr, rx->addr_p0, 5) == 0) return 0;
    for (p = 1; p <= 5; p++) {
        if (!(rx->regs[NRF_EN_RXADDR] & (1u << p))) continue;
        if (memcmp(addr + 1, rx->addr_p1 + 1, 4) != 0) continue;
        if (addr[0] == (p == 1 ? rx->addr_p1[0] : rx->regs[NRF_RX_ADDR_P2 + p - 2])) return p;
    }
    return -1;
}

uint8_t fake_nrf_air_receive(fake_nrf_t *rx, const fake_nrf_t *from, const uint8_t *p, uint8_t len)
{
    int pipe;
    if (!powered(rx) || !(rx->regs[NRF_CONFIG] & NRF_PRIM_RX) || !rx->ce) return 0;
    pipe = pipe_for(rx, from->tx_addr);
    if (pipe < 0 || !link_ok(from, rx, (uint8_t)pipe, len)) return 0;
    if (rx->rx_count == 3) {
        rx->rx_lost_full++;
        return 0; /* no room: no ACK, the PTX retries */
    }
    memcpy(rx->rx[rx->rx_count], p, len);
    rx->rxlen[rx->rx_count] = len;
    rx->rxpipe[rx->rx_count] = (uint8_t)pipe;
    rx->rx_count++;
    rx->regs[NRF_STATUS] |= NRF_RX_DR;
    rx->delivered++;
    if (rx->on_receive) {
        rx->on_receive(rx, p, len, rx->on_receive_ctx);
    }
    return 1;
}

void fake_nrf_inject(fake_nrf_t *f, uint8_t pipe, const uint8_t *p, uint8_t len)
{
    if (f->rx_count == 3) return;
    memcpy(f->rx[f->rx_count], p, len > 32 ? 32 : len);
    f->rxlen[f->rx_count] = len;
    f->rxpipe[f->rx_count] = pipe;
    f->rx_count++;
    f->regs[NRF_STATUS] |= NRF_RX_DR;
}

/* PTX: the head payload goes out when powered, CE high and MAX_RT clear. Each attempt: PLL settling, the packet
 * on air (delivered to the peer PRX at its end unless lost or the peer's RX FIFO is full), then either the ACK
 * (TX_DS) or, after ARD, the next attempt; after ARC retries MAX_RT, the payload staying in the TX FIFO. */
enum { PH_AIR_END = 1, PH_ACK_END = 2 };

static void nrf_tick(void *ctx, uint64_t now_ns)
{
    fake_nrf_t *f = (fake_nrf_t *)ctx;
    uint8_t ptx = powered(f) && !(f->regs[NRF_CONFIG] & NRF_PRIM_RX) && f->ce;
    if (!ptx) {
        f->tx_busy = 0;
        f->last_tick_ns = now_ns;
        return;
    }
    if (!f->tx_busy && f->tx_count && !(f->regs[NRF_STATUS] & NRF_MAX_RT)) {
        /* it could start at the later of the previous tick and the SPI command that made it possible */
        uint64_t t0 = f->kick_ns > f->last_tick_ns ? f->kick_ns : f->last_tick_ns;
        f->tx_busy = PH_AIR_END;
        f->tx_result_attempts = 0;
        f->tx_done_ns = t0 + (uint64_t)(T_SETTLE_NS + T_AIR_NS(f->txlen[0]));
        f->attempts++;
    }
    while (f->tx_busy && now_ns >= f->tx_done_ns) {
        if (f->tx_busy == PH_AIR_END) {
            double u = (double)(rnd(f) & 0xFFFFu) / 65536.0;
            uint8_t got = !f->outage && u >= f->first_try_loss && f->peer &&
                          fake_nrf_air_receive(f->peer, f, f->tx[0], f->txlen[0]);
            uint8_t arc = f->regs[NRF_SETUP_RETR] & 0x0Fu;
            if (got) {
                f->tx_busy = PH_ACK_END;
                f->tx_done_ns += (uint64_t)(T_SETTLE_NS + T_ACK_NS);
            } else if (f->tx_result_attempts < arc) {
                f->tx_result_attempts++;
                f->attempts++;
                f->tx_done_ns += (uint64_t)(250000.0 * (double)((f->regs[NRF_SETUP_RETR] >> 4) + 1u) +
                                            T_AIR_NS(f->txlen[0]));
            } else {
                f->tx_busy = 0;
                f->failed++;
                f->regs[NRF_STATUS] |= NRF_MAX_RT; /* the payload stays in the TX FIFO */
            }
        } else {
            uint8_t i;
            f->tx_busy = 0;
            f->acked++;
            for (i = 1; i < f->tx_count; i++) {
                memcpy(f->tx[i - 1], f->tx[i], 32);
                f->txlen[i - 1] = f->txlen[i];
            }
            f->tx_count--;
            f->regs[NRF_STATUS] |= NRF_TX_DS;
        }
        f->regs[NRF_OBSERVE_TX] = (uint8_t)((f->regs[NRF_OBSERVE_TX] & 0xF0u) | (f->tx_result_attempts & 0x0Fu));
    }
    f->last_tick_ns = now_ns;
}

void fake_nrf_init(fake_nrf_t *f, uint32_t seed)
{
    memset(f, 0, sizeof *f);
    /* reset values (product specification, register map) */
    f->regs[NRF_CONFIG] = 0x08;
    f->regs[NRF_EN_AA] = 0x3F;
    f->regs[NRF_EN_RXADDR] = 0x03;
    f->regs[NRF_SETUP_AW] = 0x03;
    f->regs[NRF_SETUP_RETR] = 0x03;
    f->regs[NRF_RF_CH] = 0x02;
    f->regs[NRF_RF_SETUP] = 0x0F;
    memset(f->addr_p0, 0xE7, 5);
    memset(f->addr_p1, 0xC2, 5);
    memset(f->tx_addr, 0xE7, 5);
    f->regs[NRF_RX_ADDR_P2] = 0xC3;
    f->regs[NRF_RX_ADDR_P2 + 1] = 0xC4;
    f->regs[NRF_RX_ADDR_P2 + 2] = 0xC5;
    f->regs[NRF_RX_ADDR_P2 + 3] = 0xC6;
    f->csn = 1;
    f->nbytes = 0xFF;
    f->rng = seed;
    f->ticker.tick = nrf_tick;
    f->ticker.ctx = f;
    fake_add_ticker(&f->ticker);
}
