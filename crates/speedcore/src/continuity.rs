//! The dead-reckoning stream as the fusion takes it (`python/inertial_gateway/fusion.py`, `_OdomTrack`):
//! samples not newer than the newest one (a repeated or out-of-order chunk) or with a non-finite time or pose are
//! dropped; an unexplained jump of the given poses (the odometry re-anchored mid-stream, e.g. at the first GPS fix
//! and heading) is removed by re-basing: the sample is placed where the previous one composed with its eq. 16 step
//! (from the wheel distances) puts it, and the same rigid transform applies to the samples after it; yaw is
//! unwrapped with integer turn counts. Every output sample is a function of its raw sample, the transform in force
//! and the turn count, so the result does not depend on how the stream is chunked.
//!
//! A step is a jump when its position change differs from the wheels' distance by more than `0.5 m + 0.5 |ds|`,
//! or its yaw change from the wheels' `(ds_r - ds_l) / b` by more than `0.2 rad + 0.5 |dtheta|`.
use std::f64::consts::TAU;

use crate::error::Result;
use crate::noise::{positive, same_len};
use crate::odometry::wrap_angle;

/// Position slack of the jump test (m), and its share of the step's distance.
pub const JUMP_POS_M: f64 = 0.5;
/// Yaw slack of the jump test (rad), and its share of the step's yaw change.
pub const JUMP_YAW_RAD: f64 = 0.2;
/// Relative share of the step in both tests.
pub const JUMP_SHARE: f64 = 0.5;

/// SE(2) pose (x, y, yaw).
type Pose = [f64; 3];

fn apply(tf: &Pose, p: &Pose) -> Pose {
    let (s, c) = tf[2].sin_cos();
    [
        tf[0] + c * p[0] - s * p[1],
        tf[1] + s * p[0] + c * p[1],
        p[2] + tf[2],
    ]
}

fn inverse(a: &Pose) -> Pose {
    let (s, c) = a[2].sin_cos();
    [-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]]
}

/// The newest accepted sample: time, re-based pose (yaw unwrapped), cumulative wheel distances.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Last {
    t: f64,
    pose: Pose,
    s_left_m: f64,
    s_right_m: f64,
    yaw_rebased: f64, // re-based, not unwrapped
}

/// The continuity state of one dead-reckoning stream (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct DrContinuity {
    track_width_m: f64,
    corr: Pose,
    last: Option<Last>,
    turns: i64,
    rebases: u64,
    dropped: u64,
}

impl DrContinuity {
    /// A stream of a vehicle with track width `track_width_m` (> 0) (eq. 16's `b`).
    pub fn new(track_width_m: f64) -> Result<Self> {
        Ok(Self {
            track_width_m: positive("track_width_m", track_width_m)?,
            corr: [0.0; 3],
            last: None,
            turns: 0,
            rebases: 0,
            dropped: 0,
        })
    }

    /// Jumps removed so far.
    pub fn rebases(&self) -> u64 {
        self.rebases
    }

