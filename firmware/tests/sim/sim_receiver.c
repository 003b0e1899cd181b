/*
 * simavr test harness for the receiver image: runs build/receiver.elf on a simulated ATmega328P at 16 MHz, with
 * a register-level nRF24L01+ (tests/host/fake_nrf24.c) on the SPI bus (MOSI/MISO through simavr's SPI IRQs,
 * CSN on PB2, CE on PB1), and two simulated wheel nodes whose own fake radios (configured by the real
 * drivers/nrf24.c, compiled for the host) transmit to it over a fake air: packets at the wheel nodes' real rate
 * (GYRO_ACCEL, 3 gyro samples and one accelerometer sample each at 1660 Hz: 553 packets/s a node, 1107 together;
 * node 1 sends every twentieth packet as a 4-sample GYRO packet, as firmware 1 did), 31 % of first attempts lost
 * (collisions, docs/protocol.md section 4) and retried after ARD, no ACK while the receiver's RX FIFO is full,
 * deliberate sequence gaps, STATUS packets each second.
 * The UART output is captured byte by byte. Time is simulated (bounded by SIM_SECONDS), not wall time.
 *
 * Usage: sim_receiver FIRMWARE.elf OUTDIR SIM_SECONDS SEED
 * Writes OUTDIR/uart.bin (the serial stream) and OUTDIR/injected.txt:
 *   packet NODE SEQ DELIVERED_NS HEX   a packet that reached the receiver's RX FIFO, at that simulated time
 *   gap NODE COUNT                     COUNT sequence numbers skipped on purpose before NODE's next packet
 *   failed NODE SEQ                    a packet its node gave up on after 15 retries (should never happen)
 *   summary KEY VALUE                  totals
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "sim_avr.h"
#include "sim_cycle_timers.h"

#include "simavr_glue.h"

#include "config.h"
#include "fake_hal.h"
#include "fake_nrf24.h"
#include "nrf24.h"
#include "protocol.h"

#define TICK_CYCLES 80 /* 5 us: how often the simulated nodes and the fake radios' clock advance */
#define QLEN 16

static fake_nrf_t rx_radio;
static uint8_t *uart_buf;
static size_t uart_len, uart_cap;
static FILE *log_f;
static uint64_t rng = 88172645463325252ull;

static uint32_t rnd(void)
{
    rng ^= rng << 13;
    rng ^= rng >> 7;
    rng ^= rng << 17;
    return (uint32_t)(rng >> 16);
}

typedef struct {
    uint8_t id;
    fake_nrf_t radio;
    uint16_t seq;
    uint32_t clock_offset; /* node micros() = offset + simulated us */
    double dt_ns;          /* sample period */
    double next_sample_ns; /* first sample of the next packet */
    double next_status_ns;
    uint32_t packets;      /* built */
    uint8_t q[QLEN][PKT_MAX_LEN], qlen[QLEN], qhead, qcount;
    uint8_t in_flight;
    uint32_t failed, sent, gaps, gap_packets, max_queue;
    const uint32_t *gap_at; /* packet numbers after which COUNT sequence numbers are skipped */
    const uint8_t *gap_len;
    unsigned n_gaps;
} sim_node_t;

static sim_node_t nodes[2];

static void on_receive(struct fake_nrf *r, const uint8_t *p, uint8_t len, void *ctx)
{
    uint8_t i;
    (void)r;
    (void)ctx;
    fprintf(log_f, "packet %u %u %llu ", p[0] & 0x0Fu, proto_get_u16(p + 1), (unsigned long long)fake_now_ns);
    for (i = 0; i < len; i++) fprintf(log_f, "%02x", p[i]);
    fprintf(log_f, "\n");
}

/* ---- the simulated wheel nodes */

static void node_queue(sim_node_t *n, const uint8_t *pkt, uint8_t len)
{
    uint8_t slot;
    if (n->qcount == QLEN) {
        fprintf(stderr, "node %u: queue overflow (the receiver is not keeping up)\n", n->id);
        exit(1);
    }
    slot = (uint8_t)((n->qhead + n->qcount) % QLEN);
    memcpy(n->q[slot], pkt, len);
    n->qlen[slot] = len;
    n->qcount++;
    if (n->qcount > n->max_queue) n->max_queue = n->qcount;
}

