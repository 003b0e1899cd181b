/*
 * Host test (a): the C packing and framing (common/protocol.c) produce exactly the bytes of every vector in
 * tests/vectors/vectors.txt, and the COBS/CRC primitives round-trip. Usage: test_vectors PATH/vectors.txt
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol.h"
#include "testutil.h"

static int hexval(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static size_t parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && hexval(s[0]) >= 0 && hexval(s[1]) >= 0) {
        CHECK(n < cap);
        out[n++] = (uint8_t)(hexval(s[0]) * 16 + hexval(s[1]));
        s += 2;
    }
    return n;
}

typedef struct {
    char name[64];
    int have_radio, have_rx;
    unsigned type, node, seq, cfg;
    unsigned long t_us, rx_t_us;
    int16_t samples[4][6]; /* rows as in the vector: 3 (g) or 6 (i) values */
    unsigned nsamples, width;
    proto_node_status_t status;
    int have_status;
    proto_receiver_status_t rx;
    uint8_t frame[128];
    size_t frame_len;
} vector_t;

static void check_vector(const vector_t *v)
{
    uint8_t pkt[PKT_MAX_LEN];
    uint8_t out[FRAME_ENC_MAX];
    uint8_t len = 0;
    uint8_t flen;
    if (v->have_rx) {
        flen = proto_frame_receiver_status(out, &v->rx);
    } else {
        proto_header_t h;
        CHECK(v->have_radio);
        h.type = (uint8_t)v->type;
        h.node = (uint8_t)v->node;
        h.seq = (uint16_t)v->seq;
        h.t_us = (uint32_t)v->t_us;
        h.cfg = (uint8_t)v->cfg;
        if (v->type == PKT_GYRO) {
            int16_t g[4][3];
            unsigned i;
            for (i = 0; i < v->nsamples; i++) memcpy(g[i], v->samples[i], sizeof g[i]);
            len = proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, (uint8_t)v->nsamples);
        } else if (v->type == PKT_IMU) {
            len = proto_pack_imu(pkt, &h, (const int16_t(*)[6])v->samples, (uint8_t)v->nsamples);
        } else if (v->type == PKT_GYRO_ACCEL) {
            /* line 0: g0 then a0 (6 values); later lines: gyro only */
            int16_t g[3][3];
            unsigned i;
            for (i = 0; i < v->nsamples; i++) memcpy(g[i], v->samples[i], sizeof g[i]);
            len = proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, &v->samples[0][3], (uint8_t)v->nsamples);
        } else {
            CHECK(v->have_status);
            len = proto_pack_status(pkt, &h, &v->status);
        }
        CHECK(len > 0);
        CHECK_EQ(proto_packet_check(pkt, len), PKT_OK);
        flen = proto_frame_radio(out, (uint32_t)v->rx_t_us, pkt, len);
    }
    if (flen != v->frame_len || memcmp(out, v->frame, flen) != 0) {
        size_t i;
        fprintf(stderr, "vector %s: mismatch\n  want ", v->name);
        for (i = 0; i < v->frame_len; i++) fprintf(stderr, "%02x", v->frame[i]);
        fprintf(stderr, "\n  got  ");
        for (i = 0; i < flen; i++) fprintf(stderr, "%02x", out[i]);
        fprintf(stderr, "\n");
        exit(1);
    }
    /* And back: COBS-decode the frame and check the CRC and body. */
    {
        uint8_t raw[FRAME_RAW_MAX + 8];
        uint16_t n = proto_cobs_decode(out, (uint16_t)(flen - 1u), raw);
        CHECK(n != PROTO_COBS_ERROR && n >= 3);
        CHECK_EQ(proto_crc16(raw, (uint16_t)(n - 2u)), proto_get_u16(raw + n - 2));
        if (!v->have_rx) {
            CHECK_EQ(raw[0], FRAME_RADIO);
            CHECK_EQ(proto_get_u32(raw + 1), (uint32_t)v->rx_t_us);
            CHECK_EQ(n - 7u, len);
            CHECK(memcmp(raw + 5, pkt, len) == 0);
        }
    }
}

