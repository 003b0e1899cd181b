//! The daemon's whole wheel path per serial chunk: bytes in, completed speed and odometry outputs out.
//!
//! [`WheelStream::feed`] takes one chunk read from the receiver's serial port with its arrival host time and
//! 1. decodes it ([`FrameDecoder`]),
//! 2. maps each wheel node's clock onto host time ([`MonotonicMapper`] per node, fed one (arrival, newest sample)
//!    pair per node per chunk; nodes that are neither the left nor the right wheel are counted, not mapped),
//! 3. books the decoder's events: radio gaps with host start/end times, node resets, node and receiver status,
//! 4. feeds the samples of both wheels, in stream order and with their accelerometer rows (NaN for GYRO packets),
//!    to the [`OdometryPipeline`] (speeds per wheel and dead reckoning, eq. 16; heading from the in-plane yaw
//!    rates per its yaw source, docs/inplane.md) and hands back what they complete, with the gap events of the
//!    chunk.
//!
//! The pipeline's outputs do not depend on how its input is chunked, so the outputs are a pure function of the
//! byte stream and the arrival times, whatever the split into reads (replay reproduces them bit for bit).
//! With `publish_batch_s > 0` the completed outputs are held and released when the newest sample crosses an
//! output edge at least that much sample time after the previous release.
//!
//! [`WheelStream::hold_until`] is the host time before which no read can complete an output (the serial reader
//! sleeps until then, less `WAKE_MARGIN_S`): mapped sample times are a lower envelope of arrival times (to within
//! the scatter of the bin minima about the fitted line, far below the margin), so the packet that carries the
//! first sample past the next speed-interval edge `(k + 1) / rate` of a wheel, or past the next odometry grid
//! point `j / rate` of the lagging wheel, cannot arrive before that edge (the speed intervals end on the grid:
//! with the nodes in step one read completes both speeds and the odometry row). The packet period is taken from the
//! node's last packet (its samples times their interval), assuming the next packets carry as many samples.
//!
//! The pipeline is borrowed per call rather than owned, so that its owner (the Python `pipeline.OdometryPipeline`)
//! keeps anchoring it (`set_origin`) and reporting its diagnostics.
use std::collections::VecDeque;

use crate::clock::{ClockSettings, ClockState, MonotonicMapper};
use crate::decoder::{Event, FrameDecoder, Samples, Stats};
use crate::error::{Error, Result};
use crate::pipeline::{
    OdometryOutputs, OdometryPipeline, PipelineOutputs, SpeedOutputs, SILENT_WHEEL_S,
};
use crate::protocol::{NodeStatus, ReceiverStatus, NODE_COUNT};

/// Gap events kept per wheel for diagnostics (the newest).
pub const MAX_GAPS_REPORTED: usize = 10;
/// With `publish_batch_s > 0`, outputs are released at the latest after this many samples.
pub const MAX_HELD_SAMPLES: usize = 4096;
/// `hold_until` is this much before the earliest time an output can be due.
pub const WAKE_MARGIN_S: f64 = 0.0005;
/// A wheel this far behind the other does not set `hold_until`.
pub const HOLD_LAG_S: f64 = 0.05;
/// A packet period estimate is believed below this (s).
const MAX_PACKET_S: f64 = 0.01;
const NO_WHEEL: u8 = 255;

/// Parameters of a [`WheelStream`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamSettings {
    /// Node ids of the left (wheel index 0) and right (1) wheels.
    pub nodes: [u8; 2],
    /// The pipeline's output rate (Hz): speed intervals and odometry grid.
    pub output_rate_hz: f64,
    /// 0: outputs every read that completes one; > 0: released at least this much sample time apart.
    pub publish_batch_s: f64,
    /// Clock mapping of the wheel nodes.
    pub clock: ClockSettings,
    /// Smallest step between two mapped times of one node, s.
    pub min_step_s: f64,
}

impl StreamSettings {
    /// The daemon's defaults for these nodes and output rate.
    pub fn new(left_node: u8, right_node: u8, output_rate_hz: f64) -> Self {
        Self {
            nodes: [left_node, right_node],
            output_rate_hz,
            publish_batch_s: 0.0,
            clock: ClockSettings::default(),
            min_step_s: 1e-6,
        }
    }
}

/// A radio gap of one wheel: from its last sample before the gap to its first after it (host times).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GapEvent {
    /// Wheel index (0 left, 1 right).
    pub wheel: usize,
    /// Its node id (docs/protocol.md header).
    pub node: u8,
    /// Missing packets.
    pub lost: u16,
    /// Host time (s) of the wheel's last sample before the gap (None if it had none).
    pub t_start: Option<f64>,
    /// Host time (s) of the first sample after the gap (None if the node clock is not mapped yet).
    pub t_end: Option<f64>,
    /// Arrival host time (s) of the chunk that revealed the gap.
    pub t_host: f64,
}

/// What a chunk revealed besides samples, for the log (counters and status are kept in [`WheelCounters`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamEvent {
    /// Packets of a wheel were lost.
    Gap(GapEvent),
    /// Wheel `wheel`'s node restarted.
    Reset {
        /// Wheel index (0 left, 1 right).
        wheel: usize,
        /// Its node id.
        node: u8,
        /// Node clock (continued across the reset) of the first packet after it, s.
        t_node_s: f64,
    },
}

