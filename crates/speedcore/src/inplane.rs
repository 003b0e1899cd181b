//! Vehicle yaw rate from one rim (or hub) gyro's in-plane axes, per wheel and per sample (docs/inplane.md).
//!
//! The two sensor axes orthogonal to the axle see the vehicle yaw rate rotated by the wheel's roll angle; the
//! accelerometer tells where "up" is (gravity's reaction turns once per wheel revolution in the same two axes).
//! [`InPlaneYaw`] tracks the up direction with a phase-locked Kalman filter on the integrated axle rate, removes
//! what an off-centre mount adds to the accelerometer (centripetal and tangential terms, mount offset estimated
//! online), removes the in-plane gyro bias (standstill and rolling) and the axle-rate leak of a tilted sensor
//! (estimated while rolling), and projects the gyro on the true up direction in 3-D: up is orthogonal to the
//! true axle, which the leak gives, so it has a small component along the sensor's axle axis (eq. I11).
//! Equation numbers (I1 ...) are those of docs/inplane.md.
//!
//! In-plane vectors are complex numbers `z = v[e1] + i v[e2]` in the sensor's in-plane basis `(e1, e2)`, chosen
//! so that `e1 x e2` is the signed axle axis (forward rolling positive, i.e. the vehicle's left): multiplying by
//! `i` turns a vector by +90 deg about the axle.
use std::collections::VecDeque;
use std::f64::consts::PI;

use nalgebra::{Complex, Matrix2, Vector2};

use crate::error::{Error, Result};
use crate::noise::{positive, same_len};
use crate::odometry::AxleAxis;

/// Standard gravity, m/s^2 (the magnitude of the accelerometer's gravity reaction, eq. I3).
pub const GRAVITY_M_S2: f64 = 9.80665;
/// 2000 dps, the common MEMS gyro full scale (Xsens DOT, LSM6DS33 at its largest range), rad/s.
pub const DEFAULT_GYRO_FULL_SCALE_RAD_S: f64 = 2000.0 * PI / 180.0;
/// Time constant of the axle-rate low-pass before differentiation (s, eq. I6).
const OMEGA_LP_S: f64 = 0.03;
/// Time constant of the angular-acceleration low-pass (s, eq. I6).
const ALPHA_LP_S: f64 = 0.1;
/// Time constant of the in-plane gyro noise and accelerometer residual averages (s, eqs. I13, I9).
const NOISE_AVG_S: f64 = 2.0;
const ACCEL_AVG_S: f64 = 5.0;
/// Smallest accelerometer residual variance per axis, (m/s^2)^2.
const ACCEL_VAR_FLOOR: f64 = 0.01;
/// At the start of the stream a standstill is judged on the window so far once it spans this long (s).
const STANDSTILL_START_S: f64 = 0.1;
/// Largest |mean axle rate| (rad/s) of a standstill window (before the axle bias is known).
const STANDSTILL_MAX_AXLE_RAD_S: f64 = 0.2;
/// Priors of the least squares (eqs. I10, I12): standard deviations at zero.
const PRIOR_BIAS_RAD_S: f64 = 0.2;
const PRIOR_LEAK: f64 = 0.15; // tan(8.5 deg)
const PRIOR_ACCEL_BIAS_M_S2: f64 = 2.0;
const PRIOR_MOUNT_M: f64 = 0.5;
/// Nominal accelerometer sigma that scales the accelerometer least squares (m/s^2, eq. I10).
const ACCEL_LS_SIGMA_M_S2: f64 = 1.0;
/// Weight of a standstill sample in the gyro least squares relative to a rolling one (eq. I12).
const STILL_WEIGHT: f64 = 1.0;
/// Initial variance of the rate-scale state kappa (eq. I7).
const KAPPA_VAR0: f64 = 1e-4;
/// Samples the axle bias average at standstill remembers at most.
const AXLE_BIAS_MEMORY: f64 = 1000.0;

type C64 = Complex<f64>;

/// Settings of one wheel's [`InPlaneYaw`]. [`InPlaneSettings::new`] gives the defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct InPlaneSettings {
    /// Signed sensor axis along the axle, forward rolling positive.
    pub axle_axis: AxleAxis,
    /// Rolling radius used for the wheel centre's longitudinal acceleration `r alpha` (m, > 0; eq. I3). A few per
    /// cent off does not matter.
    pub rolling_radius_m: f64,
    /// Gyro full scale (rad/s, > 0): a sample with any axis at or beyond it is saturated (eq. I14).
    pub gyro_full_scale_rad_s: f64,
    /// White noise of one in-plane gyro axis per sample, rad/s (> 0): the floor of the noise estimate and the
    /// scale of the gyro least squares (eqs. I12, I13).
    pub gyro_noise_rad_s: f64,
    /// Initial in-plane accelerometer residual (vibration) per axis, m/s^2 (> 0); adapted online (eq. I9).
    pub accel_noise_m_s2: f64,
    /// Memory (exponential forgetting time constant) of the bias, leak and mount least squares, s (> 0).
    pub calibration_time_s: f64,
    /// Random walk of the roll phase, rad^2/s (> 0; eq. I7).
    pub phase_walk_rad2_s: f64,
    /// Random walk of the axle rate scale state kappa, 1/s (> 0; eq. I7).
    pub scale_walk_1_s: f64,
    /// Trailing standstill detection window, s (> 0).
    pub standstill_window_s: f64,
    /// Standstill threshold on each gyro axis' standard deviation over the window, rad/s (> 0).
    pub standstill_threshold_rad_s: f64,
    /// Below this |axle rate| (rad/s, > 0) a rolling sample does not update the gyro least squares: the roll
    /// angle does not turn enough to separate bias, leak and yaw.
    pub min_rolling_rate_rad_s: f64,
    /// A sample interval longer than this (s, > 0) drops the phase lock (re-acquired from the accelerometer).
    pub max_gap_s: f64,
}

impl InPlaneSettings {
    /// Defaults for a car wheel (tuned on the WID drives, docs/inplane.md).
    pub fn new(axle_axis: AxleAxis) -> Self {
        Self {
            axle_axis,
            rolling_radius_m: 0.30,
            gyro_full_scale_rad_s: DEFAULT_GYRO_FULL_SCALE_RAD_S,
            gyro_noise_rad_s: 0.01,
            accel_noise_m_s2: 0.5,
            calibration_time_s: 60.0,
            phase_walk_rad2_s: 1e-4,
            scale_walk_1_s: 1e-8,
            standstill_window_s: 0.5,
            standstill_threshold_rad_s: 0.04,
            min_rolling_rate_rad_s: 0.5,
            max_gap_s: 0.5,
        }
    }

