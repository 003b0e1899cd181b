/*
 * Host test (c): the drivers (drivers/imu.c, drivers/nrf24.c) and the application logic (wheel_node/node.c,
 * receiver/rx.c) compiled for the host against register-level fakes (fake_imu.h, fake_nrf24.h) through the
 * hal.h functions (fake_hal.c), on one simulated clock. Ends with whole-system runs: two wheel nodes and the
 * receiver talking over the fake air, the serial stream decoded and checked sample by sample.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "config.h"
#include "fake_hal.h"
#include "fake_imu.h"
#include "fake_nrf24.h"
#include "imu.h"
#include "node.h"
#include "nrf24.h"
#include "protocol.h"
#include "rx.h"
#include "testutil.h"

static const uint8_t ADDR0[5] = {0xA5, 0xC2, 0xC2, 0xC2, 0xC2};

/* One pass of the receiver's main loop with its radio half (an interrupt on the AVR). */
static void rx_step(rx_t *rx)
{
    rx_radio_poll(rx);
    if (rx_poll(rx)) {
        rx_reinit(rx);
    }
}

static void run_for_ms(unsigned ms)
{
    hal_delay_ms((uint16_t)ms);
}

static void words_from_bytes(const uint8_t *b, int16_t *w, unsigned n)
{
    unsigned i;
    for (i = 0; i < n; i++) w[i] = (int16_t)proto_get_u16(b + 2 * i);
}

/* ------------------------------------------------------------------------------------------------ IMU */

