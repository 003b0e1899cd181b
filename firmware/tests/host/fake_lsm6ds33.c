/* LSM6DS33 register model (the subset our driver touches, with the datasheet's FIFO semantics). */
#include <string.h>

#include "fake_imu.h"
#include "imu.h"

int16_t fake_imu_value(uint32_t k, unsigned w)
{
    uint32_t k16 = k & 0xFFFFu;
    switch (w) {
    case 0: return (int16_t)(uint16_t)k16;
    case 1: return (int16_t)(uint16_t)(k16 * 31u + 7u);
    case 2: return (int16_t)(uint16_t)~k16;
    case 3: return (int16_t)(uint16_t)(k16 ^ 0x5555u);
    case 4: return (int16_t)(uint16_t)(0u - k16);
    default: return (int16_t)(uint16_t)(k16 + 0x1234u);
    }
}

long fake_imu_sample_of(const int16_t *words, unsigned nwords)
{
    uint32_t k = (uint16_t)words[0];
    unsigned w;
    for (w = 0; w < nwords; w++) {
        if (words[w] != fake_imu_value(k, w)) {
            return -1;
        }
    }
    return (long)k;
}

static const double lsm6_odr_hz[16] = {0, 12.5, 26, 52, 104, 208, 416, 833, 1660, 3330, 6660, 0, 0, 0, 0, 0};

static void lsm6_defaults(fake_lsm6_t *f)
{
    memset(f->regs, 0, sizeof f->regs);
    f->regs[LSM6_WHO_AM_I] = IMU_WHO_LSM6DS33;
    f->regs[LSM6_CTRL3_C] = LSM6_CTRL3_IF_INC;
    f->regs[0x18] = 0x38; /* CTRL9_XL */
    f->regs[LSM6_CTRL10_C] = 0x38;
    f->count = 0;
    f->head = 0;
    f->over_run = 0;
    f->pattern = 0;
    f->running = 0;
}

static void lsm6_update_mode(fake_lsm6_t *f)
{
    uint8_t mode = f->regs[LSM6_FIFO_CTRL5] & 0x07u;
    uint8_t odr_fifo = (f->regs[LSM6_FIFO_CTRL5] >> 3) & 0x0Fu;
    uint8_t odr_g = f->regs[LSM6_CTRL2_G] >> 4;
    uint8_t dec_g = (f->regs[LSM6_FIFO_CTRL3] >> 3) & 0x07u;
    uint8_t dec_xl = f->regs[LSM6_FIFO_CTRL3] & 0x07u;
    static const uint8_t dec_factor[8] = {0, 1, 2, 3, 4, 8, 16, 32};
    uint8_t run = mode == LSM6_FIFO_MODE_CONTINUOUS && odr_g != 0 && lsm6_odr_hz[odr_g] > 0 && dec_g == 1;
    if (mode == LSM6_FIFO_MODE_BYPASS) {
        f->count = 0;
        f->head = 0;
        f->over_run = 0;
        f->pattern = 0;
    }
    if (run && !f->running) {
        if (odr_fifo != odr_g) {
            f->config_errors++;
        }
        if (dec_xl != 0 && (f->regs[LSM6_CTRL1_XL] >> 4) != odr_g) {
            f->config_errors++; /* the accelerometer must run at the FIFO rate (decimated in the FIFO) */
        }
        f->running = 1;
        f->dec_xl = dec_factor[dec_xl];
        f->pat_words = (uint8_t)(3u + 3u * f->dec_xl);
        f->sample_k = 0;
        f->period_ns = 1e9 / (lsm6_odr_hz[odr_g] * (1.0 + f->odr_error));
        f->first_sample_ns = (double)fake_now_ns + f->period_ns;
        f->next_sample_ns = f->first_sample_ns;
    } else if (!run) {
        f->running = 0;
    }
}

static void lsm6_tick(void *ctx, uint64_t now_ns)
{
    fake_lsm6_t *f = (fake_lsm6_t *)ctx;
    while (f->running && f->next_sample_ns <= (double)now_ns) {
        unsigned w;
        unsigned nw = f->dec_xl && f->sample_k % f->dec_xl == 0 ? 6u : 3u; /* gyro, then accel if stored */
        while (f->count + nw > FAKE_LSM6_FIFO_WORDS) {
            /* continuous mode: the oldest data set (3 words) is overwritten and the pattern counter moves on with
             * it; with the accelerometer in the pattern that leaves the head inside a pattern */
            unsigned d = f->count < 3u ? f->count : 3u;
            f->head = (uint16_t)((f->head + d) % FAKE_LSM6_FIFO_WORDS);
            f->count = (uint16_t)(f->count - d);
            f->pattern = (uint16_t)((f->pattern + d) % f->pat_words);
            f->over_run = 1;
        }
        for (w = 0; w < nw; w++) {
            f->fifo[(f->head + f->count) % FAKE_LSM6_FIFO_WORDS] = (uint16_t)fake_imu_value(f->sample_k, w);
            f->count++;
        }
        f->sample_k++;
        f->next_sample_ns = f->first_sample_ns + (double)f->sample_k * f->period_ns;
    }
}

