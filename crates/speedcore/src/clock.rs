//! Mapping of a sensor's clock onto host time: an online offset-and-drift estimate per clock, from
//! (arrival host time, newest sample node time) pairs. The one implementation behind
//! `python/inertial_gateway/timesync.py` (whose module docstring explains the method) and [`crate::stream`].
//!
//! Arrival is always after the sample, by a fixed latency plus a non-negative jitter, so the pairs lie on or above
//! the line `t_host = a + (1 + d) t_node`, and its best estimate is the *lower envelope* of `t_host - t_node`:
//! [`ClockSync`] keeps the minimum of `t_host - t_node` per bin of node time over a sliding window, fits the drift
//! by least squares through the bin minima (two passes rejecting minima more than 3 MAD above the line), lowers
//! the offset at once when a pair falls below the line, restarts on a pair far off the line (node reset, host
//! clock step) and falls back to a pure offset when the fitted drift is beyond `max_drift`. [`MonotonicClamp`]
//! keeps the mapped times of one source increasing across refits (strictly when `min_step_s > 0`).
//!
//! Everything is a pure function of the pairs fed, in order (no clock is read), so replay reproduces it.
use std::collections::VecDeque;

use crate::error::{Error, Result};

/// Scale of the median absolute deviation to a Gaussian sigma.
const MAD_TO_SIGMA: f64 = 1.4826;
/// Bin minima further than this many sigmas above the line are dropped from the drift fit.
const REJECT_SIGMAS: f64 = 3.0;
/// ... but never those within this of the line (s): the envelope of a quiet link is flat to a few us.
const REJECT_FLOOR_S: f64 = 50e-6;

/// The line `t_host = t_node + offset_s + drift (t_node - t_ref_s)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockFit {
    /// `t_host - t_node` at `t_ref_s`.
    pub offset_s: f64,
    /// Host seconds per node second minus one (1e-6 = 1 ppm).
    pub drift: f64,
    /// Node time the offset refers to.
    pub t_ref_s: f64,
}

impl ClockFit {
    /// Host time of one node time.
    #[inline]
    pub fn map(&self, t_node_s: f64) -> f64 {
        t_node_s + self.offset_s + self.drift * (t_node_s - self.t_ref_s)
    }
}

/// Parameters of a [`ClockSync`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockSettings {
    /// Node-time span of one envelope bin, s.
    pub bin_s: f64,
    /// How much history (node time) the drift fit uses, s.
    pub window_s: f64,
    /// How far a pair may fall from the line before the estimate restarts, s.
    pub reset_threshold_s: f64,
    /// Largest believable |drift|; a fit beyond it falls back to a pure offset.
    pub max_drift: f64,
}

impl Default for ClockSettings {
    /// The wheel nodes' settings (timesync.ClockSync defaults).
    fn default() -> Self {
        Self {
            bin_s: 1.0,
            window_s: 30.0,
            reset_threshold_s: 0.5,
            max_drift: 500e-6,
        }
    }
}

/// Diagnostics of a [`ClockSync`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockState {
    /// Current offset at the newest node time (None before the first pair).
    pub offset_s: Option<f64>,
    /// Current drift in ppm.
    pub drift_ppm: Option<f64>,
    /// Completed bins in the fit window.
    pub bins: usize,
    /// Largest arrival above the line since the last refit (the latency jitter seen), s.
    pub jitter_s: f64,
    /// (host, node) pairs fed so far.
    pub pairs: u64,
    /// Restarts of the estimate (a pair more than `reset_threshold_s` off the line or back in node time).
    pub resets: u64,
}

/// Online estimate of `t_host = a + (1 + d) t_node` for one clock. See the module documentation.
#[derive(Debug, Clone)]
pub struct ClockSync {
    settings: ClockSettings,
    resets: u64,
    pairs: u64,
    /// Completed bins: (node time of the minimum, minimum of t_host - t_node).
    bins: VecDeque<(f64, f64)>,
    bin_start: f64,
    bin_min: (f64, f64),
    fit: Option<ClockFit>,
    last_node: f64,
    residual_max: f64,
    // scratch of the refit
    keep: Vec<bool>,
    scratch: Vec<f64>,
}

