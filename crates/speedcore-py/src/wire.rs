//! Python binding of the wire protocol (speedcore::{decoder, encoder, protocol, crc}): type and error conversion
//! only. Contract: python/inertial_gateway/speedcore.pyi.
use numpy::ndarray::ArrayView2;
use numpy::{AllowTypeChange, PyArray1, PyArray2, PyArrayLikeDyn, PyUntypedArrayMethods};
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

use speedcore::decoder::{Event, FrameDecoder as Decoder, Samples, Stats};
use speedcore::encoder::{self, FrameEncoder as Encoder};
use speedcore::protocol::{
    NodeStatus, ReceiverStatus, ACCEL_FULL_SCALES, GYRO_FULL_SCALES, MAX_GYRO_ACCEL_SAMPLES,
    MAX_GYRO_SAMPLES, OUTPUT_DATA_RATES, PROTOCOL_VERSION,
};

use crate::arrays::DETACH_MIN_BYTES;
use crate::errors::{to_py, FrameError};

/// An integer argument that must fit the wire field `T`; FrameError otherwise.
fn field<T: TryFrom<i64>>(name: &str, value: i64) -> PyResult<T> {
    T::try_from(value).map_err(|_| {
        FrameError::new_err(format!(
            "{name} = {value} does not fit its {}-bit field",
            8 * std::mem::size_of::<T>()
        ))
    })
}

/// A time in microseconds as the 32-bit `micros()` the firmware sends: taken modulo 2^32.
fn micros_u32(t_us: i64) -> u32 {
    t_us.rem_euclid(1 << 32) as u32
}

/// Calls `f` on the bytes of `data` (bytes: borrowed; bytearray, memoryview or other buffers: copied into
/// `scratch` while holding the GIL, since they are mutable).
fn with_bytes<R>(
    data: &Bound<'_, PyAny>,
    scratch: &mut Vec<u8>,
    f: impl FnOnce(&[u8]) -> R,
) -> PyResult<R> {
    if let Ok(b) = data.cast::<PyBytes>() {
        return Ok(f(b.as_bytes()));
    }
    let buf = PyBuffer::<u8>::get(data).map_err(|_| {
        PyTypeError::new_err("expected bytes, bytearray or a buffer of unsigned bytes")
    })?;
    scratch.clear();
    scratch.resize(buf.item_count(), 0);
    buf.copy_to_slice(data.py(), scratch)?;
    Ok(f(scratch))
}

/// (N, 3) rows of an array-like of shape (N, 3) or (3,).
fn rows3(name: &str, a: &PyArrayLikeDyn<'_, f64, AllowTypeChange>) -> PyResult<Vec<[f64; 3]>> {
    let view = a.as_array();
    let rows = match *view.shape() {
        [3] => vec![[view[[0]], view[[1]], view[[2]]]],
        [_, 3] => view.outer_iter().map(|r| [r[0], r[1], r[2]]).collect(),
        _ => {
            return Err(FrameError::new_err(format!(
                "{name} must have shape (N, 3) or (3,), got {:?}",
                a.shape()
            )))
        }
    };
    Ok(rows)
}

/// Streaming decoder of the receiver's serial stream (docs/protocol.md).
///
/// Feed it arbitrary chunks; it never raises on input bytes, resynchronises at the next frame delimiter after
/// garbage, and counts everything it rejects.
#[pyclass(name = "FrameDecoder", module = "inertial_gateway.speedcore")]
pub struct PyFrameDecoder {
    inner: Decoder,
    samples: Samples,
    scratch: Vec<u8>,
    max_samples_per_feed: usize,
}

#[pymethods]
impl PyFrameDecoder {
    #[new]
    #[pyo3(signature = (max_samples_per_feed = 1 << 20))]
    fn new(max_samples_per_feed: usize) -> Self {
        PyFrameDecoder {
            inner: Decoder::new(),
            samples: Samples::with_capacity(max_samples_per_feed.min(4096)),
            scratch: Vec::new(),
            max_samples_per_feed,
        }
    }

