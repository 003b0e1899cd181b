//! Two-state Kalman filter of the axle rate and its bias (paper section III-B-1, eqs. 4-12).
//!
//! # Model (eqs. 4-5)
//! State `X = [omega, b]^T`, both random walks: `F = I`, `Q = diag(q_w, q_b)`; one measurement per sample,
//! the axle gyro `z = omega + b + v`: `H = [1 1]`, `R = q_n`. `q_n` is the white variance of [`GyroNoise`] at the
//! sample rate, `q_b` its bias walk, and `q_w` (the per-sample variance of the change of the wheel rate) sets the
//! bandwidth, see below.
//!
//! # Steady-state gain (eqs. 6-8)
//! [`steady_state_gain`] iterates eqs. 6-8 (Joseph form) from `P_0 = 0` until the gain stops changing. The pair is
//! not observable (observability rank 1, as the paper notes): in the coordinates `s = omega + b` (observed) and
//! `d = q_b omega - q_w b` (whose noise is uncorrelated with that of `s`), `d` is never measured, so `P` grows
//! without bound along it, while the gain converges: starting from `P_0 = 0` there is no `s`-`d` cross-covariance,
//! the gain is exactly `K = k_s [q_w, q_b] / (q_w + q_b)` at every step, and `k_s` follows the scalar Riccati
//! recursion of a random walk in white noise, which converges geometrically to `k^2 / (1 - k) = (q_w + q_b) / q_n`.
//!
//! # Discretised continuous-time filter (eqs. 9-12)
//! `K_s` from the iteration is a per-sample gain; the continuous-time gain of eq. 9 is `K_s / T`, so with
//! `M = K_s H = [[k1, k1], [k2, k2]]` (the paper's "matrix m"), eq. 10 over one sample period `T` reads
//! `X_{k+1} = e^{-M} X_k + (int_0^T e^{-M t / T} dt / T) K_s z_k` (zero-order hold on `z`). `M` has the
//! eigenvalues `lambda1 = k1 + k2` and `lambda2 = 0`, eigenvectors `K_s` and `[1, -1]^T`, `M = S Lambda S^-1`, and
//! eq. 11 gives
//!
//! ```text
//!     A = S diag(e^{-lambda1}, 1) S^-1,     B = S diag((1 - e^{-lambda1}) / lambda1, 1) S^-1 K_s
//! ```
//!
//! (closed form: `A = I - g K_s H`, `B = g K_s`, `g = (1 - e^{-lambda1}) / lambda1`). Eq. 12 reads `omega` and `b`
//! off `X`. The observable sum `s = omega + b` is a first-order low-pass of `z` with pole `e^{-lambda1}`: a time
//! constant of `T / lambda1` and a -3 dB bandwidth of `lambda1 / (2 pi T)` Hz; the innovation is shared
//! `k1 : k2 = q_w : q_b` between the rate and the bias. With the datasheet `q_b` the bias share is ~1e-7, so
//! the bias moves on a time scale of days: while the wheel turns, rate and bias cannot be told apart (rank 1),
//! and the bias is in practice the one set at standstill with [`KalmanRate::set_bias`] (from
//! [`crate::bias_init::BiasInit`]).
//!
//! # Default bandwidth
//! By default `q_w` is chosen for a [`DEFAULT_BANDWIDTH_HZ`] = 30 Hz bandwidth (`lambda1 = 2 pi 30 / 1660 =
//! 0.114` at 1660 Hz): a time constant of 5.3 ms, so a 1 g braking wheel (33 rad/s^2 at r = 0.3 m) lags by
//! 0.18 rad/s (0.05 m/s), 0.3 g by 0.015 m/s, while the white noise of an LSM6DS33 is reduced from 0.285 deg/s to
//! ~0.07 deg/s per sample. [`q_omega_for_bandwidth`] gives `q_w` for any other bandwidth.
use nalgebra::{Matrix2, Vector2};

use crate::error::{Error, Result};
use crate::noise::{finite, non_negative, positive, same_len, GyroNoise};

/// Default -3 dB bandwidth of the rate filter, Hz.
pub const DEFAULT_BANDWIDTH_HZ: f64 = 30.0;
/// Default cap on the Riccati iterations of [`steady_state_gain`].
pub const DEFAULT_ITERATIONS: usize = 100_000;
/// Relative change of the gain between iterations below which the Riccati iteration has converged.
pub const GAIN_TOLERANCE: f64 = 1e-12;

