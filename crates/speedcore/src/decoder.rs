//! Streaming decoder of the receiver's serial stream (docs/protocol.md sections 2 and 3).
//!
//! [`FrameDecoder::feed`] takes arbitrary chunks (one byte or megabytes) and appends the samples that the chunk
//! completes to caller-owned [`Samples`] columns, in SI units, with the node id, the node's clock and the
//! receiver's clock. Everything it rejects is counted in [`Stats`]; node and receiver status packets, sequence
//! gaps and node resets are queued as [`Event`]s. It never panics on input bytes, resynchronises at the next
//! 0x00 delimiter after garbage, holds a partial frame in a fixed 64-byte buffer, and allocates only when the
//! caller's columns (or the event queue) grow, amortised.
//!
//! The output depends only on the byte stream, never on how it was split into chunks.
//!
//! Node clocks. `t_node_s` is the node's `micros()` unwrapped across its 71.6-min wrap (the multiple of 2^32 is
//! chosen with the receiver clock, so even long radio outages unwrap correctly). When the node clock jumps in a
//! way the receiver clock does not explain (a node reset, or a glitch), `t_node_s` is carried on from its last
//! value plus the receiver-clock time elapsed, so it stays continuous per node; a `reset` event marks resets.
//! Sample `i` of a packet is at `t_us + i * dt_us`, `dt_us` estimated per node (protocol.md section 1).

use crate::cobs;
use crate::crc::crc16_ccitt;
use crate::protocol::{
    delta_near_u32, Cfg, NodeStatus, PacketType, RadioHeader, ReceiverStatus, Unwrapper,
    FRAME_RADIO, FRAME_RECEIVER_STATUS, MAX_FRAME_RUN, MAX_RADIO_PACKET_LEN, NODE_COUNT,
    PROTOCOL_VERSION, RADIO_HEADER_LEN, RX_TIME_LEN,
};

/// A sequence number below this, arriving with a node clock the receiver clock cannot explain, is a node reset
/// ("seq back near 0 with the node clock going back", protocol.md section 3).
pub const RESET_SEQ_WINDOW: u16 = 64;
/// Node and receiver clocks agree when the node's elapsed time is within this many microseconds (plus
/// [`CLOCK_TOLERANCE_FRACTION`] of the elapsed time) of the receiver's: covers radio retries and queueing.
pub const CLOCK_TOLERANCE_US: i64 = 100_000;
/// Relative tolerance between node and receiver clocks (ceramic resonators drift up to 0.5 %), as 1/N.
pub const CLOCK_TOLERANCE_FRACTION: i64 = 50;
/// Exponential smoothing factor of the per-node sample interval estimate.
pub const DT_SMOOTHING: f64 = 1.0 / 32.0;
/// Interval estimates outside [nominal / 2, 2 nominal] are ignored as outliers.
pub const DT_OUTLIER_FACTOR: f64 = 2.0;
/// At most this many undrained events are kept; later ones are counted in `events_dropped`.
pub const MAX_QUEUED_EVENTS: usize = 1 << 16;

/// Decoded samples as columns (one entry per sample in every column). Reuse one across calls: `clear()` keeps
/// the capacity.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Samples {
    /// Node id (0 = left, 1 = right, ...).
    pub node: Vec<u8>,
    /// Node clock at the sample, s (unwrapped, continuous per node).
    pub t_node_s: Vec<f64>,
    /// Receiver clock when the packet arrived, s (unwrapped).
    pub t_rx_s: Vec<f64>,
    /// Sequence number of the packet that carried the sample.
    pub seq: Vec<u16>,
    /// Angular rate, rad/s.
    pub gyro_rad_s: Vec<[f64; 3]>,
    /// Specific force, m/s^2; NaN on the samples without an accelerometer sample (GYRO packets, and samples 1..
    /// of GYRO_ACCEL packets).
    pub accel_m_s2: Vec<[f64; 3]>,
}

impl Samples {
    /// Empty columns.
    pub fn new() -> Self {
        Self::default()
    }

