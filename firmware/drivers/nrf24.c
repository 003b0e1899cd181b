/* nRF24L01(+) driver: see nrf24.h. Register names and bits from the nRF24L01+ product specification v1.0. */
#include "nrf24.h"

#include "hal.h"

uint8_t nrf_command(uint8_t cmd)
{
    uint8_t st;
    hal_nrf_csn(0);
    st = hal_spi_xfer(cmd);
    hal_nrf_csn(1);
    return st;
}

uint8_t nrf_status(void)
{
    return nrf_command(NRF_NOP);
}

uint8_t nrf_read_reg(uint8_t reg)
{
    uint8_t v;
    hal_nrf_csn(0);
    hal_spi_xfer((uint8_t)(NRF_R_REGISTER | (reg & 0x1Fu)));
    v = hal_spi_xfer(NRF_NOP);
    hal_nrf_csn(1);
    return v;
}

void nrf_write_reg(uint8_t reg, uint8_t value)
{
    hal_nrf_csn(0);
    hal_spi_xfer((uint8_t)(NRF_W_REGISTER | (reg & 0x1Fu)));
    hal_spi_xfer(value);
    hal_nrf_csn(1);
}

void nrf_read_buf(uint8_t cmd, uint8_t *buf, uint8_t len)
{
    hal_nrf_csn(0);
    hal_spi_xfer(cmd);
    while (len--) {
        *buf++ = hal_spi_xfer(NRF_NOP);
    }
    hal_nrf_csn(1);
}

void nrf_write_buf(uint8_t cmd, const uint8_t *buf, uint8_t len)
{
    hal_nrf_csn(0);
    hal_spi_xfer(cmd);
    while (len--) {
        hal_spi_xfer(*buf++);
    }
    hal_nrf_csn(1);
}

/* FEATURE and DYNPD only take writes on the nRF24L01 (non-plus) after ACTIVATE 0x73; on the plus they always do
 * and ACTIVATE is ignored (on some clones it toggles, so only send it when the write did not stick). */
static void enable_dynamic_payloads(uint8_t dynpd)
{
    nrf_write_reg(NRF_FEATURE, NRF_EN_DPL);
    if (nrf_read_reg(NRF_FEATURE) != NRF_EN_DPL) {
        hal_nrf_csn(0);
        hal_spi_xfer(NRF_ACTIVATE);
        hal_spi_xfer(0x73u);
        hal_nrf_csn(1);
        nrf_write_reg(NRF_FEATURE, NRF_EN_DPL);
    }
    nrf_write_reg(NRF_DYNPD, dynpd);
}

static uint8_t common_setup(const nrf_config_t *cfg)
{
    hal_nrf_ce(0);
    hal_nrf_csn(1);
    hal_delay_ms(5); /* datasheet: 100 ms power-on reset (the caller waits that long after power-up) */
    nrf_write_reg(NRF_CONFIG, (uint8_t)(NRF_EN_CRC | NRF_CRCO)); /* powered down while configuring */
    nrf_write_reg(NRF_SETUP_AW, 0x03u);                         /* 5-byte addresses */
    nrf_write_reg(NRF_RF_CH, (uint8_t)(cfg->channel & 0x7Fu));
    nrf_write_reg(NRF_RF_SETUP, (uint8_t)(NRF_RF_DR_HIGH | NRF_RF_PWR_0DBM)); /* 2 Mbps, 0 dBm */
    enable_dynamic_payloads(0); /* DYNPD set per role below */
    nrf_command(NRF_FLUSH_TX);
    nrf_command(NRF_FLUSH_RX);
    nrf_write_reg(NRF_STATUS, (uint8_t)(NRF_RX_DR | NRF_TX_DS | NRF_MAX_RT));
    /* The chip answered if a register we wrote reads back (0x00 or 0xFF would mean no chip on the bus). */
    if (nrf_read_reg(NRF_SETUP_AW) != 0x03u || nrf_read_reg(NRF_RF_CH) != (cfg->channel & 0x7Fu)) {
        return 1;
    }
    return 0;
}

