//! Python binding of speedcore::pipeline (the streaming per-wheel estimation and dead reckoning): type and error
//! conversion only. Contract: python/inertial_gateway/speedcore.pyi; the Python API with dataclasses is
//! python/inertial_gateway/pipeline.py. Inputs are array-likes (float64 / uint8 arrays without a copy), long
//! batches run with the GIL released, outputs are new numpy arrays.

use numpy::{AllowTypeChange, PyArray1, PyArrayLike1, PyArrayLike2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use speedcore::heading::{HeadingSettings, YawSource};
use speedcore::inplane::{InPlaneSettings, InPlaneYaw};
use speedcore::noise::GyroNoise;
use speedcore::odometry::AxleAxis;
use speedcore::pipeline::{
    self, OdometryPipeline, PipelineOutputs, RateFilterKind, SpeedOutputs, WheelDiagnostics,
    WheelPipeline, WheelSettings,
};

use crate::arrays::{maybe_detach, rows3, slice1};
use crate::errors::{to_py, ParameterError};

type Col<'py> = Bound<'py, PyArray1<f64>>;
type Speeds<'py> = (Col<'py>, Col<'py>, Col<'py>, Col<'py>);
type Odom<'py> = (
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
    Col<'py>,
);
type Accel<'py> = Option<PyArrayLike2<'py, f64, AllowTypeChange>>;

fn col<'py>(py: Python<'py>, v: &[f64]) -> Col<'py> {
    PyArray1::from_slice(py, v)
}

/// The speed columns (t, omega_rad_s, bias_rad_s, speed_m_s) as new arrays; the buffers are cleared.
fn speed_cols<'py>(py: Python<'py>, s: &mut SpeedOutputs) -> Speeds<'py> {
    let cols = (
        col(py, &s.t_s),
        col(py, &s.omega_rad_s),
        col(py, &s.bias_rad_s),
        col(py, &s.speed_m_s),
    );
    s.clear();
    cols
}

fn wheel_dict<'py>(
    py: Python<'py>,
    p: &WheelPipeline,
    d: &WheelDiagnostics,
) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("samples", d.samples)?;
    out.set_item("dropped", d.dropped)?;
    out.set_item("t_first_s", d.t_first_s)?;
    out.set_item("t_last_s", d.t_last_s)?;
    out.set_item("gaps", d.gaps)?;
    out.set_item("gap_lost_s", d.gap_lost_s)?;
    out.set_item("long_gaps", d.long_gaps)?;
    out.set_item("long_gaps_held_s", d.long_gaps_held_s)?;
    out.set_item("long_gap_list", d.long_gap_list.clone())?;
    out.set_item("standstill_samples", d.standstill_samples)?;
    out.set_item("standstill_runs", d.standstill_runs)?;
    out.set_item("standstill_run_list", d.standstill_run_list.clone())?;
    out.set_item("bias_rad_s", d.bias_rad_s)?;
    out.set_item("bias_reseeds", d.bias_reseeds)?;
    out.set_item("bias_reseed_list", d.bias_reseed_list.clone())?;
    out.set_item("outputs", d.outputs)?;
    out.set_item("outputs_skipped_gap", d.outputs_skipped_gap)?;
    out.set_item("accel_samples", d.accel_samples)?;
    out.set_item(
        "inplane",
        p.inplane().map(|e| inplane_dict(py, e)).transpose()?,
    )?;
    out.set_item("sample_rate_hz", p.settings().sample_rate_hz)?;
    out.set_item("rls_forgetting_per_sample", p.rls_forgetting_per_sample())?;
    out.set_item("window_n", p.window_n())?;
    Ok(out)
}

/// The in-plane estimator's state (docs/inplane.md).
fn inplane_dict<'py>(py: Python<'py>, e: &InPlaneYaw) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("locked", e.locked())?;
    out.set_item("tilt_rad", e.tilt_rad())?;
    out.set_item("axle_scale", e.axle_scale())?;
    out.set_item("mount_radius_m", e.mount_radius_m())?;
    out.set_item("mount_offset_m", e.mount_offset_m())?;
    out.set_item("gyro_bias_rad_s", e.gyro_bias_rad_s())?;
    out.set_item("accel_bias_m_s2", e.accel_bias_m_s2())?;
    out.set_item("axle_bias_rad_s", e.axle_bias_rad_s())?;
    out.set_item("rate_scale_error", e.rate_scale_error())?;
    out.set_item("noise_rad_s", e.noise_rad_s())?;
    out.set_item("accel_noise_m_s2", e.accel_noise_m_s2())?;
    out.set_item("samples", e.samples())?;
    out.set_item("saturated", e.saturated_count())?;
    out.set_item("standstill_samples", e.standstill_samples())?;
    out.set_item("relocks", e.relocks())?;
    Ok(out)
}