static void test_primitives(void)
{
    static const uint8_t check[] = "123456789";
    uint8_t in[600], enc[620], dec[620];
    unsigned trial;
    uint32_t rng = 12345;
    CHECK_EQ(proto_crc16(check, 9), 0x29B1u);
    CHECK_EQ(proto_crc16(check, 0), 0xFFFFu);
    /* Bit-by-bit reference CRC against the shift formula on every byte value and state sample. */
    for (trial = 0; trial < 20000; trial++) {
        uint16_t crc, ref;
        uint8_t b;
        int k;
        rng = rng * 1103515245u + 12345u;
        crc = (uint16_t)(rng >> 8);
        b = (uint8_t)(trial & 0xFF);
        ref = (uint16_t)(crc ^ ((uint16_t)b << 8));
        for (k = 0; k < 8; k++) ref = (uint16_t)((ref & 0x8000u) ? (((unsigned)ref << 1) ^ 0x1021u) : ((unsigned)ref << 1));
        CHECK_EQ(proto_crc16_update(crc, b), ref);
    }
    /* COBS round trip on random data with many zeros, lengths 0..599 (crossing the 254-byte block size). */
    for (trial = 0; trial < 600; trial++) {
        uint16_t len = (uint16_t)trial, i, e, d;
        for (i = 0; i < len; i++) {
            rng = rng * 1103515245u + 12345u;
            in[i] = (uint8_t)((rng >> 16) % 5u == 0 ? 0 : (rng >> 8));
            if (trial % 3 == 0) in[i] = (uint8_t)(in[i] | 1u); /* runs without zeros */
        }
        e = proto_cobs_encode(in, len, enc);
        CHECK(e <= len + len / 254u + 1u);
        for (i = 0; i < e; i++) CHECK(enc[i] != 0);
        d = proto_cobs_decode(enc, e, dec);
        CHECK_EQ(d, len);
        CHECK(memcmp(in, dec, len) == 0);
    }
    /* Malformed stuffing is rejected. */
    {
        static const uint8_t bad1[] = {0x05, 0x11, 0x22};       /* code runs past the end */
        static const uint8_t bad2[] = {0x03, 0x11, 0x00, 0x01}; /* zero inside */
        CHECK_EQ(proto_cobs_decode(bad1, sizeof bad1, dec), PROTO_COBS_ERROR);
        CHECK_EQ(proto_cobs_decode(bad2, sizeof bad2, dec), PROTO_COBS_ERROR);
    }
    /* Packing limits and the packet check. */
    {
        proto_header_t h = {PKT_GYRO, 3, 1, 2, 0x84};
        int16_t g[5][3] = {{0}};
        int16_t s[3][6] = {{0}};
        uint8_t pkt[40];
        CHECK_EQ(proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, 0), 0);
        CHECK_EQ(proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, 5), 0);
        CHECK_EQ(proto_pack_imu(pkt, &h, (const int16_t(*)[6])s, 3), 0);
        CHECK_EQ(proto_pack_gyro(pkt, &h, (const int16_t(*)[3])g, 1), 14);
        CHECK_EQ(proto_packet_check(pkt, 14), PKT_OK);
        CHECK_EQ(proto_packet_check(pkt, 15), PKT_ERR_LENGTH);
        CHECK_EQ(proto_packet_check(pkt, 7), PKT_ERR_LENGTH);
        pkt[7] = 0x85; /* gyro fs code 5: reserved */
        CHECK_EQ(proto_packet_check(pkt, 14), PKT_ERR_GYRO_FS);
        pkt[7] = 0x84;
        pkt[0] = (uint8_t)((2u << 6) | 3u);
        CHECK_EQ(proto_packet_check(pkt, 14), PKT_ERR_VERSION);
        pkt[0] = (uint8_t)((1u << 6) | (3u << 4)); /* type 3 is GYRO_ACCEL now: 14 bytes are too short for it */
        CHECK_EQ(proto_packet_check(pkt, 14), PKT_ERR_LENGTH);
        CHECK_EQ(proto_pack_imu(pkt, &h, (const int16_t(*)[6])s, 2), 32);
        CHECK_EQ(pkt[0], (1u << 6) | (1u << 4) | 3u);
        CHECK_EQ(proto_packet_check(pkt, 32), PKT_OK);
        CHECK_EQ(proto_packet_check(pkt, 26), PKT_ERR_LENGTH);
        {
            /* GYRO_ACCEL: g0 a0 g1 g2, 1..3 gyro samples */
            static const int16_t a[3] = {100, -200, 300};
            CHECK_EQ(proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, a, 0), 0);
            CHECK_EQ(proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, a, 4), 0);
            g[0][0] = 7;
            g[1][2] = -9;
            CHECK_EQ(proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, a, 3), 32);
            CHECK_EQ(pkt[0], (1u << 6) | (3u << 4) | 3u);
            CHECK_EQ((int16_t)proto_get_u16(pkt + 8), 7);
            CHECK_EQ((int16_t)proto_get_u16(pkt + 14), 100);
            CHECK_EQ((int16_t)proto_get_u16(pkt + 18), 300);
            CHECK_EQ((int16_t)proto_get_u16(pkt + 24), -9);
            CHECK_EQ(proto_packet_check(pkt, 32), PKT_OK);
            CHECK_EQ(proto_packet_check(pkt, 26), PKT_OK);
            CHECK_EQ(proto_packet_check(pkt, 20), PKT_OK);
            CHECK_EQ(proto_packet_check(pkt, 14), PKT_ERR_LENGTH); /* no room for its accelerometer */
            CHECK_EQ(proto_packet_check(pkt, 8), PKT_ERR_LENGTH);
            CHECK_EQ(proto_packet_check(pkt, 23), PKT_ERR_LENGTH);
            CHECK_EQ(proto_pack_gyro_accel(pkt, &h, (const int16_t(*)[3])g, a, 1), 20);
        }
    }
}

