/* Wire protocol v1: see protocol.h and docs/protocol.md. */
#include "protocol.h"

#ifdef __AVR__
#include <util/crc16.h> /* _crc_xmodem_update: the same CRC (poly 0x1021, MSB first), init left to the caller */
#endif

uint8_t proto_cfg(uint8_t gyro_fs_code, uint8_t accel_fs_code, uint8_t odr_code)
{
    return (uint8_t)((gyro_fs_code & 0x07u) | ((accel_fs_code & 0x03u) << 3) | ((odr_code & 0x07u) << 5));
}

uint8_t proto_pack_header(uint8_t *out, const proto_header_t *h)
{
    out[0] = (uint8_t)((PROTO_VERSION << 6) | ((h->type & 0x03u) << 4) | (h->node & 0x0Fu));
    proto_put_u16(out + 1, h->seq);
    proto_put_u32(out + 3, h->t_us);
    out[7] = h->cfg;
    return PKT_HDR_LEN;
}

static uint8_t pack_samples(uint8_t *out, const proto_header_t *h, uint8_t type, const int16_t *words,
                            uint8_t nwords)
{
    proto_header_t hh = *h;
    uint8_t i;
    hh.type = type;
    proto_pack_header(out, &hh);
    for (i = 0; i < nwords; i++) {
        proto_put_u16(out + PKT_HDR_LEN + 2u * i, (uint16_t)words[i]);
    }
    return (uint8_t)(PKT_HDR_LEN + 2u * nwords);
}

uint8_t proto_pack_gyro(uint8_t *out, const proto_header_t *h, const int16_t samples[][3], uint8_t n)
{
    if (n < 1 || n > PKT_GYRO_MAX_SAMPLES) {
        return 0;
    }
    return pack_samples(out, h, PKT_GYRO, &samples[0][0], (uint8_t)(3u * n));
}

uint8_t proto_pack_imu(uint8_t *out, const proto_header_t *h, const int16_t samples[][6], uint8_t n)
{
    if (n < 1 || n > PKT_IMU_MAX_SAMPLES) {
        return 0;
    }
    return pack_samples(out, h, PKT_IMU, &samples[0][0], (uint8_t)(6u * n));
}

uint8_t proto_pack_gyro_accel(uint8_t *out, const proto_header_t *h, const int16_t gyro[][3], const int16_t accel[3],
                              uint8_t n)
{
    int16_t words[3u + 3u * PKT_GYRO_ACCEL_MAX_SAMPLES];
    uint8_t i, k;
    if (n < 1 || n > PKT_GYRO_ACCEL_MAX_SAMPLES) {
        return 0;
    }
    for (k = 0; k < 3; k++) {
        words[k] = gyro[0][k];
        words[3u + k] = accel[k];
    }
    for (i = 1; i < n; i++) {
        for (k = 0; k < 3; k++) {
            words[3u + 3u * i + k] = gyro[i][k];
        }
    }
    return pack_samples(out, h, PKT_GYRO_ACCEL, words, (uint8_t)(3u + 3u * n));
}

uint8_t proto_pack_status(uint8_t *out, const proto_header_t *h, const proto_node_status_t *s)
{
    proto_header_t hh = *h;
    uint8_t *p = out + PKT_HDR_LEN;
    hh.type = PKT_STATUS;
    proto_pack_header(out, &hh);
    proto_put_u16(p + 0, s->battery_mv);
    proto_put_u16(p + 2, s->reset_count);
    p[4] = s->reset_cause;
    p[5] = s->sensor_id;
    proto_put_u16(p + 6, s->tx_failures);
    proto_put_u16(p + 8, s->fifo_overflows);
    p[10] = s->fw_version;
    return PKT_STATUS_LEN;
}

uint8_t proto_packet_check(const uint8_t *pkt, uint8_t len)
{
    uint8_t type;
    uint8_t body;
    if (len < PKT_HDR_LEN || len > PKT_MAX_LEN) {
        return PKT_ERR_LENGTH;
    }
    if ((pkt[0] >> 6) != PROTO_VERSION) {
        return PKT_ERR_VERSION;
    }
    type = (uint8_t)((pkt[0] >> 4) & 0x03u);
    body = (uint8_t)(len - PKT_HDR_LEN);
    switch (type) {
    case PKT_GYRO:
        if (body == 0 || body % 6u != 0) {
            return PKT_ERR_LENGTH;
        }
        break;
    case PKT_IMU:
        if (body == 0 || body % 12u != 0) {
            return PKT_ERR_LENGTH;
        }
        break;
    case PKT_STATUS:
        if (len != PKT_STATUS_LEN) {
            return PKT_ERR_LENGTH;
        }
        break;
    default: /* PKT_GYRO_ACCEL: 6 bytes of accelerometer, then 1..3 gyro samples */
        if (body < 12u || body % 6u != 0) {
            return PKT_ERR_LENGTH;
        }
        break;
    }
    if ((pkt[7] & 0x07u) > GYRO_FS_2000) {
        return PKT_ERR_GYRO_FS;
    }
    return PKT_OK;
}

