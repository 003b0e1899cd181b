//! From gyro samples to wheel speed and a dead-reckoned pose (paper section IV, eq. 16).
//!
//! - [`AxleAxis`] / [`axle_rate`]: the signed component of a 3-axis sample along the wheel's axle, so that
//!   forward rolling is positive (`"+z"`, `"-z"`, ... from the vehicle configuration).
//! - [`wheel_speed_m_s`]: `v = omega r`.
//! - [`DeadReckoning`]: differential-drive integration of wheel distance increments with the midpoint heading of
//!   eq. 16. The heading is kept wrapped to (-pi, pi] (ENU yaw: 0 = east, counter-clockwise positive).
use std::f64::consts::{PI, TAU};
use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};
use crate::noise::{finite, positive, same_len};

/// Which signed sensor axis is the axle (forward rolling positive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxleAxis {
    /// `+x`: the sensor's x axis.
    PlusX,
    /// `-x`: the sensor's x axis, sign flipped.
    MinusX,
    /// `+y`: the sensor's y axis.
    PlusY,
    /// `-y`: the sensor's y axis, sign flipped.
    MinusY,
    /// `+z`: the sensor's z axis.
    PlusZ,
    /// `-z`: the sensor's z axis, sign flipped.
    MinusZ,
}

impl AxleAxis {
    /// Column index (0 = x, 1 = y, 2 = z) and sign.
    pub fn index_and_sign(self) -> (usize, f64) {
        match self {
            AxleAxis::PlusX => (0, 1.0),
            AxleAxis::MinusX => (0, -1.0),
            AxleAxis::PlusY => (1, 1.0),
            AxleAxis::MinusY => (1, -1.0),
            AxleAxis::PlusZ => (2, 1.0),
            AxleAxis::MinusZ => (2, -1.0),
        }
    }

    /// The signed axle component of one sample.
    #[inline]
    pub fn component(self, gyro_rad_s: [f64; 3]) -> f64 {
        let (i, s) = self.index_and_sign();
        s * gyro_rad_s[i]
    }
}

impl FromStr for AxleAxis {
    type Err = Error;

    /// One of `+x -x +y -y +z -z`.
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "+x" => AxleAxis::PlusX,
            "-x" => AxleAxis::MinusX,
            "+y" => AxleAxis::PlusY,
            "-y" => AxleAxis::MinusY,
            "+z" => AxleAxis::PlusZ,
            "-z" => AxleAxis::MinusZ,
            _ => {
                return Err(Error::Parameter(format!(
                    "axle_axis: must be one of +x -x +y -y +z -z, got {s:?}"
                )))
            }
        })
    }
}

impl fmt::Display for AxleAxis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            AxleAxis::PlusX => "+x",
            AxleAxis::MinusX => "-x",
            AxleAxis::PlusY => "+y",
            AxleAxis::MinusY => "-y",
            AxleAxis::PlusZ => "+z",
            AxleAxis::MinusZ => "-z",
        };
        f.write_str(s)
    }
}

/// The signed axle component of row-major 3-axis samples `gyro_xyz` into `axle_rad_s` (length `gyro_xyz.len() / 3`).
pub fn axle_rate(gyro_xyz: &[f64], axis: AxleAxis, axle_rad_s: &mut [f64]) -> Result<()> {
    if gyro_xyz.len() % 3 != 0 {
        return Err(Error::Parameter(format!(
            "gyro_xyz: length must be a multiple of 3, got {}",
            gyro_xyz.len()
        )));
    }
    same_len(
        "gyro_xyz rows, axle_rad_s",
        gyro_xyz.len() / 3,
        axle_rad_s.len(),
    )?;
    let (i, s) = axis.index_and_sign();
    for (row, out) in gyro_xyz.chunks_exact(3).zip(axle_rad_s.iter_mut()) {
        *out = s * row[i];
    }
    Ok(())
}

/// Wheel speed over ground, `omega r` (m/s), for a rolling radius `radius_m` > 0.
pub fn wheel_speed_m_s(omega_rad_s: f64, radius_m: f64) -> Result<f64> {
    Ok(omega_rad_s * positive("radius_m", radius_m)?)
}

/// Wraps an angle to (-pi, pi].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    if a > -PI && a <= PI {
        a
    } else {
        let w = a.rem_euclid(TAU); // [0, 2 pi)
        if w > PI {
            w - TAU
        } else {
            w
        }
    }
}

/// Differential dead reckoning (eq. 16).
#[derive(Debug, Clone, PartialEq)]
pub struct DeadReckoning {
    track_width_m: f64,
    x_m: f64,
    y_m: f64,
    yaw_rad: f64,
}