/// The optional (N, 3) accelerometer as a row-major slice.
fn accel_rows<'a>(a: &'a Accel<'_>) -> PyResult<Option<std::borrow::Cow<'a, [f64]>>> {
    a.as_ref().map(|a| rows3("accel_m_s2", a)).transpose()
}

// ------------------------------------------------------------------------------------------ WheelPipeline

/// One wheel's streaming estimation: axle rate, standstill detection, BiasInit (eqs. 1-3), KalmanRate
/// (eqs. 4-12) or RlsRate (eqs. 13-14), averages on the output grid.
#[pyclass(name = "WheelPipeline", module = "inertial_gateway.speedcore")]
pub struct PyWheelPipeline {
    inner: WheelPipeline,
    out: SpeedOutputs,
}

#[pymethods]
impl PyWheelPipeline {
    #[new]
    #[pyo3(signature = (
        axle_axis, radius_m, sample_rate_hz, noise, kind = "kf", q_omega = None, rls_forgetting = 0.99,
        output_rate_hz = 100.0, standstill_window_s = 1.0, standstill_threshold_rad_s = 0.05,
        bias_init_min_s = 2.0, inplane = false
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        axle_axis: &str,
        radius_m: f64,
        sample_rate_hz: f64,
        noise: &Bound<'_, PyAny>,
        kind: &str,
        q_omega: Option<f64>,
        rls_forgetting: f64,
        output_rate_hz: f64,
        standstill_window_s: f64,
        standstill_threshold_rad_s: f64,
        bias_init_min_s: f64,
        inplane: bool,
    ) -> PyResult<Self> {
        let axle_axis: AxleAxis = axle_axis.parse().map_err(to_py)?;
        let noise = GyroNoise::new(
            noise.getattr("noise_density_dps_rthz")?.extract()?,
            noise.getattr("bias_instability_dps")?.extract()?,
            noise
                .getattr("rate_random_walk_dps_per_s_rthz")?
                .extract()?,
        )
        .map_err(to_py)?;
        let filter = match kind {
            "kf" => RateFilterKind::Kalman { q_omega },
            "rls" => RateFilterKind::Rls {
                forgetting_at_reference: rls_forgetting,
            },
            _ => {
                return Err(ParameterError::new_err(format!(
                    "kind: must be 'kf' or 'rls', got {kind:?}"
                )))
            }
        };
        let inner = WheelPipeline::new(WheelSettings {
            axle_axis,
            radius_m,
            sample_rate_hz,
            output_rate_hz,
            noise,
            filter,
            standstill_window_s,
            standstill_threshold_rad_s,
            bias_init_min_s,
            inplane: inplane.then(|| {
                let mut s = InPlaneSettings::new(axle_axis);
                s.rolling_radius_m = radius_m;
                s
            }),
        })
        .map_err(to_py)?;
        Ok(Self {
            inner,
            out: SpeedOutputs::default(),
        })
    }

    /// Samples (t (N,) s, gyro (N, 3) rad/s, accelerometer (N, 3) m/s^2 or None); returns the completed outputs
    /// (t, omega_rad_s, bias_rad_s, speed_m_s).
    #[pyo3(signature = (t_s, gyro_rad_s, accel_m_s2 = None))]
    fn feed<'py>(
        &mut self,
        py: Python<'py>,
        t_s: PyArrayLike1<'py, f64, AllowTypeChange>,
        gyro_rad_s: PyArrayLike2<'py, f64, AllowTypeChange>,
        accel_m_s2: Accel<'py>,
    ) -> PyResult<Speeds<'py>> {
        let t = slice1(&t_s);
        let g = rows3("gyro_rad_s", &gyro_rad_s)?;
        let a = accel_rows(&accel_m_s2)?;
        let (t, g): (&[f64], &[f64]) = (&t, &g);
        let a = a.as_deref();
        let (inner, out) = (&mut self.inner, &mut self.out);
        maybe_detach(py, t.len(), move || inner.feed(t, g, a, out)).map_err(to_py)?;
        Ok(speed_cols(py, &mut self.out))
    }

    /// Counters, lists and settings (pipeline.py builds its diagnostics from these).
    fn diagnostics<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        wheel_dict(py, &self.inner, self.inner.diagnostics())
    }

    #[getter]
    fn rls_forgetting_per_sample(&self) -> Option<f64> {
        self.inner.rls_forgetting_per_sample()
    }
}

