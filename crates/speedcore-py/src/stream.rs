//! Python binding of speedcore::{clock, stream}: the node-clock mapping (timesync.py wraps it) and the daemon's
//! wheel path per serial chunk (daemon.GatewayCore calls it once per read). Type conversion only; contract in
//! python/inertial_gateway/speedcore.pyi. Per chunk the binding builds only what the daemon publishes: plain
//! tuples of floats (non-finite values as None, ready for JSON), and event dicts only when there are events.
use std::borrow::Cow;

use numpy::{AllowTypeChange, PyArray1, PyArrayLike1};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use speedcore::clock::{ClockSettings, ClockState, ClockSync, MonotonicClamp};
use speedcore::stream::{
    self, GapEvent, NodeStatusReport, StreamEvent, StreamOutputs, StreamSettings, WheelStream,
};

use crate::arrays::DETACH_MIN_BYTES;
use crate::errors::{to_py, ParameterError};
use crate::pipeline::PyOdometryPipeline;

/// JSON-safe: non-finite as None.
#[inline]
fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn clock_dict<'py>(
    py: Python<'py>,
    s: &ClockState,
    clamped: Option<u64>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("offset_s", s.offset_s)?;
    d.set_item("drift_ppm", s.drift_ppm)?;
    d.set_item("bins", s.bins)?;
    d.set_item("jitter_s", s.jitter_s)?;
    d.set_item("pairs", s.pairs)?;
    d.set_item("resets", s.resets)?;
    if let Some(c) = clamped {
        d.set_item("clamped", c)?;
    }
    Ok(d)
}

fn not_ready() -> PyErr {
    PyRuntimeError::new_err("ClockSync.map before any update")
}

// -------------------------------------------------------------------------------------------- ClockSync

/// Online lower-envelope estimate of t_host = a + (1 + d) t_node for one clock (timesync.ClockSync wraps it).
#[pyclass(name = "ClockSync", module = "inertial_gateway.speedcore")]
pub struct PyClockSync {
    inner: ClockSync,
}

#[pymethods]
impl PyClockSync {
    #[new]
    #[pyo3(signature = (bin_s = 1.0, window_s = 30.0, reset_threshold_s = 0.5, max_drift = 500e-6))]
    fn new(bin_s: f64, window_s: f64, reset_threshold_s: f64, max_drift: f64) -> PyResult<Self> {
        let inner = ClockSync::new(ClockSettings {
            bin_s,
            window_s,
            reset_threshold_s,
            max_drift,
        })
        .map_err(to_py)?;
        Ok(Self { inner })
    }

    /// Adds one (arrival host time, newest node sample time) pair.
    fn update(&mut self, t_host: f64, t_node_s: f64) {
        self.inner.update(t_host, t_node_s);
    }

    /// Host time of one node time (RuntimeError before the first pair).
    fn map(&self, t_node_s: f64) -> PyResult<f64> {
        self.inner.map(t_node_s).ok_or_else(not_ready)
    }

    /// Host times of an array of node times with the current line.
    fn map_array<'py>(
        &self,
        py: Python<'py>,
        t_node_s: PyArrayLike1<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let fit = self.inner.fit().ok_or_else(not_ready)?;
        let t = t_node_s.as_array();
        Ok(PyArray1::from_iter(py, t.iter().map(|&x| fit.map(x))))
    }

    /// The current line (offset_s, drift, t_ref_s), or None before the first pair.
    #[getter]
    fn fit(&self) -> Option<(f64, f64, f64)> {
        self.inner.fit().map(|f| (f.offset_s, f.drift, f.t_ref_s))
    }

    #[getter]
    fn ready(&self) -> bool {
        self.inner.ready()
    }

    #[getter]
    fn resets(&self) -> u64 {
        self.inner.resets()
    }

    #[getter]
    fn pairs(&self) -> u64 {
        self.inner.pairs()
    }

    /// (bin_s, window_s, reset_threshold_s, max_drift).
    #[getter]
    fn settings(&self) -> (f64, f64, f64, f64) {
        let s = self.inner.settings();
        (s.bin_s, s.window_s, s.reset_threshold_s, s.max_drift)
    }

    /// offset_s, drift_ppm, bins, jitter_s, pairs, resets.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        clock_dict(py, &self.inner.state(), None)
    }
}

