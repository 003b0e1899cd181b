/* Receiver application logic: see rx.h. */
#include "rx.h"

#include <string.h>

#include "config.h"
#include "hal.h"

#define RX_STATUS_PERIOD_US 1000000UL
#define QMASK (RX_QUEUE - 1u)

void rx_init(rx_t *rx, const nrf_config_t *cfg)
{
    memset(rx, 0, sizeof(*rx));
    rx->st.fw_version = FW_VERSION;
    rx->st.channel = cfg->channel;
    rx->cfg = *cfg;
    rx->radio_ok = (uint8_t)(nrf_init_prx(cfg) == 0);
    rx->last_status_us = hal_micros();
    rx->uptime_last_us = rx->last_status_us;
}

void rx_reinit(rx_t *rx)
{
    rx->radio_ok = (uint8_t)(nrf_init_prx(&rx->cfg) == 0);
    rx->radio_reinits++;
    rx->config_lost = 0;
}

void rx_radio_poll(rx_t *rx)
{
    uint8_t k;
    uint8_t st;
    if (rx->check_config) {
        rx->check_config = 0;
        if (!rx->radio_ok || nrf_read_reg(NRF_CONFIG) != NRF_PRX_CONFIG) {
            rx->config_lost = 1; /* absent at boot, or a brown-out reset it to power-down */
        }
    }
    if (!rx->radio_ok) {
        return;
    }
    st = nrf_status();
    if ((st & NRF_RX_P_NO_MASK) == NRF_RX_P_NO_EMPTY) {
        return;
    }
    if (nrf_read_reg(NRF_FIFO_STATUS) & NRF_FIFO_RX_FULL) {
        /* All three slots full: while it stays full the radio does not acknowledge, so the nodes retry (a loss
         * only if that outlasts their 15 retries). */
        rx->rx_overflows++;
    }
    /* Everything waiting now (at most the three the FIFO holds, plus what arrives meanwhile). */
    for (k = 0; k < 4; k++) {
        uint8_t pipe;
        uint32_t t_seen = hal_micros(); /* the packet read next was in the FIFO at this time */
        uint8_t head = rx->q_head;
        rx_packet_t *slot = &rx->q[head & QMASK];
        uint8_t len;
        if ((uint8_t)(head - rx->q_tail) >= RX_QUEUE) {
            /* Queue full: drop the packet in the radio, or it would block the FIFO. */
            uint8_t junk[NRF_MAX_PAYLOAD];
            len = nrf_rx_read(junk, &pipe);
            if (len == 0) {
                break;
            }
            rx->packets_rx++;
            rx->queue_drops++;
            continue;
        }
        len = nrf_rx_read(slot->data, &pipe);
        if (len == 0) {
            break;
        }
        rx->packets_rx++;
        slot->len = len;
        slot->t_us = t_seen;
        rx->q_head = (uint8_t)(head + 1u);
    }
}

static void update_uptime(rx_t *rx, uint32_t now)
{
    rx->uptime_rem_us += now - rx->uptime_last_us;
    rx->uptime_last_us = now;
    rx->st.uptime_ms += rx->uptime_rem_us / 1000u;
    rx->uptime_rem_us %= 1000u;
}

uint8_t rx_poll(rx_t *rx)
{
    uint8_t frame[FRAME_ENC_MAX];
    uint32_t now;
    uint8_t n;
    /* At most three frames a pass so that the status frame is never starved. */
    for (n = 0; n < 3 && rx->q_tail != rx->q_head; n++) {
        rx_packet_t *p = &rx->q[rx->q_tail & QMASK];
        if (p->len == NRF_RX_BAD || proto_packet_check(p->data, p->len) != PKT_OK) {
            rx->st.bad_packets++;
        } else {
            uint8_t flen = proto_frame_radio(frame, p->t_us, p->data, p->len);
            if (hal_serial_write(frame, flen)) {
                rx->frames_out++;
            } else {
                rx->st.serial_drops++;
            }
        }
        rx->q_tail = (uint8_t)(rx->q_tail + 1u);
    }
    now = hal_micros();
    if (!rx->status_pending && (uint32_t)(now - rx->last_status_us) >= RX_STATUS_PERIOD_US) {
        rx->status_pending = 1;
        rx->check_config = 1; /* once a second: is the radio still configured? */
        rx->last_status_us += RX_STATUS_PERIOD_US;
        if ((uint32_t)(now - rx->last_status_us) >= RX_STATUS_PERIOD_US) {
            rx->last_status_us = now;
        }
    }
    if (rx->status_pending) {
        uint8_t flen;
        update_uptime(rx, now);
        {
        uint8_t irq = hal_irq_save(); /* counters of the radio half, read consistently */
        rx->st.packets_rx = rx->packets_rx;
        rx->st.rx_overflows = rx->rx_overflows;
        rx->st.serial_drops = (uint16_t)(rx->st.serial_drops + rx->queue_drops);
        rx->queue_drops = 0;
        hal_irq_restore(irq);
        }
        flen = proto_frame_receiver_status(frame, &rx->st);
        if (hal_serial_write(frame, flen)) {
            rx->status_pending = 0; /* else: try again on the next pass */
        }
    }
    return rx->config_lost;
}