    fn validate(&self) -> Result<()> {
        positive("rolling_radius_m", self.rolling_radius_m)?;
        positive("gyro_full_scale_rad_s", self.gyro_full_scale_rad_s)?;
        positive("gyro_noise_rad_s", self.gyro_noise_rad_s)?;
        positive("accel_noise_m_s2", self.accel_noise_m_s2)?;
        positive("calibration_time_s", self.calibration_time_s)?;
        positive("phase_walk_rad2_s", self.phase_walk_rad2_s)?;
        positive("scale_walk_1_s", self.scale_walk_1_s)?;
        positive("standstill_window_s", self.standstill_window_s)?;
        positive(
            "standstill_threshold_rad_s",
            self.standstill_threshold_rad_s,
        )?;
        positive("min_rolling_rate_rad_s", self.min_rolling_rate_rad_s)?;
        positive("max_gap_s", self.max_gap_s)?;
        Ok(())
    }
}

/// One output sample of [`InPlaneYaw`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InPlaneSample {
    /// Vehicle yaw rate about world up, rad/s (ENU: counter-clockwise seen from above positive); NaN when the
    /// sample was saturated or invalid (eq. I11).
    pub yaw_rate_rad_s: f64,
    /// Its variance, (rad/s)^2; infinite when `yaw_rate_rad_s` is NaN (eq. I13).
    pub variance_rad2_s2: f64,
    /// The white part of that variance, `sigma_n^2` of eq. I13 ((rad/s)^2; averages out over samples, eq. I16).
    pub noise_variance_rad2_s2: f64,
    /// The axle rate corrected for the standstill axle bias and the tilt, `(omega_axle - b_axle) / cos(tilt)`,
    /// rad/s (eq. I15); NaN when invalid.
    pub axle_rate_rad_s: f64,
    /// The sample was taken as standstill (detected or flagged).
    pub standstill: bool,
    /// A gyro axis was at or beyond the full scale.
    pub saturated: bool,
}

impl InPlaneSample {
    fn invalid(saturated: bool) -> Self {
        Self {
            yaw_rate_rad_s: f64::NAN,
            variance_rad2_s2: f64::INFINITY,
            noise_variance_rad2_s2: f64::INFINITY,
            axle_rate_rad_s: f64::NAN,
            standstill: false,
            saturated,
        }
    }
}

/// The calibration an [`InPlaneYaw`] has learnt (least-squares sums and their solutions, axle bias, noise
/// levels, rate scale), to seed another run: the second pass of [`process_offline`], or a sensor's next drive.
#[derive(Debug, Clone, PartialEq)]
pub struct InPlaneCalibration {
    gyro_info: Matrix2<f64>,
    gyro_rhs: [C64; 2],
    accel_info: [[C64; 2]; 2],
    accel_rhs: [C64; 2],
    axle_bias_rad_s: f64,
    axle_bias_n: f64,
    kappa: f64,
    kappa_var: f64,
    noise_var_rad2_s2: f64,
    accel_var_m2_s4: f64,
}

/// Trailing standstill window on the gyro (running sums centred on a reference sample).
#[derive(Debug, Clone)]
struct StillWindow {
    buf: VecDeque<(f64, [f64; 3])>,
    origin: [f64; 3],
    sum: [f64; 3],
    sum_sq: [f64; 3],
    t_first_s: Option<f64>,
}

impl StillWindow {
    fn new() -> Self {
        Self {
            buf: VecDeque::new(),
            origin: [0.0; 3],
            sum: [0.0; 3],
            sum_sq: [0.0; 3],
            t_first_s: None,
        }
    }

    fn clear(&mut self) {
        self.buf.clear();
        self.sum = [0.0; 3];
        self.sum_sq = [0.0; 3];
    }

    /// Pushes a sample; returns (per-axis standard deviation ok, mean of the samples) or None if too short.
    fn push(&mut self, t_s: f64, g: [f64; 3], window_s: f64, thr: f64) -> Option<(bool, [f64; 3])> {
        if self.buf.is_empty() {
            self.origin = g;
            self.sum = [0.0; 3];
            self.sum_sq = [0.0; 3];
        }
        let t_first = *self.t_first_s.get_or_insert(t_s);
        let d = [
            g[0] - self.origin[0],
            g[1] - self.origin[1],
            g[2] - self.origin[2],
        ];
        for ((sum, sum_sq), dk) in self.sum.iter_mut().zip(self.sum_sq.iter_mut()).zip(d) {
            *sum += dk;
            *sum_sq += dk * dk;
        }
        self.buf.push_back((t_s, d));
        while let Some(&(t0, d0)) = self.buf.front() {
            if t_s - t0 <= window_s {
                break;
            }
            self.buf.pop_front();
            for ((sum, sum_sq), dk) in self.sum.iter_mut().zip(self.sum_sq.iter_mut()).zip(d0) {
                *sum -= dk;
                *sum_sq -= dk * dk;
            }
        }
        let n = self.buf.len() as f64;
        let span = t_s - self.buf.front().map_or(t_s, |f| f.0);
        let long_enough = span >= 0.8 * window_s
            || (t_s - t_first <= window_s && t_s - t_first >= STANDSTILL_START_S);
        if !long_enough || n < 3.0 {
            return None;
        }
        let mut quiet = true;
        let mut mean = [0.0; 3];
        for (k, mean_k) in mean.iter_mut().enumerate() {
            let m = self.sum[k] / n;
            let var = (self.sum_sq[k] / n - m * m).max(0.0);
            quiet &= var < thr * thr;
            *mean_k = m + self.origin[k];
        }
        Some((quiet, mean))
    }
}

/// Streaming per-wheel yaw-rate estimator from the in-plane gyro axes (docs/inplane.md, eqs. I1-I15).
#[derive(Debug, Clone)]
pub struct InPlaneYaw {
    s: InPlaneSettings,
    i_axle: usize,
    sign: f64,
    i1: usize,
    i2: usize,
    t_prev_s: Option<f64>,
    omega_lp_rad_s: f64,
    alpha_rad_s2: f64,
    // phase filter, eq. I7-I9: state (theta, kappa) and covariance
    locked: bool,
    phase_rad: f64,
    kappa: f64,
    p: Matrix2<f64>,
    // accelerometer least squares, eq. I10
    accel_info: [[C64; 2]; 2],
    accel_rhs: [C64; 2],
    accel_bias: C64,
    mount_m: C64,
    accel_var_m2_s4: f64,
    // gyro least squares, eq. I12
    gyro_info: Matrix2<f64>,
    gyro_rhs: [C64; 2],
    bias: C64,
    leak: C64,
    gyro_cov: Matrix2<f64>,
    noise_var_rad2_s2: f64,
    axle_bias_rad_s: f64,
    axle_bias_n: f64,
    still: StillWindow,
    // counters
    samples: u64,
    saturated: u64,
    invalid: u64,
    standstill_samples: u64,
    relocks: u64,
}

/// `sum conj(x_j) x_k` information of the regressor `[1, h]`.
fn accel_outer(h: C64) -> [[C64; 2]; 2] {
    let one = C64::new(1.0, 0.0);
    [[one, h], [h.conj(), h.norm_sqr() * one]]
}

