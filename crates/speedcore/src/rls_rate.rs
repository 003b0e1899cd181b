//! Recursive least squares with forgetting factor for the axle rate (paper section III-B-2, eqs. 13-14).
//!
//! # Equations (implemented verbatim)
//! ```text
//!     P_{n+1} = (P_n - P_n x^T x P_n / (lambda + x P_n x^T)) / lambda          (eq. 14)
//!     beta_{n+1} = beta_n + P_{n+1} x^T (y_{n+1} - x beta_n)                  (eq. 13)
//! ```
//! with `x = x_{n+1}` a row vector, `y_n` the axle gyro sample, `lambda` the forgetting factor. (`P_{n+1} x^T` is
//! computed as `P_n x^T / (lambda + x P_n x^T)`, which is the same vector.)
//!
//! # Interpretation of the regressor `x_n = [n, yhat_{n-1} - y_n]`
//! Read literally, the second element contains the very sample being fitted: the least-squares problem is then
//! degenerate (`beta_2 = -1` with `beta_1 n = yhat_{n-1}` "explains" every `y_n` exactly) and the estimate
//! wanders. We simulated it (1660 Hz, lambda = 0.99 and 0.999, constant 10 rad/s plus noise): the literal filter
//! is biased by 0.07-0.6 rad/s and `beta_2` drifts between -0.9 and 0.8, whatever the readout. Our reading, which
//! keeps eqs. 13-14 as printed:
//! - `yhat_{n-1} - y_n` is the (negated) a-priori prediction error: it is the innovation `y_{n+1} - x beta_n` of
//!   eq. 13, not a regressor. The regressor is `x_n = [tau_n, 1]`: a *local linear model in time* of the measured
//!   rate, `y ~ beta_1 tau + beta_2`, fitted over the exponential window of `lambda` (memory `1 / (1 - lambda)`
//!   samples). `beta_1` is the slope (rate change per window), `beta_2` the level at the time origin, and the
//!   model-predicted value is `yhat_n = x_n beta_{n+1}` (a-posteriori, at the current sample).
//! - The bias: the RLS is started at standstill, where the measured rate *is* the bias, so `beta` is initialised to
//!   `[0, b_static]` (zero slope, level = static bias). The model-predicted rate is corrected by the bias,
//!   `omega_n = yhat_n - b`. While the wheel turns, rate and bias cannot be told apart from one gyro (the KF of
//!   eqs. 4-12 has the same rank-1 observability), so `b` is the static estimate, replaced by
//!   [`RlsRate::set_bias`] at each standstill; the returned bias is that value.
//! - `n`: a raw sample index grows without bound (`n^2` in `x^T x` reaches 1e18 in a week at 1660 Hz and ruins
//!   the conditioning of `P`). We use `tau_n = (n - n_0) / W` with `W = round(1 / (1 - lambda))` (capped to
//!   1..65536) and move the origin `n_0` forward by `W` samples every `W` samples, so `tau` stays in `[0, 1)`. The
//!   move is an exact reparametrisation of the same model (`beta_2 += beta_1 dtau`, `P <- M P M^T`,
//!   `M = [[1, 0], [dtau, 1]]`): the estimates equal those of the unscaled regressor up to rounding.
//!
//! # Guards
//! - Symmetry: `P` is stored as its three distinct entries and updated with the symmetric form of eq. 14, so it
//!   is symmetric by construction.
//! - Wind-up: if `tr P` exceeds `TRACE_MAX_FACTOR * 2 p0` (no excitation while forgetting), `P` is scaled back to
//!   that trace; if `P` stops being positive definite (rounding), it is reset to `p0 I`. Both are counted.
//! - Non-finite samples are ignored (state and time index held).
//!
//! With `lambda = 0.999` at 1660 Hz the memory is 0.6 s: smooth but slow for vehicle dynamics; `lambda = 0.99`
//! (60 ms) tracks braking and cornering far better (see the tests).
use crate::error::{Error, Result};
use crate::noise::{finite, positive, same_len};

/// `tr P` is bounded by `TRACE_MAX_FACTOR * 2 p0`.
pub const TRACE_MAX_FACTOR: f64 = 1e6;
/// Largest number of samples between two moves of the time origin.
pub const MAX_WINDOW: u32 = 65536;

/// RLS tracker of one axle rate (eqs. 13-14).
#[derive(Debug, Clone)]
pub struct RlsRate {
    lambda: f64,
    inv_lambda: f64,
    p0: f64,
    trace_max: f64,
    window: u32,
    scale: f64,
    beta: [f64; 2],
    p11: f64,
    p12: f64,
    p22: f64,
    n: u32,
    bias: f64,
    covariance_guards: u64,
}

