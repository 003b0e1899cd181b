"""The estimation pipeline shared by the daemon, offline processing (`process`) and replay (paper section III).

The per-sample work runs in Rust (`speedcore.WheelPipeline`, `speedcore.OdometryPipeline`, implemented in
crates/speedcore/src/pipeline.rs); this module turns the configuration into their settings and their numpy
columns into the dataclasses below.

Per wheel (`WheelEstimator`):

1. the signed axle-axis rate of the 3-axis rim gyro (vehicle.toml ``axle_axis``, as `speedcore.axle_rate`);
2. standstill detection: the 3-axis gyro is quiet over the trailing ``filt.standstill_window_s`` (at the start of the
   stream: over the samples so far, from `STANDSTILL_START_S`; every axis' standard deviation and the axle rate's
   deviation from the window mean below ``filt.standstill_threshold_rad_s``, the window spanning at most
   `WINDOW_SPAN_FACTOR` times its length, i.e. no gap inside; statistics on integer counts of `QUANT_RAD_S`, exact
   sliding sums) and the window's mean axle rate is the known bias (within the threshold; before the first bias is
   known, within `INITIAL_BIAS_MAX_RAD_S`, so that a wheel cruising at constant speed is not taken for a standing one);
3. static bias initialisation during every standstill (`speedcore.BiasInit`, eqs. 1-3, on the samples flagged as
   standing except the last `STILL_END_GUARD_S`, where the wheel may already creep), which re-seeds the rate filter's
   bias when the standstill ends if it lasted at least ``filt.bias_init_min_s`` (detection window included; at least
   half a window flagged), at the start and at every later stop; while standing, the output rate is zero and the
   bias output is the standstill estimate;
4. the rate filter on the axle rate: `speedcore.KalmanRate` (eqs. 4-12) or `speedcore.RlsRate` (eqs. 13-14) per
   ``filt.kind`` (the RLS forgetting factor is configured per sample at 1660 Hz and rescaled to the data's rate,
   keeping its memory in seconds);
5. output at ``filt.output_rate_hz``: each output is the average over a grid interval [t_j, t_j + T] (t_j = j / rate
   of the common clock, T = 1 / rate) of the per-sample estimate, stamped at its centre t_j + T/2, taken as the
   difference of its running integral (trapezoids on the wheel's own timestamps) interpolated linearly at the
   interval edges. Speed = omega * effective radius. The intervals end on the odometry grid: a wheel's speed and
   the odometry row of the same grid point are complete at the same sample (the daemon publishes them together).

Samples whose time does not increase, or whose time or gyro values are not finite, are dropped (counted in
``diagnostics()["dropped_non_increasing"]``).

Both wheels (`OdometryEstimator`): each wheel's cumulative distance (the same integral times the radius) is
interpolated onto the common grid t_j, and the increments feed dead reckoning (`speedcore.DeadReckoning`, eq. 16).

Heading (``yaw_source``, the config's ``[odometry] yaw_source``; docs/inplane.md eqs. I15-I22): with "auto" or
"inplane", each wheel also runs `speedcore.InPlaneYaw` on its gyro and accelerometer (optional per sample, NaN rows
allowed) from its first accelerometer sample on, flagged with the standstill of step 2; the estimator's axle scale
cos(tilt) then corrects that wheel's axle rate (eq. I15). Per grid step, the wheels' in-plane yaw rates and the
differential (v_R - v_L) / track, corrected by the wheels' relative scale fitted online against the in-plane rate,
are combined by inverse variances ("auto"; "inplane": the in-plane rates alone, the corrected differential only in
steps without them). "differential", and any stream without accelerometer, give eq. 16 bit for bit. Every odometry
row carries the variance of its step's yaw rate and the heading variance accumulated since the origin.

Radio gaps: a wheel's sample interval longer than `GAP_BRIDGE_S` is not bridged: the wheel's distance is held over it
(no distance is invented), no speed is output for grid intervals that overlap it, and it is listed in
`diagnostics()` (intervals above `GAP_FACTOR` nominal periods are counted as gaps). Dead reckoning then holds the
vehicle's pose over the grid steps that overlap a long gap of either wheel (both wheels' increments dropped: holding
one wheel while the other rolls would invent a turn); the cumulative wheel distances still report what each wheel
measured. Shorter gaps (lost packets) are bridged by the trapezoid. If one wheel stays silent for `SILENT_WHEEL_S`
while the other keeps sending, the odometry grid advances with the pose held (steps beyond the silent wheel's last
sample are frozen and counted in ``held_outputs``).

Chunking: every step runs sample by sample in Rust with its state carried across calls (windows on integer counts,
running integrals, an output or grid step emitted as soon as a sample completes it), so feeding a recording in one
call or in any chunks gives bit-identical outputs and diagnostics. Python never loops per sample: one call into
speedcore per `feed` (the GIL is released for long batches).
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

_C = speedcore.PIPELINE_CONSTANTS  # the one definition is in crates/speedcore/src/pipeline.rs
GAP_BRIDGE_S: float = _C["GAP_BRIDGE_S"]  # a per-wheel sample gap longer than this is not bridged: distance held
SILENT_WHEEL_S: float = _C["SILENT_WHEEL_S"]  # odometry advances with one wheel silent this long (its distance held)
STANDSTILL_START_S: float = _C["STANDSTILL_START_S"]  # at the stream start, standstill judged from this long on
STILL_END_GUARD_S: float = _C["STILL_END_GUARD_S"]  # the last flagged samples of a standstill: not used for the bias
INITIAL_BIAS_MAX_RAD_S: float = _C["INITIAL_BIAS_MAX_RAD_S"]  # before the first bias: largest |mean axle| standing
RLS_REFERENCE_RATE_HZ: float = _C["RLS_REFERENCE_RATE_HZ"]  # filt.rls_forgetting is per sample at this rate
GAP_FACTOR: float = _C["GAP_FACTOR"]  # a sample interval above this many nominal periods counts as a (radio) gap
WINDOW_SPAN_FACTOR: float = _C["WINDOW_SPAN_FACTOR"]  # a standstill window spanning more than this times its length
QUANT_RAD_S: float = _C["QUANT_RAD_S"]  # standstill statistics on integer counts of this size (exact sums)
MAX_LISTED = int(_C["MAX_LISTED"])  # gaps / standstill runs / bias events listed in diagnostics (all are counted)
INPLANE_ACCEL_MAX_AGE_S: float = _C["INPLANE_ACCEL_MAX_AGE_S"]  # a wheel's in-plane rate counts this long after accel
YAW_SOURCES = ("auto", "inplane", "differential")  # OdometryEstimator's yaw_source ([odometry] yaw_source)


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
        """A batch of no outputs for ``wheel``."""
        return cls(wheel, _empty(), _empty(), _empty(), _empty())

    @classmethod
    def concat(cls, wheel: str, batches: list[SpeedBatch]) -> SpeedBatch:
        """``batches`` joined in order, labelled ``wheel``; no batches: `empty`."""
        if not batches:
            return cls.empty(wheel)
        return cls(wheel, *(np.concatenate([getattr(b, f) for b in batches]) for f in _SPEED_FIELDS))


_SPEED_FIELDS = ("t", "omega_rad_s", "bias_rad_s", "speed_m_s")


@dataclass(init=False)
class OdometryBatch:
    """Dead reckoning (eq. 16) at ``filt.output_rate_hz``; ``s_left_m``/``s_right_m`` are cumulative wheel distances.

    Besides the eight pose columns (the dataclass fields, which other code builds batches from), a batch holds the
    heading's uncertainty (docs/inplane.md): ``yaw_rate_var``, the variance of each step's yaw rate ((rad/s)^2,
    infinite on frozen steps), and ``yaw_var``, the heading variance accumulated since the origin (rad^2). They
    are NaN when not given (a batch built from the eight columns only).
    """

    t: F64
    x_m: F64
    y_m: F64
    yaw_enu: F64
    v_m_s: F64
    yaw_rate_rad_s: F64
    s_left_m: F64
    s_right_m: F64

    def __init__(
        self,
        t: F64,
        x_m: F64,
        y_m: F64,
        yaw_enu: F64,
        v_m_s: F64,
        yaw_rate_rad_s: F64,
        s_left_m: F64,
        s_right_m: F64,
        yaw_rate_var: F64 | None = None,
        yaw_var: F64 | None = None,
    ) -> None:
        self.t = t
        self.x_m = x_m
        self.y_m = y_m
        self.yaw_enu = yaw_enu
        self.v_m_s = v_m_s
        self.yaw_rate_rad_s = yaw_rate_rad_s
        self.s_left_m = s_left_m
        self.s_right_m = s_right_m
        nan = np.full(np.shape(t), np.nan)
        self.yaw_rate_var: F64 = nan if yaw_rate_var is None else yaw_rate_var
        self.yaw_var: F64 = nan.copy() if yaw_var is None else yaw_var

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def empty(cls) -> OdometryBatch:
        """A batch of no rows."""
        return cls(*(_empty() for _ in _ODOM_COLUMNS))

    @classmethod
    def concat(cls, batches: list[OdometryBatch]) -> OdometryBatch:
        """``batches`` joined in order; no batches: `empty`."""
        if not batches:
            return cls.empty()
        return cls(*(np.concatenate([getattr(b, c) for b in batches]) for c in _ODOM_COLUMNS))

    def slice(self, start: int, stop: int) -> OdometryBatch:
        """Rows ``start:stop`` of every column (numpy views, not copies)."""
        return OdometryBatch(*(getattr(self, c)[start:stop] for c in _ODOM_COLUMNS))


# the pose columns (dataclass fields) and the heading's uncertainty, in the order of speedcore's odometry tuple
_ODOM_COLUMNS = (*(f.name for f in fields(OdometryBatch)), "yaw_rate_var", "yaw_var")


@dataclass
class OdometryOutput:
    """What one `OdometryEstimator.feed` call completed: per-wheel speeds and dead reckoning."""

    speeds: dict[str, SpeedBatch]
    odom: OdometryBatch

    @classmethod
    def concat(cls, outputs: list[OdometryOutput]) -> OdometryOutput:
        """``outputs`` joined in order, per wheel and for the odometry; each must hold both wheels' speeds."""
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