int main(int argc, char **argv)
{
    FILE *f;
    char line[512];
    vector_t v;
    int in_vector = 0;
    unsigned count = 0;
    if (argc != 2) {
        fprintf(stderr, "usage: %s vectors.txt\n", argv[0]);
        return 2;
    }
    test_primitives();
    f = fopen(argv[1], "r");
    CHECK(f != NULL);
    while (fgets(line, sizeof line, f)) {
        line[strcspn(line, "\r\n")] = 0;
        if (line[0] == '#' || line[0] == 0) continue;
        if (strncmp(line, "vector ", 7) == 0) {
            memset(&v, 0, sizeof v);
            snprintf(v.name, sizeof v.name, "%.63s", line + 7);
            in_vector = 1;
        } else if (!in_vector) {
            fprintf(stderr, "unexpected line outside a vector: %s\n", line);
            return 1;
        } else if (strncmp(line, "radio ", 6) == 0) {
            CHECK_EQ(sscanf(line + 6, "%u %u %u %lu %u %lu", &v.type, &v.node, &v.seq, &v.t_us, &v.cfg, &v.rx_t_us),
                     6);
            v.have_radio = 1;
            v.width = v.type == PKT_IMU ? 6 : 3;
        } else if ((line[0] == 'g' || line[0] == 'i') && line[1] == ' ') {
            /* g: gyro sample; i: gyro + accelerometer sample (IMU packets; the first sample of GYRO_ACCEL) */
            int vals[6];
            int got = sscanf(line + 2, "%d %d %d %d %d %d", &vals[0], &vals[1], &vals[2], &vals[3], &vals[4],
                             &vals[5]);
            unsigned j;
            CHECK_EQ((unsigned)got, line[0] == 'g' ? 3u : 6u);
            CHECK(v.nsamples < 4);
            for (j = 0; j < (unsigned)got; j++) v.samples[v.nsamples][j] = (int16_t)vals[j];
            v.nsamples++;
        } else if (strncmp(line, "status ", 7) == 0) {
            unsigned a[7];
            CHECK_EQ(sscanf(line + 7, "%u %u %u %u %u %u %u", &a[0], &a[1], &a[2], &a[3], &a[4], &a[5], &a[6]), 7);
            v.status.battery_mv = (uint16_t)a[0];
            v.status.reset_count = (uint16_t)a[1];
            v.status.reset_cause = (uint8_t)a[2];
            v.status.sensor_id = (uint8_t)a[3];
            v.status.tx_failures = (uint16_t)a[4];
            v.status.fifo_overflows = (uint16_t)a[5];
            v.status.fw_version = (uint8_t)a[6];
            v.have_status = 1;
        } else if (strncmp(line, "rxstatus ", 9) == 0) {
            unsigned long up, prx;
            unsigned a[5];
            CHECK_EQ(sscanf(line + 9, "%lu %lu %u %u %u %u %u", &up, &prx, &a[0], &a[1], &a[2], &a[3], &a[4]), 7);
            v.rx.uptime_ms = (uint32_t)up;
            v.rx.packets_rx = (uint32_t)prx;
            v.rx.rx_overflows = (uint16_t)a[0];
            v.rx.serial_drops = (uint16_t)a[1];
            v.rx.bad_packets = (uint16_t)a[2];
            v.rx.fw_version = (uint8_t)a[3];
            v.rx.channel = (uint8_t)a[4];
            v.have_rx = 1;
        } else if (strncmp(line, "frame ", 6) == 0) {
            v.frame_len = parse_hex(line + 6, v.frame, sizeof v.frame);
            CHECK_EQ(v.frame_len * 2, strlen(line + 6));
        } else if (strcmp(line, "end") == 0) {
            CHECK(v.frame_len > 0);
            check_vector(&v);
            count++;
            in_vector = 0;
        } else {
            fprintf(stderr, "unknown vector line: %s\n", line);
            return 1;
        }
    }
    fclose(f);
    CHECK(!in_vector);
    CHECK(count >= 11);
    printf("test_vectors: %u vectors match, CRC/COBS primitives ok\n", count);
    return 0;
}
