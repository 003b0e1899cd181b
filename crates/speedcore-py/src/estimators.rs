//! Python binding of the estimators (speedcore::{noise, bias_init, kalman_rate, rls_rate, odometry}): type and
//! error conversion only. Contract: python/inertial_gateway/speedcore.pyi. Batch calls take array-likes
//! (float64 arrays without a copy), run the loop with the GIL released when the batch is long, and return new
//! float64 arrays; the rate filters also fill arrays the caller passes (`out=`, numpy's convention).

use numpy::ndarray::Array2;
use numpy::{
    AllowTypeChange, PyArray1, PyArray2, PyArrayLike1, PyArrayLike2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use speedcore::bias_init::BiasInit;
use speedcore::continuity::DrContinuity;
use speedcore::kalman_rate::{self, KalmanRate};
use speedcore::noise::GyroNoise;
use speedcore::odometry::{self, AxleAxis, DeadReckoning};
use speedcore::preintegration::{self, StepNoise};
use speedcore::rls_rate::RlsRate;

use crate::arrays::{maybe_detach, new_cols, out_cols, rows3, slice1, touch_ahead, write_col};
use crate::errors::{to_py, ParameterError};

// The text signature of KalmanRate.steady_state_gain writes this default out.
const _: () = assert!(kalman_rate::DEFAULT_ITERATIONS == 100_000);

type Arr1<'py> = PyArrayLike1<'py, f64, AllowTypeChange>;
type Arr2<'py> = PyArrayLike2<'py, f64, AllowTypeChange>;
type Col<'py> = Bound<'py, PyArray1<f64>>;
type Cols2<'py> = (Col<'py>, Col<'py>);
type Cols3<'py> = (Col<'py>, Col<'py>, Col<'py>);
type Mat<'py> = Bound<'py, PyArray2<f64>>;

/// A 3-vector from an array-like of shape (3,).
fn vec3(name: &str, a: &Arr1<'_>) -> PyResult<[f64; 3]> {
    let v = a.as_array();
    if v.len() != 3 {
        return Err(ParameterError::new_err(format!(
            "{name}: must have shape (3,), got {:?}",
            a.shape()
        )));
    }
    Ok([v[0], v[1], v[2]])
}

/// A rate filter's batch `process` on a numpy column (GIL released for large batches, pages touched ahead on
/// a second thread for very large ones): fills the caller's `out=(omega, bias)` columns, or two new ones
/// sharing one allocation, and returns them.
fn process_rate<'py>(
    py: Python<'py>,
    z_rad_s: &Arr1<'py>,
    out: Option<&Bound<'py, PyAny>>,
    run: impl FnMut(&[f64], &mut [f64], &mut [f64]) -> speedcore::Result<()> + Send,
) -> PyResult<Cols2<'py>> {
    let z = slice1(z_rad_s);
    let z: &[f64] = &z;
    let [w, b] = match out {
        Some(out) => out_cols(out, ["omega_rad_s", "bias_rad_s"], z.len())?,
        None => new_cols(py, z.len())?,
    };
    if z.is_empty() {
        return Ok((w, b)); // nothing to write (and empty views of one buffer would look aliased)
    }
    let (mut w_rw, mut b_rw) = (
        write_col("out[0] (omega_rad_s)", &w)?,
        write_col("out[1] (bias_rad_s)", &b)?,
    );
    let (w_s, b_s) = (w_rw.as_slice_mut()?, b_rw.as_slice_mut()?);
    maybe_detach(py, z.len(), move || touch_ahead(z, w_s, b_s, run)).map_err(to_py)?;
    drop((w_rw, b_rw));
    Ok((w, b))
}

// ------------------------------------------------------------------------------------------------ GyroNoise

/// Physical gyro noise model. Presets from datasheets: ``GyroNoise.lsm6ds33()``, ``GyroNoise.l3gd20h()``.
#[pyclass(name = "GyroNoise", module = "inertial_gateway.speedcore", frozen)]
pub struct PyGyroNoise {
    inner: GyroNoise,
}

