//! Pre-integration of dead-reckoning steps (eq. 16 poses) into one SE(2) increment with its covariance: the
//! odometry between-factor of the fusion (paper section IV, Fig. 5), and the propagation of the fused pose
//! between GPS fixes. `python/inertial_gateway/fusion.py` documents the noise model; it is restated here.
//!
//! Step `i` (poses `i` -> `i + 1`) has the body-frame increment `d_i = (dx, dy, dtheta)` and the independent
//! variances, per component `k`:
//!
//! - `frac^2 |d_i[k]| D[k]` with `D[k] = sum_i |d_i[k]|`: they sum to `(frac D)^2` over the interval (the
//!   paper's 10 % of the increment);
//! - `floor_k^2 max(dt_i, 0)`: the random-walk floor (m/sqrt(s) for x and y, rad/sqrt(s) for yaw), so that a
//!   still vehicle is not infinitely certain;
//! - on yaw, `yaw_rad_rtm^2 |(dx, dy)|`: the yaw error grows with the distance driven (rad/sqrt(m));
//! - `1e-12` (numerical floor).
//!
//! With each step perturbed on the right, `d_i Exp(e_i)`, the error of the composite is
//! `sum_i Ad(P_n^-1 P_{i+1}) e_i` (Pose2 adjoint `[[R, (y, -x)], [0, 1]]`), so `Sigma = sum_i Ad_i S_i Ad_i^T`.
//! The increment is the relative pose of the end points, `P_0^-1 P_n` (yaw wrapped to (-pi, pi], as GTSAM's).
use crate::error::{Error, Result};
use crate::noise::same_len;
use crate::odometry::wrap_angle;

/// The odometry noise model of the fusion (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepNoise {
    /// Fraction of each increment component (the paper: 0.10).
    pub frac: f64,
    /// Random-walk floor of x and y (m/sqrt(s)).
    pub floor_m: f64,
    /// Random-walk floor of yaw (rad/sqrt(s)).
    pub floor_rad: f64,
    /// Yaw noise per square root of distance driven (rad/sqrt(m)).
    pub yaw_rad_rtm: f64,
}

/// A pre-integrated increment: relative pose (m, m, rad) and its 3x3 covariance (row-major, symmetric).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Increment {
    /// Forward displacement in the start pose's body frame, m.
    pub dx_m: f64,
    /// Leftward displacement in the start pose's body frame, m.
    pub dy_m: f64,
    /// Heading change, rad, wrapped to (-pi, pi].
    pub dtheta_rad: f64,
    /// Covariance of the right perturbation of `(dx_m, dy_m, dtheta_rad)` (m^2, m rad, rad^2); zero below two poses.
    pub cov: [[f64; 3]; 3],
}

fn check_lengths(t: &[f64], x: &[f64], y: &[f64], yaw: &[f64]) -> Result<usize> {
    for (what, v) in [("x and t", x), ("y and t", y), ("yaw and t", yaw)] {
        same_len(what, v.len(), t.len())?;
    }
    Ok(t.len())
}

/// Per-step body-frame increments `(dx, dy, dtheta)` and their variances.
pub type Steps = (Vec<[f64; 3]>, Vec<[f64; 3]>);