/// A node STATUS packet as received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeStatusReport {
    /// The packet's sequence number.
    pub seq: u16,
    /// Node clock (s, unwrapped) at the packet.
    pub t_node_s: f64,
    /// Receiver clock (s, unwrapped) when it arrived.
    pub t_rx_s: f64,
    /// Battery, resets, sensor, radio and FIFO counters.
    pub status: NodeStatus,
}

/// Per-wheel counters (what the daemon's diagnostics report).
#[derive(Debug, Clone, PartialEq)]
pub struct WheelCounters {
    /// The wheel's node id.
    pub node: u8,
    /// Samples decoded.
    pub samples: u64,
    /// Arrival host time (s) of the last chunk with samples of this wheel.
    pub last_arrival: Option<f64>,
    /// Mapped host time (s) of the newest sample.
    pub last_sample_t: Option<f64>,
    /// Packets lost in radio gaps, in total.
    pub lost_packets: u64,
    /// Lost packets not yet reported with a speed output.
    pub lost_unreported: u64,
    /// Radio gaps seen.
    pub gap_events: u64,
    /// The newest gaps (at most [`MAX_GAPS_REPORTED`]).
    pub gaps: VecDeque<GapEvent>,
    /// Restarts of the node seen (its clock went back, or a new reset count).
    pub node_resets: u64,
    /// The node's latest STATUS packet.
    pub status: Option<NodeStatusReport>,
}

impl WheelCounters {
    fn new(node: u8) -> Self {
        Self {
            node,
            samples: 0,
            last_arrival: None,
            last_sample_t: None,
            lost_packets: 0,
            lost_unreported: 0,
            gap_events: 0,
            gaps: VecDeque::with_capacity(MAX_GAPS_REPORTED),
            node_resets: 0,
            status: None,
        }
    }
}

/// What one [`WheelStream::feed`] completed (cleared by `feed`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamOutputs {
    /// Speed outputs of the left (0) and right (1) wheel.
    pub speeds: [SpeedOutputs; 2],
    /// Lost packets to report with the first speed output of each wheel (0 when it has none).
    pub lost_first: [u64; 2],
    /// Dead reckoning rows (eq. 16) completed.
    pub odom: OdometryOutputs,
    /// Gaps and resets of the chunk, in stream order.
    pub events: Vec<StreamEvent>,
}

impl StreamOutputs {
    /// Empties every column and the events (capacity kept).
    pub fn clear(&mut self) {
        self.speeds[0].clear();
        self.speeds[1].clear();
        self.lost_first = [0, 0];
        self.odom.clear();
        self.events.clear();
    }

    /// True when nothing was completed and nothing happened.
    pub fn is_empty(&self) -> bool {
        self.speeds[0].is_empty()
            && self.speeds[1].is_empty()
            && self.odom.is_empty()
            && self.events.is_empty()
    }
}

/// The wheel path of the daemon. See the module documentation.
#[derive(Debug, Clone)]
pub struct WheelStream {
    settings: StreamSettings,
    decoder: FrameDecoder,
    clocks: [Option<MonotonicMapper>; 2],
    wheels: [WheelCounters; 2],
    receiver_status: Option<ReceiverStatus>,
    unknown_node_samples: u64,
    /// Samples fed since the last release, and outputs completed meanwhile (`publish_batch_s > 0`).
    held_samples: usize,
    held: PipelineOutputs,
    t_released: Option<f64>,
    // the next-output-due state (`hold_until`)
    newest: [Option<f64>; 2],
    packet_s: [Option<f64>; 2],
    edge_k: [Option<i64>; 2],
    grid_k: Option<i64>,
    // scratch, reused every chunk
    samples: Samples,
    events: Vec<Event>,
    t_s: Vec<f64>,
    wheel_index: Vec<u8>,
    node_t: Vec<f64>,
    mapped: Vec<f64>,
    feed_t: Vec<f64>,
    feed_w: Vec<u8>,
    feed_g: Vec<f64>,
    feed_a: Vec<f64>,
}

impl WheelStream {
    /// Checks the settings (distinct node ids below the protocol's node count, positive rates, clock settings).
    pub fn new(settings: StreamSettings) -> Result<Self> {
        let [l, r] = settings.nodes;
        if l == r || usize::from(l.max(r)) >= NODE_COUNT {
            return Err(Error::Parameter(format!(
                "nodes: left and right must be distinct node ids below {NODE_COUNT}, got {l} and {r}"
            )));
        }
        if !(settings.output_rate_hz > 0.0 && settings.output_rate_hz.is_finite()) {
            return Err(Error::Parameter(format!(
                "output_rate_hz: must be > 0, got {}",
                settings.output_rate_hz
            )));
        }
        if !(settings.publish_batch_s >= 0.0 && settings.publish_batch_s.is_finite()) {
            return Err(Error::Parameter(format!(
                "publish_batch_s: must be >= 0, got {}",
                settings.publish_batch_s
            )));
        }
        if settings.min_step_s.is_nan() || settings.min_step_s < 0.0 {
            return Err(Error::Parameter(format!(
                "min_step_s: must be >= 0, got {}",
                settings.min_step_s
            )));
        }
        MonotonicMapper::new(settings.clock, settings.min_step_s)?; // checks the clock settings
        Ok(Self {
            settings,
            decoder: FrameDecoder::new(),
            clocks: [None, None],
            wheels: [WheelCounters::new(l), WheelCounters::new(r)],
            receiver_status: None,
            unknown_node_samples: 0,
            held_samples: 0,
            held: PipelineOutputs::default(),
            t_released: None,
            newest: [None, None],
            packet_s: [None, None],
            edge_k: [None, None],
            grid_k: None,
            samples: Samples::with_capacity(1024),
            events: Vec::new(),
            t_s: Vec::new(),
            wheel_index: Vec::new(),
            node_t: Vec::new(),
            mapped: Vec::new(),
            feed_t: Vec::new(),
            feed_w: Vec::new(),
            feed_g: Vec::new(),
            feed_a: Vec::new(),
        })
    }

