//! The streaming estimation pipeline shared by the daemon, offline processing and replay (paper section III,
//! eq. 16): per wheel ([`WheelPipeline`]) axle rate, standstill detection, static bias initialisation, rate
//! filter and output averaging; for both wheels ([`OdometryPipeline`]) cumulative wheel distances on a common
//! grid and dead reckoning. `python/inertial_gateway/pipeline.py` is a thin wrapper over this module and its
//! docstring states the rules; they are restated here next to the code that implements them.
//!
//! Per wheel, for every accepted sample (time strictly after the last accepted one, time and gyro finite; the
//! others are dropped and counted):
//!
//! 1. the signed axle-axis rate `z = sign * g[axis]` ([`AxleAxis`]);
//! 2. standstill detection on the trailing window of `window_n` samples (at the start of the stream: the samples
//!    so far, from [`STANDSTILL_START_S`] on): every axis' variance below `threshold^2`, the sample's axle rate
//!    within `threshold` of the window mean and the window spanning at most [`WINDOW_SPAN_FACTOR`] times its
//!    length (no gap inside). The statistics are computed on integer counts of [`QUANT_RAD_S`] with sliding
//!    integer sums (i64 counts, wrapping u64 squares), so they are exact and independent of the chunking. A
//!    quiet window is a standstill candidate if its mean axle rate is the known bias within the threshold
//!    (before the first bias: within [`INITIAL_BIAS_MAX_RAD_S`], so that cruising is not taken for standing);
//! 3. during a standstill run, [`BiasInit`] (eqs. 1-3) is fed the run's samples except the latest
//!    [`STILL_END_GUARD_S`] (held back: the wheel may already creep); while standing the output rate is zero
//!    and the bias output is the standstill estimate (the last re-seeded bias until a guard length has been
//!    fed). When the run ends, the rate filter's bias is re-seeded if the run lasted `bias_init_min_s`
//!    (detection window counted) and at least half a window was flagged;
//! 4. the rate filter: [`KalmanRate`] (eqs. 4-12) or [`RlsRate`] (eqs. 13-14; the forgetting factor, given per
//!    sample at [`RLS_REFERENCE_RATE_HZ`], is rescaled to the data's rate keeping its memory in seconds);
//! 5. running integrals of omega and of the bias by trapezoids on the wheel's own timestamps; an interval longer
//!    than [`GAP_BRIDGE_S`] is not bridged (the integral is held); outputs at `output_rate_hz`, each the
//!    average over a grid interval `[t_j, t_j + T]` (`t_j = j / rate`, T = 1 / rate) stamped at its centre
//!    `t_j + T/2`, from the running integral interpolated linearly at the edges, emitted as soon as a sample
//!    reaches the upper edge, skipped when a long gap overlaps the interval. Speed = omega * effective radius.
//!    The intervals end on the odometry grid, so a wheel's speed and the odometry row of the same grid point
//!    complete with the same sample (one publication burst per period in the daemon).
//!
//! With in-plane settings (`WheelSettings::inplane`; [`OdometryPipeline::with_heading`] sets them unless the yaw
//! source is `differential`), a wheel also runs an [`InPlaneYaw`] (docs/inplane.md) from its first finite
//! accelerometer sample on (the accelerometer is optional per sample: NaN rows are allowed), flagged with the
//! standstill of step 2. From then on its axle rate is corrected by the estimator's axle scale `cos(tilt)`
//! (eq. I15: step 4's rate divided by it), and the in-plane yaw rate of every locked sample up to
//! [`INPLANE_ACCEL_MAX_AGE_S`] after an accelerometer sample, weighted by its inverse variance, is integrated like
//! step 5's integrals (eq. I16).
//!
//! Both wheels: each wheel's cumulative distance (integral times radius) is interpolated at the grid points
//! `t_j`; the increments drive [`DeadReckoning`] (eq. 16). The heading comes from [`HeadingFilter`] (eqs.
//! I16-I22): the wheels' in-plane rates over the step and the differential corrected by the online relative
//! scale, by inverse variances; exactly eq. 16 for the source `differential` and until an in-plane rate comes
//! in (a stream without accelerometer gives the outputs of eq. 16 bit for bit). Each row carries the yaw-rate
//! variance of its step and the heading variance accumulated since the origin. Steps overlapping a long gap of
//! either wheel (or beyond a wheel's last sample) are frozen (both increments zero: holding one wheel while the
//! other rolls would invent a turn). The grid advances once both wheels have reached `t_j`, or one wheel is
//! [`SILENT_WHEEL_S`] ahead of the other (the silent wheel's distance held).
//!
//! Everything is evaluated sample by sample with the state carried across calls, so any chunking of the input
//! gives bit-identical outputs and diagnostics.
use std::collections::VecDeque;

use crate::bias_init::BiasInit;
use crate::error::{Error, Result};
use crate::heading::{HeadingFilter, HeadingSettings, YawRate, YawSource};
use crate::inplane::{InPlaneCalibration, InPlaneSettings, InPlaneYaw};
use crate::kalman_rate::KalmanRate;
use crate::noise::{positive, GyroNoise};
use crate::odometry::{AxleAxis, DeadReckoning};
use crate::rls_rate::RlsRate;

/// A per-wheel sample interval longer than this (s) is not bridged: distance held, gap reported.
pub const GAP_BRIDGE_S: f64 = 0.5;
/// The odometry grid advances with one wheel silent this long (s), its distance held.
pub const SILENT_WHEEL_S: f64 = 1.0;
/// At the start of a stream, standstill is judged on the samples so far from this long (s) on.
pub const STANDSTILL_START_S: f64 = 0.1;
/// The last flagged samples of a standstill (s) are not used for the bias: the wheel may creep.
pub const STILL_END_GUARD_S: f64 = 0.25;
/// Before the first bias estimate: largest |mean axle rate| (rad/s) taken as standing still.
pub const INITIAL_BIAS_MAX_RAD_S: f64 = 0.2;
/// The RLS forgetting factor is configured per sample at this rate (Hz, the paper's).
pub const RLS_REFERENCE_RATE_HZ: f64 = 1660.0;
/// A sample interval above this many nominal periods counts as a (radio) gap.
pub const GAP_FACTOR: f64 = 1.5;
/// A standstill window spanning more than this times its length (a gap inside) is not used.
pub const WINDOW_SPAN_FACTOR: f64 = 1.5;
/// Quantum (rad/s) of the integer counts the standstill statistics are computed on.
pub const QUANT_RAD_S: f64 = 1e-5;
/// Largest |count| of the standstill statistics (gyro values are clipped to `QUANT_MAX * QUANT_RAD_S`).
pub const QUANT_MAX: f64 = (1u64 << 24) as f64;
/// Gaps, standstill runs and bias re-seeds listed in the diagnostics at most (all are counted).
pub const MAX_LISTED: usize = 50;
/// Over a silence of both wheels longer than this (s: a host clock step, the receiver unplugged) the odometry
/// emits held rows for its last this-many seconds only; the steps before are counted in `frozen_steps`.
pub const MAX_HELD_GAP_S: f64 = 10.0;
/// A wheel's in-plane yaw rate is used up to this long (s) after its last accelerometer sample (in between, its
/// phase runs on the axle rate alone, eq. I7; beyond, the phase is not trusted: the corrected differential takes
/// over, eq. I20).
pub const INPLANE_ACCEL_MAX_AGE_S: f64 = 1.0;
/// Sample times beyond this magnitude (s; POSIX time is about 1.8e9) are not believable: dropped as invalid.
pub const MAX_ABS_TIME_S: f64 = 1e11;

/// Which rate filter a wheel runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RateFilterKind {
    /// The steady-state Kalman filter of eqs. 4-12.
    Kalman {
        /// `q_w` of eq. 5, per-sample (rad/s)^2 (> 0); None: set for [`crate::kalman_rate::DEFAULT_BANDWIDTH_HZ`].
        q_omega: Option<f64>,
    },
    /// RLS with forgetting (eqs. 13-14).
    Rls {
        /// Forgetting factor lambda of eq. 14, per sample at [`RLS_REFERENCE_RATE_HZ`].
        forgetting_at_reference: f64,
    },
}

/// The settings of one wheel's pipeline (vehicle.toml wheel and `[filter]` section, resolved).
#[derive(Debug, Clone, PartialEq)]
pub struct WheelSettings {
    /// Signed sensor axis along the axle, forward rolling positive.
    pub axle_axis: AxleAxis,
    /// Effective rolling radius (radius times calibration scale), m.
    pub radius_m: f64,
    /// Nominal gyro sample rate of this wheel, Hz.
    pub sample_rate_hz: f64,
    /// Output grid rate, Hz.
    pub output_rate_hz: f64,
    /// Gyro noise model: Sigma of the bias initialisation (eqs. 1-3), `q_n` and `q_b` of the Kalman filter (eq. 5).
    pub noise: GyroNoise,
    /// The rate filter and its parameter.
    pub filter: RateFilterKind,
    /// Length of the trailing standstill detection window, s (> 0).
    pub standstill_window_s: f64,
    /// Standstill threshold, rad/s (> 0): on every axis' standard deviation over the window and on the axle rate's
    /// distance from the window mean and from the known bias.
    pub standstill_threshold_rad_s: f64,
    /// Shortest standstill run (detection window counted) that re-seeds the rate filter's bias, s (>= 0).
    pub bias_init_min_s: f64,
    /// The in-plane yaw estimator to run from the first accelerometer sample on (None: the accelerometer is
    /// ignored). Its standstill settings are not used: it is flagged with this pipeline's standstill.
    pub inplane: Option<InPlaneSettings>,
}

/// `x` rounded to the nearest integer, ties to even (numpy's `rint`), for |x| <= 2^51: adding and subtracting
/// 1.5 * 2^52 rounds in the default rounding mode. Bit-identical to `f64::round_ties_even` there, and without a
/// library call on targets lacking a rounding instruction.
#[inline(always)]
fn rint_small(x: f64) -> f64 {
    const MAGIC: f64 = 6755399441055744.0; // 1.5 * 2^52
    (x + MAGIC) - MAGIC
}

/// Python's `round` (half to even) of a non-negative value, at least `min`.
fn round_at_least(x: f64, min: usize) -> usize {
    (x.round_ties_even() as usize).max(min)
}

/// Smallest j with (j + offset) / rate >= t0.
fn first_grid_index(t0: f64, rate_hz: f64, offset: f64) -> i64 {
    let mut j = (t0 * rate_hz - offset).ceil() as i64;
    while (j as f64 + offset) / rate_hz < t0 {
        j += 1;
    }
    while ((j - 1) as f64 + offset) / rate_hz >= t0 {
        j -= 1;
    }
    j
}

/// Linear interpolation of `y` at `x` over the points `(t(s), y(s))` of `buf` (times increasing), clamped to
/// the end values outside: the arithmetic of `numpy.interp`.
fn interp<S>(buf: &VecDeque<S>, x: f64, t: impl Fn(&S) -> f64, y: impl Fn(&S) -> f64) -> f64 {
    let n = buf.len();
    let last = &buf[n - 1];
    if x >= t(last) {
        return y(last);
    }
    let first = &buf[0];
    if x < t(first) {
        return y(first);
    }
    let j = buf.partition_point(|s| t(s) <= x) - 1; // t[j] <= x < t[j + 1]
    let (a, b) = (&buf[j], &buf[j + 1]);
    if t(a) == x {
        return y(a);
    }
    let slope = (y(b) - y(a)) / (t(b) - t(a));
    let mut r = slope * (x - t(a)) + y(a);
    if r.is_nan() {
        r = slope * (x - t(b)) + y(b);
        if r.is_nan() && y(a) == y(b) {
            r = y(a);
        }
    }
    r
}