static void node_step(sim_node_t *n, uint64_t now)
{
    uint8_t pkt[PKT_MAX_LEN];
    proto_header_t h;
    fake_nrf_current = &n->radio;
    for (;;) {
        /* the packet's last sample is in: the node sends it (after its FIFO read, ~150 us, with jitter) */
        int16_t g[4][3], a[3];
        unsigned i, w, ns = n->id == 1 && n->packets % 20 == 19 ? 4u : 3u;
        if ((double)now < n->next_sample_ns + (ns - 1) * n->dt_ns) break;
        for (i = 0; i < ns; i++) {
            for (w = 0; w < 3; w++) g[i][w] = (int16_t)(uint16_t)rnd();
        }
        for (w = 0; w < 3; w++) a[w] = (int16_t)(uint16_t)rnd();
        h.node = n->id;
        h.seq = n->seq;
        h.t_us = n->clock_offset + (uint32_t)(uint64_t)(n->next_sample_ns / 1000.0);
        h.cfg = proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, ODR_1660);
        if (ns == 4) {
            node_queue(n, pkt, proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, 4));
        } else {
            node_queue(n, pkt, proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, a, 3));
        }
        n->seq++;
        n->packets++;
        for (i = 0; i < n->n_gaps; i++) {
            if (n->gap_at[i] == n->packets) {
                n->seq = (uint16_t)(n->seq + n->gap_len[i]);
                n->gaps++;
                n->gap_packets += n->gap_len[i];
                fprintf(log_f, "gap %u %u\n", n->id, n->gap_len[i]);
            }
        }
        n->next_sample_ns += ns * n->dt_ns;
    }
    if ((double)now >= n->next_status_ns) {
        proto_node_status_t st = {3800, 5, 0x01, 0x69, 0, 0, FW_VERSION};
        h.node = n->id;
        h.seq = n->seq++;
        h.t_us = n->clock_offset + (uint32_t)(now / 1000u);
        h.cfg = proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, ODR_1660);
        st.tx_failures = (uint16_t)n->failed;
        node_queue(n, pkt, proto_pack_status(pkt, &h, &st));
        n->next_status_ns += 1e9;
    }
    if (n->in_flight) {
        uint8_t r = nrf_tx_poll();
        if (r == NRF_TX_SENT) {
            n->in_flight = 0;
            n->sent++;
        } else if (r == NRF_TX_FAILED) {
            n->in_flight = 0;
            n->failed++;
            fprintf(log_f, "failed %u %u\n", n->id, proto_get_u16(n->q[(n->qhead + QLEN - 1) % QLEN] + 1));
        }
    }
    if (!n->in_flight && n->qcount) {
        nrf_tx_start(n->q[n->qhead], n->qlen[n->qhead]);
        n->qhead = (uint8_t)((n->qhead + 1) % QLEN);
        n->qcount--;
        n->in_flight = 1;
    }
}

static uint64_t inject_from_ns, inject_until_ns;

static avr_cycle_count_t tick_cb(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    uint64_t now;
    unsigned i;
    (void)a;
    (void)param;
    glue_sync_clock();
    now = fake_now_ns;
    if (now >= inject_from_ns && now < inject_until_ns) {
        for (i = 0; i < 2; i++) node_step(&nodes[i], now);
    }
    return when + TICK_CYCLES;
}

static void node_setup(sim_node_t *n, uint8_t id, uint16_t seq0, uint32_t clock_offset, double phase_ns)
{
    nrf_config_t c;
    memset(n, 0, sizeof *n);
    n->id = id;
    n->seq = seq0;
    n->clock_offset = clock_offset;
    n->dt_ns = 1e9 / 1660.0;
    n->next_sample_ns = (double)inject_from_ns + phase_ns;
    n->next_status_ns = (double)inject_from_ns + 1e9 * 0.25 + phase_ns;
    fake_nrf_init(&n->radio, 1000u + id);
    n->radio.peer = &rx_radio;
    n->radio.first_try_loss = 0.31;
    c.channel = NRF_CHANNEL;
    c.addr[0] = (uint8_t)(NRF_ADDR_NODE0_LSB + id);
    c.addr[1] = (uint8_t)(NRF_ADDR_BASE);
    c.addr[2] = (uint8_t)(NRF_ADDR_BASE >> 8);
    c.addr[3] = (uint8_t)(NRF_ADDR_BASE >> 16);
    c.addr[4] = (uint8_t)(NRF_ADDR_BASE >> 24);
    c.rx_pipes = 1;
    c.ard = (uint8_t)id; /* left 250 us, right 500 us */
    c.arc = 15;
    fake_nrf_current = &n->radio;
    if (nrf_init_ptx(&c) != 0) {
        fprintf(stderr, "node %u: radio setup failed\n", id);
        exit(1);
    }
}