    /// Empty columns with room for `n` samples.
    pub fn with_capacity(n: usize) -> Self {
        Samples {
            node: Vec::with_capacity(n),
            t_node_s: Vec::with_capacity(n),
            t_rx_s: Vec::with_capacity(n),
            seq: Vec::with_capacity(n),
            gyro_rad_s: Vec::with_capacity(n),
            accel_m_s2: Vec::with_capacity(n),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.node.len()
    }

    /// True if there are no samples.
    pub fn is_empty(&self) -> bool {
        self.node.is_empty()
    }

    /// Removes all samples, keeping the capacity.
    pub fn clear(&mut self) {
        self.node.clear();
        self.t_node_s.clear();
        self.t_rx_s.clear();
        self.seq.clear();
        self.gyro_rad_s.clear();
        self.accel_m_s2.clear();
    }

    /// Capacity in samples (of the smallest column).
    pub fn capacity(&self) -> usize {
        self.node
            .capacity()
            .min(self.t_node_s.capacity())
            .min(self.t_rx_s.capacity())
            .min(self.seq.capacity())
            .min(self.gyro_rad_s.capacity())
            .min(self.accel_m_s2.capacity())
    }

    /// Makes room for `n` more samples in every column.
    pub fn reserve(&mut self, n: usize) {
        self.node.reserve(n);
        self.t_node_s.reserve(n);
        self.t_rx_s.reserve(n);
        self.seq.reserve(n);
        self.gyro_rad_s.reserve(n);
        self.accel_m_s2.reserve(n);
    }

    /// Shrinks the capacity of every column to at most `max(len, n)`.
    pub fn shrink_to(&mut self, n: usize) {
        self.node.shrink_to(n);
        self.t_node_s.shrink_to(n);
        self.t_rx_s.shrink_to(n);
        self.seq.shrink_to(n);
        self.gyro_rad_s.shrink_to(n);
        self.accel_m_s2.shrink_to(n);
    }

    /// True if both hold exactly the same samples, bit for bit (so NaN equals NaN, unlike `==`).
    pub fn bitwise_eq(&self, other: &Samples) -> bool {
        fn bits(v: &[[f64; 3]]) -> impl Iterator<Item = u64> + '_ {
            v.iter().flatten().map(|x| x.to_bits())
        }
        self.node == other.node
            && self.seq == other.seq
            && self
                .t_node_s
                .iter()
                .map(|x| x.to_bits())
                .eq(other.t_node_s.iter().map(|x| x.to_bits()))
            && self
                .t_rx_s
                .iter()
                .map(|x| x.to_bits())
                .eq(other.t_rx_s.iter().map(|x| x.to_bits()))
            && self.gyro_rad_s.len() == other.gyro_rad_s.len()
            && bits(&self.gyro_rad_s).eq(bits(&other.gyro_rad_s))
            && self.accel_m_s2.len() == other.accel_m_s2.len()
            && bits(&self.accel_m_s2).eq(bits(&other.accel_m_s2))
    }

    #[inline]
    fn push(
        &mut self,
        node: u8,
        t_node_s: f64,
        t_rx_s: f64,
        seq: u16,
        gyro: [f64; 3],
        accel: [f64; 3],
    ) {
        self.node.push(node);
        self.t_node_s.push(t_node_s);
        self.t_rx_s.push(t_rx_s);
        self.seq.push(seq);
        self.gyro_rad_s.push(gyro);
        self.accel_m_s2.push(accel);
    }
}

/// Something other than samples that the stream carried or that the decoder inferred, in stream order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// A node's STATUS packet.
    NodeStatus {
        /// Node id.
        node: u8,
        /// Sequence number of the status packet.
        seq: u16,
        /// Node clock when it was sent, s.
        t_node_s: f64,
        /// Receiver clock when it arrived, s.
        t_rx_s: f64,
        /// The payload.
        status: NodeStatus,
    },
    /// The receiver's RECEIVER_STATUS frame.
    ReceiverStatus(ReceiverStatus),
    /// `lost` packets of `node` never arrived; the next one is at `t_node_s`.
    Gap {
        /// Node id.
        node: u8,
        /// Number of missing sequence numbers.
        lost: u16,
        /// Node clock of the first packet after the gap, s.
        t_node_s: f64,
    },
    /// `node` restarted; its first packet after the reset is at `t_node_s`.
    Reset {
        /// Node id.
        node: u8,
        /// Node clock (continued across the reset) of the first packet after it, s.
        t_node_s: f64,
    },
}

/// Decoder counters, protocol.md section 3, plus byte accounting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    /// Frames with valid COBS and CRC (including those then counted as bad packets or unknown frames).
    pub frames_ok: u64,
    /// Frames whose CRC did not match.
    pub crc_errors: u64,
    /// Runs between delimiters with malformed stuffing, too long (> 64 bytes) or too short for type + CRC.
    pub cobs_errors: u64,
    /// Every byte (delimiter included) of a rejected frame, of garbage, or of an empty run (a lone 0x00).
    pub bytes_skipped: u64,
    /// Valid frames carrying an invalid radio packet (version, reserved gyro scale, length for its type) or a
    /// receiver status of the wrong length.
    pub bad_packets: u64,
    /// Valid frames of an unknown type.
    pub unknown_frames: u64,
    /// Sum of sequence gaps (packets that never arrived).
    pub packets_lost: u64,
    /// Number of sequence gaps.
    pub gap_events: u64,
    /// Packets seen again with the same sequence number (dropped).
    pub duplicates: u64,
    /// Node resets detected.
    pub node_resets: u64,
    /// Samples decoded.
    pub samples: u64,
    /// Bytes fed.
    pub bytes_in: u64,
    /// Bytes (delimiters included) of frames counted in `frames_ok`.
    pub bytes_ok: u64,
    /// Events not queued because [`MAX_QUEUED_EVENTS`] were waiting to be drained.
    pub events_dropped: u64,
}