// ------------------------------------------------------------------------------------------ standstill

/// Trailing-window statistics of the 3-axis gyro on integer counts (exact sliding sums).
#[derive(Debug, Clone)]
struct Standstill {
    window_n: usize,
    min_start_n: usize,
    max_span_s: f64,
    thr_counts: f64,
    thr2_counts2: f64,
    axle: usize,
    seen: u64,
    slot: usize, // ring slot of the next sample: seen mod window_n
    counts: Vec<[i64; 3]>,
    times_s: Vec<f64>,
    sum_counts: [i64; 3],
    sum_squares: [u64; 3], // wrapping: the window's true sums of squares are < 2^64, so differences are exact
}

impl Standstill {
    fn new(
        window_n: usize,
        window_s: f64,
        threshold_rad_s: f64,
        axle: usize,
        min_start_n: usize,
    ) -> Self {
        let thr_counts = threshold_rad_s / QUANT_RAD_S;
        Self {
            window_n,
            min_start_n: min_start_n.min(window_n),
            max_span_s: window_s * WINDOW_SPAN_FACTOR,
            thr_counts,
            thr2_counts2: thr_counts * thr_counts,
            axle,
            seen: 0,
            slot: 0,
            counts: vec![[0; 3]; window_n],
            times_s: vec![0.0; window_n],
            sum_counts: [0; 3],
            sum_squares: [0; 3],
        }
    }

    /// Adds a sample; returns whether the window ending at it is quiet and the window's mean axle-axis rate
    /// (rad/s, sensor sign; NaN while the stream is shorter than the start window).
    #[inline]
    fn push(&mut self, t_s: f64, gyro_rad_s: [f64; 3]) -> (bool, f64) {
        let lim = QUANT_MAX * QUANT_RAD_S;
        let q = gyro_rad_s.map(|v| rint_small(v.clamp(-lim, lim) * (1.0 / QUANT_RAD_S)) as i64);
        let w = self.window_n;
        let slot = self.slot;
        self.slot = if slot + 1 == w { 0 } else { slot + 1 };
        if self.seen >= w as u64 {
            let old = self.counts[slot];
            for (i, &c) in old.iter().enumerate() {
                self.sum_counts[i] -= c;
                self.sum_squares[i] = self.sum_squares[i].wrapping_sub((c * c) as u64);
            }
        }
        for (i, &c) in q.iter().enumerate() {
            self.sum_counts[i] += c;
            self.sum_squares[i] = self.sum_squares[i].wrapping_add((c * c) as u64);
        }
        self.counts[slot] = q;
        self.times_s[slot] = t_s;
        self.seen += 1;
        let len = (self.seen as usize).min(w);
        if len < self.min_start_n {
            return (false, f64::NAN);
        }
        let len_f = len as f64;
        let mean_var = |i: usize| {
            let m1 = self.sum_counts[i] as f64 / len_f;
            let m2 = self.sum_squares[i] as i64 as f64 / len_f;
            (m1, m2 - m1 * m1)
        };
        let ax = self.axle;
        let (mean_a, var_a) = mean_var(ax);
        // the window's first sample: slot 0 while the window grows, else the slot after the newest
        let first_slot = if self.seen <= w as u64 { 0 } else { self.slot };
        let mut quiet = var_a < self.thr2_counts2
            && (q[ax] as f64 - mean_a).abs() < self.thr_counts
            && (t_s - self.times_s[first_slot]) <= self.max_span_s;
        if quiet {
            quiet = (0..3)
                .filter(|&i| i != ax)
                .all(|i| mean_var(i).1 < self.thr2_counts2);
        }
        (quiet, mean_a * QUANT_RAD_S)
    }
}

// ------------------------------------------------------------------------------------------ one wheel

#[derive(Debug, Clone)]
enum RateFilter {
    Kalman(KalmanRate),
    Rls(RlsRate),
}

impl RateFilter {
    #[inline]
    fn update(&mut self, z_rad_s: f64) -> (f64, f64) {
        match self {
            RateFilter::Kalman(f) => f.update(z_rad_s),
            RateFilter::Rls(f) => f.update(z_rad_s),
        }
    }

    fn set_bias(&mut self, bias_rad_s: f64) -> Result<()> {
        match self {
            RateFilter::Kalman(f) => f.set_bias(bias_rad_s),
            RateFilter::Rls(f) => f.set_bias(bias_rad_s),
        }
    }
}

/// The current standstill run.
#[derive(Debug, Clone)]
struct StillRun {
    bias_init: BiasInit,
    flagged_n: u64,
    pending: VecDeque<[f64; 3]>, // the latest flagged samples, held back from BiasInit
    fed_n: u64,
    listed: bool,
}

/// A sample of the running integrals (the output buffer).
#[derive(Debug, Clone, Copy)]
struct IntegralSample {
    t_s: f64,
    theta_rad: f64,
    beta_rad: f64,
    long_gaps: u64, // long gaps ending at or before this sample
}

/// An accepted sample as the odometry sees it: time, cumulative distance and count of long gaps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceSample {
    /// Sample time on the common clock, s.
    pub t_s: f64,
    /// Cumulative wheel distance (integral of omega times the effective radius), m; held over long gaps.
    pub s_m: f64,
    /// Long gaps (above `GAP_BRIDGE_S`) ending at or before this sample.
    pub long_gaps: u64,
    /// Running integrals of the in-plane yaw rate (eq. I16): of `w`, `w psi_dot`, `w (var - sigma_n^2)` and
    /// `w sigma_n^2` with `w = 1 / var` over the locked samples; zeros before the in-plane estimator starts.
    pub inplane: [f64; 4],
}

/// One wheel's outputs at the output rate (appended by `feed`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SpeedOutputs {
    /// Interval centre (j + 1/2) / rate on the common clock (s).
    pub t_s: Vec<f64>,
    /// Mean wheel spin rate over the interval (rad/s, forward positive).
    pub omega_rad_s: Vec<f64>,
    /// Mean bias estimate of the axle gyro over the interval (rad/s).
    pub bias_rad_s: Vec<f64>,
    /// omega times the effective radius (m/s).
    pub speed_m_s: Vec<f64>,
}

impl SpeedOutputs {
    /// Empties every column (capacity kept).
    pub fn clear(&mut self) {
        self.t_s.clear();
        self.omega_rad_s.clear();
        self.bias_rad_s.clear();
        self.speed_m_s.clear();
    }

    /// Number of outputs (rows).
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// True when there are no outputs.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }
}

/// Counters and lists of one wheel (the Python diagnostics are built from these).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WheelDiagnostics {
    /// Accepted samples.
    pub samples: u64,
    /// Samples dropped: time not increasing or not finite, or gyro not finite.
    pub dropped: u64,
    /// Time of the first accepted sample, s (None before it).
    pub t_first_s: Option<f64>,
    /// Time of the last accepted sample, s (None before the first).
    pub t_last_s: Option<f64>,
    /// Intervals above `GAP_FACTOR` nominal periods.
    pub gaps: u64,
    /// Time lost in those intervals beyond one nominal period each, s.
    pub gap_lost_s: f64,
    /// Intervals above `GAP_BRIDGE_S` (not bridged: the integrals are held).
    pub long_gaps: u64,
    /// Total length of the long gaps, s.
    pub long_gaps_held_s: f64,
    /// The first `MAX_LISTED` long gaps, (start, end) in s.
    pub long_gap_list: Vec<[f64; 2]>,
    /// Samples flagged as standing.
    pub standstill_samples: u64,
    /// Standstill runs started.
    pub standstill_runs: u64,
    /// The first `MAX_LISTED` standstill runs, (first, last flagged time) in s.
    pub standstill_run_list: Vec<[f64; 2]>,
    /// Axle bias of the last re-seed, rad/s (None: never initialised).
    pub bias_rad_s: Option<f64>,
    /// Re-seeds of the rate filter's bias (standstill runs that qualified, eqs. 1-3).
    pub bias_reseeds: u64,
    /// The first `MAX_LISTED` re-seeds, (time the run ended in s, axle bias in rad/s).
    pub bias_reseed_list: Vec<[f64; 2]>,
    /// Outputs emitted.
    pub outputs: u64,
    /// Outputs skipped because a long gap overlapped their interval.
    pub outputs_skipped_gap: u64,
    /// Accepted samples with a finite accelerometer row.
    pub accel_samples: u64,
}

/// Per-wheel estimation: axle rate, standstill, bias initialisation (eqs. 1-3), rate filter (eqs. 4-12 or
/// 13-14), output averaging.
#[derive(Debug, Clone)]
pub struct WheelPipeline {
    settings: WheelSettings,
    axle_index: usize,
    axle_sign: f64,
    period_s: f64,
    standstill: Standstill,
    min_still_n: u64,
    guard_n: usize,
    noise: GyroNoise,
    rls_forgetting_per_sample: Option<f64>,
    rate_filter: RateFilter,
    bias_ref_rad_s: Option<f64>,
    bias3_rad_s: Option<[f64; 3]>,
    run: Option<StillRun>,
    t_last_s: f64,
    omega_last_rad_s: f64,
    bias_last_rad_s: f64,
    theta_last_rad: f64,
    beta_last_rad: f64,
    long_gaps_total: u64,
    // distance = s_base + (theta - theta_base) * radius: a radius changed mid-run (calibration) applies from then on
    s_base_m: f64,
    theta_base_rad: f64,
    inplane: Option<InPlaneYaw>,
    inplane_seed: Option<InPlaneCalibration>, // what the in-plane estimator starts from (another run's)
    inplane_last: [f64; 4], // the in-plane integrands at the last sample (eq. I16)
    t_accel_last_s: f64,
    inplane_sum: [f64; 4],
    buf: VecDeque<IntegralSample>,
    j_next: Option<i64>,
    next_upper_edge_s: f64, // (j_next + 1) / rate: the newest sample must reach it to complete an output
    diag: WheelDiagnostics,
}

impl WheelPipeline {
    /// A wheel pipeline; rates, radius and standstill settings must be positive and finite.
    pub fn new(settings: WheelSettings) -> Result<Self> {
        let fs = positive("sample_rate_hz", settings.sample_rate_hz)?;
        positive("output_rate_hz", settings.output_rate_hz)?;
        positive("radius_m", settings.radius_m)?;
        positive("standstill_window_s", settings.standstill_window_s)?;
        positive(
            "standstill_threshold_rad_s",
            settings.standstill_threshold_rad_s,
        )?;
        if !(settings.bias_init_min_s >= 0.0 && settings.bias_init_min_s.is_finite()) {
            return Err(Error::Parameter(format!(
                "bias_init_min_s: must be finite and >= 0, got {}",
                settings.bias_init_min_s
            )));
        }
        if let Some(s) = &settings.inplane {
            InPlaneYaw::new(s.clone())?; // checks the settings
        }
        let (axle_index, axle_sign) = settings.axle_axis.index_and_sign();
        let window_n = round_at_least(settings.standstill_window_s * fs, 3);
        let start_n = round_at_least(STANDSTILL_START_S * fs, 3);
        let standstill = Standstill::new(
            window_n,
            settings.standstill_window_s,
            settings.standstill_threshold_rad_s,
            axle_index,
            start_n,
        );
        let (rate_filter, rls_forgetting_per_sample) = match settings.filter {
            RateFilterKind::Kalman { q_omega } => (
                RateFilter::Kalman(KalmanRate::new(fs, &settings.noise, q_omega, 0.0)?),
                None,
            ),
            RateFilterKind::Rls {
                forgetting_at_reference,
            } => {
                // eqs. 13-14: lambda is per sample; rescaled so that the memory in seconds,
                // 1 / ((1 - lambda) rate), stays that of the reference rate
                let lambda = forgetting_at_reference.powf(RLS_REFERENCE_RATE_HZ / fs);
                (
                    RateFilter::Rls(RlsRate::new(lambda, 0.0, 1.0)?),
                    Some(lambda),
                )
            }
        };
        Ok(Self {
            axle_index,
            axle_sign,
            period_s: 1.0 / fs,
            standstill,
            min_still_n: round_at_least(settings.bias_init_min_s * fs, 1) as u64,
            guard_n: round_at_least(STILL_END_GUARD_S * fs, 1),
            noise: settings.noise,
            rls_forgetting_per_sample,
            rate_filter,
            bias_ref_rad_s: None,
            bias3_rad_s: None,
            run: None,
            t_last_s: f64::NEG_INFINITY,
            omega_last_rad_s: 0.0,
            bias_last_rad_s: 0.0,
            theta_last_rad: 0.0,
            beta_last_rad: 0.0,
            long_gaps_total: 0,
            s_base_m: 0.0,
            theta_base_rad: 0.0,
            inplane: None,
            inplane_seed: None,
            inplane_last: [0.0; 4],
            t_accel_last_s: f64::NEG_INFINITY,
            inplane_sum: [0.0; 4],
            buf: VecDeque::new(),
            j_next: None,
            next_upper_edge_s: f64::NEG_INFINITY,
            diag: WheelDiagnostics::default(),
            settings,
        })
    }