/// Eqs. 6-8 iterated offline (F = I, H = [1 1], Q = diag(q_omega, q_bias), R = r, Joseph form) from P = 0:
/// the steady-state gain `K_s = [k1, k2]`. Errors if it has not converged within `iterations`.
pub fn steady_state_gain(q_omega: f64, q_bias: f64, r: f64, iterations: usize) -> Result<[f64; 2]> {
    let q_omega = positive("q_omega", q_omega)?;
    let q_bias = non_negative("q_bias", q_bias)?;
    let r = positive("r", r)?;
    if iterations == 0 {
        return Err(Error::Parameter("iterations: must be at least 1".into()));
    }
    let q = Matrix2::new(q_omega, 0.0, 0.0, q_bias);
    let h = nalgebra::RowVector2::new(1.0, 1.0);
    let mut p = Matrix2::zeros();
    let mut k_prev = Vector2::new(f64::INFINITY, f64::INFINITY);
    for _ in 0..iterations {
        let p_pred = p + q; // eq. 6 (F = I)
        let s = (h * p_pred * h.transpose())[0] + r;
        let k = p_pred * h.transpose() / s; // eq. 7
        let a = Matrix2::identity() - k * h;
        p = a * p_pred * a.transpose() + k * k.transpose() * r; // eq. 8 (Joseph form)
        p = (p + p.transpose()) * 0.5;
        if (k - k_prev).amax() <= GAIN_TOLERANCE * k.amax() {
            return Ok([k[0], k[1]]);
        }
        k_prev = k;
    }
    Err(Error::Parameter(format!(
        "iterations: the Riccati iteration (eqs. 6-8) did not converge in {iterations} iterations \
         (q_omega={q_omega:e}, q_bias={q_bias:e}, r={r:e}); allow more or raise q_omega"
    )))
}

/// The `q_omega` that gives a -3 dB bandwidth of `bandwidth_hz` at `sample_rate_hz`, for measurement variance
/// `r` and bias walk `q_bias`: `lambda1 = 2 pi f T`, `q_omega = r lambda1^2 / (1 - lambda1) - q_bias`.
pub fn q_omega_for_bandwidth(
    bandwidth_hz: f64,
    sample_rate_hz: f64,
    r: f64,
    q_bias: f64,
) -> Result<f64> {
    let f = positive("bandwidth_hz", bandwidth_hz)?;
    let fs = positive("sample_rate_hz", sample_rate_hz)?;
    let r = positive("r", r)?;
    let q_bias = non_negative("q_bias", q_bias)?;
    let lambda1 = std::f64::consts::TAU * f / fs;
    if lambda1 >= 0.5 {
        return Err(Error::Parameter(format!(
            "bandwidth_hz: must be below {:.1} Hz at {fs} Hz (lambda1 < 0.5), got {f}",
            0.5 * fs / std::f64::consts::TAU
        )));
    }
    let q_omega = r * lambda1 * lambda1 / (1.0 - lambda1) - q_bias;
    if q_omega <= 0.0 {
        return Err(Error::Parameter(format!(
            "bandwidth_hz: {f} Hz is below what the bias walk alone gives; raise it"
        )));
    }
    Ok(q_omega)
}

/// Eqs. 10-11: the constant `A` (2x2) and `B` (2x1) of `X_{k+1} = A X_k + B z_k` for the gain `K_s`, through
/// the eigen-decomposition `K_s H = S diag(lambda1, 0) S^-1`.
pub fn discretise(gain: [f64; 2]) -> Result<([[f64; 2]; 2], [f64; 2])> {
    let [k1, k2] = gain;
    let lambda1 = finite("gain", k1 + k2)?;
    if lambda1 <= 0.0 || !k1.is_finite() || !k2.is_finite() {
        return Err(Error::Parameter(format!(
            "gain: k1 + k2 must be positive, got [{k1}, {k2}]"
        )));
    }
    // Columns of S: the eigenvector K_s (lambda1) and [1, -1] (lambda2 = 0).
    let s = Matrix2::new(k1, 1.0, k2, -1.0);
    let s_inv = s.try_inverse().ok_or_else(|| {
        Error::Parameter(format!(
            "gain: K_s H is not diagonalisable for [{k1}, {k2}]"
        ))
    })?;
    let e = (-lambda1).exp();
    let phi = -(-lambda1).exp_m1() / lambda1; // (1 - e^{-lambda1}) / lambda1, accurate for small lambda1
    let a = s * Matrix2::new(e, 0.0, 0.0, 1.0) * s_inv; // eq. 10: e^{-mT}
    let b = s * Matrix2::new(phi, 0.0, 0.0, 1.0) * s_inv * Vector2::new(k1, k2); // eq. 11
    Ok((
        [[a[(0, 0)], a[(0, 1)]], [a[(1, 0)], a[(1, 1)]]],
        [b[0], b[1]],
    ))
}

