//! Python binding of speedcore::inplane (per-wheel yaw rate from the in-plane gyro axes): type and error
//! conversion only. Contract: python/inertial_gateway/speedcore.pyi. Batch calls take array-likes (float64
//! arrays without a copy), run the loop with the GIL released when the batch is long, and return new float64
//! arrays.

use numpy::{AllowTypeChange, PyArray1, PyArrayLike1, PyArrayLike2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use speedcore::inplane::{self, InPlaneSettings, InPlaneYaw};
use speedcore::odometry::AxleAxis;

use crate::arrays::{maybe_detach, rows3, slice1};
use crate::errors::{to_py, ParameterError};

// The text signatures write the default full scale (2000 dps) out.
const _: () = assert!(inplane::DEFAULT_GYRO_FULL_SCALE_RAD_S == 34.906585039886586);

type Arr1<'py> = PyArrayLike1<'py, f64, AllowTypeChange>;
type Arr2<'py> = PyArrayLike2<'py, f64, AllowTypeChange>;
type Col<'py> = Bound<'py, PyArray1<f64>>;

/// The checked inputs of a batch call: times, row-major gyro and accel, optional standstill flags.
struct Batch<'a> {
    t: std::borrow::Cow<'a, [f64]>,
    g: std::borrow::Cow<'a, [f64]>,
    a: std::borrow::Cow<'a, [f64]>,
    still: Option<Vec<bool>>,
}

fn batch<'a>(
    t_s: &'a Arr1<'_>,
    gyro_rad_s: &'a Arr2<'_>,
    accel_m_s2: &'a Arr2<'_>,
    standstill: Option<&PyArrayLike1<'_, bool, AllowTypeChange>>,
) -> PyResult<Batch<'a>> {
    let t = slice1(t_s);
    let g = rows3("gyro_rad_s", gyro_rad_s)?;
    let a = rows3("accel_m_s2", accel_m_s2)?;
    for (name, len) in [("gyro_rad_s", g.len() / 3), ("accel_m_s2", a.len() / 3)] {
        if len != t.len() {
            return Err(ParameterError::new_err(format!(
                "{name}: {len} rows for {} times",
                t.len()
            )));
        }
    }
    let still = match standstill {
        None => None,
        Some(s) => {
            if s.len() != t.len() {
                return Err(ParameterError::new_err(format!(
                    "standstill: {} flags for {} times",
                    s.len(),
                    t.len()
                )));
            }
            Some(s.as_array().iter().copied().collect())
        }
    };
    Ok(Batch { t, g, a, still })
}

#[allow(clippy::too_many_arguments)]
fn settings(
    axle_axis: &str,
    rolling_radius_m: f64,
    gyro_full_scale_rad_s: f64,
    gyro_noise_rad_s: f64,
    accel_noise_m_s2: f64,
    calibration_time_s: f64,
    standstill_window_s: f64,
    standstill_threshold_rad_s: f64,
    min_rolling_rate_rad_s: f64,
    max_gap_s: f64,
) -> PyResult<InPlaneSettings> {
    let axis: AxleAxis = axle_axis.parse().map_err(to_py)?;
    let mut s = InPlaneSettings::new(axis);
    s.rolling_radius_m = rolling_radius_m;
    s.gyro_full_scale_rad_s = gyro_full_scale_rad_s;
    s.gyro_noise_rad_s = gyro_noise_rad_s;
    s.accel_noise_m_s2 = accel_noise_m_s2;
    s.calibration_time_s = calibration_time_s;
    s.standstill_window_s = standstill_window_s;
    s.standstill_threshold_rad_s = standstill_threshold_rad_s;
    s.min_rolling_rate_rad_s = min_rolling_rate_rad_s;
    s.max_gap_s = max_gap_s;
    Ok(s)
}

/// speedcore::inplane::InPlaneYaw: per-wheel vehicle yaw rate from the in-plane gyro axes.
#[pyclass(name = "InPlaneYaw", module = "inertial_gateway.speedcore")]
pub struct PyInPlaneYaw {
    inner: InPlaneYaw,
}

