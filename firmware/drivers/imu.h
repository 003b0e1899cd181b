/*
 * Gyro driver over hal.h (I2C): LSM6DS33 (Pololu MinIMU-9 v5) or L3GD20H (MinIMU-9 v3), told apart by WHO_AM_I
 * (0x69 / 0xD7) at boot. Both run their hardware FIFO in continuous ("stream") mode; the caller polls the FIFO
 * level and burst-reads whole FIFO patterns as little-endian int16 words ready for a radio packet.
 *
 * The FIFO repeats a pattern of words (FIFO_PATTERN counts through it): the gyro alone (gx gy gz); gyro and
 * accelerometer at the same rate (gx gy gz ax ay az); or, with the accelerometer decimated by 3 in the FIFO
 * (DEC_FIFO_XL = 011), gx gy gz ax ay az gx gy gz gx gy gz: the accelerometer sample is stored with the first gyro
 * sample of each pattern (the datasheet: the first data set of a pattern holds every enabled sensor, the later
 * ones only those at the higher rate). A "set" below is one gyro sample.
 */
#ifndef IG_IMU_H
#define IG_IMU_H

#include <stdint.h>

#define IMU_ADDR_SA0_HIGH 0x6Bu /* MinIMU-9 default (SA0 pulled up) */
#define IMU_ADDR_SA0_LOW 0x6Au
#define IMU_WHO_LSM6DS33 0x69u
#define IMU_WHO_L3GD20H 0xD7u
#define IMU_I2C_BYTE_US 23u /* one byte + ACK at 400 kHz */

/* Accelerometer modes (imu_configure, imu_t.accel; config.h WITH_ACCEL). */
#define IMU_ACCEL_OFF 0u   /* gyro only */
#define IMU_ACCEL_EVERY 1u /* on every sample */
#define IMU_ACCEL_DEC3 2u  /* on every third sample (FIFO decimation 3) */

/* LSM6DS33 registers (datasheet DocID027530 Rev 3, section 8) */
#define LSM6_FIFO_CTRL1 0x06u
#define LSM6_FIFO_CTRL2 0x07u
#define LSM6_FIFO_CTRL3 0x08u
#define LSM6_FIFO_CTRL4 0x09u
#define LSM6_FIFO_CTRL5 0x0Au
#define LSM6_WHO_AM_I 0x0Fu
#define LSM6_CTRL1_XL 0x10u
#define LSM6_CTRL2_G 0x11u
#define LSM6_CTRL3_C 0x12u
#define LSM6_CTRL10_C 0x19u
#define LSM6_FIFO_STATUS1 0x3Au
#define LSM6_FIFO_STATUS2 0x3Bu
#define LSM6_FIFO_STATUS3 0x3Cu
#define LSM6_FIFO_STATUS4 0x3Du
#define LSM6_FIFO_DATA_OUT_L 0x3Eu
#define LSM6_FIFO_DATA_OUT_H 0x3Fu
#define LSM6_CTRL3_BDU 0x40u
#define LSM6_CTRL3_IF_INC 0x04u
#define LSM6_CTRL3_SW_RESET 0x01u
#define LSM6_ST2_FTH 0x80u
#define LSM6_ST2_OVER_RUN 0x40u
#define LSM6_ST2_FULL 0x20u
#define LSM6_ST2_EMPTY 0x10u
#define LSM6_FIFO_MODE_BYPASS 0x00u
#define LSM6_FIFO_MODE_CONTINUOUS 0x06u
#define LSM6_FIFO_WORDS 4096u

/* L3GD20H registers (datasheet DocID023469 Rev 2, section 7) */
#define L3G_WHO_AM_I 0x0Fu
#define L3G_CTRL1 0x20u
#define L3G_CTRL4 0x23u
#define L3G_CTRL5 0x24u
#define L3G_OUT_X_L 0x28u
#define L3G_FIFO_CTRL 0x2Eu
#define L3G_FIFO_SRC 0x2Fu
#define L3G_LOW_ODR 0x39u
#define L3G_AUTO_INC 0x80u /* sub-address MSB: auto-increment */
#define L3G_CTRL5_FIFO_EN 0x40u
#define L3G_FIFO_MODE_BYPASS 0x00u
#define L3G_FIFO_MODE_STREAM 0x40u
#define L3G_SRC_FTH 0x80u
#define L3G_SRC_OVRN 0x40u
#define L3G_SRC_EMPTY 0x20u
#define L3G_FIFO_LEVELS 32u

typedef struct {
    uint8_t addr;          /* 7-bit I2C address */
    uint8_t who;           /* IMU_WHO_*, 0 if no sensor */
    uint8_t accel;         /* IMU_ACCEL_* in use (LSM6DS33 only; IMU_ACCEL_OFF on the L3GD20H) */
    uint8_t pattern_words; /* FIFO words per pattern: 3 (gyro), 6 (gyro then accel), 12 (accel decimated by 3) */
    uint8_t pattern_sets;  /* gyro samples (sets) per pattern: 1, 1, 3 */
    uint8_t verify;        /* the FIFO was (nearly) full at the last status read: check alignment after reads */
    uint8_t cfg;           /* protocol cfg byte of the configuration in use */
    uint16_t odr_hz;       /* nominal output data rate actually configured */
} imu_t;

typedef struct {
    uint16_t sets;   /* gyro samples waiting (with the accelerometer sample of their pattern, if any) */
    uint8_t overrun; /* the FIFO overflowed (oldest samples lost) since the last read */
    uint16_t tail_us; /* bus time from the moment the level was latched to the end of imu_fifo_status */
    uint8_t near_full; /* within IMU_VERIFY_WORDS of full (LSM6DS33): an overrun episode is still going on */
} imu_fifo_t;

/* Look for a sensor at 0x6B then 0x6A. Returns its WHO_AM_I (IMU_WHO_*) or 0. */
uint8_t imu_detect(imu_t *imu);

/* Configure the detected sensor and start its FIFO. gyro_fs_dps: 125/245/500/1000/2000 (the L3GD20H has
 * 245/500/2000: the next larger range is used); odr_hz: 104..1660 for the LSM6DS33, 200/400/800 for the L3GD20H
 * (nearest rate); accel: IMU_ACCEL_* (LSM6DS33 only; the accelerometer runs at the gyro rate and is decimated in
 * the FIFO) with accel_fs_g 2/4/8/16. Returns 0 on success. */
uint8_t imu_configure(imu_t *imu, uint16_t gyro_fs_dps, uint16_t odr_hz, uint8_t accel, uint8_t accel_fs_g);

/* Read the FIFO level (and realign the LSM6DS33 FIFO to a pattern boundary if needed). Returns 0 on success. */
uint8_t imu_fifo_status(imu_t *imu, imu_fifo_t *st);

/* Read nsets gyro samples, a whole number of patterns (nsets / pattern_sets * pattern_words * 2 bytes, at most
 * 32), into out as little-endian words in FIFO order (see above). Returns 0 on success, 1 on a bus error or a bad
 * nsets, 2 if the words read were not one aligned run of patterns: a full FIFO overwrote its oldest data set (3
 * words) while it was being read, which leaves a pattern with an accelerometer part misaligned (checked with
 * FIFO_PATTERN after the read, only while the FIFO is within IMU_VERIFY_WORDS of full). */
#define IMU_VERIFY_WORDS 96u
uint8_t imu_fifo_read(imu_t *imu, uint8_t *out, uint8_t nsets);

/* Protocol codes for a rate / range (exposed for tests). */
uint8_t imu_odr_code(uint16_t odr_hz);

#endif