/// The steady-state rate filter of eqs. 9-12 for one axle gyro.
#[derive(Debug, Clone)]
pub struct KalmanRate {
    a: [[f64; 2]; 2],
    b: [f64; 2],
    gain: [f64; 2],
    sample_rate_hz: f64,
    q_omega: f64,
    q_bias: f64,
    r: f64,
    omega: f64,
    bias: f64,
}

impl KalmanRate {
    /// The filter for a gyro with `noise` at `sample_rate_hz`: `q_n`, `q_b` from `noise`, `q_omega` given or
    /// (None) chosen for [`DEFAULT_BANDWIDTH_HZ`]; the state starts at `[0, initial_bias_rad_s]`.
    pub fn new(
        sample_rate_hz: f64,
        noise: &GyroNoise,
        q_omega: Option<f64>,
        initial_bias_rad_s: f64,
    ) -> Result<Self> {
        let fs = positive("sample_rate_hz", sample_rate_hz)?;
        let r = noise.white_variance_rad2_s2(fs)?;
        let q_bias = noise.bias_walk_variance_rad2_s2(fs)?;
        let q_omega = match q_omega {
            Some(q) => positive("q_omega", q)?,
            // At low sample rates the bandwidth is capped at 0.07 fs (lambda1 = 0.44).
            None => q_omega_for_bandwidth(DEFAULT_BANDWIDTH_HZ.min(0.07 * fs), fs, r, q_bias)?,
        };
        Self::from_variances(fs, q_omega, q_bias, r, initial_bias_rad_s)
    }

    /// The filter from the variances of eq. 5 directly.
    pub fn from_variances(
        sample_rate_hz: f64,
        q_omega: f64,
        q_bias: f64,
        r: f64,
        initial_bias_rad_s: f64,
    ) -> Result<Self> {
        let fs = positive("sample_rate_hz", sample_rate_hz)?;
        let bias = finite("initial_bias_rad_s", initial_bias_rad_s)?;
        let gain = steady_state_gain(q_omega, q_bias, r, 10 * DEFAULT_ITERATIONS)?;
        let (a, b) = discretise(gain)?;
        Ok(Self {
            a,
            b,
            gain,
            sample_rate_hz: fs,
            q_omega,
            q_bias,
            r,
            omega: 0.0,
            bias,
        })
    }

    /// One axle-gyro sample (rad/s); returns `(omega_rad_s, bias_rad_s)` after it (eq. 12). A non-finite
    /// sample is ignored (the state is held).
    #[inline]
    pub fn update(&mut self, z_rad_s: f64) -> (f64, f64) {
        if z_rad_s.is_finite() {
            let [[a11, a12], [a21, a22]] = self.a;
            let omega = a11 * self.omega + a12 * self.bias + self.b[0] * z_rad_s;
            let bias = a21 * self.omega + a22 * self.bias + self.b[1] * z_rad_s;
            self.omega = omega;
            self.bias = bias;
        }
        (self.omega, self.bias)
    }