/// Solves the 2x2 Hermitian system `m x = r`.
fn solve_herm2(m: &[[C64; 2]; 2], r: &[C64; 2]) -> Option<[C64; 2]> {
    let det = (m[0][0] * m[1][1] - m[0][1] * m[1][0]).re;
    if !(det.is_finite() && det > 0.0) {
        return None;
    }
    Some([
        (m[1][1] * r[0] - m[0][1] * r[1]) / det,
        (m[0][0] * r[1] - m[1][0] * r[0]) / det,
    ])
}

impl InPlaneYaw {
    /// A fresh estimator (no calibration, phase unlocked).
    pub fn new(settings: InPlaneSettings) -> Result<Self> {
        settings.validate()?;
        let (i_axle, sign) = settings.axle_axis.index_and_sign();
        // (e1, e2, signed axle) right-handed
        let (i1, i2) = if sign > 0.0 {
            ((i_axle + 1) % 3, (i_axle + 2) % 3)
        } else {
            ((i_axle + 2) % 3, (i_axle + 1) % 3)
        };
        let s = settings;
        let zero = C64::new(0.0, 0.0);
        let mut est = Self {
            i_axle,
            sign,
            i1,
            i2,
            t_prev_s: None,
            omega_lp_rad_s: 0.0,
            alpha_rad_s2: 0.0,
            locked: false,
            phase_rad: 0.0,
            kappa: 0.0,
            p: Matrix2::new(PI * PI, 0.0, 0.0, KAPPA_VAR0),
            accel_info: [[zero; 2]; 2],
            accel_rhs: [zero; 2],
            accel_bias: zero,
            mount_m: zero,
            accel_var_m2_s4: s.accel_noise_m_s2 * s.accel_noise_m_s2,
            gyro_info: Matrix2::zeros(),
            gyro_rhs: [zero; 2],
            bias: zero,
            leak: zero,
            gyro_cov: Matrix2::zeros(),
            noise_var_rad2_s2: s.gyro_noise_rad_s * s.gyro_noise_rad_s,
            axle_bias_rad_s: 0.0,
            axle_bias_n: 0.0,
            still: StillWindow::new(),
            samples: 0,
            saturated: 0,
            invalid: 0,
            standstill_samples: 0,
            relocks: 0,
            s,
        };
        est.solve_gyro();
        est.solve_accel();
        Ok(est)
    }

    /// A fresh estimator seeded with a calibration (phase unlocked).
    pub fn with_calibration(settings: InPlaneSettings, cal: &InPlaneCalibration) -> Result<Self> {
        let mut est = Self::new(settings)?;
        est.set_calibration(cal);
        Ok(est)
    }

    /// The calibration learnt so far.
    pub fn calibration(&self) -> InPlaneCalibration {
        InPlaneCalibration {
            gyro_info: self.gyro_info,
            gyro_rhs: self.gyro_rhs,
            accel_info: self.accel_info,
            accel_rhs: self.accel_rhs,
            axle_bias_rad_s: self.axle_bias_rad_s,
            axle_bias_n: self.axle_bias_n,
            kappa: self.kappa,
            kappa_var: self.p[(1, 1)],
            noise_var_rad2_s2: self.noise_var_rad2_s2,
            accel_var_m2_s4: self.accel_var_m2_s4,
        }
    }

    /// Replaces the calibration (bias, leak, mount, axle bias, rate scale, noise levels); phase and time kept.
    pub fn set_calibration(&mut self, cal: &InPlaneCalibration) {
        self.gyro_info = cal.gyro_info;
        self.gyro_rhs = cal.gyro_rhs;
        self.accel_info = cal.accel_info;
        self.accel_rhs = cal.accel_rhs;
        self.axle_bias_rad_s = cal.axle_bias_rad_s;
        self.axle_bias_n = cal.axle_bias_n;
        self.kappa = cal.kappa;
        self.p[(0, 1)] = 0.0;
        self.p[(1, 0)] = 0.0;
        self.p[(1, 1)] = cal.kappa_var;
        self.noise_var_rad2_s2 = cal.noise_var_rad2_s2;
        self.accel_var_m2_s4 = cal.accel_var_m2_s4;
        self.solve_gyro();
        self.solve_accel();
    }

    /// Forgets everything (as new).
    pub fn reset(&mut self) {
        *self = Self::new(self.s.clone()).expect("settings were validated");
    }

    fn to_c(&self, v: [f64; 3]) -> C64 {
        C64::new(v[self.i1], v[self.i2])
    }

    fn to_3(&self, z: C64) -> [f64; 3] {
        let mut v = [0.0; 3];
        v[self.i1] = z.re;
        v[self.i2] = z.im;
        v
    }

    /// Eq. I12 solved with its prior: bias, leak and their covariance (scaled by the noise estimate).
    fn solve_gyro(&mut self) {
        let sn2 = self.s.gyro_noise_rad_s.powi(2);
        let prior = Matrix2::new(
            sn2 / PRIOR_BIAS_RAD_S.powi(2),
            0.0,
            0.0,
            sn2 / PRIOR_LEAK.powi(2),
        );
        let m = self.gyro_info + prior;
        if let Some(inv) = m.try_inverse() {
            let [r0, r1] = self.gyro_rhs;
            self.bias = r0 * inv[(0, 0)] + r1 * inv[(0, 1)];
            self.leak = r0 * inv[(1, 0)] + r1 * inv[(1, 1)];
            self.gyro_cov = inv * self.noise_var_rad2_s2.max(sn2);
        }
    }

    /// Eq. I10 solved with its prior: accelerometer bias and mount offset.
    fn solve_accel(&mut self) {
        let mut m = self.accel_info;
        let s2 = ACCEL_LS_SIGMA_M_S2 * ACCEL_LS_SIGMA_M_S2;
        m[0][0] += s2 / PRIOR_ACCEL_BIAS_M_S2.powi(2);
        m[1][1] += s2 / PRIOR_MOUNT_M.powi(2);
        if let Some([b, p]) = solve_herm2(&m, &self.accel_rhs) {
            self.accel_bias = b;
            self.mount_m = p;
        }
    }

    /// One sample with internal standstill detection.
    pub fn update(
        &mut self,
        t_s: f64,
        gyro_rad_s: [f64; 3],
        accel_m_s2: [f64; 3],
    ) -> InPlaneSample {
        self.update_with_standstill(t_s, gyro_rad_s, accel_m_s2, None)
    }

