/* Wheel node application logic: see node.h. */
#include "node.h"

#include <string.h>

#include "config.h"
#include "hal.h"

#define NODE_TX_TIMEOUT_US 20000UL  /* 15 retries x 500 us + air time is < 9 ms */
#define NODE_STATUS_PERIOD_US 1000000UL
#define NODE_I2C_ERRORS_MAX 8u
#define TS_BACKLOG_SETS 8u /* more sets than this between the newest and the next unread: no filter update */

/* ------------------------------------------------------------------ sample-time tracker */

void ts_init(ts_track_t *ts, uint16_t odr_hz)
{
    ts->dt_nom_q8 = (256000000UL + odr_hz / 2u) / odr_hz;
    ts->dt_q8 = ts->dt_nom_q8;
    ts->resyncs = 0;
    ts_reset(ts);
}

void ts_reset(ts_track_t *ts)
{
    ts->valid = 0;
    ts->have_prev = 0;
    ts->have_est = 0;
    ts->consumed = 0;
    ts->left = 0;
    ts->t_us = 0;
    ts->t_frac = 0;
}

/* (t_us, t_frac) += q8 / 256 us, q8 signed. */
static void t_add_q8(ts_track_t *ts, int32_t q8)
{
    int32_t total = (int32_t)ts->t_frac + q8;
    int32_t whole = total >= 0 ? total / 256 : -((-total + 255) / 256);
    ts->t_us += (uint32_t)whole;
    ts->t_frac = (uint8_t)(total - whole * 256);
}

void ts_poll(ts_track_t *ts, uint32_t poll_us, uint16_t sets)
{
    uint32_t dt_us = ts->dt_q8 >> 8;
    if (sets > 0 && (!ts->have_prev || sets > ts->left)) {
        /* A set arrived since the previous read (or we know nothing): the newest one came in
         * (max(prev, poll - dt), poll]. */
        uint32_t window = ts->have_prev ? poll_us - ts->prev_poll_us : dt_us;
        if (window > dt_us) {
            window = dt_us;
        }
        ts->est_us = poll_us - window / 2u;
        ts->est_half_us = (uint16_t)(window / 2u);
        ts->est_idx = (uint16_t)(ts->consumed + sets - 1u);
        ts->have_est = 1;
    }
    ts->have_prev = 1;
    ts->prev_poll_us = poll_us;
    ts->left = sets;
}

uint32_t ts_take(ts_track_t *ts)
{
    if (ts->have_est) {
        /* Measured time of the next unread set, relative to the prediction, in 1/256 us. */
        uint16_t k = (uint16_t)(ts->est_idx - ts->consumed); /* sets between it and the newest */
        int32_t back_q8 = (int32_t)((uint32_t)k * ts->dt_q8);
        int32_t d_us = (int32_t)(ts->est_us - ts->t_us);
        int32_t r_q8 = 0;
        uint8_t resync = !ts->valid || k > 4096u || d_us > 4000000L || d_us < -4000000L;
        if (!resync) {
            r_q8 = d_us * 256 - (int32_t)ts->t_frac - back_q8;
            if (r_q8 > (int32_t)(3u * ts->dt_q8) || r_q8 < -(int32_t)(3u * ts->dt_q8)) {
                resync = 1;
            }
        }
        if (resync) {
            ts->t_us = ts->est_us;
            ts->t_frac = 0;
            t_add_q8(ts, -back_q8);
            ts->valid = 1;
            ts->resyncs++;
        } else if (k > TS_BACKLOG_SETS) {
            /* A backlog (after a radio stall): the measurement is k periods away from the sample it dates, so
             * any period error is multiplied by k. Keep predicting until the backlog is gone. */
        } else {
            /* The newest set arrived inside the bracket (prev poll, this poll]: correct the prediction only by
             * how far it falls outside (half of it at once), and the period by 1/64 of that correction. Brackets
             * are hard facts, so this converges to their intersection instead of averaging their midpoints
             * (which a main loop locked to the sample clock would bias). */
            int32_t lim = (int32_t)(ts->dt_nom_q8 / 25u); /* +-4 % around the nominal rate */
            int32_t half_q8 = (int32_t)ts->est_half_us * 256;
            int32_t v_q8 = r_q8 > half_q8 ? r_q8 - half_q8 : (r_q8 < -half_q8 ? r_q8 + half_q8 : 0);
            int32_t c_q8 = v_q8 / 2;
            int32_t dt = (int32_t)ts->dt_q8 + c_q8 / 64;
            t_add_q8(ts, c_q8);
            if (dt > (int32_t)ts->dt_nom_q8 + lim) dt = (int32_t)ts->dt_nom_q8 + lim;
            if (dt < (int32_t)ts->dt_nom_q8 - lim) dt = (int32_t)ts->dt_nom_q8 - lim;
            ts->dt_q8 = (uint32_t)dt;
        }
        ts->have_est = 0;
    } else if (!ts->valid) {
        ts->t_us = ts->prev_poll_us;
        ts->t_frac = 0;
        ts->valid = 1;
        ts->resyncs++;
    }
    return ts->t_us + (ts->t_frac >= 128u ? 1u : 0u);
}