static void test_lsm6ds33(void)
{
    fake_i2c_bus_t bus = {0};
    fake_lsm6_t f;
    imu_t imu;
    imu_fifo_t st;
    uint8_t buf[32];
    int16_t w[16];
    long k;
    fake_reset_world();
    fake_lsm6_init(&f, &bus, IMU_ADDR_SA0_HIGH, 0.0);
    fake_i2c_current = &bus;

    CHECK_EQ(imu_detect(&imu), IMU_WHO_LSM6DS33);
    CHECK_EQ(imu.addr, IMU_ADDR_SA0_HIGH);
    CHECK_EQ(imu_configure(&imu, 2000, 1660, 0, 16), 0);
    CHECK_EQ(f.regs[LSM6_CTRL2_G], 0x8C);          /* 1.66 kHz, 2000 dps */
    CHECK_EQ(f.regs[LSM6_CTRL1_XL], 0x00);         /* accelerometer off */
    CHECK_EQ(f.regs[LSM6_CTRL3_C], LSM6_CTRL3_BDU | LSM6_CTRL3_IF_INC);
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL3], 0x08);       /* gyro in the FIFO, undecimated */
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL5], (8 << 3) | 6); /* FIFO ODR 1.66 kHz, continuous */
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL1], 12);         /* watermark: one packet */
    CHECK_EQ(imu.cfg, proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, ODR_1660));
    CHECK_EQ(imu.odr_hz, 1660);
    CHECK_EQ(imu.pattern_words, 3);
    CHECK_EQ(imu.pattern_sets, 1);
    CHECK(f.running);
    CHECK_EQ(f.config_errors, 0);

    /* 10 samples later: 10 sets waiting; a burst read of 4 sets gives samples 0..3 in order. */
    run_for_ms(6); /* 6 ms / 0.602 = 9.96 -> samples 0..8 plus the first at +1 period: 9 or 10 */
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK(st.sets == f.sample_k && st.sets >= 9);
    CHECK_EQ(st.overrun, 0);
    CHECK_EQ(imu_fifo_read(&imu, buf, 4), 0);
    for (k = 0; k < 4; k++) {
        words_from_bytes(buf + 6 * k, w, 3);
        CHECK_EQ(fake_imu_sample_of(w, 3), k);
    }
    CHECK_EQ(f.words_read, 12);

    /* Break the set alignment: the pattern register makes the driver skip to the next set. */
    fake_lsm6_drop_words(&f, 1); /* now at word 1 of sample 4 */
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK_EQ(st.overrun, 1);
    CHECK_EQ(f.pattern, 0);
    CHECK_EQ(imu_fifo_read(&imu, buf, 1), 0);
    words_from_bytes(buf, w, 3);
    CHECK_EQ(fake_imu_sample_of(w, 3), 5);

    /* Overrun: more than 4096 words pile up; the FIFO keeps the newest 1365 sets and says so. */
    run_for_ms(1000);
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK_EQ(st.overrun, 1);
    CHECK_EQ(st.sets, 4096 / 3);
    CHECK_EQ(imu_fifo_read(&imu, buf, 4), 0);
    words_from_bytes(buf, w, 12);
    k = fake_imu_sample_of(w, 3);
    CHECK(k > 100);
    CHECK_EQ(fake_imu_sample_of(w + 9, 3), k + 3);
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK_EQ(st.overrun, 0);
    CHECK_EQ(f.config_errors, 0);

    /* With the accelerometer: sets of 6 words (gyro then accel), 2 per packet. */
    CHECK_EQ(imu_configure(&imu, 500, 416, 1, 8), 0);
    CHECK_EQ(f.regs[LSM6_CTRL2_G], 0x64);
    CHECK_EQ(f.regs[LSM6_CTRL1_XL], 0x6C); /* 416 Hz, FS_XL = 11 (8 g) */
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL3], 0x09);
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL1], 12);
    CHECK_EQ(imu.cfg, proto_cfg(GYRO_FS_500, ACCEL_FS_8G, ODR_416));
    CHECK_EQ(imu.pattern_words, 6);
    run_for_ms(20);
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK(st.sets >= 8);
    CHECK_EQ(imu_fifo_read(&imu, buf, 2), 0);
    words_from_bytes(buf, w, 12);
    CHECK_EQ(fake_imu_sample_of(w, 6), 0);
    CHECK_EQ(fake_imu_sample_of(w + 6, 6), 1);
    CHECK_EQ(imu_fifo_read(&imu, buf, 3), 1); /* 36 bytes do not fit a packet */
    CHECK_EQ(f.config_errors, 0);

    /* The accelerometer on every third sample (GYRO_ACCEL): both sensors at 1.66 kHz, the accelerometer decimated
     * by 3 in the FIFO; patterns of 12 words (g0 a0 g1 g2), one per packet. */
    CHECK_EQ(imu_configure(&imu, 2000, 1660, IMU_ACCEL_DEC3, 16), 0);
    CHECK_EQ(f.regs[LSM6_CTRL2_G], 0x8C);
    CHECK_EQ(f.regs[LSM6_CTRL1_XL], 0x84); /* 1.66 kHz, FS_XL = 01 (16 g) */
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL3], 0x0B); /* DEC_FIFO_GYRO 001, DEC_FIFO_XL 011 */
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL1], 12);
    CHECK_EQ(f.regs[LSM6_FIFO_CTRL5], (8 << 3) | 6);
    CHECK_EQ(imu.cfg, proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, ODR_1660));
    CHECK_EQ(imu.pattern_words, 12);
    CHECK_EQ(imu.pattern_sets, 3);
    CHECK_EQ(imu.accel, IMU_ACCEL_DEC3);
    CHECK_EQ(f.pat_words, 12);
    /* the level in gyro samples, partial patterns included: 1 sample = 6 words, 2 = 9, 3 = 12, 4 = 18 */
    {
        unsigned want;
        for (want = 1; want <= 7; want++) {
            while (f.sample_k < want) hal_delay_us(20);
            CHECK_EQ(imu_fifo_status(&imu, &st), 0);
            CHECK_EQ(st.sets, want);
            CHECK_EQ(f.count, (want / 3) * 12 + (want % 3 ? 3 + 3 * (want % 3) : 0));
        }
    }
    CHECK_EQ(imu_fifo_read(&imu, buf, 2), 1); /* not a whole pattern */
    CHECK_EQ(imu_fifo_read(&imu, buf, 6), 1); /* 48 bytes */
    for (k = 0; k < 2; k++) {
        CHECK_EQ(imu_fifo_read(&imu, buf, 3), 0);
        words_from_bytes(buf, w, 12);
        CHECK_EQ(fake_imu_sample_of(w, 6), 3 * k); /* gyro and accelerometer of sample 3k */
        CHECK_EQ(fake_imu_sample_of(w + 6, 3), 3 * k + 1);
        CHECK_EQ(fake_imu_sample_of(w + 9, 3), 3 * k + 2);
    }
    CHECK_EQ(f.pattern, 0);
    /* A broken pattern (words lost in the middle): skipped up to the next pattern, which starts with an
     * accelerometer sample again. */
    run_for_ms(5);
    fake_lsm6_drop_words(&f, 7); /* into g1 of sample 7 */
    CHECK_EQ(f.pattern, 7);
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK_EQ(st.overrun, 1);
    CHECK_EQ(f.pattern, 0);
    CHECK_EQ(imu_fifo_read(&imu, buf, 3), 0);
    words_from_bytes(buf, w, 12);
    CHECK_EQ(fake_imu_sample_of(w, 6), 9);
    CHECK_EQ(fake_imu_sample_of(w + 9, 3), 11);
    /* Overrun: the newest data sets stay, the pattern is found again. */
    run_for_ms(1500);
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK_EQ(st.overrun, 1);
    CHECK_EQ(imu.verify, 1);
    CHECK(st.sets >= 4080 / 12 * 3 && st.sets <= 4096 / 12 * 3 + 2);
    /* a sample arrives between the status and the data read: its data set overwrites the oldest, the burst starts
     * inside a pattern, and the read says so */
    {
        unsigned i;
        for (i = 0; i < 1000 && (!f.over_run || f.pattern % 12 == 0); i++) hal_delay_us(20);
        CHECK(f.over_run && f.pattern % 12 != 0);
    }
    CHECK_EQ(imu_fifo_read(&imu, buf, 3), 2);
    for (k = 0; k < 5; k++) { /* the next status read realigns; a read with no sample in between is good */
        uint32_t k0;
        CHECK_EQ(imu_fifo_status(&imu, &st), 0);
        k0 = f.sample_k;
        if (imu_fifo_read(&imu, buf, 3) == 0) break;
        CHECK(f.sample_k != k0);
    }
    CHECK(k < 5);
    words_from_bytes(buf, w, 12);
    k = fake_imu_sample_of(w, 6);
    CHECK(k > 1000 && k % 3 == 0);
    CHECK_EQ(fake_imu_sample_of(w + 6, 3), k + 1);
    CHECK_EQ(fake_imu_sample_of(w + 9, 3), k + 2);
    CHECK_EQ(f.config_errors, 0);

    /* Other ranges and rates map to the nearest the chip has. */
    CHECK_EQ(imu_configure(&imu, 125, 104, 0, 2), 0);
    CHECK_EQ(f.regs[LSM6_CTRL2_G], 0x42);
    CHECK_EQ(imu.cfg, proto_cfg(GYRO_FS_125, ACCEL_FS_2G, ODR_104));
    CHECK_EQ(imu_configure(&imu, 1000, 900, 0, 4), 0);
    CHECK_EQ(f.regs[LSM6_CTRL2_G], 0x78);
    CHECK_EQ(imu.odr_hz, 833);
    printf("  lsm6ds33: config, burst FIFO read, realignment, overrun, accel sets, accel decimated by 3 ok\n");
}