// ---------------------------------------------------------------------------------------- OdometryPipeline

/// Both wheels (copies of two fresh WheelPipelines) and dead reckoning (eq. 16; heading per yaw_source,
/// docs/inplane.md eqs. I16-I22) on the common output grid.
#[pyclass(name = "OdometryPipeline", module = "inertial_gateway.speedcore")]
pub struct PyOdometryPipeline {
    pub(crate) inner: OdometryPipeline,
    out: PipelineOutputs,
}

#[pymethods]
impl PyOdometryPipeline {
    #[new]
    #[pyo3(signature = (
        left, right, track_width_m, yaw_source = "differential", speed_noise_m_s_rthz = 0.003,
        relative_scale_sigma = 0.01, yaw_gain_sigma = 0.05, scale_time_s = 600.0, error_correlation_s = 1.0,
        min_speed_m_s = 1.0, inplane_offset_rad_s = 0.0
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        left: PyRef<'_, PyWheelPipeline>,
        right: PyRef<'_, PyWheelPipeline>,
        track_width_m: f64,
        yaw_source: &str,
        speed_noise_m_s_rthz: f64,
        relative_scale_sigma: f64,
        yaw_gain_sigma: f64,
        scale_time_s: f64,
        error_correlation_s: f64,
        min_speed_m_s: f64,
        inplane_offset_rad_s: f64,
    ) -> PyResult<Self> {
        let source: YawSource = yaw_source.parse().map_err(to_py)?;
        let heading = HeadingSettings {
            source,
            speed_noise_m_s_rthz,
            relative_scale_sigma,
            yaw_gain_sigma,
            scale_time_s,
            error_correlation_s,
            min_speed_m_s,
            inplane_offset_rad_s,
        };
        let inner = OdometryPipeline::with_heading(
            left.inner.clone(),
            right.inner.clone(),
            track_width_m,
            heading,
        )
        .map_err(to_py)?;
        Ok(Self {
            inner,
            out: PipelineOutputs::default(),
        })
    }

    /// Interleaved samples of both wheels (t (N,) s, wheel_index (N,) 0 left / 1 right, gyro (N, 3) rad/s,
    /// accelerometer (N, 3) m/s^2 with NaN rows, or None); returns (left speeds, right speeds, odometry)
    /// completed: speeds as (t, omega_rad_s, bias_rad_s, speed_m_s), odometry as (t, x_m, y_m, yaw_enu, v_m_s,
    /// yaw_rate_rad_s, s_left_m, s_right_m, yaw_rate_var, yaw_var).
    #[pyo3(signature = (t_s, wheel_index, gyro_rad_s, accel_m_s2 = None))]
    fn feed<'py>(
        &mut self,
        py: Python<'py>,
        t_s: PyArrayLike1<'py, f64, AllowTypeChange>,
        wheel_index: PyArrayLike1<'py, u8, AllowTypeChange>,
        gyro_rad_s: PyArrayLike2<'py, f64, AllowTypeChange>,
        accel_m_s2: Accel<'py>,
    ) -> PyResult<(Speeds<'py>, Speeds<'py>, Odom<'py>)> {
        let t = slice1(&t_s);
        let w = slice1(&wheel_index);
        let g = rows3("gyro_rad_s", &gyro_rad_s)?;
        let a = accel_rows(&accel_m_s2)?;
        let (t, w, g): (&[f64], &[u8], &[f64]) = (&t, &w, &g);
        let a = a.as_deref();
        let (inner, out) = (&mut self.inner, &mut self.out);
        maybe_detach(py, t.len(), move || inner.feed(t, w, g, a, out)).map_err(to_py)?;
        let [left, right] = &mut self.out.speeds;
        let speeds = (speed_cols(py, left), speed_cols(py, right));
        let o = &mut self.out.odom;
        let odom = (
            col(py, &o.t_s),
            col(py, &o.x_m),
            col(py, &o.y_m),
            col(py, &o.yaw_enu_rad),
            col(py, &o.v_m_s),
            col(py, &o.yaw_rate_rad_s),
            col(py, &o.s_left_m),
            col(py, &o.s_right_m),
            col(py, &o.yaw_rate_var_rad2_s2),
            col(py, &o.yaw_var_rad2),
        );
        o.clear();
        Ok((speeds.0, speeds.1, odom))
    }

    /// Anchors dead reckoning at (x_m, y_m, yaw_enu).
    fn set_origin(&mut self, x_m: f64, y_m: f64, yaw_enu: f64) -> PyResult<()> {
        self.inner.set_origin(x_m, y_m, yaw_enu).map_err(to_py)
    }

    /// Changes both wheels' rolling radii (m) from their next samples on: the distance so far is kept (the
    /// self-calibration applied mid-drive).
    fn set_radii(&mut self, left_m: f64, right_m: f64) -> PyResult<()> {
        self.inner.set_radii_m(left_m, right_m).map_err(to_py)
    }

    /// Starts both wheels' in-plane estimators from what ``other``'s have learnt (tilt leak, mount, biases, noise):
    /// the second pass of an offline drive then has them from its first sample.
    fn seed_inplane_from(&mut self, other: PyRef<'_, Self>) {
        self.inner.seed_inplane_from(&other.inner);
    }

    /// One wheel's counters (0 left, 1 right), as WheelPipeline.diagnostics.
    fn wheel_diagnostics<'py>(
        &self,
        py: Python<'py>,
        index: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let p = self.inner.wheels().get(index).ok_or_else(|| {
            ParameterError::new_err(format!("index: must be 0 or 1, got {index}"))
        })?;
        wheel_dict(py, p, p.diagnostics())
    }

    /// Odometry counters: outputs, held_outputs (left, right), frozen_steps, pose, origin, heading.
    fn diagnostics<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = self.inner.diagnostics();
        let out = PyDict::new(py);
        out.set_item("outputs", d.outputs)?;
        out.set_item("held_outputs", d.held_outputs)?;
        out.set_item("frozen_steps", d.frozen_steps)?;
        let h = self.inner.heading();
        let hd = h.diagnostics();
        let heading = PyDict::new(py);
        heading.set_item("yaw_source", h.settings().source.to_string())?;
        heading.set_item("inplane_seen", h.inplane_seen())?;
        heading.set_item("relative_scale", h.relative_scale())?;
        heading.set_item("relative_scale_sigma", h.relative_scale_sigma())?;
        heading.set_item("yaw_gain_error", h.yaw_gain_error())?;
        heading.set_item("inplane_steps", hd.inplane_steps)?;
        heading.set_item(
            "corrected_differential_steps",
            hd.corrected_differential_steps,
        )?;
        heading.set_item("fit_steps", hd.fit_steps)?;
        out.set_item("heading", heading)?;
        let (x, y, yaw) = self.inner.pose();
        out.set_item("pose", [x, y, yaw])?;
        let (x, y, yaw) = self.inner.origin();
        out.set_item("origin", [x, y, yaw])?;
        Ok(out)
    }

    /// Current dead-reckoned pose (x_m, y_m, yaw_enu).
    #[getter]
    fn pose(&self) -> (f64, f64, f64) {
        self.inner.pose()
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyWheelPipeline>()?;
    m.add_class::<PyOdometryPipeline>()?;
    let c = PyDict::new(m.py());
    c.set_item("GAP_BRIDGE_S", pipeline::GAP_BRIDGE_S)?;
    c.set_item("SILENT_WHEEL_S", pipeline::SILENT_WHEEL_S)?;
    c.set_item("STANDSTILL_START_S", pipeline::STANDSTILL_START_S)?;
    c.set_item("STILL_END_GUARD_S", pipeline::STILL_END_GUARD_S)?;
    c.set_item("INITIAL_BIAS_MAX_RAD_S", pipeline::INITIAL_BIAS_MAX_RAD_S)?;
    c.set_item("RLS_REFERENCE_RATE_HZ", pipeline::RLS_REFERENCE_RATE_HZ)?;
    c.set_item("GAP_FACTOR", pipeline::GAP_FACTOR)?;
    c.set_item("WINDOW_SPAN_FACTOR", pipeline::WINDOW_SPAN_FACTOR)?;
    c.set_item("QUANT_RAD_S", pipeline::QUANT_RAD_S)?;
    c.set_item("MAX_LISTED", pipeline::MAX_LISTED)?;
    c.set_item("MAX_HELD_GAP_S", pipeline::MAX_HELD_GAP_S)?;
    c.set_item("MAX_ABS_TIME_S", pipeline::MAX_ABS_TIME_S)?;
    c.set_item("INPLANE_ACCEL_MAX_AGE_S", pipeline::INPLANE_ACCEL_MAX_AGE_S)?;
    m.add("PIPELINE_CONSTANTS", c)?;
    Ok(())
}
