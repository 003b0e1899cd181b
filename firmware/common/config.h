/*
 * Build-time configuration (override with -DNAME=value, e.g. make NODE_DEFS=... or CFLAGS_EXTRA=...).
 * Everything a wheel node and the receiver must agree on lives here.
 */
#ifndef IG_CONFIG_H
#define IG_CONFIG_H

#define FW_VERSION 2 /* 2: GYRO_ACCEL packets (node), the receiver forwards them */

/* ---- radio (both programs) ---- */
#ifndef NRF_CHANNEL
#define NRF_CHANNEL 76 /* 2400 + 76 MHz */
#endif
/* 5-byte addresses: node i transmits to {NRF_ADDR_NODE0_LSB + i, NRF_ADDR_BASE bytes 0..3} (LSB first on the
 * wire, as the nRF24L01 registers take it). The receiver listens for node 0 on pipe 1 and for nodes 1..4 on
 * pipes 2..5 (pipes 2..5 share the upper four bytes with pipe 1, so only the LSB differs). */
#ifndef NRF_ADDR_BASE
#define NRF_ADDR_BASE 0xC2C2C2C2UL
#endif
#ifndef NRF_ADDR_NODE0_LSB
#define NRF_ADDR_NODE0_LSB 0xA5
#endif
#ifndef NRF_NODES
#define NRF_NODES 2 /* receiver: nodes 0 .. NRF_NODES-1 (at most 5) */
#endif

/* ---- wheel node ---- */
#ifndef NODE_ID
#define NODE_ID 0 /* 0 = left, 1 = right, up to 4 with the default receiver pipes */
#endif
/* Auto-retransmit delay in units of 250 us minus one (0 = 250 us, 1 = 500 us): left 250 us, right 500 us, so
 * that the two nodes' retries do not collide again (docs/protocol.md section 4). */
#ifndef NRF_ARD
#define NRF_ARD (NODE_ID == 0 ? 0 : 1)
#endif
#ifndef NRF_ARC
#define NRF_ARC 15
#endif
#ifndef GYRO_FS_DPS
#define GYRO_FS_DPS 2000 /* car wheels spin up to ~1500 dps */
#endif
#ifndef IMU_ODR_HZ
#define IMU_ODR_HZ 1660 /* LSM6DS33; the L3GD20H runs at its nearest rate (800 Hz max) */
#endif
/* Accelerometer (LSM6DS33 only; the L3GD20H has none and always sends GYRO packets):
 *  0: none, GYRO packets of 4 gyro samples;
 *  1: on every sample, IMU packets of 2 gyro + accel samples (use IMU_ODR_HZ <= 416 with two nodes);
 *  2: on every third sample (FIFO decimation 3: 553 Hz at 1.66 kHz), GYRO_ACCEL packets of 3 gyro samples and the
 *     accelerometer sample taken with the first (docs/protocol.md sections 1 and 4). */
#ifndef WITH_ACCEL
#define WITH_ACCEL 2
#endif
#ifndef ACCEL_FS_G
#define ACCEL_FS_G 16
#endif
#ifndef DEBUG_BAUD
#define DEBUG_BAUD 115200UL
#endif
/* Battery measurement: Vbat -> R_TOP -> ADC pin -> R_BOTTOM -> GND, against the internal 1.1 V reference. With
 * 100 k / 10 k the range is 0 .. 12.1 V (1S..3S LiPo) at 11.8 mV per count; put 100 nF from the pin to GND. */
#ifndef BATT_ADC_CHANNEL
#define BATT_ADC_CHANNEL 0 /* A0 */
#endif
#ifndef BATT_R_TOP_OHM
#define BATT_R_TOP_OHM 100000UL
#endif
#ifndef BATT_R_BOTTOM_OHM
#define BATT_R_BOTTOM_OHM 10000UL
#endif
#ifndef ADC_VREF_MV
#define ADC_VREF_MV 1100UL /* internal bandgap, +-10 % per chip: measure once and set it */
#endif

/* ---- receiver ---- */
#ifndef RECEIVER_BAUD
#define RECEIVER_BAUD 1000000UL /* exact at 16 MHz with U2X */
#endif
#ifndef UART_TX_RING /* power of two */
#ifdef IG_WHEEL_NODE
#define UART_TX_RING 128 /* debug text only */
#else
#define UART_TX_RING 512 /* 12 RADIO frames */
#endif
#endif

#endif