    /// One sample; `standstill` replaces the internal detection when given (its window is then not fed: a caller
    /// flags every sample or none). A non-finite accelerometer sample
    /// is allowed (the phase is then propagated from the axle rate only); a non-finite time or gyro sample, or
    /// time not increasing, is invalid (NaN output, state kept); a saturated gyro sample gives NaN and is
    /// counted (eq. I14).
    pub fn update_with_standstill(
        &mut self,
        t_s: f64,
        gyro_rad_s: [f64; 3],
        accel_m_s2: [f64; 3],
        standstill: Option<bool>,
    ) -> InPlaneSample {
        self.samples += 1;
        if !t_s.is_finite()
            || !gyro_rad_s.iter().all(|v| v.is_finite())
            || self.t_prev_s.is_some_and(|tp| t_s <= tp)
        {
            self.invalid += 1;
            return InPlaneSample::invalid(false);
        }
        let dt_s = match self.t_prev_s {
            None => 0.0,
            Some(tp) => t_s - tp,
        };
        self.t_prev_s = Some(t_s);
        if dt_s > self.s.max_gap_s {
            self.drop_lock();
            self.still.clear();
        }
        let omega_raw = self.sign * gyro_rad_s[self.i_axle]; // eq. I1

        // eq. I14: saturation. The axle rate of a saturated sample is unknown: the phase is lost.
        let fs = self.s.gyro_full_scale_rad_s;
        if gyro_rad_s.iter().any(|v| v.abs() >= fs) {
            self.saturated += 1;
            if omega_raw.abs() >= fs {
                self.drop_lock();
            } else {
                self.predict_phase(omega_raw - self.axle_bias_rad_s, dt_s);
            }
            self.still.clear();
            return InPlaneSample::invalid(true);
        }

        // eq. I6: angular acceleration from the low-passed axle rate
        if dt_s > 0.0 {
            let prev = self.omega_lp_rad_s;
            self.omega_lp_rad_s += (dt_s / OMEGA_LP_S).min(1.0) * (omega_raw - prev);
            let d = (self.omega_lp_rad_s - prev) / dt_s;
            self.alpha_rad_s2 += (dt_s / ALPHA_LP_S).min(1.0) * (d - self.alpha_rad_s2);
        } else {
            self.omega_lp_rad_s = omega_raw;
            self.alpha_rad_s2 = 0.0;
        }

        // standstill: flagged, or detected on the trailing window: a quiet window, and this sample's axle rate
        // at the window mean and at the known axle bias (the first samples of a wheel starting to roll still sit
        // in a quiet window)
        let is_still = match standstill {
            Some(flag) => flag,
            None => {
                let thr = self.s.standstill_threshold_rad_s;
                let detected = self
                    .still
                    .push(t_s, gyro_rad_s, self.s.standstill_window_s, thr);
                let near_bias =
                    self.axle_bias_n == 0.0 || (omega_raw - self.axle_bias_rad_s).abs() < thr;
                detected.is_some_and(|(quiet, mean)| {
                    let mean_axle = self.sign * mean[self.i_axle];
                    quiet
                        && near_bias
                        && mean_axle.abs() < STANDSTILL_MAX_AXLE_RAD_S
                        && (omega_raw - mean_axle).abs() < thr
                })
            }
        };
        let omega = if is_still {
            self.standstill_samples += 1;
            self.axle_bias_n = (self.axle_bias_n + 1.0).min(AXLE_BIAS_MEMORY);
            self.axle_bias_rad_s += (omega_raw - self.axle_bias_rad_s) / self.axle_bias_n;
            0.0
        } else {
            omega_raw - self.axle_bias_rad_s
        };

        // eqs. I7-I9: phase of up
        self.predict_phase(omega, dt_s);
        let omega_true = omega * (1.0 + self.kappa);
        let alpha = if is_still { 0.0 } else { self.alpha_rad_s2 };
        let h = C64::new(-omega_true * omega_true, alpha); // eq. I4
        let den = C64::new(GRAVITY_M_S2, self.s.rolling_radius_m * alpha); // eq. I3
        let accel_ok = accel_m_s2.iter().all(|v| v.is_finite());
        let a = self.to_c(accel_m_s2);
        if accel_ok {
            self.correct_phase(a, h, den);
        }
        let up = C64::from_polar(1.0, self.phase_rad);

        // eq. I10: accelerometer bias and mount offset from the residual of the gravity / longitudinal term
        let forget = if dt_s > 0.0 {
            (-dt_s / self.s.calibration_time_s).exp()
        } else {
            1.0
        };
        if accel_ok && self.locked {
            let y = a - den * up;
            let resid = y - self.accel_bias - h * self.mount_m;
            let k = (dt_s / ACCEL_AVG_S).min(1.0);
            self.accel_var_m2_s4 +=
                k * ((0.5 * resid.norm_sqr()).max(ACCEL_VAR_FLOOR) - self.accel_var_m2_s4);
            let outer = accel_outer(h);
            let x = [C64::new(1.0, 0.0), h];
            for j in 0..2 {
                for (info, o) in self.accel_info[j].iter_mut().zip(outer[j]) {
                    *info = *info * forget + o;
                }
                self.accel_rhs[j] = self.accel_rhs[j] * forget + x[j].conj() * y;
            }
            self.solve_accel();
        }

        // eq. I11 with the current bias and leak; eq. I12 update; eq. I11 again
        let g = self.to_c(gyro_rad_s);
        let gc = g - self.bias - self.leak * omega;
        let proj = gc * up.conj();
        let q = (self.leak * up.conj()).re; // q of eq. I2
        let rolling = omega.abs() > self.s.min_rolling_rate_rad_s && self.locked;
        if rolling {
            // eq. I13: the component across up carries no yaw: its power is the noise
            let k = (dt_s / NOISE_AVG_S).min(1.0);
            let floor = 0.01 * self.s.gyro_noise_rad_s.powi(2);
            self.noise_var_rad2_s2 += k * (proj.im.powi(2).max(floor) - self.noise_var_rad2_s2);
        }
        self.gyro_info *= forget;
        self.gyro_rhs[0] *= forget;
        self.gyro_rhs[1] *= forget;
        if is_still || rolling {
            // at standstill the yaw rate is zero; rolling, the yaw term of eq. I2 is taken out
            let (y, w) = if is_still {
                (g, STILL_WEIGHT)
            } else {
                (g - (up + self.leak * q) * (proj.re / (1.0 + q * q)), 1.0)
            };
            let w = w / self.s.gyro_noise_rad_s.powi(2);
            self.gyro_info += Matrix2::new(w, w * omega, w * omega, w * omega * omega);
            self.gyro_rhs[0] += y * w;
            self.gyro_rhs[1] += y * (w * omega);
        }
        self.solve_gyro();
        let gc = g - self.bias - self.leak * omega;
        let q = (self.leak * up.conj()).re;
        let yaw_rate_rad_s = (gc * up.conj()).re / (1.0 + q * q).sqrt(); // eq. I11

        // eq. I13: variance
        let x = Vector2::new(1.0, omega);
        let var_cal = (x.transpose() * self.gyro_cov * x)[(0, 0)];
        let var_phase = self.p[(0, 0)].min(PI * PI) * gc.norm_sqr();
        let variance_rad2_s2 = self.noise_var_rad2_s2 + var_cal + var_phase;

        InPlaneSample {
            yaw_rate_rad_s,
            variance_rad2_s2,
            noise_variance_rad2_s2: self.noise_var_rad2_s2,
            axle_rate_rad_s: omega / self.axle_scale(), // eq. I15
            standstill: is_still,
            saturated: false,
        }
    }

    fn drop_lock(&mut self) {
        if self.locked {
            self.relocks += 1;
        }
        self.locked = false;
        self.p[(0, 0)] = PI * PI;
        self.p[(0, 1)] = 0.0;
        self.p[(1, 0)] = 0.0;
    }

