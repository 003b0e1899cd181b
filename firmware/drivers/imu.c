/* LSM6DS33 / L3GD20H FIFO driver: see imu.h. */
#include "imu.h"

#include "hal.h"
#include "protocol.h"

static uint8_t write_reg(const imu_t *imu, uint8_t reg, uint8_t value)
{
    uint8_t w[2];
    w[0] = reg;
    w[1] = value;
    return hal_i2c_xfer(imu->addr, w, 2, 0, 0);
}

static uint8_t read_regs(const imu_t *imu, uint8_t reg, uint8_t *out, uint8_t n)
{
    return hal_i2c_xfer(imu->addr, &reg, 1, out, n);
}

uint8_t imu_detect(imu_t *imu)
{
    static const uint8_t addrs[2] = {IMU_ADDR_SA0_HIGH, IMU_ADDR_SA0_LOW};
    uint8_t i;
    imu->who = 0;
    for (i = 0; i < 2; i++) {
        uint8_t who = 0;
        imu->addr = addrs[i];
        if (read_regs(imu, LSM6_WHO_AM_I, &who, 1) == 0 && (who == IMU_WHO_LSM6DS33 || who == IMU_WHO_L3GD20H)) {
            imu->who = who;
            return who;
        }
    }
    return 0;
}

uint8_t imu_odr_code(uint16_t odr_hz)
{
    switch (odr_hz) {
    case 104: return ODR_104;
    case 208: return ODR_208;
    case 416: return ODR_416;
    case 833: return ODR_833;
    case 1660: return ODR_1660;
    case 800: return ODR_800;
    case 400: return ODR_400;
    case 200: return ODR_200;
    default: return 0xFFu;
    }
}

static uint8_t configure_lsm6(imu_t *imu, uint16_t fs_dps, uint16_t odr_hz, uint8_t accel, uint8_t accel_fs_g)
{
    uint8_t odr_reg;  /* ODR_G / ODR_XL / ODR_FIFO field: 0100 = 104 Hz .. 1000 = 1.66 kHz */
    uint8_t fs_reg;   /* CTRL2_G bits 3..1: FS_G[1:0] and FS_125 */
    uint8_t fs_code;  /* protocol gyro fs */
    uint8_t xl_reg = 0;
    uint8_t xl_code = 0;
    uint8_t words;
    uint8_t err = 0;

    if (odr_hz >= 1660) { odr_hz = 1660; odr_reg = 0x8u; }
    else if (odr_hz >= 833) { odr_hz = 833; odr_reg = 0x7u; }
    else if (odr_hz >= 416) { odr_hz = 416; odr_reg = 0x6u; }
    else if (odr_hz >= 208) { odr_hz = 208; odr_reg = 0x5u; }
    else { odr_hz = 104; odr_reg = 0x4u; }

    if (fs_dps <= 125) { fs_reg = 0x02u; fs_code = GYRO_FS_125; }
    else if (fs_dps <= 245) { fs_reg = 0x00u; fs_code = GYRO_FS_245; }
    else if (fs_dps <= 500) { fs_reg = 0x04u; fs_code = GYRO_FS_500; }
    else if (fs_dps <= 1000) { fs_reg = 0x08u; fs_code = GYRO_FS_1000; }
    else { fs_reg = 0x0Cu; fs_code = GYRO_FS_2000; }

    /* CTRL1_XL FS_XL: 00 = 2 g, 01 = 16 g, 10 = 4 g, 11 = 8 g */
    if (accel_fs_g <= 2) { xl_reg = 0x0u; xl_code = ACCEL_FS_2G; }
    else if (accel_fs_g <= 4) { xl_reg = 0x8u; xl_code = ACCEL_FS_4G; }
    else if (accel_fs_g <= 8) { xl_reg = 0xCu; xl_code = ACCEL_FS_8G; }
    else { xl_reg = 0x4u; xl_code = ACCEL_FS_16G; }

    imu->accel = accel <= IMU_ACCEL_DEC3 ? accel : IMU_ACCEL_DEC3;
    words = imu->accel == IMU_ACCEL_DEC3 ? 12u : (imu->accel ? 6u : 3u);
    imu->pattern_words = words;
    imu->pattern_sets = imu->accel == IMU_ACCEL_DEC3 ? 3u : 1u;
    imu->verify = 0;
    imu->odr_hz = odr_hz;
    imu->cfg = proto_cfg(fs_code, xl_code, imu_odr_code(odr_hz));

    err |= write_reg(imu, LSM6_CTRL3_C, LSM6_CTRL3_IF_INC | LSM6_CTRL3_SW_RESET);
    hal_delay_ms(1);
    err |= write_reg(imu, LSM6_CTRL3_C, LSM6_CTRL3_BDU | LSM6_CTRL3_IF_INC);
    err |= write_reg(imu, LSM6_FIFO_CTRL5, LSM6_FIFO_MODE_BYPASS); /* empties the FIFO */
    err |= write_reg(imu, LSM6_CTRL2_G, (uint8_t)((odr_reg << 4) | fs_reg));
    /* The accelerometer at the gyro rate (the FIFO ODR must not exceed either sensor's), decimated in the FIFO. */
    err |= write_reg(imu, LSM6_CTRL1_XL, imu->accel ? (uint8_t)((odr_reg << 4) | xl_reg) : 0u);
    /* Watermark at one packet's worth of words, 12 in every mode (FIFO_STATUS2.FTH, also routable to INT1). */
    err |= write_reg(imu, LSM6_FIFO_CTRL1, (uint8_t)(imu->accel ? 12u : 4u * words));
    err |= write_reg(imu, LSM6_FIFO_CTRL2, 0x00u);
    /* DEC_FIFO_GYRO = 001 (no decimation); DEC_FIFO_XL = 000 (not in the FIFO), 001 (every sample) or 011 (every
     * third). */
    err |= write_reg(imu, LSM6_FIFO_CTRL3,
                     (uint8_t)((1u << 3) | (imu->accel == IMU_ACCEL_DEC3 ? 3u : (imu->accel ? 1u : 0u))));
    err |= write_reg(imu, LSM6_FIFO_CTRL4, 0x00u);
    hal_delay_ms(80); /* gyro turn-on time: let the first, unsettled samples pass before the FIFO starts */
    err |= write_reg(imu, LSM6_FIFO_CTRL5, (uint8_t)((odr_reg << 3) | LSM6_FIFO_MODE_CONTINUOUS));
    return err;
}