    /// The settings this pipeline was built with.
    pub fn settings(&self) -> &WheelSettings {
        &self.settings
    }

    /// The RLS forgetting factor per sample at this wheel's rate (None for the Kalman filter).
    pub fn rls_forgetting_per_sample(&self) -> Option<f64> {
        self.rls_forgetting_per_sample
    }

    /// Samples of the standstill window.
    pub fn window_n(&self) -> usize {
        self.standstill.window_n
    }

    /// Counters and lists.
    pub fn diagnostics(&self) -> &WheelDiagnostics {
        &self.diag
    }

    /// The in-plane yaw estimator (None before the first accelerometer sample, or without in-plane settings).
    pub fn inplane(&self) -> Option<&InPlaneYaw> {
        self.inplane.as_ref()
    }

    /// Changes the rolling radius from the next sample on (the self-calibration, applied mid-run): the distance so
    /// far is kept, later rotation counts at the new radius, speeds are the rate times it.
    pub fn set_radius_m(&mut self, radius_m: f64) -> Result<()> {
        positive("radius_m", radius_m)?;
        self.s_base_m += (self.theta_last_rad - self.theta_base_rad) * self.settings.radius_m;
        self.theta_base_rad = self.theta_last_rad;
        self.settings.radius_m = radius_m;
        Ok(())
    }

    /// Starts the in-plane estimator from ``cal`` (another run's [`InPlaneYaw::calibration`], e.g. the first pass
    /// of an offline drive, so the second has the tilt leak and mount from its first sample on); a running
    /// estimator takes it at once.
    pub fn seed_inplane(&mut self, cal: Option<InPlaneCalibration>) {
        if let (Some(ip), Some(c)) = (&mut self.inplane, &cal) {
            ip.set_calibration(c);
        }
        self.inplane_seed = cal;
    }

    /// Sets the in-plane settings (None: the accelerometer is ignored, a running estimator dropped).
    fn set_inplane(&mut self, settings: Option<InPlaneSettings>) -> Result<()> {
        if let Some(s) = &settings {
            InPlaneYaw::new(s.clone())?;
        } else {
            self.inplane = None;
        }
        self.settings.inplane = settings;
        Ok(())
    }

    /// Processes samples (`t_s` on the common clock, s; `gyro_xyz` row-major (x, y, z) rad/s; `accel_xyz`
    /// row-major m/s^2, NaN rows where none, or None) and appends the outputs they complete to `out`.
    pub fn feed(
        &mut self,
        t_s: &[f64],
        gyro_xyz: &[f64],
        accel_xyz: Option<&[f64]>,
        out: &mut SpeedOutputs,
    ) -> Result<()> {
        check_rows(t_s.len(), gyro_xyz.len(), accel_xyz.map(<[f64]>::len))?;
        for (i, (&t, g)) in t_s.iter().zip(gyro_xyz.chunks_exact(3)).enumerate() {
            self.step(t, [g[0], g[1], g[2]], accel_row(accel_xyz, i), out);
        }
        Ok(())
    }

    /// Standstill candidate: quiet window whose mean axle rate is the known bias (or a plausible one).
    #[inline]
    fn candidate(&self, quiet: bool, mean_axle_rad_s: f64) -> bool {
        quiet
            && match self.bias_ref_rad_s {
                None => mean_axle_rad_s.abs() < INITIAL_BIAS_MAX_RAD_S,
                Some(b) => {
                    (mean_axle_rad_s * self.axle_sign - b).abs()
                        < self.settings.standstill_threshold_rad_s
                }
            }
    }

    /// Ends the current standstill run before the sample at `t_s`; returns the bias to re-seed the rate filter
    /// with, if the run qualifies (it lasted `bias_init_min_s` counting the detection window, at least half a
    /// window was flagged and BiasInit was fed).
    fn end_run(&mut self, t_s: f64) -> Option<f64> {
        let run = self.run.take()?;
        let w = self.standstill.window_n as u64;
        let fed = run.bias_init.count() > 0;
        // flagged + (window - 1) >= min: the samples of the detection window before the first flag count too
        if fed && run.flagged_n + w > self.min_still_n && run.flagged_n >= w / 2 {
            let b3 = self.bias3_rad_s?;
            let b_axle = self.axle_sign * b3[self.axle_index];
            self.bias_ref_rad_s = Some(b_axle);
            self.diag.bias_rad_s = Some(b_axle);
            self.diag.bias_reseeds += 1;
            if self.diag.bias_reseed_list.len() < MAX_LISTED {
                self.diag.bias_reseed_list.push([t_s, b_axle]);
            }
            return Some(b_axle);
        }
        None
    }

    /// Starts a standstill run at the sample at `t_s` (BiasInit from the last standstill's 3-axis bias).
    fn start_run(&mut self, t_s: f64) {
        let fs = self.settings.sample_rate_hz;
        let bias_init = BiasInit::new(&self.noise, fs, self.bias3_rad_s)
            .expect("sample rate and bias checked finite");
        self.diag.standstill_runs += 1;
        let listed = self.diag.standstill_run_list.len() < MAX_LISTED;
        if listed {
            self.diag.standstill_run_list.push([t_s, t_s]);
        }
        self.run = Some(StillRun {
            bias_init,
            flagged_n: 0,
            pending: VecDeque::with_capacity(self.guard_n + 1),
            fed_n: 0,
            listed,
        });
    }

    /// A flagged sample of the current run (eqs. 1-3 on the samples one guard length back); returns the axle
    /// bias to output at it.
    #[inline]
    fn still_sample(&mut self, t_s: f64, gyro_rad_s: [f64; 3]) -> f64 {
        let guard_n = self.guard_n;
        let run = self.run.as_mut().expect("in a run");
        run.pending.push_back(gyro_rad_s);
        if run.pending.len() > guard_n {
            let row = run.pending.pop_front().expect("non-empty");
            run.bias_init.update(row);
            run.fed_n += 1;
            self.bias3_rad_s = Some(run.bias_init.bias_rad_s());
        }
        run.flagged_n += 1;
        if run.listed {
            if let Some(r) = self.diag.standstill_run_list.last_mut() {
                r[1] = t_s;
            }
        }
        self.diag.standstill_samples += 1;
        match self.bias_ref_rad_s {
            // until the run has a guard length of samples behind its estimate, the last re-seeded bias
            Some(b) if run.fed_n < guard_n as u64 => b,
            _ => self.axle_sign * run.bias_init.bias_rad_s()[self.axle_index],
        }
    }

    /// One sample through steps 1-5; returns it as the odometry sees it if accepted.
    #[inline]
    fn step(
        &mut self,
        t_s: f64,
        gyro_rad_s: [f64; 3],
        accel_m_s2: [f64; 3],
        out: &mut SpeedOutputs,
    ) -> Option<DistanceSample> {
        if !(t_s.abs() <= MAX_ABS_TIME_S
            && gyro_rad_s.iter().all(|v| v.is_finite())
            && t_s > self.t_last_s)
        {
            self.diag.dropped += 1;
            return None;
        }
        let first_ever = self.diag.t_first_s.is_none();
        if first_ever {
            self.diag.t_first_s = Some(t_s);
        }
        self.diag.samples += 1;
        let z_rad_s = self.axle_sign * gyro_rad_s[self.axle_index];

        // standstill detection and bias initialisation (eqs. 1-3)
        let (quiet, mean_axle_rad_s) = self.standstill.push(t_s, gyro_rad_s);
        let mut cand = self.candidate(quiet, mean_axle_rad_s);
        let mut reseed = None;
        if self.run.is_some() && !cand {
            reseed = self.end_run(t_s);
            if reseed.is_some() {
                cand = self.candidate(quiet, mean_axle_rad_s); // judged against the new bias
            }
        }
        if self.run.is_none() && cand {
            self.start_run(t_s);
        }
        let still_bias = if self.run.is_some() {
            Some(self.still_sample(t_s, gyro_rad_s))
        } else {
            None
        };

        // rate filter (eqs. 4-12 or 13-14), re-seeded with the standstill bias before this sample
        if let Some(b) = reseed {
            // b comes from BiasInit, finite: set_bias cannot refuse it
            let _ = self.rate_filter.set_bias(b);
        }
        let (mut omega_rad_s, mut bias_rad_s) = self.rate_filter.update(z_rad_s);
        if let Some(b) = still_bias {
            omega_rad_s = 0.0; // zero-velocity output while standing
            bias_rad_s = b;
        }

        // the in-plane yaw rate (docs/inplane.md), flagged with this standstill, and the tilt's axle scale
        let accel_ok = accel_m_s2.iter().all(|v| v.is_finite());
        let mut q_inplane = [0.0; 4];
        if accel_ok {
            self.diag.accel_samples += 1;
            self.t_accel_last_s = t_s;
            if self.inplane.is_none() {
                if let Some(s) = &self.settings.inplane {
                    self.inplane = Some(
                        match &self.inplane_seed {
                            Some(cal) => InPlaneYaw::with_calibration(s.clone(), cal),
                            None => InPlaneYaw::new(s.clone()),
                        }
                        .expect("settings checked"),
                    );
                }
            }
        }
        if let Some(ip) = &mut self.inplane {
            let y =
                ip.update_with_standstill(t_s, gyro_rad_s, accel_m_s2, Some(still_bias.is_some()));
            let var = y.variance_rad2_s2;
            let recent = t_s - self.t_accel_last_s <= INPLANE_ACCEL_MAX_AGE_S;
            if recent && ip.locked() && y.yaw_rate_rad_s.is_finite() && var > 0.0 && var.is_finite()
            {
                // eq. I16: the integrands w, w psi_dot, w (var - sigma_n^2), w sigma_n^2 with w = 1 / var
                let var_n = y.noise_variance_rad2_s2.min(var);
                let w = 1.0 / var;
                q_inplane = [w, w * y.yaw_rate_rad_s, w * (var - var_n), w * var_n];
            }
            omega_rad_s /= ip.axle_scale(); // eq. I15
        }

        // running integrals, trapezoids on the wheel's own timestamps; long gaps not bridged
        let dt_s = if first_ever { 0.0 } else { t_s - self.t_last_s };
        let mut d_theta = 0.5 * (self.omega_last_rad_s + omega_rad_s) * dt_s;
        let mut d_beta = 0.5 * (self.bias_last_rad_s + bias_rad_s) * dt_s;
        let mut bridge = true;
        if dt_s > GAP_FACTOR * self.period_s {
            self.diag.gaps += 1;
            self.diag.gap_lost_s += dt_s - self.period_s;
        }
        if dt_s > GAP_BRIDGE_S {
            d_theta = 0.0;
            d_beta = 0.0;
            bridge = false;
            self.long_gaps_total += 1;
            self.diag.long_gaps += 1;
            self.diag.long_gaps_held_s += dt_s;
            if self.diag.long_gap_list.len() < MAX_LISTED {
                self.diag
                    .long_gap_list
                    .push([self.t_last_s, self.t_last_s + dt_s]);
            }
        }
        let theta_rad = self.theta_last_rad + d_theta;
        let beta_rad = self.beta_last_rad + d_beta;
        self.t_last_s = t_s;
        self.diag.t_last_s = Some(t_s);
        self.omega_last_rad_s = omega_rad_s;
        self.bias_last_rad_s = bias_rad_s;
        self.theta_last_rad = theta_rad;
        self.beta_last_rad = beta_rad;
        if self.inplane.is_some() {
            if bridge {
                for (k, sum) in self.inplane_sum.iter_mut().enumerate() {
                    *sum += 0.5 * (self.inplane_last[k] + q_inplane[k]) * dt_s;
                }
            }
            self.inplane_last = q_inplane;
        }
        self.buf.push_back(IntegralSample {
            t_s,
            theta_rad,
            beta_rad,
            long_gaps: self.long_gaps_total,
        });
        self.emit(out);
        Some(DistanceSample {
            t_s,
            s_m: self.s_base_m + (theta_rad - self.theta_base_rad) * self.settings.radius_m,
            long_gaps: self.long_gaps_total,
            inplane: self.inplane_sum,
        })
    }

