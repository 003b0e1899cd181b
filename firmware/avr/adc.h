/* ADC against the internal 1.1 V bandgap, clk/128 (125 kHz, 104 us a conversion). */
#ifndef IG_ADC_H
#define IG_ADC_H
#include <stdint.h>
void adc_init(uint8_t channel);
uint16_t adc_read(uint8_t channel); /* 0..1023 */
#endif
