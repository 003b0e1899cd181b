/*
 * simavr test harness for a wheel-node image: runs build/wheel_node_left.elf on a simulated ATmega328P with
 *  - the register-level LSM6DS33 fake (tests/host/fake_lsm6ds33.c) on the TWI bus at 0x6B, producing samples
 *    at 1.66 kHz x (1 + 0.9 %) from the simulated clock, bridged from simavr's TWI messages;
 *  - a fake nRF24L01+ on the SPI pins, whose packets go over the fake air to a PRX fake set up by the real
 *    drivers/nrf24.c (24 % of first attempts lost, so the auto-retransmit path runs);
 *  - the battery divider's pin (ADC0) at a fixed voltage;
 *  - an external reset half-way, to see the reset counter in EEPROM go up.
 * Usage: sim_node FIRMWARE.elf OUTDIR SIM_SECONDS PIN_MV
 * Writes OUTDIR/node_radio.txt:
 *   packet SEQ DELIVERED_NS HEX     every packet the PRX received
 *   imurun FIRST_NS PERIOD_NS       the sensor's FIFO (re)started: sample k of this run is at FIRST + k PERIOD
 *   reset AT_NS                     the harness pulled RESET
 *   summary KEY VALUE
 * and OUTDIR/node_debug.txt (the debug UART text).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_adc.h"
#include "sim_avr.h"
#include "sim_cycle_timers.h"

#include "config.h"
#include "fake_hal.h"
#include "fake_imu.h"
#include "fake_nrf24.h"
#include "nrf24.h"
#include "protocol.h"
#include "simavr_glue.h"

#define TICK_CYCLES 80

static fake_nrf_t node_radio, prx;
static fake_i2c_bus_t bus;
static fake_lsm6_t imu;
static FILE *log_f;
static double last_first_ns = -1;

/* ---- TWI (I2C) master model. simavr 1.6's own TWI master reports wrong status codes (0x28 after SLA+W) and
 * does not clear TWINT reliably, so the harness takes over the TWI registers (TWCR, TWDR, TWSR write handlers)
 * and models the master by the datasheet (ATmega328P section 21): an action starts when TWINT is written 1,
 * completes after its SCL periods (START 1, byte 9; SCL = F_CPU / (16 + 2 TWBR 4^TWPS)), then TWSR holds the
 * status code and TWINT is set. The slave is the LSM6DS33 fake at 0x6B: writes are collected and handed over at
 * the repeated START or STOP, reads come from it byte by byte. */
#define TWBR_A 0xB8
#define TWSR_A 0xB9
#define TWDR_A 0xBB
#define TWCR_A 0xBC
#define B_TWINT 0x80u
#define B_TWEA 0x40u
#define B_TWSTA 0x20u
#define B_TWSTO 0x10u
#define B_TWEN 0x04u

enum { TWI_ACT_START = 1, TWI_ACT_BYTE = 2 };
static uint8_t twi_action, twi_started, twi_expect_sla, twi_selected, twi_reading;
static uint8_t twi_wbuf[64];
static uint8_t twi_wlen;
static uint32_t twi_transactions, twi_bytes;

static void twi_flush_writes(void)
{
    if (twi_selected && !twi_reading && twi_wlen) {
        imu.dev.write(imu.dev.ctx, twi_wbuf, twi_wlen);
    }
    twi_wlen = 0;
}

static uint32_t twi_scl_cycles(void)
{
    uint8_t tws = glue_avr->data[TWSR_A] & 3u;
    return 16u + 2u * glue_avr->data[TWBR_A] * (1u << (2u * tws));
}

