//! Static gyro bias initialisation (paper section III-A, eqs. 1-3, after Lakshminarayan & Rao).
//!
//! # Model
//! Eq. 1: `G_k = omega + b + eps_k`, 3-axis, `eps_k ~ N(0, Sigma)` white, `Sigma = sigma^2 I` with `sigma^2` the
//! per-sample white variance of [`GyroNoise`]. The state is the 3-vector bias `b`, a random walk (F = I,
//! Q = q_b I from [`GyroNoise::bias_walk_variance_rad2_s2`]). The filter is run while the wheel is still, so
//! `omega = 0` (the Earth rate, <= 0.004 deg/s, is absorbed into `b`; that is what the wheel filters want).
//!
//! # The pseudo-measurement of eqs. 2-3, worked out
//! With `omega = 0` the quantity `h_k(b) = |G_k - b|^2 = |eps_k|^2` has a known distribution:
//! `E[|eps|^2] = tr Sigma` and, for Gaussian noise, `Var[|eps|^2] = 2 tr(Sigma^2)`. So the scalar
//! pseudo-measurement is
//!
//! ```text
//!     y_k := tr Sigma  =  |G_k - b|^2 + v_k,      v_k = tr Sigma - |eps_k|^2,  E v = 0
//! ```
//!
//! Linearised about the prior estimate `b^-`: `|G_k - b|^2 ~ |G_k - b^-|^2 - 2 (G_k - b^-)^T (b - b^-)`.
//! The EKF update is then, with eq. 2 `H_k = 2 (G_k - b^-)^T` (sign folded into the innovation),
//!
//! ```text
//!     nu_k = |G_k - b^-|^2 - tr Sigma                         (innovation, pointing along +H_k)
//!     R_k  = 4 (G_k - b^-)^T Sigma (G_k - b^-) + 2 tr(Sigma^2)  (eq. 3)
//!     S_k  = H_k P H_k^T + R_k,  K_k = P H_k^T / S_k,  b^+ = b^- + K_k nu_k
//!     P^+  = (I - K_k H_k) P (I - K_k H_k)^T + K_k R_k K_k^T    (Joseph form)
//! ```
//!
//! Eq. 3 is `Var |x + eps|^2 = 4 x^T Sigma x + 2 tr(Sigma^2)` for a fixed rate `x`, evaluated at the measured
//! `x = G_k - b^-` (Lakshminarayan & Rao use a known nonzero rate magnitude; at standstill the first term is a
//! conservative allowance).
//!
//! # Why the pseudo-measurement alone is not enough, and what we combine it with
//! Measured on seeded synthetic standstill data at LSM6DS33 noise (0.285 deg/s per sample at 1660 Hz), 400 runs
//! of 10 s: the pure eqs. 2-3 filter (guarded as below) ends with an RMS error of 0.014 deg/s per axis (only
//! ~15 % of runs within 0.01 deg/s on all three axes), against 0.0022 deg/s for the optimal estimate. Two reasons:
//! 1. `R_k` recomputed from the same sample is correlated with the innovation (small `|G_k - b|` means both a
//!    negative innovation and a small `R_k`, i.e. a large weight). The expected correction per step is only
//!    ~0.35 of what the filter's `P` assumes (Monte-Carlo: 0.355), and a stochastic-approximation recursion with
//!    gain coefficient below 1/2 converges like `k^-0.35` instead of `k^-0.5`.
//! 2. Even with `R_k` replaced by its expectation, `|G - b|^2` is one scalar per 3-vector sample and carries
//!    the bias only through the cross term `2 eps^T e`: the error variance is 3.5x that of the sample mean
//!    (0.0042 deg/s at 10 s), i.e. within 0.01 deg/s on all three axes only ~95 % of the time.
//!
//! So the default filter uses what eq. 1 gives directly at standstill: the linear vector measurement
//! `G_k = b + eps_k` (H = I, R = Sigma), the optimal (recursive-mean) update, *followed* by the eqs. 2-3
//! pseudo-measurement update. The pseudo-measurement noise is uncorrelated with `eps` (odd Gaussian moments
//! vanish), but it is a function of the same sample, so it adds no real information: the combination is within
//! 4 % of the optimal error (0.0022 deg/s RMS at 10 s) and its `P` is ~10 % optimistic (in standard
//! deviation). [`BiasInit::pseudo_only`] runs the paper's filter alone, for comparison.
//!
//! # Guards
//! - Without an initial bias the prior is `b = 0` with a standard deviation of 30 deg/s per axis (above the
//!   zero-rate level of both MinIMU-9 gyros), with one 1 deg/s per axis around a given initial bias.
//! - The first [`WARMUP_SAMPLES`] samples use the linear update only (also in pseudo-only mode): the quadratic
//!   pseudo-measurement is only valid once `|b - b^-|` is well below `sigma`.
//! - Non-finite samples are ignored (the state is held, `count` does not advance).
use nalgebra::{Matrix3, Vector3};

