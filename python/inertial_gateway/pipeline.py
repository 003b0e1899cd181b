"""The estimation pipeline shared by the daemon, offline processing (`process`) and replay (paper section III).

Per wheel (`WheelPipeline`):

1. the signed axle-axis rate of the 3-axis rim gyro (`speedcore.axle_rate`, vehicle.toml ``axle_axis``);
2. standstill detection: the 3-axis gyro is quiet over the trailing ``filt.standstill_window_s`` (at the start of the
   stream: over the samples so far, from `STANDSTILL_START_S`; every axis' standard deviation and the axle rate's
   deviation from the window mean below ``filt.standstill_threshold_rad_s``) and the
   window's mean axle rate is the known bias (within the threshold; before the first bias is known, within
   `INITIAL_BIAS_MAX_RAD_S`, so that a wheel cruising at constant speed is not taken for a standing one);
3. static bias initialisation during every standstill (`speedcore.BiasInit`, eqs. 1-3, on the samples flagged as
   standing except the last `STILL_END_GUARD_S`, where the wheel may already creep), which re-seeds the rate filter's bias when the standstill ends if it lasted at least
   ``filt.bias_init_min_s`` (detection window included; at least half a window flagged), at the start and at every
   later stop; while standing, the output rate is zero and the bias output is the standstill estimate;
4. the rate filter on the axle rate: `speedcore.KalmanRate` (eqs. 4-12) or `speedcore.RlsRate` (eqs. 13-14) per
   ``filt.kind`` (the RLS forgetting factor is configured per sample at 1660 Hz and rescaled to the data's rate,
   keeping its memory in seconds);
5. output at ``filt.output_rate_hz`` on the grid t_j = j / rate of the common clock: each output is the average over
   [t_j - T/2, t_j + T/2] (T = 1 / rate) of the per-sample estimate, taken as the difference of its running integral
   (trapezoids on the wheel's own timestamps) interpolated at the interval edges. Speed = omega * effective radius.

Both wheels (`OdometryPipeline`): each wheel's cumulative distance (the same integral times the radius) is
interpolated onto the common grid t_j, and the increments feed `speedcore.DeadReckoning` (eq. 16).

Radio gaps: a wheel's sample interval longer than `GAP_BRIDGE_S` is not bridged: the wheel's distance is held over it
(no distance is invented), no speed is output for grid intervals that overlap it, and it is listed in
`diagnostics()`. Dead reckoning then holds the vehicle's pose over the grid steps that overlap a long gap of either
wheel (both wheels' increments dropped: holding one wheel while the other rolls would invent a turn); the cumulative
wheel distances still report what each wheel measured. Shorter gaps (lost packets) are bridged by the trapezoid. If
one wheel stays silent for `SILENT_WHEEL_S` while the other keeps sending, the odometry grid advances with the pose
held.

Chunking: every step is causal and carries its state across calls (windows on integer counts, sequential cumulative
sums continued from the carried value, interval outputs only once complete), so feeding a recording in one call or in
any chunks gives bit-identical outputs. Python never loops per sample: per call, a handful of numpy passes and batch
calls into speedcore, split only at standstill boundaries.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from . import speedcore
from .config import WHEEL_NAMES, FilterConfig, VehicleConfig, WheelConfig

F64 = npt.NDArray[np.float64]

_interp = np.interp  # public numpy only (a private compiled entry point would save a few us per call)
_clip = np.clip

GAP_BRIDGE_S = 0.5  # a per-wheel sample gap longer than this is not bridged: distance held, gap reported
SILENT_WHEEL_S = 1.0  # odometry advances with one wheel silent this long (its distance held)
STANDSTILL_START_S = 0.1  # at the start of a stream, standstill is judged on the samples so far from this long on
STILL_END_GUARD_S = 0.25  # the last flagged samples of a standstill are not used for the bias: the wheel may creep
INITIAL_BIAS_MAX_RAD_S = 0.2  # before the first bias estimate: largest |mean axle rate| taken as standing still
RLS_REFERENCE_RATE_HZ = 1660.0  # filt.rls_forgetting is per sample at this rate (the paper's)
GAP_FACTOR = 1.5  # a sample interval above this many nominal periods counts as a (radio) gap
WINDOW_SPAN_FACTOR = 1.5  # a standstill window spanning more than this times its length (a gap inside) is not used
_QUANT_RAD_S = 1e-5  # standstill statistics on integer counts of this size: exact sliding sums, chunk invariant
_QUANT_MAX = 1 << 24
_MAX_LISTED = 50  # gaps / bias events listed in diagnostics (all are counted)
_EDGE_OFFSETS = np.array([[0.5], [-0.5], [0.0]])  # grid offsets of an output interval's edges and centre


# ---------------------------------------------------------------------------------------------------- batches


def _empty() -> F64:
    return np.empty(0, dtype=np.float64)


@dataclass
class SpeedBatch:
    """One wheel's estimates at ``filt.output_rate_hz`` (t on the common clock, s)."""

    wheel: str
    t: F64
    omega_rad_s: F64  # wheel spin rate, forward positive
    bias_rad_s: F64  # current bias estimate of the axle gyro
    speed_m_s: F64  # omega * effective radius

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def empty(cls, wheel: str) -> SpeedBatch:
        return cls(wheel, _empty(), _empty(), _empty(), _empty())

    @classmethod
    def concat(cls, wheel: str, batches: list[SpeedBatch]) -> SpeedBatch:
        if not batches:
            return cls.empty(wheel)
        return cls(wheel, *(np.concatenate([getattr(b, f) for b in batches]) for f in _SPEED_FIELDS))


