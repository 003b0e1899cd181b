/*
 * Wheel node application logic, portable over hal.h (the AVR main loop and the host tests both drive it):
 * gyro FIFO -> GYRO/IMU/GYRO_ACCEL packets with the back-computed time of their first sample -> nRF24L01 (one packet in
 * flight, a small queue), STATUS at boot and every second.
 */
#ifndef IG_NODE_H
#define IG_NODE_H

#include <stdint.h>

#include "imu.h"
#include "nrf24.h"
#include "protocol.h"

#define NODE_TXQ 4u /* packets queued for the radio (the sensor FIFO holds the rest) */

/* Sample-time tracker: estimates (time of the next unread sample, sample period) from the FIFO level seen at each
 * status read. When the level has grown since the previous read, the newest sample arrived between the two
 * reads (a bracket); the next unread one is (level - 1) periods older. The prediction is moved only when it falls
 * outside a bracket, so it converges to the intersection of many brackets. Times are u32 microseconds plus an
 * 8-bit fraction; the period is in 1/256 us. */
typedef struct {
    uint8_t valid;      /* t_us/t_frac hold a phase */
    uint32_t t_us;      /* time of the next unread sample (the first of the next packet) */
    uint8_t t_frac;     /* ... fraction, 1/256 us */
    uint32_t dt_q8;     /* sample period estimate, 1/256 us */
    uint32_t dt_nom_q8; /* nominal period from the configured rate */
    uint16_t consumed;  /* sets read since the last reset (wraps) */
    uint8_t have_prev;
    uint32_t prev_poll_us; /* previous FIFO status read */
    uint16_t left;         /* sets still waiting after it */
    uint8_t have_est;
    uint32_t est_us;      /* middle of the bracket in which sample number est_idx arrived */
    uint16_t est_half_us; /* half its width */
    uint16_t est_idx;
    uint16_t resyncs;  /* phase restarts (first read, overruns, jumps) */
} ts_track_t;

void ts_init(ts_track_t *ts, uint16_t odr_hz);
/* A FIFO status read finishing at poll_us saw `sets` complete sets waiting. */
void ts_poll(ts_track_t *ts, uint32_t poll_us, uint16_t sets);
/* Time (micros) of the next unread set, updating the filter with the latest arrival estimate. */
uint32_t ts_take(ts_track_t *ts);
/* n sets were read. */
void ts_consume(ts_track_t *ts, uint8_t n);
/* Forget the phase (samples were lost); the period estimate is kept. */
void ts_reset(ts_track_t *ts);

typedef struct {
    uint8_t node_id;
    uint16_t seq;
    imu_t imu;
    uint8_t sensor_ok;
    uint8_t radio_ok;
    ts_track_t ts;
    uint16_t gyro_fs_dps, odr_hz, accel_fs_g;
    uint8_t accel;
    /* radio queue */
    uint8_t q[NODE_TXQ][PKT_MAX_LEN];
    uint8_t qlen[NODE_TXQ];
    uint8_t qhead, qcount;
    uint8_t tx_in_flight;
    uint32_t tx_start_us;
    nrf_config_t radio_cfg;
    uint8_t i2c_errors;
    uint8_t overrun_seen; /* the previous FIFO status read reported an overrun */
    /* status */
    proto_node_status_t status;
    uint32_t last_status_us;
    /* counters for tests and the debug port */
    uint32_t packets_sent, packets_built, polls;
} node_t;

typedef struct {
    uint8_t node_id;
    uint16_t gyro_fs_dps;
    uint16_t odr_hz;
    uint8_t accel; /* IMU_ACCEL_* (config.h WITH_ACCEL) */
    uint8_t accel_fs_g;
    uint16_t reset_count;
    uint8_t reset_cause;
    nrf_config_t radio;
} node_params_t;

/* Bring up the radio and the sensor and queue the boot STATUS packet. */
void node_init(node_t *n, const node_params_t *p);
/* One pass of the main loop: service the radio, read the FIFO, build packets, send STATUS once a second. */
void node_poll(node_t *n);

#endif