static void test_l3gd20h(void)
{
    fake_i2c_bus_t bus = {0}, bus2 = {0}, empty = {0};
    fake_l3g_t f;
    fake_lsm6_t g;
    imu_t imu;
    imu_fifo_t st;
    uint8_t buf[32];
    int16_t w[12];
    int k;
    fake_reset_world();
    fake_l3g_init(&f, &bus, IMU_ADDR_SA0_HIGH, 0.0);
    fake_i2c_current = &bus;
    CHECK_EQ(imu_detect(&imu), IMU_WHO_L3GD20H);
    CHECK_EQ(imu_configure(&imu, 2000, 1660, 1, 16), 0); /* asks too much: 800 Hz, no accelerometer */
    CHECK_EQ(imu.odr_hz, 800);
    CHECK_EQ(imu.accel, 0);
    CHECK_EQ(imu.cfg, proto_cfg(GYRO_FS_2000, 0, ODR_800));
    CHECK_EQ(f.regs[L3G_CTRL1], 0xFF);
    CHECK_EQ(f.regs[L3G_CTRL4], 0xA0);
    CHECK_EQ(f.regs[L3G_CTRL5], L3G_CTRL5_FIFO_EN);
    CHECK_EQ(f.regs[L3G_FIFO_CTRL], 0x44);
    CHECK(f.running);
    run_for_ms(10); /* 8 samples */
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK(st.sets >= 7 && st.sets == f.count);
    CHECK_EQ(imu_fifo_read(&imu, buf, 4), 0);
    for (k = 0; k < 4; k++) {
        words_from_bytes(buf + 6 * k, w, 3);
        CHECK_EQ(fake_imu_sample_of(w, 3), k);
    }
    run_for_ms(100); /* 80 more: the 32-level FIFO overflows */
    CHECK_EQ(imu_fifo_status(&imu, &st), 0);
    CHECK_EQ(st.sets, 32);
    CHECK_EQ(st.overrun, 1);
    CHECK_EQ(imu_fifo_read(&imu, buf, 4), 0);
    words_from_bytes(buf, w, 12);
    CHECK(fake_imu_sample_of(w, 3) > 50);
    CHECK_EQ(fake_imu_sample_of(w + 9, 3), fake_imu_sample_of(w, 3) + 3);
    CHECK_EQ(imu_configure(&imu, 245, 200, 0, 2), 0);
    CHECK_EQ(f.regs[L3G_CTRL1], 0x7F);
    CHECK_EQ(f.regs[L3G_CTRL4], 0x80);
    CHECK_EQ(imu.cfg, proto_cfg(GYRO_FS_245, 0, ODR_200));
    CHECK_EQ(f.config_errors, 0);

    /* Nothing at 0x6B, an LSM6DS33 at 0x6A; and nothing at all. */
    {
        fake_lsm6_init(&g, &bus2, IMU_ADDR_SA0_LOW, 0.0);
        fake_i2c_current = &bus2;
        CHECK_EQ(imu_detect(&imu), IMU_WHO_LSM6DS33);
        CHECK_EQ(imu.addr, IMU_ADDR_SA0_LOW);
        fake_i2c_current = &empty;
        CHECK_EQ(imu_detect(&imu), 0);
        CHECK_EQ(imu_configure(&imu, 2000, 1660, 0, 16), 1);
    }
    printf("  l3gd20h: config, FIFO read, full FIFO, detection at 0x6A / none ok\n");
}

/* ------------------------------------------------------------------------------------------------ nRF24L01 */

static nrf_config_t radio_cfg(uint8_t node, uint8_t ard)
{
    nrf_config_t c;
    memcpy(c.addr, ADDR0, 5);
    c.addr[0] = (uint8_t)(c.addr[0] + node);
    c.channel = 76;
    c.rx_pipes = 2;
    c.ard = ard;
    c.arc = 15;
    return c;
}