// ------------------------------------------------------------------------------------- MonotonicMapper

/// A ClockSync (shared with Python: the one given) whose mapped times never go back.
#[pyclass(name = "MonotonicMapper", module = "inertial_gateway.speedcore")]
pub struct PyMonotonicMapper {
    sync: Py<PyClockSync>,
    clamp: MonotonicClamp,
}

#[pymethods]
impl PyMonotonicMapper {
    #[new]
    #[pyo3(signature = (sync, min_step_s = 1e-6))]
    fn new(sync: Py<PyClockSync>, min_step_s: f64) -> PyResult<Self> {
        if min_step_s.is_nan() || min_step_s < 0.0 {
            return Err(ParameterError::new_err(format!(
                "min_step_s: must be >= 0, got {min_step_s}"
            )));
        }
        Ok(Self {
            sync,
            clamp: MonotonicClamp::new(min_step_s),
        })
    }

    /// See ClockSync.update.
    fn update(&mut self, py: Python<'_>, t_host: f64, t_node_s: f64) {
        let mut s = self.sync.bind(py).borrow_mut();
        s.inner.update(t_host, t_node_s);
        self.clamp.after_update(&s.inner);
    }

    /// Host times of node times given in stream order; monotonic across calls.
    fn map_array<'py>(
        &mut self,
        py: Python<'py>,
        t_node_s: PyArrayLike1<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let s = self.sync.bind(py).borrow();
        let t: Cow<[f64]> = match t_node_s.as_slice() {
            Ok(v) => Cow::Borrowed(v),
            Err(_) => Cow::Owned(t_node_s.as_array().to_vec()),
        };
        let mut out = Vec::with_capacity(t.len());
        if !self.clamp.map_into(&s.inner, &t, &mut out) {
            return Err(not_ready());
        }
        Ok(PyArray1::from_vec(py, out))
    }

    #[getter]
    fn sync(&self, py: Python<'_>) -> Py<PyClockSync> {
        self.sync.clone_ref(py)
    }

    #[getter]
    fn clamped(&self) -> u64 {
        self.clamp.clamped()
    }

    #[getter]
    fn min_step_s(&self) -> f64 {
        self.clamp.min_step_s()
    }
}

// ----------------------------------------------------------------------------------------- WheelStream

fn gap_dict<'py>(py: Python<'py>, g: &GapEvent) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("t_start", g.t_start.and_then(finite))?;
    d.set_item("t_end", g.t_end.and_then(finite))?;
    d.set_item("lost", g.lost)?;
    d.set_item("t_host", g.t_host)?;
    Ok(d)
}

fn status_dict<'py>(py: Python<'py>, r: &NodeStatusReport) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let s = &r.status;
    d.set_item("seq", r.seq)?;
    d.set_item("t_node_s", r.t_node_s)?;
    d.set_item("t_rx_s", r.t_rx_s)?;
    crate::wire::set_node_status(&d, s)?;
    Ok(d)
}

/// The daemon's wheel path: decoder, one clock mapper per wheel node, gap/reset/status bookkeeping, feeding
/// the given OdometryPipeline (shared: its owner keeps set_origin and diagnostics) on every chunk.
#[pyclass(name = "WheelStream", module = "inertial_gateway.speedcore")]
pub struct PyWheelStream {
    inner: WheelStream,
    pipeline: Py<PyOdometryPipeline>,
    out: StreamOutputs,
}

impl PyWheelStream {
    fn wheel_checked(&self, index: usize) -> PyResult<usize> {
        if index < 2 {
            Ok(index)
        } else {
            Err(ParameterError::new_err(format!(
                "index: must be 0 (left) or 1 (right), got {index}"
            )))
        }
    }

