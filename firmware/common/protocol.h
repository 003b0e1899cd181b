/*
 * Wire protocol v1 (docs/protocol.md): radio packet packing, CRC-16/CCITT-FALSE, COBS, serial frames.
 *
 * One header/source pair shared by the wheel node, the receiver and the host tests. Plain C99, no malloc, no
 * globals; every function writes into a caller-provided buffer and returns the number of bytes written (0 when
 * the input cannot be carried by the protocol). All multi-byte fields are little-endian on the wire.
 */
#ifndef IG_PROTOCOL_H
#define IG_PROTOCOL_H

#include <stdint.h>

#define PROTO_VERSION 1u

/* Radio packet types (hdr bits 5..4). */
#define PKT_GYRO 0u
#define PKT_IMU 1u
#define PKT_STATUS 2u
#define PKT_GYRO_ACCEL 3u /* added in firmware 2; the last free type code (docs/protocol.md section 5) */

#define PKT_HDR_LEN 8u
#define PKT_MAX_LEN 32u                   /* nRF24L01 payload limit */
#define PKT_GYRO_MAX_SAMPLES 4u           /* 8 + 6 * 4 = 32 */
#define PKT_IMU_MAX_SAMPLES 2u            /* 8 + 12 * 2 = 32 */
#define PKT_GYRO_ACCEL_MAX_SAMPLES 3u     /* 8 + 12 + 6 * 2 = 32: sample 0 with the accelerometer, then gyro only */
#define PKT_STATUS_LEN (PKT_HDR_LEN + 11u) /* 19 */

/* Serial frame types. */
#define FRAME_RADIO 0x01u
#define FRAME_RECEIVER_STATUS 0x02u
/* uptime_ms u32, packets_rx u32, rx_overflows u16, serial_drops u16, bad_packets u16, fw_version u8, channel u8:
 * 16 bytes (tests/vectors/vectors.txt; decoders accept 16..32 so that fields can be appended later). */
#define FRAME_RECEIVER_STATUS_BODY_LEN 16u

#define FRAME_RAW_MAX (1u + 4u + PKT_MAX_LEN + 2u) /* 39: type | body | crc16 */
#define FRAME_ENC_MAX (FRAME_RAW_MAX + 2u)          /* 41: COBS adds one byte per 254, plus the 0x00 delimiter */

/* cfg byte codes (docs/protocol.md tables). */
#define GYRO_FS_125 0u
#define GYRO_FS_245 1u
#define GYRO_FS_500 2u
#define GYRO_FS_1000 3u
#define GYRO_FS_2000 4u
#define ACCEL_FS_2G 0u
#define ACCEL_FS_4G 1u
#define ACCEL_FS_8G 2u
#define ACCEL_FS_16G 3u
#define ODR_104 0u
#define ODR_208 1u
#define ODR_416 2u
#define ODR_833 3u
#define ODR_1660 4u
#define ODR_800 5u /* L3GD20H */
#define ODR_400 6u /* L3GD20H */
#define ODR_200 7u /* L3GD20H */

/* proto_packet_check results. */
#define PKT_OK 0u
#define PKT_ERR_LENGTH 1u
#define PKT_ERR_VERSION 2u
#define PKT_ERR_TYPE 3u /* no longer produced: all four type codes are defined (kept for the numbering) */
#define PKT_ERR_GYRO_FS 4u

typedef struct {
    uint8_t type;  /* PKT_GYRO, PKT_IMU, PKT_STATUS, PKT_GYRO_ACCEL */
    uint8_t node;  /* 0 = left, 1 = right, up to 15 */
    uint16_t seq;  /* per-node packet counter */
    uint32_t t_us; /* node micros() of the first sample (status: time of sending) */
    uint8_t cfg;   /* proto_cfg() */
} proto_header_t;

typedef struct {
    uint16_t battery_mv;
    uint16_t reset_count;
    uint8_t reset_cause; /* MCUSR bits */
    uint8_t sensor_id;   /* WHO_AM_I: 0x69 LSM6DS33, 0xD7 L3GD20H, 0 none */
    uint16_t tx_failures;
    uint16_t fifo_overflows;
    uint8_t fw_version;
} proto_node_status_t;