#[pymethods]
impl PyInPlaneYaw {
    #[new]
    #[pyo3(signature = (
        axle_axis,
        rolling_radius_m = 0.30,
        gyro_full_scale_rad_s = 34.906585039886586,
        gyro_noise_rad_s = 0.01,
        accel_noise_m_s2 = 0.5,
        calibration_time_s = 60.0,
        standstill_window_s = 0.5,
        standstill_threshold_rad_s = 0.04,
        min_rolling_rate_rad_s = 0.5,
        max_gap_s = 0.5,
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        axle_axis: &str,
        rolling_radius_m: f64,
        gyro_full_scale_rad_s: f64,
        gyro_noise_rad_s: f64,
        accel_noise_m_s2: f64,
        calibration_time_s: f64,
        standstill_window_s: f64,
        standstill_threshold_rad_s: f64,
        min_rolling_rate_rad_s: f64,
        max_gap_s: f64,
    ) -> PyResult<Self> {
        let s = settings(
            axle_axis,
            rolling_radius_m,
            gyro_full_scale_rad_s,
            gyro_noise_rad_s,
            accel_noise_m_s2,
            calibration_time_s,
            standstill_window_s,
            standstill_threshold_rad_s,
            min_rolling_rate_rad_s,
            max_gap_s,
        )?;
        Ok(Self {
            inner: InPlaneYaw::new(s).map_err(to_py)?,
        })
    }

    /// A chunk: returns (yaw_rate_rad_s, variance_rad2_s2), (N,) each.
    #[pyo3(signature = (t_s, gyro_rad_s, accel_m_s2, standstill = None))]
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        t_s: Arr1<'py>,
        gyro_rad_s: Arr2<'py>,
        accel_m_s2: Arr2<'py>,
        standstill: Option<PyArrayLike1<'py, bool, AllowTypeChange>>,
    ) -> PyResult<(Col<'py>, Col<'py>)> {
        let (y, v, _) = self.run(
            py,
            &t_s,
            &gyro_rad_s,
            &accel_m_s2,
            standstill.as_ref(),
            false,
        )?;
        Ok((PyArray1::from_vec(py, y), PyArray1::from_vec(py, v)))
    }

    /// A chunk: returns (yaw_rate_rad_s, variance_rad2_s2, axle_rate_rad_s), (N,) each.
    #[pyo3(signature = (t_s, gyro_rad_s, accel_m_s2, standstill = None))]
    fn process_full<'py>(
        &mut self,
        py: Python<'py>,
        t_s: Arr1<'py>,
        gyro_rad_s: Arr2<'py>,
        accel_m_s2: Arr2<'py>,
        standstill: Option<PyArrayLike1<'py, bool, AllowTypeChange>>,
    ) -> PyResult<(Col<'py>, Col<'py>, Col<'py>)> {
        let (y, v, w) = self.run(
            py,
            &t_s,
            &gyro_rad_s,
            &accel_m_s2,
            standstill.as_ref(),
            true,
        )?;
        Ok((
            PyArray1::from_vec(py, y),
            PyArray1::from_vec(py, v),
            PyArray1::from_vec(py, w),
        ))
    }

    /// Copies the calibration another estimator has learnt (bias, leak, mount, axle bias, rate scale, noise).
    fn seed_from(&mut self, other: PyRef<'_, PyInPlaneYaw>) {
        self.inner.set_calibration(&other.inner.calibration());
    }

    /// Forgets everything (as new).
    fn reset(&mut self) {
        self.inner.reset();
    }

    #[getter]
    fn axle_axis(&self) -> String {
        self.inner.settings().axle_axis.to_string()
    }

    #[getter]
    fn gyro_bias_rad_s<'py>(&self, py: Python<'py>) -> Col<'py> {
        PyArray1::from_slice(py, &self.inner.gyro_bias_rad_s())
    }

    #[getter]
    fn leak<'py>(&self, py: Python<'py>) -> Col<'py> {
        PyArray1::from_slice(py, &self.inner.leak())
    }

    #[getter]
    fn tilt_rad(&self) -> f64 {
        self.inner.tilt_rad()
    }

    #[getter]
    fn axle_scale(&self) -> f64 {
        self.inner.axle_scale()
    }

    #[getter]
    fn axle_bias_rad_s(&self) -> f64 {
        self.inner.axle_bias_rad_s()
    }

    #[getter]
    fn mount_offset_m<'py>(&self, py: Python<'py>) -> Col<'py> {
        PyArray1::from_slice(py, &self.inner.mount_offset_m())
    }

    #[getter]
    fn mount_radius_m(&self) -> f64 {
        self.inner.mount_radius_m()
    }

    #[getter]
    fn accel_bias_m_s2<'py>(&self, py: Python<'py>) -> Col<'py> {
        PyArray1::from_slice(py, &self.inner.accel_bias_m_s2())
    }

    #[getter]
    fn phase_rad(&self) -> f64 {
        self.inner.phase_rad()
    }

    #[getter]
    fn phase_variance_rad2(&self) -> f64 {
        self.inner.phase_variance_rad2()
    }

    #[getter]
    fn rate_scale_error(&self) -> f64 {
        self.inner.rate_scale_error()
    }

    #[getter]
    fn noise_rad_s(&self) -> f64 {
        self.inner.noise_rad_s()
    }

    #[getter]
    fn accel_noise_m_s2(&self) -> f64 {
        self.inner.accel_noise_m_s2()
    }

    #[getter]
    fn locked(&self) -> bool {
        self.inner.locked()
    }

    #[getter]
    fn samples(&self) -> u64 {
        self.inner.samples()
    }

    #[getter]
    fn saturated_count(&self) -> u64 {
        self.inner.saturated_count()
    }

    #[getter]
    fn invalid_count(&self) -> u64 {
        self.inner.invalid_count()
    }

    #[getter]
    fn standstill_samples(&self) -> u64 {
        self.inner.standstill_samples()
    }

    #[getter]
    fn relocks(&self) -> u64 {
        self.inner.relocks()
    }

    fn __repr__(&self) -> String {
        format!(
            "InPlaneYaw(axle_axis={:?}, samples={}, tilt_deg={:.2}, mount_radius_m={:.4}, saturated={})",
            self.inner.settings().axle_axis.to_string(),
            self.inner.samples(),
            self.inner.tilt_rad().to_degrees(),
            self.inner.mount_radius_m(),
            self.inner.saturated_count()
        )
    }
}