double fake_lsm6_sample_time_ns(const fake_lsm6_t *f, uint32_t k)
{
    return f->first_sample_ns + (double)k * f->period_ns;
}

static void advance_ptr(fake_lsm6_t *f)
{
    if (!(f->regs[LSM6_CTRL3_C] & LSM6_CTRL3_IF_INC)) {
        return;
    }
    if (f->ptr == LSM6_FIFO_DATA_OUT_H) {
        f->ptr = LSM6_FIFO_DATA_OUT_L; /* FIFO output rolls back so that a burst reads consecutive words */
    } else {
        f->ptr = (uint8_t)((f->ptr + 1u) & 0x7Fu);
    }
}

static void pop_word(fake_lsm6_t *f)
{
    if (f->count == 0) {
        f->config_errors++;
        return;
    }
    f->head = (uint16_t)((f->head + 1u) % FAKE_LSM6_FIFO_WORDS);
    f->count--;
    f->over_run = 0;
    f->pattern = (uint16_t)((f->pattern + 1u) % (f->pat_words ? f->pat_words : 3u));
    f->words_read++;
}

void fake_lsm6_drop_words(fake_lsm6_t *f, unsigned n)
{
    while (n--) {
        pop_word(f);
        f->words_read--;
    }
    f->over_run = 1;
}

static uint8_t read_reg(fake_lsm6_t *f, uint8_t reg)
{
    uint16_t diff = f->count & 0x0FFFu;
    switch (reg) {
    case LSM6_FIFO_STATUS1:
        return (uint8_t)diff;
    case LSM6_FIFO_STATUS2: {
        uint16_t fth = (uint16_t)(f->regs[LSM6_FIFO_CTRL1] | ((f->regs[LSM6_FIFO_CTRL2] & 0x0Fu) << 8));
        return (uint8_t)((diff >> 8) | (fth && f->count >= fth ? LSM6_ST2_FTH : 0) |
                         (f->over_run ? LSM6_ST2_OVER_RUN : 0) | (f->count == FAKE_LSM6_FIFO_WORDS ? LSM6_ST2_FULL : 0) |
                         (f->count == 0 ? LSM6_ST2_EMPTY : 0));
    }
    case LSM6_FIFO_STATUS3:
        return (uint8_t)f->pattern;
    case LSM6_FIFO_STATUS4:
        return (uint8_t)(f->pattern >> 8);
    case LSM6_FIFO_DATA_OUT_L:
        return f->count ? (uint8_t)f->fifo[f->head] : 0;
    case LSM6_FIFO_DATA_OUT_H: {
        uint8_t v = f->count ? (uint8_t)(f->fifo[f->head] >> 8) : 0;
        pop_word(f);
        return v;
    }
    default:
        return f->regs[reg & 0x7Fu];
    }
}

static void dev_write(void *ctx, const uint8_t *w, uint8_t n)
{
    fake_lsm6_t *f = (fake_lsm6_t *)ctx;
    uint8_t i;
    f->ptr = (uint8_t)(w[0] & 0x7Fu);
    for (i = 1; i < n; i++) {
        uint8_t reg = f->ptr;
        if (reg == LSM6_WHO_AM_I || (reg >= 0x1E && reg <= 0x3F)) {
            f->config_errors++; /* read-only */
        } else if (reg == LSM6_CTRL3_C && (w[i] & LSM6_CTRL3_SW_RESET)) {
            lsm6_defaults(f);
        } else {
            f->regs[reg] = w[i];
        }
        if (reg == LSM6_FIFO_CTRL5 || reg == LSM6_CTRL2_G || reg == LSM6_FIFO_CTRL3 || reg == LSM6_CTRL1_XL) {
            lsm6_update_mode(f);
        }
        advance_ptr(f);
    }
}

static void dev_read(void *ctx, uint8_t *r, uint8_t n)
{
    fake_lsm6_t *f = (fake_lsm6_t *)ctx;
    uint8_t i;
    for (i = 0; i < n; i++) {
        r[i] = read_reg(f, f->ptr);
        advance_ptr(f);
    }
}

void fake_lsm6_init(fake_lsm6_t *f, fake_i2c_bus_t *bus, uint8_t addr, double odr_error)
{
    memset(f, 0, sizeof *f);
    lsm6_defaults(f);
    f->odr_error = odr_error;
    f->dev.addr = addr;
    f->dev.write = dev_write;
    f->dev.read = dev_read;
    f->dev.ctx = f;
    fake_i2c_attach(bus, &f->dev);
    f->ticker.tick = lsm6_tick;
    f->ticker.ctx = f;
    fake_add_ticker(&f->ticker);
}