_SPEED_FIELDS = ("t", "omega_rad_s", "bias_rad_s", "speed_m_s")


@dataclass
class OdometryBatch:
    """Dead reckoning (eq. 16) at ``filt.output_rate_hz``; ``s_left_m``/``s_right_m`` are cumulative wheel distances."""

    t: F64
    x_m: F64
    y_m: F64
    yaw_enu: F64
    v_m_s: F64
    yaw_rate_rad_s: F64
    s_left_m: F64
    s_right_m: F64

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def empty(cls) -> OdometryBatch:
        return cls(*(_empty() for _ in range(8)))

    @classmethod
    def concat(cls, batches: list[OdometryBatch]) -> OdometryBatch:
        if not batches:
            return cls.empty()
        return cls(*(np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(cls)))

    def slice(self, start: int, stop: int) -> OdometryBatch:
        return OdometryBatch(*(getattr(self, f.name)[start:stop] for f in fields(self)))


@dataclass
class OdometryOutput:
    """What one `OdometryPipeline.feed` call completed: per-wheel speeds and dead reckoning."""

    speeds: dict[str, SpeedBatch]
    odom: OdometryBatch

    @classmethod
    def concat(cls, outputs: list[OdometryOutput]) -> OdometryOutput:
        speeds = {w: SpeedBatch.concat(w, [o.speeds[w] for o in outputs]) for w in WHEEL_NAMES}
        return cls(speeds, OdometryBatch.concat([o.odom for o in outputs]))


# ---------------------------------------------------------------------------------------------------- helpers


def gyro_noise(filt: FilterConfig) -> speedcore.GyroNoise:
    """The gyro noise model of ``filt``: the preset with any overrides."""
    base = speedcore.GyroNoise.lsm6ds33() if filt.gyro == "lsm6ds33" else speedcore.GyroNoise.l3gd20h()
    return speedcore.GyroNoise(
        filt.noise_density_dps_rthz if filt.noise_density_dps_rthz is not None else base.noise_density_dps_rthz,
        filt.bias_instability_dps if filt.bias_instability_dps is not None else base.bias_instability_dps,
        filt.rate_random_walk_dps_per_s_rthz
        if filt.rate_random_walk_dps_per_s_rthz is not None
        else base.rate_random_walk_dps_per_s_rthz,
    )


def _first_grid_index(t0: float, rate_hz: float, offset: float) -> int:
    """Smallest j with (j + offset) / rate >= t0."""
    j = math.ceil(t0 * rate_hz - offset)
    while (j + offset) / rate_hz < t0:
        j += 1
    while (j - 1 + offset) / rate_hz >= t0:
        j -= 1
    return j


def _last_grid_index(t1: float, rate_hz: float, offset: float) -> int:
    """Largest j with (j + offset) / rate <= t1."""
    j = math.floor(t1 * rate_hz - offset)
    while (j + offset) / rate_hz > t1:
        j -= 1
    while (j + 1 + offset) / rate_hz <= t1:
        j += 1
    return j


def _grid(j0: int, j1: int, rate_hz: float, offset: float = 0.0) -> F64:
    """(j + offset) / rate for j in [j0, j1] (one division per point: independent of chunking)."""
    return (np.arange(j0, j1 + 1, dtype=np.float64) + offset) / rate_hz


def _continue_cumsum(start: float, increments: F64) -> F64:
    """Running sum continued from ``start``: the same sequence of additions however the stream is chunked."""
    acc = np.empty(increments.size + 1)
    acc[0] = start
    acc[1:] = increments
    return np.add.accumulate(acc)[1:]