    /// Outputs of the intervals [t_j, t_j + T] (stamped t_j + T/2) that the newest sample has completed.
    #[inline]
    fn emit(&mut self, out: &mut SpeedOutputs) {
        let rate = self.settings.output_rate_hz;
        let t_new = self.buf[self.buf.len() - 1].t_s;
        if t_new < self.next_upper_edge_s {
            return; // no interval completed (most samples)
        }
        let j_first = match self.j_next {
            Some(j) => j,
            None => first_grid_index(self.buf[0].t_s, rate, 0.0),
        };
        let mut j = j_first;
        while (j + 1) as f64 / rate <= t_new {
            let hi = (j + 1) as f64 / rate;
            let lo = j as f64 / rate;
            let buf = &self.buf;
            // a long gap between the samples around the interval: no output
            let i_lo = buf.partition_point(|s| s.t_s <= lo).saturating_sub(1);
            let i_hi = buf.partition_point(|s| s.t_s < hi).min(buf.len() - 1);
            if buf[i_hi].long_gaps == buf[i_lo].long_gaps {
                let th_hi = interp(buf, hi, |s| s.t_s, |s| s.theta_rad);
                let th_lo = interp(buf, lo, |s| s.t_s, |s| s.theta_rad);
                let be_hi = interp(buf, hi, |s| s.t_s, |s| s.beta_rad);
                let be_lo = interp(buf, lo, |s| s.t_s, |s| s.beta_rad);
                let omega = (th_hi - th_lo) * rate;
                out.t_s.push((j as f64 + 0.5) / rate);
                out.omega_rad_s.push(omega);
                out.bias_rad_s.push((be_hi - be_lo) * rate);
                out.speed_m_s.push(omega * self.settings.radius_m);
                self.diag.outputs += 1;
            } else {
                self.diag.outputs_skipped_gap += 1;
            }
            j += 1;
        }
        self.j_next = Some(j);
        self.next_upper_edge_s = (j + 1) as f64 / rate;
        if j > j_first {
            // keep from the last sample at or before the next interval's lower edge (later samples are after it)
            let lo_next = j as f64 / rate;
            while self.buf.len() >= 2 && self.buf[1].t_s <= lo_next {
                self.buf.pop_front();
            }
        }
    }
}

fn check_rows(n_t: usize, n_gyro_values: usize, n_accel_values: Option<usize>) -> Result<()> {
    if n_gyro_values != 3 * n_t {
        return Err(Error::Parameter(format!(
            "t_s has {n_t} samples but gyro_rad_s {} values (length must be 3 per sample)",
            n_gyro_values
        )));
    }
    if let Some(n) = n_accel_values.filter(|&n| n != 3 * n_t) {
        return Err(Error::Parameter(format!(
            "t_s has {n_t} samples but accel_m_s2 {n} values (length must be 3 per sample)"
        )));
    }
    Ok(())
}

/// Row `i` of row-major accelerometer samples, NaN without any.
#[inline]
fn accel_row(accel_xyz: Option<&[f64]>, i: usize) -> [f64; 3] {
    match accel_xyz {
        Some(a) => [a[3 * i], a[3 * i + 1], a[3 * i + 2]],
        None => [f64::NAN; 3],
    }
}

// ------------------------------------------------------------------------------------------ both wheels

/// Dead reckoning outputs at the output rate (appended by `feed`); `s_*_m` are cumulative wheel distances.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OdometryOutputs {
    /// Grid time j / rate on the common clock (s).
    pub t_s: Vec<f64>,
    /// Position (m) in the frame of the origin (`set_origin`: UTM once anchored).
    pub x_m: Vec<f64>,
    /// Position (m), as `x_m`.
    pub y_m: Vec<f64>,
    /// Heading, ENU (rad, counter-clockwise from east).
    pub yaw_enu_rad: Vec<f64>,
    /// Speed over the grid step (m/s).
    pub v_m_s: Vec<f64>,
    /// Yaw rate over the grid step (rad/s): from the wheel distances (eq. 16) or the heading filter (eq. I21).
    pub yaw_rate_rad_s: Vec<f64>,
    /// Cumulative distance of the left wheel (m).
    pub s_left_m: Vec<f64>,
    /// Cumulative distance of the right wheel (m).
    pub s_right_m: Vec<f64>,
    /// Variance of the step's yaw rate, (rad/s)^2 (eqs. I17-I21); infinite for a frozen step.
    pub yaw_rate_var_rad2_s2: Vec<f64>,
    /// Heading variance accumulated since the origin (`set_origin`), rad^2: the sum of the steps' yaw-rate
    /// variances times the step length squared (as if the steps' errors were independent; frozen steps add none).
    pub yaw_var_rad2: Vec<f64>,
}

impl OdometryOutputs {
    /// Empties every column (capacity kept).
    pub fn clear(&mut self) {
        for v in [
            &mut self.t_s,
            &mut self.x_m,
            &mut self.y_m,
            &mut self.yaw_enu_rad,
            &mut self.v_m_s,
            &mut self.yaw_rate_rad_s,
            &mut self.s_left_m,
            &mut self.s_right_m,
            &mut self.yaw_rate_var_rad2_s2,
            &mut self.yaw_var_rad2,
        ] {
            v.clear();
        }
    }

    /// Number of grid rows.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }
}

/// What one [`OdometryPipeline::feed`] completed: per-wheel speeds (0 left, 1 right) and dead reckoning.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PipelineOutputs {
    /// Speed outputs of the left (0) and right (1) wheel.
    pub speeds: [SpeedOutputs; 2],
    /// Dead reckoning (eq. 16) on the grid.
    pub odom: OdometryOutputs,
}

impl PipelineOutputs {
    /// Empties every column (capacity kept).
    pub fn clear(&mut self) {
        self.speeds[0].clear();
        self.speeds[1].clear();
        self.odom.clear();
    }
}

/// Odometry counters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OdometryDiagnostics {
    /// Grid rows emitted.
    pub outputs: u64,
    /// Grid points beyond a wheel's last sample (its distance held), per wheel.
    pub held_outputs: [u64; 2],
    /// Grid steps with both increments dropped (a long gap or a silent wheel), emitted as held rows or, beyond
    /// `MAX_HELD_GAP_S` of a silence of both wheels, skipped.
    pub frozen_steps: u64,
}

/// Both wheels and dead reckoning (eq. 16, heading eqs. I16-I22) on the common output grid.
#[derive(Debug, Clone)]
pub struct OdometryPipeline {
    wheels: [WheelPipeline; 2],
    output_rate_hz: f64,
    dr: DeadReckoning,
    heading: HeadingFilter,
    yaw_var_rad2: f64,
    origin: (f64, f64, f64),
    bufs: [VecDeque<DistanceSample>; 2],
    j_next: Option<i64>,
    next_grid_t_s: f64, // j_next / rate
    s_grid_last_m: [Option<f64>; 2],
    inplane_grid_last: [[f64; 4]; 2],
    diag: OdometryDiagnostics,
}

impl OdometryPipeline {
    /// Both wheels (the same output rate) on a vehicle of track width `track_width_m`, heading from eq. 16 (the
    /// yaw source `differential`).
    pub fn new(left: WheelPipeline, right: WheelPipeline, track_width_m: f64) -> Result<Self> {
        Self::with_heading(
            left,
            right,
            track_width_m,
            HeadingSettings::new(YawSource::Differential),
        )
    }

    /// Both wheels with the heading of `heading` (eqs. I16-I22). For the sources `auto` and `inplane`, a wheel
    /// without in-plane settings gets the defaults (`InPlaneSettings::new`, rolling radius the wheel's); for
    /// `differential`, the wheels' in-plane settings are removed (exactly eq. 16).
    pub fn with_heading(
        mut left: WheelPipeline,
        mut right: WheelPipeline,
        track_width_m: f64,
        heading: HeadingSettings,
    ) -> Result<Self> {
        for w in [&mut left, &mut right] {
            let s = match heading.source {
                YawSource::Differential => None,
                _ => Some(w.settings.inplane.clone().unwrap_or_else(|| {
                    let mut s = InPlaneSettings::new(w.settings.axle_axis);
                    s.rolling_radius_m = w.settings.radius_m;
                    s
                })),
            };
            w.set_inplane(s)?;
        }
        let output_rate_hz = left.settings.output_rate_hz;
        if right.settings.output_rate_hz != output_rate_hz {
            return Err(Error::Parameter(format!(
                "output_rate_hz: both wheels must have the same, got {} and {}",
                output_rate_hz, right.settings.output_rate_hz
            )));
        }
        Ok(Self {
            wheels: [left, right],
            output_rate_hz,
            dr: DeadReckoning::new(track_width_m, 0.0, 0.0, 0.0)?,
            heading: HeadingFilter::new(heading, track_width_m)?,
            yaw_var_rad2: 0.0,
            origin: (0.0, 0.0, 0.0),
            bufs: [VecDeque::new(), VecDeque::new()],
            j_next: None,
            next_grid_t_s: f64::NEG_INFINITY,
            s_grid_last_m: [None, None],
            inplane_grid_last: [[0.0; 4]; 2],
            diag: OdometryDiagnostics::default(),
        })
    }

    /// Changes both wheels' rolling radii from their next samples on ([`WheelPipeline::set_radius_m`]).
    pub fn set_radii_m(&mut self, left_m: f64, right_m: f64) -> Result<()> {
        positive("radius_m", left_m)?;
        positive("radius_m", right_m)?;
        self.wheels[0].set_radius_m(left_m)?;
        self.wheels[1].set_radius_m(right_m)
    }