static uint8_t configure_l3g(imu_t *imu, uint16_t fs_dps, uint16_t odr_hz)
{
    uint8_t dr;      /* CTRL1 DR[1:0] with LOW_ODR = 0: 00 100 Hz, 01 200, 10 400, 11 800 */
    uint8_t fs_reg;  /* CTRL4 FS[1:0]: 00 245 dps, 01 500, 10 2000 */
    uint8_t fs_code;
    uint8_t err = 0;
    if (odr_hz >= 600) { odr_hz = 800; dr = 3; }
    else if (odr_hz >= 300) { odr_hz = 400; dr = 2; }
    else { odr_hz = 200; dr = 1; }
    if (fs_dps <= 245) { fs_reg = 0x00u; fs_code = GYRO_FS_245; }
    else if (fs_dps <= 500) { fs_reg = 0x10u; fs_code = GYRO_FS_500; }
    else { fs_reg = 0x20u; fs_code = GYRO_FS_2000; }
    imu->accel = IMU_ACCEL_OFF;
    imu->pattern_words = 3;
    imu->pattern_sets = 1;
    imu->verify = 0;
    imu->odr_hz = odr_hz;
    imu->cfg = proto_cfg(fs_code, 0, imu_odr_code(odr_hz));

    err |= write_reg(imu, L3G_LOW_ODR, 0x00u);
    err |= write_reg(imu, L3G_CTRL4, (uint8_t)(0x80u | fs_reg)); /* BDU, little-endian, range */
    err |= write_reg(imu, L3G_FIFO_CTRL, L3G_FIFO_MODE_BYPASS);
    err |= write_reg(imu, L3G_CTRL5, L3G_CTRL5_FIFO_EN);
    /* Normal mode, X/Y/Z on, bandwidth code 11 (the widest at each rate). */
    err |= write_reg(imu, L3G_CTRL1, (uint8_t)((dr << 6) | 0x30u | 0x0Fu));
    hal_delay_ms(80);
    err |= write_reg(imu, L3G_FIFO_CTRL, (uint8_t)(L3G_FIFO_MODE_STREAM | 4u)); /* watermark 4 */
    return err;
}

uint8_t imu_configure(imu_t *imu, uint16_t gyro_fs_dps, uint16_t odr_hz, uint8_t accel, uint8_t accel_fs_g)
{
    if (imu->who == IMU_WHO_LSM6DS33) {
        return configure_lsm6(imu, gyro_fs_dps, odr_hz, accel, accel_fs_g);
    }
    if (imu->who == IMU_WHO_L3GD20H) {
        return configure_l3g(imu, gyro_fs_dps, odr_hz);
    }
    return 1;
}