impl ClockSync {
    /// Checks `bin_s > 0, window_s >= 2 bin_s, reset_threshold_s > 0, max_drift > 0`.
    pub fn new(settings: ClockSettings) -> Result<Self> {
        let ClockSettings {
            bin_s,
            window_s,
            reset_threshold_s,
            max_drift,
        } = settings;
        // written so that NaN fails too
        if !(bin_s > 0.0 && window_s >= 2.0 * bin_s && reset_threshold_s > 0.0 && max_drift > 0.0) {
            return Err(Error::Parameter(
                "ClockSync: need bin_s > 0, window_s >= 2 * bin_s, reset_threshold_s > 0, max_drift > 0"
                    .into(),
            ));
        }
        Ok(Self {
            settings,
            resets: 0,
            pairs: 0,
            bins: VecDeque::new(),
            bin_start: 0.0,
            bin_min: (0.0, 0.0),
            fit: None,
            last_node: 0.0,
            residual_max: 0.0,
            keep: Vec::new(),
            scratch: Vec::new(),
        })
    }

    /// The parameters given to [`ClockSync::new`].
    pub fn settings(&self) -> &ClockSettings {
        &self.settings
    }

    /// Restarts of the estimate (pairs far off the line).
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Pairs fed.
    pub fn pairs(&self) -> u64 {
        self.pairs
    }

    /// True once a pair has been seen.
    pub fn ready(&self) -> bool {
        self.fit.is_some()
    }

    /// The current line, or None before the first pair.
    pub fn fit(&self) -> Option<ClockFit> {
        self.fit
    }

    /// Host time of a node time with the current line (None before the first pair).
    #[inline]
    pub fn map(&self, t_node_s: f64) -> Option<f64> {
        self.fit.map(|f| f.map(t_node_s))
    }

    fn clear(&mut self) {
        self.bins.clear();
        self.fit = None;
        self.residual_max = 0.0;
    }

    /// Adds one (arrival host time, newest node sample time) pair.
    pub fn update(&mut self, t_host: f64, t_node_s: f64) {
        self.pairs += 1;
        let offset = t_host - t_node_s;
        if let Some(fit) = self.fit {
            let predicted = fit.map(t_node_s) - t_node_s;
            let thr = self.settings.reset_threshold_s;
            if t_node_s < self.last_node - thr || (offset - predicted).abs() > thr {
                // node reset (clock back near zero) or a host clock step: the old line says nothing any more
                self.resets += 1;
                self.clear();
            }
        }
        let Some(_) = self.fit else {
            self.fit = Some(ClockFit {
                offset_s: offset,
                drift: 0.0,
                t_ref_s: t_node_s,
            });
            self.bin_start = t_node_s;
            self.bin_min = (t_node_s, offset);
            self.last_node = t_node_s;
            return;
        };
        self.last_node = self.last_node.max(t_node_s);
        if t_node_s - self.bin_start >= self.settings.bin_s {
            self.bins.push_back(self.bin_min);
            while let Some(&(node, _)) = self.bins.front() {
                if t_node_s - node > self.settings.window_s {
                    self.bins.pop_front();
                } else {
                    break;
                }
            }
            self.bin_start = t_node_s;
            self.bin_min = (t_node_s, offset);
            self.refit();
        } else if offset < self.bin_min.1 {
            self.bin_min = (t_node_s, offset);
        }
        // keep the line a lower envelope at all times: a pair below it lowers the offset at once
        let fit = self.fit.as_mut().expect("fit set above");
        let below = (fit.map(t_node_s) - t_node_s) - offset;
        if below > 0.0 {
            fit.offset_s -= below;
        } else {
            self.residual_max = self.residual_max.max(-below);
        }
    }