#[pymethods]
impl PyGyroNoise {
    #[new]
    fn new(
        noise_density_dps_rthz: f64,
        bias_instability_dps: f64,
        rate_random_walk_dps_per_s_rthz: f64,
    ) -> PyResult<Self> {
        let inner = GyroNoise::new(
            noise_density_dps_rthz,
            bias_instability_dps,
            rate_random_walk_dps_per_s_rthz,
        )
        .map_err(to_py)?;
        Ok(Self { inner })
    }

    /// LSM6DS33 preset (noise density from the datasheet; bias instability and RRW typical, assumed).
    #[staticmethod]
    fn lsm6ds33() -> Self {
        Self {
            inner: GyroNoise::lsm6ds33(),
        }
    }

    /// L3GD20H preset (noise density from the datasheet; bias instability and RRW typical, assumed).
    #[staticmethod]
    fn l3gd20h() -> Self {
        Self {
            inner: GyroNoise::l3gd20h(),
        }
    }

    #[getter]
    fn noise_density_dps_rthz(&self) -> f64 {
        self.inner.noise_density_dps_rthz()
    }

    #[getter]
    fn bias_instability_dps(&self) -> f64 {
        self.inner.bias_instability_dps()
    }

    #[getter]
    fn rate_random_walk_dps_per_s_rthz(&self) -> f64 {
        self.inner.rate_random_walk_dps_per_s_rthz()
    }

    /// Per-sample variance of the white (ARW) noise at this rate, (rad/s)^2.
    fn white_variance_rad2_s2(&self, sample_rate_hz: f64) -> PyResult<f64> {
        self.inner
            .white_variance_rad2_s2(sample_rate_hz)
            .map_err(to_py)
    }

    /// Per-sample variance of the bias increment (RRW plus bias-instability surrogate) at this rate, (rad/s)^2.
    fn bias_walk_variance_rad2_s2(&self, sample_rate_hz: f64) -> PyResult<f64> {
        self.inner
            .bias_walk_variance_rad2_s2(sample_rate_hz)
            .map_err(to_py)
    }

    fn __repr__(&self) -> String {
        format!(
            "GyroNoise(noise_density_dps_rthz={}, bias_instability_dps={}, rate_random_walk_dps_per_s_rthz={})",
            self.inner.noise_density_dps_rthz(),
            self.inner.bias_instability_dps(),
            self.inner.rate_random_walk_dps_per_s_rthz()
        )
    }
}

// ------------------------------------------------------------------------------------------------ BiasInit

/// Static bias initialisation, paper eqs. 1-3 (Lakshminarayan & Rao): run on 3-axis samples while still.
#[pyclass(name = "BiasInit", module = "inertial_gateway.speedcore")]
pub struct PyBiasInit {
    inner: BiasInit,
}

#[pymethods]
impl PyBiasInit {
    #[new]
    #[pyo3(signature = (noise, sample_rate_hz, initial_bias_rad_s = None, pseudo_only = false))]
    fn new(
        noise: PyRef<'_, PyGyroNoise>,
        sample_rate_hz: f64,
        initial_bias_rad_s: Option<Arr1<'_>>,
        pseudo_only: bool,
    ) -> PyResult<Self> {
        let b0 = initial_bias_rad_s
            .as_ref()
            .map(|a| vec3("initial_bias_rad_s", a))
            .transpose()?;
        let inner = BiasInit::new(&noise.inner, sample_rate_hz, b0).map_err(to_py)?;
        Ok(Self {
            inner: if pseudo_only {
                inner.pseudo_only()
            } else {
                inner
            },
        })
    }

    /// One 3-axis sample, rad/s.
    fn update(&mut self, gyro_rad_s: Arr1<'_>) -> PyResult<()> {
        self.inner.update(vec3("gyro_rad_s", &gyro_rad_s)?);
        Ok(())
    }

