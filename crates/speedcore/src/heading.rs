//! Heading of dead reckoning from the wheels' in-plane yaw rates and the differential `(v_R - v_L) / track`
//! (docs/inplane.md, eqs. I16-I22), per odometry grid step.
//!
//! The differential needs both wheels' effective radii to the per mille: a relative scale error `eps` turns into a
//! yaw-rate error `eps v / b` (0.4 % at 10 m/s on a 1.45 m track: 1.6 deg/s). The in-plane yaw rate of each
//! wheel ([`crate::inplane::InPlaneYaw`]) has no such error but is noisier. [`HeadingFilter`] fits the
//! differential against the in-plane rate while rolling (relative scale and yaw gain, eqs. I18-I19), corrects the
//! differential with the fit (eq. I20) and combines the corrected differential with both wheels' in-plane rates by
//! inverse variances (eq. I21). While no in-plane rate comes in (no accelerometer), the corrected differential
//! carries the heading alone; before any in-plane rate was seen, it is exactly eq. 16.
use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix2, Vector2};

use crate::error::{Error, Result};
use crate::noise::positive;

/// Where dead reckoning takes its heading from (`[odometry] yaw_source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YawSource {
    /// Both wheels' in-plane yaw rates and the corrected differential, by inverse variances (eq. I21), once
    /// accelerometer data come in; before that, eq. 16.
    Auto,
    /// The in-plane yaw rates only; the corrected differential (eq. I20) in steps without them; eq. 16 before the
    /// first in-plane rate.
    InPlane,
    /// Eq. 16 only: `(ds_R - ds_L) / b`. The wheels run no in-plane estimator.
    Differential,
}

impl FromStr for YawSource {
    type Err = Error;

    /// One of `auto`, `inplane`, `differential`.
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "auto" => YawSource::Auto,
            "inplane" => YawSource::InPlane,
            "differential" => YawSource::Differential,
            _ => {
                return Err(Error::Parameter(format!(
                    "yaw_source: must be one of auto, inplane, differential, got {s:?}"
                )))
            }
        })
    }
}

impl fmt::Display for YawSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            YawSource::Auto => "auto",
            YawSource::InPlane => "inplane",
            YawSource::Differential => "differential",
        })
    }
}

/// Settings of the heading (yaw source, differential noise, relative-scale fit). [`HeadingSettings::new`] gives
/// the defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadingSettings {
    /// Where the heading comes from.
    pub source: YawSource,
    /// White noise density of one wheel's speed (vibration, tyre, slip), m/s/sqrt(Hz) (> 0): the differential's
    /// own variance (eq. I17).
    pub speed_noise_m_s_rthz: f64,
    /// Prior standard deviation of the wheels' relative scale `eps` (> 0, eq. I19).
    pub relative_scale_sigma: f64,
    /// Prior standard deviation of the differential's yaw gain error `mu` (radius and track, > 0, eq. I19).
    pub yaw_gain_sigma: f64,
    /// Memory of the relative-scale fit in seconds of rolling (> 0, eq. I19).
    pub scale_time_s: f64,
    /// Correlation time of the in-plane rate errors (calibration, phase), s (> 0): a grid step of length `T`
    /// carries `T / this` of an independent measurement's information in the fit (eq. I19).
    pub error_correlation_s: f64,
    /// The fit is updated only while the vehicle rolls faster than this, m/s (> 0).
    pub min_speed_m_s: f64,
    /// A constant offset of the wheels' in-plane yaw rates, rad/s (finite), taken out of each (eq. I23): the gyros'
    /// g-sensitivity to gravity turning with up reads as a constant yaw rate while rolling, which only GPS shows
    /// (the self-calibration's ``yaw_rate_offset_rad_s``, docs/calibration.md eq. C7).
    pub inplane_offset_rad_s: f64,
}

impl HeadingSettings {
    /// Defaults for a car (tuned on the WID drives, docs/inplane.md).
    pub fn new(source: YawSource) -> Self {
        Self {
            source,
            speed_noise_m_s_rthz: 0.003,
            relative_scale_sigma: 0.01,
            yaw_gain_sigma: 0.05,
            scale_time_s: 600.0,
            error_correlation_s: 1.0,
            min_speed_m_s: 1.0,
            inplane_offset_rad_s: 0.0,
        }
    }