    /// Least-squares line through the bin minima (standard envelope clock sync, not from the paper).
    fn refit(&mut self) {
        let n = self.bins.len();
        if n < 2 {
            // one completed bin: a pure offset at its minimum, lowered by the running one if that is lower
            let mut best = self.bin_min;
            if let Some(&p) = self.bins.front() {
                if p.1 <= best.1 {
                    best = p; // min() over [bins..., running]: the first of equal minima wins
                }
            }
            self.fit = Some(ClockFit {
                offset_s: best.1,
                drift: 0.0,
                t_ref_s: best.0,
            });
            return;
        }
        let bins = self.bins.make_contiguous();
        // offsets relative to the oldest minimum: the residuals are microseconds, the offsets ~1e9 s (POSIX
        // host time minus node time), so the sums and the MAD keep their precision
        let y0 = bins[0].1;
        self.keep.clear();
        self.keep.resize(n, true);
        let (mut slope, mut intercept, mut x_ref) = (0.0, 0.0, 0.0);
        for _ in 0..2 {
            (slope, intercept, x_ref) = line(bins, y0, &self.keep);
            let resid = |&(x, y): &(f64, f64)| (y - y0) - (intercept + slope * (x - x_ref));
            // median of |residual| over the kept bins
            self.scratch.clear();
            self.scratch.extend(
                bins.iter()
                    .zip(&self.keep)
                    .filter(|(_, &k)| k)
                    .map(|(p, _)| resid(p).abs()),
            );
            let mad = median(&mut self.scratch);
            let limit = (REJECT_SIGMAS * MAD_TO_SIGMA * mad).max(REJECT_FLOOR_S);
            let mut kept = 0usize;
            let mut same = true;
            for (p, &k) in bins.iter().zip(&self.keep) {
                let new_k = resid(p) <= limit;
                kept += new_k as usize;
                same &= new_k == k;
            }
            if kept < 2 || same {
                break;
            }
            for (k, p) in self.keep.iter_mut().zip(bins.iter()) {
                *k = resid(p) <= limit;
            }
        }
        if slope.abs() > self.settings.max_drift {
            slope = 0.0;
            intercept = bins
                .iter()
                .zip(&self.keep)
                .filter(|(_, &k)| k)
                .map(|(&(_, y), _)| y - y0)
                .fold(f64::INFINITY, f64::min);
        }
        let intercept = y0 + intercept;
        // refer the line to the newest node time so that map() stays well conditioned
        let t_ref = bins[n - 1].0;
        let mut offset = intercept + slope * (t_ref - x_ref);
        // the fit is a lower envelope: never above the running bin's minimum
        let (node, off) = self.bin_min;
        let below = (offset + slope * (node - t_ref)) - off;
        if below > 0.0 {
            offset -= below;
        }
        self.fit = Some(ClockFit {
            offset_s: offset,
            drift: slope,
            t_ref_s: t_ref,
        });
        self.residual_max = 0.0;
    }

    /// Diagnostics: offset at the newest node time, drift (ppm), bins, jitter, pairs, resets.
    pub fn state(&self) -> ClockState {
        ClockState {
            offset_s: self
                .fit
                .map(|f| f.offset_s + f.drift * (self.last_node - f.t_ref_s)),
            drift_ppm: self.fit.map(|f| f.drift * 1e6),
            bins: self.bins.len(),
            jitter_s: self.residual_max,
            pairs: self.pairs,
            resets: self.resets,
        }
    }
}

/// Slope, intercept (at `x_ref`, relative to `y0`) and `x_ref` (the mean node time) of the least-squares line
/// through the kept points.
fn line(pts: &[(f64, f64)], y0: f64, keep: &[bool]) -> (f64, f64, f64) {
    let (mut n, mut sx, mut sy) = (0usize, 0.0, 0.0);
    for (&(x, y), _) in pts.iter().zip(keep).filter(|(_, &k)| k) {
        n += 1;
        sx += x;
        sy += y - y0;
    }
    let x_ref = sx / n as f64;
    let y_mean = sy / n as f64;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (&(x, y), _) in pts.iter().zip(keep).filter(|(_, &k)| k) {
        let dx = x - x_ref;
        sxx += dx * dx;
        sxy += dx * ((y - y0) - y_mean);
    }
    if sxx <= 0.0 {
        return (0.0, y_mean, x_ref);
    }
    (sxy / sxx, y_mean, x_ref)
}