void ts_consume(ts_track_t *ts, uint8_t n)
{
    t_add_q8(ts, (int32_t)((uint32_t)n * ts->dt_q8));
    ts->consumed = (uint16_t)(ts->consumed + n);
    ts->left = ts->left >= n ? (uint16_t)(ts->left - n) : 0u;
}

/* ------------------------------------------------------------------ radio queue */

static uint8_t *q_slot(node_t *n)
{
    if (n->qcount >= NODE_TXQ) {
        return 0;
    }
    return n->q[(uint8_t)((n->qhead + n->qcount) % NODE_TXQ)];
}

static void q_commit(node_t *n, uint8_t len)
{
    n->qlen[(uint8_t)((n->qhead + n->qcount) % NODE_TXQ)] = len;
    n->qcount++;
    n->packets_built++;
}

static void radio_service(node_t *n)
{
    if (n->tx_in_flight) {
        uint8_t r = nrf_tx_poll();
        if (r == NRF_TX_SENT) {
            n->packets_sent++;
            n->tx_in_flight = 0;
        } else if (r == NRF_TX_FAILED) {
            n->status.tx_failures++;
            n->tx_in_flight = 0;
        } else if ((uint32_t)(hal_micros() - n->tx_start_us) > NODE_TX_TIMEOUT_US) {
            /* No TX_DS/MAX_RT in time: the radio lost its configuration (brown-out) or is absent. Count the
             * packet as failed and set the radio up again. */
            n->status.tx_failures++;
            n->radio_ok = (uint8_t)(nrf_init_ptx(&n->radio_cfg) == 0);
            n->tx_in_flight = 0;
        }
    }
    if (!n->tx_in_flight && n->qcount > 0) {
        nrf_tx_start(n->q[n->qhead], n->qlen[n->qhead]);
        n->tx_in_flight = 1;
        n->tx_start_us = hal_micros();
        n->qhead = (uint8_t)((n->qhead + 1u) % NODE_TXQ);
        n->qcount--;
    }
}

/* ------------------------------------------------------------------ packets */

static void make_header(node_t *n, proto_header_t *h, uint8_t type, uint32_t t_us)
{
    h->type = type;
    h->node = n->node_id;
    h->seq = n->seq++;
    h->t_us = t_us;
    h->cfg = n->imu.cfg;
}

static uint8_t queue_status(node_t *n)
{
    uint8_t *slot = q_slot(n);
    proto_header_t h;
    if (!slot) {
        return 0;
    }
    n->status.battery_mv = hal_battery_mv();
    n->status.sensor_id = n->sensor_ok ? n->imu.who : 0u;
    make_header(n, &h, PKT_STATUS, hal_micros());
    q_commit(n, proto_pack_status(slot, &h, &n->status));
    return 1;
}

static void sensor_start(node_t *n)
{
    n->sensor_ok = 0;
    if (imu_detect(&n->imu) && imu_configure(&n->imu, n->gyro_fs_dps, n->odr_hz, n->accel, (uint8_t)n->accel_fs_g) == 0) {
        n->sensor_ok = 1;
        ts_init(&n->ts, n->imu.odr_hz);
    }
}