static void test_nrf24(void)
{
    fake_nrf_t tx, rxf, old; /* registered as tickers: they live for the whole function */
    nrf_config_t c = radio_cfg(1, 1);
    uint8_t payload[32], got[32], pipe = 9, r;
    int i;
    fake_reset_world();
    fake_nrf_init(&tx, 1);
    fake_nrf_init(&rxf, 2);
    tx.peer = &rxf;

    fake_nrf_current = &tx;
    CHECK_EQ(nrf_init_ptx(&c), 0);
    CHECK_EQ(tx.regs[NRF_RF_SETUP] & (NRF_RF_DR_LOW | NRF_RF_DR_HIGH), NRF_RF_DR_HIGH); /* 2 Mbps */
    CHECK_EQ(tx.regs[NRF_RF_CH], 76);
    CHECK_EQ(tx.regs[NRF_SETUP_RETR], 0x1F); /* 500 us, 15 retries */
    CHECK_EQ(tx.regs[NRF_SETUP_AW], 3);
    CHECK_EQ(tx.regs[NRF_EN_AA], 0x01);
    CHECK_EQ(tx.regs[NRF_DYNPD], 0x01);
    CHECK_EQ(tx.regs[NRF_FEATURE], NRF_EN_DPL);
    CHECK(memcmp(tx.tx_addr, c.addr, 5) == 0 && memcmp(tx.addr_p0, c.addr, 5) == 0);
    CHECK_EQ(tx.regs[NRF_CONFIG] & (NRF_PWR_UP | NRF_PRIM_RX | NRF_EN_CRC | NRF_CRCO), NRF_PWR_UP | NRF_EN_CRC | NRF_CRCO);
    CHECK_EQ(tx.ce, 1);

    fake_nrf_current = &rxf;
    CHECK_EQ(nrf_init_prx(&c), 0);
    CHECK_EQ(rxf.regs[NRF_EN_RXADDR], 0x06);
    CHECK_EQ(rxf.regs[NRF_EN_AA], 0x06);
    CHECK_EQ(rxf.regs[NRF_DYNPD], 0x06);
    CHECK_EQ(rxf.regs[NRF_CONFIG], NRF_PRX_CONFIG);
    CHECK(memcmp(rxf.addr_p1, c.addr, 5) == 0);
    CHECK_EQ(rxf.regs[NRF_RX_ADDR_P2], c.addr[0] + 1);

    /* A node-1 address (pipe 2) PTX sends; the PRX gets it on pipe 2 with its width. */
    fake_nrf_current = &tx;
    tx.tx_addr[0] = tx.addr_p0[0] = (uint8_t)(c.addr[0] + 1);
    for (i = 0; i < 32; i++) payload[i] = (uint8_t)(i * 7 + 1);
    nrf_tx_start(payload, 23);
    CHECK_EQ(nrf_tx_poll(), NRF_TX_BUSY);
    run_for_ms(1);
    CHECK_EQ(nrf_tx_poll(), NRF_TX_SENT);
    CHECK_EQ(tx.regs[NRF_STATUS] & NRF_TX_DS, 0); /* cleared */
    fake_nrf_current = &rxf;
    r = nrf_rx_read(got, &pipe);
    CHECK_EQ(r, 23);
    CHECK_EQ(pipe, 2);
    CHECK(memcmp(got, payload, 23) == 0);
    CHECK_EQ(nrf_rx_read(got, &pipe), 0);
    CHECK_EQ(rxf.regs[NRF_STATUS] & NRF_RX_DR, 0);

    /* Every attempt lost: MAX_RT after 16 attempts; the payload is flushed and the next one goes through. */
    fake_nrf_current = &tx;
    tx.outage = 1;
    nrf_tx_start(payload, 32);
    run_for_ms(5);
    CHECK_EQ(nrf_tx_poll(), NRF_TX_BUSY); /* 16 x (500 us + air) > 5 ms */
    run_for_ms(10);
    CHECK_EQ(nrf_tx_poll(), NRF_TX_FAILED);
    CHECK_EQ(tx.tx_count, 0);
    CHECK_EQ(tx.regs[NRF_STATUS] & NRF_MAX_RT, 0);
    CHECK_EQ(tx.failed, 1);
    CHECK_EQ(tx.attempts, 1 + 16);
    tx.outage = 0;
    nrf_tx_start(payload, 14);
    run_for_ms(1);
    CHECK_EQ(nrf_tx_poll(), NRF_TX_SENT);

    /* PRX: invalid width -> flushed and reported; packets on pipe 1 and 2 in order. */
    fake_nrf_current = &rxf;
    CHECK_EQ(nrf_rx_read(got, &pipe), 14);
    fake_nrf_inject(&rxf, 1, payload, 33);
    fake_nrf_inject(&rxf, 1, payload, 5);
    CHECK_EQ(nrf_rx_read(got, &pipe), NRF_RX_BAD);
    CHECK_EQ(rxf.rx_count, 0); /* FLUSH_RX dropped the good one behind it too, as the chip does */
    fake_nrf_inject(&rxf, 1, payload, 8);
    fake_nrf_inject(&rxf, 2, payload + 1, 9);
    CHECK_EQ(nrf_rx_read(got, &pipe), 8);
    CHECK_EQ(pipe, 1);
    CHECK_EQ(nrf_rx_read(got, &pipe), 9);
    CHECK_EQ(pipe, 2);
    CHECK(memcmp(got, payload + 1, 9) == 0);
    CHECK_EQ(tx.spi_errors + rxf.spi_errors, 0);

    /* The original nRF24L01: FEATURE/DYNPD only after ACTIVATE. */
    {
        fake_nrf_init(&old, 3);
        old.original_chip = 1;
        fake_nrf_current = &old;
        CHECK_EQ(nrf_init_ptx(&c), 0);
        CHECK_EQ(old.activated, 1);
        CHECK_EQ(old.regs[NRF_FEATURE], NRF_EN_DPL);
        CHECK_EQ(old.regs[NRF_DYNPD], 0x01);
        CHECK_EQ(old.spi_errors, 0);
    }
    /* No chip (MISO floating high, or low): init says so. */
    fake_nrf_current = NULL;
    fake_spi_idle = 0xFF;
    CHECK_EQ(nrf_init_ptx(&c), 1);
    fake_spi_idle = 0x00;
    CHECK_EQ(nrf_init_prx(&c), 1);
    printf("  nrf24l01: PTX/PRX config, send, retries exhausted, bad width, pipes, ACTIVATE, absent chip ok\n");
}

/* ------------------------------------------------------------------------------------------------ system */

typedef struct {
    fake_i2c_bus_t bus;
    fake_lsm6_t lsm;
    fake_l3g_t l3g;
    uint8_t use_l3g;
    fake_nrf_t nrf;
    node_t node;
} sim_node_t;

typedef struct {
    uint8_t type;
    uint8_t body[64];
    uint8_t len;
} frame_t;

/* Independent of the Python decoder: split at 0x00, COBS-decode, check the CRC. */
static unsigned split_frames(const uint8_t *s, uint32_t n, frame_t *out, unsigned cap)
{
    uint32_t i = 0, start = 0;
    unsigned nf = 0;
    for (i = 0; i < n; i++) {
        if (s[i] == 0) {
            uint8_t raw[80];
            uint16_t d;
            CHECK(i - start <= 64 && i > start);
            d = proto_cobs_decode(s + start, (uint16_t)(i - start), raw);
            CHECK(d != PROTO_COBS_ERROR && d >= 3);
            CHECK_EQ(proto_crc16(raw, (uint16_t)(d - 2)), proto_get_u16(raw + d - 2));
            CHECK(nf < cap);
            out[nf].type = raw[0];
            out[nf].len = (uint8_t)(d - 3);
            memcpy(out[nf].body, raw + 1, out[nf].len);
            nf++;
            start = i + 1;
        }
    }
    CHECK_EQ(start, n); /* stream ends on a delimiter */
    return nf;
}

