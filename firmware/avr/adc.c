#include "adc.h"

#include <avr/io.h>

void adc_init(uint8_t channel)
{
    ADMUX = (uint8_t)((1 << REFS1) | (1 << REFS0) | (channel & 0x0Fu));
    ADCSRA = (1 << ADEN) | (1 << ADPS2) | (1 << ADPS1) | (1 << ADPS0);
    if (channel < 6) {
        DIDR0 = (uint8_t)(1u << channel); /* digital input off on the analog pin */
    }
    (void)adc_read(channel); /* the first conversion after selecting the reference is not accurate */
}

uint16_t adc_read(uint8_t channel)
{
    ADMUX = (uint8_t)((ADMUX & 0xF0u) | (channel & 0x0Fu));
    ADCSRA |= (1 << ADSC);
    while (ADCSRA & (1 << ADSC)) {
    }
    return ADC;
}