impl PyInPlaneYaw {
    #[allow(clippy::type_complexity)]
    fn run(
        &mut self,
        py: Python<'_>,
        t_s: &Arr1<'_>,
        gyro_rad_s: &Arr2<'_>,
        accel_m_s2: &Arr2<'_>,
        standstill: Option<&PyArrayLike1<'_, bool, AllowTypeChange>>,
        with_axle: bool,
    ) -> PyResult<(Vec<f64>, Vec<f64>, Vec<f64>)> {
        let b = batch(t_s, gyro_rad_s, accel_m_s2, standstill)?;
        let (t, g, a): (&[f64], &[f64], &[f64]) = (&b.t, &b.g, &b.a);
        let still = b.still.as_deref();
        let n = t.len();
        let inner = &mut self.inner;
        maybe_detach(py, n, move || {
            let (mut y, mut v) = (vec![0.0; n], vec![0.0; n]);
            let mut w = if with_axle { vec![0.0; n] } else { Vec::new() };
            let axle = if with_axle { Some(&mut w[..]) } else { None };
            inner
                .process_full(t, g, a, still, &mut y, &mut v, axle)
                .map(|_| (y, v, w))
        })
        .map_err(to_py)
    }
}

/// speedcore::inplane::process_offline: two passes (the second seeded with the first's calibration); returns
/// (yaw_rate_rad_s, variance_rad2_s2, the second pass' estimator).
#[pyfunction]
#[pyo3(signature = (
    t_s,
    gyro_rad_s,
    accel_m_s2,
    axle_axis,
    rolling_radius_m = 0.30,
    gyro_full_scale_rad_s = 34.906585039886586,
    gyro_noise_rad_s = 0.01,
    accel_noise_m_s2 = 0.5,
    calibration_time_s = 60.0,
    standstill_window_s = 0.5,
    standstill_threshold_rad_s = 0.04,
    min_rolling_rate_rad_s = 0.5,
    max_gap_s = 0.5,
))]
#[allow(clippy::too_many_arguments)]
fn inplane_yaw_offline<'py>(
    py: Python<'py>,
    t_s: Arr1<'py>,
    gyro_rad_s: Arr2<'py>,
    accel_m_s2: Arr2<'py>,
    axle_axis: &str,
    rolling_radius_m: f64,
    gyro_full_scale_rad_s: f64,
    gyro_noise_rad_s: f64,
    accel_noise_m_s2: f64,
    calibration_time_s: f64,
    standstill_window_s: f64,
    standstill_threshold_rad_s: f64,
    min_rolling_rate_rad_s: f64,
    max_gap_s: f64,
) -> PyResult<(Col<'py>, Col<'py>, PyInPlaneYaw)> {
    let s = settings(
        axle_axis,
        rolling_radius_m,
        gyro_full_scale_rad_s,
        gyro_noise_rad_s,
        accel_noise_m_s2,
        calibration_time_s,
        standstill_window_s,
        standstill_threshold_rad_s,
        min_rolling_rate_rad_s,
        max_gap_s,
    )?;
    let b = batch(&t_s, &gyro_rad_s, &accel_m_s2, None)?;
    let (t, g, a): (&[f64], &[f64], &[f64]) = (&b.t, &b.g, &b.a);
    let n = t.len();
    let (y, v, est) = maybe_detach(py, n, move || {
        let (mut y, mut v) = (vec![0.0; n], vec![0.0; n]);
        inplane::process_offline(&s, t, g, a, &mut y, &mut v).map(|e| (y, v, e))
    })
    .map_err(to_py)?;
    Ok((
        PyArray1::from_vec(py, y),
        PyArray1::from_vec(py, v),
        PyInPlaneYaw { inner: est },
    ))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyInPlaneYaw>()?;
    m.add_function(wrap_pyfunction!(inplane_yaw_offline, m)?)?;
    Ok(())
}