    /// Batch of (N, 3) samples; returns the bias estimate after each sample, (N, 3).
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        gyro_rad_s: Arr2<'py>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let g = rows3("gyro_rad_s", &gyro_rad_s)?;
        let g: &[f64] = &g;
        let n = g.len() / 3;
        let inner = &mut self.inner;
        let out = maybe_detach(py, n, move || {
            let mut out = vec![0.0; g.len()];
            inner.process(g, &mut out).map(|_| out)
        })
        .map_err(to_py)?;
        let arr = Array2::from_shape_vec((n, 3), out).expect("n * 3 values");
        Ok(PyArray2::from_owned_array(py, arr))
    }

    #[getter]
    fn bias_rad_s<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.bias_rad_s())
    }

    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let c = self.inner.covariance();
        let arr = Array2::from_shape_fn((3, 3), |(i, j)| c[i][j]);
        PyArray2::from_owned_array(py, arr)
    }

    #[getter]
    fn count(&self) -> u64 {
        self.inner.count()
    }

    #[getter]
    fn pseudo_only(&self) -> bool {
        self.inner.is_pseudo_only()
    }

    fn reset(&mut self) {
        self.inner.reset();
    }
}

// ---------------------------------------------------------------------------------------------- KalmanRate

/// 2-state Kalman filter on [omega, b] (paper eqs. 4-12).
#[pyclass(name = "KalmanRate", module = "inertial_gateway.speedcore")]
pub struct PyKalmanRate {
    inner: KalmanRate,
}

#[pymethods]
impl PyKalmanRate {
    #[new]
    #[pyo3(signature = (sample_rate_hz, noise, q_omega = None, initial_bias_rad_s = 0.0))]
    fn new(
        sample_rate_hz: f64,
        noise: PyRef<'_, PyGyroNoise>,
        q_omega: Option<f64>,
        initial_bias_rad_s: f64,
    ) -> PyResult<Self> {
        let inner = KalmanRate::new(sample_rate_hz, &noise.inner, q_omega, initial_bias_rad_s)
            .map_err(to_py)?;
        Ok(Self { inner })
    }

    /// Eqs. 6-8 iterated offline (F = I, from P = 0): returns K_s = (k1, k2).
    #[staticmethod]
    #[pyo3(signature = (q_omega, q_bias, r, iterations = 100_000))]
    fn steady_state_gain(
        q_omega: f64,
        q_bias: f64,
        r: f64,
        iterations: usize,
    ) -> PyResult<(f64, f64)> {
        let [k1, k2] =
            kalman_rate::steady_state_gain(q_omega, q_bias, r, iterations).map_err(to_py)?;
        Ok((k1, k2))
    }

    /// The q_omega giving a -3 dB bandwidth of ``bandwidth_hz`` for this gyro and rate.
    #[staticmethod]
    fn q_omega_for_bandwidth(
        bandwidth_hz: f64,
        sample_rate_hz: f64,
        noise: PyRef<'_, PyGyroNoise>,
    ) -> PyResult<f64> {
        let r = noise
            .inner
            .white_variance_rad2_s2(sample_rate_hz)
            .map_err(to_py)?;
        let q_b = noise
            .inner
            .bias_walk_variance_rad2_s2(sample_rate_hz)
            .map_err(to_py)?;
        kalman_rate::q_omega_for_bandwidth(bandwidth_hz, sample_rate_hz, r, q_b).map_err(to_py)
    }

    #[getter]
    fn gain(&self) -> (f64, f64) {
        let [k1, k2] = self.inner.gain();
        (k1, k2)
    }

    #[getter]
    fn bandwidth_hz(&self) -> f64 {
        self.inner.bandwidth_hz()
    }

    /// (q_omega, q_bias, r) of eq. 5.
    #[getter]
    fn variances(&self) -> (f64, f64, f64) {
        self.inner.variances()
    }