typedef struct {
    uint32_t uptime_ms;
    uint32_t packets_rx;
    uint16_t rx_overflows;
    uint16_t serial_drops;
    uint16_t bad_packets;
    uint8_t fw_version;
    uint8_t channel;
} proto_receiver_status_t;

/* cfg byte from the three codes (gyro fs bits 2..0, accel fs bits 4..3, odr bits 7..5). */
uint8_t proto_cfg(uint8_t gyro_fs_code, uint8_t accel_fs_code, uint8_t odr_code);

/* The 8-byte header into out[0..7]; returns 8. */
uint8_t proto_pack_header(uint8_t *out, const proto_header_t *h);

/* GYRO packet with n = 1..4 samples of (gx, gy, gz); returns 8 + 6n, or 0 if n is out of range. h->type is
 * ignored (GYRO is written). out must hold PKT_MAX_LEN bytes. */
uint8_t proto_pack_gyro(uint8_t *out, const proto_header_t *h, const int16_t samples[][3], uint8_t n);

/* IMU packet with n = 1..2 samples of (gx, gy, gz, ax, ay, az); returns 8 + 12n, or 0. */
uint8_t proto_pack_imu(uint8_t *out, const proto_header_t *h, const int16_t samples[][6], uint8_t n);

/* GYRO_ACCEL packet with n = 1..3 gyro samples (gx, gy, gz) and one accelerometer sample (ax, ay, az) taken with
 * gyro sample 0: payload gx0 gy0 gz0 ax0 ay0 az0 gx1 gy1 gz1 ...; returns 8 + 6 + 6n, or 0 if n is out of range. */
uint8_t proto_pack_gyro_accel(uint8_t *out, const proto_header_t *h, const int16_t gyro[][3], const int16_t accel[3],
                              uint8_t n);

/* STATUS packet; returns 19. */
uint8_t proto_pack_status(uint8_t *out, const proto_header_t *h, const proto_node_status_t *s);

/* Checks a received radio packet the way the decoders do (version, type, length for the type, gyro full-scale
 * code): PKT_OK or a PKT_ERR_* code. */
uint8_t proto_packet_check(const uint8_t *pkt, uint8_t len);

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor ("123456789" -> 0x29B1). */
#define PROTO_CRC_INIT 0xFFFFu
uint16_t proto_crc16_update(uint16_t crc, uint8_t byte);
uint16_t proto_crc16(const uint8_t *data, uint16_t len);

/* COBS encode len bytes of in into out (at most len + len / 254 + 1 bytes, no delimiter written); returns the
 * encoded length. in and out must not overlap. */
uint16_t proto_cobs_encode(const uint8_t *in, uint16_t len, uint8_t *out);

/* COBS decode one frame (without its delimiter) into out (at most len - 1 bytes); returns the decoded length, or
 * 0xFFFF if the stuffing is malformed (a zero byte inside, or a code running past the end). */
#define PROTO_COBS_ERROR 0xFFFFu
uint16_t proto_cobs_decode(const uint8_t *in, uint16_t len, uint8_t *out);

/* A complete serial frame: COBS(type | body | crc16 LE) 0x00 into out (FRAME_ENC_MAX bytes for the frames of
 * protocol v1); returns the total length including the delimiter, or 0 if body_len > 4 + PKT_MAX_LEN. */
uint8_t proto_frame(uint8_t *out, uint8_t type, const uint8_t *body, uint8_t body_len);

/* RADIO frame: rx_t_us then the radio packet (1..32 bytes). */
uint8_t proto_frame_radio(uint8_t *out, uint32_t rx_t_us, const uint8_t *pkt, uint8_t pkt_len);

/* RECEIVER_STATUS frame (18-byte body). */
uint8_t proto_frame_receiver_status(uint8_t *out, const proto_receiver_status_t *s);

/* Little-endian helpers (also used by the drivers and tests). */
static inline void proto_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void proto_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t proto_get_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}
static inline uint32_t proto_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

#endif