    /// Seeds both wheels' in-plane estimators with what ``other``'s have learnt ([`WheelPipeline::seed_inplane`]).
    pub fn seed_inplane_from(&mut self, other: &OdometryPipeline) {
        for (mine, theirs) in self.wheels.iter_mut().zip(other.wheels.iter()) {
            mine.seed_inplane(theirs.inplane().map(InPlaneYaw::calibration));
        }
    }

    /// The wheel pipelines (0 left, 1 right).
    pub fn wheels(&self) -> &[WheelPipeline; 2] {
        &self.wheels
    }

    /// The odometry counters (per-wheel counters: [`WheelPipeline::diagnostics`]).
    pub fn diagnostics(&self) -> &OdometryDiagnostics {
        &self.diag
    }

    /// The heading filter (yaw source, relative scale fit, counters).
    pub fn heading(&self) -> &HeadingFilter {
        &self.heading
    }

    /// Current dead-reckoned pose `(x_m, y_m, yaw_enu_rad)`.
    pub fn pose(&self) -> (f64, f64, f64) {
        self.dr.pose()
    }

    /// The last origin given to [`Self::set_origin`].
    pub fn origin(&self) -> (f64, f64, f64) {
        self.origin
    }

    /// Track width `b` of eq. 16, m.
    pub fn track_width_m(&self) -> f64 {
        self.dr.track_width_m()
    }

    /// Rate of the common output grid (both wheels' speeds and the odometry), Hz.
    pub fn output_rate_hz(&self) -> f64 {
        self.output_rate_hz
    }

    /// Anchors dead reckoning: before any output the track starts at this pose; afterwards the current pose is
    /// replaced by it and dead reckoning continues from there (the accumulated heading variance restarts at 0).
    pub fn set_origin(&mut self, x_m: f64, y_m: f64, yaw_enu_rad: f64) -> Result<()> {
        self.dr.reset(x_m, y_m, yaw_enu_rad)?;
        self.yaw_var_rad2 = 0.0;
        self.origin = (x_m, y_m, yaw_enu_rad);
        Ok(())
    }

    /// Processes interleaved samples of both wheels (`wheel_index` 0 left, 1 right; `gyro_xyz` row-major rad/s;
    /// `accel_xyz` row-major m/s^2 with NaN rows where none, or None) and appends what they complete to `out`.
    /// Invalid arguments are refused before any sample is processed.
    pub fn feed(
        &mut self,
        t_s: &[f64],
        wheel_index: &[u8],
        gyro_xyz: &[f64],
        accel_xyz: Option<&[f64]>,
        out: &mut PipelineOutputs,
    ) -> Result<()> {
        if t_s.len() != wheel_index.len() || 3 * t_s.len() != gyro_xyz.len() {
            return Err(Error::Parameter(format!(
                "t_s ({}), wheel_index ({}) and gyro_rad_s ({} values, 3 per sample) differ in length",
                t_s.len(),
                wheel_index.len(),
                gyro_xyz.len()
            )));
        }
        check_rows(t_s.len(), gyro_xyz.len(), accel_xyz.map(<[f64]>::len))?;
        if wheel_index.iter().any(|&w| w > 1) {
            return Err(Error::Parameter(
                "wheel_index must be 0 (left) or 1 (right)".into(),
            ));
        }
        for (i, ((&t, &w), g)) in t_s
            .iter()
            .zip(wheel_index)
            .zip(gyro_xyz.chunks_exact(3))
            .enumerate()
        {
            let w = w as usize;
            let a = accel_row(accel_xyz, i);
            if let Some(s) = self.wheels[w].step(t, [g[0], g[1], g[2]], a, &mut out.speeds[w]) {
                self.bufs[w].push_back(s);
                self.advance(&mut out.odom);
            }
        }
        Ok(())
    }

    /// Dead reckoning over the grid points both wheels have reached (or the leading one by `SILENT_WHEEL_S`).
    #[inline]
    fn advance(&mut self, out: &mut OdometryOutputs) {
        let (Some(l), Some(r)) = (self.bufs[0].back(), self.bufs[1].back()) else {
            // both wheels must have started. Until then the started one keeps only its last SILENT_WHEEL_S
            // (bounded memory with a dead node); the grid starts at the later wheel's first sample anyway
            for b in &mut self.bufs {
                if let Some(t_last) = b.back().map(|p| p.t_s) {
                    while b.len() >= 2 && b[1].t_s <= t_last - SILENT_WHEEL_S {
                        b.pop_front();
                    }
                }
            }
            return;
        };
        let last_s = [l.t_s, r.t_s];
        let rate = self.output_rate_hz;
        let j_first = match self.j_next {
            Some(j) => j,
            None => {
                let t0 = self.bufs[0][0].t_s.max(self.bufs[1][0].t_s);
                first_grid_index(t0, rate, 0.0)
            }
        };
        let t_end = last_s[0]
            .min(last_s[1])
            .max(last_s[0].max(last_s[1]) - SILENT_WHEEL_S);
        if t_end < self.next_grid_t_s {
            return; // the next grid point is not reached (most samples)
        }
        let mut j = j_first;
        // both wheels silent for long (a host clock step moves every mapped time at once): held rows for the
        // last MAX_HELD_GAP_S only, not one per grid point of the whole silence
        let j_skip = (t_end * rate).floor() as i64 - (MAX_HELD_GAP_S * rate).round() as i64;
        if j_skip > j + 1 {
            for (w, b) in self.bufs.iter().enumerate() {
                let t = (j_skip - 1) as f64 / rate;
                self.s_grid_last_m[w] = Some(interp(b, t, |p| p.t_s, |p| p.s_m));
                self.inplane_grid_last[w] = interp_inplane(b, t);
            }
            self.diag.frozen_steps += (j_skip - j) as u64;
            j = j_skip;
        }
        while j as f64 / rate <= t_end {
            self.grid_step(j, &last_s, out);
            j += 1;
        }
        self.j_next = Some(j);
        self.next_grid_t_s = j as f64 / rate;
        if j > j_first {
            // keep from the last sample at or before the last grid point (the next step starts there)
            let t_keep = (j - 1) as f64 / rate;
            for b in &mut self.bufs {
                while b.len() >= 2 && b[1].t_s <= t_keep {
                    b.pop_front();
                }
            }
        }
    }

    /// The grid step (t_{j-1}, t_j]: wheel distances interpolated at t_j, increments into eq. 16; the heading
    /// from the heading filter (eqs. I16-I22).
    fn grid_step(&mut self, j: i64, last_s: &[f64; 2], out: &mut OdometryOutputs) {
        let rate = self.output_rate_hz;
        let tj = j as f64 / rate;
        let t_prev = (j - 1) as f64 / rate;
        let with_inplane = self.heading.settings().source != YawSource::Differential;
        let mut s_m = [0.0; 2];
        let mut ds_m = [0.0; 2];
        let mut inplane: [Option<YawRate>; 2] = [None, None];
        let mut frozen = false;
        for w in 0..2 {
            let b = &self.bufs[w];
            let s = interp(b, tj, |p| p.t_s, |p| p.s_m); // beyond the last sample: held
            s_m[w] = s;
            let first = self.s_grid_last_m[w].is_none();
            ds_m[w] = s - self.s_grid_last_m[w].unwrap_or(s); // the first grid point is emitted at the origin
            self.s_grid_last_m[w] = Some(s);
            if with_inplane {
                let q = interp_inplane(b, tj);
                if !first {
                    let fs = self.wheels[w].settings.sample_rate_hz;
                    inplane[w] = inplane_rate(&q, &self.inplane_grid_last[w], fs / rate);
                }
                self.inplane_grid_last[w] = q;
            }
            if tj > last_s[w] {
                self.diag.held_outputs[w] += 1;
            }
            // the step overlaps a long gap of this wheel, or lies beyond its last sample (silent)
            let i0 = b.partition_point(|p| p.t_s <= t_prev).saturating_sub(1);
            let i1 = b.partition_point(|p| p.t_s < tj);
            if i1 >= b.len() || b[i1].long_gaps != b[i0].long_gaps {
                frozen = true;
            }
        }
        let (x, y, yaw, yaw_rate, yaw_rate_var) = if frozen {
            self.diag.frozen_steps += 1;
            ds_m = [0.0; 2];
            let (x, y, yaw) = self.dr.update(0.0, 0.0);
            (x, y, yaw, 0.0, f64::INFINITY)
        } else {
            let dt_s = 1.0 / rate;
            let st = self.heading.step(dt_s, ds_m[0], ds_m[1], inplane);
            let var = st.yaw.variance_rad2_s2;
            self.yaw_var_rad2 += var * dt_s * dt_s;
            if st.eq16 {
                let (x, y, yaw) = self.dr.update(ds_m[0], ds_m[1]); // eq. 16
                let r = (ds_m[1] - ds_m[0]) * (rate / self.dr.track_width_m());
                (x, y, yaw, r, var)
            } else {
                // eq. I22: eq. 16 with the heading filter's yaw increment
                let r = st.yaw.rate_rad_s;
                let (x, y, yaw) = self.dr.update_heading(0.5 * (ds_m[0] + ds_m[1]), r * dt_s);
                (x, y, yaw, r, var)
            }
        };
        out.t_s.push(tj);
        out.x_m.push(x);
        out.y_m.push(y);
        out.yaw_enu_rad.push(yaw);
        out.v_m_s.push((ds_m[0] + ds_m[1]) * (0.5 * rate));
        out.yaw_rate_rad_s.push(yaw_rate);
        out.s_left_m.push(s_m[0]);
        out.s_right_m.push(s_m[1]);
        out.yaw_rate_var_rad2_s2.push(yaw_rate_var);
        out.yaw_var_rad2.push(self.yaw_var_rad2);
        self.diag.outputs += 1;
    }
}

/// The in-plane integrals of a wheel interpolated at `t` (eq. I16).
fn interp_inplane(b: &VecDeque<DistanceSample>, t: f64) -> [f64; 4] {
    std::array::from_fn(|k| interp(b, t, |p| p.t_s, |p| p.inplane[k]))
}