    /// The settings given to [`WheelStream::new`].
    pub fn settings(&self) -> &StreamSettings {
        &self.settings
    }

    /// Decoder counters.
    pub fn decoder_stats(&self) -> &Stats {
        self.decoder.stats()
    }

    /// Per-wheel counters (0 left, 1 right).
    pub fn wheels(&self) -> &[WheelCounters; 2] {
        &self.wheels
    }

    /// The clock mapper of a wheel (None before its first sample).
    pub fn clock(&self, wheel: usize) -> Option<&MonotonicMapper> {
        self.clocks.get(wheel).and_then(Option::as_ref)
    }

    /// Clock diagnostics of a wheel and its clamp count.
    pub fn clock_state(&self, wheel: usize) -> Option<(ClockState, u64)> {
        self.clock(wheel)
            .map(|c| (c.sync.state(), c.clamp.clamped()))
    }

    /// The receiver's last RECEIVER_STATUS.
    pub fn receiver_status(&self) -> Option<&ReceiverStatus> {
        self.receiver_status.as_ref()
    }

    /// Samples of nodes that are neither wheel.
    pub fn unknown_node_samples(&self) -> u64 {
        self.unknown_node_samples
    }

    fn wheel_of(&self, node: u8) -> Option<usize> {
        self.settings.nodes.iter().position(|&n| n == node)
    }

    /// One chunk `data` that arrived at host time `t_host`: decodes, maps, feeds `pipeline` and puts what the
    /// chunk completed into `out` (cleared first). Refuses a pipeline of another output rate.
    pub fn feed(
        &mut self,
        t_host: f64,
        data: &[u8],
        pipeline: &mut OdometryPipeline,
        out: &mut StreamOutputs,
    ) -> Result<()> {
        out.clear();
        if pipeline.output_rate_hz() != self.settings.output_rate_hz {
            return Err(Error::Parameter(format!(
                "pipeline: output rate {} Hz, the stream's is {} Hz",
                pipeline.output_rate_hz(),
                self.settings.output_rate_hz
            )));
        }
        self.samples.clear();
        self.decoder.feed(data, &mut self.samples);
        let before = [self.wheels[0].last_sample_t, self.wheels[1].last_sample_t];
        let n = self.samples.len();
        let mut chunk_newest: [Option<f64>; 2] = [None, None];
        let mut known = 0usize;
        if n > 0 {
            self.t_s.clear();
            self.t_s.resize(n, f64::NAN);
            self.wheel_index.clear();
            self.wheel_index.resize(n, NO_WHEEL);
            let nodes = &self.samples.node;
            let first = nodes[0];
            let single = nodes.iter().all(|&k| k == first);
            for (w, newest) in chunk_newest.iter_mut().enumerate() {
                if single && self.settings.nodes[w] != first {
                    continue;
                }
                let count = self.map_node(w, t_host, single);
                if count > 0 {
                    known += count;
                    *newest = self.wheels[w].last_sample_t;
                }
            }
            self.unknown_node_samples += (n - known) as u64;
        }
        if self.decoder.events_len() > 0 {
            self.book_events(t_host, &before, out);
        }
        if known == 0 {
            return Ok(());
        }
        // feed the pipeline with both wheels' samples in stream order, accelerometer included (NaN rows from GYRO
        // packets)
        let (t, w, g, a): (&[f64], &[u8], &[f64], &[f64]) = if known == n {
            (
                &self.t_s,
                &self.wheel_index,
                self.samples.gyro_rad_s.as_flattened(),
                self.samples.accel_m_s2.as_flattened(),
            )
        } else {
            self.feed_t.clear();
            self.feed_w.clear();
            self.feed_g.clear();
            self.feed_a.clear();
            for i in (0..n).filter(|&i| self.wheel_index[i] != NO_WHEEL) {
                self.feed_t.push(self.t_s[i]);
                self.feed_w.push(self.wheel_index[i]);
                self.feed_g.extend_from_slice(&self.samples.gyro_rad_s[i]);
                self.feed_a.extend_from_slice(&self.samples.accel_m_s2[i]);
            }
            (&self.feed_t, &self.feed_w, &self.feed_g, &self.feed_a)
        };
        pipeline.feed(t, w, g, Some(a), &mut self.held)?;
        self.held_samples += known;
        let crossed = self.advance_edges(&chunk_newest);
        if self.release(crossed) {
            self.held_samples = 0;
            std::mem::swap(&mut out.speeds, &mut self.held.speeds);
            std::mem::swap(&mut out.odom, &mut self.held.odom);
            self.held.clear();
            for (w, s) in out.speeds.iter().enumerate() {
                if !s.is_empty() {
                    out.lost_first[w] = std::mem::take(&mut self.wheels[w].lost_unreported);
                }
            }
        }
        Ok(())
    }