class _Standstill:
    """Trailing-window statistics of the 3-axis gyro on integer counts: prefix sums of the counts and of their
    squares are carried across calls (integers: exact, so the same windows whatever the chunking), and each new
    sample's window is a difference of two prefix sums. The last window's prefix sums and times sit in ring
    buffers, so the work per call is proportional to the new samples."""

    def __init__(
        self, window_n: int, window_s: float, threshold_rad_s: float, axle_index: int, min_start_n: int
    ) -> None:
        self.window_n = window_n
        self.min_start_n = min(min_start_n, window_n)  # at the stream start, windows grow from this many samples
        self.max_span_s = window_s * WINDOW_SPAN_FACTOR
        self.thr_counts = threshold_rad_s / _QUANT_RAD_S
        self.axle = axle_index
        self._seen = 0
        # ring buffers indexed by stream position mod window_n: prefix sums S[g] = sum of the counts before sample
        # g (S[0] = 0; uint64 for the squares: wrap-around defined, window differences exact) and sample times
        # Both sit in one int64 ring (columns 0-2 the counts, 3-5 the squares, whose int64 wrap-around has the
        # same bits as the uint64 one): `_s1` and `_s2` are views of it
        self._s12 = np.zeros((window_n, 6), dtype=np.int64)
        self._s1 = self._s12[:, :3]
        self._s2 = self._s12[:, 3:].view(np.uint64)
        self._t = np.zeros(window_n)
        self._last12 = np.zeros(6, dtype=np.int64)  # S[seen] (counts, squares)
        self._last1 = self._last12[:3]
        self._last2 = self._last12[3:].view(np.uint64)

    def quiet(self, t: F64, gyro_rad_s: F64) -> tuple[npt.NDArray[np.bool_], F64]:
        """Per sample: whether the window ending at it is quiet, and the window's mean axle-axis rate (rad/s,
        sensor sign; NaN where there is no window yet). The axle axis is tested first; the two other axes only
        where the axle passed (most samples of a drive fail on the axle)."""
        w = self.window_n
        n = t.size
        g0 = self._seen
        if 0 < n < w and g0 + 1 >= w:
            return self._quiet_steady(t, gyro_rad_s)
        return self._quiet_general(t, gyro_rad_s)

    def _quiet_steady(self, t: F64, gyro_rad_s: F64) -> tuple[npt.NDArray[np.bool_], F64]:
        """`quiet` in the steady state (every window full, fewer new samples than a window): the same arithmetic
        as `_quiet_general` with its index bookkeeping collapsed (every window's lower prefix sum and first time
        come from the ring, at the slots the new samples then overwrite) and the three axes' counts and squares
        handled as one (n, 6) int64 block. Fewer numpy calls per chunk; the same numbers."""
        w = self.window_n
        n = t.size
        g0 = self._seen
        lim = _QUANT_MAX * _QUANT_RAD_S
        a = _clip(gyro_rad_s, -lim, lim)
        np.multiply(a, 1.0 / _QUANT_RAD_S, out=a)
        np.rint(a, out=a)
        qq = np.empty((n, 6), dtype=np.int64)
        q = qq[:, :3]
        q[...] = a
        np.multiply(q, q, out=qq[:, 3:])  # wraps as the uint64 squares do
        hi = np.cumsum(qq, axis=0)
        hi += self._last12  # S[g + 1] for the new samples g
        r0 = (g0 + 1) % w  # ring slot of S[g + 1 - w] = slot of S[g + 1] (overwritten below)
        ring: slice | npt.NDArray[np.intp] = slice(r0, r0 + n) if r0 + n <= w else (np.arange(r0, r0 + n) % w)
        s12 = self._s12
        m = np.subtract(hi, s12[ring])
        m = np.true_divide(m, float(w))  # window means of the counts (0-2) and squares (3-5): int64 -> float64 / w
        var = m[:, 3:] - m[:, :3] * m[:, :3]
        ax = self.axle
        mean_a = m[:, ax]
        # axle: variance and deviation from the window mean; the other axes: variance (all are finite)
        ok = var.max(axis=1) < self.thr_counts * self.thr_counts
        ok &= np.abs(q[:, ax] - mean_a) < self.thr_counts
        # the window's time span: its first sample g + 1 - w sits at the same ring slot (n < w)
        ok &= (t - self._t[ring]) <= self.max_span_s
        s12[ring] = hi
        rt = g0 % w
        if rt + n <= w:
            self._t[rt : rt + n] = t
        else:
            self._t[np.arange(rt, rt + n) % w] = t
        self._last12[:] = hi[-1]  # in place: `_last1` and `_last2` are views of it
        self._seen = g0 + n
        return ok, mean_a * _QUANT_RAD_S

    def _quiet_general(self, t: F64, gyro_rad_s: F64) -> tuple[npt.NDArray[np.bool_], F64]:
        """`quiet` for any chunk (stream start, windows still growing, chunks longer than a window)."""
        w = self.window_n
        n = t.size
        lim = _QUANT_MAX * _QUANT_RAD_S
        q = np.rint(np.clip(gyro_rad_s, -lim, lim) * (1.0 / _QUANT_RAD_S)).astype(np.int64)
        g0 = self._seen
        hi1 = self._last1 + np.cumsum(q, axis=0)  # S[g + 1] for the new samples g
        hi2 = self._last2 + np.cumsum((q * q).view(np.uint64), axis=0)
        gi = g0 + np.arange(n)
        length = np.minimum(gi + 1, w)
        quiet = np.zeros(n, dtype=bool)
        mean_axle = np.full(n, np.nan)
        use = np.flatnonzero(length >= self.min_start_n)
        if use.size:
            ln = length[use]
            lo_g = gi[use] + 1 - ln  # S[g + 1 - length]: from the ring (older than this call) or from hi
            from_ring = lo_g <= g0
            ring_i = lo_g % w
            new_i = np.maximum(lo_g - g0 - 1, 0)
            lnf = ln.astype(np.float64)
            thr2 = self.thr_counts * self.thr_counts
            ax = self.axle

            def mean_var(col: int, rows: npt.NDArray[np.intp]) -> tuple[F64, F64]:
                fr = from_ring[rows]
                lo1 = np.where(fr, self._s1[ring_i[rows], col], hi1[new_i[rows], col])
                lo2 = np.where(fr, self._s2[ring_i[rows], col], hi2[new_i[rows], col])
                m1 = (hi1[use[rows], col] - lo1).astype(np.float64) / lnf[rows]
                m2 = (hi2[use[rows], col] - lo2).view(np.int64).astype(np.float64) / lnf[rows]
                return m1, m2 - m1 * m1

            every = np.arange(use.size)
            mean_a, var_a = mean_var(ax, every)
            ok = (var_a < thr2) & (np.abs(q[use, ax] - mean_a) < self.thr_counts)
            # the window's time span (a long gap inside disqualifies it): first sample g + 1 - length
            first_g = lo_g
            t_first = np.where(first_g < g0, self._t[first_g % w], t[np.maximum(first_g - g0, 0)])
            ok &= (t[use] - t_first) <= self.max_span_s
            idx = np.flatnonzero(ok)
            if idx.size:
                for other in (i for i in range(3) if i != ax):
                    _, var_o = mean_var(other, idx)
                    ok[idx[var_o >= thr2]] = False
            quiet[use] = ok
            mean_axle[use] = mean_a * _QUANT_RAD_S
        # store S[g + 1] at ring slot (g + 1) mod w and t[g] at slot g mod w; with n >= w only the last w matter
        tail = slice(max(0, n - w), n)
        self._s1[(gi[tail] + 1) % w] = hi1[tail]
        self._s2[(gi[tail] + 1) % w] = hi2[tail]
        self._t[gi[tail] % w] = t[tail]
        if n:
            self._last12[:3] = hi1[-1]  # in place: `_last1` and `_last2` are views of it
            self._last12[3:] = hi2[-1].view(np.int64)
        self._seen += n
        return quiet, mean_axle