static avr_cycle_count_t twi_done(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    uint8_t status = 0xF8;
    (void)when;
    (void)param;
    glue_sync_clock();
    if (twi_action == TWI_ACT_START) {
        status = twi_started ? 0x10 : 0x08;
        twi_flush_writes(); /* repeated start: the register address is set */
        twi_started = 1;
        twi_expect_sla = 1;
        twi_selected = 0;
    } else if (twi_action == TWI_ACT_BYTE) {
        twi_bytes++;
        if (twi_expect_sla) {
            uint8_t sla = a->data[TWDR_A];
            twi_expect_sla = 0;
            twi_reading = sla & 1u;
            twi_selected = (uint8_t)((sla >> 1) == imu.dev.addr);
            if (twi_selected) twi_transactions++;
            status = twi_reading ? (twi_selected ? 0x40 : 0x48) : (twi_selected ? 0x18 : 0x20);
        } else if (!twi_reading) {
            if (twi_selected && twi_wlen < sizeof twi_wbuf) twi_wbuf[twi_wlen++] = a->data[TWDR_A];
            status = twi_selected ? 0x28 : 0x30;
        } else {
            uint8_t b = 0xFF;
            if (twi_selected) imu.dev.read(imu.dev.ctx, &b, 1);
            a->data[TWDR_A] = b;
            status = (a->data[TWCR_A] & B_TWEA) ? 0x50 : 0x58;
        }
    }
    twi_action = 0;
    a->data[TWSR_A] = (uint8_t)(status | (a->data[TWSR_A] & 3u));
    a->data[TWCR_A] |= B_TWINT;
    return 0;
}

static void twcr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    uint8_t old = a->data[TWCR_A];
    (void)addr;
    (void)param;
    /* TWINT: cleared by writing one, otherwise kept */
    a->data[TWCR_A] = (uint8_t)((v & (uint8_t)~B_TWINT) | ((v & B_TWINT) ? 0u : (old & B_TWINT)));
    if (!(v & B_TWEN) || !(v & B_TWINT)) return;
    glue_sync_clock();
    if (v & B_TWSTO) {
        twi_flush_writes();
        twi_started = 0;
        twi_selected = 0;
        a->data[TWCR_A] &= (uint8_t)~B_TWSTO; /* cleared when the STOP is on the bus */
        a->data[TWSR_A] = (uint8_t)(0xF8 | (a->data[TWSR_A] & 3u));
        if (!(v & B_TWSTA)) return;
    }
    twi_action = (v & B_TWSTA) ? TWI_ACT_START : TWI_ACT_BYTE;
    avr_cycle_timer_register(a, twi_action == TWI_ACT_START ? twi_scl_cycles() : 9u * twi_scl_cycles(), twi_done,
                             NULL);
}

static void twdr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    a->data[addr] = v;
}

static void twsr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    a->data[addr] = (uint8_t)((a->data[addr] & 0xF8u) | (v & 3u)); /* only the prescaler bits are writable */
}

static void twi_take_over(void)
{
    glue_avr->io[AVR_DATA_TO_IO(TWCR_A)].w.c = twcr_write;
    glue_avr->io[AVR_DATA_TO_IO(TWDR_A)].w.c = twdr_write;
    glue_avr->io[AVR_DATA_TO_IO(TWDR_A)].r.c = NULL;
    glue_avr->io[AVR_DATA_TO_IO(TWSR_A)].w.c = twsr_write;
    glue_avr->data[TWSR_A] = 0xF8;
}

static void on_receive(struct fake_nrf *r, const uint8_t *p, uint8_t len, void *ctx)
{
    uint8_t i;
    (void)r;
    (void)ctx;
    fprintf(log_f, "packet %u %llu ", proto_get_u16(p + 1), (unsigned long long)fake_now_ns);
    for (i = 0; i < len; i++) fprintf(log_f, "%02x", p[i]);
    fprintf(log_f, "\n");
}

static avr_cycle_count_t tick_cb(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    glue_sync_clock();
    prx.rx_count = 0; /* the gateway's receiver keeps its RX FIFO empty (logged by on_receive) */
    if (imu.running && imu.first_sample_ns != last_first_ns) {
        last_first_ns = imu.first_sample_ns;
        fprintf(log_f, "imurun %.3f %.6f\n", imu.first_sample_ns, imu.period_ns);
    }
    return when + TICK_CYCLES;
}

