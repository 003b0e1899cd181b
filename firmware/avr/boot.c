#include "boot.h"

#include <avr/eeprom.h>
#include <avr/io.h>
#include <avr/wdt.h>

uint8_t boot_mcusr __attribute__((section(".noinit")));
uint8_t boot_r2 __attribute__((section(".noinit")));

/* Runs from .init3, before the C runtime touches r2 or the watchdog can fire again: a watchdog reset leaves the
 * watchdog running with its shortest timeout, so it is switched off here and enabled again by main. */
void boot_capture(void) __attribute__((naked, used, section(".init3")));
void boot_capture(void)
{
    __asm__ __volatile__("sts boot_r2, r2\n\t" ::: "memory");
    boot_mcusr = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

uint8_t boot_reset_cause(void)
{
    uint8_t cause = (uint8_t)(boot_mcusr & 0x0Fu);
    if (cause == 0) {
        cause = (uint8_t)(boot_r2 & 0x0Fu);
    }
    return cause;
}

#define EE_RESET_COUNT ((uint16_t *)0)

uint16_t boot_count_reset(void)
{
    uint16_t n = (uint16_t)(eeprom_read_word(EE_RESET_COUNT) + 1u); /* 0xFFFF (erased) + 1 = 0 */
    eeprom_update_word(EE_RESET_COUNT, n);
    return n;
}