    /// (A (2, 2), B (2,)) of eqs. 10-11: X_{k+1} = A X_k + B z_k.
    #[getter]
    fn discrete_system<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>) {
        let (a, b) = self.inner.discrete_system();
        let a = Array2::from_shape_fn((2, 2), |(i, j)| a[i][j]);
        (
            PyArray2::from_owned_array(py, a),
            PyArray1::from_slice(py, &b),
        )
    }

    /// (omega_rad_s, bias_rad_s) now.
    #[getter]
    fn state(&self) -> (f64, f64) {
        self.inner.state()
    }

    /// One sample of the axle gyro; returns (omega_rad_s, bias_rad_s).
    fn update(&mut self, z_rad_s: f64) -> (f64, f64) {
        self.inner.update(z_rad_s)
    }

    /// Batch; returns (omega_rad_s, bias_rad_s) after each sample, in ``out`` if given.
    #[pyo3(signature = (z_rad_s, *, out = None))]
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        z_rad_s: Arr1<'py>,
        out: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Cols2<'py>> {
        let inner = &mut self.inner;
        process_rate(py, &z_rad_s, out.as_ref(), move |z, w, b| {
            inner.process(z, w, b)
        })
    }

    /// Sets the bias, keeping omega + b (the rate estimate moves by the opposite amount).
    fn set_bias(&mut self, bias_rad_s: f64) -> PyResult<()> {
        self.inner.set_bias(bias_rad_s).map_err(to_py)
    }
}

// -------------------------------------------------------------------------------------------------- RlsRate

/// Recursive least squares with forgetting factor (paper eqs. 13-14).
#[pyclass(name = "RlsRate", module = "inertial_gateway.speedcore")]
pub struct PyRlsRate {
    inner: RlsRate,
}

#[pymethods]
impl PyRlsRate {
    #[new]
    #[pyo3(signature = (forgetting = 0.999, initial_bias_rad_s = 0.0, p0 = 1.0))]
    fn new(forgetting: f64, initial_bias_rad_s: f64, p0: f64) -> PyResult<Self> {
        Ok(Self {
            inner: RlsRate::new(forgetting, initial_bias_rad_s, p0).map_err(to_py)?,
        })
    }

    /// One sample; returns (omega_rad_s, bias_rad_s).
    fn update(&mut self, z_rad_s: f64) -> (f64, f64) {
        self.inner.update(z_rad_s)
    }

    /// Batch; returns (omega_rad_s, bias_rad_s) after each sample, in ``out`` if given.
    #[pyo3(signature = (z_rad_s, *, out = None))]
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        z_rad_s: Arr1<'py>,
        out: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Cols2<'py>> {
        let inner = &mut self.inner;
        process_rate(py, &z_rad_s, out.as_ref(), move |z, w, b| {
            inner.process(z, w, b)
        })
    }

    /// Replaces the static bias used to correct the model-predicted rate.
    fn set_bias(&mut self, bias_rad_s: f64) -> PyResult<()> {
        self.inner.set_bias(bias_rad_s).map_err(to_py)
    }

    /// (omega_rad_s, bias_rad_s) now.
    #[getter]
    fn state(&self) -> (f64, f64) {
        self.inner.state()
    }

    #[getter]
    fn forgetting(&self) -> f64 {
        self.inner.forgetting()
    }

    /// Samples per unit of the scaled time regressor (and between moves of its origin).
    #[getter]
    fn window(&self) -> u32 {
        self.inner.window()
    }

    /// How often the covariance wind-up / definiteness guard has acted.
    #[getter]
    fn covariance_guards(&self) -> u64 {
        self.inner.covariance_guards()
    }
}

// ------------------------------------------------------------------------------------------------ odometry

/// The signed axle-axis component of (N, 3) samples; ``axle_axis`` is one of +x -x +y -y +z -z.
#[pyfunction]
fn axle_rate<'py>(
    py: Python<'py>,
    gyro_rad_s: Arr2<'py>,
    axle_axis: &str,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let axis: AxleAxis = axle_axis.parse().map_err(to_py)?;
    let g = rows3("gyro_rad_s", &gyro_rad_s)?;
    let mut out = vec![0.0; g.len() / 3];
    odometry::axle_rate(&g, axis, &mut out).map_err(to_py)?;
    Ok(PyArray1::from_vec(py, out))
}