impl DeadReckoning {
    /// Starts at `(x_m, y_m, yaw_rad)` for a vehicle of track width `track_width_m` (> 0).
    pub fn new(track_width_m: f64, x_m: f64, y_m: f64, yaw_rad: f64) -> Result<Self> {
        let track_width_m = positive("track_width_m", track_width_m)?;
        let mut dr = Self {
            track_width_m,
            x_m: 0.0,
            y_m: 0.0,
            yaw_rad: 0.0,
        };
        dr.reset(x_m, y_m, yaw_rad)?;
        Ok(dr)
    }

    /// Moves the pose to `(x_m, y_m, yaw_rad)` (e.g. the first GPS fix and heading).
    pub fn reset(&mut self, x_m: f64, y_m: f64, yaw_rad: f64) -> Result<()> {
        self.x_m = finite("x_m", x_m)?;
        self.y_m = finite("y_m", y_m)?;
        self.yaw_rad = wrap_angle(finite("yaw_rad", yaw_rad)?);
        Ok(())
    }

    /// Eq. 16 for one pair of wheel distance increments (m); returns the new `(x_m, y_m, yaw_rad)`. A pair with a
    /// non-finite value is ignored.
    #[inline]
    pub fn update(&mut self, ds_left_m: f64, ds_right_m: f64) -> (f64, f64, f64) {
        if ds_left_m.is_finite() && ds_right_m.is_finite() {
            let ds = 0.5 * (ds_left_m + ds_right_m);
            let dtheta = (ds_right_m - ds_left_m) / self.track_width_m;
            let heading = self.yaw_rad + 0.5 * dtheta; // midpoint heading
            let (s, c) = heading.sin_cos();
            self.x_m += ds * c;
            self.y_m += ds * s;
            self.yaw_rad = wrap_angle(self.yaw_rad + dtheta);
        }
        (self.x_m, self.y_m, self.yaw_rad)
    }

    /// Eq. 16 with the heading increment given (from another yaw source than the wheel distances, docs/inplane.md
    /// eq. I22): distance `ds_m` (m) along the midpoint heading, heading turned by `dyaw_rad`. A step with a
    /// non-finite value is ignored.
    #[inline]
    pub fn update_heading(&mut self, ds_m: f64, dyaw_rad: f64) -> (f64, f64, f64) {
        if ds_m.is_finite() && dyaw_rad.is_finite() {
            let (s, c) = (self.yaw_rad + 0.5 * dyaw_rad).sin_cos();
            self.x_m += ds_m * c;
            self.y_m += ds_m * s;
            self.yaw_rad = wrap_angle(self.yaw_rad + dyaw_rad);
        }
        (self.x_m, self.y_m, self.yaw_rad)
    }

    /// A batch of increments; writes the pose after each step. All slices must have the same length.
    pub fn process(
        &mut self,
        ds_left_m: &[f64],
        ds_right_m: &[f64],
        x_m: &mut [f64],
        y_m: &mut [f64],
        yaw_rad: &mut [f64],
    ) -> Result<()> {
        let n = ds_left_m.len();
        same_len("ds_left_m, ds_right_m", n, ds_right_m.len())?;
        same_len("ds_left_m, x_m", n, x_m.len())?;
        same_len("ds_left_m, y_m", n, y_m.len())?;
        same_len("ds_left_m, yaw_rad", n, yaw_rad.len())?;
        for i in 0..n {
            let (x, y, yaw) = self.update(ds_left_m[i], ds_right_m[i]);
            x_m[i] = x;
            y_m[i] = y;
            yaw_rad[i] = yaw;
        }
        Ok(())
    }

    /// Current `(x_m, y_m, yaw_rad)`.
    pub fn pose(&self) -> (f64, f64, f64) {
        (self.x_m, self.y_m, self.yaw_rad)
    }

