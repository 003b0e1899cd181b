/* Reset cause (MCUSR, captured before anything clears it) and the reset counter in EEPROM. */
#ifndef IG_BOOT_H
#define IG_BOOT_H
#include <stdint.h>
/* MCUSR bits at reset: PORF 0x01, EXTRF 0x02, BORF 0x04, WDRF 0x08. When the bootloader has already cleared
 * MCUSR, Optiboot's copy in r2 is used. */
uint8_t boot_reset_cause(void);
/* Increment and return the reset counter (EEPROM word at address 0; an erased EEPROM starts at 0). */
uint16_t boot_count_reset(void);
#endif