    /// Eq. I7: theta <- theta - omega (1 + kappa) dt, covariance propagated.
    fn predict_phase(&mut self, omega: f64, dt_s: f64) {
        if dt_s <= 0.0 {
            return;
        }
        self.phase_rad -= omega * (1.0 + self.kappa) * dt_s;
        self.phase_rad = crate::odometry::wrap_angle(self.phase_rad);
        let f = Matrix2::new(1.0, -omega * dt_s, 0.0, 1.0);
        let q = Matrix2::new(
            self.s.phase_walk_rad2_s * dt_s,
            0.0,
            0.0,
            self.s.scale_walk_1_s * dt_s,
        );
        self.p = f * self.p * f.transpose() + q;
        self.p[(0, 0)] = self.p[(0, 0)].min(PI * PI);
    }

    /// Eqs. I8-I9: the accelerometer's up direction as a phase measurement.
    fn correct_phase(&mut self, a: C64, h: C64, den: C64) {
        let ac = a - self.accel_bias - h * self.mount_m;
        if ac.norm_sqr() == 0.0 {
            return;
        }
        let up_meas = ac / den; // eq. I8
        let r = (self.accel_var_m2_s4 + (ac.norm() - den.norm()).powi(2)) / den.norm_sqr();
        if !self.locked {
            self.phase_rad = up_meas.arg();
            self.p[(0, 0)] = r;
            self.p[(0, 1)] = 0.0;
            self.p[(1, 0)] = 0.0;
            self.locked = true;
            return;
        }
        let e = (up_meas * C64::from_polar(1.0, -self.phase_rad)).arg(); // eq. I9
        let s = self.p[(0, 0)] + r;
        let k = Vector2::new(self.p[(0, 0)] / s, self.p[(1, 0)] / s);
        self.phase_rad = crate::odometry::wrap_angle(self.phase_rad + k[0] * e);
        self.kappa += k[1] * e;
        let row = self.p.row(0).into_owned();
        self.p -= k * row;
        self.p = 0.5 * (self.p + self.p.transpose());
    }

    /// A batch: `t_s` (n), row-major `gyro_xyz` and `accel_xyz` (3n each) into `yaw_rate_rad_s` and
    /// `variance_rad2_s2` (n each); `standstill` (n) optionally overrides the detection. Same code path as
    /// [`InPlaneYaw::update`].
    pub fn process(
        &mut self,
        t_s: &[f64],
        gyro_xyz: &[f64],
        accel_xyz: &[f64],
        standstill: Option<&[bool]>,
        yaw_rate_rad_s: &mut [f64],
        variance_rad2_s2: &mut [f64],
    ) -> Result<()> {
        self.process_full(
            t_s,
            gyro_xyz,
            accel_xyz,
            standstill,
            yaw_rate_rad_s,
            variance_rad2_s2,
            None,
        )
    }

    /// [`InPlaneYaw::process`] that also writes the corrected axle rate (eq. I15) when `axle_rate_rad_s` is given.
    #[allow(clippy::too_many_arguments)]
    pub fn process_full(
        &mut self,
        t_s: &[f64],
        gyro_xyz: &[f64],
        accel_xyz: &[f64],
        standstill: Option<&[bool]>,
        yaw_rate_rad_s: &mut [f64],
        variance_rad2_s2: &mut [f64],
        mut axle_rate_rad_s: Option<&mut [f64]>,
    ) -> Result<()> {
        let n = t_s.len();
        check_rows("gyro_xyz", gyro_xyz, n)?;
        check_rows("accel_xyz", accel_xyz, n)?;
        same_len("t_s, yaw_rate_rad_s", n, yaw_rate_rad_s.len())?;
        same_len("t_s, variance_rad2_s2", n, variance_rad2_s2.len())?;
        if let Some(s) = standstill {
            same_len("t_s, standstill", n, s.len())?;
        }
        if let Some(w) = axle_rate_rad_s.as_deref() {
            same_len("t_s, axle_rate_rad_s", n, w.len())?;
        }
        for i in 0..n {
            let g = [gyro_xyz[3 * i], gyro_xyz[3 * i + 1], gyro_xyz[3 * i + 2]];
            let a = [accel_xyz[3 * i], accel_xyz[3 * i + 1], accel_xyz[3 * i + 2]];
            let out = self.update_with_standstill(t_s[i], g, a, standstill.map(|s| s[i]));
            yaw_rate_rad_s[i] = out.yaw_rate_rad_s;
            variance_rad2_s2[i] = out.variance_rad2_s2;
            if let Some(w) = axle_rate_rad_s.as_deref_mut() {
                w[i] = out.axle_rate_rad_s;
            }
        }
        Ok(())
    }

    /// The settings.
    pub fn settings(&self) -> &InPlaneSettings {
        &self.s
    }

    /// In-plane gyro bias, sensor frame (axle component 0), rad/s.
    pub fn gyro_bias_rad_s(&self) -> [f64; 3] {
        self.to_3(self.bias)
    }

    /// Axle-rate leak into the in-plane axes per rad/s of axle rate, sensor frame (axle component 0): the
    /// in-plane direction of the true axle times tan(tilt) (eq. I5).
    pub fn leak(&self) -> [f64; 3] {
        self.to_3(self.leak)
    }

    /// Tilt of the sensor's axle axis from the true axle, rad (eq. I5).
    pub fn tilt_rad(&self) -> f64 {
        self.leak.norm().atan()
    }

    /// `cos(tilt)`: the sensor's axle axis reads the wheel rate times this (eq. I15).
    pub fn axle_scale(&self) -> f64 {
        1.0 / (1.0 + self.leak.norm_sqr()).sqrt()
    }

    /// The standstill mean of the axle component, rad/s.
    pub fn axle_bias_rad_s(&self) -> f64 {
        self.axle_bias_rad_s
    }

    /// Mount offset from the axle, sensor frame (axle component 0), m (eq. I4).
    pub fn mount_offset_m(&self) -> [f64; 3] {
        self.to_3(self.mount_m)
    }

    /// Distance of the sensor from the axle, m.
    pub fn mount_radius_m(&self) -> f64 {
        self.mount_m.norm()
    }

    /// In-plane accelerometer bias, sensor frame (axle component 0), m/s^2 (eq. I2).
    pub fn accel_bias_m_s2(&self) -> [f64; 3] {
        self.to_3(self.accel_bias)
    }

    /// Roll phase: angle of up in the sensor's in-plane basis (e1, e2), rad (eq. I7).
    pub fn phase_rad(&self) -> f64 {
        self.phase_rad
    }

    /// Its variance, rad^2.
    pub fn phase_variance_rad2(&self) -> f64 {
        self.p[(0, 0)]
    }

    /// kappa: the wheel turns relative to gravity `1 + kappa` times what the bias-corrected axle gyro says
    /// (tilt and gyro scale error; eq. I7).
    pub fn rate_scale_error(&self) -> f64 {
        self.kappa
    }

    /// Standard deviation of one in-plane gyro axis' noise (vibration included), rad/s (eq. I13).
    pub fn noise_rad_s(&self) -> f64 {
        self.noise_var_rad2_s2.sqrt()
    }