impl Stats {
    /// (name, value) of every counter, in a fixed order.
    pub fn fields(&self) -> [(&'static str, u64); 14] {
        [
            ("frames_ok", self.frames_ok),
            ("crc_errors", self.crc_errors),
            ("cobs_errors", self.cobs_errors),
            ("bytes_skipped", self.bytes_skipped),
            ("bad_packets", self.bad_packets),
            ("unknown_frames", self.unknown_frames),
            ("packets_lost", self.packets_lost),
            ("gap_events", self.gap_events),
            ("duplicates", self.duplicates),
            ("node_resets", self.node_resets),
            ("samples", self.samples),
            ("bytes_in", self.bytes_in),
            ("bytes_ok", self.bytes_ok),
            ("events_dropped", self.events_dropped),
        ]
    }
}

/// What the decoder knows about one node.
#[derive(Debug, Clone, Copy)]
struct NodeState {
    known: bool,
    last_seq: u16,
    last_t_us: u32,
    /// Unwrapped (continuous) node clock of the last packet, us.
    last_t_node_us: i64,
    /// Unwrapped receiver clock of the last packet, us.
    last_rx_us: i64,
    /// Node clock and sample count of the last data packet, while no packet was lost since.
    data_ref: Option<(i64, usize)>,
    /// Sample interval estimate, us.
    dt_us: f64,
    /// True once `dt_us` comes from measured intervals rather than 1e6 / ODR.
    dt_measured: bool,
    /// ODR code `dt_us` belongs to.
    odr: Option<u8>,
    last_reset_count: Option<u16>,
    /// A reset was detected from seq/clock since the last status packet (so its reset_count is not a new one).
    reset_since_status: bool,
}

impl NodeState {
    const NEW: NodeState = NodeState {
        known: false,
        last_seq: 0,
        last_t_us: 0,
        last_t_node_us: 0,
        last_rx_us: 0,
        data_ref: None,
        dt_us: 0.0,
        dt_measured: false,
        odr: None,
        last_reset_count: None,
        reset_since_status: false,
    };
}

/// First index of a 0x00 byte, scanning eight bytes at a time.
#[inline]
fn find_zero(s: &[u8]) -> Option<usize> {
    const LO: u64 = 0x0101_0101_0101_0101;
    const HI: u64 = 0x8080_8080_8080_8080;
    let mut chunks = s.chunks_exact(8);
    let mut base = 0usize;
    for chunk in &mut chunks {
        let mut w = [0u8; 8];
        w.copy_from_slice(chunk);
        let w = u64::from_le_bytes(w);
        // Non-zero exactly when w has a zero byte; the lowest set bit marks the first one.
        let t = w.wrapping_sub(LO) & !w & HI;
        if t != 0 {
            return Some(base + (t.trailing_zeros() / 8) as usize);
        }
        base += 8;
    }
    chunks
        .remainder()
        .iter()
        .position(|&b| b == 0)
        .map(|p| base + p)
}

/// The streaming decoder. See the module documentation.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    pending: [u8; MAX_FRAME_RUN],
    pending_len: usize,
    /// The current run exceeded [`MAX_FRAME_RUN`]: skip to the next delimiter.
    discarding: bool,
    nodes: [NodeState; NODE_COUNT],
    rx_clock: Unwrapper,
    stats: Stats,
    events: Vec<Event>,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// A decoder with no state.
    pub fn new() -> Self {
        FrameDecoder {
            pending: [0u8; MAX_FRAME_RUN],
            pending_len: 0,
            discarding: false,
            nodes: [NodeState::NEW; NODE_COUNT],
            rx_clock: Unwrapper::new(),
            stats: Stats::default(),
            events: Vec::new(),
        }
    }

    /// The counters.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// Bytes of an incomplete frame held until its delimiter arrives.
    pub fn pending_len(&self) -> usize {
        if self.discarding {
            0
        } else {
            self.pending_len
        }
    }

    /// Number of queued events.
    pub fn events_len(&self) -> usize {
        self.events.len()
    }