    fn validate(&self) -> Result<()> {
        positive("speed_noise_m_s_rthz", self.speed_noise_m_s_rthz)?;
        positive("relative_scale_sigma", self.relative_scale_sigma)?;
        positive("yaw_gain_sigma", self.yaw_gain_sigma)?;
        positive("scale_time_s", self.scale_time_s)?;
        positive("error_correlation_s", self.error_correlation_s)?;
        positive("min_speed_m_s", self.min_speed_m_s)?;
        if !self.inplane_offset_rad_s.is_finite() {
            return Err(crate::Error::Parameter(format!(
                "inplane_offset_rad_s: must be finite, got {}",
                self.inplane_offset_rad_s
            )));
        }
        Ok(())
    }
}

/// A yaw rate over a grid step and its variance (one wheel's in-plane rate, eq. I16, or a combination).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawRate {
    /// Mean yaw rate over the step, rad/s (ENU: counter-clockwise positive).
    pub rate_rad_s: f64,
    /// Variance of that mean, (rad/s)^2 (> 0).
    pub variance_rad2_s2: f64,
}

/// What [`HeadingFilter::step`] decided for one grid step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingStep {
    /// The step's yaw rate (rad/s) and its variance.
    pub yaw: YawRate,
    /// True when the heading is exactly eq. 16 (`DeadReckoning::update` with the two increments): source
    /// `differential`, no in-plane rate seen yet, or both wheels standing.
    pub eq16: bool,
    /// An in-plane rate entered the heading.
    pub inplane: bool,
}

/// Counters and the relative-scale fit (for diagnostics).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HeadingDiagnostics {
    /// Steps whose heading used an in-plane rate.
    pub inplane_steps: u64,
    /// Steps after the first in-plane rate whose heading was the corrected differential alone (eq. I20).
    pub corrected_differential_steps: u64,
    /// Steps of the relative-scale fit (rolling, an in-plane rate present).
    pub fit_steps: u64,
}

/// The per-step heading of both wheels (see the module documentation).
#[derive(Debug, Clone)]
pub struct HeadingFilter {
    s: HeadingSettings,
    track_m: f64,
    // eq. I19: information and right-hand side of theta = (a - 1, c), its solution and covariance
    info: Matrix2<f64>,
    rhs: Vector2<f64>,
    theta: Vector2<f64>,
    cov: Matrix2<f64>,
    inplane_seen: bool,
    diag: HeadingDiagnostics,
}

impl HeadingFilter {
    /// A filter for a vehicle of track width `track_m` (> 0), no fit yet.
    pub fn new(settings: HeadingSettings, track_m: f64) -> Result<Self> {
        settings.validate()?;
        positive("track_width_m", track_m)?;
        let mut f = Self {
            s: settings,
            track_m,
            info: Matrix2::zeros(),
            rhs: Vector2::zeros(),
            theta: Vector2::zeros(),
            cov: Matrix2::zeros(),
            inplane_seen: false,
            diag: HeadingDiagnostics::default(),
        };
        f.solve();
        Ok(f)
    }

    /// The settings.
    pub fn settings(&self) -> &HeadingSettings {
        &self.s
    }

    /// Counters.
    pub fn diagnostics(&self) -> &HeadingDiagnostics {
        &self.diag
    }

    /// Whether an in-plane rate has been seen (from then on the heading follows eq. I21 / I20).
    pub fn inplane_seen(&self) -> bool {
        self.inplane_seen
    }

    /// The wheels' relative scale `eps`: the right wheel's measured distance is `1 + eps` times the left's on a
    /// straight line (eq. I18: `eps = -c / a`).
    pub fn relative_scale(&self) -> f64 {
        -self.theta[1] / (1.0 + self.theta[0])
    }

    /// Its standard deviation (from the fit's covariance, first order).
    pub fn relative_scale_sigma(&self) -> f64 {
        self.cov[(1, 1)].sqrt() / (1.0 + self.theta[0]).abs()
    }

    /// The differential's yaw gain error `mu`: it reads `1 + mu` times the true yaw rate (common radius and track
    /// error; eq. I18: `mu = 1 / a - 1`).
    pub fn yaw_gain_error(&self) -> f64 {
        1.0 / (1.0 + self.theta[0]) - 1.0
    }