static void sensor_service(node_t *n)
{
    imu_fifo_t st;
    uint8_t batch;
    uint8_t type;
    uint8_t bytes;
    uint8_t r;
    /* The FIFO level is read on every pass, even when the radio queue is full and the samples have to wait in
     * the sensor FIFO: each read narrows down when the newest sample arrived. */
    if (imu_fifo_status(&n->imu, &st)) {
        if (++n->i2c_errors >= NODE_I2C_ERRORS_MAX) {
            n->sensor_ok = 0; /* detected again at the next status period */
            n->i2c_errors = 0;
        }
        return;
    }
    n->i2c_errors = 0;
    if (st.overrun) {
        /* Samples were overwritten: the phase is lost (again). Counted once per episode. */
        if (!n->overrun_seen) {
            n->status.fifo_overflows++;
        }
        ts_reset(&n->ts);
    }
    /* The episode lasts while the FIFO stays (nearly) full: realigning a pattern clears OVER_RUN for a moment. */
    n->overrun_seen = (uint8_t)(st.overrun || (n->overrun_seen && st.near_full));
    ts_poll(&n->ts, hal_micros() - st.tail_us, st.sets);
    /* One packet per 24-byte FIFO burst: 4 gyro samples (GYRO), 2 gyro + accelerometer samples (IMU), or one
     * decimation-3 pattern, 3 gyro samples and the accelerometer sample of the first (GYRO_ACCEL). */
    if (n->imu.accel == IMU_ACCEL_DEC3) {
        batch = PKT_GYRO_ACCEL_MAX_SAMPLES;
        type = PKT_GYRO_ACCEL;
    } else if (n->imu.accel) {
        batch = PKT_IMU_MAX_SAMPLES;
        type = PKT_IMU;
    } else {
        batch = PKT_GYRO_MAX_SAMPLES;
        type = PKT_GYRO;
    }
    bytes = (uint8_t)(batch / n->imu.pattern_sets * n->imu.pattern_words * 2u);
    while (st.sets >= batch) {
        uint8_t *slot = q_slot(n);
        proto_header_t h;
        if (!slot) {
            break;
        }
        make_header(n, &h, type, ts_take(&n->ts));
        proto_pack_header(slot, &h);
        r = imu_fifo_read(&n->imu, slot + PKT_HDR_LEN, batch);
        if (r) {
            if (r == 2) {
                /* a full FIFO overwrote its oldest data set under the read: those samples are lost (the next
                 * status read realigns to a pattern) */
                n->status.fifo_overflows++;
            }
            n->seq--; /* nothing was queued */
            ts_reset(&n->ts);
            break;
        }
        ts_consume(&n->ts, batch);
        st.sets = (uint16_t)(st.sets - batch);
        q_commit(n, (uint8_t)(PKT_HDR_LEN + bytes));
        radio_service(n);
    }
}

void node_init(node_t *n, const node_params_t *p)
{
    memset(n, 0, sizeof(*n));
    n->node_id = p->node_id;
    n->gyro_fs_dps = p->gyro_fs_dps;
    n->odr_hz = p->odr_hz;
    n->accel = p->accel;
    n->accel_fs_g = p->accel_fs_g;
    n->status.reset_count = p->reset_count;
    n->status.reset_cause = p->reset_cause;
    n->status.fw_version = FW_VERSION;
    n->radio_cfg = p->radio;
    n->radio_ok = (uint8_t)(nrf_init_ptx(&n->radio_cfg) == 0);
    sensor_start(n);
    if (!n->sensor_ok) {
        /* cfg still tells the host what we would send */
        n->imu.cfg = proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, ODR_1660);
    }
    n->last_status_us = hal_micros();
    queue_status(n);
    radio_service(n);
}

void node_poll(node_t *n)
{
    uint32_t now;
    n->polls++;
    radio_service(n);
    if (n->sensor_ok) {
        sensor_service(n);
    }
    now = hal_micros();
    if ((uint32_t)(now - n->last_status_us) >= NODE_STATUS_PERIOD_US) {
        if (!n->sensor_ok) {
            sensor_start(n);
            if (!n->sensor_ok) {
                n->imu.cfg = proto_cfg(GYRO_FS_2000, ACCEL_FS_16G, ODR_1660);
            }
        }
        if (queue_status(n)) {
            n->last_status_us += NODE_STATUS_PERIOD_US;
            if ((uint32_t)(now - n->last_status_us) >= NODE_STATUS_PERIOD_US) {
                n->last_status_us = now; /* fell behind (long stall): do not send a burst */
            }
        }
        radio_service(n);
    }
}