static void node_params(node_params_t *p, uint8_t id, uint8_t accel)
{
    memset(p, 0, sizeof *p);
    p->node_id = id;
    p->gyro_fs_dps = 2000;
    p->odr_hz = accel == IMU_ACCEL_EVERY ? 416 : 1660; /* IMU packets of 2 samples: a lower rate */
    p->accel = accel;
    p->accel_fs_g = 16;
    p->reset_count = (uint16_t)(10 + id);
    p->reset_cause = 0x02;
    p->radio = radio_cfg(id, id);
}

static void sim_node_setup(sim_node_t *s, uint8_t id, uint8_t use_l3g, uint8_t accel, double odr_error, fake_nrf_t *peer,
                           uint32_t seed)
{
    node_params_t p;
    memset(s, 0, sizeof *s);
    s->use_l3g = use_l3g;
    if (use_l3g) fake_l3g_init(&s->l3g, &s->bus, IMU_ADDR_SA0_HIGH, odr_error);
    else fake_lsm6_init(&s->lsm, &s->bus, IMU_ADDR_SA0_HIGH, odr_error);
    fake_nrf_init(&s->nrf, seed);
    s->nrf.peer = peer;
    s->nrf.first_try_loss = 0.24; /* docs/protocol.md section 4: first-attempt collision probability */
    node_params(&p, id, accel);
    fake_i2c_current = &s->bus;
    fake_nrf_current = &s->nrf;
    node_init(&s->node, &p);
}

static double sample_time_ns(const sim_node_t *s, uint32_t k)
{
    return s->use_l3g ? fake_l3g_sample_time_ns(&s->l3g, k) : fake_lsm6_sample_time_ns(&s->lsm, k);
}

typedef struct {
    double t_start_s, t_end_s; /* outage of a node's link */
    int node;
} outage_t;

typedef struct {
    const char *name;
    double seconds;
    uint32_t baud;
    const outage_t *outages;
    unsigned n_outages;
    int expect_serial_drops;
    uint8_t accel_left; /* left node: IMU_ACCEL_OFF (GYRO), _EVERY (IMU packets, 416 Hz), _DEC3 (GYRO_ACCEL) */
} scenario_t;

static uint8_t stream[4u << 20];
static frame_t frames[40000];