use crate::error::Result;
use crate::noise::{finite, positive, GyroNoise};

/// Samples that use the linear standstill update only, before the pseudo-measurement starts.
pub const WARMUP_SAMPLES: u64 = 32;
/// Prior standard deviation of the bias per axis when no initial bias is given, deg/s.
pub const UNKNOWN_BIAS_PRIOR_DPS: f64 = 30.0;
/// Prior standard deviation of the bias per axis around a given initial bias, deg/s.
pub const GIVEN_BIAS_PRIOR_DPS: f64 = 1.0;

/// Kalman filter of the 3-axis gyro bias at standstill (eqs. 1-3).
#[derive(Debug, Clone)]
pub struct BiasInit {
    sigma: Matrix3<f64>,
    tr_sigma: f64,
    tr_sigma2: f64,
    q_bias: f64,
    pseudo_only: bool,
    b0: Vector3<f64>,
    p0: Matrix3<f64>,
    b: Vector3<f64>,
    p: Matrix3<f64>,
    count: u64,
}

impl BiasInit {
    /// The default (combined) filter for a gyro with `noise` sampled at `sample_rate_hz`, optionally starting
    /// from `initial_bias_rad_s`.
    pub fn new(
        noise: &GyroNoise,
        sample_rate_hz: f64,
        initial_bias_rad_s: Option<[f64; 3]>,
    ) -> Result<Self> {
        let fs = positive("sample_rate_hz", sample_rate_hz)?;
        let sigma2 = noise.white_variance_rad2_s2(fs)?;
        let q_bias = noise.bias_walk_variance_rad2_s2(fs)?;
        let (b0, prior_dps) = match initial_bias_rad_s {
            Some(b) => {
                for (i, v) in b.iter().enumerate() {
                    finite(&format!("initial_bias_rad_s[{i}]"), *v)?;
                }
                (Vector3::from(b), GIVEN_BIAS_PRIOR_DPS)
            }
            None => (Vector3::zeros(), UNKNOWN_BIAS_PRIOR_DPS),
        };
        let sigma = Matrix3::identity() * sigma2;
        let p0 = Matrix3::identity() * prior_dps.to_radians().powi(2);
        Ok(Self {
            sigma,
            tr_sigma: sigma.trace(),
            tr_sigma2: (sigma * sigma).trace(),
            q_bias,
            pseudo_only: false,
            b0,
            p0,
            b: b0,
            p: p0,
            count: 0,
        })
    }

    /// The same filter without the linear standstill update after the warm-up: the paper's eqs. 2-3 alone.
    pub fn pseudo_only(mut self) -> Self {
        self.pseudo_only = true;
        self
    }

    /// Whether this filter runs the pseudo-measurement alone (after the warm-up).
    pub fn is_pseudo_only(&self) -> bool {
        self.pseudo_only
    }

    /// One 3-axis sample (rad/s), taken at standstill.
    pub fn update(&mut self, gyro_rad_s: [f64; 3]) {
        if !gyro_rad_s.iter().all(|v| v.is_finite()) {
            return;
        }
        let g = Vector3::from(gyro_rad_s);
        // Time update: F = I, Q = q_b I (bias random walk).
        self.p += Matrix3::identity() * self.q_bias;
        if !self.pseudo_only || self.count < WARMUP_SAMPLES {
            self.linear_update(&g);
        }
        if self.count >= WARMUP_SAMPLES {
            self.pseudo_update(&g);
        }
        self.count += 1;
    }

