/* simavr plumbing: see simavr_glue.h. */
#include "simavr_glue.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_ioport.h"
#include "avr_spi.h"
#include "avr_uart.h"
#include "sim_cycle_timers.h"
#include "sim_elf.h"

#include "fake_hal.h"

avr_t *glue_avr;
static fake_nrf_t *radio;
static uint8_t *uart_buf;
static size_t uart_cap, *uart_len;

uint64_t glue_now_ns(void)
{
    return (uint64_t)((double)glue_avr->cycle * (1e9 / GLUE_F_HZ));
}

void glue_sync_clock(void)
{
    uint64_t t = glue_now_ns();
    if (t > fake_now_ns) {
        fake_advance_ns(t - fake_now_ns);
    }
}

avr_t *glue_load(const char *elf_path)
{
    elf_firmware_t fw;
    uint32_t flags = 0;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf_path, &fw) != 0) {
        fprintf(stderr, "cannot read %s\n", elf_path);
        exit(1);
    }
    strcpy(fw.mmcu, "atmega328p");
    fw.frequency = (uint32_t)GLUE_F_HZ;
    glue_avr = avr_make_mcu_by_name(fw.mmcu);
    if (!glue_avr) {
        fprintf(stderr, "simavr has no atmega328p core\n");
        exit(1);
    }
    avr_init(glue_avr);
    avr_load_firmware(glue_avr, &fw);
    glue_avr->frequency = (uint32_t)GLUE_F_HZ;
    avr_ioctl(glue_avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags); /* no stdio echo, no sleeping in polls */
    return glue_avr;
}

static void spi_out_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    glue_sync_clock();
    avr_raise_irq(avr_io_getirq(glue_avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_INPUT),
                  fake_nrf_spi(radio, (uint8_t)value));
}

static void csn_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    glue_sync_clock();
    fake_nrf_set_csn(radio, (uint8_t)(value != 0));
}

static void ce_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    glue_sync_clock();
    fake_nrf_set_ce(radio, (uint8_t)(value != 0));
}

/* simavr 1.6 completes every SPI byte 100 us after SPDR is written, whatever the clock divider (a fixed
 * avr_cycle_timer_register_usec(100) in its avr_spi.c), which would make SPI code 100 times slower than on the
 * chip. Wrap its SPDR write handler and pull that completion in to 16 cycles (8 bits at F_CPU / 2 = 8 MHz). */
#define SPDR_DATA_ADDR 0x4E
#define SPI_BYTE_CYCLES 16
static avr_io_write_t spdr_write_orig;

static void spdr_write_fast(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    avr_cycle_timer_slot_p slot;
    spdr_write_orig(a, addr, v, param);
    for (slot = a->cycle_timers.timer; slot; slot = slot->next) {
        if (slot->param == param && slot->when > a->cycle + SPI_BYTE_CYCLES) {
            avr_cycle_timer_t cb = slot->timer;
            avr_cycle_timer_register(a, SPI_BYTE_CYCLES, cb, param); /* replaces the pending one */
            break;
        }
    }
}

void glue_attach_nrf(fake_nrf_t *r)
{
    radio = r;
    avr_irq_register_notify(avr_io_getirq(glue_avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_OUTPUT), spi_out_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(glue_avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 2), csn_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(glue_avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1), ce_cb, NULL);
    spdr_write_orig = glue_avr->io[AVR_DATA_TO_IO(SPDR_DATA_ADDR)].w.c;
    if (!spdr_write_orig) {
        fprintf(stderr, "no SPDR write handler in this simavr\n");
        exit(1);
    }
    glue_avr->io[AVR_DATA_TO_IO(SPDR_DATA_ADDR)].w.c = spdr_write_fast;
}

static void uart_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (*uart_len == uart_cap) {
        fprintf(stderr, "uart capture full\n");
        exit(1);
    }
    uart_buf[(*uart_len)++] = (uint8_t)value;
}

void glue_capture_uart(uint8_t *buf, size_t cap, size_t *len)
{
    uart_buf = buf;
    uart_cap = cap;
    uart_len = len;
    *len = 0;
    avr_irq_register_notify(avr_io_getirq(glue_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_cb, NULL);
}

int glue_run_until(uint64_t cycles)
{
    while (glue_avr->cycle < cycles) {
        int state = avr_run(glue_avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "firmware stopped (state %d) at cycle %llu\n", state,
                    (unsigned long long)glue_avr->cycle);
            return 1;
        }
    }
    return 0;
}
