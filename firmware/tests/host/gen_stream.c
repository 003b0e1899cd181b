/*
 * Host test (b), generator: a seeded, randomised receiver stream made by the C packing and framing
 * (common/protocol.c), with its inputs written alongside as text for check_stream.py, which decodes the stream
 * with the Rust decoder (inertial_gateway.speedcore.FrameDecoder) and compares value by value.
 *
 * Usage: gen_stream SEED NPACKETS OUT.bin OUT.txt
 *
 * Three nodes (0: LSM6DS33 1660 Hz with IMU and GYRO_ACCEL packets now and then, 1: L3GD20H 800 Hz, 15: 416 Hz
 * with GYRO_ACCEL packets mostly), GYRO packets of 1..4 samples, IMU of 1..2, GYRO_ACCEL of 1..3, STATUS now and then, RECEIVER_STATUS about once a second, random sequence gaps
 * (lost packets), monotonic receiver times, node and receiver clocks that wrap at 2^32 us, a sequence number that wraps at 2^16, extreme
 * sample values and every full-scale code. Text lines, in stream order:
 *   radio RX_T_US TYPE NODE SEQ T_US CFG N v1 v2 ...     (3N values for GYRO, 6N for IMU, 3N + 3 for GYRO_ACCEL:
 *                                                         gx0 gy0 gz0 ax0 ay0 az0 gx1 ...)
 *   status RX_T_US NODE SEQ T_US CFG battery reset_count reset_cause sensor_id tx_failures fifo_overflows fw
 *   rxstatus uptime_ms packets_rx rx_overflows serial_drops bad_packets fw_version channel
 *   lost NODE COUNT                                      (packets skipped before the next one of NODE)
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol.h"

static uint64_t rng_state;

static uint32_t rnd(void)
{
    /* splitmix64 */
    uint64_t z = (rng_state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return (uint32_t)((z ^ (z >> 31)) >> 32);
}

static uint32_t below(uint32_t n)
{
    return rnd() % n;
}

static int16_t sample_value(void)
{
    static const int16_t extremes[6] = {-32768, 32767, 0, -1, 1, -32767};
    if (below(20) == 0) {
        return extremes[below(6)];
    }
    return (int16_t)(uint16_t)rnd();
}

typedef struct {
    uint8_t id;
    uint8_t odr_code;
    double odr_hz;
    uint8_t l3g; /* L3GD20H: gyro fs 1, 2, 4 only; no accelerometer */
    uint8_t imu; /* sends IMU packets sometimes */
    uint8_t ga;  /* percentage of data packets that are GYRO_ACCEL */
    uint16_t seq;
    double t_true_us; /* true time of the next sample */
    uint32_t clock_offset;
    uint16_t reset_count;
    uint16_t tx_failures, fifo_overflows;
} gen_node_t;