    /// Decode a chunk; returns numpy columns of the samples completed by it: node (uint8), t_node_s,
    /// t_rx_s (float64), seq (uint16), gyro_rad_s and accel_m_s2 (float64, shape (N, 3); accel NaN where the
    /// packet carried none). Releases the GIL for large chunks.
    fn feed<'py>(
        &mut self,
        py: Python<'py>,
        data: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (inner, samples) = (&mut self.inner, &mut self.samples);
        samples.clear();
        with_bytes(data, &mut self.scratch, |bytes| {
            // At most 4 samples per frame of 28..41 bytes: reserving len / 10 means no reallocation while decoding.
            samples.reserve(bytes.len() / 10 + 1);
            if bytes.len() >= DETACH_MIN_BYTES {
                py.detach(|| inner.feed(bytes, samples));
            } else {
                inner.feed(bytes, samples);
            }
        })?;
        let n = samples.len();
        let out = PyDict::new(py);
        out.set_item("node", PyArray1::from_slice(py, &samples.node))?;
        out.set_item("t_node_s", PyArray1::from_slice(py, &samples.t_node_s))?;
        out.set_item("t_rx_s", PyArray1::from_slice(py, &samples.t_rx_s))?;
        out.set_item("seq", PyArray1::from_slice(py, &samples.seq))?;
        for (key, col) in [
            ("gyro_rad_s", &samples.gyro_rad_s),
            ("accel_m_s2", &samples.accel_m_s2),
        ] {
            let view = ArrayView2::from_shape((n, 3), col.as_flattened())
                .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
            out.set_item(key, PyArray2::from_array(py, &view))?;
        }
        samples.clear();
        if samples.capacity() > self.max_samples_per_feed {
            samples.shrink_to(self.max_samples_per_feed);
        }
        Ok(out)
    }

    /// Drain the events seen since the last call, in stream order (node_status, receiver_status, gap, reset).
    fn events<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for ev in self.inner.drain_events() {
            let d = PyDict::new(py);
            match ev {
                Event::NodeStatus {
                    node,
                    seq,
                    t_node_s,
                    t_rx_s,
                    status: s,
                } => {
                    d.set_item("kind", "node_status")?;
                    d.set_item("node", node)?;
                    d.set_item("seq", seq)?;
                    d.set_item("t_node_s", t_node_s)?;
                    d.set_item("t_rx_s", t_rx_s)?;
                    set_node_status(&d, &s)?;
                }
                Event::ReceiverStatus(s) => {
                    d.set_item("kind", "receiver_status")?;
                    set_receiver_status(&d, &s)?;
                }
                Event::Gap {
                    node,
                    lost,
                    t_node_s,
                } => {
                    d.set_item("kind", "gap")?;
                    d.set_item("node", node)?;
                    d.set_item("lost", lost)?;
                    d.set_item("t_node_s", t_node_s)?;
                }
                Event::Reset { node, t_node_s } => {
                    d.set_item("kind", "reset")?;
                    d.set_item("node", node)?;
                    d.set_item("t_node_s", t_node_s)?;
                }
            }
            list.append(d)?;
        }
        Ok(list)
    }

    /// Counters of docs/protocol.md section 3 (frames_ok, crc_errors, cobs_errors, bytes_skipped, ...), plus
    /// bytes_in, bytes_ok and events_dropped.
    #[getter]
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        stats_dict(py, self.inner.stats())
    }

    /// Forget partial frames and per-node state (counters are kept).
    fn reset(&mut self) {
        self.inner.reset();
    }

    fn __repr__(&self) -> String {
        let s = self.inner.stats();
        format!(
            "FrameDecoder(frames_ok={}, samples={}, bytes_skipped={})",
            s.frames_ok, s.samples, s.bytes_skipped
        )
    }
}

/// Encodes one wheel node's packets into receiver serial frames (for the simulator and tests).
#[pyclass(name = "FrameEncoder", module = "inertial_gateway.speedcore")]
pub struct PyFrameEncoder {
    inner: Encoder,
}

#[pymethods]
impl PyFrameEncoder {
    #[new]
    #[pyo3(signature = (node, gyro_fs_dps = 2000, accel_fs_g = 16, odr_hz = 1660))]
    fn new(node: i64, gyro_fs_dps: i64, accel_fs_g: i64, odr_hz: i64) -> PyResult<Self> {
        let node: u8 = field("node", node)?;
        let inner = Encoder::new(
            node,
            field("gyro_fs_dps", gyro_fs_dps)?,
            field("accel_fs_g", accel_fs_g)?,
            field("odr_hz", odr_hz)?,
        )
        .map_err(to_py)?;
        Ok(PyFrameEncoder { inner })
    }