    /// A batch: writes omega and bias after each sample. The three slices must have the same length.
    pub fn process(
        &mut self,
        z_rad_s: &[f64],
        omega_rad_s: &mut [f64],
        bias_rad_s: &mut [f64],
    ) -> Result<()> {
        same_len("z_rad_s, omega_rad_s", z_rad_s.len(), omega_rad_s.len())?;
        same_len("z_rad_s, bias_rad_s", z_rad_s.len(), bias_rad_s.len())?;
        let [[a11, a12], [a21, a22]] = self.a;
        let [b1, b2] = self.b;
        let (mut omega, mut bias) = (self.omega, self.bias);
        for ((&z, w), b) in z_rad_s
            .iter()
            .zip(omega_rad_s.iter_mut())
            .zip(bias_rad_s.iter_mut())
        {
            if z.is_finite() {
                let next_omega = a11 * omega + a12 * bias + b1 * z;
                bias = a21 * omega + a22 * bias + b2 * z;
                omega = next_omega;
            }
            *w = omega;
            *b = bias;
        }
        self.omega = omega;
        self.bias = bias;
        Ok(())
    }

    /// Sets the bias (e.g. from a standstill [`crate::bias_init::BiasInit`]), keeping the filtered observable
    /// `omega + b`, so the rate estimate moves by the opposite amount at once.
    pub fn set_bias(&mut self, bias_rad_s: f64) -> Result<()> {
        let bias = finite("bias_rad_s", bias_rad_s)?;
        self.omega += self.bias - bias;
        self.bias = bias;
        Ok(())
    }

    /// Sets the whole state `[omega, b]`.
    pub fn set_state(&mut self, omega_rad_s: f64, bias_rad_s: f64) -> Result<()> {
        self.omega = finite("omega_rad_s", omega_rad_s)?;
        self.bias = finite("bias_rad_s", bias_rad_s)?;
        Ok(())
    }

    /// Current `(omega_rad_s, bias_rad_s)`.
    pub fn state(&self) -> (f64, f64) {
        (self.omega, self.bias)
    }

    /// Steady-state gain `K_s = [k1, k2]` (eqs. 6-8).
    pub fn gain(&self) -> [f64; 2] {
        self.gain
    }

    /// `A` and `B` of eqs. 10-11.
    pub fn discrete_system(&self) -> ([[f64; 2]; 2], [f64; 2]) {
        (self.a, self.b)
    }

    /// -3 dB bandwidth of the observable low-pass, `lambda1 / (2 pi T)`, Hz.
    pub fn bandwidth_hz(&self) -> f64 {
        (self.gain[0] + self.gain[1]) * self.sample_rate_hz / std::f64::consts::TAU
    }

    /// The variances of eq. 5: `(q_omega, q_bias, r)`.
    pub fn variances(&self) -> (f64, f64, f64) {
        (self.q_omega, self.q_bias, self.r)
    }