def _runs(mask: npt.NDArray[np.bool_]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Start and end (exclusive) indices of the True runs of ``mask``."""
    d = np.diff(np.concatenate([[0], mask.view(np.int8), [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


# ---------------------------------------------------------------------------------------------------- one wheel


class WheelPipeline:
    """Per-wheel estimation: axle rate, standstill, bias initialisation, rate filter, output averaging.

    ``feed(t_s, gyro_rad_s)`` takes samples on the common (host) clock in seconds and (N, 3) rad/s, and returns the
    output intervals they complete. Samples whose time does not increase are dropped (counted in diagnostics).
    """

    def __init__(self, name: str, wheel: WheelConfig, filt: FilterConfig, sample_rate_hz: float) -> None:
        if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
            raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz!r}")
        self.name = name
        self.wheel = wheel
        self.filt = filt
        self.sample_rate_hz = float(sample_rate_hz)
        self.output_rate_hz = float(filt.output_rate_hz)
        self.radius_m = wheel.effective_radius_m
        self.noise = gyro_noise(filt)
        self._axis = "xyz".index(wheel.axle_axis[1])
        self._sign = -1.0 if wheel.axle_axis[0] == "-" else 1.0
        window_n = max(3, round(filt.standstill_window_s * self.sample_rate_hz))
        start_n = max(3, round(STANDSTILL_START_S * self.sample_rate_hz))
        self._still = _Standstill(
            window_n, filt.standstill_window_s, filt.standstill_threshold_rad_s, self._axis, start_n
        )
        self._min_still_n = max(1, round(filt.bias_init_min_s * self.sample_rate_hz))
        # eqs. 13-14: the forgetting factor is per sample; it is configured at the paper's rate and rescaled so
        # that the memory in seconds, 1 / ((1 - lambda) rate), stays the same at the data's rate
        self.rls_forgetting_per_sample = float(filt.rls_forgetting ** (RLS_REFERENCE_RATE_HZ / self.sample_rate_hz))
        self._rate_filter: Any
        if filt.kind == "kf":
            self._rate_filter = speedcore.KalmanRate(self.sample_rate_hz, self.noise, q_omega=filt.q_omega)
        else:
            self._rate_filter = speedcore.RlsRate(forgetting=self.rls_forgetting_per_sample)
        # bias
        self._bias_ref: float | None = None  # axle bias of the last re-seed (None: never initialised)
        self._bias3: npt.NDArray[np.float64] | None = None  # 3-axis bias of the last standstill
        self._bias_init: Any = None  # BiasInit of the current standstill run
        self._run_n = 0  # samples in the current standstill run
        self._guard_n = max(1, round(STILL_END_GUARD_S * self.sample_rate_hz))
        self._pending = np.zeros((0, 3))  # the run's latest flagged samples, not yet given to BiasInit
        self._fed_n = 0  # samples given to the current run's BiasInit
        self._runs: list[list[float]] = []  # [t_first_flagged, t_last_flagged] of the first standstill runs
        self._run_listed = False
        # integration state: last sample
        self._t_last = -math.inf
        self._omega_last = 0.0
        self._bias_last = 0.0
        self._theta_last = 0.0  # integral of omega (rad)
        self._beta_last = 0.0  # integral of the bias (rad)
        # buffer of recent samples for interpolation at interval edges
        self._buf = np.empty((3, 0))  # rows: sample time, theta, beta
        self._buf_gaps = np.zeros(0, dtype=np.int64)  # cumulative count of long gaps up to each sample
        self._gaps_total = 0
        self._j_next: int | None = None
        # diagnostics
        self._n_samples = 0
        self._n_dropped = 0
        self._t_first: float | None = None
        self._n_gaps = 0
        self._gap_lost_s = 0.0
        self._long_gaps: list[tuple[float, float]] = []
        self._n_long_gaps = 0
        self._held_s = 0.0
        self._n_still = 0
        self._n_runs = 0
        self._reseeds: list[tuple[float, float]] = []
        self._n_reseeds = 0
        self._n_out = 0
        self._n_out_skipped = 0

    # -------------------------------------------------------------------------------------------- public

    def feed(self, t_s: npt.ArrayLike, gyro_rad_s: npt.ArrayLike) -> SpeedBatch:
        """Process samples (t: (N,) s on the common clock; gyro: (N, 3) rad/s); returns the completed outputs."""
        return self._feed(t_s, gyro_rad_s)[0]

    def diagnostics(self) -> dict[str, Any]:
        """Counters and state: samples, dropped, gaps (radio and long), standstill and bias re-seeds, outputs."""
        span = (self._t_last - self._t_first) if self._t_first is not None else 0.0
        return {
            "samples": self._n_samples,
            "dropped_non_increasing": self._n_dropped,
            "sample_rate_hz": self.sample_rate_hz,
            "measured_rate_hz": (self._n_samples - 1) / span if span > 0 else None,
            "gaps": self._n_gaps,
            "gap_lost_s": round(self._gap_lost_s, 6),  # rounded: the float sum's order follows the chunks
            "long_gaps": self._n_long_gaps,
            "long_gaps_held_s": round(self._held_s, 6),
            "long_gap_list": [list(g) for g in self._long_gaps],
            "standstill_s": self._n_still / self.sample_rate_hz,
            "standstill_runs": self._n_runs,
            "standstill_run_list": [list(r) for r in self._runs],
            "bias_initialised": self._bias_ref is not None,
            "bias_rad_s": self._bias_ref,
            "bias_reseeds": self._n_reseeds,
            "bias_reseed_list": [list(r) for r in self._reseeds],
            "outputs": self._n_out,
            "outputs_skipped_gap": self._n_out_skipped,
            "filter": self.filt.kind,
            "rls_forgetting_per_sample": self.rls_forgetting_per_sample if self.filt.kind == "rls" else None,
            "radius_m": self.radius_m,
        }

    # -------------------------------------------------------------------------------------------- internals

    def _feed(
        self, t_s: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, gyro_finite: bool = False
    ) -> tuple[SpeedBatch, F64, F64, npt.NDArray[np.int64]]:
        """As `feed`, also returning the accepted samples' times, cumulative distances (m) and cumulative counts
        of long gaps (ending at or before each sample). ``gyro_finite``: the caller has checked that every gyro
        value is finite."""
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        g = np.ascontiguousarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3)
        if g.shape[0] != t.size:
            raise ValueError(f"t_s has {t.size} samples but gyro_rad_s {g.shape[0]}")
        n = t.size
        if n == 0:
            return SpeedBatch.empty(self.name), _empty(), _empty(), np.zeros(0, dtype=np.int64)
        # drop samples whose time does not increase (or is not finite). Fast check first: strictly increasing
        # finite times after the last one and finite gyro values (a non-finite sum sends it to the full check)
        t_last = self._t_last
        if not (
            t[0] > t_last
            and t[-1] < math.inf
            and (n == 1 or bool((t[1:] > t[:-1]).all()))
            and (gyro_finite or math.isfinite(float(g.sum())))
        ):
            valid = np.isfinite(t) & np.isfinite(g).all(axis=1)
            t_eff = np.where(valid, t, -np.inf)
            prev_max = np.maximum.accumulate(np.concatenate([[t_last], t_eff]))[:-1]
            ok = valid & (t > prev_max)
            if not ok.all():
                self._n_dropped += int(t.size - ok.sum())
                t, g = t[ok], g[ok]
            n = t.size
            if n == 0:
                return SpeedBatch.empty(self.name), _empty(), _empty(), np.zeros(0, dtype=np.int64)
        if self._t_first is None:
            self._t_first = float(t[0])
        self._n_samples += n
        z = speedcore.axle_rate(g, self.wheel.axle_axis)

        # --- standstill detection and bias initialisation (eqs. 1-3)
        quiet, mean_axle = self._still.quiet(t, g)
        reseed_at: list[tuple[int, float]] = []  # (sample index, axle bias) applied before that sample
        cand = self._candidates(quiet, mean_axle, self._bias_ref)
        still: npt.NDArray[np.bool_] | None = None  # None: no sample of this call is standing
        still_bias = _empty()
        if self._bias_init is not None or cand.any():
            still = np.zeros(n, dtype=bool)
            still_bias = np.zeros(n)
            pos = 0
            while pos < n:
                if self._bias_init is None:
                    nxt = np.flatnonzero(cand[pos:])
                    if nxt.size == 0:
                        break
                    pos += int(nxt[0])
                    init = None if self._bias3 is None else self._bias3
                    self._bias_init = speedcore.BiasInit(self.noise, self.sample_rate_hz, init)
                    self._run_n = 0
                    self._fed_n = 0
                    self._pending = np.zeros((0, 3))
                    self._n_runs += 1
                    self._run_listed = len(self._runs) < _MAX_LISTED
                    if self._run_listed:
                        self._runs.append([float(t[pos]), float(t[pos])])
                stop = np.flatnonzero(~cand[pos:])
                end = n if stop.size == 0 else pos + int(stop[0])
                still[pos:end] = True
                still_bias[pos:end] = self._still_segment(g[pos:end])
                self._run_n += end - pos
                if self._run_listed and end > pos:
                    self._runs[-1][1] = float(t[end - 1])
                if end == n:
                    break
                # the standstill ends before sample `end`. Its duration counts the detection window (still too,
                # but not fed to BiasInit: its first samples may hold the end of the deceleration)
                # The last `STILL_END_GUARD_S` of flagged samples were held back and are dropped (motion onset).
                w = self._still.window_n
                fed = self._bias_init.count > 0
                if fed and self._run_n + w - 1 >= self._min_still_n and self._run_n >= w // 2:
                    assert self._bias3 is not None
                    b_axle = float(speedcore.axle_rate(self._bias3.reshape(1, 3), self.wheel.axle_axis)[0])
                    reseed_at.append((end, b_axle))
                    self._bias_ref = b_axle
                    self._n_reseeds += 1
                    if len(self._reseeds) < _MAX_LISTED:
                        self._reseeds.append((float(t[end]), b_axle))
                    cand = self._candidates(quiet, mean_axle, self._bias_ref)
                self._bias_init = None
                pos = end
            self._n_still += int(still.sum())

        # --- rate filter (eqs. 4-12 or 13-14), re-seeded with the standstill bias
        if not reseed_at:
            omega, bias = self._rate_filter.process(z)
        else:
            omega = np.empty(n)
            bias = np.empty(n)
            a = 0
            for idx, b_axle in [*reseed_at, (n, math.nan)]:
                if idx > a:
                    om, bi = self._rate_filter.process(np.ascontiguousarray(z[a:idx]))
                    omega[a:idx] = om
                    bias[a:idx] = bi
                if idx < n:
                    self._rate_filter.set_bias(b_axle)
                a = idx
        if still is not None:
            omega = np.where(still, 0.0, omega)  # zero-velocity output while standing
            bias = np.where(still, still_bias, bias)

        # --- running integrals on the wheel's own timestamps (trapezoids), long gaps not bridged.
        # Row 0 of `acc` is theta (omega), row 1 beta (the bias): the carried integral followed by this call's
        # trapezoids (the first one from the previous call's last sample), summed sequentially in place, as
        # `_continue_cumsum` does (the same additions in the same order).
        first_ever = not math.isfinite(t_last)
        dt = np.empty(n)
        dt[0] = 0.0 if first_ever else float(t[0]) - t_last
        np.subtract(t[1:], t[:-1], out=dt[1:])
        acc = np.empty((2, n + 1))
        acc[0, 0] = self._theta_last
        acc[1, 0] = self._beta_last
        for row, x, x_last in ((acc[0], omega, self._omega_last), (acc[1], bias, self._bias_last)):
            row[1] = 0.5 * (x_last + float(x[0])) * float(dt[0])
            trap = x[:-1] + x[1:]
            np.multiply(0.5, trap, out=trap)
            np.multiply(trap, dt[1:], out=row[2:])
        gaps_cum: npt.NDArray[np.int64]
        dt_max = float(dt.max())
        if dt_max > min(GAP_BRIDGE_S, GAP_FACTOR * (1.0 / self.sample_rate_hz)):  # as in `_gap_stats`
            long_gap = dt > GAP_BRIDGE_S
            self._gap_stats(np.concatenate(([t_last], t[:-1])), dt, long_gap, first_ever)
            if long_gap.any():
                acc[:, 1:][:, long_gap] = 0.0
                gaps_cum = self._gaps_total + np.cumsum(long_gap)
            else:
                gaps_cum = np.full(n, self._gaps_total, dtype=np.int64)
        else:
            gaps_cum = np.full(n, self._gaps_total, dtype=np.int64)
        np.add.accumulate(acc, axis=1, out=acc)
        theta = acc[0, 1:]
        self._gaps_total = int(gaps_cum[-1])
        self._t_last = float(t[-1])
        self._omega_last = float(omega[-1])
        self._bias_last = float(bias[-1])
        self._theta_last = float(acc[0, -1])
        self._beta_last = float(acc[1, -1])

        # --- outputs: averages over [t_j - T/2, t_j + T/2]; `buf` rows: t, theta, beta
        m = self._buf.shape[1]
        buf = np.empty((3, m + n))
        buf[:, :m] = self._buf
        buf[0, m:] = t
        buf[1:, m:] = acc[:, 1:]
        buf_t = buf[0]
        buf_gaps = np.concatenate((self._buf_gaps, gaps_cum))
        rate = self.output_rate_hz
        if self._j_next is None:
            self._j_next = _first_grid_index(float(buf_t[0]), rate, -0.5)
        j1 = _last_grid_index(float(buf_t[-1]), rate, 0.5)
        if j1 < self._j_next:
            batch = SpeedBatch.empty(self.name)
        else:
            jj = np.arange(self._j_next, j1 + 1, dtype=np.float64)
            k = jj.size
            grid = (jj + _EDGE_OFFSETS) / rate  # rows: upper edges, lower edges, centres (as `_grid`)
            edges = grid[:2].reshape(-1)
            hi = grid[0]
            lo = grid[1]
            ok_out: npt.NDArray[np.bool_] | None = None  # None: every interval free of long gaps
            if buf_gaps[0] != buf_gaps[-1]:
                i_lo = buf_t.searchsorted(lo, side="right") - 1
                i_hi = buf_t.searchsorted(hi, side="left")
                ok_out = buf_gaps[i_hi] == buf_gaps[i_lo]  # no long gap between the samples around the interval
                if ok_out.all():
                    ok_out = None
            th_e = _interp(edges, buf_t, buf[1])
            be_e = _interp(edges, buf_t, buf[2])
            th = (th_e[:k] - th_e[k:]) * rate
            be = (be_e[:k] - be_e[k:]) * rate
            tj = grid[2]
            if ok_out is None:
                batch = SpeedBatch(self.name, tj, th, be, th * self.radius_m)
            else:
                self._n_out_skipped += int(ok_out.size - ok_out.sum())
                batch = SpeedBatch(self.name, tj[ok_out], th[ok_out], be[ok_out], th[ok_out] * self.radius_m)
            self._n_out += len(batch)
            self._j_next = j1 + 1
        # keep the samples needed for the next interval's lower edge
        lo_next = (self._j_next - 0.5) / rate
        keep = max(0, int(buf_t.searchsorted(lo_next, side="right")) - 1)
        self._buf = buf[:, keep:]
        self._buf_gaps = buf_gaps[keep:]
        return batch, t, theta * self.radius_m, gaps_cum

    def _still_segment(self, g_seg: F64) -> F64:
        """Feed a standstill segment to BiasInit, holding back the run's latest `STILL_END_GUARD_S` of samples
        (the detector notices motion onset only once the rate exceeds its threshold, so the last flagged samples
        may belong to a creeping wheel). Returns the axle bias estimate to output at each sample of the segment:
        the estimate from the samples up to one guard length earlier."""
        guard = self._guard_n
        n_pend = self._pending.shape[0]
        comb = np.concatenate([self._pending, g_seg]) if n_pend else g_seg
        n_feed = max(0, comb.shape[0] - guard)
        est_prev = float(
            speedcore.axle_rate(np.asarray(self._bias_init.bias_rad_s, dtype=np.float64).reshape(1, 3),
                                self.wheel.axle_axis)[0]
        )
        if n_feed:
            b3 = self._bias_init.process(np.ascontiguousarray(comb[:n_feed]))
            est_rows = speedcore.axle_rate(np.ascontiguousarray(b3), self.wheel.axle_axis)
            self._bias3 = np.asarray(self._bias_init.bias_rad_s, dtype=np.float64).copy()
        else:
            est_rows = np.empty(0)
        self._pending = comb[n_feed:].copy()
        fed_before = self._fed_n
        self._fed_n += n_feed
        q = n_pend + np.arange(g_seg.shape[0]) - guard  # index of the last fed row at each sample
        out = np.full(g_seg.shape[0], est_prev) if not n_feed else np.where(
            q >= 0, est_rows[np.clip(q, 0, n_feed - 1)], est_prev
        )
        if self._bias_ref is not None:
            # until a standstill has a guard length of samples behind its estimate, show the last re-seeded bias
            young = fed_before + np.maximum(q + 1, 0) < guard
            out = np.where(young, self._bias_ref, out)
        return out

    def _candidates(
        self, quiet: npt.NDArray[np.bool_], mean_axle: F64, bias_ref: float | None
    ) -> npt.NDArray[np.bool_]:
        """Standstill samples: quiet window whose mean axle rate is the known bias (or a plausible one)."""
        if not quiet.any():
            return quiet  # nothing quiet (most chunks of a drive): no candidate
        if bias_ref is None:
            near = np.abs(mean_axle) < INITIAL_BIAS_MAX_RAD_S
        else:
            near = np.abs(mean_axle * self._sign - bias_ref) < self.filt.standstill_threshold_rad_s
        return quiet & near

    def _gap_stats(self, t_prev: F64, dt: F64, long_gap: npt.NDArray[np.bool_], first_ever: bool) -> None:
        period = 1.0 / self.sample_rate_hz
        gap = dt > GAP_FACTOR * period
        if first_ever:
            gap[0] = False
        if gap.any():
            self._n_gaps += int(gap.sum())
            self._gap_lost_s += float((dt[gap] - period).sum())
        if long_gap.any():
            idx = np.flatnonzero(long_gap)
            self._n_long_gaps += idx.size
            self._held_s += float(dt[idx].sum())
            for i in idx[: max(0, _MAX_LISTED - len(self._long_gaps))]:
                self._long_gaps.append((float(t_prev[i]), float(t_prev[i] + dt[i])))


# ---------------------------------------------------------------------------------------------------- both wheels


class OdometryPipeline:
    """Both wheels and dead reckoning (eq. 16) on the common output grid.

    ``feed(t_s, wheel_index, gyro_rad_s)`` takes interleaved samples of both wheels (wheel_index 0 left, 1 right).
    ``sample_rate_hz`` is the per-wheel gyro rate (a float, or a mapping wheel name -> rate).
    """

    def __init__(
        self, vehicle: VehicleConfig, filt: FilterConfig, sample_rate_hz: float | Mapping[str, float] = 1660.0
    ) -> None:
        self.vehicle = vehicle
        self.filt = filt
        rates = (
            {w: float(sample_rate_hz[w]) for w in WHEEL_NAMES}
            if isinstance(sample_rate_hz, Mapping)
            else dict.fromkeys(WHEEL_NAMES, float(sample_rate_hz))
        )
        self.wheels = {w: WheelPipeline(w, vehicle.wheel(w), filt, rates[w]) for w in WHEEL_NAMES}
        self.output_rate_hz = float(filt.output_rate_hz)
        self._dr = speedcore.DeadReckoning(vehicle.track_width_m)
        self._origin = (0.0, 0.0, 0.0)
        self._buf_ts = {w: np.empty((2, 0)) for w in WHEEL_NAMES}  # rows: sample time, cumulative distance (m)
        self._buf_g = {w: np.zeros(0, dtype=np.int64) for w in WHEEL_NAMES}  # cumulative long gaps per sample
        self._n_frozen = 0
        self._s_grid_last: dict[str, float] = {}
        self._j_next: int | None = None
        self._n_out = 0
        self._n_held = {w: 0 for w in WHEEL_NAMES}

    def set_origin(self, x_m: float, y_m: float, yaw_enu: float) -> None:
        """Anchor dead reckoning: before any output the track starts at this pose; afterwards the current pose
        (at the last output) is replaced by it and dead reckoning continues from there."""
        self._origin = (float(x_m), float(y_m), float(yaw_enu))
        self._dr.reset(*self._origin)

    def feed(self, t_s: npt.ArrayLike, wheel_index: npt.ArrayLike, gyro_rad_s: npt.ArrayLike) -> OdometryOutput:
        """Process interleaved samples of both wheels; returns the speeds and odometry they complete."""
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        wi = np.asarray(wheel_index).reshape(-1)
        g = np.ascontiguousarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3)
        if not (t.size == wi.size == g.shape[0]):
            raise ValueError(f"t_s ({t.size}), wheel_index ({wi.size}) and gyro_rad_s ({g.shape[0]}) differ in length")
        sels = (wi == 0, wi == 1)
        if wi.size and int(np.count_nonzero(sels[0])) + int(np.count_nonzero(sels[1])) != wi.size:
            raise ValueError("wheel_index must be 0 (left) or 1 (right)")
        finite = math.isfinite(float(g.sum()))  # every gyro value finite (else each wheel checks per sample)
        speeds: dict[str, SpeedBatch] = {}
        for w, sel in zip(WHEEL_NAMES, sels):
            batch, ts, ss, gs = self.wheels[w]._feed(t[sel], g[sel], finite)
            speeds[w] = batch
            if ts.size:
                bts = self._buf_ts[w]  # rows: sample time, cumulative distance
                m = bts.shape[1]
                new = np.empty((2, m + ts.size))
                new[:, :m] = bts
                new[0, m:] = ts
                new[1, m:] = ss
                self._buf_ts[w] = new
                self._buf_g[w] = np.concatenate((self._buf_g[w], gs))
        return OdometryOutput(speeds, self._odometry())

    def run(
        self,
        t_s: F64,
        wheel_index: npt.NDArray[Any],
        gyro_rad_s: F64,
        chunk: int = 1 << 20,
        progress: Callable[[int, int], None] | None = None,
    ) -> OdometryOutput:
        """Feed a whole recording in chunks of ``chunk`` samples and return everything concatenated
        (the result does not depend on ``chunk``). ``progress(done, total)`` is called after each chunk."""
        outs = []
        n = len(t_s)
        for i in range(0, n, chunk):
            outs.append(self.feed(t_s[i : i + chunk], wheel_index[i : i + chunk], gyro_rad_s[i : i + chunk]))
            if progress is not None:
                progress(min(n, i + chunk), n)
        return OdometryOutput.concat(outs)

    def diagnostics(self) -> dict[str, Any]:
        """Per-wheel diagnostics and odometry counters."""
        return {
            "wheels": {w: p.diagnostics() for w, p in self.wheels.items()},
            "odometry": {
                "outputs": self._n_out,
                "held_outputs": dict(self._n_held),
                "frozen_steps": self._n_frozen,
                "pose": list(self._dr.pose),
                "origin": list(self._origin),
                "track_width_m": self.vehicle.track_width_m,
                "output_rate_hz": self.output_rate_hz,
            },
        }

    def _odometry(self) -> OdometryBatch:
        bts = self._buf_ts
        bt = {w: bts[w][0] for w in WHEEL_NAMES}
        if bt["left"].size == 0 or bt["right"].size == 0:
            return OdometryBatch.empty()  # both wheels must have started
        rate = self.output_rate_hz
        if self._j_next is None:
            self._j_next = _first_grid_index(max(float(bt[w][0]) for w in WHEEL_NAMES), rate, 0.0)
            self._s_grid_last = {}  # increments count from the first grid point (emitted at the origin)
        last = {w: float(bt[w][-1]) for w in WHEEL_NAMES}
        t_end = min(last.values())
        lead = max(last.values())
        t_end = max(t_end, lead - SILENT_WHEEL_S)  # one wheel silent: advance, holding its distance
        j1 = _last_grid_index(t_end, rate, 0.0)
        if j1 < self._j_next:
            return OdometryBatch.empty()
        grid = _grid(self._j_next - 1, j1, rate)  # t_prev = grid[:-1], tj = grid[1:] (as `_grid` on each range)
        tj = grid[1:]
        t_prev = grid[:-1]
        t_last_grid = float(tj[-1])
        k = tj.size
        s_grid = {}
        ds = {}
        frozen: npt.NDArray[np.bool_] | None = None
        for w in WHEEL_NAMES:
            btw = bt[w]
            s = _interp(tj, btw, bts[w][1])  # beyond the last sample: held (np.interp clamps)
            s_grid[w] = s
            ext = np.empty(k + 1)
            ext[0] = self._s_grid_last.get(w, float(s[0]))
            ext[1:] = s
            ds[w] = ext[1:] - ext[:-1]  # as np.diff
            self._s_grid_last[w] = float(s[-1])
            gw = self._buf_g[w]
            if t_last_grid <= last[w] and gw[0] == gw[-1]:
                continue  # no step beyond the last sample, no long gap in the buffer: nothing held or frozen
            self._n_held[w] += int((tj > last[w]).sum())
            # steps (t_prev, t_j] overlapping a long gap of this wheel (or beyond its last sample: silent)
            i0 = btw.searchsorted(t_prev, side="right") - 1
            i1 = btw.searchsorted(tj, side="left")
            beyond = i1 >= btw.size
            fw = beyond | (gw[np.minimum(i1, gw.size - 1)] != gw[np.maximum(i0, 0)])
            frozen = fw if frozen is None else (frozen | fw)
        if frozen is not None and frozen.any():
            self._n_frozen += int(frozen.sum())
            for w in WHEEL_NAMES:
                ds[w] = np.where(frozen, 0.0, ds[w])
        x, y, yaw = self._dr.process(ds["left"], ds["right"])
        v = (ds["left"] + ds["right"]) * (0.5 * rate)
        yaw_rate = (ds["right"] - ds["left"]) * (rate / self.vehicle.track_width_m)
        self._j_next = j1 + 1
        self._n_out += k
        # keep from the last sample at or before the last grid point (the next step starts there)
        t_keep = j1 / rate
        for w in WHEEL_NAMES:
            keep = max(0, int(bt[w].searchsorted(t_keep, side="right")) - 1)
            if keep:
                self._buf_ts[w] = bts[w][:, keep:]
                self._buf_g[w] = self._buf_g[w][keep:]
        return OdometryBatch(
            tj, np.asarray(x), np.asarray(y), np.asarray(yaw), v, yaw_rate, s_grid["left"], s_grid["right"]
        )
