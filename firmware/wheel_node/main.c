/*
 * Wheel node firmware (ATmega328P, 16 MHz, e.g. Arduino Nano): MinIMU-9 v5 (LSM6DS33) or v3 (L3GD20H) on I2C,
 * nRF24L01 on SPI, battery divider on A0, debug text on the UART (DEBUG_BAUD). See firmware/README.md.
 */
#include <avr/interrupt.h>
#include <avr/wdt.h>

#include "adc.h"
#include "boot.h"
#include "clock.h"
#include "config.h"
#include "hal.h"
#include "node.h"
#include "spi.h"
#include "twi.h"
#include "uart.h"

static node_t node;

static void put_u32(uint32_t v)
{
    char buf[11];
    uint8_t i = sizeof buf - 1;
    buf[i] = 0;
    do {
        buf[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v && i);
    uart_puts(buf + i);
}

static void put_kv(const char *key, uint32_t v)
{
    uart_puts(key);
    put_u32(v);
}

int main(void)
{
    node_params_t p;
    uint32_t last_debug;
    clock_init();
    spi_init();
    twi_init(400000UL);
    uart_init(DEBUG_BAUD);
    adc_init(BATT_ADC_CHANNEL);
    sei();
    wdt_enable(WDTO_500MS);
    hal_delay_ms(100); /* nRF24L01 power-on reset */

    p.node_id = NODE_ID;
    p.gyro_fs_dps = GYRO_FS_DPS;
    p.odr_hz = IMU_ODR_HZ;
    p.accel = WITH_ACCEL;
    p.accel_fs_g = ACCEL_FS_G;
    p.reset_cause = boot_reset_cause();
    p.reset_count = boot_count_reset();
    p.radio.channel = NRF_CHANNEL;
    p.radio.addr[0] = (uint8_t)(NRF_ADDR_NODE0_LSB + NODE_ID);
    p.radio.addr[1] = (uint8_t)(NRF_ADDR_BASE);
    p.radio.addr[2] = (uint8_t)(NRF_ADDR_BASE >> 8);
    p.radio.addr[3] = (uint8_t)(NRF_ADDR_BASE >> 16);
    p.radio.addr[4] = (uint8_t)(NRF_ADDR_BASE >> 24);
    p.radio.rx_pipes = 1;
    p.radio.ard = NRF_ARD;
    p.radio.arc = NRF_ARC;
    node_init(&node, &p);

    put_kv("wheel node ", NODE_ID);
    put_kv(" fw ", FW_VERSION);
    put_kv(" reset_cause ", p.reset_cause);
    put_kv(" resets ", p.reset_count);
    put_kv(" who ", node.imu.who);
    put_kv(" odr ", node.imu.odr_hz);
    put_kv(" radio ", node.radio_ok);
    uart_puts("\r\n");

    last_debug = hal_micros();
    for (;;) {
        wdt_reset();
        node_poll(&node);
        if ((uint32_t)(hal_micros() - last_debug) >= 1000000UL) {
            last_debug += 1000000UL;
            put_kv("seq ", node.seq);
            put_kv(" sent ", node.packets_sent);
            put_kv(" txfail ", node.status.tx_failures);
            put_kv(" ovf ", node.status.fifo_overflows);
            put_kv(" mv ", node.status.battery_mv);
            put_kv(" resync ", node.ts.resyncs);
            put_kv(" dt_q8 ", node.ts.dt_q8);
            uart_puts("\r\n");
        }
    }
}