/* Byte-wise CRC-16/CCITT without a table (the polynomial 0x1021 = x^12 + x^5 + 1 unrolled into shifts). */
static inline uint16_t crc16_step(uint16_t crc, uint8_t byte)
{
#ifdef __AVR__
    /* avr-libc's hand-written version of the same step: 20 cycles a byte. The C below compiles to about 65 on
     * the AVR (16-bit shifts by 12 and 5 are loops there), and the CRC was then the receiver's largest CPU cost
     * (simavr profile: 15 % at 960 frames/s). */
    return _crc_xmodem_update(crc, byte);
#else
    crc = (uint16_t)((crc >> 8) | (crc << 8));
    crc ^= byte;
    crc ^= (uint16_t)((crc & 0xFFu) >> 4);
    crc ^= (uint16_t)(crc << 12);
    crc ^= (uint16_t)((crc & 0xFFu) << 5);
    return crc;
#endif
}

uint16_t proto_crc16_update(uint16_t crc, uint8_t byte)
{
    return crc16_step(crc, byte);
}

uint16_t proto_crc16(const uint8_t *data, uint16_t len)
{
    uint16_t crc = PROTO_CRC_INIT;
    while (len--) {
        crc = crc16_step(crc, *data++);
    }
    return crc;
}

uint16_t proto_cobs_encode(const uint8_t *in, uint16_t len, uint8_t *out)
{
    uint16_t code_at = 0; /* where the current block's code byte goes */
    uint16_t o = 1;
    uint8_t code = 1;
    uint16_t i;
    for (i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFFu) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

uint16_t proto_cobs_decode(const uint8_t *in, uint16_t len, uint8_t *out)
{
    uint16_t i = 0;
    uint16_t o = 0;
    while (i < len) {
        uint8_t code = in[i++];
        uint8_t k;
        if (code == 0 || (uint16_t)(i + code - 1u) > len) {
            return PROTO_COBS_ERROR;
        }
        for (k = 1; k < code; k++) {
            if (in[i] == 0) {
                return PROTO_COBS_ERROR;
            }
            out[o++] = in[i++];
        }
        if (code != 0xFFu && i < len) {
            out[o++] = 0;
        }
    }
    return o;
}

uint8_t proto_frame(uint8_t *out, uint8_t type, const uint8_t *body, uint8_t body_len)
{
    uint8_t raw[FRAME_RAW_MAX];
    uint8_t n = 0;
    uint16_t crc;
    uint16_t enc;
    uint8_t i;
    if (body_len > 4u + PKT_MAX_LEN) {
        return 0;
    }
    raw[n++] = type;
    for (i = 0; i < body_len; i++) {
        raw[n++] = body[i];
    }
    crc = proto_crc16(raw, n);
    proto_put_u16(raw + n, crc);
    n = (uint8_t)(n + 2u);
    enc = proto_cobs_encode(raw, n, out);
    out[enc] = 0x00;
    return (uint8_t)(enc + 1u);
}

uint8_t proto_frame_radio(uint8_t *out, uint32_t rx_t_us, const uint8_t *pkt, uint8_t pkt_len)
{
    uint8_t body[4u + PKT_MAX_LEN];
    uint8_t i;
    if (pkt_len == 0 || pkt_len > PKT_MAX_LEN) {
        return 0;
    }
    proto_put_u32(body, rx_t_us);
    for (i = 0; i < pkt_len; i++) {
        body[4u + i] = pkt[i];
    }
    return proto_frame(out, FRAME_RADIO, body, (uint8_t)(4u + pkt_len));
}

uint8_t proto_frame_receiver_status(uint8_t *out, const proto_receiver_status_t *s)
{
    uint8_t body[FRAME_RECEIVER_STATUS_BODY_LEN];
    proto_put_u32(body + 0, s->uptime_ms);
    proto_put_u32(body + 4, s->packets_rx);
    proto_put_u16(body + 8, s->rx_overflows);
    proto_put_u16(body + 10, s->serial_drops);
    proto_put_u16(body + 12, s->bad_packets);
    body[14] = s->fw_version;
    body[15] = s->channel;
    return proto_frame(out, FRAME_RECEIVER_STATUS, body, FRAME_RECEIVER_STATUS_BODY_LEN);
}