    /// (left speed rows, right speed rows, odometry rows, events or None) of `self.out`.
    fn outputs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let o = &self.out;
        let mut speeds = Vec::with_capacity(2);
        for (w, s) in o.speeds.iter().enumerate() {
            let rows = PyList::empty(py);
            for i in 0..s.len() {
                let lost = if i == 0 { o.lost_first[w] } else { 0 };
                rows.append((
                    finite(s.t_s[i]),
                    finite(s.omega_rad_s[i]),
                    finite(s.bias_rad_s[i]),
                    finite(s.speed_m_s[i]),
                    lost,
                ))?;
            }
            speeds.push(rows);
        }
        let d = &o.odom;
        let odom = PyList::empty(py);
        for i in 0..d.len() {
            odom.append((
                finite(d.t_s[i]),
                finite(d.x_m[i]),
                finite(d.y_m[i]),
                finite(d.yaw_enu_rad[i]),
                finite(d.v_m_s[i]),
                finite(d.yaw_rate_rad_s[i]),
                finite(d.s_left_m[i]),
                finite(d.s_right_m[i]),
            ))?;
        }
        let events: Option<Bound<'py, PyList>> = if o.events.is_empty() {
            None
        } else {
            let list = PyList::empty(py);
            for e in &o.events {
                let d = PyDict::new(py);
                match e {
                    StreamEvent::Gap(g) => {
                        d.set_item("kind", "gap")?;
                        d.set_item("wheel", g.wheel)?;
                        d.set_item("node", g.node)?;
                        d.set_item("lost", g.lost)?;
                        d.set_item("t_start", g.t_start.and_then(finite))?;
                        d.set_item("t_end", g.t_end.and_then(finite))?;
                    }
                    StreamEvent::Reset {
                        wheel,
                        node,
                        t_node_s,
                    } => {
                        d.set_item("kind", "reset")?;
                        d.set_item("wheel", *wheel)?;
                        d.set_item("node", *node)?;
                        d.set_item("t_node_s", *t_node_s)?;
                    }
                }
                list.append(d)?;
            }
            Some(list)
        };
        let [left, right]: [Bound<'py, PyList>; 2] = speeds.try_into().expect("two wheels");
        (left, right, odom, events).into_pyobject(py)
    }
}

#[pymethods]
impl PyWheelStream {
    #[new]
    #[pyo3(signature = (pipeline, left_node, right_node, publish_batch_s = 0.0))]
    fn new(
        py: Python<'_>,
        pipeline: Py<PyOdometryPipeline>,
        left_node: u8,
        right_node: u8,
        publish_batch_s: f64,
    ) -> PyResult<Self> {
        let rate = pipeline.bind(py).borrow().inner.output_rate_hz();
        let mut settings = StreamSettings::new(left_node, right_node, rate);
        settings.publish_batch_s = publish_batch_s;
        Ok(Self {
            inner: WheelStream::new(settings).map_err(to_py)?,
            pipeline,
            out: StreamOutputs::default(),
        })
    }