static void run_system(const scenario_t *sc)
{
    sim_node_t *nodes = calloc(2, sizeof(sim_node_t));
    fake_nrf_t rxf;
    rx_t rx;
    fake_serial_t ser;
    nrf_config_t rc = radio_cfg(0, 0);
    unsigned nf, i, n;
    uint64_t end_ns;
    /* per node checks */
    long next_seq[2] = {0, 0}, last_k[2] = {-1, -1};
    unsigned gyro_pkts[2] = {0, 0}, status_pkts[2] = {0, 0}, gaps[2] = {0, 0};
    uint16_t last_tx_failures[2] = {0, 0}, last_overflows[2] = {0, 0};
    double err_sum[2] = {0, 0}, err_sq[2] = {0, 0}, err_max[2] = {0, 0};
    unsigned err_n[2] = {0, 0};
    unsigned jumps[2] = {0, 0}, lost_since_gyro[2] = {0, 0};
    double steady_err[2][8000];
    unsigned steady_n[2] = {0, 0};
    unsigned rx_status = 0, accel_pkts = 0;
    uint32_t last_uptime = 0;
    uint16_t last_serial_drops = 0;
    long rx_lat_max = 0;

    fake_reset_world();
    fake_micros_base = 0xFFFFFFFFu - 1500000u; /* micros() wraps 1.5 s into the run */
    CHECK(nodes != NULL);
    fake_nrf_init(&rxf, 99);
    fake_serial_init(&ser, stream, sizeof stream, UART_TX_RING, sc->baud);
    fake_nrf_current = &rxf;
    fake_serial_current = &ser;
    rx_init(&rx, &rc);
    CHECK(rx.radio_ok);
    sim_node_setup(&nodes[0], 0, 0, sc->accel_left, +0.012, &rxf, 11); /* left: LSM6DS33, 1.2 % fast */
    sim_node_setup(&nodes[1], 1, 1, 0, -0.008, &rxf, 12);              /* right: L3GD20H, 0.8 % slow */
    CHECK(nodes[0].node.sensor_ok && nodes[1].node.sensor_ok);
    CHECK(nodes[0].node.radio_ok && nodes[1].node.radio_ok);

    end_ns = fake_now_ns + (uint64_t)(sc->seconds * 1e9);
    while (fake_now_ns < end_ns) {
        double t_s = (double)fake_now_ns / 1e9;
        for (n = 0; n < 2; n++) {
            uint8_t out = 0;
            for (i = 0; i < sc->n_outages; i++) {
                if (sc->outages[i].node == (int)n && t_s >= sc->outages[i].t_start_s && t_s < sc->outages[i].t_end_s) out = 1;
            }
            nodes[n].nrf.outage = out;
            fake_i2c_current = &nodes[n].bus;
            fake_nrf_current = &nodes[n].nrf;
            node_poll(&nodes[n].node);
        }
        fake_i2c_current = NULL;
        fake_nrf_current = &rxf;
        rx_step(&rx);
    }
    /* let the last ones through */
    fake_advance_ns(3000000u);
    fake_nrf_current = &rxf;
    rx_step(&rx);
    rx_step(&rx);

    nf = split_frames(ser.buf, ser.len, frames, sizeof frames / sizeof frames[0]);
    CHECK(nf > 100);
    for (i = 0; i < nf; i++) {
        const frame_t *fr = &frames[i];
        if (fr->type == FRAME_RECEIVER_STATUS) {
            uint32_t up = proto_get_u32(fr->body);
            CHECK_EQ(fr->len, FRAME_RECEIVER_STATUS_BODY_LEN);
            CHECK(up >= last_uptime + 990 || rx_status == 0);
            last_uptime = up;
            CHECK(proto_get_u32(fr->body + 4) <= rx.packets_rx);
            CHECK(proto_get_u16(fr->body + 10) >= last_serial_drops);
            last_serial_drops = proto_get_u16(fr->body + 10);
            CHECK_EQ(proto_get_u16(fr->body + 12), 0); /* bad packets */
            CHECK_EQ(fr->body[14], FW_VERSION);
            CHECK_EQ(fr->body[15], 76);
            rx_status++;
            continue;
        }
        CHECK_EQ(fr->type, FRAME_RADIO);
        {
            uint32_t rx_t_us = proto_get_u32(fr->body);
            const uint8_t *p = fr->body + 4;
            uint8_t plen = (uint8_t)(fr->len - 4);
            uint8_t node = p[0] & 0x0F, type = (p[0] >> 4) & 3;
            uint16_t seq = proto_get_u16(p + 1);
            uint32_t t_us = proto_get_u32(p + 3);
            CHECK_EQ(proto_packet_check(p, plen), PKT_OK);
            CHECK(node < 2);
            if ((long)seq != next_seq[node]) {
                CHECK(seq > next_seq[node]); /* no reordering, no duplicates */
                gaps[node] += (unsigned)(seq - next_seq[node]);
                lost_since_gyro[node] += (unsigned)(seq - next_seq[node]);
            }
            next_seq[node] = (long)seq + 1;
            if (type == PKT_STATUS) {
                CHECK_EQ(plen, PKT_STATUS_LEN);
                CHECK_EQ(proto_get_u16(p + 8), 3700);          /* battery */
                CHECK_EQ(proto_get_u16(p + 10), 10 + node);    /* reset count */
                CHECK_EQ(p[12], 0x02);                         /* reset cause */
                CHECK_EQ(p[13], node == 0 ? IMU_WHO_LSM6DS33 : IMU_WHO_L3GD20H);
                CHECK(proto_get_u16(p + 14) >= last_tx_failures[node]);
                last_tx_failures[node] = proto_get_u16(p + 14);
                last_overflows[node] = proto_get_u16(p + 16);
                CHECK_EQ(p[18], FW_VERSION);
                status_pkts[node]++;
            } else {
                int16_t w[12];
                long k;
                unsigned s;
                double true_ns, e;
                uint32_t true_us;
                uint8_t mode = node == 0 ? sc->accel_left : IMU_ACCEL_OFF;
                uint8_t imu_pkt = mode == IMU_ACCEL_EVERY, ga_pkt = mode == IMU_ACCEL_DEC3;
                unsigned batch = imu_pkt ? 2u : (ga_pkt ? 3u : 4u), wps = imu_pkt ? 6u : 3u;
                double dt_nom_us = node == 1 ? 1e6 / 800.0 : (imu_pkt ? 1e6 / 416.0 : 1e6 / 1660.0);
                CHECK_EQ(type, imu_pkt ? PKT_IMU : (ga_pkt ? PKT_GYRO_ACCEL : PKT_GYRO));
                CHECK_EQ(plen, 32);
                CHECK_EQ(p[7], node == 1 ? proto_cfg(GYRO_FS_2000, 0, ODR_800)
                                         : proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, imu_pkt ? ODR_416 : ODR_1660));
                words_from_bytes(p + 8, w, 12);
                if (ga_pkt) {
                    /* g0 a0 g1 g2: the accelerometer sample is sample k's, and k is a multiple of 3 (decimation) */
                    k = fake_imu_sample_of(w, 6);
                    CHECK(k >= 0 && k % 3 == 0);
                    CHECK_EQ(fake_imu_sample_of(w + 6, 3), (k + 1) & 0xFFFF);
                    CHECK_EQ(fake_imu_sample_of(w + 9, 3), (k + 2) & 0xFFFF);
                    accel_pkts++;
                } else {
                    k = fake_imu_sample_of(w, wps);
                    CHECK(k >= 0);
                    for (s = 1; s < batch; s++) CHECK_EQ(fake_imu_sample_of(w + wps * s, wps), (k + (long)s) & 0xFFFF);
                }
                if (last_k[node] >= 0 && k != last_k[node] + 1) {
                    /* samples missing: in packets lost on the air, or where the sensor FIFO overflowed */
                    if (k - last_k[node] - 1 > (long)batch * (long)lost_since_gyro[node]) {
                        CHECK(nodes[node].node.status.fifo_overflows > 0);
                        jumps[node]++;
                    }
                }
                lost_since_gyro[node] = 0;
                CHECK(k > last_k[node]);
                last_k[node] = k + (long)batch - 1;
                /* node timestamp vs the true time of its first sample */
                true_ns = sample_time_ns(&nodes[node], (uint32_t)k);
                true_us = fake_micros_base + (uint32_t)(uint64_t)(true_ns / 1000.0);
                e = (double)(int32_t)(t_us - true_us) - fmod(true_ns / 1000.0, 1.0);
                err_sum[node] += e;
                err_sq[node] += e * e;
                err_n[node]++;
                {
                    int steady = 1;
                    for (s = 0; s < sc->n_outages; s++) {
                        if (sc->outages[s].node == (int)node && true_ns / 1e9 > sc->outages[s].t_start_s - 0.1 &&
                            true_ns / 1e9 < sc->outages[s].t_end_s + 2.0) steady = 0;
                    }
                    if (true_ns > 0.5e9 && steady && steady_n[node] < 8000) steady_err[node][steady_n[node]++] = e;
                }
                /* receiver timestamp: after the last sample of the packet, within a few ms when no backlog */
                {
                    long lat = (long)(int32_t)(rx_t_us - t_us) - (long)((batch - 1) * dt_nom_us); /* from the last sample */
                    CHECK(lat > 0);
                    if (sc->n_outages == 0 && true_ns > 0.5e9 && lat > rx_lat_max) rx_lat_max = lat;
                }
                gyro_pkts[node]++;
            }
        }
    }
    for (n = 0; n < 2; n++) {
        double mean_all = err_sum[n] / err_n[n];
        double mean = 0, sq = 0;
        double dt_true_ns = nodes[n].use_l3g ? nodes[n].l3g.period_ns : nodes[n].lsm.period_ns;
        double dt_est_ns = nodes[n].node.ts.dt_q8 / 256.0 * 1000.0;
        CHECK(steady_n[n] > 100);
        for (i = 0; i < steady_n[n]; i++) mean += steady_err[n][i];
        mean /= steady_n[n];
        for (i = 0; i < steady_n[n]; i++) {
            double d = steady_err[n][i] - mean;
            sq += d * d;
            if (fabs(d) > err_max[n]) err_max[n] = fabs(d);
        }
        printf("    node %u: %u data + %u status packets, seq gaps %u (tx_failures %u), fifo overflows %u (sample jumps %u); t_us - true: "
               "offset %.1f us, jitter rms %.1f us, max %.1f us (%u steady packets; mean over all %.1f); dt %.3f us "
               "(true %.3f)\n",
               n, gyro_pkts[n], status_pkts[n], gaps[n], last_tx_failures[n], last_overflows[n], jumps[n], mean,
               sqrt(sq / steady_n[n]), err_max[n], steady_n[n], mean_all, dt_est_ns / 1000.0, dt_true_ns / 1000.0);
        CHECK(fabs(mean) < 30.0);
        CHECK(sqrt(sq / steady_n[n]) < 40.0);
        CHECK(err_max[n] < 150.0);
        CHECK(fabs(dt_est_ns - dt_true_ns) / dt_true_ns < 5e-4);
        {
            double down_s = 0; /* STATUS packets sent during an outage are lost like the others */
            for (i = 0; i < sc->n_outages; i++) {
                if (sc->outages[i].node == (int)n) down_s += sc->outages[i].t_end_s - sc->outages[i].t_start_s;
            }
            CHECK(status_pkts[n] + 1 >= (unsigned)(sc->seconds - down_s));
        }
        if (!sc->expect_serial_drops) {
            /* every packet the node lost after its retries shows as a gap, and nothing else does */
            CHECK_EQ(gaps[n], nodes[n].node.status.tx_failures);
            CHECK_EQ(last_tx_failures[n] <= nodes[n].node.status.tx_failures, 1);
        }
    }
    printf("    receiver: %u frames, %u RECEIVER_STATUS, packets_rx %u, serial_drops %u, rx_overflows %u, max "
           "latency %ld us\n",
           nf, rx_status, (unsigned)rx.packets_rx, rx.st.serial_drops + rx.queue_drops, rx.rx_overflows, rx_lat_max);
    CHECK(rx_status >= (unsigned)sc->seconds);
    if (sc->accel_left == IMU_ACCEL_DEC3) {
        /* the accelerometer at 1660 / 3 = 553 Hz: at least 200 Hz, however many packets the outages took */
        printf("    accelerometer: %u GYRO_ACCEL packets, %.0f Hz\n", accel_pkts, accel_pkts / sc->seconds);
        CHECK(accel_pkts > (unsigned)(200.0 * sc->seconds));
    }
    CHECK_EQ(rx.st.bad_packets, 0);
    CHECK_EQ(rx.packets_rx, rxf.delivered);
    CHECK_EQ(rx.packets_rx - rx.st.serial_drops - rx.queue_drops, nf - rx_status);
    if (sc->expect_serial_drops) {
        CHECK(rx.st.serial_drops + rx.queue_drops > 100);
        /* every drop is a sequence gap, except drops after a node's last delivered packet (the end of the run) */
        CHECK(gaps[0] + gaps[1] <= (unsigned)(rx.st.serial_drops + rx.queue_drops));
        CHECK(rx.st.serial_drops + rx.queue_drops <= gaps[0] + gaps[1] + 8u);
    } else {
        CHECK_EQ(rx.st.serial_drops + rx.queue_drops, 0);
        if (sc->n_outages == 0) CHECK(rx_lat_max < 8000);
    }
    for (n = 0; n < 2; n++) {
        int had_outage = 0;
        for (i = 0; i < sc->n_outages; i++) had_outage |= sc->outages[i].node == (int)n;
        if (had_outage) {
            CHECK(nodes[n].node.status.tx_failures > 10);
            CHECK(nodes[n].node.status.fifo_overflows >= 1);
            CHECK(jumps[n] >= 1 && jumps[n] <= nodes[n].node.status.fifo_overflows);
        } else if (!sc->expect_serial_drops) {
            CHECK_EQ(nodes[n].node.status.tx_failures, 0);
            CHECK_EQ(nodes[n].node.status.fifo_overflows, 0);
            CHECK_EQ(jumps[n], 0);
        }
        CHECK_EQ(nodes[n].nrf.spi_errors, 0);
        CHECK_EQ(nodes[n].use_l3g ? nodes[n].l3g.config_errors : nodes[n].lsm.config_errors, 0);
    }
    CHECK_EQ(rxf.spi_errors, 0);
    free(nodes);
    printf("  system \"%s\" ok\n", sc->name);
}