impl RlsRate {
    /// A tracker with forgetting factor `forgetting` in (0, 1], started at standstill with static bias
    /// `initial_bias_rad_s`, and initial covariance `p0 I` (p0 > 0).
    pub fn new(forgetting: f64, initial_bias_rad_s: f64, p0: f64) -> Result<Self> {
        let lambda = finite("forgetting", forgetting)?;
        if !(lambda > 0.0 && lambda <= 1.0) {
            return Err(Error::Parameter(format!(
                "forgetting: must be in (0, 1], got {lambda}"
            )));
        }
        let bias = finite("initial_bias_rad_s", initial_bias_rad_s)?;
        let p0 = positive("p0", p0)?;
        let window = if lambda < 1.0 {
            (1.0 / (1.0 - lambda)).round().clamp(1.0, MAX_WINDOW as f64) as u32
        } else {
            MAX_WINDOW
        };
        Ok(Self {
            lambda,
            inv_lambda: 1.0 / lambda,
            p0,
            trace_max: TRACE_MAX_FACTOR * 2.0 * p0,
            window,
            scale: 1.0 / window as f64,
            beta: [0.0, bias],
            p11: p0,
            p12: 0.0,
            p22: p0,
            n: 0,
            bias,
            covariance_guards: 0,
        })
    }

    /// One axle-gyro sample (rad/s); returns `(omega_rad_s, bias_rad_s)`.
    #[inline]
    pub fn update(&mut self, y: f64) -> (f64, f64) {
        if y.is_finite() {
            let yhat = self.step(y);
            (yhat - self.bias, self.bias)
        } else {
            (self.predicted() - self.bias, self.bias)
        }
    }

    /// A batch; writes omega and bias after each sample. The three slices must have the same length.
    pub fn process(
        &mut self,
        z_rad_s: &[f64],
        omega_rad_s: &mut [f64],
        bias_rad_s: &mut [f64],
    ) -> Result<()> {
        same_len("z_rad_s, omega_rad_s", z_rad_s.len(), omega_rad_s.len())?;
        same_len("z_rad_s, bias_rad_s", z_rad_s.len(), bias_rad_s.len())?;
        let bias = self.bias;
        let mut yhat = self.predicted();
        for ((&y, w), b) in z_rad_s
            .iter()
            .zip(omega_rad_s.iter_mut())
            .zip(bias_rad_s.iter_mut())
        {
            if y.is_finite() {
                yhat = self.step(y);
            }
            *w = yhat - bias;
            *b = bias;
        }
        Ok(())
    }

    /// Eqs. 13-14 for one sample; returns the a-posteriori model value `yhat_n = x_n beta_{n+1}`.
    #[inline(always)]
    fn step(&mut self, y: f64) -> f64 {
        let tau = self.n as f64 * self.scale;
        // eq. 14 with x = [tau, 1]
        let px1 = self.p11 * tau + self.p12;
        let px2 = self.p12 * tau + self.p22;
        let denom = self.lambda + tau * px1 + px2;
        let inv = 1.0 / denom;
        let (g1, g2) = (px1 * inv, px2 * inv); // = P_{n+1} x^T
        self.p11 = (self.p11 - px1 * g1) * self.inv_lambda;
        self.p12 = (self.p12 - px1 * g2) * self.inv_lambda;
        self.p22 = (self.p22 - px2 * g2) * self.inv_lambda;
        // eq. 13
        let e = y - (self.beta[0] * tau + self.beta[1]);
        self.beta[0] += g1 * e;
        self.beta[1] += g2 * e;
        let yhat = self.beta[0] * tau + self.beta[1];
        self.n += 1;
        if self.n >= self.window {
            self.move_origin();
        }
        // wind-up and definiteness guards
        let trace = self.p11 + self.p22;
        if !(trace <= self.trace_max && self.p11 > 0.0 && self.p11 * self.p22 > self.p12 * self.p12)
        {
            self.guard_covariance(trace);
        }
        yhat
    }

    #[cold]
    fn guard_covariance(&mut self, trace: f64) {
        self.covariance_guards += 1;
        let positive_definite =
            self.p11 > 0.0 && self.p22 > 0.0 && self.p11 * self.p22 > self.p12 * self.p12;
        if positive_definite && trace.is_finite() {
            let s = self.trace_max / trace;
            self.p11 *= s;
            self.p12 *= s;
            self.p22 *= s;
        } else {
            self.p11 = self.p0;
            self.p12 = 0.0;
            self.p22 = self.p0;
        }
    }