/// Differential dead reckoning, paper eq. 16.
#[pyclass(name = "DeadReckoning", module = "inertial_gateway.speedcore")]
pub struct PyDeadReckoning {
    inner: DeadReckoning,
}

#[pymethods]
impl PyDeadReckoning {
    #[new]
    #[pyo3(signature = (track_width_m, x_m = 0.0, y_m = 0.0, yaw_rad = 0.0))]
    fn new(track_width_m: f64, x_m: f64, y_m: f64, yaw_rad: f64) -> PyResult<Self> {
        Ok(Self {
            inner: DeadReckoning::new(track_width_m, x_m, y_m, yaw_rad).map_err(to_py)?,
        })
    }

    /// One pair of wheel distance increments (m); returns (x_m, y_m, yaw_rad).
    fn update(&mut self, ds_left_m: f64, ds_right_m: f64) -> (f64, f64, f64) {
        self.inner.update(ds_left_m, ds_right_m)
    }

    /// Integrates increments; returns x, y, yaw after each step.
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        ds_left_m: Arr1<'py>,
        ds_right_m: Arr1<'py>,
    ) -> PyResult<Cols3<'py>> {
        let l = slice1(&ds_left_m);
        let r = slice1(&ds_right_m);
        let (l, r): (&[f64], &[f64]) = (&l, &r);
        let inner = &mut self.inner;
        let (x, y, yaw) = maybe_detach(py, l.len(), move || {
            let n = l.len();
            let (mut x, mut y, mut yaw) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
            inner
                .process(l, r, &mut x, &mut y, &mut yaw)
                .map(|_| (x, y, yaw))
        })
        .map_err(to_py)?;
        Ok((
            PyArray1::from_vec(py, x),
            PyArray1::from_vec(py, y),
            PyArray1::from_vec(py, yaw),
        ))
    }

    /// Moves the pose (e.g. to the first GPS fix and heading).
    fn reset(&mut self, x_m: f64, y_m: f64, yaw_rad: f64) -> PyResult<()> {
        self.inner.reset(x_m, y_m, yaw_rad).map_err(to_py)
    }

    #[getter]
    fn pose(&self) -> (f64, f64, f64) {
        self.inner.pose()
    }

    #[getter]
    fn track_width_m(&self) -> f64 {
        self.inner.track_width_m()
    }
}

/// speedcore::preintegration::preintegrate: ((dx, dy, dtheta), 3x3 covariance).
#[pyfunction]
#[pyo3(signature = (t, x, y, yaw, frac, floor_m, floor_rad, yaw_rad_rtm))]
#[allow(clippy::too_many_arguments)]
fn preintegrate<'py>(
    py: Python<'py>,
    t: Arr1<'py>,
    x: Arr1<'py>,
    y: Arr1<'py>,
    yaw: Arr1<'py>,
    frac: f64,
    floor_m: f64,
    floor_rad: f64,
    yaw_rad_rtm: f64,
) -> PyResult<((f64, f64, f64), Mat<'py>)> {
    let noise = StepNoise {
        frac,
        floor_m,
        floor_rad,
        yaw_rad_rtm,
    };
    let inc =
        preintegration::preintegrate(&slice1(&t), &slice1(&x), &slice1(&y), &slice1(&yaw), &noise)
            .map_err(to_py)?;
    let cov = Array2::from_shape_fn((3, 3), |(r, c)| inc.cov[r][c]);
    Ok((
        (inc.dx_m, inc.dy_m, inc.dtheta_rad),
        PyArray2::from_owned_array(py, cov),
    ))
}

