//! Physical noise model of a MEMS gyro axis, and its per-sample variances at a given output data rate.
//!
//! Three terms of the IEEE Std 952 / Allan-variance model:
//! - angle random walk (white rate noise), given as the datasheet's *rate noise density* N in deg/s/sqrt(Hz);
//! - bias instability B in deg/s (the flat floor of the Allan deviation);
//! - rate random walk K in deg/s/sqrt(s) (= deg/s^2/sqrt(Hz)), the bias's own random walk.
//!
//! Conventions (documented choices, used by every estimator):
//! - White noise sampled at `fs`: per-sample variance `N^2 * fs` (the Allan convention AVAR(tau) = N^2 / tau at
//!   tau = 1/fs). This is the conservative end: a datasheet density read as one-sided over a Nyquist bandwidth
//!   `fs/2` would give half of it.
//! - Bias walk per sample: `K^2 / fs` (rate random walk) plus a random-walk surrogate of the bias instability,
//!   `2 B^2 / (tau_c fs)`, i.e. the short-time increment of a first-order Gauss-Markov process of standard deviation
//!   B and correlation time `tau_c` = [`BIAS_CORRELATION_TIME_S`].
//!
//! Presets: the rate noise densities are the typical values of the datasheets of the two gyros used on Pololu
//! MinIMU-9 boards (LSM6DS33: 7 mdps/sqrt(Hz); L3GD20H: 0.011 dps/sqrt(Hz)). Neither datasheet specifies bias
//! instability or rate random walk; the preset values for those are *typical consumer-MEMS* orders of magnitude
//! (published Allan-variance characterisations of this class of gyro report bias instabilities of a few deg/h and
//! rate random walks of the order of 1e-4 deg/s/sqrt(s)), not measured on our parts. Override them when an Allan
//! variance of the actual sensor is available.
use crate::error::{Error, Result};

/// Correlation time (s) of the Gauss-Markov surrogate of bias instability used in
/// [`GyroNoise::bias_walk_variance_rad2_s2`].
pub const BIAS_CORRELATION_TIME_S: f64 = 100.0;

/// Physical noise parameters of one gyro axis (the same for all three axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GyroNoise {
    noise_density_dps_rthz: f64,
    bias_instability_dps: f64,
    rate_random_walk_dps_per_s_rthz: f64,
}

impl GyroNoise {
    /// A noise model; `noise_density_dps_rthz` must be positive, the other two non-negative, all finite.
    pub fn new(
        noise_density_dps_rthz: f64,
        bias_instability_dps: f64,
        rate_random_walk_dps_per_s_rthz: f64,
    ) -> Result<Self> {
        Ok(Self {
            noise_density_dps_rthz: positive("noise_density_dps_rthz", noise_density_dps_rthz)?,
            bias_instability_dps: non_negative("bias_instability_dps", bias_instability_dps)?,
            rate_random_walk_dps_per_s_rthz: non_negative(
                "rate_random_walk_dps_per_s_rthz",
                rate_random_walk_dps_per_s_rthz,
            )?,
        })
    }

    /// ST LSM6DS33 (MinIMU-9 v5): rate noise density 7 mdps/sqrt(Hz) typ. (datasheet); bias instability
    /// 0.002 deg/s (7.2 deg/h) and rate random walk 1e-4 deg/s/sqrt(s) are typical consumer-MEMS values (assumed).
    pub fn lsm6ds33() -> Self {
        Self {
            noise_density_dps_rthz: 0.007,
            bias_instability_dps: 0.002,
            rate_random_walk_dps_per_s_rthz: 1e-4,
        }
    }

    /// ST L3GD20H (MinIMU-9 v3): rate noise density 0.011 dps/sqrt(Hz) typ. (datasheet); bias instability
    /// 0.004 deg/s (14.4 deg/h) and rate random walk 2e-4 deg/s/sqrt(s) are typical consumer-MEMS values (assumed).
    pub fn l3gd20h() -> Self {
        Self {
            noise_density_dps_rthz: 0.011,
            bias_instability_dps: 0.004,
            rate_random_walk_dps_per_s_rthz: 2e-4,
        }
    }

    /// Rate noise density N, deg/s/sqrt(Hz).
    pub fn noise_density_dps_rthz(&self) -> f64 {
        self.noise_density_dps_rthz
    }

    /// Bias instability B, deg/s.
    pub fn bias_instability_dps(&self) -> f64 {
        self.bias_instability_dps
    }

    /// Rate random walk K, deg/s/sqrt(s).
    pub fn rate_random_walk_dps_per_s_rthz(&self) -> f64 {
        self.rate_random_walk_dps_per_s_rthz
    }

    /// Per-sample variance of the white (angle random walk) noise at `sample_rate_hz`: `N^2 fs`, (rad/s)^2.
    /// This is `q_n` (eq. 5) and the per-axis diagonal of Sigma (eqs. 1-3).
    pub fn white_variance_rad2_s2(&self, sample_rate_hz: f64) -> Result<f64> {
        let fs = positive("sample_rate_hz", sample_rate_hz)?;
        Ok((self.noise_density_dps_rthz.to_radians()).powi(2) * fs)
    }

    /// Per-sample variance of the bias increment at `sample_rate_hz`, (rad/s)^2: `(K^2 + 2 B^2 / tau_c) / fs`.
    /// This is `q_b` (eq. 5), the variance of the rate random walk w_b of the bias per sample.
    pub fn bias_walk_variance_rad2_s2(&self, sample_rate_hz: f64) -> Result<f64> {
        let fs = positive("sample_rate_hz", sample_rate_hz)?;
        let k = self.rate_random_walk_dps_per_s_rthz.to_radians();
        let b = self.bias_instability_dps.to_radians();
        Ok((k * k + 2.0 * b * b / BIAS_CORRELATION_TIME_S) / fs)
    }
}