int main(int argc, char **argv)
{
    FILE *fb, *ft;
    gen_node_t nodes[3] = {
        {0, ODR_1660, 1660.0, 0, 1, 30, 100, 0, 0xFFFFFFFFu - 2000000u, 7, 0, 0},
        {1, ODR_800, 800.0, 1, 0, 0, 65000, 0, 12345u, 3, 0, 0},
        {15, ODR_416, 416.0, 0, 1, 80, 0, 0, 0x80000000u, 0, 0, 0},
    };
    uint32_t rx_offset = 0xFFFFFFFFu - 500000u;
    double next_rx_status_us = 1000000.0;
    double last_arrival_us = 0; /* the receiver sees packets one after the other */
    uint32_t packets_rx = 0, npackets, k;
    unsigned i;
    if (argc != 5) {
        fprintf(stderr, "usage: %s SEED NPACKETS OUT.bin OUT.txt\n", argv[0]);
        return 2;
    }
    rng_state = strtoull(argv[1], NULL, 10);
    npackets = (uint32_t)strtoul(argv[2], NULL, 10);
    fb = fopen(argv[3], "wb");
    ft = fopen(argv[4], "w");
    if (!fb || !ft) {
        perror("open");
        return 1;
    }
    for (i = 0; i < 3; i++) {
        nodes[i].t_true_us = 1000.0 + 137.0 * i;
    }
    for (k = 0; k < npackets; k++) {
        /* the node whose next packet is due first */
        gen_node_t *nd = &nodes[0];
        uint8_t pkt[PKT_MAX_LEN], frame[FRAME_ENC_MAX], len, flen;
        proto_header_t h;
        uint32_t rx_t_us;
        double arrival_us;
        unsigned n, w, kind;
        int16_t s[4][6];
        for (i = 1; i < 3; i++) {
            if (nodes[i].t_true_us < nd->t_true_us) nd = &nodes[i];
        }
        kind = below(100);
        h.node = nd->id;
        h.seq = nd->seq;
        h.t_us = nd->clock_offset + (uint32_t)(uint64_t)nd->t_true_us;
        if (kind < 3) {
            /* STATUS: t_us is the time of sending, somewhere between two samples; the samples go on */
            h.t_us = nd->clock_offset + (uint32_t)(uint64_t)(nd->t_true_us - below(500));
            proto_node_status_t st;
            st.battery_mv = (uint16_t)(3000 + below(5000));
            st.reset_count = nd->reset_count;
            st.reset_cause = (uint8_t)below(16);
            st.sensor_id = nd->l3g ? 0xD7 : 0x69;
            st.tx_failures = nd->tx_failures;
            st.fifo_overflows = nd->fifo_overflows;
            st.fw_version = 1;
            h.cfg = proto_cfg(nd->l3g ? GYRO_FS_2000 : (uint8_t)below(5), (uint8_t)below(4), nd->odr_code);
            len = proto_pack_status(pkt, &h, &st);
            arrival_us = nd->t_true_us + 300.0 + below(3000);
            if (arrival_us < last_arrival_us + 40.0) arrival_us = last_arrival_us + 40.0 + below(100);
            last_arrival_us = arrival_us;
            rx_t_us = rx_offset + (uint32_t)(uint64_t)arrival_us;
            fprintf(ft, "status %u %u %u %u %u %u %u %u %u %u %u %u\n", rx_t_us, h.node, h.seq, h.t_us, h.cfg,
                    st.battery_mv, st.reset_count, st.reset_cause, st.sensor_id, st.tx_failures, st.fifo_overflows,
                    st.fw_version);
        } else {
            static const uint8_t l3g_fs[3] = {GYRO_FS_245, GYRO_FS_500, GYRO_FS_2000};
            uint8_t imu = nd->imu && kind < 15;
            uint8_t ga = !imu && below(100) < nd->ga;
            uint8_t fs = nd->l3g ? l3g_fs[below(3)] : (uint8_t)below(5);
            unsigned width = imu ? 6u : 3u;
            unsigned ptype = imu ? PKT_IMU : (ga ? PKT_GYRO_ACCEL : PKT_GYRO);
            h.cfg = proto_cfg(fs, nd->l3g ? 0 : (uint8_t)below(4), nd->odr_code);
            n = imu ? 1u + below(2) : ga ? (below(4) == 0 ? 1u + below(3) : 3u) : (below(4) == 0 ? 1u + below(4) : 4u);
            for (i = 0; i < n; i++) {
                for (w = 0; w < 6; w++) s[i][w] = sample_value();
            }
            if (imu) {
                len = proto_pack_imu(pkt, &h, (const int16_t(*)[6])s, (uint8_t)n);
            } else if (ga) {
                int16_t g[3][3];
                for (i = 0; i < n; i++) memcpy(g[i], s[i], sizeof g[i]);
                len = proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, &s[0][3], (uint8_t)n);
            } else {
                int16_t g[4][3];
                for (i = 0; i < n; i++) memcpy(g[i], s[i], sizeof g[i]);
                len = proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, (uint8_t)n);
            }
            /* received a few ms after its last sample */
            arrival_us = nd->t_true_us + (n - 1) * 1e6 / nd->odr_hz + 300.0 + below(3000);
            if (arrival_us < last_arrival_us + 40.0) arrival_us = last_arrival_us + 40.0 + below(100);
            last_arrival_us = arrival_us;
            rx_t_us = rx_offset + (uint32_t)(uint64_t)arrival_us;
            fprintf(ft, "radio %u %u %u %u %u %u %u", rx_t_us, ptype, h.node, h.seq, h.t_us, h.cfg, n);
            for (i = 0; i < n; i++) {
                unsigned wn = ga && i == 0 ? 6u : width;
                for (w = 0; w < wn; w++) fprintf(ft, " %d", s[i][w]);
            }
            fprintf(ft, "\n");
            nd->t_true_us += n * 1e6 / nd->odr_hz;
        }
        if (proto_packet_check(pkt, len) != PKT_OK) {
            fprintf(stderr, "generated an invalid packet\n");
            return 1;
        }
        flen = proto_frame_radio(frame, rx_t_us, pkt, len);
        fwrite(frame, 1, flen, fb);
        packets_rx++;
        nd->seq++;
        /* now and then packets of this node are lost on the air: they took their samples with them */
        if (below(100) == 0) {
            unsigned lost = 1 + below(5);
            for (i = 0; i < lost; i++) nd->t_true_us += 4 * 1e6 / nd->odr_hz;
            nd->seq = (uint16_t)(nd->seq + lost);
            nd->tx_failures = (uint16_t)(nd->tx_failures + lost);
            fprintf(ft, "lost %u %u\n", nd->id, lost);
        }
        if (arrival_us >= next_rx_status_us) {
            proto_receiver_status_t rs;
            rs.uptime_ms = (uint32_t)(arrival_us / 1000.0);
            rs.packets_rx = packets_rx;
            rs.rx_overflows = (uint16_t)below(3);
            rs.serial_drops = 0;
            rs.bad_packets = (uint16_t)below(2);
            rs.fw_version = 1;
            rs.channel = 76;
            flen = proto_frame_receiver_status(frame, &rs);
            fwrite(frame, 1, flen, fb);
            fprintf(ft, "rxstatus %u %u %u %u %u %u %u\n", rs.uptime_ms, rs.packets_rx, rs.rx_overflows,
                    rs.serial_drops, rs.bad_packets, rs.fw_version, rs.channel);
            next_rx_status_us += 1000000.0;
        }
    }
    fclose(fb);
    fclose(ft);
    printf("gen_stream: %u packets written\n", npackets);
    return 0;
}