    /// Maps wheel `w`'s samples of the chunk (all of them when `single`), fills `t_s` and `wheel_index` at their
    /// positions and updates the wheel's counters; returns how many there were.
    fn map_node(&mut self, w: usize, t_host: f64, single: bool) -> usize {
        let node = self.settings.nodes[w];
        let nodes = &self.samples.node;
        self.node_t.clear();
        if single {
            self.node_t.extend_from_slice(&self.samples.t_node_s);
        } else {
            self.node_t.extend(
                nodes
                    .iter()
                    .zip(&self.samples.t_node_s)
                    .filter(|(&k, _)| k == node)
                    .map(|(_, &t)| t),
            );
        }
        let m = self.node_t.len();
        if m == 0 {
            return 0;
        }
        let settings = &self.settings;
        let clock = self.clocks[w].get_or_insert_with(|| {
            MonotonicMapper::new(settings.clock, settings.min_step_s)
                .expect("clock settings checked in new")
        });
        // the decoder's node times increase per node: the last is the newest
        clock.update(t_host, self.node_t[m - 1]);
        self.mapped.clear();
        clock.map_into(&self.node_t, &mut self.mapped);
        if single {
            self.t_s.copy_from_slice(&self.mapped);
            self.wheel_index.fill(w as u8);
        } else {
            let mut j = 0;
            for (i, &k) in nodes.iter().enumerate() {
                if k == node {
                    self.t_s[i] = self.mapped[j];
                    self.wheel_index[i] = w as u8;
                    j += 1;
                }
            }
        }
        let newest = self.mapped[m - 1];
        let c = &mut self.wheels[w];
        c.samples += m as u64;
        c.last_arrival = Some(t_host);
        c.last_sample_t = Some(newest);
        if m > 1 {
            // the node's packet period (samples in its last packet x sample interval), for `hold_until`
            let seq = &self.samples.seq;
            let mut it = nodes.iter().zip(seq).rev().filter(|(&k, _)| k == node);
            let last_seq = *it.next().expect("m > 1").1;
            let k = 1 + it.take_while(|(_, &s)| s == last_seq).count();
            let dt = newest - self.mapped[m - 2];
            if k < m || dt > 0.0 {
                self.packet_s[w] = (0.0 < dt && dt < MAX_PACKET_S).then_some(k as f64 * dt);
            }
        }
        m
    }

    /// The decoder's events of this chunk: gaps with host times, resets, status packets.
    fn book_events(&mut self, t_host: f64, before: &[Option<f64>; 2], out: &mut StreamOutputs) {
        self.events.clear();
        self.events.extend(self.decoder.drain_events());
        for i in 0..self.events.len() {
            match self.events[i] {
                Event::ReceiverStatus(s) => self.receiver_status = Some(s),
                Event::NodeStatus {
                    node,
                    seq,
                    t_node_s,
                    t_rx_s,
                    status,
                } => {
                    if let Some(w) = self.wheel_of(node) {
                        self.wheels[w].status = Some(NodeStatusReport {
                            seq,
                            t_node_s,
                            t_rx_s,
                            status,
                        });
                    }
                }
                Event::Reset { node, t_node_s } => {
                    if let Some(w) = self.wheel_of(node) {
                        self.wheels[w].node_resets += 1;
                        out.events.push(StreamEvent::Reset {
                            wheel: w,
                            node,
                            t_node_s,
                        });
                    }
                }
                Event::Gap {
                    node,
                    lost,
                    t_node_s,
                } => {
                    let Some(w) = self.wheel_of(node) else {
                        continue;
                    };
                    // the gap runs from this node's last sample before it to its first packet after it
                    let t_end = self.clocks[w].as_ref().and_then(|c| c.sync.map(t_node_s));
                    let mut t_start = before[w];
                    let earlier = self
                        .samples
                        .node
                        .iter()
                        .zip(&self.samples.t_node_s)
                        .zip(&self.t_s)
                        .filter(|((&k, &tn), _)| k == node && tn < t_node_s)
                        .map(|(_, &t)| t)
                        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
                    if earlier.is_some() {
                        t_start = earlier;
                    }
                    let gap = GapEvent {
                        wheel: w,
                        node,
                        lost,
                        t_start,
                        t_end,
                        t_host,
                    };
                    let c = &mut self.wheels[w];
                    c.lost_packets += u64::from(lost);
                    c.lost_unreported += u64::from(lost);
                    c.gap_events += 1;
                    if c.gaps.len() == MAX_GAPS_REPORTED {
                        c.gaps.pop_front();
                    }
                    c.gaps.push_back(gap);
                    out.events.push(StreamEvent::Gap(gap));
                }
            }
        }
    }

    /// Moves the speed-interval edges and the odometry grid point on; true when the chunk crossed one.
    fn advance_edges(&mut self, chunk_newest: &[Option<f64>; 2]) -> bool {
        let rate = self.settings.output_rate_hz;
        let mut crossed = false;
        for (w, t_new) in chunk_newest.iter().enumerate() {
            if let Some(t) = *t_new {
                self.newest[w] = Some(t);
                let k = (t * rate).floor() as i64; // the speed interval [k, k + 1] / rate the wheel is in
                if Some(k) != self.edge_k[w] {
                    self.edge_k[w] = Some(k);
                    crossed = true;
                }
            }
        }
        if let [Some(a), Some(b)] = self.newest {
            let k = (a.min(b) * rate).floor() as i64;
            if Some(k) != self.grid_k {
                self.grid_k = Some(k);
                crossed = true;
            }
        }
        crossed
    }