    /// Eq. 1 with omega = 0 as a direct measurement: z = G_k, H = I, R = Sigma (Joseph form).
    fn linear_update(&mut self, g: &Vector3<f64>) {
        let s = self.p + self.sigma;
        let Some(s_inv) = s.try_inverse() else { return };
        let k = self.p * s_inv;
        self.b += k * (g - self.b);
        let a = Matrix3::identity() - k;
        self.p = a * self.p * a.transpose() + k * self.sigma * k.transpose();
        self.p = (self.p + self.p.transpose()) * 0.5;
    }

    /// Eqs. 2-3: the scalar pseudo-measurement |G_k - b|^2 = tr Sigma (Joseph form).
    fn pseudo_update(&mut self, g: &Vector3<f64>) {
        let d = g - self.b;
        let h = d.transpose() * 2.0; // eq. 2: H_k = 2 (G_k - b)^T
        let r = 4.0 * (d.transpose() * self.sigma * d)[0] + 2.0 * self.tr_sigma2; // eq. 3
        let pht = self.p * h.transpose();
        let s = (h * pht)[0] + r;
        if s.is_nan() || s <= 0.0 {
            return;
        }
        let k = pht / s;
        let innovation = d.norm_squared() - self.tr_sigma;
        self.b += k * innovation;
        let a = Matrix3::identity() - k * h;
        self.p = a * self.p * a.transpose() + k * k.transpose() * r;
        self.p = (self.p + self.p.transpose()) * 0.5;
    }

    /// A batch of samples, `gyro_xyz` row-major (x, y, z per sample); writes the bias estimate after each sample
    /// into `bias_xyz` (same layout and length).
    pub fn process(&mut self, gyro_xyz: &[f64], bias_xyz: &mut [f64]) -> Result<()> {
        crate::noise::same_len("gyro_xyz, bias_xyz", gyro_xyz.len(), bias_xyz.len())?;
        if gyro_xyz.len() % 3 != 0 {
            return Err(crate::Error::Parameter(format!(
                "gyro_xyz: length must be a multiple of 3, got {}",
                gyro_xyz.len()
            )));
        }
        for (g, out) in gyro_xyz.chunks_exact(3).zip(bias_xyz.chunks_exact_mut(3)) {
            self.update([g[0], g[1], g[2]]);
            out.copy_from_slice(self.b.as_slice());
        }
        Ok(())
    }

    /// Current bias estimate, rad/s.
    pub fn bias_rad_s(&self) -> [f64; 3] {
        self.b.into()
    }

    /// Current error covariance of the bias, (rad/s)^2, row-major.
    pub fn covariance(&self) -> [[f64; 3]; 3] {
        let p = &self.p;
        [
            [p[(0, 0)], p[(0, 1)], p[(0, 2)]],
            [p[(1, 0)], p[(1, 1)], p[(1, 2)]],
            [p[(2, 0)], p[(2, 1)], p[(2, 2)]],
        ]
    }