/// Eq. I16: a wheel's in-plane yaw rate over a grid step from its integrals at the step's ends (`q` now, `q0`
/// before) and the wheel's samples per step: the inverse-variance mean, with the white part of the variance
/// divided by the samples averaged (at least one). None when no locked sample weighs in the step.
fn inplane_rate(q: &[f64; 4], q0: &[f64; 4], samples_per_step: f64) -> Option<YawRate> {
    let d: [f64; 4] = std::array::from_fn(|k| q[k] - q0[k]);
    if d[0].is_nan() || d[0] <= 0.0 {
        return None;
    }
    let var = (d[2] + d[3] / samples_per_step.max(1.0)) / d[0];
    let rate = d[1] / d[0];
    (rate.is_finite() && var > 0.0 && var.is_finite()).then_some(YawRate {
        rate_rad_s: rate,
        variance_rad2_s2: var,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::test_rng::Gauss;

    const FS: f64 = 1660.0;
    const RADIUS_M: f64 = 0.1651;

    fn settings(axle_axis: AxleAxis, filter: RateFilterKind, fs: f64) -> WheelSettings {
        WheelSettings {
            axle_axis,
            radius_m: RADIUS_M,
            sample_rate_hz: fs,
            output_rate_hz: 100.0,
            noise: GyroNoise::lsm6ds33(),
            filter,
            standstill_window_s: 1.0,
            standstill_threshold_rad_s: 0.05,
            bias_init_min_s: 2.0,
            inplane: None,
        }
    }

    const KF: RateFilterKind = RateFilterKind::Kalman { q_omega: None };
    const RLS: RateFilterKind = RateFilterKind::Rls {
        forgetting_at_reference: 0.99,
    };

    /// A rim gyro through segments of (duration_s, wheel rate rad/s, axle bias rad/s) with 0.5 s ramps; axle +z.
    fn wheel_samples(
        fs: f64,
        segments: &[(f64, f64, f64)],
        t0: f64,
        seed: u64,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut rng = Gauss::new(seed);
        let mut t = Vec::new();
        let mut g = Vec::new();
        let mut start = 0.0;
        let mut prev = segments[0].1;
        let mut k = 0u64;
        for &(dur, w, b) in segments {
            while (k as f64) / fs < start + dur {
                let rel = k as f64 / fs;
                let ramp = ((rel - start) / 0.5).clamp(0.0, 1.0);
                let omega = prev + (w - prev) * ramp;
                t.push(t0 + rel);
                g.push(0.01 + 0.005 * rng.normal());
                g.push(-0.02 + 0.005 * rng.normal());
                g.push(b + omega + 0.005 * rng.normal());
                k += 1;
            }
            prev = w;
            start += dur;
        }
        (t, g)
    }

    /// Both wheels interleaved in time order (right wheel mounted -z, 0.3 ms later).
    fn two_wheels(segments: &[(f64, f64, f64)]) -> (Vec<f64>, Vec<u8>, Vec<f64>) {
        let (tl, gl) = wheel_samples(FS, segments, 100.0, 1);
        let (tr, mut gr) = wheel_samples(FS, segments, 100.0003, 2);
        for row in gr.chunks_exact_mut(3) {
            row[2] = -row[2];
        }
        let mut idx: Vec<(f64, u8, usize)> = tl
            .iter()
            .enumerate()
            .map(|(i, &t)| (t, 0u8, i))
            .chain(tr.iter().enumerate().map(|(i, &t)| (t, 1u8, i)))
            .collect();
        idx.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut t = Vec::new();
        let mut w = Vec::new();
        let mut g = Vec::new();
        for (ti, wi, i) in idx {
            t.push(ti);
            w.push(wi);
            let src = if wi == 0 { &gl } else { &gr };
            g.extend_from_slice(&src[3 * i..3 * i + 3]);
        }
        (t, w, g)
    }

    fn odometry(filter: RateFilterKind) -> OdometryPipeline {
        let l = WheelPipeline::new(settings(AxleAxis::PlusZ, filter, FS)).unwrap();
        let r = WheelPipeline::new(settings(AxleAxis::MinusZ, filter, FS)).unwrap();
        OdometryPipeline::new(l, r, 0.555).unwrap()
    }

    fn feed_chunks(
        p: &mut OdometryPipeline,
        t: &[f64],
        w: &[u8],
        g: &[f64],
        sizes: &[usize],
    ) -> PipelineOutputs {
        let mut out = PipelineOutputs::default();
        let mut i = 0;
        let mut k = 0;
        while i < t.len() {
            let n = sizes[k % sizes.len()].min(t.len() - i);
            p.feed(
                &t[i..i + n],
                &w[i..i + n],
                &g[3 * i..3 * (i + n)],
                None,
                &mut out,
            )
            .unwrap();
            i += n;
            k += 1;
        }
        out
    }

    const STOP_GO: [(f64, f64, f64); 4] = [
        (4.0, 0.0, 0.15),
        (5.0, 12.0, 0.15),
        (4.0, 0.0, 0.11),
        (4.0, 12.0, 0.11),
    ];

    #[test]
    fn any_chunking_gives_bit_identical_outputs_and_diagnostics() {
        let (t, w, g) = two_wheels(&STOP_GO);
        for filter in [KF, RLS] {
            let mut one = odometry(filter);
            let a = feed_chunks(&mut one, &t, &w, &g, &[t.len()]);
            let mut rng = Gauss::new(9);
            let sizes: Vec<usize> = (0..500)
                .map(|_| 1 + (rng.uniform() * 60.0) as usize)
                .collect();
            let mut many = odometry(filter);
            let b = feed_chunks(&mut many, &t, &w, &g, &sizes);
            assert!(a.odom.len() > 1500 && a.speeds[0].len() > 1500);
            assert_eq!(a, b); // f64 ==: bit for bit (no NaN in the outputs)
            for i in 0..2 {
                assert_eq!(
                    one.wheels()[i].diagnostics(),
                    many.wheels()[i].diagnostics()
                );
            }
            assert_eq!(one.diagnostics(), many.diagnostics());
            assert_eq!(one.pose(), many.pose());
        }
    }

    #[test]
    fn standstills_initialise_and_reseed_the_bias_and_zero_the_rate() {
        let (t, g) = wheel_samples(FS, &STOP_GO, 100.0, 3);
        let mut p = WheelPipeline::new(settings(AxleAxis::PlusZ, KF, FS)).unwrap();
        let mut out = SpeedOutputs::default();
        p.feed(&t, &g, None, &mut out).unwrap();
        let d = p.diagnostics();
        assert_eq!(d.bias_reseeds, 2, "{:?}", d.bias_reseed_list);
        let [r0, r1] = [d.bias_reseed_list[0], d.bias_reseed_list[1]];
        assert!(
            (r0[0] - 104.0).abs() < 0.1 && (r1[0] - 113.0).abs() < 0.1,
            "{r0:?} {r1:?}"
        );
        assert!(
            (r0[1] - 0.15).abs() < 1e-3 && (r1[1] - 0.11).abs() < 1e-3,
            "{r0:?} {r1:?}"
        );
        assert_eq!(d.bias_rad_s, Some(r1[1]));
        for i in 0..out.len() {
            let rel = out.t_s[i] - 100.0;
            if (0.11..3.9).contains(&rel) || (10.55..12.9).contains(&rel) {
                assert_eq!(out.omega_rad_s[i], 0.0, "at {rel}");
                assert_eq!(out.speed_m_s[i], 0.0);
            }
            if (2.0..3.9).contains(&rel) {
                assert!((out.bias_rad_s[i] - 0.15).abs() < 2e-3, "at {rel}");
            }
            if (14.0..16.9).contains(&rel) {
                // cruising on the re-seeded bias
                assert!((out.bias_rad_s[i] - 0.11).abs() < 2e-3, "at {rel}");
                assert!((out.omega_rad_s[i] - 12.0).abs() < 0.05, "at {rel}");
            }
        }
        // a stop shorter than bias_init_min_s does not re-seed
        let short = [
            (4.0, 0.0, 0.05),
            (3.0, 10.0, 0.05),
            (1.5, 0.0, 0.05),
            (3.0, 10.0, 0.05),
        ];
        let (t, g) = wheel_samples(FS, &short, 0.0, 4);
        let mut p = WheelPipeline::new(settings(AxleAxis::PlusZ, RLS, FS)).unwrap();
        p.feed(&t, &g, None, &mut SpeedOutputs::default()).unwrap();
        assert_eq!(p.diagnostics().bias_reseeds, 1);
        assert_eq!(p.diagnostics().standstill_runs, 2);
    }

    #[test]
    fn a_long_gap_holds_distance_and_pose_and_skips_outputs() {
        let segs = [(3.0, 0.0, 0.02), (8.0, 10.0, 0.02)];
        let (t, w, g) = two_wheels(&segs);
        let (g0, g1) = (106.0, 107.5);
        let keep: Vec<usize> = (0..t.len())
            .filter(|&i| !(w[i] == 0 && t[i] > g0 && t[i] < g1))
            .collect();
        let t2: Vec<f64> = keep.iter().map(|&i| t[i]).collect();
        let w2: Vec<u8> = keep.iter().map(|&i| w[i]).collect();
        let gy: Vec<f64> = keep
            .iter()
            .flat_map(|&i| g[3 * i..3 * i + 3].to_vec())
            .collect();
        let mut p = odometry(KF);
        let out = feed_chunks(&mut p, &t2, &w2, &gy, &[37]);
        let dl = p.wheels()[0].diagnostics();
        assert_eq!(dl.long_gaps, 1);
        assert_eq!(p.wheels()[1].diagnostics().long_gaps, 0);
        assert!(dl.long_gap_list[0][0] <= g0 && dl.long_gap_list[0][1] >= g1);
        assert!(dl.outputs_skipped_gap >= 149);
        assert!(!out.speeds[0]
            .t_s
            .iter()
            .any(|&x| x > g0 + 0.01 && x < g1 - 0.01));
        let o = &out.odom;
        let inside: Vec<usize> = (0..o.len())
            .filter(|&i| o.t_s[i] > g0 + 0.02 && o.t_s[i] < g1 - 0.02)
            .collect();
        assert!(inside.len() > 140);
        let first = inside[0];
        for &i in &inside {
            assert_eq!(o.s_left_m[i], o.s_left_m[first]);
            assert_eq!(o.x_m[i], o.x_m[first]);
            assert_eq!(o.yaw_enu_rad[i], o.yaw_enu_rad[first]);
            assert_eq!(o.v_m_s[i], 0.0);
        }
        assert!(o.s_right_m[*inside.last().unwrap()] - o.s_right_m[first] > 2.0);
        assert!(p.diagnostics().frozen_steps >= 148);
        // the grid continues through the gap
        for k in 1..o.len() {
            assert_eq!(
                (o.t_s[k] * 100.0).round() - (o.t_s[k - 1] * 100.0).round(),
                1.0
            );
        }
    }

    #[test]
    fn a_radius_changed_mid_run_keeps_the_distance_and_scales_what_follows() {
        let segs = [(3.0, 0.0, 0.02), (8.0, 10.0, 0.02)];
        let (t, w, g) = two_wheels(&segs);
        let half = t.iter().position(|&x| x > t[0] + 7.0).unwrap();
        let mut p = odometry(KF);
        let mut a = PipelineOutputs::default();
        p.feed(&t[..half], &w[..half], &g[..3 * half], None, &mut a)
            .unwrap();
        let r = p.wheels()[0].settings().radius_m;
        assert!(p.set_radii_m(-1.0, 0.3).is_err());
        p.set_radii_m(0.97 * r, 0.97 * r).unwrap();
        let mut b = PipelineOutputs::default();
        p.feed(&t[half..], &w[half..], &g[3 * half..], None, &mut b)
            .unwrap();
        let (sa, sb) = (&a.odom.s_left_m, &b.odom.s_left_m);
        let step_a = sa[sa.len() - 1] - sa[sa.len() - 2];
        let first_step = sb[0] - sa[sa.len() - 1];
        assert!((first_step - step_a).abs() < 0.05 * step_a); // no jump at the change
        let step_b = sb[sb.len() - 1] - sb[sb.len() - 2];
        assert!((step_b / step_a - 0.97).abs() < 0.01, "{step_b} {step_a}");
        let (va, vb) = (&a.speeds[0].speed_m_s, &b.speeds[0].speed_m_s);
        assert!((vb[vb.len() - 1] / va[va.len() - 1] - 0.97).abs() < 0.01);
    }

    #[test]
    fn a_silent_wheel_does_not_stall_the_odometry() {
        let segs = [(3.0, 0.0, 0.02), (6.0, 8.0, 0.02)];
        let (t, w, g) = two_wheels(&segs);
        let keep: Vec<usize> = (0..t.len())
            .filter(|&i| !(w[i] == 1 && t[i] > 105.0))
            .collect();
        let t2: Vec<f64> = keep.iter().map(|&i| t[i]).collect();
        let w2: Vec<u8> = keep.iter().map(|&i| w[i]).collect();
        let gy: Vec<f64> = keep
            .iter()
            .flat_map(|&i| g[3 * i..3 * i + 3].to_vec())
            .collect();
        let mut p = odometry(KF);
        let out = feed_chunks(&mut p, &t2, &w2, &gy, &[t2.len()]);
        let o = &out.odom;
        let t_left_end = *t.last().unwrap() - 0.001;
        assert!(*o.t_s.last().unwrap() > t_left_end - SILENT_WHEEL_S - 0.02);
        assert!(p.diagnostics().held_outputs[1] > 250);
        assert_eq!(p.diagnostics().held_outputs[0], 0);
        let after: Vec<usize> = (0..o.len()).filter(|&i| o.t_s[i] > 105.02).collect();
        assert!(after
            .iter()
            .all(|&i| o.x_m[i] == o.x_m[after[0]] && o.s_right_m[i] == o.s_right_m[after[0]]));
    }

    #[test]
    fn bad_samples_are_dropped_and_bad_arguments_refused() {
        let segs = [(3.0, 0.0, 0.02), (3.0, 5.0, 0.02)];
        let (t, g) = wheel_samples(400.0, &segs, 0.0, 5);
        let (mut tb, mut gb) = (t.clone(), g.clone());
        tb[500] = tb[499]; // duplicate
        tb[900] = tb[850]; // backwards
        tb[1000] = f64::NAN;
        gb[3 * 1100 + 1] = f64::INFINITY;
        let s = settings(AxleAxis::PlusZ, KF, 400.0);
        let mut a = WheelPipeline::new(s.clone()).unwrap();
        let mut out_a = SpeedOutputs::default();
        a.feed(&tb, &gb, None, &mut out_a).unwrap();
        let bad = [500, 900, 1000, 1100];
        let keep: Vec<usize> = (0..t.len()).filter(|i| !bad.contains(i)).collect();
        let t2: Vec<f64> = keep.iter().map(|&i| t[i]).collect();
        let g2: Vec<f64> = keep
            .iter()
            .flat_map(|&i| g[3 * i..3 * i + 3].to_vec())
            .collect();
        let mut b = WheelPipeline::new(s.clone()).unwrap();
        let mut out_b = SpeedOutputs::default();
        b.feed(&t2, &g2, None, &mut out_b).unwrap();
        assert_eq!(a.diagnostics().dropped, 4);
        assert_eq!(out_a, out_b);
        assert!(a.feed(&[1.0], &[0.0; 2], None, &mut out_a).is_err());
        let mut p = odometry(KF);
        let mut out = PipelineOutputs::default();
        let e = p.feed(&[1.0], &[2], &[0.0; 3], None, &mut out).unwrap_err();
        assert!(e.to_string().contains("wheel_index"), "{e}");
        let e = p
            .feed(&[1.0, 2.0], &[0], &[0.0; 3], None, &mut out)
            .unwrap_err();
        assert!(e.to_string().contains("length"), "{e}");
        assert!(WheelPipeline::new(WheelSettings {
            sample_rate_hz: 0.0,
            ..s.clone()
        })
        .is_err());
        let other = WheelPipeline::new(WheelSettings {
            output_rate_hz: 50.0,
            ..s.clone()
        })
        .unwrap();
        assert!(OdometryPipeline::new(WheelPipeline::new(s).unwrap(), other, 0.5).is_err());
    }

    #[test]
    fn a_host_clock_step_does_not_flood_the_odometry() {
        let (t, w, g) = two_wheels(&[(3.0, 0.0, 0.1), (3.0, 5.0, 0.1)]);
        let n = t.len() / 2;
        let mut t2 = t.clone();
        for v in &mut t2[n..] {
            *v += 3600.0; // both wheels' mapped times jump by an hour
        }
        let mut p = odometry(KF);
        let mut out = PipelineOutputs::default();
        p.feed(&t2, &w, &g, None, &mut out).unwrap();
        let rows = out.odom.t_s.len();
        assert!(
            rows < 600 + (MAX_HELD_GAP_S * 100.0) as usize + 150,
            "{rows} rows"
        ); // not 360,000
        assert!(out.odom.t_s.windows(2).all(|d| d[1] > d[0]));
        let d = p.diagnostics();
        assert!(d.frozen_steps >= 359_000, "{}", d.frozen_steps);
        // the distance driven after the step still counts
        assert!(out.odom.s_left_m.last().unwrap() > &1.0);
        // absurd times are dropped, not looped over
        let before = p.wheels[0].diagnostics().dropped;
        p.feed(&[1e300, -1e300], &[0, 0], &[0.0; 6], None, &mut out)
            .unwrap();
        assert_eq!(p.wheels[0].diagnostics().dropped, before + 2);
    }

    #[test]
    fn a_wheel_that_never_starts_costs_bounded_memory() {
        let segs = [(3.0, 0.0, 0.02), (60.0, 5.0, 0.02)];
        let (t, g) = wheel_samples(FS, &segs, 10.0, 7);
        let mut p = odometry(KF);
        let mut out = PipelineOutputs::default();
        let w = vec![0u8; t.len()];
        p.feed(&t, &w, &g, None, &mut out).unwrap();
        assert!(out.odom.t_s.is_empty() && !out.speeds[0].t_s.is_empty());
        let held = p.bufs[0].len();
        assert!(
            held as f64 <= SILENT_WHEEL_S * FS + 2.0,
            "{held} samples held"
        );
        // the other wheel starts: odometry from its first sample on, the first wheel's distances continue
        let t1 = t.last().unwrap() + 0.0003;
        let (tr, gr) = wheel_samples(FS, &[(2.0, 0.0, -0.01)], t1, 8);
        let n = tr.len().min(1000);
        let (mut tt, mut ww, mut gg) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..n {
            let tl = t1 - 0.0003 + (k + 1) as f64 / FS;
            tt.extend([tl, tr[k]]);
            ww.extend([0u8, 1u8]);
            gg.extend_from_slice(&g[g.len() - 3..]);
            gg.extend_from_slice(&gr[3 * k..3 * k + 3]);
        }
        p.feed(&tt, &ww, &gg, None, &mut out).unwrap();
        assert!(!out.odom.t_s.is_empty() && out.odom.t_s[0] >= tr[0]);
    }

    #[test]
    fn rls_forgetting_keeps_its_memory_in_seconds() {
        let p = WheelPipeline::new(settings(AxleAxis::PlusZ, RLS, 120.0)).unwrap();
        let lambda = p.rls_forgetting_per_sample().unwrap();
        let memory_s = 1.0 / ((1.0 - lambda) * 120.0);
        // exp(-1 / memory): the same decay per second; 1 / (1 - lambda) approximates it within ~7 % here
        assert!(
            (memory_s / (1.0 / (0.01 * 1660.0)) - 1.0).abs() < 0.1,
            "{memory_s}"
        );
        assert!(WheelPipeline::new(settings(AxleAxis::PlusZ, KF, 120.0))
            .unwrap()
            .rls_forgetting_per_sample()
            .is_none());
    }

    const CAR_FS: f64 = 200.0;
    const CAR_TRACK_M: f64 = 1.5;
    const CAR_RADIUS_M: f64 = 0.3;
    const CAR_FINE_S: f64 = 1e-3;

    /// Speed of the synthetic car (m/s): standing 6 s, then cycles of 100 s: 2 s ramp to 8 m/s, 86 s at 8 m/s, 2 s
    /// ramp down, 10 s standing.
    fn car_speed(t: f64) -> f64 {
        if t < 6.0 {
            return 0.0;
        }
        let c = (t - 6.0) % 100.0;
        8.0 * if c < 2.0 {
            c / 2.0
        } else if c < 88.0 {
            1.0
        } else {
            (1.0 - (c - 88.0) / 2.0).max(0.0)
        }
    }

    /// Yaw rate of the synthetic car (rad/s): a 40 s sine, scaled with the speed (no turn while standing).
    fn car_yaw_rate(t: f64) -> f64 {
        0.2 * (std::f64::consts::TAU * t / 40.0).sin() * car_speed(t) / 8.0
    }

    /// The truth on a fine grid (CAR_FINE_S): (yaw, x, y) integrated from t = 0.
    fn car_truth(duration_s: f64) -> Vec<[f64; 3]> {
        let n = (duration_s / CAR_FINE_S) as usize + 2;
        let mut out = Vec::with_capacity(n);
        let (mut psi, mut x, mut y) = (0.0f64, 0.0f64, 0.0f64);
        for k in 0..n {
            out.push([psi, x, y]);
            let t = (k as f64 + 0.5) * CAR_FINE_S;
            let d_psi = car_yaw_rate(t) * CAR_FINE_S;
            let mid = psi + 0.5 * d_psi;
            x += car_speed(t) * CAR_FINE_S * mid.cos();
            y += car_speed(t) * CAR_FINE_S * mid.sin();
            psi += d_psi;
        }
        out
    }

    /// Both rear wheels of the car with hub IMUs at CAR_FS (model of docs/inplane.md eqs. I2-I4: the yaw rate along
    /// up in the in-plane axes, gravity and the longitudinal acceleration in the accelerometer), interleaved in
    /// time order (left +z, right -z, 1 ms later). The right wheel's true radius is the configured one over
    /// `1 + eps`: its distances read `1 + eps` too long. Gyro noise 0.005 rad/s, accelerometer 0.2 m/s^2, axle bias
    /// 0.004 rad/s, in-plane biases of a few 0.01 rad/s.
    fn car(duration_s: f64, eps: f64, seed: u64) -> (Vec<f64>, Vec<u8>, Vec<f64>, Vec<f64>) {
        use nalgebra::Complex;
        let mut rng = Gauss::new(seed);
        let n = (duration_s * CAR_FS) as usize;
        let mut rows: Vec<(f64, u8, [f64; 3], [f64; 3])> = Vec::with_capacity(2 * n);
        for (w, (axis, t_off, radius, bias)) in [
            (
                AxleAxis::PlusZ,
                0.0,
                CAR_RADIUS_M,
                Complex::new(0.03, -0.02),
            ),
            (
                AxleAxis::MinusZ,
                0.001,
                CAR_RADIUS_M / (1.0 + eps),
                Complex::new(-0.01, 0.04),
            ),
        ]
        .into_iter()
        .enumerate()
        {
            let (i_ax, sign) = axis.index_and_sign();
            let (i1, i2) = if sign > 0.0 {
                ((i_ax + 1) % 3, (i_ax + 2) % 3)
            } else {
                ((i_ax + 2) % 3, (i_ax + 1) % 3)
            };
            let side = if w == 0 { -0.5 } else { 0.5 };
            let wheel_rate =
                |t: f64| (car_speed(t) + side * car_yaw_rate(t) * CAR_TRACK_M) / radius;
            let mut theta = 0.7 * w as f64;
            for k in 0..n {
                let t = t_off + k as f64 / CAR_FS;
                let omega = wheel_rate(t);
                let alpha = (wheel_rate(t + 1e-3) - wheel_rate(t - 1e-3)) / 2e-3;
                let up = Complex::from_polar(1.0, theta);
                let gin = bias + up * car_yaw_rate(t); // eq. I2
                let ain = Complex::new(crate::inplane::GRAVITY_M_S2, radius * alpha) * up; // eq. I3
                let (mut g, mut a) = ([0.0; 3], [0.0; 3]);
                g[i_ax] = sign * (omega + 0.004);
                g[i1] = gin.re;
                g[i2] = gin.im;
                a[i1] = ain.re;
                a[i2] = ain.im;
                let g = g.map(|v| v + 0.005 * rng.normal());
                let a = a.map(|v| v + 0.2 * rng.normal());
                rows.push((100.0 + t, w as u8, g, a));
                // eq. I7: up turns at -omega in the sensor frame (midpoint rate over the sample interval)
                theta -= wheel_rate(t + 0.5 / CAR_FS) / CAR_FS;
            }
        }
        rows.sort_by(|a, b| a.0.total_cmp(&b.0));
        let t = rows.iter().map(|r| r.0).collect();
        let w = rows.iter().map(|r| r.1).collect();
        let g = rows.iter().flat_map(|r| r.2).collect();
        let a = rows.iter().flat_map(|r| r.3).collect();
        (t, w, g, a)
    }

    fn car_pipeline(source: YawSource) -> OdometryPipeline {
        let wheel = |axis| {
            let mut s = settings(axis, KF, CAR_FS);
            s.radius_m = CAR_RADIUS_M;
            WheelPipeline::new(s).unwrap()
        };
        let heading = HeadingSettings::new(source);
        OdometryPipeline::with_heading(
            wheel(AxleAxis::PlusZ),
            wheel(AxleAxis::MinusZ),
            CAR_TRACK_M,
            heading,
        )
        .unwrap()
    }

    /// Max heading error (rad) and max position error over distance travelled from 50 m on (DR started at the
    /// truth's pose at the first row).
    fn car_errors(o: &OdometryOutputs, truth: &[[f64; 3]]) -> (f64, f64) {
        let at = |t: f64| truth[((t - 100.0) / CAR_FINE_S).round() as usize];
        let p0 = at(o.t_s[0]);
        let (c, s) = (p0[0].cos(), p0[0].sin());
        let (mut yaw_err, mut pos_err, mut dist, mut last) = (0.0f64, 0.0f64, 0.0, p0);
        for i in 0..o.len() {
            let p = at(o.t_s[i]);
            dist += (p[1] - last[1]).hypot(p[2] - last[2]);
            last = p;
            let e = crate::odometry::wrap_angle(o.yaw_enu_rad[i] + p0[0] - p[0]);
            yaw_err = yaw_err.max(e.abs());
            let (x, y) = (
                p0[1] + c * o.x_m[i] - s * o.y_m[i],
                p0[2] + s * o.x_m[i] + c * o.y_m[i],
            );
            if dist >= 50.0 {
                pos_err = pos_err.max((x - p[1]).hypot(y - p[2]) / dist);
            }
        }
        (yaw_err, pos_err)
    }

    #[test]
    fn inplane_heading_removes_the_drift_of_a_relative_scale_error() {
        let duration = 300.0;
        let (t, w, g, a) = car(duration, 0.004, 11);
        let truth = car_truth(duration + 1.0);
        let mut diff = car_pipeline(YawSource::Differential);
        let mut out_diff = PipelineOutputs::default();
        diff.feed(&t, &w, &g, Some(&a), &mut out_diff).unwrap();
        let mut auto = car_pipeline(YawSource::Auto);
        let mut out_auto = PipelineOutputs::default();
        auto.feed(&t, &w, &g, Some(&a), &mut out_auto).unwrap();
        let mut inpl = car_pipeline(YawSource::InPlane);
        let mut out_inpl = PipelineOutputs::default();
        inpl.feed(&t, &w, &g, Some(&a), &mut out_inpl).unwrap();
        let (yaw_d, pos_d) = car_errors(&out_diff.odom, &truth);
        let (yaw_a, pos_a) = car_errors(&out_auto.odom, &truth);
        let (yaw_i, pos_i) = car_errors(&out_inpl.odom, &truth);
        // 0.4 % at 8 m/s on 1.5 m: 0.021 rad/s while rolling
        assert!(
            yaw_d > 2.0 && pos_d > 0.3,
            "differential {yaw_d} rad, {pos_d}"
        );
        assert!(yaw_a < 0.03 && pos_a < 0.005, "auto {yaw_a} rad, {pos_a}");
        assert!(
            yaw_i < 0.03 && pos_i < 0.005,
            "inplane {yaw_i} rad, {pos_i}"
        );
        let h = auto.heading();
        assert!(
            (h.relative_scale() - 0.004).abs() < 3e-4,
            "{} +- {}",
            h.relative_scale(),
            h.relative_scale_sigma()
        );
        assert!(h.diagnostics().fit_steps > 20_000);
        for p in [&auto, &inpl] {
            for wp in p.wheels() {
                let ip = wp.inplane().expect("in-plane running");
                assert!(ip.locked() && ip.tilt_rad() < 0.01, "{}", ip.tilt_rad());
                assert_eq!(wp.diagnostics().accel_samples, wp.diagnostics().samples);
            }
        }
        assert!(diff.wheels().iter().all(|wp| wp.inplane().is_none()));
        // the variance columns: finite while rolling, the accumulated heading variance growing
        let o = &out_auto.odom;
        assert!(o.yaw_rate_var_rad2_s2.iter().all(|&v| v > 0.0 && v < 1e-2));
        assert!(o.yaw_var_rad2.windows(2).all(|v| v[1] >= v[0]));
        assert!(o.yaw_var_rad2.last().unwrap() > &0.0);
        // the speeds: in-plane active, untilted sensors: the axle scale is 1 to 1e-4
        for k in 0..2 {
            let (sa, sd) = (&out_auto.speeds[k], &out_diff.speeds[k]);
            assert_eq!(sa.t_s, sd.t_s);
            for i in 0..sa.len() {
                assert!(
                    (sa.speed_m_s[i] - sd.speed_m_s[i]).abs()
                        <= 1e-4 * sd.speed_m_s[i].abs() + 1e-12
                );
            }
        }
    }

    #[test]
    fn the_corrected_differential_carries_the_heading_when_the_accelerometer_stops() {
        let duration = 300.0;
        let (t, w, g, mut a) = car(duration, 0.004, 15);
        let truth = car_truth(duration + 1.0);
        let cut = t.partition_point(|&x| x < 100.0 + 150.0);
        a[3 * cut..].fill(f64::NAN);
        let mut p = car_pipeline(YawSource::Auto);
        let mut out = PipelineOutputs::default();
        p.feed(&t, &w, &g, Some(&a), &mut out).unwrap();
        let (yaw_err, pos_err) = car_errors(&out.odom, &truth);
        assert!(
            yaw_err < 0.05 && pos_err < 0.005,
            "{yaw_err} rad, {pos_err}"
        );
        let d = p.heading().diagnostics();
        // 150 s less INPLANE_ACCEL_MAX_AGE_S and the standstills, at 100 Hz
        assert!(d.corrected_differential_steps > 12_000, "{d:?}");
        let o = &out.odom;
        let late: Vec<usize> = (0..o.len()).filter(|&i| o.t_s[i] > 252.0).collect();
        assert!(late.iter().all(|&i| o.yaw_rate_var_rad2_s2[i] > 0.0));
    }

    #[test]
    fn without_accelerometer_the_inplane_sources_give_eq16_bit_for_bit() {
        let (t, w, g, a) = car(60.0, 0.004, 12);
        let nan = vec![f64::NAN; a.len()];
        let mut reference = car_pipeline(YawSource::Differential);
        let mut want = PipelineOutputs::default();
        reference.feed(&t, &w, &g, None, &mut want).unwrap();
        for source in [YawSource::Auto, YawSource::InPlane, YawSource::Differential] {
            for accel in [None, Some(&nan[..])] {
                let mut p = car_pipeline(source);
                let mut got = PipelineOutputs::default();
                p.feed(&t, &w, &g, accel, &mut got).unwrap();
                assert_eq!(got, want, "{source} {}", accel.is_some());
                assert!(!p.heading().inplane_seen());
            }
        }
        // the source differential ignores the accelerometer
        let mut p = car_pipeline(YawSource::Differential);
        let mut got = PipelineOutputs::default();
        p.feed(&t, &w, &g, Some(&a), &mut got).unwrap();
        assert_eq!(got, want);
        // the accelerometer from the middle on: identical until the first accelerometer sample
        let half = t.len() / 2;
        let mut late = nan.clone();
        late[3 * half..].copy_from_slice(&a[3 * half..]);
        let mut p = car_pipeline(YawSource::Auto);
        let mut got = PipelineOutputs::default();
        p.feed(&t, &w, &g, Some(&late), &mut got).unwrap();
        assert!(p.heading().inplane_seen());
        let n_same = got.odom.t_s.iter().filter(|&&x| x < t[half] - 0.02).count();
        assert!(n_same > 2000);
        assert_eq!(
            got.odom.yaw_enu_rad[..n_same],
            want.odom.yaw_enu_rad[..n_same]
        );
        assert_eq!(got.odom.x_m[..n_same], want.odom.x_m[..n_same]);
        assert_ne!(got.odom.yaw_enu_rad, want.odom.yaw_enu_rad);
    }

    #[test]
    fn inplane_heading_is_independent_of_the_chunking() {
        let (t, w, g, mut a) = car(40.0, 0.004, 13);
        // the accelerometer at a quarter of the gyro rate
        for (i, row) in a.chunks_exact_mut(3).enumerate() {
            if i % 4 != 0 {
                row.fill(f64::NAN);
            }
        }
        let mut one = car_pipeline(YawSource::Auto);
        let mut want = PipelineOutputs::default();
        one.feed(&t, &w, &g, Some(&a), &mut want).unwrap();
        let mut many = car_pipeline(YawSource::Auto);
        let mut got = PipelineOutputs::default();
        let mut rng = Gauss::new(14);
        let mut i = 0;
        while i < t.len() {
            let n = (1 + (rng.uniform() * 300.0) as usize).min(t.len() - i);
            let r = i..i + n;
            let r3 = 3 * i..3 * (i + n);
            many.feed(&t[r.clone()], &w[r], &g[r3.clone()], Some(&a[r3]), &mut got)
                .unwrap();
            i += n;
        }
        assert_eq!(got, want);
        assert!(one.heading().diagnostics().inplane_steps > 2000);
        assert_eq!(one.heading().diagnostics(), many.heading().diagnostics());
        assert_eq!(
            one.heading().relative_scale(),
            many.heading().relative_scale()
        );
        let mut bad = car_pipeline(YawSource::Auto);
        let e = bad
            .feed(&t[..2], &w[..2], &g[..6], Some(&a[..3]), &mut got)
            .unwrap_err();
        assert!(e.to_string().contains("accel_m_s2"), "{e}");
    }

    #[test]
    fn rint_small_rounds_half_to_even_like_numpy() {
        for &x in &[
            0.5,
            1.5,
            2.5,
            -0.5,
            -1.5,
            1e-300,
            0.49999999999999994,
            167772.16,
            -1234567.5,
            3.7,
            -3.7,
        ] {
            assert_eq!(rint_small(x), x.round_ties_even(), "{x}");
        }
        let mut rng = Gauss::new(3);
        for _ in 0..100_000 {
            let x = rng.normal() * 1e6;
            assert_eq!(rint_small(x), x.round_ties_even(), "{x}");
        }
    }

    #[test]
    fn grid_indices_and_interpolation() {
        for &(t0, rate, off) in &[(1000.0037, 100.0, -0.5), (0.3, 10.0, 0.0), (-2.5, 4.0, 0.5)] {
            let j = first_grid_index(t0, rate, off);
            assert!((j as f64 + off) / rate >= t0 && ((j - 1) as f64 + off) / rate < t0);
        }
        let b: VecDeque<(f64, f64)> = [(0.0, 1.0), (1.0, 3.0), (3.0, 3.0)].into_iter().collect();
        let f = |x| interp(&b, x, |p| p.0, |p| p.1);
        assert_eq!(f(-1.0), 1.0);
        assert_eq!(f(0.5), 2.0);
        assert_eq!(f(1.0), 3.0);
        assert_eq!(f(9.0), 3.0);
    }
}