/// The body-frame increments `(dx, dy, dtheta)` between successive poses and their variances (the module's
/// noise model). `D` is summed per interval: step `i` belongs to interval `interval[i]` (one value per step;
/// `None`: one interval). Fewer than two poses: no steps.
pub fn step_noise(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    yaw: &[f64],
    interval: Option<&[usize]>,
    noise: &StepNoise,
) -> Result<Steps> {
    let n = check_lengths(t, x, y, yaw)?;
    let steps = n.saturating_sub(1);
    if let Some(g) = interval {
        if g.len() != steps {
            return Err(Error::Parameter(format!(
                "interval must have one value per step ({steps}), got {}",
                g.len()
            )));
        }
    }
    let group = |i: usize| interval.map_or(0, |g| g[i]);
    let n_groups = interval.map_or(1, |g| g.iter().max().map_or(1, |m| m + 1));
    let mut total = vec![[0.0f64; 3]; n_groups];
    let inc: Vec<[f64; 3]> = (0..steps)
        .map(|i| {
            let (s, c) = yaw[i].sin_cos();
            let (dxw, dyw) = (x[i + 1] - x[i], y[i + 1] - y[i]);
            let d = [c * dxw + s * dyw, -s * dxw + c * dyw, yaw[i + 1] - yaw[i]];
            for k in 0..3 {
                total[group(i)][k] += d[k].abs();
            }
            d
        })
        .collect();
    let f2 = noise.frac * noise.frac;
    let floor2 = [
        noise.floor_m * noise.floor_m,
        noise.floor_m * noise.floor_m,
        noise.floor_rad * noise.floor_rad,
    ];
    let q2 = noise.yaw_rad_rtm * noise.yaw_rad_rtm;
    let var = inc
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let dt = (t[i + 1] - t[i]).max(0.0);
            let tot = &total[group(i)];
            let mut v = [0.0f64; 3];
            for k in 0..3 {
                v[k] = f2 * d[k].abs() * tot[k] + dt * floor2[k] + 1e-12;
            }
            v[2] += q2 * d[0].hypot(d[1]);
            v
        })
        .collect();
    Ok((inc, var))
}