def _wheel_core(
    wheel: WheelConfig, filt: FilterConfig, sample_rate_hz: float, inplane: bool = False
) -> speedcore.WheelPipeline:
    """The Rust pipeline of one wheel for this configuration (``inplane``: with the in-plane yaw estimator)."""
    if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
        raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz!r}")
    return speedcore.WheelPipeline(
        wheel.axle_axis,
        wheel.effective_radius_m,
        float(sample_rate_hz),
        gyro_noise(filt),
        kind="kf" if filt.kind == "kf" else "rls",
        q_omega=filt.q_omega,
        rls_forgetting=filt.rls_forgetting,
        output_rate_hz=float(filt.output_rate_hz),
        standstill_window_s=filt.standstill_window_s,
        standstill_threshold_rad_s=filt.standstill_threshold_rad_s,
        bias_init_min_s=filt.bias_init_min_s,
        inplane=inplane,
    )


def _wheel_diagnostics(core: dict[str, Any], filt: FilterConfig, radius_m: float, inplane: bool) -> dict[str, Any]:
    """The diagnostics dict of one wheel from the Rust counters (with ``inplane``: the in-plane estimator's too)."""
    t_first = core["t_first_s"]
    span = (core["t_last_s"] - t_first) if t_first is not None else 0.0
    n = core["samples"]
    rate = core["sample_rate_hz"]
    out: dict[str, Any] = {
        "samples": n,
        "dropped_non_increasing": core["dropped"],
        "sample_rate_hz": rate,
        "measured_rate_hz": (n - 1) / span if span > 0 else None,
        "gaps": core["gaps"],
        "gap_lost_s": round(core["gap_lost_s"], 6),
        "long_gaps": core["long_gaps"],
        "long_gaps_held_s": round(core["long_gaps_held_s"], 6),
        "long_gap_list": core["long_gap_list"],
        "standstill_s": core["standstill_samples"] / rate,
        "standstill_runs": core["standstill_runs"],
        "standstill_run_list": core["standstill_run_list"],
        "bias_initialised": core["bias_rad_s"] is not None,
        "bias_rad_s": core["bias_rad_s"],
        "bias_reseeds": core["bias_reseeds"],
        "bias_reseed_list": core["bias_reseed_list"],
        "outputs": core["outputs"],
        "outputs_skipped_gap": core["outputs_skipped_gap"],
        "filter": filt.kind,
        "rls_forgetting_per_sample": core["rls_forgetting_per_sample"],
        "radius_m": radius_m,
    }
    if inplane:
        out["accel_samples"] = core["accel_samples"]
        # the in-plane estimator (docs/inplane.md): None before the first accelerometer sample; else locked,
        # tilt_rad, axle_scale, mount_radius_m, mount_offset_m, gyro_bias_rad_s, accel_bias_m_s2, axle_bias_rad_s,
        # rate_scale_error, noise_rad_s, accel_noise_m_s2, samples, saturated, standstill_samples, relocks
        out["inplane"] = core["inplane"]
    return out