int main(int argc, char **argv)
{
    char path[1024];
    static uint8_t uart[1 << 20];
    size_t uart_len = 0;
    double seconds;
    uint32_t pin_mv;
    nrf_config_t c;
    FILE *f;
    if (argc != 5) {
        fprintf(stderr, "usage: %s FIRMWARE.elf OUTDIR SIM_SECONDS PIN_MV\n", argv[0]);
        return 2;
    }
    seconds = atof(argv[3]);
    pin_mv = (uint32_t)atoi(argv[4]);
    glue_load(argv[1]);
    snprintf(path, sizeof path, "%s/node_radio.txt", argv[2]);
    log_f = fopen(path, "w");
    if (!log_f) {
        perror(path);
        return 1;
    }

    fake_reset_world();
    fake_bus_timing = 0;
    fake_lsm6_init(&imu, &bus, 0x6B, 0.009);
    fake_nrf_init(&node_radio, 5);
    fake_nrf_init(&prx, 6);
    node_radio.peer = &prx;
    node_radio.first_try_loss = 0.24;
    prx.on_receive = on_receive;
    /* the gateway's receiver, set up with the same build-time radio options by the host-compiled driver */
    c.channel = NRF_CHANNEL;
    c.addr[0] = (uint8_t)NRF_ADDR_NODE0_LSB;
    c.addr[1] = (uint8_t)(NRF_ADDR_BASE);
    c.addr[2] = (uint8_t)(NRF_ADDR_BASE >> 8);
    c.addr[3] = (uint8_t)(NRF_ADDR_BASE >> 16);
    c.addr[4] = (uint8_t)(NRF_ADDR_BASE >> 24);
    c.rx_pipes = NRF_NODES;
    c.ard = 0;
    c.arc = 0;
    fake_nrf_current = &prx;
    if (nrf_init_prx(&c) != 0) {
        fprintf(stderr, "receiver fake setup failed\n");
        return 1;
    }
    fake_nrf_current = NULL;

    glue_capture_uart(uart, sizeof uart, &uart_len);
    glue_attach_nrf(&node_radio);
    twi_take_over();
    avr_raise_irq(avr_io_getirq(glue_avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0), pin_mv);
    avr_cycle_timer_register(glue_avr, TICK_CYCLES, tick_cb, NULL);

    if (glue_run_until((uint64_t)(seconds * 0.5 * GLUE_F_HZ))) return 1;
    fprintf(log_f, "reset %llu\n", (unsigned long long)glue_now_ns());
    avr_reset(glue_avr); /* EEPROM, the radio and the sensor keep their state, as on the board */
    twi_take_over();
    twi_action = twi_started = twi_selected = 0;
    avr_cycle_timer_register(glue_avr, TICK_CYCLES, tick_cb, NULL); /* avr_reset dropped the cycle timers */
    avr_raise_irq(avr_io_getirq(glue_avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0), pin_mv);
    if (glue_run_until((uint64_t)(seconds * GLUE_F_HZ))) return 1;

    fprintf(log_f, "summary batt_ratio %.6f\n", (double)(BATT_R_TOP_OHM + BATT_R_BOTTOM_OHM) / (double)BATT_R_BOTTOM_OHM);
    fprintf(log_f, "summary seconds %.3f\nsummary pin_mv %u\nsummary delivered %u\nsummary attempts %u\n"
                   "summary failed_attempt_series %u\nsummary twi_transactions %u\nsummary imu_config_errors %u\n"
                   "summary radio_spi_errors %u\n",
            seconds, pin_mv, prx.delivered, node_radio.attempts, node_radio.failed, twi_transactions,
            imu.config_errors, node_radio.spi_errors);
    fclose(log_f);
    snprintf(path, sizeof path, "%s/node_debug.txt", argv[2]);
    f = fopen(path, "wb");
    if (!f || fwrite(uart, 1, uart_len, f) != uart_len) {
        perror(path);
        return 1;
    }
    fclose(f);
    printf("sim_node: %.1f simulated s, %u packets received, %u I2C transactions, %zu debug bytes\n", seconds,
           prx.delivered, twi_transactions, uart_len);
    return 0;
}