/// Pre-integrates the dead-reckoning poses `(t, x, y, yaw)` (yaw continuous, not wrapped) of one interval.
/// Fewer than two poses: the identity with zero covariance.
pub fn preintegrate(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    yaw: &[f64],
    noise: &StepNoise,
) -> Result<Increment> {
    let n = check_lengths(t, x, y, yaw)?;
    if n < 2 {
        return Ok(Increment {
            dx_m: 0.0,
            dy_m: 0.0,
            dtheta_rad: 0.0,
            cov: [[0.0; 3]; 3],
        });
    }
    let steps = n - 1;
    let (_, vars) = step_noise(t, x, y, yaw, None, noise)?;
    let (sn, cn) = yaw[steps].sin_cos();
    let mut cov = [[0.0f64; 3]; 3];
    for (i, var) in vars.iter().enumerate() {
        // adjoint of P_n^-1 P_{i+1}
        let (ddx, ddy) = (x[i + 1] - x[steps], y[i + 1] - y[steps]);
        let (rx, ry) = (cn * ddx + sn * ddy, -sn * ddx + cn * ddy);
        let (sa, ca) = (yaw[i + 1] - yaw[steps]).sin_cos();
        let adj = [[ca, -sa, ry], [sa, ca, -rx], [0.0, 0.0, 1.0]];
        for r in 0..3 {
            for c in 0..3 {
                cov[r][c] += (0..3).map(|j| adj[r][j] * var[j] * adj[c][j]).sum::<f64>();
            }
        }
    }
    for (r, c) in [(0, 1), (0, 2), (1, 2)] {
        let m = 0.5 * (cov[r][c] + cov[c][r]);
        cov[r][c] = m;
        cov[c][r] = m;
    }
    let (s0, c0) = yaw[0].sin_cos();
    let (dxw, dyw) = (x[steps] - x[0], y[steps] - y[0]);
    Ok(Increment {
        dx_m: c0 * dxw + s0 * dyw,
        dy_m: -s0 * dxw + c0 * dyw,
        dtheta_rad: wrap_angle(yaw[steps] - yaw[0]),
        cov,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const NOISE: StepNoise = StepNoise {
        frac: 0.1,
        floor_m: 0.01,
        floor_rad: 0.001,
        yaw_rad_rtm: 0.01,
    };

    /// One step: the increment and a diagonal covariance of the step variances (adjoint of the identity).
    #[test]
    fn one_step_is_its_own_increment() {
        let inc = preintegrate(
            &[0.0, 0.1],
            &[1.0, 1.0],
            &[2.0, 3.0],
            &[0.5 * PI, 0.5 * PI],
            &NOISE,
        )
        .unwrap();
        assert!(
            (inc.dx_m - 1.0).abs() < 1e-12
                && inc.dy_m.abs() < 1e-12
                && inc.dtheta_rad.abs() < 1e-15
        );
        let var_x = 0.01 * 1.0 * 1.0 + 0.1 * 1e-4 + 1e-12;
        assert!((inc.cov[0][0] - var_x).abs() < 1e-15, "{:?}", inc.cov);
        assert!(
            (inc.cov[2][2] - (0.1 * 1e-6 + 1e-12 + 1e-4 * 1.0)).abs() < 1e-15,
            "{:?}",
            inc.cov
        );
        assert_eq!(inc.cov[0][1], 0.0);
    }

    /// Two steps straight ahead: the first step's yaw error moves the end sideways by the second step's length.
    #[test]
    fn an_early_yaw_error_moves_the_end_sideways() {
        let noise = StepNoise {
            frac: 0.0,
            floor_m: 0.0,
            floor_rad: 1.0,
            yaw_rad_rtm: 0.0,
        };
        let inc = preintegrate(
            &[0.0, 1.0, 1.0],
            &[0.0, 1.0, 3.0],
            &[0.0; 3],
            &[0.0; 3],
            &noise,
        )
        .unwrap();
        assert!((inc.dx_m - 3.0).abs() < 1e-12);
        // yaw variance 1 on step 0 only (dt of step 1 is 0): the end is 2 m ahead of pose 1, so a positive yaw
        // error there moves it to the left (+y)
        assert!((inc.cov[1][1] - 4.0).abs() < 1e-9, "{:?}", inc.cov);
        assert!(
            (inc.cov[1][2] - 2.0).abs() < 1e-9 && (inc.cov[2][2] - 1.0).abs() < 1e-9,
            "{:?}",
            inc.cov
        );
    }

    #[test]
    fn yaw_of_the_increment_is_wrapped_and_short_input_is_the_identity() {
        let inc = preintegrate(&[0.0, 1.0], &[0.0, 0.0], &[0.0, 0.0], &[3.0, 3.5], &NOISE).unwrap();
        assert!((inc.dtheta_rad - 0.5).abs() < 1e-12);
        let inc = preintegrate(
            &[0.0, 1.0],
            &[0.0, 0.0],
            &[0.0, 0.0],
            &[0.0, 2.0 * PI + 0.25],
            &NOISE,
        )
        .unwrap();
        assert!((inc.dtheta_rad - 0.25).abs() < 1e-12);
        let one = preintegrate(&[0.0], &[1.0], &[1.0], &[1.0], &NOISE).unwrap();
        assert_eq!(one.cov, [[0.0; 3]; 3]);
        assert!(preintegrate(&[0.0, 1.0], &[0.0], &[0.0, 0.0], &[0.0, 0.0], &NOISE).is_err());
    }

    /// Per-interval totals: two intervals of one step each are each their own `D`.
    #[test]
    fn step_noise_sums_the_fraction_per_interval() {
        let noise = StepNoise {
            frac: 0.1,
            floor_m: 0.0,
            floor_rad: 0.0,
            yaw_rad_rtm: 0.0,
        };
        let (t, x, y, yaw) = ([0.0, 1.0, 2.0], [0.0, 1.0, 4.0], [0.0; 3], [0.0; 3]);
        let (inc, one) = step_noise(&t, &x, &y, &yaw, None, &noise).unwrap();
        let (_, two) = step_noise(&t, &x, &y, &yaw, Some(&[0, 1]), &noise).unwrap();
        assert_eq!(inc, vec![[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]]);
        assert!((one[0][0] - (0.01 * 1.0 * 4.0 + 1e-12)).abs() < 1e-15);
        assert!((two[0][0] - (0.01 + 1e-12)).abs() < 1e-15);
        assert!((two[1][0] - (0.09 + 1e-12)).abs() < 1e-15);
        assert!(step_noise(&t, &x, &y, &yaw, Some(&[0]), &noise).is_err());
    }
}