/// Median (mean of the two middle values for an even count); `v` is reordered. `v` must not be empty.
fn median(v: &mut [f64]) -> f64 {
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Keeps the mapped times of one source increasing (by at least `min_step_s`; non-decreasing with 0) across calls
/// and refits:
/// a time that would go back is held at the previous one plus `min_step_s` (counted in `clamped`). After a
/// restart of the clock estimate the order is forgotten.
#[derive(Debug, Clone)]
pub struct MonotonicClamp {
    min_step_s: f64,
    clamped: u64,
    last: Option<f64>,
    resets_seen: u64,
}

impl MonotonicClamp {
    /// A clamp with minimum step `min_step_s` (s, >= 0, not checked here; 0: non-decreasing only).
    pub fn new(min_step_s: f64) -> Self {
        Self {
            min_step_s,
            clamped: 0,
            last: None,
            resets_seen: 0,
        }
    }

    /// Smallest increase between successive mapped times, s.
    pub fn min_step_s(&self) -> f64 {
        self.min_step_s
    }

    /// Times held back so far.
    pub fn clamped(&self) -> u64 {
        self.clamped
    }

    /// Call after each `sync.update`: forgets the order after a restart.
    #[inline]
    pub fn after_update(&mut self, sync: &ClockSync) {
        if sync.resets() != self.resets_seen {
            self.resets_seen = sync.resets();
            self.last = None;
        }
    }

    /// Maps node times given in stream order with `sync`'s line, appending to `out`; false (nothing appended)
    /// before the first pair.
    pub fn map_into(&mut self, sync: &ClockSync, t_node_s: &[f64], out: &mut Vec<f64>) -> bool {
        let Some(fit) = sync.fit() else {
            return false;
        };
        let start = out.len();
        out.extend(t_node_s.iter().map(|&t| fit.map(t)));
        self.clamp(&mut out[start..]);
        true
    }

    /// Holds back the times of `t` (in place) that would not increase by `min_step_s`.
    pub fn clamp(&mut self, t: &mut [f64]) {
        let Some(&t_last) = t.last() else {
            return;
        };
        let step = self.min_step_s;
        let ordered =
            self.last.is_none_or(|l| t[0] >= l + step) && t.windows(2).all(|w| w[1] - w[0] >= step);
        if ordered {
            self.last = Some(t_last); // the usual case: already increasing, nothing to hold
            return;
        }
        let floor = self.last.map_or(f64::NEG_INFINITY, |l| l + step);
        // running floor: each time at least the previous one plus min_step_s
        let mut running = f64::NEG_INFINITY;
        for (i, ti) in t.iter_mut().enumerate() {
            let steps = i as f64 * step;
            running = running.max((*ti - steps).max(floor));
            let out = ti.max(running + steps);
            if out != *ti {
                self.clamped += 1;
            }
            *ti = out;
        }
        self.last = t.last().copied();
    }
}

/// A [`ClockSync`] with a [`MonotonicClamp`]: one source's node times onto host time, never going back.
#[derive(Debug, Clone)]
pub struct MonotonicMapper {
    /// The offset-and-drift estimate of the source's clock.
    pub sync: ClockSync,
    /// Keeps the mapped times increasing; forgets the order when `sync` restarts.
    pub clamp: MonotonicClamp,
}

impl MonotonicMapper {
    /// Checks `settings` as [`ClockSync::new`] does; `min_step_s` as in [`MonotonicClamp::new`].
    pub fn new(settings: ClockSettings, min_step_s: f64) -> Result<Self> {
        Ok(Self {
            sync: ClockSync::new(settings)?,
            clamp: MonotonicClamp::new(min_step_s),
        })
    }

    /// See [`ClockSync::update`].
    #[inline]
    pub fn update(&mut self, t_host: f64, t_node_s: f64) {
        self.sync.update(t_host, t_node_s);
        self.clamp.after_update(&self.sync);
    }

    /// See [`MonotonicClamp::map_into`].
    #[inline]
    pub fn map_into(&mut self, t_node_s: &[f64], out: &mut Vec<f64>) -> bool {
        self.clamp.map_into(&self.sync, t_node_s, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    const HOST0: f64 = 1.7e9;

    /// (node time of the newest sample, true host time, arrival) every 4 ms with exponential latency jitter.
    fn stream(seconds: f64, drift: f64, offset_s: f64, seed: u64) -> Vec<(f64, f64, f64)> {
        let mut rng = Gauss::new(seed);
        let n = (seconds / 4e-3) as usize;
        (0..n)
            .map(|i| {
                let node = 12.5 + i as f64 * 4e-3 + 1e-4 * rng.uniform();
                let host = HOST0 + offset_s + (1.0 + drift) * node;
                let mut lat = 3e-3 - 1e-3 * (1.0 - rng.uniform()).ln();
                if rng.uniform() < 0.02 {
                    lat += 0.03; // a late chunk
                }
                (node, host, host + lat)
            })
            .collect()
    }

    #[test]
    fn lower_envelope_recovers_known_lines_under_jitter() {
        for (seed, drift) in [(1, -80e-6), (2, 0.0), (3, 45e-6)] {
            let pts = stream(60.0, drift, -3.25, seed);
            let mut c = ClockSync::new(ClockSettings::default()).unwrap();
            let mut worst: f64 = 0.0;
            for &(node, host, arrival) in &pts {
                c.update(arrival, node);
                let mapped = c.map(node).unwrap();
                assert!(mapped <= arrival + 1e-9, "after arrival");
                if node > pts[0].0 + 10.0 {
                    worst = worst.max((mapped - host - 3e-3).abs());
                }
            }
            let fit = c.fit().unwrap();
            assert!((fit.drift - drift).abs() < 3e-6, "{} vs {drift}", fit.drift);
            assert!(worst < 150e-6, "{worst}");
            let s = c.state();
            assert!(s.bins >= 20 && s.resets == 0 && s.pairs == pts.len() as u64);
        }
    }

    #[test]
    fn drift_beyond_max_drift_falls_back_to_an_offset() {
        let mut c = ClockSync::new(ClockSettings {
            max_drift: 10e-6,
            ..ClockSettings::default()
        })
        .unwrap();
        for i in 0..5000 {
            let node = i as f64 * 4e-3;
            c.update(HOST0 + node * (1.0 + 200e-6) + 2e-3, node);
        }
        let fit = c.fit().unwrap();
        assert_eq!(fit.drift, 0.0);
        // still a lower envelope of the last pairs
        assert!(
            c.map(4999.0 * 4e-3).unwrap() <= HOST0 + 4999.0 * 4e-3 * (1.0 + 200e-6) + 2e-3 + 1e-9
        );
    }

    #[test]
    fn a_far_off_pair_restarts_the_estimate() {
        let mut c = ClockSync::new(ClockSettings::default()).unwrap();
        for &(node, _, arrival) in &stream(20.0, 20e-6, 0.0, 4) {
            c.update(arrival, node);
        }
        assert_eq!(c.resets(), 0);
        // the node reboots: its clock starts again near zero while host time goes on
        let t0 = HOST0 + 40.0;
        for i in 0..2500 {
            let node = 0.001 + i as f64 * 4e-3;
            c.update(t0 + node + 3e-3, node);
        }
        assert_eq!(c.resets(), 1);
        assert!((c.map(5.0).unwrap() - (t0 + 5.0 + 3e-3)).abs() < 1e-5);
        // a host clock step of 2 s restarts it too
        c.update(t0 + 10.0 + 2.0, 10.0);
        assert_eq!(c.resets(), 2);
        assert_eq!(c.map(10.0), Some(t0 + 12.0));
    }

    #[test]
    fn first_pair_then_a_pair_below_lowers_the_offset() {
        let mut c = ClockSync::new(ClockSettings::default()).unwrap();
        assert_eq!(c.map(1.0), None);
        c.update(HOST0 + 5.0, 2.0);
        assert!((c.map(2.5).unwrap() - (HOST0 + 5.5)).abs() < 1e-6);
        c.update(HOST0 + 5.6, 2.7);
        assert!((c.map(2.7).unwrap() - (HOST0 + 5.6)).abs() < 1e-6);
    }

    #[test]
    fn bad_settings_are_refused() {
        for s in [
            ClockSettings {
                window_s: 1.5,
                ..ClockSettings::default()
            },
            ClockSettings {
                bin_s: f64::NAN,
                ..ClockSettings::default()
            },
            ClockSettings {
                max_drift: 0.0,
                ..ClockSettings::default()
            },
        ] {
            assert!(ClockSync::new(s).is_err());
        }
    }

    #[test]
    fn monotonic_mapper_never_goes_back() {
        let pts = stream(10.0, 90e-6, 1.0, 5);
        let mut m = MonotonicMapper::new(ClockSettings::default(), 1e-6).unwrap();
        let mut last = f64::NEG_INFINITY;
        let mut out = Vec::new();
        for w in pts.chunks_exact(4) {
            let nodes: Vec<f64> = w.iter().map(|p| p.0).collect();
            m.update(w[3].2, nodes[3]);
            out.clear();
            assert!(m.map_into(&nodes, &mut out));
            assert!(out[0] > last && out.windows(2).all(|p| p[1] > p[0]));
            last = out[3];
        }
        // two node times closer than min_step_s: the second is held one step after the first
        let mut m = MonotonicMapper::new(ClockSettings::default(), 1e-6).unwrap();
        m.update(HOST0 + 1.0, 1.0);
        out.clear();
        m.map_into(&[1.0, 1.0000001], &mut out);
        assert!(out[1] - out[0] >= 0.9e-6);
        assert_eq!(m.clamp.clamped(), 1);
        // a call that starts before the previous one's end is held after it
        let mut t = [out[1] - 1e-3, out[1] + 1e-3];
        m.clamp.clamp(&mut t);
        assert_eq!(t[0], out[1] + 1e-6);
        assert_eq!(t[1], out[1] + 1e-3);
        assert_eq!(m.clamp.clamped(), 2);
    }
}