    /// Standard deviation of the in-plane accelerometer residual, m/s^2 (eq. I9).
    pub fn accel_noise_m_s2(&self) -> f64 {
        self.accel_var_m2_s4.sqrt()
    }

    /// Whether the phase is locked (an accelerometer sample has been seen since the start or the last gap).
    pub fn locked(&self) -> bool {
        self.locked
    }

    /// Samples fed (all, invalid and saturated included).
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Samples with a gyro axis at or beyond the full scale.
    pub fn saturated_count(&self) -> u64 {
        self.saturated
    }

    /// Samples ignored as invalid (non-finite time or gyro, time not increasing).
    pub fn invalid_count(&self) -> u64 {
        self.invalid
    }

    /// Samples taken as standstill.
    pub fn standstill_samples(&self) -> u64 {
        self.standstill_samples
    }

    /// Times the phase lock was lost (gap, saturated axle rate).
    pub fn relocks(&self) -> u64 {
        self.relocks
    }
}

fn check_rows(name: &str, v: &[f64], n: usize) -> Result<()> {
    if v.len() != 3 * n {
        return Err(Error::Parameter(format!(
            "{name}: must hold 3 values per sample ({} for {n} samples), got {}",
            3 * n,
            v.len()
        )));
    }
    Ok(())
}

