/* Timer1-based micros(): 16 MHz / 8 = 0.5 us ticks, overflow interrupt every 32.768 ms. */
#ifndef IG_CLOCK_H
#define IG_CLOCK_H
#include <stdint.h>
void clock_init(void);
uint32_t clock_micros(void);
#endif