    /// Track width, m.
    pub fn track_width_m(&self) -> f64 {
        self.track_width_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_parsing_and_components() {
        for (s, i, sign) in [
            ("+x", 0, 1.0),
            ("-x", 0, -1.0),
            ("+y", 1, 1.0),
            ("-y", 1, -1.0),
            ("+z", 2, 1.0),
            ("-z", 2, -1.0),
        ] {
            let a: AxleAxis = s.parse().unwrap();
            assert_eq!(a.index_and_sign(), (i, sign));
            assert_eq!(a.to_string(), s);
            let mut g = [0.5, 1.5, 2.5];
            assert_eq!(a.component(g), sign * g[i]);
            g[i] = 7.0;
            let mut out = [0.0; 2];
            axle_rate(&[g, g].concat(), a, &mut out).unwrap();
            assert_eq!(out, [sign * 7.0; 2]);
        }
        for bad in ["x", "+X", "", "+w", " +x"] {
            let e = bad.parse::<AxleAxis>().unwrap_err();
            assert!(e.to_string().contains("axle_axis"), "{e}");
        }
        assert!(axle_rate(&[0.0; 4], AxleAxis::PlusX, &mut [0.0; 1]).is_err());
        assert!(axle_rate(&[0.0; 6], AxleAxis::PlusX, &mut [0.0; 1]).is_err());
    }

    #[test]
    fn straight_line_and_circle() {
        let mut dr = DeadReckoning::new(0.5, 1.0, 2.0, PI / 2.0).unwrap();
        for _ in 0..100 {
            dr.update(0.01, 0.01);
        }
        let (x, y, yaw) = dr.pose();
        assert!(
            (x - 1.0).abs() < 1e-12 && (y - 3.0).abs() < 1e-12 && (yaw - PI / 2.0).abs() < 1e-15
        );

        // a full circle of radius R: left wheel on R - b/2, right on R + b/2; midpoint heading makes the chord
        // polygon close exactly
        let (b, r, n) = (0.5, 3.0, 1000);
        let mut dr = DeadReckoning::new(b, 0.0, 0.0, 0.0).unwrap();
        let dphi = TAU / n as f64;
        for _ in 0..n {
            dr.update((r - b / 2.0) * dphi, (r + b / 2.0) * dphi);
        }
        let (x, y, yaw) = dr.pose();
        assert!(
            x.abs() < 1e-9 && y.abs() < 1e-9 && yaw.abs() < 1e-9,
            "{x} {y} {yaw}"
        );
    }

    #[test]
    fn process_equals_update_wraps_and_skips_nan() {
        let l: Vec<f64> = (0..500)
            .map(|i| 0.01 + 0.001 * (i as f64 * 0.1).sin())
            .collect();
        let r: Vec<f64> = (0..500)
            .map(|i| 0.02 + 0.001 * (i as f64 * 0.07).cos())
            .collect();
        let mut a = DeadReckoning::new(0.3, 0.0, 0.0, 3.0).unwrap();
        let mut b = a.clone();
        let (mut x, mut y, mut yaw) = (vec![0.0; 500], vec![0.0; 500], vec![0.0; 500]);
        a.process(&l, &r, &mut x, &mut y, &mut yaw).unwrap();
        for i in 0..500 {
            assert_eq!(b.update(l[i], r[i]), (x[i], y[i], yaw[i]));
        }
        assert!(yaw.iter().all(|&v| v > -PI && v <= PI));
        assert!(yaw.iter().any(|&v| v < 0.0)); // it did cross +-pi
                                               // the heading increment given: the same arithmetic as eq. 16's own
        let mut c = DeadReckoning::new(0.3, 0.0, 0.0, 3.0).unwrap();
        for i in 0..500 {
            let got = c.update_heading(0.5 * (l[i] + r[i]), (r[i] - l[i]) / 0.3);
            assert_eq!(got, (x[i], y[i], yaw[i]));
        }
        assert_eq!(c.update_heading(1.0, f64::NAN), c.pose());
        let p = b.pose();
        assert_eq!(b.update(f64::NAN, 1.0), p);
        assert!(a.process(&l, &r[..10], &mut x, &mut y, &mut yaw).is_err());
    }

    #[test]
    fn invalid_parameters_and_helpers() {
        assert!(DeadReckoning::new(0.0, 0.0, 0.0, 0.0)
            .unwrap_err()
            .to_string()
            .contains("track_width_m"));
        assert!(DeadReckoning::new(1.0, f64::NAN, 0.0, 0.0)
            .unwrap_err()
            .to_string()
            .contains("x_m"));
        assert!(DeadReckoning::new(1.0, 0.0, 0.0, f64::INFINITY)
            .unwrap_err()
            .to_string()
            .contains("yaw_rad"));
        assert_eq!(wheel_speed_m_s(10.0, 0.3).unwrap(), 3.0);
        assert!(wheel_speed_m_s(10.0, -0.3)
            .unwrap_err()
            .to_string()
            .contains("radius_m"));
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(3.0 * PI + 0.1) - (-PI + 0.1)).abs() < 1e-12);
        assert!((wrap_angle(-7.0) - (-7.0 + TAU)).abs() < 1e-12);
    }
}