/// Offline: two passes of the same streaming code, the second seeded with the calibration the first ended
/// with (so that the start of the drive, before the wheel has rolled, has the tilt leak and mount offset too).
/// Returns the second pass' estimator.
pub fn process_offline(
    settings: &InPlaneSettings,
    t_s: &[f64],
    gyro_xyz: &[f64],
    accel_xyz: &[f64],
    yaw_rate_rad_s: &mut [f64],
    variance_rad2_s2: &mut [f64],
) -> Result<InPlaneYaw> {
    let mut first = InPlaneYaw::new(settings.clone())?;
    first.process(
        t_s,
        gyro_xyz,
        accel_xyz,
        None,
        yaw_rate_rad_s,
        variance_rad2_s2,
    )?;
    let mut second = InPlaneYaw::with_calibration(settings.clone(), &first.calibration())?;
    second.process(
        t_s,
        gyro_xyz,
        accel_xyz,
        None,
        yaw_rate_rad_s,
        variance_rad2_s2,
    )?;
    Ok(second)
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // the tests index several parallel series
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    const FS_HZ: f64 = 200.0;

    /// The truth of a synthetic drive.
    struct Truth {
        yaw_rate_rad_s: Vec<f64>,
        moving: Vec<bool>,
    }

    /// A wheel rolling on a car (model of docs/inplane.md, eqs. I2-I5, in 3-D): 5 s standstill, then speed
    /// varying 1-6 m/s with a standstill every 40 s, yaw rate a sine while moving. The sensor's axle axis is
    /// `axis`; tilt `tilt_deg` towards in-plane angle 40 deg: the true axle is `(sin(tilt) d, cos(tilt))` (in-plane,
    /// axle component), world up turns about it in the true wheel plane and so has an axle component (eq. I2).
    /// Mount `mount_m` at -20 deg (in the true wheel plane), in-plane gyro bias (0.03, -0.02) rad/s,
    /// accelerometer bias (0.1, -0.05) m/s^2, axle bias 0.005 rad/s.
    fn drive(
        axis: AxleAxis,
        duration_s: f64,
        tilt_deg: f64,
        mount_m: f64,
        seed: u64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Truth) {
        let est = InPlaneYaw::new(InPlaneSettings::new(axis)).unwrap();
        let (i_ax, sign, i1, i2) = (est.i_axle, est.sign, est.i1, est.i2);
        let mut rng = Gauss::new(seed);
        let n = (duration_s * FS_HZ) as usize;
        let dt = 1.0 / FS_HZ;
        let (r_roll, tilt) = (0.3, tilt_deg.to_radians());
        let leak_dir = C64::from_polar(1.0, 40f64.to_radians());
        // 3-D vectors as (in-plane, axle component); the true axle and an orthonormal basis of the wheel plane
        let (st, ct) = (tilt.sin(), tilt.cos());
        let axle = (leak_dir * st, ct);
        let (ea, eb) = ((leak_dir * ct, -st), (leak_dir * C64::i(), 0.0));
        let cross = |u: (C64, f64), v: (C64, f64)| -> (C64, f64) {
            let (u, v) = ([u.0.re, u.0.im, u.1], [v.0.re, v.0.im, v.1]);
            (
                C64::new(u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2]),
                u[0] * v[1] - u[1] * v[0],
            )
        };
        let p_ip = C64::from_polar(mount_m, -20f64.to_radians());
        let p = (p_ip, -(p_ip * axle.0.conj()).re / ct); // orthogonal to the true axle
        let tangential = cross(axle, p);
        let (b, beta) = (C64::new(0.03, -0.02), C64::new(0.1, -0.05));
        let speed = |t: f64| -> f64 {
            let tm = t - 5.0;
            if tm < 0.0 || tm.rem_euclid(40.0) > 35.0 {
                0.0
            } else {
                let s = (PI * tm.rem_euclid(40.0) / 35.0).sin();
                s * (3.5 + 2.5 * (tm / 7.0).sin())
            }
        };
        let (mut t_s, mut g, mut a) = (Vec::new(), Vec::new(), Vec::new());
        let mut truth = Truth {
            yaw_rate_rad_s: Vec::new(),
            moving: Vec::new(),
        };
        let mut theta: f64 = 1.0;
        for k in 0..n {
            let t = k as f64 * dt;
            let v = speed(t);
            let w_true = v / r_roll;
            let alpha = (speed(t + 0.5 * dt) - speed(t - 0.5 * dt)) / dt / r_roll;
            let yaw = if v > 0.0 {
                0.25 * (t / 6.0).sin() * v.min(1.0)
            } else {
                0.0
            };
            // up and forward (axle x up) in the true wheel plane
            let up = (ea.0 * theta.cos() + eb.0 * theta.sin(), ea.1 * theta.cos());
            let fwd = cross(axle, up);
            // gyro: wheel rate about the true axle plus yaw rate about up (eqs. I2, I5)
            let gin = b + axle.0 * w_true + up.0 * yaw;
            let g_ax = axle.1 * w_true + up.1 * yaw + 0.005;
            // accelerometer: gravity reaction, longitudinal, centripetal and tangential terms (eqs. I3, I4)
            let ain = up.0 * GRAVITY_M_S2 + fwd.0 * (r_roll * alpha) - p.0 * (w_true * w_true)
                + tangential.0 * alpha
                + beta;
            let mut gs = [0.0; 3];
            let mut acc = [0.0; 3];
            gs[i_ax] = sign * g_ax;
            gs[i1] = gin.re;
            gs[i2] = gin.im;
            acc[i_ax] = 0.3 * rng.normal();
            acc[i1] = ain.re;
            acc[i2] = ain.im;
            for c in 0..3 {
                g.push(gs[c] + 0.005 * rng.normal());
                a.push(acc[c] + 0.3 * rng.normal());
            }
            t_s.push(t);
            truth.yaw_rate_rad_s.push(yaw);
            truth.moving.push(v > 0.0);
            theta -= w_true * dt; // eq. I7
        }
        (t_s, g, a, truth)
    }

    fn run(axis: AxleAxis, tilt_deg: f64, mount_m: f64) -> (InPlaneYaw, Vec<f64>, Vec<f64>, Truth) {
        let (t, g, a, truth) = drive(axis, 160.0, tilt_deg, mount_m, 7);
        let mut est = InPlaneYaw::new(InPlaneSettings::new(axis)).unwrap();
        let (mut y, mut v) = (vec![0.0; t.len()], vec![0.0; t.len()]);
        est.process(&t, &g, &a, None, &mut y, &mut v).unwrap();
        (est, y, v, truth)
    }

    #[test]
    fn converges_on_a_rolling_wheel_with_tilt_bias_and_offset() {
        let (est, y, v, truth) = run(AxleAxis::PlusZ, 4.0, 0.15);
        assert!(
            (est.mount_radius_m() - 0.15).abs() < 0.003,
            "{}",
            est.mount_radius_m()
        );
        let m = est.mount_offset_m();
        let ang = m[1].atan2(m[0]).to_degrees();
        assert!((ang + 20.0).abs() < 2.0, "{ang}");
        assert!(
            (est.tilt_rad().to_degrees() - 4.0).abs() < 0.2,
            "{}",
            est.tilt_rad().to_degrees()
        );
        assert!((est.axle_scale() - 4f64.to_radians().cos()).abs() < 3e-4);
        let b = est.gyro_bias_rad_s();
        assert!(
            (b[0] - 0.03).abs() < 2e-3 && (b[1] + 0.02).abs() < 2e-3 && b[2] == 0.0,
            "{b:?}"
        );
        let ab = est.accel_bias_m_s2();
        assert!(
            (ab[0] - 0.1).abs() < 0.1 && (ab[1] + 0.05).abs() < 0.1,
            "{ab:?}"
        );
        assert!(
            (est.axle_bias_rad_s() - 0.005).abs() < 1e-3,
            "{}",
            est.axle_bias_rad_s()
        );
        // kappa: the wheel turns 1 / cos(tilt) times the axle reading
        assert!((est.rate_scale_error() - (1.0 / 4f64.to_radians().cos() - 1.0)).abs() < 1e-3);
        assert!(est.standstill_samples() > 0 && est.saturated_count() == 0);
        // after the first minute: yaw rate within the noise, heading error small
        let n0 = (60.0 * FS_HZ) as usize;
        let (mut se, mut heading_err) = (0.0, 0.0);
        for i in n0..y.len() {
            let e = y[i] - truth.yaw_rate_rad_s[i];
            se += e * e;
            heading_err += e / FS_HZ;
        }
        let rmse = (se / (y.len() - n0) as f64).sqrt();
        assert!(rmse < 0.012, "rmse {rmse}");
        assert!(heading_err.abs() < 0.5f64.to_radians(), "{heading_err}");
        // the variance: finite, larger at the start (calibration unknown) than at the end
        assert!(v.iter().all(|x| x.is_finite() && *x > 0.0));
        assert!(v[10] > 100.0 * v[v.len() - 1]);
        // normalised errors of the rolling samples: about 1, not tiny or huge
        let (mut z2, mut cnt) = (0.0, 0.0);
        for i in n0..y.len() {
            if truth.moving[i] {
                z2 += (y[i] - truth.yaw_rate_rad_s[i]).powi(2) / v[i];
                cnt += 1.0;
            }
        }
        let nees = z2 / cnt;
        assert!(nees > 0.3 && nees < 3.0, "{nees}");
    }

    #[test]
    fn a_tilted_sensor_gives_the_yaw_rate_at_unit_gain() {
        // Up is orthogonal to the true axle, so it leaves the sensor's plane by up to the tilt: the in-plane
        // projection alone (minus the leak) reads the yaw rate sqrt(1 + q^2) times, 1 + tan^2(tilt) / 4 on average
        // (0.19 % at 5 deg). Eq. I11 projects on up in 3-D.
        for (axis, tilt_deg) in [(AxleAxis::PlusZ, 5.0), (AxleAxis::MinusX, 8.0)] {
            let (_, y, _, truth) = run(axis, tilt_deg, 0.15);
            let n0 = (60.0 * FS_HZ) as usize;
            let (mut yt, mut tt) = (0.0, 0.0);
            for i in n0..y.len() {
                if truth.moving[i] {
                    yt += y[i] * truth.yaw_rate_rad_s[i];
                    tt += truth.yaw_rate_rad_s[i].powi(2);
                }
            }
            let gain_error = yt / tt - 1.0;
            let in_plane_only = f64::to_radians(tilt_deg).tan().powi(2) / 4.0;
            assert!(
                gain_error.abs() < 0.2 * in_plane_only,
                "{axis} {tilt_deg} deg: {gain_error} (in-plane projection: {in_plane_only})"
            );
        }
    }

    #[test]
    fn every_axle_axis_gives_the_same_yaw_rate() {
        let (_, y_ref, _, truth) = run(AxleAxis::PlusZ, 2.0, 0.1);
        for axis in [
            AxleAxis::MinusZ,
            AxleAxis::PlusX,
            AxleAxis::MinusX,
            AxleAxis::PlusY,
            AxleAxis::MinusY,
        ] {
            let (est, y, _, _) = run(axis, 2.0, 0.1);
            assert!((est.mount_radius_m() - 0.1).abs() < 0.003, "{axis}");
            let n0 = (60.0 * FS_HZ) as usize;
            let d: f64 =
                (n0..y.len()).map(|i| (y[i] - y_ref[i]).abs()).sum::<f64>() / (y.len() - n0) as f64;
            let e: f64 = (n0..y.len())
                .map(|i| (y[i] - truth.yaw_rate_rad_s[i]).abs())
                .sum::<f64>()
                / (y.len() - n0) as f64;
            assert!(e < 0.01, "{axis}: {e}");
            assert!(d < 0.01, "{axis}: {d}");
        }
    }

    #[test]
    fn hub_mount_and_untilted_sensor() {
        let (est, _, _, _) = run(AxleAxis::MinusZ, 0.0, 0.0);
        assert!(est.mount_radius_m() < 0.005, "{}", est.mount_radius_m());
        assert!(est.tilt_rad().to_degrees() < 0.2);
    }

    #[test]
    fn saturation_is_flagged_counted_and_does_not_poison_the_state() {
        let (t, mut g, a, _) = drive(AxleAxis::PlusZ, 60.0, 2.0, 0.15, 3);
        let fs = 22.0; // the drive peaks at 20 rad/s
        let mut set = InPlaneSettings::new(AxleAxis::PlusZ);
        set.gyro_full_scale_rad_s = fs;
        let sat: Vec<usize> = (0..t.len()).filter(|i| i % 997 == 500).collect();
        for &i in &sat {
            g[3 * i] = fs; // an in-plane axis at full scale
        }
        g[3 * 3000 + 2] = -2.0 * fs; // the axle at full scale: phase lost
        let mut est = InPlaneYaw::new(set).unwrap();
        let (mut y, mut v) = (vec![0.0; t.len()], vec![0.0; t.len()]);
        est.process(&t, &g, &a, None, &mut y, &mut v).unwrap();
        assert_eq!(est.saturated_count(), sat.len() as u64 + 1);
        for &i in sat.iter().chain([3000].iter()) {
            assert!(y[i].is_nan() && v[i] == f64::INFINITY, "{i}");
        }
        assert_eq!(y.iter().filter(|x| x.is_nan()).count(), sat.len() + 1);
        assert!(est.relocks() >= 1 && est.locked());
        assert!(y[y.len() - 1].is_finite() && est.mount_radius_m() > 0.14);
        let mut one = InPlaneYaw::new(InPlaneSettings::new(AxleAxis::PlusZ)).unwrap();
        let out = one.update(0.0, [40.0, 0.0, 0.0], [0.0, 9.8, 0.0]);
        assert!(out.saturated && out.yaw_rate_rad_s.is_nan() && out.variance_rad2_s2.is_infinite());
    }

    #[test]
    fn nan_empty_and_bad_input_do_not_panic() {
        let mut est = InPlaneYaw::new(InPlaneSettings::new(AxleAxis::PlusZ)).unwrap();
        est.process(&[], &[], &[], None, &mut [], &mut []).unwrap();
        assert_eq!(est.samples(), 0);
        let out = est.update(f64::NAN, [0.0; 3], [0.0, 9.8, 0.0]);
        assert!(out.yaw_rate_rad_s.is_nan() && out.variance_rad2_s2.is_infinite());
        let out = est.update(0.0, [f64::NAN, 0.0, 0.0], [0.0, 9.8, 0.0]);
        assert!(out.yaw_rate_rad_s.is_nan());
        assert_eq!(est.invalid_count(), 2);
        // accelerometer missing: still an output (phase from the axle rate only)
        let out = est.update(0.0, [0.01, 0.0, 0.0], [f64::NAN; 3]);
        assert!(out.yaw_rate_rad_s.is_finite() && !est.locked());
        let out = est.update(0.01, [0.01, 0.0, 0.0], [0.0, 9.8, 0.0]);
        assert!(out.yaw_rate_rad_s.is_finite() && est.locked());
        // time not increasing, infinities, zero accel
        assert!(est.update(0.01, [0.0; 3], [0.0; 3]).yaw_rate_rad_s.is_nan());
        let out = est.update(0.02, [0.0; 3], [0.0; 3]);
        assert!(out.yaw_rate_rad_s.is_finite());
        let out = est.update(0.03, [0.0; 3], [f64::INFINITY, 0.0, 0.0]);
        assert!(out.yaw_rate_rad_s.is_finite());
        let out = est.update(1e6, [0.0, 0.0, 1.0], [0.0, 9.8, 0.0]); // long gap: relock
        assert!(out.yaw_rate_rad_s.is_finite() && est.relocks() == 1);
        for x in [est.mount_radius_m(), est.tilt_rad(), est.phase_rad()] {
            assert!(x.is_finite());
        }
        // batch shape errors
        let mut y = [0.0; 2];
        let mut v = [0.0; 2];
        assert!(est
            .process(&[1.0, 2.0], &[0.0; 5], &[0.0; 6], None, &mut y, &mut v)
            .unwrap_err()
            .to_string()
            .contains("gyro_xyz"));
        assert!(est
            .process(
                &[1.0, 2.0],
                &[0.0; 6],
                &[0.0; 6],
                Some(&[true]),
                &mut y,
                &mut v
            )
            .is_err());
        assert!(est
            .process(&[1.0, 2.0], &[0.0; 6], &[0.0; 6], None, &mut y[..1], &mut v)
            .is_err());
    }

    #[test]
    fn invalid_settings_are_refused() {
        let mut s = InPlaneSettings::new(AxleAxis::PlusZ);
        s.rolling_radius_m = 0.0;
        assert!(InPlaneYaw::new(s)
            .unwrap_err()
            .to_string()
            .contains("rolling_radius_m"));
        let mut s = InPlaneSettings::new(AxleAxis::PlusZ);
        s.gyro_full_scale_rad_s = f64::NAN;
        assert!(InPlaneYaw::new(s).is_err());
        let mut s = InPlaneSettings::new(AxleAxis::PlusZ);
        s.max_gap_s = -1.0;
        assert!(InPlaneYaw::new(s).is_err());
    }

    #[test]
    fn batch_equals_streaming_and_offline_seeds_the_start() {
        let (t, g, a, truth) = drive(AxleAxis::MinusY, 100.0, 5.0, 0.15, 11);
        let set = InPlaneSettings::new(AxleAxis::MinusY);
        let n = t.len();
        let mut batch = InPlaneYaw::new(set.clone()).unwrap();
        let (mut y, mut v) = (vec![0.0; n], vec![0.0; n]);
        let mut w = vec![0.0; n];
        batch
            .process_full(&t, &g, &a, None, &mut y, &mut v, Some(&mut w))
            .unwrap();
        let mut stream = InPlaneYaw::new(set.clone()).unwrap();
        for i in 0..n {
            let out = stream.update(
                t[i],
                [g[3 * i], g[3 * i + 1], g[3 * i + 2]],
                [a[3 * i], a[3 * i + 1], a[3 * i + 2]],
            );
            assert_eq!(out.yaw_rate_rad_s.to_bits(), y[i].to_bits());
            assert_eq!(out.variance_rad2_s2.to_bits(), v[i].to_bits());
            assert_eq!(out.axle_rate_rad_s.to_bits(), w[i].to_bits());
        }
        // corrected axle rate: the true wheel rate (bias and tilt removed)
        let i = n - 1000;
        assert!(truth.moving[i]);
        let w_true = -g[3 * i + 1] - 0.005;
        assert!((w[i] - w_true / 5f64.to_radians().cos()).abs() < 0.02);
        // offline: the first rolling seconds (before the leak is learnt online) are better
        let (mut yo, mut vo) = (vec![0.0; n], vec![0.0; n]);
        let off = process_offline(&set, &t, &g, &a, &mut yo, &mut vo).unwrap();
        assert!((off.tilt_rad().to_degrees() - 5.0).abs() < 0.2);
        let err = |y: &[f64]| -> f64 {
            (5 * FS_HZ as usize..15 * FS_HZ as usize)
                .map(|i| (y[i] - truth.yaw_rate_rad_s[i]).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        assert!(err(&yo) < 0.5 * err(&y), "{} {}", err(&yo), err(&y));
        // an external standstill flag is honoured
        let mut flagged = InPlaneYaw::new(set).unwrap();
        let still = vec![false; n];
        flagged
            .process(&t, &g, &a, Some(&still), &mut y, &mut v)
            .unwrap();
        assert_eq!(flagged.standstill_samples(), 0);
    }
}
