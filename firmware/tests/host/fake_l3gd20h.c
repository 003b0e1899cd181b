/* L3GD20H register model: auto-increment only with the sub-address MSB set; FIFO (32 levels) in stream mode,
 * popped when OUT_Z_H is read; the output address rolls back from 0x2D to 0x28. */
#include <string.h>

#include "fake_imu.h"
#include "imu.h"

static void l3g_update(fake_l3g_t *f)
{
    uint8_t ctrl1 = f->regs[L3G_CTRL1];
    uint8_t fm = f->regs[L3G_FIFO_CTRL] & 0xE0u;
    uint8_t fifo_en = (f->regs[L3G_CTRL5] & L3G_CTRL5_FIFO_EN) != 0;
    static const double odr[4] = {100, 200, 400, 800};
    uint8_t run = (ctrl1 & 0x08u) && (ctrl1 & 0x07u) == 0x07u && fifo_en && fm == L3G_FIFO_MODE_STREAM;
    if (f->regs[L3G_LOW_ODR] & 0x01u) {
        f->config_errors++; /* we never use the low rates */
    }
    if (fm == L3G_FIFO_MODE_BYPASS || !fifo_en) {
        f->count = 0;
        f->head = 0;
        f->ovrn = 0;
    }
    if (run && !f->running) {
        f->running = 1;
        f->sample_k = 0;
        f->period_ns = 1e9 / (odr[ctrl1 >> 6] * (1.0 + f->odr_error));
        f->first_sample_ns = (double)fake_now_ns + f->period_ns;
        f->next_sample_ns = f->first_sample_ns;
    } else if (!run) {
        f->running = 0;
    }
}

static void l3g_tick(void *ctx, uint64_t now_ns)
{
    fake_l3g_t *f = (fake_l3g_t *)ctx;
    while (f->running && f->next_sample_ns <= (double)now_ns) {
        unsigned w;
        if (f->count == FAKE_L3G_LEVELS) {
            f->head = (uint8_t)((f->head + 1u) % FAKE_L3G_LEVELS);
            f->count--;
            f->ovrn = 1;
        }
        for (w = 0; w < 3; w++) {
            f->fifo[(f->head + f->count) % FAKE_L3G_LEVELS][w] = fake_imu_value(f->sample_k, w);
        }
        f->count++;
        f->sample_k++;
        f->next_sample_ns = f->first_sample_ns + (double)f->sample_k * f->period_ns;
    }
}

double fake_l3g_sample_time_ns(const fake_l3g_t *f, uint32_t k)
{
    return f->first_sample_ns + (double)k * f->period_ns;
}

static uint8_t read_reg(fake_l3g_t *f, uint8_t reg)
{
    if (reg >= L3G_OUT_X_L && reg <= L3G_OUT_X_L + 5u) {
        unsigned idx = reg - L3G_OUT_X_L;
        int16_t v = f->count ? f->fifo[f->head][idx / 2u] : 0;
        uint8_t b = (idx & 1u) ? (uint8_t)((uint16_t)v >> 8) : (uint8_t)v;
        if (idx == 5u) {
            if (f->count) {
                f->head = (uint8_t)((f->head + 1u) % FAKE_L3G_LEVELS);
                f->count--;
                f->ovrn = 0;
            } else {
                f->config_errors++;
            }
        }
        return b;
    }
    if (reg == L3G_FIFO_SRC) {
        uint8_t fth = f->regs[L3G_FIFO_CTRL] & 0x1Fu;
        return (uint8_t)((f->count & 0x1Fu) | (f->count == 0 ? L3G_SRC_EMPTY : 0) | (f->ovrn ? L3G_SRC_OVRN : 0) |
                         (fth && f->count >= fth ? L3G_SRC_FTH : 0));
    }
    return f->regs[reg & 0x3Fu];
}

static void advance_ptr(fake_l3g_t *f)
{
    if (!f->autoinc) {
        return;
    }
    if (f->ptr == L3G_OUT_X_L + 5u && (f->regs[L3G_CTRL5] & L3G_CTRL5_FIFO_EN)) {
        f->ptr = L3G_OUT_X_L;
    } else {
        f->ptr = (uint8_t)((f->ptr + 1u) & 0x3Fu);
    }
}

static void dev_write(void *ctx, const uint8_t *w, uint8_t n)
{
    fake_l3g_t *f = (fake_l3g_t *)ctx;
    uint8_t i;
    f->autoinc = (w[0] & 0x80u) != 0;
    f->ptr = (uint8_t)(w[0] & 0x3Fu);
    for (i = 1; i < n; i++) {
        uint8_t reg = f->ptr;
        if (reg == L3G_WHO_AM_I || (reg >= 0x26 && reg <= 0x2D) || reg == L3G_FIFO_SRC) {
            f->config_errors++;
        } else {
            f->regs[reg] = w[i];
        }
        l3g_update(f);
        advance_ptr(f);
    }
}

static void dev_read(void *ctx, uint8_t *r, uint8_t n)
{
    fake_l3g_t *f = (fake_l3g_t *)ctx;
    uint8_t i;
    for (i = 0; i < n; i++) {
        r[i] = read_reg(f, f->ptr);
        advance_ptr(f);
    }
}

void fake_l3g_init(fake_l3g_t *f, fake_i2c_bus_t *bus, uint8_t addr, double odr_error)
{
    memset(f, 0, sizeof *f);
    f->regs[L3G_WHO_AM_I] = IMU_WHO_L3GD20H;
    f->regs[L3G_CTRL1] = 0x07; /* power-down, axes on */
    f->odr_error = odr_error;
    f->dev.addr = addr;
    f->dev.write = dev_write;
    f->dev.read = dev_read;
    f->dev.ctx = f;
    fake_i2c_attach(bus, &f->dev);
    f->ticker.tick = l3g_tick;
    f->ticker.ctx = f;
    fake_add_ticker(&f->ticker);
}