static void test_receiver_bad_packets(void)
{
    fake_nrf_t rxf;
    rx_t rx;
    fake_serial_t ser;
    nrf_config_t rc = radio_cfg(0, 0);
    uint8_t pkt[40];
    proto_header_t h = {PKT_GYRO, 0, 5, 1000, 0x84};
    int16_t g[4][3] = {{1, 2, 3}, {4, 5, 6}, {7, 8, 9}, {10, 11, 12}};
    uint8_t len;
    unsigned nf;
    fake_reset_world();
    fake_nrf_init(&rxf, 5);
    fake_serial_init(&ser, stream, sizeof stream, 512, 1000000);
    fake_nrf_current = &rxf;
    fake_serial_current = &ser;
    rx_init(&rx, &rc);
    len = proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, 4);
    fake_nrf_inject(&rxf, 1, pkt, 33); /* width > 32: flushed */
    rx_step(&rx);
    pkt[0] = (uint8_t)((2u << 6) | 0); /* version 2 */
    fake_nrf_inject(&rxf, 1, pkt, len);
    pkt[0] = (uint8_t)((1u << 6) | (3u << 4)); /* GYRO_ACCEL of 14 bytes: too short for its accelerometer */
    fake_nrf_inject(&rxf, 1, pkt, 14);
    pkt[0] = (uint8_t)(1u << 6);
    fake_nrf_inject(&rxf, 1, pkt, 15); /* GYRO of 7 bytes payload */
    rx_step(&rx);
    pkt[7] = 0x86; /* gyro fs code 6 */
    fake_nrf_inject(&rxf, 2, pkt, len);
    pkt[7] = 0x84;
    fake_nrf_inject(&rxf, 2, pkt, len); /* good */
    rx_step(&rx);
    CHECK_EQ(rx.st.bad_packets, 5);
    CHECK_EQ(rx.packets_rx, 6);
    CHECK_EQ(rx.rx_overflows, 1); /* the second batch filled all three slots */
    CHECK_EQ(rx.frames_out, 1);
    nf = split_frames(ser.buf, ser.len, frames, 16);
    CHECK_EQ(nf, 1);
    CHECK_EQ(frames[0].type, FRAME_RADIO);
    CHECK_EQ(frames[0].len, 4 + len);
    CHECK(memcmp(frames[0].body + 4, pkt, len) == 0);
    CHECK_EQ((int32_t)(hal_micros() - proto_get_u32(frames[0].body)) < 1000, 1);
    /* RX FIFO full when read: counted */
    fake_nrf_inject(&rxf, 1, pkt, len);
    fake_nrf_inject(&rxf, 1, pkt, len);
    fake_nrf_inject(&rxf, 1, pkt, len);
    rx_step(&rx);
    CHECK_EQ(rx.rx_overflows, 2);
    CHECK_EQ(rx.frames_out, 4);
    /* a status frame a second later carries the counters */
    hal_delay_ms(1001);
    rx_step(&rx);
    nf = split_frames(ser.buf, ser.len, frames, 16);
    CHECK_EQ(nf, 5);
    CHECK_EQ(frames[4].type, FRAME_RECEIVER_STATUS);
    CHECK(proto_get_u32(frames[4].body) >= 1000 && proto_get_u32(frames[4].body) < 1200);
    CHECK_EQ(proto_get_u32(frames[4].body + 4), 9);
    CHECK_EQ(proto_get_u16(frames[4].body + 8), 2);
    CHECK_EQ(proto_get_u16(frames[4].body + 12), 5);
    /* the radio lost its configuration (brown-out): noticed at the next status, set up again */
    rxf.regs[NRF_CONFIG] = 0x08;
    hal_delay_ms(1000);
    rx_step(&rx);
    CHECK_EQ(rx.radio_reinits, 1);
    CHECK_EQ(rxf.regs[NRF_CONFIG], NRF_PRX_CONFIG);
    /* GYRO_ACCEL packets (every length) are forwarded unchanged */
    {
        static const int16_t a[3] = {-2000, 32767, -32768};
        uint8_t n, before = (uint8_t)rx.frames_out;
        for (n = 1; n <= PKT_GYRO_ACCEL_MAX_SAMPLES; n++) {
            h.seq = (uint16_t)(100 + n);
            len = proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, a, n);
            CHECK_EQ(len, 14 + 6 * n);
            CHECK_EQ(pkt[0], (1u << 6) | (3u << 4));
            fake_nrf_inject(&rxf, 1, pkt, len);
            rx_step(&rx);
            CHECK_EQ(rx.frames_out, before + n);
            nf = split_frames(ser.buf, ser.len, frames, 16);
            CHECK_EQ(frames[nf - 1].type, FRAME_RADIO);
            CHECK_EQ(frames[nf - 1].len, 4 + len);
            CHECK(memcmp(frames[nf - 1].body + 4, pkt, len) == 0);
        }
        CHECK_EQ(rx.st.bad_packets, 5);
    }
    CHECK_EQ(rxf.spi_errors, 0);
    printf("  receiver: bad packets counted and dropped, rx overflow, status counters, radio re-init, GYRO_ACCEL "
           "forwarded ok\n");
}