int main(int argc, char **argv)
{
    char path[1024];
    double seconds;
    uint64_t end_cycles;
    static const uint32_t gap_at0[2] = {200, 900};
    static const uint8_t gap_len0[2] = {3, 1};
    static const uint32_t gap_at1[3] = {150, 500, 1100};
    static const uint8_t gap_len1[3] = {1, 7, 2};
    if (argc != 5) {
        fprintf(stderr, "usage: %s FIRMWARE.elf OUTDIR SIM_SECONDS SEED\n", argv[0]);
        return 2;
    }
    seconds = atof(argv[3]);
    rng ^= strtoull(argv[4], NULL, 10) * 0x9E3779B97F4A7C15ull;
    glue_load(argv[1]);

    snprintf(path, sizeof path, "%s/injected.txt", argv[2]);
    log_f = fopen(path, "w");
    if (!log_f) {
        perror(path);
        return 1;
    }
    uart_cap = (size_t)(seconds * 120000.0) + 4096;
    uart_buf = malloc(uart_cap);

    /* the clock of the fake radios follows the simulated cycles; bus calls of the host driver take no time */
    fake_reset_world();
    fake_bus_timing = 0;
    fake_nrf_init(&rx_radio, 77u);
    rx_radio.on_receive = on_receive;
    inject_from_ns = 200000000ull; /* the firmware waits 100 ms for the radio's power-on reset, then sets it up */
    inject_until_ns = (uint64_t)((seconds - 0.05) * 1e9); /* the last frames leave the UART before the end */
    node_setup(&nodes[0], 0, 100, 0xFFFFFFFFu - 1000000u, 0.0);   /* node clock wraps 1 s into the run */
    node_setup(&nodes[1], 1, 65000, 0x12345678u, 1234567.0 / 10.0); /* seq wraps after ~540 packets */
    nodes[0].gap_at = gap_at0;
    nodes[0].gap_len = gap_len0;
    nodes[0].n_gaps = 2;
    nodes[1].gap_at = gap_at1;
    nodes[1].gap_len = gap_len1;
    nodes[1].n_gaps = 3;

    glue_capture_uart(uart_buf, uart_cap, &uart_len);
    glue_attach_nrf(&rx_radio);
    avr_cycle_timer_register(glue_avr, TICK_CYCLES, tick_cb, NULL);

    end_cycles = (uint64_t)(seconds * GLUE_F_HZ);
    if (glue_run_until(end_cycles)) {
        return 1;
    }
    fprintf(log_f, "summary seconds %.3f\n", seconds);
    fprintf(log_f, "summary uart_bytes %zu\n", uart_len);
    fprintf(log_f, "summary delivered %u\n", rx_radio.delivered);
    fprintf(log_f, "summary rx_fifo_full_naks %u\n", rx_radio.rx_lost_full);
    fprintf(log_f, "summary spi_errors %u\n", rx_radio.spi_errors);
    {
        unsigned i;
        for (i = 0; i < 2; i++) {
            sim_node_t *n = &nodes[i];
            fprintf(log_f, "summary node%u_sent %u\nsummary node%u_failed %u\nsummary node%u_attempts %u\n"
                           "summary node%u_queued %u\nsummary node%u_max_queue %u\n",
                    i, n->sent, i, n->failed, i, n->radio.attempts, i, n->qcount + n->in_flight, i, n->max_queue);
        }
    }
    fclose(log_f);
    snprintf(path, sizeof path, "%s/uart.bin", argv[2]);
    {
        FILE *f = fopen(path, "wb");
        if (!f || fwrite(uart_buf, 1, uart_len, f) != uart_len) {
            perror(path);
            return 1;
        }
        fclose(f);
    }
    printf("sim_receiver: %.1f simulated s, %u packets delivered to the radio, %zu UART bytes, %u NAKs on a full "
           "RX FIFO, node failures %u/%u\n",
           seconds, rx_radio.delivered, uart_len, rx_radio.rx_lost_full, nodes[0].failed, nodes[1].failed);
    return 0;
}