uint8_t nrf_init_ptx(const nrf_config_t *cfg)
{
    uint8_t err = common_setup(cfg);
    /* IRQ sources masked: we poll STATUS (no IRQ wire needed). */
    const uint8_t config = (uint8_t)(NRF_MASK_RX_DR | NRF_MASK_TX_DS | NRF_MASK_MAX_RT | NRF_EN_CRC | NRF_CRCO);
    nrf_write_buf((uint8_t)(NRF_W_REGISTER | NRF_TX_ADDR), cfg->addr, NRF_ADDR_LEN);
    nrf_write_buf((uint8_t)(NRF_W_REGISTER | NRF_RX_ADDR_P0), cfg->addr, NRF_ADDR_LEN); /* for the ACK */
    nrf_write_reg(NRF_EN_AA, 0x01u);
    nrf_write_reg(NRF_EN_RXADDR, 0x01u);
    nrf_write_reg(NRF_DYNPD, 0x01u);
    nrf_write_reg(NRF_SETUP_RETR, (uint8_t)(((cfg->ard & 0x0Fu) << 4) | (cfg->arc & 0x0Fu)));
    nrf_write_reg(NRF_CONFIG, (uint8_t)(config | NRF_PWR_UP));
    hal_delay_ms(2); /* power-up to standby: 1.5 ms */
    hal_nrf_ce(1); /* standby-II: every payload written goes out after the 130 us PLL settling */
    if (!err && nrf_read_reg(NRF_SETUP_RETR) != (uint8_t)(((cfg->ard & 0x0Fu) << 4) | (cfg->arc & 0x0Fu))) {
        err = 1;
    }
    return err;
}

uint8_t nrf_init_prx(const nrf_config_t *cfg)
{
    uint8_t err = common_setup(cfg);
    uint8_t pipes = cfg->rx_pipes;
    uint8_t mask = 0;
    uint8_t i;
    if (pipes < 1) pipes = 1;
    if (pipes > 5) pipes = 5;
    nrf_write_buf((uint8_t)(NRF_W_REGISTER | NRF_RX_ADDR_P1), cfg->addr, NRF_ADDR_LEN);
    for (i = 1; i < pipes; i++) {
        nrf_write_reg((uint8_t)(NRF_RX_ADDR_P2 + i - 1u), (uint8_t)(cfg->addr[0] + i));
    }
    for (i = 0; i < pipes; i++) {
        mask |= (uint8_t)(1u << (i + 1u));
    }
    nrf_write_reg(NRF_EN_AA, mask);
    nrf_write_reg(NRF_EN_RXADDR, mask);
    nrf_write_reg(NRF_DYNPD, mask);
    nrf_write_reg(NRF_CONFIG, (uint8_t)NRF_PRX_CONFIG);
    hal_delay_ms(2);
    hal_nrf_ce(1); /* RX mode after 130 us */
    if (!err && nrf_read_reg(NRF_EN_RXADDR) != mask) {
        err = 1;
    }
    return err;
}

void nrf_tx_start(const uint8_t *buf, uint8_t len)
{
    if (len == 0 || len > NRF_MAX_PAYLOAD) {
        return;
    }
    nrf_write_buf(NRF_W_TX_PAYLOAD, buf, len);
}

uint8_t nrf_tx_poll(void)
{
    uint8_t st = nrf_status();
    if (st & NRF_TX_DS) {
        nrf_write_reg(NRF_STATUS, NRF_TX_DS);
        return NRF_TX_SENT;
    }
    if (st & NRF_MAX_RT) {
        /* The failed payload stays at the head of the TX FIFO and would be retried once MAX_RT is cleared:
         * flush it first (it is the only one, so nothing else is lost). */
        nrf_command(NRF_FLUSH_TX);
        nrf_write_reg(NRF_STATUS, NRF_MAX_RT);
        return NRF_TX_FAILED;
    }
    return NRF_TX_BUSY;
}

uint8_t nrf_rx_read(uint8_t *buf, uint8_t *pipe)
{
    uint8_t st = nrf_status();
    uint8_t width;
    if ((st & NRF_RX_P_NO_MASK) == NRF_RX_P_NO_EMPTY) {
        return 0;
    }
    *pipe = (uint8_t)((st & NRF_RX_P_NO_MASK) >> 1);
    hal_nrf_csn(0);
    hal_spi_xfer(NRF_R_RX_PL_WID);
    width = hal_spi_xfer(NRF_NOP);
    hal_nrf_csn(1);
    if (width == 0 || width > NRF_MAX_PAYLOAD) {
        /* Product spec 7.3.4: a width above 32 means a corrupt packet; flush the RX FIFO. */
        nrf_command(NRF_FLUSH_RX);
        nrf_write_reg(NRF_STATUS, NRF_RX_DR);
        return NRF_RX_BAD;
    }
    nrf_read_buf(NRF_R_RX_PAYLOAD, buf, width);
    nrf_write_reg(NRF_STATUS, NRF_RX_DR);
    return width;
}