# ---------------------------------------------------------------------------------------------------- one wheel


class WheelEstimator:
    """Per-wheel estimation: axle rate, standstill, bias initialisation, rate filter, output averaging.

    ``feed(t_s, gyro_rad_s, accel_m_s2=None)`` takes samples on the common (host) clock in seconds, (N, 3) rad/s
    and optionally (N, 3) m/s^2 (NaN rows allowed), and returns the output intervals they complete. Samples whose
    time does not increase are dropped (counted in diagnostics). With ``inplane``, the wheel runs the in-plane yaw
    estimator from its first accelerometer sample on, and its axle scale corrects the axle rate (eq. I15).
    """

    def __init__(
        self, name: str, wheel: WheelConfig, filt: FilterConfig, sample_rate_hz: float, inplane: bool = False
    ) -> None:
        self.name = name
        self.wheel = wheel
        self.filt = filt
        self.sample_rate_hz = float(sample_rate_hz)
        self.output_rate_hz = float(filt.output_rate_hz)
        self.radius_m = wheel.effective_radius_m
        self.noise = gyro_noise(filt)
        self._core = _wheel_core(wheel, filt, self.sample_rate_hz, inplane)
        # eqs. 13-14: per sample at this rate, keeping the memory in seconds of filt.rls_forgetting at 1660 Hz
        self.rls_forgetting_per_sample: float | None = self._core.rls_forgetting_per_sample  # None for "kf"
        self.inplane = inplane

    def feed(
        self, t_s: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike | None = None
    ) -> SpeedBatch:
        """Process samples (t: (N,) s on the common clock; gyro: (N, 3) rad/s; accel: (N, 3) m/s^2 or None);
        returns the completed outputs."""
        try:
            cols = self._core.feed(t_s, gyro_rad_s, accel_m_s2)
        except speedcore.ParameterError as e:
            raise ValueError(str(e)) from e
        return SpeedBatch(self.name, *cols)

    def diagnostics(self) -> dict[str, Any]:
        """Counters and state: samples, dropped, gaps (radio and long), standstill and bias re-seeds, outputs; with
        ``inplane`` also accel_samples and the in-plane estimator's state (``inplane``)."""
        return _wheel_diagnostics(self._core.diagnostics(), self.filt, self.radius_m, self.inplane)