    /// The sequence number the next packet will carry (settable, to simulate resets or the 16-bit wrap).
    #[getter]
    fn seq(&self) -> u16 {
        self.inner.seq()
    }

    #[setter]
    fn set_seq(&mut self, seq: i64) -> PyResult<()> {
        self.inner.set_seq(field("seq", seq)?);
        Ok(())
    }

    /// One packet (GYRO with 1..4 samples, or IMU with 1..2 when accel given), framed. Values are quantised
    /// to the full scale (saturating). Times are taken modulo 2^32 like micros(). Advances seq.
    #[pyo3(signature = (t_node_us, rx_t_us, gyro_rad_s, accel_m_s2 = None))]
    fn encode<'py>(
        &mut self,
        py: Python<'py>,
        t_node_us: i64,
        rx_t_us: i64,
        gyro_rad_s: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        accel_m_s2: Option<PyArrayLikeDyn<'py, f64, AllowTypeChange>>,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let gyro = rows3("gyro_rad_s", &gyro_rad_s)?;
        let accel = accel_m_s2
            .as_ref()
            .map(|a| rows3("accel_m_s2", a))
            .transpose()?;
        let frame = self
            .inner
            .encode(
                micros_u32(t_node_us),
                micros_u32(rx_t_us),
                &gyro,
                accel.as_deref(),
            )
            .map_err(to_py)?;
        Ok(PyBytes::new(py, frame.as_bytes()))
    }

    /// One GYRO_ACCEL packet: 1..3 gyro samples and the accelerometer sample taken with the first (shape (3,)
    /// or (1, 3)), framed. Quantised and saturated like `encode`. Advances seq.
    fn encode_gyro_accel<'py>(
        &mut self,
        py: Python<'py>,
        t_node_us: i64,
        rx_t_us: i64,
        gyro_rad_s: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        accel_m_s2: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let gyro = rows3("gyro_rad_s", &gyro_rad_s)?;
        let accel = rows3("accel_m_s2", &accel_m_s2)?;
        let [accel] = accel[..] else {
            return Err(FrameError::new_err(format!(
                "accel_m_s2 must be one sample, shape (3,) or (1, 3), got {} rows",
                accel.len()
            )));
        };
        let frame = self
            .inner
            .encode_gyro_accel(micros_u32(t_node_us), micros_u32(rx_t_us), &gyro, &accel)
            .map_err(to_py)?;
        Ok(PyBytes::new(py, frame.as_bytes()))
    }

    /// A STATUS packet, framed. Advances seq.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (t_node_us, rx_t_us, battery_mv, reset_count = 0, reset_cause = 0, sensor_id = 0x69,
                        tx_failures = 0, fifo_overflows = 0, fw_version = 1))]
    fn encode_status<'py>(
        &mut self,
        py: Python<'py>,
        t_node_us: i64,
        rx_t_us: i64,
        battery_mv: i64,
        reset_count: i64,
        reset_cause: i64,
        sensor_id: i64,
        tx_failures: i64,
        fifo_overflows: i64,
        fw_version: i64,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let status = NodeStatus {
            battery_mv: field("battery_mv", battery_mv)?,
            reset_count: field("reset_count", reset_count)?,
            reset_cause: field("reset_cause", reset_cause)?,
            sensor_id: field("sensor_id", sensor_id)?,
            tx_failures: field("tx_failures", tx_failures)?,
            fifo_overflows: field("fifo_overflows", fifo_overflows)?,
            fw_version: field("fw_version", fw_version)?,
        };
        let frame = self
            .inner
            .encode_status(micros_u32(t_node_us), micros_u32(rx_t_us), &status)
            .map_err(to_py)?;
        Ok(PyBytes::new(py, frame.as_bytes()))
    }

    fn __repr__(&self) -> String {
        let c = self.inner.cfg();
        format!(
            "FrameEncoder(node={}, gyro_fs_dps={}, accel_fs_g={}, odr_hz={}, seq={})",
            self.inner.node(),
            c.gyro_range_dps(),
            c.accel_range_g(),
            c.odr_hz(),
            self.inner.seq()
        )
    }
}

