#include "clock.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#if F_CPU != 16000000UL
#error "clock.c assumes F_CPU = 16 MHz (Timer1 / 8 = 0.5 us)"
#endif

static volatile uint32_t overflows; /* 32768 us each */

ISR(TIMER1_OVF_vect)
{
    overflows++;
}

void clock_init(void)
{
    TCCR1A = 0;
    TCCR1B = (1 << CS11); /* normal mode, clk/8 */
    TCNT1 = 0;
    TIFR1 = (1 << TOV1);
    TIMSK1 = (1 << TOIE1);
}

uint32_t clock_micros(void)
{
    uint8_t sreg = SREG;
    uint16_t ticks;
    uint32_t ovf;
    cli();
    ticks = TCNT1;
    ovf = overflows;
    /* An overflow that happened after cli() but before the TCNT1 read is still pending. */
    if ((TIFR1 & (1 << TOV1)) && ticks < 0x8000u) {
        ovf++;
    }
    SREG = sreg;
    return (ovf << 15) + (ticks >> 1);
}