    /// Moves the time origin forward to the current sample: exact reparametrisation of the local line.
    #[cold]
    fn move_origin(&mut self) {
        let d = self.n as f64 * self.scale;
        self.beta[1] += self.beta[0] * d;
        // P <- M P M^T with M = [[1, 0], [d, 1]]
        let p12 = self.p12 + d * self.p11;
        self.p22 += d * (2.0 * self.p12 + d * self.p11);
        self.p12 = p12;
        self.n = 0;
    }

    /// The model value at the last processed sample, which sits at `tau = (n - 1) / W` (also right after a move
    /// of the origin, where `n = 0`; before the first sample this is the initial level).
    fn predicted(&self) -> f64 {
        let tau = (self.n as f64 - 1.0) * self.scale;
        self.beta[0] * tau + self.beta[1]
    }

    /// Replaces the static bias (e.g. from a new standstill [`crate::bias_init::BiasInit`]).
    pub fn set_bias(&mut self, bias_rad_s: f64) -> Result<()> {
        self.bias = finite("bias_rad_s", bias_rad_s)?;
        Ok(())
    }

    /// Current `(omega_rad_s, bias_rad_s)`.
    pub fn state(&self) -> (f64, f64) {
        (self.predicted() - self.bias, self.bias)
    }

    /// Forgetting factor lambda.
    pub fn forgetting(&self) -> f64 {
        self.lambda
    }

    /// The window `W` (samples per unit of `tau`, and between moves of the time origin).
    pub fn window(&self) -> u32 {
        self.window
    }

    /// `beta = [slope per window, level at the time origin]` and the index of the next sample from the origin.
    pub fn parameters(&self) -> ([f64; 2], u32) {
        (self.beta, self.n)
    }

    /// `P` as `[p11, p12, p22]`.
    pub fn covariance(&self) -> [f64; 3] {
        [self.p11, self.p12, self.p22]
    }