/// speedcore::preintegration::step_noise: (increments (N-1, 3), variances (N-1, 3)).
#[pyfunction]
#[pyo3(signature = (t, x, y, yaw, interval, frac, floor_m, floor_rad, yaw_rad_rtm))]
#[allow(clippy::too_many_arguments)]
fn step_noise<'py>(
    py: Python<'py>,
    t: Arr1<'py>,
    x: Arr1<'py>,
    y: Arr1<'py>,
    yaw: Arr1<'py>,
    interval: Option<PyArrayLike1<'py, i64, AllowTypeChange>>,
    frac: f64,
    floor_m: f64,
    floor_rad: f64,
    yaw_rad_rtm: f64,
) -> PyResult<(Mat<'py>, Mat<'py>)> {
    let noise = StepNoise {
        frac,
        floor_m,
        floor_rad,
        yaw_rad_rtm,
    };
    let groups = match &interval {
        None => None,
        Some(g) => Some(
            g.as_array()
                .iter()
                .map(|&v| {
                    usize::try_from(v).map_err(|_| {
                        ParameterError::new_err(format!("interval: negative value {v}"))
                    })
                })
                .collect::<PyResult<Vec<usize>>>()?,
        ),
    };
    let (inc, var) = preintegration::step_noise(
        &slice1(&t),
        &slice1(&x),
        &slice1(&y),
        &slice1(&yaw),
        groups.as_deref(),
        &noise,
    )
    .map_err(to_py)?;
    let rows = |v: Vec<[f64; 3]>| Array2::from_shape_fn((v.len(), 3), |(r, c)| v[r][c]);
    Ok((
        PyArray2::from_owned_array(py, rows(inc)),
        PyArray2::from_owned_array(py, rows(var)),
    ))
}

/// speedcore::continuity::DrContinuity.
#[pyclass(name = "DrContinuity", module = "inertial_gateway.speedcore")]
pub struct PyDrContinuity {
    inner: DrContinuity,
    keep: Vec<bool>,
}

#[pymethods]
impl PyDrContinuity {
    #[new]
    fn new(track_width_m: f64) -> PyResult<Self> {
        Ok(Self {
            inner: DrContinuity::new(track_width_m).map_err(to_py)?,
            keep: Vec::new(),
        })
    }

    /// (keep mask, x, y, yaw_unwrapped of the kept samples).
    #[allow(clippy::too_many_arguments)]
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        t: Arr1<'py>,
        x: Arr1<'py>,
        y: Arr1<'py>,
        yaw: Arr1<'py>,
        s_left_m: Arr1<'py>,
        s_right_m: Arr1<'py>,
    ) -> PyResult<(Bound<'py, PyArray1<bool>>, Cols3<'py>)> {
        let mut out = [Vec::new(), Vec::new(), Vec::new()];
        self.inner
            .process(
                &slice1(&t),
                &slice1(&x),
                &slice1(&y),
                &slice1(&yaw),
                &slice1(&s_left_m),
                &slice1(&s_right_m),
                &mut self.keep,
                &mut out,
            )
            .map_err(to_py)?;
        let [ox, oy, oyaw] = out;
        Ok((
            PyArray1::from_slice(py, &self.keep),
            (
                PyArray1::from_vec(py, ox),
                PyArray1::from_vec(py, oy),
                PyArray1::from_vec(py, oyaw),
            ),
        ))
    }

    #[getter]
    fn rebases(&self) -> u64 {
        self.inner.rebases()
    }

    #[getter]
    fn dropped(&self) -> u64 {
        self.inner.dropped()
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyGyroNoise>()?;
    m.add_class::<PyBiasInit>()?;
    m.add_class::<PyKalmanRate>()?;
    m.add_class::<PyRlsRate>()?;
    m.add_class::<PyDeadReckoning>()?;
    m.add_class::<PyDrContinuity>()?;
    m.add_function(wrap_pyfunction!(axle_rate, m)?)?;
    m.add_function(wrap_pyfunction!(preintegrate, m)?)?;
    m.add_function(wrap_pyfunction!(step_noise, m)?)?;
    Ok(())
}