    /// Removes and returns the queued events, in stream order.
    pub fn drain_events(&mut self) -> std::vec::Drain<'_, Event> {
        self.events.drain(..)
    }

    /// Forgets the partial frame (its bytes count as skipped) and all per-node and clock state; counters and
    /// queued events are kept.
    pub fn reset(&mut self) {
        if !self.discarding {
            self.stats.bytes_skipped += self.pending_len as u64;
        }
        self.pending_len = 0;
        self.discarding = false;
        self.nodes = [NodeState::NEW; NODE_COUNT];
        self.rx_clock.reset();
    }

    /// Decodes `data`, appending the samples completed by it to `out`; returns how many were appended.
    pub fn feed(&mut self, data: &[u8], out: &mut Samples) -> usize {
        let before = out.len();
        self.stats.bytes_in += data.len() as u64;
        let mut rest = data;
        if self.pending_len > 0 || self.discarding {
            let Some(z) = find_zero(rest) else {
                self.stash(rest);
                return out.len() - before;
            };
            let head = &rest[..z];
            rest = &rest[z + 1..];
            if self.discarding {
                self.stats.bytes_skipped += head.len() as u64 + 1;
                self.stats.cobs_errors += 1;
                self.discarding = false;
            } else if self.pending_len + head.len() > MAX_FRAME_RUN {
                self.stats.bytes_skipped += (self.pending_len + head.len()) as u64 + 1;
                self.stats.cobs_errors += 1;
                self.pending_len = 0;
            } else {
                let n = self.pending_len + head.len();
                let mut run = [0u8; MAX_FRAME_RUN];
                run[..self.pending_len].copy_from_slice(&self.pending[..self.pending_len]);
                run[self.pending_len..n].copy_from_slice(head);
                self.pending_len = 0;
                self.process_run(&run[..n], out);
            }
        }
        while let Some(z) = find_zero(rest) {
            self.process_run(&rest[..z], out);
            rest = &rest[z + 1..];
        }
        self.stash(rest);
        out.len() - before
    }

    /// Keeps the bytes of an unterminated run (no delimiter in `bytes`).
    fn stash(&mut self, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        if self.discarding {
            self.stats.bytes_skipped += bytes.len() as u64;
        } else if self.pending_len + bytes.len() > MAX_FRAME_RUN {
            self.stats.bytes_skipped += (self.pending_len + bytes.len()) as u64;
            self.pending_len = 0;
            self.discarding = true;
        } else {
            self.pending[self.pending_len..self.pending_len + bytes.len()].copy_from_slice(bytes);
            self.pending_len += bytes.len();
        }
    }

    /// One run of bytes between delimiters (the delimiter itself not included, but counted).
    #[inline]
    fn process_run(&mut self, enc: &[u8], out: &mut Samples) {
        let total = enc.len() as u64 + 1;
        if enc.is_empty() {
            self.stats.bytes_skipped += 1;
            return;
        }
        let mut raw = [0u8; MAX_FRAME_RUN];
        let n = match enc.len() {
            len if len > MAX_FRAME_RUN => None,
            _ => cobs::decode_zero_free(enc, &mut raw)
                .ok()
                .filter(|&n| n >= 3),
        };
        let Some(n) = n else {
            self.stats.cobs_errors += 1;
            self.stats.bytes_skipped += total;
            return;
        };
        let (msg, crc) = raw[..n].split_at(n - 2);
        if crc16_ccitt(msg) != u16::from_le_bytes([crc[0], crc[1]]) {
            self.stats.crc_errors += 1;
            self.stats.bytes_skipped += total;
            return;
        }
        self.stats.frames_ok += 1;
        self.stats.bytes_ok += total;
        match msg[0] {
            FRAME_RADIO => self.radio(&msg[1..], out),
            FRAME_RECEIVER_STATUS => match ReceiverStatus::parse(&msg[1..]) {
                Some(status) => self.push_event(Event::ReceiverStatus(status)),
                None => self.stats.bad_packets += 1,
            },
            _ => self.stats.unknown_frames += 1,
        }
    }

    fn push_event(&mut self, event: Event) {
        if self.events.len() < MAX_QUEUED_EVENTS {
            self.events.push(event);
        } else {
            self.stats.events_dropped += 1;
        }
    }

    /// The body of a valid RADIO frame: `rx_t_us` then the radio packet.
    #[inline]
    fn radio(&mut self, body: &[u8], out: &mut Samples) {
        let valid = (RX_TIME_LEN + RADIO_HEADER_LEN..=RX_TIME_LEN + MAX_RADIO_PACKET_LEN)
            .contains(&body.len());
        let packet = &body[RX_TIME_LEN.min(body.len())..];
        let parsed = RadioHeader::parse(packet)
            .filter(|h| valid && h.version == PROTOCOL_VERSION)
            .and_then(|h| {
                let ptype = PacketType::from_code(h.ptype)?;
                let cfg = Cfg::from_byte(h.cfg)?;
                let n = ptype.samples_in(packet.len())?;
                Some((h, ptype, cfg, n))
            });
        let Some((h, ptype, cfg, n)) = parsed else {
            self.stats.bad_packets += 1;
            return;
        };
        let rx_us = self
            .rx_clock
            .unwrap(u32::from_le_bytes([body[0], body[1], body[2], body[3]]));
        let Some(t_node_us) = self.track(h.node, h.seq, h.t_us, rx_us) else {
            return;
        };
        let t_rx_s = rx_us as f64 / 1e6;
        let payload = &packet[RADIO_HEADER_LEN..];
        match ptype {
            PacketType::Status => {
                let Some(status) = NodeStatus::parse(payload) else {
                    self.stats.bad_packets += 1;
                    return;
                };
                let st = &mut self.nodes[usize::from(h.node)];
                let new_count = st.last_reset_count.is_some_and(|c| c != status.reset_count);
                let already = st.reset_since_status;
                st.last_reset_count = Some(status.reset_count);
                st.reset_since_status = false;
                let t_node_s = t_node_us as f64 / 1e6;
                if new_count && !already {
                    self.stats.node_resets += 1;
                    self.push_event(Event::Reset {
                        node: h.node,
                        t_node_s,
                    });
                }
                self.push_event(Event::NodeStatus {
                    node: h.node,
                    seq: h.seq,
                    t_node_s,
                    t_rx_s,
                    status,
                });
            }
            PacketType::Gyro | PacketType::Imu | PacketType::GyroAccel => {
                let dt_us = self.update_dt(h.node, cfg, t_node_us, n);
                let gs = cfg.gyro_sensitivity_rad_s();
                let acs = cfg.accel_sensitivity_m_s2();
                let t0 = t_node_us as f64;
                // The payload's int16 words (at most 12; its length was checked against n by samples_in): per
                // sample gx gy gz, then ax ay az where the type carries the accelerometer on that sample (IMU:
                // every sample; GYRO_ACCEL: sample 0 only).
                let mut words = [0.0f64; (MAX_RADIO_PACKET_LEN - RADIO_HEADER_LEN) / 2];
                for (w, b) in words.iter_mut().zip(payload.chunks_exact(2)) {
                    *w = f64::from(i16::from_le_bytes([b[0], b[1]]));
                }
                let mut k = 0usize;
                let mut next = |scale: f64| {
                    let v = match words.get(k..k + 3) {
                        Some(c) => [c[0] * scale, c[1] * scale, c[2] * scale],
                        None => [f64::NAN; 3],
                    };
                    k += 3;
                    v
                };
                for i in 0..n {
                    let gyro = next(gs);
                    let accel = if ptype.has_accel(i) {
                        next(acs)
                    } else {
                        [f64::NAN; 3]
                    };
                    let t_s = (t0 + i as f64 * dt_us) / 1e6;
                    out.push(h.node, t_s, t_rx_s, h.seq, gyro, accel);
                }
                self.stats.samples += n as u64;
            }
        }
    }

    /// Sequence and clock tracking of one valid packet. Returns the continuous node clock (us) of the packet,
    /// or `None` for a duplicate (dropped). Counts gaps and resets and queues their events.
    fn track(&mut self, node: u8, seq: u16, t_us: u32, rx_us: i64) -> Option<i64> {
        let st = &mut self.nodes[usize::from(node)];
        if !st.known {
            st.known = true;
            st.last_seq = seq;
            st.last_t_us = t_us;
            st.last_t_node_us = i64::from(t_us);
            st.last_rx_us = rx_us;
            return Some(i64::from(t_us));
        }
        let d = seq.wrapping_sub(st.last_seq);
        if d == 0 && t_us == st.last_t_us {
            self.stats.duplicates += 1;
            return None;
        }
        let drx = rx_us - st.last_rx_us;
        let dt_node = delta_near_u32(st.last_t_us, t_us, drx);
        let clock_ok =
            (dt_node - drx).abs() <= CLOCK_TOLERANCE_US + drx.abs() / CLOCK_TOLERANCE_FRACTION;
        let backward = d >= 0x8000;
        let reset = backward || (!clock_ok && seq < RESET_SEQ_WINDOW);
        if d == 0 && !reset {
            // Same sequence number again with another time stamp: still a repeat of a packet already counted.
            self.stats.duplicates += 1;
            return None;
        }
        // Keep the node clock continuous: trust it when the receiver clock agrees, bridge with the receiver
        // clock when it jumped (reset or glitch).
        let t_node_us = st.last_t_node_us + if clock_ok && !reset { dt_node } else { drx };
        st.last_seq = seq;
        st.last_t_us = t_us;
        st.last_t_node_us = t_node_us;
        st.last_rx_us = rx_us;
        let t_node_s = t_node_us as f64 / 1e6;
        if reset {
            st.data_ref = None;
            st.reset_since_status = true;
            self.stats.node_resets += 1;
            self.push_event(Event::Reset { node, t_node_s });
        } else if d > 1 {
            st.data_ref = None;
            let lost = d - 1;
            self.stats.packets_lost += u64::from(lost);
            self.stats.gap_events += 1;
            self.push_event(Event::Gap {
                node,
                lost,
                t_node_s,
            });
        }
        Some(t_node_us)
    }

    /// Updates the node's sample interval estimate with this data packet and returns it, us:
    /// `(t_us[k] - t_us[k-1]) / n[k-1]` over contiguous packets, smoothed, with 1e6 / ODR until measured.
    fn update_dt(&mut self, node: u8, cfg: Cfg, t_node_us: i64, n: usize) -> f64 {
        let st = &mut self.nodes[usize::from(node)];
        let nominal = 1e6 / f64::from(cfg.odr_hz());
        if st.odr != Some(cfg.odr) {
            st.odr = Some(cfg.odr);
            st.dt_us = nominal;
            st.dt_measured = false;
            st.data_ref = None;
        }
        if let Some((t_prev, n_prev)) = st.data_ref {
            let est = (t_node_us - t_prev) as f64 / n_prev as f64;
            if est >= nominal / DT_OUTLIER_FACTOR && est <= nominal * DT_OUTLIER_FACTOR {
                if st.dt_measured {
                    st.dt_us += DT_SMOOTHING * (est - st.dt_us);
                } else {
                    st.dt_us = est;
                    st.dt_measured = true;
                }
            }
        }
        st.data_ref = Some((t_node_us, n));
        st.dt_us
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::{encode_receiver_status, FrameEncoder};

    fn decode(bytes: &[u8]) -> (FrameDecoder, Samples, Vec<Event>) {
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        dec.feed(bytes, &mut out);
        let events = dec.drain_events().collect();
        (dec, out, events)
    }

    fn gyro_stream(packets: usize) -> (Vec<u8>, Vec<[f64; 3]>) {
        let mut enc = FrameEncoder::new(0, 2000, 16, 1660).unwrap();
        let mut bytes = Vec::new();
        let mut truth = Vec::new();
        let dt = 1e6 / 1660.0;
        for k in 0..packets {
            let g: Vec<[f64; 3]> = (0..4)
                .map(|i| [0.01 * (k * 4 + i) as f64, -1.0, 2.5])
                .collect();
            let t = (k as f64 * 4.0 * dt) as u32;
            bytes.extend_from_slice(enc.encode(t, t + 3000, &g, None).unwrap().as_bytes());
            truth.extend(g);
        }
        (bytes, truth)
    }

    #[test]
    fn find_zero_matches_naive() {
        let mut data = vec![1u8; 100];
        for pos in 0..100 {
            data[pos] = 0;
            for start in 0..=pos {
                assert_eq!(find_zero(&data[start..]), Some(pos - start));
            }
            data[pos] = 0x80;
        }
        assert_eq!(find_zero(&data), None);
        assert_eq!(find_zero(&[]), None);
        // A 0x01 right after a zero must not hide the zero (borrow propagation).
        assert_eq!(find_zero(&[5, 0, 1, 1, 1, 1, 1, 1, 1]), Some(1));
    }

    #[test]
    fn decodes_quantised_values() {
        let (bytes, truth) = gyro_stream(50);
        let (dec, out, events) = decode(&bytes);
        assert_eq!(out.len(), 200);
        assert!(events.is_empty());
        let lsb = 70e-3_f64.to_radians();
        for (got, want) in out.gyro_rad_s.iter().zip(&truth) {
            for k in 0..3 {
                assert!((got[k] - want[k]).abs() <= lsb / 2.0 + 1e-12);
            }
        }
        assert!(out.accel_m_s2.iter().all(|a| a.iter().all(|v| v.is_nan())));
        let s = dec.stats();
        assert_eq!(
            (s.frames_ok, s.samples, s.bytes_skipped, s.packets_lost),
            (50, 200, 0, 0)
        );
        assert_eq!(s.bytes_ok, bytes.len() as u64);
        // Time stamps: strictly increasing, spaced by about 1/1660 s once dt is measured.
        let t = &out.t_node_s;
        assert!(t.windows(2).all(|w| w[1] > w[0]));
        let dt = t[199] - t[198];
        assert!((dt - 1.0 / 1660.0).abs() < 2e-6, "dt {dt}");
    }

    #[test]
    fn gyro_accel_packets_carry_the_accelerometer_on_their_first_sample() {
        let mut enc = FrameEncoder::new(1, 2000, 16, 1660).unwrap();
        let dt = 1e6 / 1660.0;
        let mut bytes = Vec::new();
        let mut truth = Vec::new();
        for k in 0..40usize {
            let n = if k == 7 { 1 } else { 3 }; // a short packet now and then
            let g: Vec<[f64; 3]> = (0..n).map(|i| [0.02 * (k + i) as f64, 1.0, -2.0]).collect();
            let a = [9.0, -0.1 * k as f64, 3.0];
            let t0 = truth.len();
            let t = 5_000 + (t0 as f64 * dt) as u32;
            bytes.extend_from_slice(
                enc.encode_gyro_accel(t, t + 2000, &g, &a)
                    .unwrap()
                    .as_bytes(),
            );
            truth.extend(
                g.into_iter()
                    .enumerate()
                    .map(|(i, g)| (g, (i == 0).then_some(a))),
            );
        }
        let (dec, out, events) = decode(&bytes);
        assert!(events.is_empty());
        assert_eq!(out.len(), truth.len());
        assert_eq!(dec.stats().bad_packets, 0);
        let (glsb, alsb) = (70e-3_f64.to_radians(), 0.488e-3 * 9.806_65);
        for (i, (g, a)) in truth.iter().enumerate() {
            for k in 0..3 {
                assert!((out.gyro_rad_s[i][k] - g[k]).abs() <= glsb / 2.0 + 1e-12);
                match a {
                    Some(a) => assert!((out.accel_m_s2[i][k] - a[k]).abs() <= alsb / 2.0 + 1e-12),
                    None => assert!(out.accel_m_s2[i][k].is_nan()),
                }
            }
        }
        let with_accel = out.accel_m_s2.iter().filter(|a| a[0].is_finite()).count();
        assert_eq!(with_accel, 40);
        // 3 samples a packet: the interval estimate is (t_k - t_k-1) / 3, the times increase evenly
        let t = &out.t_node_s;
        assert!(t.windows(2).all(|w| w[1] > w[0]));
        assert!((t[t.len() - 1] - t[t.len() - 2] - 1.0 / 1660.0).abs() < 2e-6);
    }

    #[test]
    fn gaps_duplicates_and_resets() {
        let mut enc = FrameEncoder::new(1, 2000, 16, 1660).unwrap();
        let mut frame = |seq: u16, t: u32, rx: u32, reset_count: Option<u16>| -> Vec<u8> {
            enc.set_seq(seq);
            let f = match reset_count {
                None => enc.encode(t, rx, &[[0.0; 3]; 4], None),
                Some(c) => enc.encode_status(
                    t,
                    rx,
                    &NodeStatus {
                        reset_count: c,
                        ..Default::default()
                    },
                ),
            };
            f.unwrap().as_bytes().to_vec()
        };
        let at = |k: u32| 1_000_000 + k * 2410;
        let mut s = Vec::new();
        s.extend(frame(0, at(0), at(0) + 500, None));
        s.extend(frame(1, at(1), at(1) + 500, None));
        s.extend(frame(2, at(2), at(2) + 500, Some(3)));
        s.extend(frame(3, at(3), at(3) + 500, None));
        s.extend(frame(3, at(3), at(3) + 500, None)); // duplicate
        s.extend(frame(9, at(9), at(9) + 500, None)); // 4..8 lost
                                                      // Node resets: seq 0, its clock back near zero, the receiver clock keeps going (0.3 s boot).
        let rx = at(10) + 500 + 300_000;
        s.extend(frame(0, 250_000, rx, None));
        s.extend(frame(1, 260_000, rx + 10_000, Some(4))); // the reset's new count: not counted again
        s.extend(frame(2, 270_000, rx + 20_000, Some(5))); // a reset we never saw packets of: counted
        let (dec, out, events) = decode(&s);
        let st = dec.stats();
        assert_eq!(st.duplicates, 1);
        assert_eq!((st.packets_lost, st.gap_events), (5, 1));
        assert_eq!(st.node_resets, 2);
        assert_eq!(out.len(), 5 * 4);
        assert_eq!(events.len(), 6, "{events:?}");
        assert!(matches!(
            events[0],
            Event::NodeStatus {
                node: 1,
                seq: 2,
                status: NodeStatus { reset_count: 3, .. },
                ..
            }
        ));
        assert!(matches!(
            events[1],
            Event::Gap {
                node: 1,
                lost: 5,
                ..
            }
        ));
        let Event::Reset { node: 1, t_node_s } = events[2] else {
            panic!("{events:?}")
        };
        assert!(matches!(
            events[3],
            Event::NodeStatus {
                status: NodeStatus { reset_count: 4, .. },
                ..
            }
        ));
        assert!(matches!(events[4], Event::Reset { node: 1, .. }));
        assert!(matches!(
            events[5],
            Event::NodeStatus {
                status: NodeStatus { reset_count: 5, .. },
                ..
            }
        ));
        // Continued with the receiver clock: 0.30241 s after packet 9, not back to 0.25 s.
        let t9 = out.t_node_s[12];
        assert!((t9 - f64::from(at(9)) / 1e6).abs() < 1e-9);
        assert!(
            (t_node_s - (t9 + 0.302_41)).abs() < 1e-9,
            "{t_node_s} vs {t9}"
        );
        assert!((out.t_node_s[16] - t_node_s).abs() < 1e-12);
    }

    #[test]
    fn clock_wraps_unwrap() {
        let mut enc = FrameEncoder::new(0, 2000, 16, 1660).unwrap();
        let mut s = Vec::new();
        let mut t = u32::MAX - 5000;
        for _ in 0..6 {
            s.extend_from_slice(
                enc.encode(t, t.wrapping_add(77), &[[0.0; 3]; 4], None)
                    .unwrap()
                    .as_bytes(),
            );
            t = t.wrapping_add(2410);
        }
        let (dec, out, _) = decode(&s);
        assert_eq!(dec.stats().node_resets, 0);
        assert!(out.t_node_s.windows(2).all(|w| w[1] > w[0]));
        assert!(out.t_rx_s.windows(2).all(|w| w[1] >= w[0]));
        assert!(out.t_node_s[23] > 4294.9);
    }

    #[test]
    fn long_outage_unwraps_with_the_receiver_clock() {
        let mut enc = FrameEncoder::new(0, 2000, 16, 1660).unwrap();
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        let f = enc.encode(1000, 2000, &[[0.0; 3]; 4], None).unwrap();
        dec.feed(f.as_bytes(), &mut out);
        // 50 min later (more than half a wrap); the receiver sends status frames meanwhile, so its clock
        // unwraps, and the node's seq moved on by 50 * 60 * 415.
        let mut rx = 2000u64;
        let step = 1_000_000u64;
        while rx < 2000 + 3_000_000_000 {
            rx += step;
            // a frame from another node keeps the receiver clock unwrapping
            let mut other = FrameEncoder::new(5, 2000, 16, 1660).unwrap();
            other.set_seq((rx / step) as u16);
            let f = other
                .encode(rx as u32, rx as u32, &[[0.0; 3]], None)
                .unwrap();
            dec.feed(f.as_bytes(), &mut out);
        }
        out.clear();
        enc.set_seq(1000);
        let f = enc
            .encode(
                (1000 + 3_000_000_000u64) as u32,
                rx as u32,
                &[[0.0; 3]; 4],
                None,
            )
            .unwrap();
        dec.feed(f.as_bytes(), &mut out);
        let node0: Vec<f64> = out
            .t_node_s
            .iter()
            .zip(&out.node)
            .filter(|(_, &n)| n == 0)
            .map(|(t, _)| *t)
            .collect();
        assert!((node0[0] - (0.001 + 3000.0)).abs() < 1e-6, "{node0:?}");
        assert_eq!(dec.stats().node_resets, 0);
    }

    #[test]
    fn garbage_and_bad_frames_are_counted() {
        let (good, _) = gyro_stream(3);
        let mut s = vec![0x55u8; 10]; // garbage: cobs error
        s.push(0);
        s.extend_from_slice(&good);
        s.extend_from_slice(&[0x13; 100]); // too long: cobs error
        s.push(0);
        s.extend_from_slice(&[0x05, 1, 0]); // truncated stuffing: cobs error
        s.push(0); // lone delimiter: skipped, no error
        let raw = [0x01, 1, 2, 3, 4, 0xAB, 0xCD];
        assert_ne!(crc16_ccitt(&raw[..5]), 0xCDAB);
        let mut bad_crc = [0u8; 16];
        let n = cobs::encode(&raw, &mut bad_crc).unwrap();
        s.extend_from_slice(&bad_crc[..=n]);
        let status = ReceiverStatus {
            channel: 9,
            ..Default::default()
        };
        s.extend_from_slice(encode_receiver_status(&status).unwrap().as_bytes());
        s.extend_from_slice(&good); // the same packets again: seq goes back, a reset
        s.extend_from_slice(&[7, 7, 7]); // unterminated
        let (dec, out, events) = decode(&s);
        let st = dec.stats();
        assert_eq!(out.len(), 24);
        assert_eq!(st.frames_ok, 7);
        assert_eq!(st.crc_errors, 1);
        assert_eq!(st.cobs_errors, 3);
        assert_eq!(st.node_resets, 1);
        assert_eq!(st.bytes_skipped, 11 + 101 + 3 + 1 + n as u64 + 1);
        assert_eq!(dec.pending_len(), 3);
        assert_eq!(
            st.bytes_in,
            st.bytes_ok + st.bytes_skipped + dec.pending_len() as u64
        );
        assert!(matches!(
            events[0],
            Event::ReceiverStatus(ReceiverStatus { channel: 9, .. })
        ));
        assert!(matches!(events[1], Event::Reset { node: 0, .. }));
    }

    #[test]
    fn bad_packets() {
        let enc = FrameEncoder::new(0, 2000, 16, 1660).unwrap();
        let mut packet = [0u8; 32];
        let len = enc
            .pack_data(10, &[[0.0; 3]; 2], None, &mut packet)
            .unwrap();
        let with = |f: &dyn Fn(&mut Vec<u8>)| {
            let mut p = packet[..len].to_vec();
            f(&mut p);
            crate::encoder::encode_radio_frame(0, &p)
                .unwrap()
                .as_bytes()
                .to_vec()
        };
        let mut s = Vec::new();
        s.extend(with(&|p| p[0] = (2 << 6) | p[0] & 0x3F)); // version 2
        s.extend(with(&|p| {
            p[0] |= 3 << 4;
            p.truncate(14);
        })); // GYRO_ACCEL of 14 bytes: no room for its accelerometer
        s.extend(with(&|p| p[7] = (p[7] & !7) | 5)); // reserved gyro scale
        s.extend(with(&|p| p.push(1))); // 21 bytes: no GYRO length
        s.extend(with(&|p| p[0] = (p[0] & 0xCF) | (2 << 4))); // STATUS of the wrong length
        s.extend(with(&|_| ())); // a good one
                                 // RADIO frame too short for the header, receiver status too short, unknown type.
        for (ty, body) in [
            (0x01u8, &[1u8, 2, 3, 4, 5][..]),
            (0x02, &[0u8; 15][..]),
            (0x7F, &[1u8][..]),
        ] {
            let mut raw = vec![ty];
            raw.extend_from_slice(body);
            let crc = crc16_ccitt(&raw);
            raw.extend_from_slice(&crc.to_le_bytes());
            let mut e = [0u8; 64];
            let n = cobs::encode(&raw, &mut e).unwrap();
            s.extend_from_slice(&e[..=n]);
        }
        let (dec, out, _) = decode(&s);
        let st = dec.stats();
        assert_eq!(out.len(), 2);
        assert_eq!(st.bad_packets, 7);
        assert_eq!(st.unknown_frames, 1);
        assert_eq!(st.frames_ok, 9);
        assert_eq!(st.bytes_skipped, 0);
    }

    #[test]
    fn chunking_and_reset() {
        let (bytes, _) = gyro_stream(20);
        let (_, whole, _) = decode(&bytes);
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        for b in &bytes {
            dec.feed(std::slice::from_ref(b), &mut out);
        }
        assert!(out.bitwise_eq(&whole));
        assert!(
            !out.is_empty() && out != whole,
            "== follows IEEE (NaN != NaN), bitwise_eq does not"
        );
        // reset() drops a partial frame (counted as skipped) and node state, keeps counters.
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        dec.feed(&bytes[..50], &mut out);
        assert_eq!(dec.pending_len(), 9);
        dec.reset();
        assert_eq!(dec.pending_len(), 0);
        dec.feed(&bytes[41..], &mut out);
        let st = dec.stats();
        assert_eq!(
            st.frames_ok, 20,
            "the first frame, then the 19 after the reset"
        );
        assert_eq!(st.bytes_in, st.bytes_ok + st.bytes_skipped);
        // a run longer than 64 bytes split over many feeds is one cobs error, then decoding resumes
        let mut dec = FrameDecoder::new();
        for _ in 0..10 {
            dec.feed(&[0x22; 30], &mut out);
        }
        out.clear();
        dec.feed(&[0x22, 0x00], &mut out);
        dec.feed(&bytes, &mut out);
        assert_eq!(out.len(), 80);
        assert_eq!(dec.stats().cobs_errors, 1);
        assert_eq!(dec.stats().bytes_skipped, 302);
    }

    #[test]
    fn event_queue_is_bounded() {
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        let f = encode_receiver_status(&ReceiverStatus::default()).unwrap();
        let bytes: Vec<u8> = f.as_bytes().repeat(MAX_QUEUED_EVENTS + 10);
        dec.feed(&bytes, &mut out);
        assert_eq!(dec.events_len(), MAX_QUEUED_EVENTS);
        assert_eq!(dec.stats().events_dropped, 10);
        assert_eq!(dec.drain_events().count(), MAX_QUEUED_EVENTS);
        assert_eq!(dec.events_len(), 0);
    }
}
