/*
 * Register-level fakes of the LSM6DS33 and the L3GD20H on the fake I2C bus. Samples appear in the FIFO at the
 * configured output data rate (times an error factor, as a real part's oscillator is off by up to ~1.5 %);
 * sample number k carries values derived from k (fake_imu_value), so a test can tell which sample it got.
 * The LSM6DS33 fake stores the accelerometer decimated by DEC_FIFO_XL (1, 2, 3, 4, 8, 16, 32) the datasheet's way:
 * sample k's accelerometer words follow its gyro words when k is a multiple of the factor (the first data set of
 * each pattern holds both sensors, the others only the gyro).
 */
#ifndef IG_FAKE_IMU_H
#define IG_FAKE_IMU_H

#include <stdint.h>

#include "fake_hal.h"

#define FAKE_LSM6_FIFO_WORDS 4096u
#define FAKE_L3G_LEVELS 32u

/* Value of word w (0..5: gx gy gz ax ay az) of sample k. */
int16_t fake_imu_value(uint32_t k, unsigned w);
/* Which sample k (mod 2^16) produced these words (checks every word; -1 if they do not belong together). */
long fake_imu_sample_of(const int16_t *words, unsigned nwords);

typedef struct {
    fake_i2c_dev_t dev;
    fake_ticker_t ticker;
    uint8_t regs[128];
    uint8_t ptr;
    uint16_t fifo[FAKE_LSM6_FIFO_WORDS];
    uint16_t head, count;
    uint8_t over_run;
    uint16_t pattern;   /* word of the pattern that comes out next (FIFO_PATTERN) */
    uint8_t pat_words;  /* words per pattern currently stored: 3 (gyro), 3 + 3 x dec_xl with the accelerometer */
    uint8_t dec_xl;     /* accelerometer decimation in the FIFO (DEC_FIFO_XL factor), 0 = not in the FIFO */
    double odr_error; /* actual rate = nominal * (1 + odr_error) */
    double next_sample_ns;
    uint32_t sample_k;         /* samples produced since the FIFO last started */
    uint8_t running;           /* continuous mode with the gyro on */
    double first_sample_ns;    /* time of sample 0 of the current run */
    double period_ns;
    uint32_t config_errors;    /* FIFO ODR != gyro ODR, reads of an empty FIFO, ... */
    uint32_t words_read;
} fake_lsm6_t;

void fake_lsm6_init(fake_lsm6_t *f, fake_i2c_bus_t *bus, uint8_t addr, double odr_error);
/* Time (ns) at which sample k of the current run was taken. */
double fake_lsm6_sample_time_ns(const fake_lsm6_t *f, uint32_t k);
/* Test hook: throw away n words from the head (as a partial overwrite would), breaking pattern alignment. */
void fake_lsm6_drop_words(fake_lsm6_t *f, unsigned n);

typedef struct {
    fake_i2c_dev_t dev;
    fake_ticker_t ticker;
    uint8_t regs[64];
    uint8_t ptr;
    uint8_t autoinc;
    int16_t fifo[FAKE_L3G_LEVELS][3];
    uint8_t head, count;
    uint8_t ovrn;
    double odr_error;
    double next_sample_ns;
    uint32_t sample_k;
    uint8_t running;
    double first_sample_ns;
    double period_ns;
    uint32_t config_errors;
} fake_l3g_t;

void fake_l3g_init(fake_l3g_t *f, fake_i2c_bus_t *bus, uint8_t addr, double odr_error);
double fake_l3g_sample_time_ns(const fake_l3g_t *f, uint32_t k);

#endif