# ---------------------------------------------------------------------------------------------------- both wheels


class OdometryEstimator:
    """Both wheels and dead reckoning (eq. 16) on the common output grid.

    ``feed(t_s, wheel_index, gyro_rad_s, accel_m_s2=None)`` takes interleaved samples of both wheels (wheel_index 0
    left, 1 right; accelerometer (N, 3) m/s^2 with NaN rows, or None). ``sample_rate_hz`` is the per-wheel gyro
    rate (a float, or a mapping wheel name -> rate). ``yaw_source`` is where the heading comes from (`YAW_SOURCES`,
    the config's ``[odometry] yaw_source``; see the module docstring): the default "differential" is eq. 16.
    ``inplane_offset_rad_s``: a constant offset of the in-plane yaw rates to take out (docs/inplane.md eq. I23; the
    self-calibration's ``yaw_rate_offset_rad_s``).
    """

    def __init__(
        self,
        vehicle: VehicleConfig,
        filt: FilterConfig,
        sample_rate_hz: float | Mapping[str, float] = 1660.0,
        yaw_source: str = "differential",
        inplane_offset_rad_s: float = 0.0,
    ) -> None:
        if yaw_source not in YAW_SOURCES:
            raise ValueError(f"yaw_source must be one of {', '.join(YAW_SOURCES)}, got {yaw_source!r}")
        self.vehicle = vehicle
        self.filt = filt
        self.yaw_source = yaw_source
        self.sample_rates_hz = (
            {w: float(sample_rate_hz[w]) for w in WHEEL_NAMES}
            if isinstance(sample_rate_hz, Mapping)
            else dict.fromkeys(WHEEL_NAMES, float(sample_rate_hz))
        )
        self.output_rate_hz = float(filt.output_rate_hz)
        inplane = yaw_source != "differential"
        left, right = (_wheel_core(vehicle.wheel(w), filt, self.sample_rates_hz[w], inplane) for w in WHEEL_NAMES)
        self._core = speedcore.OdometryPipeline(left, right, vehicle.track_width_m, yaw_source=yaw_source,
                                                inplane_offset_rad_s=inplane_offset_rad_s)
        self._origin = (0.0, 0.0, 0.0)

    @property
    def core(self) -> speedcore.OdometryPipeline:
        """The Rust pipeline behind this one, for `speedcore.WheelStream` (the daemon's wheel path feeds it
        directly; `set_origin` and `diagnostics` here keep working on it)."""
        return self._core

    def set_origin(self, x_m: float, y_m: float, yaw_enu: float) -> None:
        """Anchor dead reckoning: before any output the track starts at this pose; afterwards the current pose
        (at the last output) is replaced by it and dead reckoning continues from there."""
        self._origin = (float(x_m), float(y_m), float(yaw_enu))
        self._core.set_origin(*self._origin)

    def seed_inplane_from(self, other: OdometryEstimator) -> None:
        """Start both wheels' in-plane estimators from what ``other``'s have learnt over a drive (the second pass of
        offline processing: docs/inplane.md)."""
        self._core.seed_inplane_from(other._core)

    def feed(
        self,
        t_s: npt.ArrayLike,
        wheel_index: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike | None = None,
    ) -> OdometryOutput:
        """Process interleaved samples of both wheels; returns the speeds and odometry they complete."""
        wi = np.asarray(wheel_index)
        if wi.dtype != np.uint8 and wi.size and not bool(((wi == 0) | (wi == 1)).all()):
            raise ValueError("wheel_index must be 0 (left) or 1 (right)")  # before a cast to uint8 could wrap it
        try:
            left, right, odom = self._core.feed(t_s, wi, gyro_rad_s, accel_m_s2)
        except speedcore.ParameterError as e:
            raise ValueError(str(e)) from e
        return OdometryOutput({"left": SpeedBatch("left", *left), "right": SpeedBatch("right", *right)},
                              OdometryBatch(*odom))

    def run(
        self,
        t_s: F64,
        wheel_index: npt.NDArray[Any],
        gyro_rad_s: F64,
        accel_m_s2: F64 | None = None,
        progress: Callable[[int, int], None] | None = None,
        chunk: int = 1 << 20,
    ) -> OdometryOutput:
        """Feed a whole recording (accelerometer (N, 3) with NaN rows, or None) in chunks of ``chunk`` samples and
        return everything concatenated (the result does not depend on ``chunk``). ``progress(done, total)`` is
        called after each chunk."""
        outs = []
        n = len(t_s)
        for i in range(0, n, chunk):
            a = None if accel_m_s2 is None else accel_m_s2[i : i + chunk]
            outs.append(self.feed(t_s[i : i + chunk], wheel_index[i : i + chunk], gyro_rad_s[i : i + chunk], a))
            if progress is not None:
                progress(min(n, i + chunk), n)
        return OdometryOutput.concat(outs)

    def diagnostics(self) -> dict[str, Any]:
        """Per-wheel diagnostics and odometry counters; for the yaw sources "auto" and "inplane" also the wheels'
        in-plane estimators and the heading (relative scale fit); "differential" gives the diagnostics of eq. 16."""
        core = self._core.diagnostics()
        held = core["held_outputs"]
        inplane = self.yaw_source != "differential"
        out: dict[str, Any] = {
            "wheels": {
                w: _wheel_diagnostics(
                    self._core.wheel_diagnostics(i), self.filt, self.vehicle.wheel(w).effective_radius_m, inplane
                )
                for i, w in enumerate(WHEEL_NAMES)
            },
            "odometry": {
                "outputs": core["outputs"],
                "held_outputs": {"left": held[0], "right": held[1]},
                "frozen_steps": core["frozen_steps"],
                "pose": core["pose"],
                "origin": list(self._origin),
                "track_width_m": self.vehicle.track_width_m,
                "output_rate_hz": self.output_rate_hz,
            },
        }
        if inplane:
            # yaw_source, inplane_seen, relative_scale (the right wheel's distance over the left's, less 1) and its
            # sigma, yaw_gain_error, inplane_steps, corrected_differential_steps, fit_steps
            out["odometry"]["heading"] = core["heading"]
        return out