    /// Samples dropped so far (not newer, or not finite).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Takes one chunk of samples (time, given pose, cumulative wheel distances). `keep[i]` says whether sample
    /// `i` was accepted; the accepted samples' re-based positions and unwrapped yaw are appended to `out`.
    #[allow(clippy::too_many_arguments)]
    pub fn process(
        &mut self,
        t: &[f64],
        x: &[f64],
        y: &[f64],
        yaw: &[f64],
        s_left_m: &[f64],
        s_right_m: &[f64],
        keep: &mut Vec<bool>,
        out: &mut [Vec<f64>; 3],
    ) -> Result<()> {
        let n = t.len();
        for (what, len) in [
            ("x and t", x.len()),
            ("y and t", y.len()),
            ("yaw and t", yaw.len()),
            ("s_left_m and t", s_left_m.len()),
            ("s_right_m and t", s_right_m.len()),
        ] {
            same_len(what, len, n)?;
        }
        keep.clear();
        for i in 0..n {
            let newer = self.last.is_none_or(|l| t[i] > l.t);
            let ok = newer && [t[i], x[i], y[i], yaw[i]].iter().all(|v| v.is_finite());
            keep.push(ok);
            if !ok {
                self.dropped += 1;
                continue;
            }
            let raw = [x[i], y[i], yaw[i]];
            let mut p = apply(&self.corr, &raw);
            if let Some(l) = self.last {
                let dsl = s_left_m[i] - l.s_left_m;
                let dsr = s_right_m[i] - l.s_right_m;
                let ds = 0.5 * (dsl + dsr); // eq. 16
                let dth = (dsr - dsl) / self.track_width_m;
                let dpos = (p[0] - l.pose[0]).hypot(p[1] - l.pose[1]);
                let dyaw = wrap_angle(p[2] - l.pose[2]);
                let jump = (dpos - ds.abs()).abs() > JUMP_POS_M + JUMP_SHARE * ds.abs()
                    || wrap_angle(dyaw - dth).abs() > JUMP_YAW_RAD + JUMP_SHARE * dth.abs();
                if jump {
                    // re-base so that this sample is the previous one composed with the eq. 16 step
                    let h = l.pose[2] + 0.5 * dth;
                    let want = [
                        l.pose[0] + ds * h.cos(),
                        l.pose[1] + ds * h.sin(),
                        l.pose[2] + dth,
                    ];
                    self.corr = apply(&want, &inverse(&raw));
                    p = apply(&self.corr, &raw);
                    self.rebases += 1;
                }
            }
            // unwrap with integer turn counts continuing from the previous sample
            let prev = self.last.map_or(p[2], |l| l.yaw_rebased);
            self.turns += ((prev - p[2]) / TAU).round_ties_even() as i64;
            let yaw_u = p[2] + TAU * self.turns as f64;
            out[0].push(p[0]);
            out[1].push(p[1]);
            out[2].push(yaw_u);
            self.last = Some(Last {
                t: t[i],
                pose: [p[0], p[1], yaw_u],
                s_left_m: s_left_m[i],
                s_right_m: s_right_m[i],
                yaw_rebased: p[2],
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(
        c: &mut DrContinuity,
        t: &[f64],
        x: &[f64],
        y: &[f64],
        yaw: &[f64],
        s: &[f64],
    ) -> (Vec<bool>, [Vec<f64>; 3]) {
        let (mut keep, mut out) = (Vec::new(), [Vec::new(), Vec::new(), Vec::new()]);
        c.process(t, x, y, yaw, s, s, &mut keep, &mut out).unwrap();
        (keep, out)
    }

    /// Straight ahead at 1 m per sample; the given poses jump by 100 m after sample 2 (re-anchored): the output
    /// continues the wheels' step instead, whatever the chunking.
    #[test]
    fn a_jump_is_rebased_and_chunking_does_not_matter() {
        let t = [0.0, 1.0, 2.0, 3.0, 4.0];
        let x = [0.0, 1.0, 2.0, 103.0, 104.0];
        let y = [0.0; 5];
        let yaw = [0.0; 5];
        let s = [0.0, 1.0, 2.0, 3.0, 4.0];
        let mut one = DrContinuity::new(1.5).unwrap();
        let (keep, out) = run(&mut one, &t, &x, &y, &yaw, &s);
        assert!(keep.iter().all(|&k| k));
        assert_eq!(one.rebases(), 1);
        for (i, v) in out[0].iter().enumerate() {
            assert!((v - i as f64).abs() < 1e-12, "{:?}", out[0]);
        }
        let mut two = DrContinuity::new(1.5).unwrap();
        let (_, a) = run(&mut two, &t[..3], &x[..3], &y[..3], &yaw[..3], &s[..3]);
        let (_, b) = run(&mut two, &t[3..], &x[3..], &y[3..], &yaw[3..], &s[3..]);
        assert_eq!([a[0].clone(), b[0].clone()].concat(), out[0]);
    }

    #[test]
    fn stale_and_non_finite_samples_are_dropped_and_yaw_unwrapped() {
        let mut c = DrContinuity::new(1.0).unwrap();
        let t = [0.0, 1.0, 1.0, f64::NAN, 0.5, 2.0];
        let yaw = [3.1, -3.1, 0.0, 0.0, 0.0, -3.0];
        let (keep, out) = run(&mut c, &t, &[0.0; 6], &[0.0; 6], &yaw, &[0.0; 6]);
        assert_eq!(keep, vec![true, true, false, false, false, true]);
        assert_eq!(c.dropped(), 3);
        // -3.1 after 3.1 is a small left turn through the wrap: unwrapped to 2 pi - 3.1 (no jump: within 0.2 rad)
        assert!((out[2][1] - (TAU - 3.1)).abs() < 1e-12, "{:?}", out[2]);
        assert!((out[2][2] - (TAU - 3.0)).abs() < 1e-12, "{:?}", out[2]);
        assert_eq!(c.rebases(), 0);
    }
}