    /// Number of samples used so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Back to the initial state (initial bias and prior), keeping the noise model.
    pub fn reset(&mut self) {
        self.b = self.b0;
        self.p = self.p0;
        self.count = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    const FS: f64 = 1660.0;

    fn run(filter: &mut BiasInit, bias: [f64; 3], seconds: f64, seed: u64) {
        let sigma = GyroNoise::lsm6ds33()
            .white_variance_rad2_s2(FS)
            .unwrap()
            .sqrt();
        let mut rng = Gauss::new(seed);
        for _ in 0..(seconds * FS) as usize {
            filter.update([
                bias[0] + sigma * rng.normal(),
                bias[1] + sigma * rng.normal(),
                bias[2] + sigma * rng.normal(),
            ]);
        }
    }

    fn max_err_dps(est: [f64; 3], truth: [f64; 3]) -> f64 {
        (0..3)
            .map(|i| (est[i] - truth[i]).abs().to_degrees())
            .fold(0.0, f64::max)
    }

    #[test]
    fn within_0_01_dps_after_10_s_still_for_many_seeds() {
        let truth = [
            1.3f64.to_radians(),
            (-2.7f64).to_radians(),
            0.4f64.to_radians(),
        ];
        let mut worst: f64 = 0.0;
        for seed in 0..10 {
            let mut f = BiasInit::new(&GyroNoise::lsm6ds33(), FS, None).unwrap();
            run(&mut f, truth, 10.0, seed);
            worst = worst.max(max_err_dps(f.bias_rad_s(), truth));
            assert_eq!(f.count(), 16600);
        }
        assert!(worst < 0.01, "worst error {worst} deg/s");
    }

    #[test]
    fn covariance_matches_the_recursive_mean() {
        let mut f = BiasInit::new(&GyroNoise::lsm6ds33(), FS, None).unwrap();
        run(&mut f, [0.0; 3], 10.0, 7);
        let sigma2 = GyroNoise::lsm6ds33().white_variance_rad2_s2(FS).unwrap();
        let p = f.covariance();
        let mean_var = sigma2 / 16600.0;
        // The pseudo-measurement makes P somewhat optimistic (documented), never wildly.
        for (i, row) in p.iter().enumerate() {
            assert!(
                row[i] < mean_var * 1.05 && row[i] > mean_var * 0.6,
                "{} vs {mean_var}",
                row[i]
            );
        }
    }

    #[test]
    fn pseudo_only_converges_but_more_slowly() {
        let truth = [0.02, -0.01, 0.005];
        let mut worst_pseudo: f64 = 0.0;
        let mut worst_combined: f64 = 0.0;
        for seed in 100..106 {
            let mut p = BiasInit::new(&GyroNoise::lsm6ds33(), FS, None)
                .unwrap()
                .pseudo_only();
            assert!(p.is_pseudo_only());
            run(&mut p, truth, 10.0, seed);
            worst_pseudo = worst_pseudo.max(max_err_dps(p.bias_rad_s(), truth));
            let mut c = BiasInit::new(&GyroNoise::lsm6ds33(), FS, None).unwrap();
            run(&mut c, truth, 10.0, seed);
            worst_combined = worst_combined.max(max_err_dps(c.bias_rad_s(), truth));
        }
        // The warm-up alone leaves ~0.05 deg/s; the pseudo-measurement must have improved on it.
        assert!(worst_pseudo < 0.06, "{worst_pseudo}");
        assert!(
            worst_combined < worst_pseudo,
            "{worst_combined} vs {worst_pseudo}"
        );
    }

    #[test]
    fn initial_bias_nonfinite_samples_and_reset() {
        let b0 = [0.1, 0.2, 0.3];
        let mut f = BiasInit::new(&GyroNoise::l3gd20h(), 800.0, Some(b0)).unwrap();
        assert_eq!(f.bias_rad_s(), b0);
        f.update([f64::NAN, 0.0, 0.0]);
        assert_eq!(f.count(), 0);
        assert_eq!(f.bias_rad_s(), b0);
        let mut out = vec![0.0; 6];
        f.process(&[0.1, 0.2, 0.3, 0.1, 0.2, 0.3], &mut out)
            .unwrap();
        assert_eq!(f.count(), 2);
        assert!((out[3] - 0.1).abs() < 1e-12);
        f.reset();
        assert_eq!(f.count(), 0);
        assert_eq!(f.bias_rad_s(), b0);
        assert!(f.process(&[0.0; 4], &mut [0.0; 4]).is_err());
        assert!(f.process(&[0.0; 3], &mut [0.0; 6]).is_err());
    }

    #[test]
    fn invalid_parameters() {
        let n = GyroNoise::lsm6ds33();
        assert!(BiasInit::new(&n, 0.0, None).is_err());
        let e = BiasInit::new(&n, 100.0, Some([0.0, f64::NAN, 0.0])).unwrap_err();
        assert!(e.to_string().contains("initial_bias_rad_s[1]"), "{e}");
    }
}