impl Default for GyroNoise {
    /// The LSM6DS33 preset.
    fn default() -> Self {
        Self::lsm6ds33()
    }
}

// ------------------------------------------------------------------------------------ parameter checks

/// `v` if finite, else [`Error::Parameter`] naming `name`.
pub(crate) fn finite(name: &str, v: f64) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::Parameter(format!("{name}: must be finite, got {v}")))
    }
}

/// `v` if finite and > 0, else [`Error::Parameter`] naming `name`.
pub(crate) fn positive(name: &str, v: f64) -> Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(Error::Parameter(format!(
            "{name}: must be a positive finite number, got {v}"
        )))
    }
}

/// `v` if finite and >= 0, else [`Error::Parameter`] naming `name`.
pub(crate) fn non_negative(name: &str, v: f64) -> Result<f64> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(Error::Parameter(format!(
            "{name}: must be a non-negative finite number, got {v}"
        )))
    }
}

/// Ok if the two slices have the same length, else [`Error::Parameter`] naming them.
pub(crate) fn same_len(what: &str, a: usize, b: usize) -> Result<()> {
    if a == b {
        Ok(())
    } else {
        Err(Error::Parameter(format!(
            "{what}: lengths differ ({a} != {b})"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lsm6ds33_white_variance_matches_density() {
        let n = GyroNoise::lsm6ds33();
        let v = n.white_variance_rad2_s2(1660.0).unwrap();
        // 7 mdps/sqrt(Hz) * sqrt(1660 Hz) = 0.2852 deg/s per sample
        let sigma_dps = v.sqrt().to_degrees();
        assert!(
            (sigma_dps - 0.007 * 1660f64.sqrt()).abs() < 1e-12,
            "{sigma_dps}"
        );
    }

    #[test]
    fn white_variance_scales_with_rate_and_bias_walk_inversely() {
        let n = GyroNoise::l3gd20h();
        let w1 = n.white_variance_rad2_s2(100.0).unwrap();
        let w2 = n.white_variance_rad2_s2(200.0).unwrap();
        assert!((w2 / w1 - 2.0).abs() < 1e-12);
        let b1 = n.bias_walk_variance_rad2_s2(100.0).unwrap();
        let b2 = n.bias_walk_variance_rad2_s2(200.0).unwrap();
        assert!((b1 / b2 - 2.0).abs() < 1e-12);
        assert!(b1 > 0.0);
    }

    #[test]
    fn bias_walk_includes_both_terms() {
        let only_rrw = GyroNoise::new(0.01, 0.0, 1e-3).unwrap();
        let k = 1e-3f64.to_radians();
        assert!((only_rrw.bias_walk_variance_rad2_s2(10.0).unwrap() - k * k / 10.0).abs() < 1e-24);
        let only_bi = GyroNoise::new(0.01, 0.01, 0.0).unwrap();
        let b = 0.01f64.to_radians();
        let expect = 2.0 * b * b / BIAS_CORRELATION_TIME_S / 10.0;
        assert!((only_bi.bias_walk_variance_rad2_s2(10.0).unwrap() - expect).abs() < 1e-24);
    }

    #[test]
    fn invalid_parameters_are_named() {
        let e = GyroNoise::new(0.0, 0.0, 0.0).unwrap_err();
        assert!(
            matches!(&e, Error::Parameter(m) if m.contains("noise_density_dps_rthz")),
            "{e}"
        );
        let e = GyroNoise::new(0.01, -1.0, 0.0).unwrap_err();
        assert!(
            matches!(&e, Error::Parameter(m) if m.contains("bias_instability_dps")),
            "{e}"
        );
        let e = GyroNoise::new(0.01, 0.0, f64::NAN).unwrap_err();
        assert!(
            matches!(&e, Error::Parameter(m) if m.contains("rate_random_walk")),
            "{e}"
        );
        let e = GyroNoise::lsm6ds33()
            .white_variance_rad2_s2(f64::INFINITY)
            .unwrap_err();
        assert!(
            matches!(&e, Error::Parameter(m) if m.contains("sample_rate_hz")),
            "{e}"
        );
        assert!(GyroNoise::lsm6ds33()
            .bias_walk_variance_rad2_s2(-5.0)
            .is_err());
    }
}

/// A small deterministic Gaussian generator for the estimators' unit tests (splitmix64 + Box-Muller), so the
/// tests need no random-number crate and are reproducible.
#[cfg(test)]
pub(crate) mod test_rng {
    pub struct Gauss {
        state: u64,
        spare: Option<f64>,
    }

    impl Gauss {
        pub fn new(seed: u64) -> Self {
            Self {
                state: seed ^ 0x9E37_79B9_7F4A_7C15,
                spare: None,
            }
        }

        fn next_u64(&mut self) -> u64 {
            self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        /// Uniform in (0, 1).
        pub fn uniform(&mut self) -> f64 {
            ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }

        /// Standard normal.
        pub fn normal(&mut self) -> f64 {
            if let Some(s) = self.spare.take() {
                return s;
            }
            let r = (-2.0 * self.uniform().ln()).sqrt();
            let a = std::f64::consts::TAU * self.uniform();
            self.spare = Some(r * a.sin());
            r * a.cos()
        }
    }
}