uint8_t imu_fifo_status(imu_t *imu, imu_fifo_t *st)
{
    st->sets = 0;
    st->overrun = 0;
    st->near_full = 0;
    /* The level is latched as the first status byte shifts out; every later byte takes 9 SCL periods. */
    st->tail_us = IMU_I2C_BYTE_US * 4u;
    if (imu->who == IMU_WHO_LSM6DS33) {
        uint8_t s[4];
        uint16_t words;
        uint16_t pattern;
        if (read_regs(imu, LSM6_FIFO_STATUS1, s, 4)) {
            return 1;
        }
        words = (uint16_t)(s[0] | ((uint16_t)(s[1] & 0x0Fu) << 8));
        if ((s[1] & LSM6_ST2_FULL) && words == 0) {
            words = LSM6_FIFO_WORDS;
        }
        st->overrun = (s[1] & LSM6_ST2_OVER_RUN) ? 1u : 0u;
        /* FIFO_PATTERN: which word of the pattern comes out next. It is 0 unless an overrun overwrote part of a
         * pattern; then drop words up to the next pattern boundary. */
        pattern = (uint16_t)(s[2] | ((uint16_t)(s[3] & 0x03u) << 8));
        if (pattern != 0 && pattern < imu->pattern_words) {
            uint8_t skip = (uint8_t)(imu->pattern_words - pattern);
            uint8_t junk[24];
            if (words < skip) {
                return 0;
            }
            if (read_regs(imu, LSM6_FIFO_DATA_OUT_L, junk, (uint8_t)(2u * skip))) {
                return 1;
            }
            words = (uint16_t)(words - skip);
            st->overrun = 1;
            st->tail_us = (uint16_t)(st->tail_us + IMU_I2C_BYTE_US * (4u + 2u * skip));
        }
        /* A full FIFO overwrites whole data sets (3 words): harmless for gyro-only patterns, but with the
         * accelerometer in the pattern an overwrite between this read and the data read misaligns it. */
        st->near_full = (uint8_t)(words + IMU_VERIFY_WORDS >= LSM6_FIFO_WORDS);
        imu->verify = (uint8_t)(imu->pattern_words > 3u && st->near_full);
        st->sets = (uint16_t)(words / imu->pattern_words * imu->pattern_sets);
        if (imu->accel == IMU_ACCEL_DEC3) {
            /* a started pattern: gx gy gz ax ay az (6 words) is its first gyro sample, 9 words the second */
            uint8_t rest = (uint8_t)(words % imu->pattern_words);
            st->sets = (uint16_t)(st->sets + (rest >= 9u ? 2u : (rest >= 6u ? 1u : 0u)));
        }
        return 0;
    }
    if (imu->who == IMU_WHO_L3GD20H) {
        uint8_t src;
        if (read_regs(imu, L3G_FIFO_SRC, &src, 1)) {
            return 1;
        }
        st->tail_us = IMU_I2C_BYTE_US * 1u;
        if (src & L3G_SRC_EMPTY) {
            st->sets = 0;
        } else {
            st->sets = (uint16_t)(src & 0x1Fu);
            if (st->sets == 0) {
                st->sets = L3G_FIFO_LEVELS; /* full: 32 levels do not fit in FSS[4:0] */
            }
        }
        st->overrun = (src & L3G_SRC_OVRN) ? 1u : 0u;
        return 0;
    }
    return 1;
}

uint8_t imu_fifo_read(imu_t *imu, uint8_t *out, uint8_t nsets)
{
    uint16_t bytes = (uint16_t)(nsets / imu->pattern_sets * imu->pattern_words * 2u);
    if (bytes == 0 || bytes > PKT_MAX_LEN || nsets % imu->pattern_sets != 0) {
        return 1;
    }
    if (imu->who == IMU_WHO_LSM6DS33) {
        /* With IF_INC the address rolls back from FIFO_DATA_OUT_H to FIFO_DATA_OUT_L: one burst reads them all. */
        uint8_t p[2];
        if (read_regs(imu, LSM6_FIFO_DATA_OUT_L, out, (uint8_t)bytes)) {
            return 1;
        }
        if (imu->verify) {
            /* whole patterns were read from a pattern start: the next word must start a pattern again */
            if (read_regs(imu, LSM6_FIFO_STATUS3, p, 2)) {
                return 1;
            }
            if ((p[0] | ((uint16_t)(p[1] & 0x03u) << 8)) != 0) {
                return 2;
            }
        }
        return 0;
    }
    if (imu->who == IMU_WHO_L3GD20H) {
        /* One 6-byte auto-increment read (OUT_X_L..OUT_Z_H) per FIFO level. */
        uint8_t i;
        for (i = 0; i < nsets; i++) {
            if (read_regs(imu, (uint8_t)(L3G_OUT_X_L | L3G_AUTO_INC), out + 6u * i, 6)) {
                return 1;
            }
        }
        return 0;
    }
    return 1;
}