    /// Eq. I19 solved with its prior.
    fn solve(&mut self) {
        let prior = Matrix2::new(
            self.s.yaw_gain_sigma.powi(-2),
            0.0,
            0.0,
            self.s.relative_scale_sigma.powi(-2),
        );
        if let Some(inv) = (self.info + prior).try_inverse() {
            self.cov = inv;
            self.theta = inv * self.rhs;
        }
    }

    /// Eq. I17: variance of the raw differential's mean over a step of `dt_s` from the two wheels' speed noise.
    fn differential_noise_var(&self, dt_s: f64) -> f64 {
        2.0 * self.s.speed_noise_m_s_rthz.powi(2) / (self.track_m * self.track_m * dt_s)
    }

    /// Eq. I20: the differential corrected by the fit, and its variance.
    fn corrected_differential(&self, h: Vector2<f64>, r_d: f64, var_noise: f64) -> YawRate {
        YawRate {
            rate_rad_s: r_d + h.dot(&self.theta),
            variance_rad2_s2: var_noise + (h.transpose() * self.cov * h)[(0, 0)],
        }
    }

    /// One grid step of `dt_s` (> 0) with wheel distance increments `ds_left_m`, `ds_right_m` and each wheel's
    /// in-plane rate over the step (eq. I16; None: none in this step). A frozen step is not given here.
    pub fn step(
        &mut self,
        dt_s: f64,
        ds_left_m: f64,
        ds_right_m: f64,
        inplane: [Option<YawRate>; 2],
    ) -> HeadingStep {
        let b = self.track_m;
        let r_d = (ds_right_m - ds_left_m) / (b * dt_s); // eq. 16's yaw rate
        let v = (ds_left_m + ds_right_m) / (2.0 * dt_s);
        let h = Vector2::new(r_d, v / b);
        let var_noise = self.differential_noise_var(dt_s);
        let eq16 = |f: &Self| HeadingStep {
            yaw: YawRate {
                rate_rad_s: r_d,
                variance_rad2_s2: f.corrected_differential(h, r_d, var_noise).variance_rad2_s2,
            },
            eq16: true,
            inplane: false,
        };
        if self.s.source == YawSource::Differential {
            return eq16(self);
        }
        // eq. I21 over the in-plane rates: their inverse-variance mean
        let mut w_sum = 0.0;
        let mut wr_sum = 0.0;
        for y in inplane.iter().flatten() {
            if y.rate_rad_s.is_finite()
                && y.variance_rad2_s2 > 0.0
                && y.variance_rad2_s2.is_finite()
            {
                w_sum += 1.0 / y.variance_rad2_s2;
                // eq. I23: the in-plane rates less their calibrated offset
                wr_sum += (y.rate_rad_s - self.s.inplane_offset_rad_s) / y.variance_rad2_s2;
            }
        }
        let ip = (w_sum > 0.0).then(|| YawRate {
            rate_rad_s: wr_sum / w_sum,
            variance_rad2_s2: 1.0 / w_sum,
        });
        if ip.is_some() {
            self.inplane_seen = true;
        }
        if !self.inplane_seen || (ds_left_m == 0.0 && ds_right_m == 0.0) {
            // no in-plane rate yet; or both wheels standing (the rate filters output zero there): no turn
            return eq16(self);
        }
        let Some(ip) = ip else {
            self.diag.corrected_differential_steps += 1;
            return HeadingStep {
                yaw: self.corrected_differential(h, r_d, var_noise), // eq. I20
                eq16: false,
                inplane: false,
            };
        };
        // eqs. I18-I19: fit of the differential against the in-plane rate while rolling
        if v.abs() > self.s.min_speed_m_s {
            let forget = (-dt_s / self.s.scale_time_s).exp();
            let w = (dt_s / self.s.error_correlation_s) / (ip.variance_rad2_s2 + var_noise);
            let y = ip.rate_rad_s - r_d;
            self.info = self.info * forget + h * h.transpose() * w;
            self.rhs = self.rhs * forget + h * (y * w);
            self.solve();
            self.diag.fit_steps += 1;
        }
        let dc = self.corrected_differential(h, r_d, var_noise); // eq. I20
        self.diag.inplane_steps += 1;
        let yaw = match self.s.source {
            YawSource::InPlane => ip,
            _ => {
                // eq. I21: inverse-variance mean of the in-plane rates and the corrected differential
                let w = w_sum + 1.0 / dc.variance_rad2_s2;
                YawRate {
                    rate_rad_s: (wr_sum + dc.rate_rad_s / dc.variance_rad2_s2) / w,
                    variance_rad2_s2: 1.0 / w,
                }
            }
        };
        HeadingStep {
            yaw,
            eq16: false,
            inplane: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    const DT: f64 = 0.01;
    const B: f64 = 1.5;

    /// A drive of `n` steps: speed 8 m/s with stops, yaw rate a slow sine; wheel distances with the right wheel
    /// `1 + eps` too long; in-plane rates of both wheels with white noise `sigma` (rad/s per step).
    struct Drive {
        ds: Vec<[f64; 2]>,
        yaw_rate: Vec<f64>,
    }

    fn drive(n: usize, eps: f64, seed: u64) -> Drive {
        let mut rng = Gauss::new(seed);
        let mut ds = Vec::with_capacity(n);
        let mut yaw_rate = Vec::with_capacity(n);
        for k in 0..n {
            let t = k as f64 * DT;
            let v = if (t % 100.0) < 5.0 { 0.0 } else { 8.0 };
            let r = if v > 0.0 {
                0.15 * (t / 15.0).sin()
            } else {
                0.0
            };
            let noise = 0.002 * rng.normal();
            let dl = (v - 0.5 * r * B) * DT + noise * DT;
            let dr = (v + 0.5 * r * B) * DT * (1.0 + eps) + noise * DT;
            ds.push([dl, dr]);
            yaw_rate.push(r);
        }
        Drive { ds, yaw_rate }
    }

    /// Heading error (max |psi - psi_true|, rad) over the drive with the given in-plane noise (None: no
    /// in-plane rates at all) and source; returns the filter too.
    fn run(d: &Drive, source: YawSource, ip_sigma: Option<f64>, seed: u64) -> (f64, HeadingFilter) {
        let mut rng = Gauss::new(seed);
        let mut f = HeadingFilter::new(HeadingSettings::new(source), B).unwrap();
        let (mut psi, mut psi_true, mut err) = (0.0f64, 0.0f64, 0.0f64);
        for (k, ds) in d.ds.iter().enumerate() {
            let mut ip = || {
                ip_sigma.map(|s| YawRate {
                    rate_rad_s: d.yaw_rate[k] + s * rng.normal(),
                    variance_rad2_s2: s * s,
                })
            };
            let st = f.step(DT, ds[0], ds[1], [ip(), ip()]);
            psi += st.yaw.rate_rad_s * DT;
            psi_true += d.yaw_rate[k] * DT;
            err = err.max((psi - psi_true).abs());
        }
        (err, f)
    }

    #[test]
    fn the_fit_removes_a_relative_scale_error_and_the_combination_does_not_drift() {
        let d = drive(60_000, 0.004, 1); // 10 minutes, 0.4 % relative scale error
        let (err_diff, _) = run(&d, YawSource::Differential, Some(0.03), 2);
        let (err_auto, f) = run(&d, YawSource::Auto, Some(0.03), 2);
        let (err_ip, _) = run(&d, YawSource::InPlane, Some(0.03), 2);
        // the differential alone: 0.004 * 8 / 1.5 = 0.021 rad/s of drift while rolling
        assert!(err_diff > 5.0, "differential {err_diff}");
        assert!(err_auto < 0.05, "auto {err_auto}");
        assert!(err_ip < 0.1, "inplane {err_ip}");
        assert!(err_auto < err_ip);
        let eps = f.relative_scale();
        assert!((eps - 0.004).abs() < 2e-4, "{eps}");
        assert!(
            f.relative_scale_sigma() < 1e-3,
            "{}",
            f.relative_scale_sigma()
        );
        assert!(f.yaw_gain_error().abs() < 0.01, "{}", f.yaw_gain_error());
        assert!(f.diagnostics().fit_steps > 50_000);
    }

    #[test]
    fn the_corrected_differential_carries_the_heading_while_the_inplane_rates_are_missing() {
        let d = drive(60_000, 0.004, 3);
        let mut rng = Gauss::new(4);
        let mut f = HeadingFilter::new(HeadingSettings::new(YawSource::Auto), B).unwrap();
        let (mut psi, mut psi_true, mut err_late) = (0.0f64, 0.0f64, 0.0f64);
        for (k, ds) in d.ds.iter().enumerate() {
            let have = k < 30_000; // the accelerometer stops after 5 minutes
            let ip = have.then(|| YawRate {
                rate_rad_s: d.yaw_rate[k] + 0.03 * rng.normal(),
                variance_rad2_s2: 0.03 * 0.03,
            });
            let st = f.step(DT, ds[0], ds[1], [ip, None]);
            assert_eq!(st.inplane, have && (ds[0] != 0.0 || ds[1] != 0.0));
            if k == 30_000 {
                psi_true = psi; // heading error from here on
            }
            psi += st.yaw.rate_rad_s * DT;
            if k >= 30_000 {
                psi_true += d.yaw_rate[k] * DT;
                err_late = err_late.max((psi - psi_true).abs());
            }
        }
        // uncorrected: 0.021 rad/s over ~285 s of rolling: 6 rad
        assert!(err_late < 0.1, "{err_late}");
        assert!(f.diagnostics().corrected_differential_steps > 28_000);
    }

    #[test]
    fn without_inplane_rates_the_heading_is_eq16() {
        let d = drive(20_000, 0.004, 5);
        for source in [YawSource::Auto, YawSource::InPlane, YawSource::Differential] {
            let mut f = HeadingFilter::new(HeadingSettings::new(source), B).unwrap();
            for ds in &d.ds {
                let st = f.step(DT, ds[0], ds[1], [None, None]);
                assert!(st.eq16 && !st.inplane);
                assert_eq!(st.yaw.rate_rad_s, (ds[1] - ds[0]) / (B * DT));
                assert!(st.yaw.variance_rad2_s2 > 0.0);
            }
            assert!(!f.inplane_seen());
            assert_eq!(f.relative_scale(), 0.0);
        }
        // the source differential ignores in-plane rates
        let mut f = HeadingFilter::new(HeadingSettings::new(YawSource::Differential), B).unwrap();
        let y = Some(YawRate {
            rate_rad_s: 1.0,
            variance_rad2_s2: 1e-6,
        });
        assert!(f.step(DT, 0.1, 0.1, [y, y]).eq16);
        assert_eq!(f.step(DT, 0.1, 0.1, [y, y]).yaw.rate_rad_s, 0.0);
    }

    #[test]
    fn the_differential_variance_grows_with_speed_and_turn_before_the_fit() {
        let f = HeadingFilter::new(HeadingSettings::new(YawSource::Auto), B).unwrap();
        let s = HeadingSettings::new(YawSource::Auto);
        let var = |v: f64, r: f64| {
            let h = Vector2::new(r, v / B);
            f.corrected_differential(h, r, f.differential_noise_var(DT))
                .variance_rad2_s2
        };
        let noise = 2.0 * s.speed_noise_m_s_rthz.powi(2) / (B * B * DT);
        assert!((var(0.0, 0.0) - noise).abs() < 1e-15);
        let want = noise + (10.0 / B * s.relative_scale_sigma).powi(2);
        assert!((var(10.0, 0.0) / want - 1.0).abs() < 1e-9);
        let want = noise + (0.5 * s.yaw_gain_sigma).powi(2);
        assert!((var(0.0, 0.5) / want - 1.0).abs() < 1e-9);
    }

    #[test]
    fn settings_and_names() {
        for s in ["auto", "inplane", "differential"] {
            assert_eq!(s.parse::<YawSource>().unwrap().to_string(), s);
        }
        assert!("Auto".parse::<YawSource>().is_err());
        let mut s = HeadingSettings::new(YawSource::Auto);
        s.scale_time_s = 0.0;
        assert!(HeadingFilter::new(s, B).is_err());
        assert!(HeadingFilter::new(HeadingSettings::new(YawSource::Auto), -1.0).is_err());
    }
}