    /// One chunk that arrived at host time t_host. Returns None when it completed nothing and revealed no gap
    /// or reset, else (left, right, odometry, events): speed rows (t, omega_rad_s, bias_rad_s, speed_m_s,
    /// lost_packets), odometry rows (t, x_m, y_m, yaw_enu, v_m_s, yaw_rate_rad_s, s_left_m, s_right_m), non-finite
    /// values as None; events None or a list of {"kind": "gap", "wheel", "node", "lost", "t_start", "t_end"} /
    /// {"kind": "reset", "wheel", "node", "t_node_s"}.
    fn feed<'py>(
        &mut self,
        py: Python<'py>,
        t_host: f64,
        data: Cow<'_, [u8]>,
    ) -> PyResult<Option<Bound<'py, PyTuple>>> {
        {
            let mut p = self.pipeline.bind(py).borrow_mut();
            let (inner, pipe, out) = (&mut self.inner, &mut p.inner, &mut self.out);
            let bytes: &[u8] = &data;
            if bytes.len() >= DETACH_MIN_BYTES {
                py.detach(|| inner.feed(t_host, bytes, pipe, out))
            } else {
                inner.feed(t_host, bytes, pipe, out)
            }
            .map_err(to_py)?;
        }
        if self.out.is_empty() {
            return Ok(None);
        }
        self.outputs(py).map(Some)
    }

    /// Host time before which no chunk can complete an output (less a wake-up margin); None when unknown.
    fn hold_until(&self) -> Option<f64> {
        self.inner.hold_until()
    }

    /// One wheel's counters (0 left, 1 right): node, samples, last_arrival, last_sample_t, lost_packets,
    /// gap_events, gaps (newest, dicts t_start, t_end, lost, t_host), node_resets, status (dict or None), clock
    /// (ClockSync.state plus clamped, or None).
    fn wheel<'py>(&self, py: Python<'py>, index: usize) -> PyResult<Bound<'py, PyDict>> {
        let w = &self.inner.wheels()[self.wheel_checked(index)?];
        let d = PyDict::new(py);
        d.set_item("node", w.node)?;
        d.set_item("samples", w.samples)?;
        d.set_item("last_arrival", w.last_arrival)?;
        d.set_item("last_sample_t", w.last_sample_t)?;
        d.set_item("lost_packets", w.lost_packets)?;
        d.set_item("gap_events", w.gap_events)?;
        let gaps = PyList::empty(py);
        for g in &w.gaps {
            gaps.append(gap_dict(py, g)?)?;
        }
        d.set_item("gaps", gaps)?;
        d.set_item("node_resets", w.node_resets)?;
        d.set_item(
            "status",
            w.status.as_ref().map(|s| status_dict(py, s)).transpose()?,
        )?;
        d.set_item(
            "clock",
            self.inner
                .clock_state(index)
                .map(|(s, c)| clock_dict(py, &s, Some(c)))
                .transpose()?,
        )?;
        Ok(d)
    }

    /// Samples of one wheel so far (cheap; the daemon checks it to clear its stale flag).
    fn samples(&self, index: usize) -> PyResult<u64> {
        Ok(self.inner.wheels()[self.wheel_checked(index)?].samples)
    }

    /// A wheel's clock line (offset_s, drift, t_ref_s) or None before its first sample.
    fn clock_fit(&self, index: usize) -> PyResult<Option<(f64, f64, f64)>> {
        let w = self.wheel_checked(index)?;
        Ok(self
            .inner
            .clock(w)
            .and_then(|c| c.sync.fit())
            .map(|f| (f.offset_s, f.drift, f.t_ref_s)))
    }

    /// The decoder's counters (as FrameDecoder.stats).
    #[getter]
    fn decoder_stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        crate::wire::stats_dict(py, self.inner.decoder_stats())
    }

    /// The receiver's last RECEIVER_STATUS (uptime_ms, packets_rx, rx_overflows, serial_drops, bad_packets,
    /// fw_version, channel) or None.
    #[getter]
    fn receiver_status<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(s) = self.inner.receiver_status() else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        crate::wire::set_receiver_status(&d, s)?;
        Ok(Some(d))
    }

    #[getter]
    fn unknown_node_samples(&self) -> u64 {
        self.inner.unknown_node_samples()
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyClockSync>()?;
    m.add_class::<PyMonotonicMapper>()?;
    m.add_class::<PyWheelStream>()?;
    let c = PyDict::new(m.py());
    c.set_item("MAX_GAPS_REPORTED", stream::MAX_GAPS_REPORTED)?;
    c.set_item("MAX_HELD_SAMPLES", stream::MAX_HELD_SAMPLES)?;
    c.set_item("WAKE_MARGIN_S", stream::WAKE_MARGIN_S)?;
    c.set_item("HOLD_LAG_S", stream::HOLD_LAG_S)?;
    m.add("STREAM_CONSTANTS", c)?;
    Ok(())
}