    /// How often the wind-up / definiteness guard has acted.
    pub fn covariance_guards(&self) -> u64 {
        self.covariance_guards
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    /// Eqs. 13-14 with the unscaled regressor [n / W, 1] (no origin moves), full 2x2 P.
    fn reference(lambda: f64, b0: f64, p0: f64, w: f64, y: &[f64]) -> Vec<f64> {
        let mut beta = [0.0, b0];
        let mut p = [[p0, 0.0], [0.0, p0]];
        let mut out = Vec::with_capacity(y.len());
        for (n, &yn) in y.iter().enumerate() {
            let x = [n as f64 / w, 1.0];
            let px = [
                p[0][0] * x[0] + p[0][1] * x[1],
                p[1][0] * x[0] + p[1][1] * x[1],
            ];
            let d = lambda + x[0] * px[0] + x[1] * px[1];
            for i in 0..2 {
                for j in 0..2 {
                    p[i][j] = (p[i][j] - px[i] * px[j] / d) / lambda;
                }
            }
            let e = yn - (x[0] * beta[0] + x[1] * beta[1]);
            let g = [
                p[0][0] * x[0] + p[0][1] * x[1],
                p[1][0] * x[0] + p[1][1] * x[1],
            ];
            beta[0] += g[0] * e;
            beta[1] += g[1] * e;
            out.push(x[0] * beta[0] + x[1] * beta[1]);
        }
        out
    }

    fn signal(n: usize, fs: f64, bias: f64, sigma: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = Gauss::new(seed);
        let omega: Vec<f64> = (0..n)
            .map(|i| {
                let t = i as f64 / fs;
                // accelerate to 30 rad/s, cruise with a 1 Hz wobble, brake
                let base = if t < 2.0 {
                    0.0
                } else if t < 6.0 {
                    7.5 * (t - 2.0)
                } else if t < 10.0 {
                    30.0
                } else {
                    (30.0 - 10.0 * (t - 10.0)).max(0.0)
                };
                base + (std::f64::consts::TAU * t).sin()
                    * if (6.0..10.0).contains(&t) { 1.0 } else { 0.0 }
            })
            .collect();
        let z = omega
            .iter()
            .map(|w| w + bias + sigma * rng.normal())
            .collect();
        (omega, z)
    }

    #[test]
    fn matches_the_unscaled_reference_implementation() {
        let (_, z) = signal(20_000, 1660.0, 0.02, 0.005, 1);
        let mut rls = RlsRate::new(0.999, 0.02, 1.0).unwrap();
        let (mut w, mut b) = (vec![0.0; z.len()], vec![0.0; z.len()]);
        rls.process(&z, &mut w, &mut b).unwrap();
        let r = reference(0.999, 0.02, 1.0, 1000.0, &z);
        let worst = w
            .iter()
            .zip(&r)
            .map(|(w, r)| (w + 0.02 - r).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-8, "{worst}");
        assert_eq!(rls.covariance_guards(), 0);
    }

    #[test]
    fn tracks_a_wheel_rate_with_noise_and_bias() {
        let fs = 1660.0;
        let bias = 0.03;
        let (omega, z) = signal((18.0 * fs) as usize, fs, bias, 0.005, 2);
        // lambda = 0.999 (0.6 s memory) cannot follow the 1 Hz wobble and the 10 rad/s^2 braking: ~1 rad/s rms
        for (lambda, tol, tail_tol) in [(0.99, 0.1, 0.002), (0.999, 1.5, 0.05)] {
            let mut rls = RlsRate::new(lambda, bias, 1.0).unwrap();
            let (mut w, mut b) = (vec![0.0; z.len()], vec![0.0; z.len()]);
            rls.process(&z, &mut w, &mut b).unwrap();
            let rms = (w
                .iter()
                .zip(&omega)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                / z.len() as f64)
                .sqrt();
            assert!(rms < tol, "lambda {lambda}: rms {rms}");
            // at standstill at the end the estimate settles (slowly for 0.999) and is less noisy than the gyro
            let tail = &w[w.len() - 1000..];
            let mean = tail.iter().sum::<f64>() / 1000.0;
            let sd = (tail.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 1000.0).sqrt();
            assert!(
                mean.abs() < tail_tol && sd < 0.005,
                "lambda {lambda}: mean {mean} sd {sd}"
            );
            assert!(b.iter().all(|&v| v == bias));
        }
    }

    #[test]
    fn update_equals_process_and_nan_is_held() {
        let (_, z) = signal(5000, 1660.0, 0.0, 0.01, 3);
        let mut a = RlsRate::new(0.995, 0.0, 2.0).unwrap();
        let mut b = a.clone();
        let (mut w, mut bb) = (vec![0.0; z.len()], vec![0.0; z.len()]);
        a.process(&z, &mut w, &mut bb).unwrap();
        for (i, &zi) in z.iter().enumerate() {
            assert_eq!(b.update(zi).0, w[i]);
        }
        let before = b.state();
        assert_eq!(b.update(f64::NAN), before);
        assert_eq!(b.parameters(), a.parameters());
        b.set_bias(0.5).unwrap();
        assert_eq!(b.state().1, 0.5);
        assert!((b.state().0 - (before.0 - 0.5)).abs() < 1e-12);
    }

    #[test]
    fn covariance_stays_bounded_and_symmetric_without_forgetting_and_with_strong_forgetting() {
        for lambda in [1.0, 0.999, 0.5] {
            let mut rls = RlsRate::new(lambda, 0.0, 1.0).unwrap();
            for i in 0..300_000 {
                rls.update((i % 7) as f64);
            }
            let [p11, p12, p22] = rls.covariance();
            assert!(
                p11 > 0.0 && p22 > 0.0 && p11 * p22 > p12 * p12,
                "lambda {lambda}: {p11} {p12} {p22}"
            );
            assert!(p11 + p22 <= TRACE_MAX_FACTOR * 2.0);
        }
    }

    #[test]
    fn wind_up_guard_acts() {
        // p0 tiny relative to the regressor: P grows with 1/lambda^n until the trace bound
        let mut rls = RlsRate::new(0.5, 0.0, 1e-12).unwrap();
        for _ in 0..200 {
            rls.update(1.0);
        }
        let [p11, _, p22] = rls.covariance();
        assert!(p11 + p22 <= 2e-6 * 1.000001, "{}", p11 + p22);
    }

    #[test]
    fn invalid_parameters() {
        for bad in [0.0, -0.1, 1.5, f64::NAN] {
            let e = RlsRate::new(bad, 0.0, 1.0).unwrap_err();
            assert!(e.to_string().contains("forgetting"), "{e}");
        }
        assert!(RlsRate::new(0.99, f64::INFINITY, 1.0)
            .unwrap_err()
            .to_string()
            .contains("initial_bias"));
        assert!(RlsRate::new(0.99, 0.0, 0.0)
            .unwrap_err()
            .to_string()
            .contains("p0"));
        assert!(RlsRate::new(0.99, 0.0, 1.0)
            .unwrap()
            .set_bias(f64::NAN)
            .is_err());
        assert_eq!(RlsRate::new(0.999, 0.0, 1.0).unwrap().window(), 1000);
        assert_eq!(RlsRate::new(1.0, 0.0, 1.0).unwrap().window(), MAX_WINDOW);
    }
}