    /// Sample rate, Hz.
    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    #[test]
    fn gain_splits_in_the_ratio_of_the_process_noises_and_satisfies_the_scalar_riccati() {
        let (qw, qb, r) = (3.6e-7, 1.6e-14, 2.47e-5);
        let [k1, k2] = steady_state_gain(qw, qb, r, DEFAULT_ITERATIONS).unwrap();
        let k = k1 + k2;
        assert!(((k * k / (1.0 - k)) / ((qw + qb) / r) - 1.0).abs() < 1e-9);
        assert!((k2 / k1 / (qb / qw) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn riccati_reports_non_convergence_and_bad_parameters() {
        let e = steady_state_gain(1e-12, 0.0, 1.0, 10).unwrap_err();
        assert!(e.to_string().contains("iterations"), "{e}");
        assert!(steady_state_gain(0.0, 0.0, 1.0, 10)
            .unwrap_err()
            .to_string()
            .contains("q_omega"));
        assert!(steady_state_gain(1.0, -1.0, 1.0, 10)
            .unwrap_err()
            .to_string()
            .contains("q_bias"));
        assert!(steady_state_gain(1.0, 0.0, f64::NAN, 10)
            .unwrap_err()
            .to_string()
            .contains("r"));
        assert!(steady_state_gain(1.0, 0.0, 1.0, 0).is_err());
    }

    #[test]
    fn discretisation_matches_the_closed_form_and_has_eigenvalues_one_and_exp() {
        let gain = [0.11, 2e-8];
        let (a, b) = discretise(gain).unwrap();
        let l = gain[0] + gain[1];
        let g = (1.0 - (-l).exp()) / l;
        for (i, row) in a.iter().enumerate() {
            for (j, &aij) in row.iter().enumerate() {
                let expect = if i == j { 1.0 } else { 0.0 } - g * gain[i];
                assert!((aij - expect).abs() < 1e-14, "A[{i}][{j}]");
            }
            assert!((b[i] - g * gain[i]).abs() < 1e-14);
        }
        let tr = a[0][0] + a[1][1];
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        assert!((tr - (1.0 + (-l).exp())).abs() < 1e-14);
        assert!((det - (-l).exp()).abs() < 1e-14);
        assert!(discretise([0.0, 0.0]).is_err());
        assert!(discretise([f64::NAN, 0.0]).is_err());
    }

    #[test]
    fn default_bandwidth_and_noise_reduction() {
        let fs = 1660.0;
        let noise = GyroNoise::lsm6ds33();
        let kf = KalmanRate::new(fs, &noise, None, 0.0).unwrap();
        assert!(
            (kf.bandwidth_hz() - DEFAULT_BANDWIDTH_HZ).abs() < 1e-6,
            "{}",
            kf.bandwidth_hz()
        );
        let sigma = noise.white_variance_rad2_s2(fs).unwrap().sqrt();
        let bias = 0.03;
        let mut kf = KalmanRate::new(fs, &noise, None, bias).unwrap();
        let mut rng = Gauss::new(3);
        let n = 50_000;
        let t: Vec<f64> = (0..n).map(|i| i as f64 / fs).collect();
        let omega: Vec<f64> = t.iter().map(|t| 20.0 * (0.1 * t).sin()).collect();
        let z: Vec<f64> = omega
            .iter()
            .map(|w| w + bias + sigma * rng.normal())
            .collect();
        let (mut w, mut b) = (vec![0.0; n], vec![0.0; n]);
        kf.process(&z, &mut w, &mut b).unwrap();
        let err: f64 =
            (1000..n).map(|i| (w[i] - omega[i]).powi(2)).sum::<f64>() / (n - 1000) as f64;
        // noise ~ sigma * sqrt(lambda1 / 2) ~ 0.24 sigma, plus a lag rms of 7.5 mrad/s at 2 rad/s^2
        assert!(
            err.sqrt() < 0.5 * sigma + 0.01,
            "rms {} sigma {sigma}",
            err.sqrt()
        );
        assert!((b[n - 1] - bias).abs() < 1e-6);
        // update() and process() agree bit for bit
        let mut kf2 = KalmanRate::new(fs, &noise, None, bias).unwrap();
        for i in 0..n {
            let (wi, bi) = kf2.update(z[i]);
            assert_eq!((wi, bi), (w[i], b[i]));
        }
    }

    #[test]
    fn set_bias_keeps_the_sum_and_nan_is_held() {
        let mut kf = KalmanRate::new(1660.0, &GyroNoise::lsm6ds33(), None, 0.0).unwrap();
        for _ in 0..2000 {
            kf.update(1.0);
        }
        let (w, b) = kf.state();
        kf.set_bias(0.25).unwrap();
        let (w2, b2) = kf.state();
        assert!((w + b - w2 - b2).abs() < 1e-15 && b2 == 0.25);
        assert_eq!(kf.update(f64::NAN), (w2, b2));
        assert!(kf.set_bias(f64::INFINITY).is_err());
        let mut out = [0.0; 2];
        assert!(kf.process(&[0.0; 3], &mut out, &mut [0.0; 3]).is_err());
    }

    #[test]
    fn q_omega_for_bandwidth_roundtrip_and_errors() {
        let r = 2.5e-5;
        let q = q_omega_for_bandwidth(10.0, 1000.0, r, 0.0).unwrap();
        let kf = KalmanRate::from_variances(1000.0, q, 0.0, r, 0.0).unwrap();
        assert!((kf.bandwidth_hz() - 10.0).abs() < 1e-9);
        assert!(q_omega_for_bandwidth(500.0, 1000.0, r, 0.0).is_err());
        assert!(q_omega_for_bandwidth(1e-9, 1000.0, r, 1.0).is_err());
        assert!(KalmanRate::new(-1.0, &GyroNoise::lsm6ds33(), None, 0.0).is_err());
        assert!(KalmanRate::new(100.0, &GyroNoise::lsm6ds33(), Some(-1.0), 0.0).is_err());
        assert!(KalmanRate::new(100.0, &GyroNoise::lsm6ds33(), None, f64::NAN).is_err());
    }
}