/// The receiver's once-a-second RECEIVER_STATUS frame.
#[allow(clippy::too_many_arguments)]
#[pyfunction(name = "encode_receiver_status")]
#[pyo3(signature = (uptime_ms, packets_rx, rx_overflows = 0, serial_drops = 0, bad_packets = 0, fw_version = 1,
                    channel = 76))]
fn encode_receiver_status_py<'py>(
    py: Python<'py>,
    uptime_ms: i64,
    packets_rx: i64,
    rx_overflows: i64,
    serial_drops: i64,
    bad_packets: i64,
    fw_version: i64,
    channel: i64,
) -> PyResult<Bound<'py, PyBytes>> {
    let status = ReceiverStatus {
        uptime_ms: field("uptime_ms", uptime_ms)?,
        packets_rx: field("packets_rx", packets_rx)?,
        rx_overflows: field("rx_overflows", rx_overflows)?,
        serial_drops: field("serial_drops", serial_drops)?,
        bad_packets: field("bad_packets", bad_packets)?,
        fw_version: field("fw_version", fw_version)?,
        channel: field("channel", channel)?,
    };
    let frame = encoder::encode_receiver_status(&status).map_err(to_py)?;
    Ok(PyBytes::new(py, frame.as_bytes()))
}

/// CRC-16/CCITT-FALSE of the bytes (check value of b"123456789" is 0x29B1).
#[pyfunction(name = "crc16_ccitt")]
fn crc16_ccitt_py(data: &Bound<'_, PyAny>) -> PyResult<u16> {
    with_bytes(data, &mut Vec::new(), speedcore::crc::crc16_ccitt)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("PROTOCOL_VERSION", PROTOCOL_VERSION)?;
    // the sensor tables of the `cfg` byte (docs/protocol.md), so that Python (the simulator) never copies them
    let tables = PyDict::new(m.py());
    tables.set_item("GYRO_FULL_SCALES", GYRO_FULL_SCALES.to_vec())?;
    tables.set_item("ACCEL_FULL_SCALES", ACCEL_FULL_SCALES.to_vec())?;
    tables.set_item("OUTPUT_DATA_RATES", OUTPUT_DATA_RATES.to_vec())?;
    tables.set_item("MAX_GYRO_SAMPLES", MAX_GYRO_SAMPLES)?;
    tables.set_item("MAX_GYRO_ACCEL_SAMPLES", MAX_GYRO_ACCEL_SAMPLES)?;
    m.add("PROTOCOL_TABLES", tables)?;
    m.add_class::<PyFrameDecoder>()?;
    m.add_class::<PyFrameEncoder>()?;
    m.add_function(wrap_pyfunction!(encode_receiver_status_py, m)?)?;
    m.add_function(wrap_pyfunction!(crc16_ccitt_py, m)?)?;
    Ok(())
}

/// The fields of a node STATUS packet (docs/protocol.md) into an event dict.
pub(crate) fn set_node_status(d: &Bound<'_, PyDict>, s: &NodeStatus) -> PyResult<()> {
    d.set_item("battery_mv", s.battery_mv)?;
    d.set_item("reset_count", s.reset_count)?;
    d.set_item("reset_cause", s.reset_cause)?;
    d.set_item("sensor_id", s.sensor_id)?;
    d.set_item("tx_failures", s.tx_failures)?;
    d.set_item("fifo_overflows", s.fifo_overflows)?;
    d.set_item("fw_version", s.fw_version)
}

/// The fields of a RECEIVER_STATUS frame (docs/protocol.md) into a dict.
pub(crate) fn set_receiver_status(d: &Bound<'_, PyDict>, s: &ReceiverStatus) -> PyResult<()> {
    d.set_item("uptime_ms", s.uptime_ms)?;
    d.set_item("packets_rx", s.packets_rx)?;
    d.set_item("rx_overflows", s.rx_overflows)?;
    d.set_item("serial_drops", s.serial_drops)?;
    d.set_item("bad_packets", s.bad_packets)?;
    d.set_item("fw_version", s.fw_version)?;
    d.set_item("channel", s.channel)
}

/// The decoder's counters (docs/protocol.md section 3) as a dict.
pub(crate) fn stats_dict<'py>(py: Python<'py>, stats: &Stats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, v) in stats.fields() {
        d.set_item(k, v)?;
    }
    Ok(d)
}