int main(void)
{
    static const outage_t outages[2] = {{1.0, 2.6, 0}, {3.0, 3.3, 1}};
    static const scenario_t normal = {"two nodes (left GYRO_ACCEL), 24 % first-try loss, micros wrap", 4.0, 1000000,
                                      NULL, 0, 0, IMU_ACCEL_DEC3};
    static const scenario_t outage = {"link outages 1.6 s left / 0.3 s right", 6.0, 1000000, outages, 2, 0,
                                      IMU_ACCEL_DEC3};
    static const scenario_t slow = {"receiver UART at 115200 (too slow)", 2.0, 115200, NULL, 0, 1, IMU_ACCEL_DEC3};
    static const scenario_t gyro = {"left node gyro only (GYRO packets)", 2.0, 1000000, NULL, 0, 0, IMU_ACCEL_OFF};
    static const scenario_t imu = {"left node with accelerometer on every sample (IMU packets, 416 Hz)", 3.0, 1000000,
                                   NULL, 0, 0, IMU_ACCEL_EVERY};
    printf("test_drivers:\n");
    test_lsm6ds33();
    test_l3gd20h();
    test_nrf24();
    test_receiver_bad_packets();
    run_system(&normal);
    run_system(&outage);
    run_system(&slow);
    run_system(&gyro);
    run_system(&imu);
    printf("test_drivers: all ok\n");
    return 0;
}