    /// Whether the outputs held so far are handed out now (`publish_batch_s`).
    fn release(&mut self, crossed: bool) -> bool {
        let batch_s = self.settings.publish_batch_s;
        if batch_s <= 0.0 {
            return true;
        }
        if self.held_samples >= MAX_HELD_SAMPLES {
            return true;
        }
        if !crossed {
            return false;
        }
        let t_new = match self.newest {
            [Some(a), Some(b)] => a.max(b),
            [Some(a), None] | [None, Some(a)] => a,
            [None, None] => return true,
        };
        if self.t_released.is_some_and(|t| t_new - t < batch_s) {
            return false;
        }
        self.t_released = Some(t_new);
        true
    }

    /// Host time before which no chunk can complete an output, less [`WAKE_MARGIN_S`]; None when unknown (no
    /// wheel seen yet). A wheel more than [`HOLD_LAG_S`] behind the other does not count.
    pub fn hold_until(&self) -> Option<f64> {
        let rate = self.settings.output_rate_hz;
        let [n0, n1] = self.newest;
        let lead = match (n0, n1) {
            (None, None) => return None,
            (Some(a), None) | (None, Some(a)) => a,
            (Some(a), Some(b)) => a.max(b),
        };
        let mut edges = self.edge_k.map(|k| k.map(|k| (k + 1) as f64 / rate));
        if let (Some(a), Some(b), Some(g)) = (n0, n1, self.grid_k) {
            if (a - b).abs() <= HOLD_LAG_S {
                let lag = if a <= b { 0 } else { 1 };
                let t_grid = (g + 1) as f64 / rate;
                edges[lag] = Some(edges[lag].map_or(t_grid, |e| e.min(t_grid)));
            }
        }
        if let (Some(a), Some(b)) = (n0, n1) {
            if (a - b).abs() >= SILENT_WHEEL_S {
                // one wheel silent: the grid advances with the leading one, SILENT_WHEEL_S behind it
                let lead_w = if a >= b { 0 } else { 1 };
                let t_grid =
                    (((lead - SILENT_WHEEL_S) * rate).floor() + 1.0) / rate + SILENT_WHEEL_S;
                edges[lead_w] = Some(edges[lead_w].map_or(t_grid, |e| e.min(t_grid)));
            }
        }
        let mut due = f64::INFINITY;
        for (w, e) in edges.iter().enumerate() {
            let (Some(t_new), Some(mut edge)) = (self.newest[w], *e) else {
                continue;
            };
            if lead - t_new > HOLD_LAG_S {
                continue;
            }
            if let Some(p) = self.packet_s[w] {
                if edge > t_new {
                    // the first sample past the edge comes in the first packet whose last sample is past it
                    edge = t_new + ((edge - t_new) / p - 1e-6).ceil() * p;
                }
            }
            due = due.min(edge);
        }
        due.is_finite().then_some(due - WAKE_MARGIN_S)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::FrameEncoder;
    use crate::heading::{HeadingSettings, YawSource};
    use crate::noise::test_rng::Gauss;
    use crate::noise::GyroNoise;
    use crate::odometry::AxleAxis;
    use crate::pipeline::{RateFilterKind, WheelPipeline, WheelSettings};

    const ODR: f64 = 1660.0;
    const HOST0: f64 = 1.75e9;

    fn pipeline() -> OdometryPipeline {
        pipeline_with(YawSource::Differential)
    }

    fn pipeline_with(source: YawSource) -> OdometryPipeline {
        let wheel = |axis| {
            WheelPipeline::new(WheelSettings {
                axle_axis: axis,
                radius_m: 0.1651,
                sample_rate_hz: ODR,
                output_rate_hz: 100.0,
                noise: GyroNoise::lsm6ds33(),
                filter: RateFilterKind::Kalman { q_omega: None },
                standstill_window_s: 1.0,
                standstill_threshold_rad_s: 0.05,
                bias_init_min_s: 1.0,
                inplane: None,
            })
            .unwrap()
        };
        OdometryPipeline::with_heading(
            wheel(AxleAxis::PlusZ),
            wheel(AxleAxis::MinusZ),
            1.2,
            HeadingSettings::new(source),
        )
        .unwrap()
    }

    /// IMU packets (2 samples with the accelerometer, 1660 Hz) of nodes 0 and 1: the wheel rolls from 1.5 s on,
    /// gravity turning in the in-plane axes; arrival 2 ms after the last sample.
    fn imu_frames(seconds: f64, seed: u64) -> Vec<(f64, Vec<u8>)> {
        let mut rng = Gauss::new(seed);
        let mut out = Vec::new();
        for node in [0u8, 1] {
            let mut enc = FrameEncoder::new(node, 2000, 16, ODR as u32).unwrap();
            let t0_us = 2_000_000.0 + 7_000_000.0 * f64::from(node);
            let mut phase = 0.0f64;
            for k in 0..(seconds * ODR / 2.0) as usize {
                let t_first = 2.0 * k as f64 / ODR;
                let (mut gyro, mut accel) = (Vec::new(), Vec::new());
                for i in 0..2 {
                    let t = t_first + i as f64 / ODR;
                    let w = if t > 1.5 {
                        3.0 * (t - 1.5).min(2.0)
                    } else {
                        0.0
                    };
                    phase -= w / ODR;
                    gyro.push([0.004 * rng.normal(), 0.004 * rng.normal(), w + 0.01]);
                    accel.push([9.8 * phase.cos(), 9.8 * phase.sin(), 0.1 * rng.normal()]);
                }
                let t_last = t_first + 1.0 / ODR;
                let frame = enc
                    .encode(
                        (t0_us + t_first * 1e6) as u32,
                        (t_last * 1e6) as u32,
                        &gyro,
                        Some(&accel),
                    )
                    .unwrap();
                out.push((HOST0 + t_last + 2e-3, frame.as_bytes().to_vec()));
            }
        }
        out.sort_by(|a, b| a.0.total_cmp(&b.0));
        out
    }

    /// (arrival host time, frame bytes) of `nodes` at 1660 Hz, 4 samples per packet, node clocks with offsets
    /// and drift, latency 2 ms plus jitter; packets in `drop` (node, k) are lost on the radio.
    fn frames(seconds: f64, nodes: &[u8], drop: &[(u8, usize)], seed: u64) -> Vec<(f64, Vec<u8>)> {
        let mut rng = Gauss::new(seed);
        let period = 4.0 / ODR;
        let mut out = Vec::new();
        for &node in nodes {
            let mut enc = FrameEncoder::new(node, 2000, 16, ODR as u32).unwrap();
            let t0_us = 2_000_000.0 + 7_000_000.0 * f64::from(node);
            let drift = 40e-6 - 30e-6 * f64::from(node);
            for k in 0..(seconds / period) as usize {
                let t_first = k as f64 * period;
                let t_last = t_first + 3.0 / ODR;
                let gyro: Vec<[f64; 3]> = (0..4)
                    .map(|i| {
                        let t = t_first + i as f64 / ODR;
                        let w = if t > 1.5 {
                            3.0 * (t - 1.5).min(2.0)
                        } else {
                            0.0
                        };
                        [0.004 * rng.normal(), 0.004 * rng.normal(), w + 0.01]
                    })
                    .collect();
                let frame = enc
                    .encode(
                        (t0_us + t_first * (1.0 + drift) * 1e6) as u32,
                        (t_last * 1e6) as u32,
                        &gyro,
                        None,
                    )
                    .unwrap();
                if drop.contains(&(node, k)) {
                    continue;
                }
                out.push((HOST0 + t_last + 3e-4, frame.as_bytes().to_vec())); // at the receiver
            }
        }
        out.sort_by(|a, b| a.0.total_cmp(&b.0));
        // USB latency 1.7 ms plus jitter; a serial stream does not reorder: a late chunk holds back the rest
        let mut prev = f64::NEG_INFINITY;
        for f in &mut out {
            f.0 = (f.0 + 1.7e-3 - 0.8e-3 * (1.0 - rng.uniform()).ln()).max(prev);
            prev = f.0;
        }
        out
    }

    /// Reads of the stream: frames arriving within `merge_s` of the first of a read go into it.
    fn reads(frames: &[(f64, Vec<u8>)], merge_s: f64) -> Vec<(f64, Vec<u8>)> {
        let mut out: Vec<(f64, Vec<u8>)> = Vec::new();
        let mut start = f64::NEG_INFINITY;
        for (t, f) in frames {
            match out.last_mut() {
                Some(last) if t - start < merge_s => {
                    last.0 = *t;
                    last.1.extend_from_slice(f);
                }
                _ => {
                    start = *t;
                    out.push((*t, f.clone()));
                }
            }
        }
        out
    }

    /// Every output as bits, with the arrival time of the read that completed it.
    #[derive(Default, Debug, PartialEq)]
    struct Collected {
        speeds: [Vec<[u64; 5]>; 2],
        odom: Vec<[u64; 3]>,
        gaps: Vec<GapEvent>,
    }

    fn run(stream: &mut WheelStream, reads: &[(f64, Vec<u8>)]) -> Collected {
        let mut p = pipeline();
        let mut out = StreamOutputs::default();
        let mut c = Collected::default();
        for (t, data) in reads {
            stream.feed(*t, data, &mut p, &mut out).unwrap();
            for w in 0..2 {
                let s = &out.speeds[w];
                for i in 0..s.len() {
                    let lost = if i == 0 { out.lost_first[w] } else { 0 };
                    c.speeds[w].push([
                        s.t_s[i].to_bits(),
                        s.speed_m_s[i].to_bits(),
                        s.bias_rad_s[i].to_bits(),
                        lost,
                        t.to_bits(),
                    ]);
                }
            }
            for i in 0..out.odom.len() {
                c.odom.push([
                    out.odom.t_s[i].to_bits(),
                    out.odom.x_m[i].to_bits(),
                    out.odom.s_left_m[i].to_bits(),
                ]);
            }
            for e in &out.events {
                if let StreamEvent::Gap(g) = e {
                    c.gaps.push(*g);
                }
            }
        }
        c
    }

    fn stream() -> WheelStream {
        WheelStream::new(StreamSettings::new(0, 1, 100.0)).unwrap()
    }

    #[test]
    fn the_accelerometer_reaches_the_pipeline_and_gyro_packets_leave_it_unused() {
        let all = |s: &mut WheelStream, p: &mut OdometryPipeline, f: &[(f64, Vec<u8>)]| {
            let mut out = StreamOutputs::default();
            let mut got = Vec::new();
            for (t, data) in reads(f, 1e-3) {
                s.feed(t, &data, p, &mut out).unwrap();
                got.push(out.clone());
            }
            got
        };
        // IMU packets: every sample carries the accelerometer, the in-plane estimators lock
        let f = imu_frames(4.0, 8);
        let mut p = pipeline_with(YawSource::Auto);
        all(&mut stream(), &mut p, &f);
        for wp in p.wheels() {
            let d = wp.diagnostics();
            assert!(d.samples > 6000 && d.accel_samples == d.samples, "{d:?}");
            assert!(wp.inplane().is_some_and(|e| e.locked()));
        }
        assert!(p.heading().inplane_seen());
        // GYRO packets: NaN accelerometer rows, the outputs of eq. 16
        let f = frames(4.0, &[0, 1], &[], 9);
        let mut p = pipeline_with(YawSource::Auto);
        let got = all(&mut stream(), &mut p, &f);
        let want = all(&mut stream(), &mut pipeline(), &f);
        assert_eq!(got, want);
        assert!(p.wheels().iter().all(|wp| wp.inplane().is_none()));
    }

    #[test]
    fn outputs_at_rate_and_clocks_mapped() {
        let f = frames(6.0, &[0, 1], &[], 1);
        let mut s = stream();
        let c = run(&mut s, &reads(&f, 1e-3));
        for w in 0..2 {
            assert!(c.speeds[w].len() > 580, "{}", c.speeds[w].len());
            let t: Vec<f64> = c.speeds[w].iter().map(|r| f64::from_bits(r[0])).collect();
            assert!(t.windows(2).all(|p| (p[1] - p[0] - 0.01).abs() < 1e-6));
            assert_eq!(s.wheels()[w].samples, (6.0 * ODR / 4.0) as u64 * 4);
            // node clock at drive time 5 s maps onto host time + the minimal latency (2 ms)
            let drift = 40e-6 - 30e-6 * w as f64;
            let node_t = 2.0 + 7.0 * w as f64 + 5.0 * (1.0 + drift) + 3.0 / ODR;
            let mapped = s.clock(w).unwrap().sync.map(node_t).unwrap();
            assert!(
                (mapped - (HOST0 + 5.0 + 3.0 / ODR) - 2e-3).abs() < 3e-4,
                "{mapped}"
            );
        }
        assert!(c.odom.len() > 580);
        assert_eq!(s.unknown_node_samples(), 0);
    }

    #[test]
    fn outputs_do_not_depend_on_how_the_bytes_are_split_into_reads() {
        let f = frames(4.0, &[0, 1], &[(0, 300)], 2);
        let r = reads(&f, 1e-3);
        let whole = run(&mut stream(), &r);
        assert!(whole.speeds[0].len() > 350 && whole.odom.len() > 350 && whole.gaps.len() == 1);
        // every read split inside its first frame (a partial frame carried over to the next read, at the same
        // arrival time): bit for bit the same outputs, reported by the read that completes them
        let mut rng = Gauss::new(9);
        let mut split = Vec::new();
        let mut split_anywhere = Vec::new();
        for (t, data) in &r {
            let first_end = data.iter().position(|&b| b == 0).unwrap();
            let cut = 1 + (rng.uniform() * first_end as f64) as usize;
            split.push((*t, data[..cut].to_vec()));
            split.push((*t, data[cut..].to_vec()));
            let cut = (rng.uniform() * data.len() as f64) as usize;
            split_anywhere.push((*t, data[..cut].to_vec()));
            split_anywhere.push((*t, data[cut..].to_vec()));
        }
        assert_eq!(whole, run(&mut stream(), &split));
        // split anywhere: the clocks see other (arrival, newest sample) pairs, so sample times move by
        // microseconds; the outputs stay on the same grid with nearly the same values
        let other = run(&mut stream(), &split_anywhere);
        assert_eq!(other.odom.len(), whole.odom.len());
        for w in 0..2 {
            assert_eq!(other.speeds[w].len(), whole.speeds[w].len());
            for (a, b) in other.speeds[w].iter().zip(&whole.speeds[w]) {
                assert_eq!(a[0], b[0]);
                let (va, vb) = (f64::from_bits(a[1]), f64::from_bits(b[1]));
                assert!(
                    (va - vb).abs() < 1e-3 || (va.is_nan() && vb.is_nan()),
                    "{va} {vb}"
                );
            }
        }
    }

    #[test]
    fn unknown_nodes_are_counted_not_fed() {
        let f = frames(3.0, &[0, 1], &[], 3);
        let with = frames(3.0, &[0, 1, 5], &[], 3);
        let mut a = stream();
        let mut b = stream();
        let ca = run(&mut a, &reads(&f, 1e-3));
        let cb = run(&mut b, &reads(&with, 1e-3));
        assert_eq!(b.unknown_node_samples(), a.wheels()[0].samples);
        assert_eq!(a.unknown_node_samples(), 0);
        assert!(b.clock(0).is_some() && ca.odom.len() > 250 && cb.odom.len() > 250);
        assert_eq!(b.wheels()[0].samples, a.wheels()[0].samples);
    }

    #[test]
    fn gaps_are_reported_with_host_times_and_with_the_next_speed_output() {
        let lost: Vec<(u8, usize)> = (1500..1530).map(|k| (0, k)).collect();
        let f = frames(6.0, &[0, 1], &lost, 4);
        let mut s = stream();
        let c = run(&mut s, &reads(&f, 1e-3));
        let period = 4.0 / ODR;
        assert_eq!(c.gaps.len(), 1);
        let g = c.gaps[0];
        assert_eq!((g.wheel, g.lost), (0, 30));
        let t_start = g.t_start.unwrap() - HOST0;
        let t_end = g.t_end.unwrap() - HOST0;
        assert!(
            (t_start - (1500.0 * period - 1.0 / ODR + 2e-3)).abs() < 3e-4,
            "{t_start}"
        );
        assert!((t_end - (1530.0 * period + 2e-3)).abs() < 3e-4, "{t_end}");
        let w = &s.wheels()[0];
        assert_eq!((w.lost_packets, w.gap_events, w.gaps.len()), (30, 1, 1));
        let reported: Vec<u64> = c.speeds[0]
            .iter()
            .map(|r| r[3])
            .filter(|&l| l > 0)
            .collect();
        assert_eq!(reported, vec![30]);
        assert_eq!(s.wheels()[1].lost_packets, 0);
    }

    #[test]
    fn hold_until_is_a_lower_bound_of_the_next_output() {
        let f = frames(8.0, &[0, 1], &[], 5);
        let r = reads(&f, 1e-3);
        let mut s = stream();
        let mut p = pipeline();
        let mut out = StreamOutputs::default();
        let mut hold: Option<f64> = None;
        let (mut idle, mut idle_early, mut early_with_output) = (0, 0, 0);
        for (t, data) in &r {
            s.feed(*t, data, &mut p, &mut out).unwrap();
            let completes =
                !(out.speeds[0].is_empty() && out.speeds[1].is_empty() && out.odom.is_empty());
            if let Some(h) = hold.filter(|_| *t - r[0].0 > 3.0) {
                if completes && *t < h {
                    early_with_output += 1;
                }
                if !completes {
                    idle += 1;
                    idle_early += (*t < h) as usize;
                }
            }
            hold = s.hold_until();
        }
        assert_eq!(early_with_output, 0);
        assert!(idle > 300 && 2 * idle_early > idle, "{idle} {idle_early}");
    }

    #[test]
    fn hold_until_follows_the_odometry_grid_with_one_wheel_silent() {
        // the right node goes silent after 3 s: odometry rows then come SILENT_WHEEL_S behind the left wheel
        let drop: Vec<(u8, usize)> = (1245..4000).map(|k| (1u8, k)).collect();
        let f = frames(8.0, &[0, 1], &drop, 7);
        let r = reads(&f, 1e-3);
        let mut s = stream();
        let mut p = pipeline();
        let mut out = StreamOutputs::default();
        let mut hold: Option<f64> = None;
        let (mut rows, mut early) = (0, 0);
        for (t, data) in &r {
            s.feed(*t, data, &mut p, &mut out).unwrap();
            if *t - r[0].0 > 5.0 && !out.odom.is_empty() {
                rows += 1;
                early += hold.is_some_and(|h| *t < h) as usize;
            }
            hold = s.hold_until();
        }
        assert!(rows > 100, "{rows}");
        assert_eq!(early, 0);
    }

    #[test]
    fn publish_batch_holds_outputs_without_changing_them() {
        let f = frames(4.0, &[0, 1], &[], 6);
        let r = reads(&f, 1e-3);
        let eager = run(&mut stream(), &r);
        let mut settings = StreamSettings::new(0, 1, 100.0);
        settings.publish_batch_s = 0.05;
        let mut batched_stream = WheelStream::new(settings).unwrap();
        let batched = run(&mut batched_stream, &r);
        let strip = |v: &[[u64; 5]]| {
            v.iter()
                .map(|x| [x[0], x[1], x[2], x[3]])
                .collect::<Vec<_>>()
        };
        for w in 0..2 {
            // the same outputs, except those still held at the end (less than a batch)
            let (e, b) = (strip(&eager.speeds[w]), strip(&batched.speeds[w]));
            assert!(
                b.len() <= e.len() && b.len() + 6 >= e.len(),
                "{} {}",
                b.len(),
                e.len()
            );
            assert_eq!(e[..b.len()], b[..]);
            let reads_with_output: std::collections::BTreeSet<u64> =
                batched.speeds[w].iter().map(|x| x[4]).collect();
            assert!(reads_with_output.len() < batched.speeds[w].len() / 3);
        }
        assert!(
            batched.odom.len() <= eager.odom.len() && batched.odom.len() + 6 >= eager.odom.len()
        );
        assert_eq!(eager.odom[..batched.odom.len()], batched.odom[..]);
    }

    #[test]
    fn bad_settings_are_refused() {
        assert!(WheelStream::new(StreamSettings::new(1, 1, 100.0)).is_err());
        assert!(WheelStream::new(StreamSettings::new(0, 1, 0.0)).is_err());
        let mut s = StreamSettings::new(0, 1, 100.0);
        s.publish_batch_s = -1.0;
        assert!(WheelStream::new(s).is_err());
    }
}
