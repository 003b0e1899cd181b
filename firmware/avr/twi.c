#include "twi.h"

#include <avr/io.h>
#include <util/twi.h>

static uint8_t twbr_value;

void twi_init(uint32_t scl_hz)
{
    /* SCL = F_CPU / (16 + 2 * TWBR * prescaler); prescaler 1. 400 kHz -> TWBR 12. The MinIMU-9 boards carry
     * their own pull-ups, so the AVR's are left off. */
    TWSR = 0;
    twbr_value = (uint8_t)((F_CPU / scl_hz - 16u) / 2u);
    TWBR = twbr_value;
    TWCR = (1 << TWEN);
}

/* Wait for TWINT: gives up after 65536 polls, about 25 ms (a byte takes 23 us at 400 kHz). */
static uint8_t wait_int(void)
{
    uint16_t n = 0;
    while (!(TWCR & (1 << TWINT))) {
        if (++n == 0) {
            return 1;
        }
    }
    return 0;
}

static void stop(void)
{
    uint16_t n = 0;
    TWCR = (1 << TWINT) | (1 << TWEN) | (1 << TWSTO);
    while (TWCR & (1 << TWSTO)) {
        if (++n == 0) {
            /* Bus stuck: reset the TWI unit. */
            TWCR = 0;
            TWBR = twbr_value;
            TWCR = (1 << TWEN);
            return;
        }
    }
}

static uint8_t start(uint8_t sla)
{
    TWCR = (1 << TWINT) | (1 << TWSTA) | (1 << TWEN);
    if (wait_int() || (TW_STATUS != TW_START && TW_STATUS != TW_REP_START)) {
        return 1;
    }
    TWDR = sla;
    TWCR = (1 << TWINT) | (1 << TWEN);
    if (wait_int()) {
        return 1;
    }
    return (uint8_t)(TW_STATUS != ((sla & 1u) ? TW_MR_SLA_ACK : TW_MT_SLA_ACK));
}

uint8_t twi_xfer(uint8_t addr, const uint8_t *w, uint8_t wlen, uint8_t *r, uint8_t rlen)
{
    uint8_t i;
    if (wlen) {
        if (start((uint8_t)(addr << 1))) {
            goto fail;
        }
        for (i = 0; i < wlen; i++) {
            TWDR = w[i];
            TWCR = (1 << TWINT) | (1 << TWEN);
            if (wait_int() || TW_STATUS != TW_MT_DATA_ACK) {
                goto fail;
            }
        }
    }
    if (rlen) {
        if (start((uint8_t)((addr << 1) | 1u))) {
            goto fail;
        }
        for (i = 0; i < rlen; i++) {
            /* ACK every byte but the last */
            TWCR = (uint8_t)((1 << TWINT) | (1 << TWEN) | (i + 1u < rlen ? (1 << TWEA) : 0));
            if (wait_int()) {
                goto fail;
            }
            r[i] = TWDR;
        }
    }
    stop();
    return 0;
fail:
    stop();
    return 1;
}
