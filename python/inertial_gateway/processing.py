"""Offline processing of a drive in the interchange layout (the library of ``inertial-gateway process``).

Reads the drive (`interchange`), runs the same estimation code as the daemon (`pipeline.OdometryEstimator`), anchors dead
reckoning at the first valid GPS fix (UTM, zone chosen at that fix) and the first heading, fuses odometry, GPS and
heading with GTSAM (`fusion`, online fixed-lag smoother or the paper's batch graph), and writes ``speeds.csv``,
``odometry.csv``, ``trajectory.csv`` and ``report.json`` (plus plots and ``report.html``, see `report`).

When the drive has ``truth.csv``, the report scores the run (definitions in `score_against_truth`):

- ``speed``: per wheel, RMSE of the output speed against the true wheel speed (m/s, and % of the mean true speed
  while moving);
- ``dead_reckoning``: position error of odometry against truth, as the final error and the RMSE over the drive, in
  metres and in % of the true path length; ``anchored`` is odometry.csv as written (first GPS fix, first compass
  heading), ``truth_aligned`` the same track started at the true initial pose (the odometry's own drift);
- ``fused`` and ``raw_gps``: RMSE of the fused trajectory and of the raw GPS fixes against truth.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from . import __version__
from . import calibration as calib
from .config import (
    WHEEL_NAMES,
    CalibrationConfig,
    FilterConfig,
    FusionConfig,
    GatewayConfig,
    OdometryConfig,
    VehicleConfig,
    load_gateway,
)
from .gnss import wrap_angle
from .interchange import (
    Drive,
    DriveError,
    GpsData,
    HeadingData,
    TruthData,
    read_drive,
    write_odometry,
    write_speeds,
    write_trajectory,
)
from .pipeline import OdometryBatch, OdometryEstimator, OdometryOutput

F64 = npt.NDArray[np.float64]

PROGRESS_MIN_SAMPLES = 1_000_000  # show a progress bar for drives with at least this many IMU samples
MOVING_M_S = 0.1  # "moving" for the mean speed in the speed score
GPS_COURSE_MIN_M = 10.0  # without a heading: initial yaw from the first fixes this far apart
ANCHOR_FIT_M = 300.0  # offline, the initial heading from the dead reckoning of this much driving fitted to GPS
ANCHOR_FIT_MIN_M = 50.0  # ... or of the whole drive when shorter, but not less than this
TRAJECTORY_RATE_HZ = 10.0  # trajectory.csv: fused poses at least this often, GPS outages included
COURSE_ALIGN_M = 20.0  # the score's DR drift: start position and the course of the first 20 m aligned to truth


# ---------------------------------------------------------------------------------------------------- progress


class Progress:
    """A minimal progress bar on a text stream (stderr): redrawn in place on a terminal, else a line per 10 %."""

    def __init__(self, label: str, stream: TextIO | None = None, enabled: bool = True, width: int = 30) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_decile = -1
        self._t0 = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        frac = min(1.0, done / total)
        elapsed = time.perf_counter() - self._t0
        if self.tty:
            n = round(frac * self.width)
            bar = "#" * n + "." * (self.width - n)
            self.stream.write(f"\r{self.label} [{bar}] {frac * 100:5.1f} % {elapsed:6.1f} s")
            if done >= total:
                self.stream.write("\n")
        else:
            decile = int(frac * 10)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(f"{self.label}: {frac * 100:.0f} % ({elapsed:.1f} s)\n")
        self.stream.flush()


# ---------------------------------------------------------------------------------------------------- scoring


def _rmse(e: F64) -> float:
    return float(np.sqrt(np.mean(np.square(e)))) if e.size else math.nan


def _truth_at(truth: TruthData, t: F64) -> tuple[F64, F64, npt.NDArray[np.bool_]]:
    inside = (t >= truth.t[0]) & (t <= truth.t[-1])
    return np.interp(t, truth.t, truth.x_m), np.interp(t, truth.t, truth.y_m), inside


def score_speed(out: OdometryOutput, truth: TruthData) -> dict[str, Any]:
    """Per wheel: RMSE of the output speed against truth (interpolated at the output times inside the truth span),
    and that RMSE in % of the mean true wheel speed over the samples where the true speed exceeds 0.1 m/s."""
    res: dict[str, Any] = {"definition": "RMSE of speeds.csv vs truth v_<wheel> at the output times; pct = "
                           f"100 * rmse / mean(|v_truth|) over samples with |v_truth| > {MOVING_M_S} m/s"}
    for w, v_true in (("left", truth.v_left_m_s), ("right", truth.v_right_m_s)):
        b = out.speeds[w]
        inside = (b.t >= truth.t[0]) & (b.t <= truth.t[-1])
        vt = np.interp(b.t[inside], truth.t, v_true)
        e = b.speed_m_s[inside] - vt
        moving = np.abs(vt) > MOVING_M_S
        mean_speed = float(np.mean(np.abs(vt[moving]))) if moving.any() else math.nan
        rmse = _rmse(e)
        res[w] = {
            "rmse_m_s": rmse,
            "rmse_moving_m_s": _rmse(e[moving]),
            "mean_error_m_s": float(np.mean(e)) if e.size else math.nan,
            "mean_speed_m_s": mean_speed,
            "rmse_pct_of_mean_speed": 100.0 * rmse / mean_speed if mean_speed > 0 else math.nan,
            "samples": int(e.size),
        }
    return res


def _align_to(odom: OdometryBatch, x0: float, y0: float, yaw0: float) -> tuple[F64, F64, F64]:
    """The odometry track moved rigidly so that its first pose is (x0, y0, yaw0)."""
    d = yaw0 - float(odom.yaw_enu[0])
    c, s = math.cos(d), math.sin(d)
    dx = odom.x_m - odom.x_m[0]
    dy = odom.y_m - odom.y_m[0]
    return x0 + c * dx - s * dy, y0 + s * dx + c * dy, wrap_angle(odom.yaw_enu + d)


def course_alignment(odom: OdometryBatch, truth: TruthData) -> float | None:
    """The rotation (rad) that turns the odometry's course over its first `COURSE_ALIGN_M` driven into the true
    course over the same times (None on a drive shorter than that)."""
    t0 = float(odom.t[0])
    m = truth.t >= t0
    tt, tx, ty = truth.t[m], truth.x_m[m], truth.y_m[m]
    if tt.size < 2:
        return None
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(tx), np.diff(ty)))])
    if dist[-1] < COURSE_ALIGN_M:
        return None
    t1 = float(np.interp(COURSE_ALIGN_M, dist, tt))
    true_course = math.atan2(float(np.interp(t1, tt, ty)) - ty[0], float(np.interp(t1, tt, tx)) - tx[0])
    dx = float(np.interp(t1, odom.t, odom.x_m)) - float(np.interp(t0, odom.t, odom.x_m))
    dy = float(np.interp(t1, odom.t, odom.y_m)) - float(np.interp(t0, odom.t, odom.y_m))
    if math.hypot(dx, dy) < 0.5 * COURSE_ALIGN_M:
        return None
    return float(wrap_angle(true_course - math.atan2(dy, dx)))


def score_track(t: F64, x: F64, y: F64, truth: TruthData) -> dict[str, Any]:
    """Position error of a track against truth (at the track's times inside the truth span): final error and RMSE
    in metres and in % of the true path length over the same span, and the largest error."""
    tx, ty, inside = _truth_at(truth, t)
    if not inside.any():
        return {"samples": 0}
    e = np.hypot(x[inside] - tx[inside], y[inside] - ty[inside])
    ti = t[inside]
    m = (truth.t >= ti[0]) & (truth.t <= ti[-1])
    path = float(np.hypot(np.diff(truth.x_m[m]), np.diff(truth.y_m[m])).sum())
    return {
        "final_error_m": float(e[-1]),
        "rmse_m": _rmse(e),
        "max_error_m": float(e.max()),
        "path_length_m": path,
        "final_error_pct_of_path": 100.0 * float(e[-1]) / path if path > 0 else math.nan,
        "rmse_pct_of_path": 100.0 * _rmse(e) / path if path > 0 else math.nan,
        "max_error_pct_of_path": 100.0 * float(e.max()) / path if path > 0 else math.nan,
        "samples": int(e.size),
    }


def _yaw_rmse_deg(t: F64, yaw: F64, truth: TruthData) -> float:
    inside = (t >= truth.t[0]) & (t <= truth.t[-1])
    if not inside.any():
        return math.nan
    ty = np.interp(t[inside], truth.t, np.unwrap(truth.yaw_enu))
    return math.degrees(_rmse(wrap_angle(yaw[inside] - ty)))


def score_against_truth(
    out: OdometryOutput,
    truth: TruthData,
    trajectory: dict[str, F64] | None,
    gps_t: F64,
    gps_east: F64,
    gps_north: F64,
) -> dict[str, Any]:
    """All accuracy figures of a run (see the module docstring)."""
    odom = out.odom
    res: dict[str, Any] = {"speed": score_speed(out, truth)}
    if len(odom):
        dr: dict[str, Any] = {
            "definition": "position error |p_odometry(t) - p_truth(t)| at the odometry times; final = at the last "
            "time, rmse over the drive, max the largest; pct = 100 * error / true path length. anchored: "
            "odometry.csv as written (first GPS fix, best initial heading); truth_aligned: the same track started at "
            f"the true initial pose; course_aligned (the DR drift): started at the true initial position, rotated "
            f"so that its course over the first {COURSE_ALIGN_M:g} m driven is the true one",
        }
        dr["anchored"] = score_track(odom.t, odom.x_m, odom.y_m, truth)
        dr["anchored"]["yaw_rmse_deg"] = _yaw_rmse_deg(odom.t, odom.yaw_enu, truth)
        t0 = float(odom.t[0])
        x0, y0 = float(np.interp(t0, truth.t, truth.x_m)), float(np.interp(t0, truth.t, truth.y_m))
        yaw0 = float(np.interp(t0, truth.t, np.unwrap(truth.yaw_enu)))
        ax, ay, ayaw = _align_to(odom, x0, y0, yaw0)
        dr["truth_aligned"] = score_track(odom.t, ax, ay, truth)
        dr["truth_aligned"]["yaw_rmse_deg"] = _yaw_rmse_deg(odom.t, ayaw, truth)
        course = course_alignment(odom, truth)
        if course is not None:
            cx, cy, cyaw = _align_to(odom, x0, y0, float(odom.yaw_enu[0]) + course)
            dr["course_aligned"] = score_track(odom.t, cx, cy, truth)
            dr["course_aligned"]["yaw_rmse_deg"] = _yaw_rmse_deg(odom.t, cyaw, truth)
        res["dead_reckoning"] = dr
    if trajectory is not None and len(trajectory["t"]):
        fused = score_track(trajectory["t"], trajectory["x_m"], trajectory["y_m"], truth)
        fused["yaw_rmse_deg"] = _yaw_rmse_deg(trajectory["t"], trajectory["yaw_enu"], truth)
        res["fused"] = fused
    if gps_t.size:
        res["raw_gps"] = score_track(gps_t, gps_east, gps_north, truth)
    return res


# ---------------------------------------------------------------------------------------------------- steps


def initial_yaw(heading: HeadingData | None, gps_t: F64, east: F64, north: F64) -> tuple[float, str]:
    """First heading sample, or (no heading) the course between the first fix and the first one
    `GPS_COURSE_MIN_M` away."""
    if heading is not None and len(heading):
        return float(heading.yaw_enu[0]), heading.source
    if east.size:
        d = np.hypot(east - east[0], north - north[0])
        far = np.flatnonzero(d >= GPS_COURSE_MIN_M)
        if far.size:
            k = int(far[0])
            return math.atan2(north[k] - north[0], east[k] - east[0]), "gps course"
    return 0.0, "none (0 = east)"


def inplane_yaw_rate(drive: Drive, vehicle: VehicleConfig, t_grid: F64) -> tuple[F64, F64] | None:
    """The vehicle's yaw rate from both wheels' in-plane gyro axes (`speedcore.inplane_yaw_offline`, two passes:
    docs/inplane.md), inverse-variance mean of the wheels on ``t_grid``: (yaw_rate_rad_s, variance). None
    without accelerometer data."""
    imu = drive.imu
    if imu.accel_m_s2 is None or not np.isfinite(imu.accel_m_s2).any():
        return None
    from . import speedcore

    num = np.zeros(t_grid.size)
    den = np.zeros(t_grid.size)
    for i, w in enumerate(WHEEL_NAMES):
        m = imu.wheel == i
        wheel = getattr(vehicle, w)
        yaw, var, _est = speedcore.inplane_yaw_offline(
            imu.t[m], imu.gyro_rad_s[m], imu.accel_m_s2[m], wheel.axle_axis, rolling_radius_m=wheel.effective_radius_m
        )
        ok = np.isfinite(yaw) & np.isfinite(var) & (var > 0)
        if ok.sum() < 2:
            continue
        y = np.interp(t_grid, imu.t[m][ok], yaw[ok])
        v = np.interp(t_grid, imu.t[m][ok], var[ok])
        num += y / v
        den += 1.0 / v
    if not (den > 0).any():
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, np.nan), np.where(den > 0, 1.0 / den, np.inf)


def drive_calibration(drive: Drive, result: OdometryOutput, vehicle: VehicleConfig, gps: GpsData,
                      in_use: calib.Calibration, cfg: CalibrationConfig,
                      convergence: list[list[float]] | None = None) -> dict[str, calib.Estimate]:
    """This drive's own estimates of `calibration.ESTIMATES` (docs/calibration.md), relative to the configured
    vehicle (``drive.vehicle``): ``result`` was computed with ``vehicle``, the configured one with ``in_use``
    applied, so the radius scale found here multiplies the one in use. ``convergence`` receives the radius scale's
    [t, value, sigma] as the drive went on (when the receiver gives Doppler speed)."""
    assert gps.east_m is not None and gps.north_m is not None
    out: dict[str, calib.Estimate] = {}
    sl, sr = result.speeds["left"], result.speeds["right"]
    v_right = np.interp(sl.t, sr.t, sr.speed_m_s)
    _, applied = calib.apply(drive.vehicle, in_use, cfg)
    s_in_use = in_use.estimates["radius_scale"].value if "radius_scale" in applied else 1.0
    e_in_use = in_use.estimates["relative_scale"].value if "relative_scale" in applied else 0.0
    # eq. C1 (Doppler speed), else eq. C2 (displacement)
    found: calib.Estimate | None = None
    if gps.speed_m_s is not None and np.isfinite(gps.speed_m_s).sum() >= 10:
        ss = calib.SpeedScale()
        ss.add_many(calib.wheel_speed_at(sl.t, sl.speed_m_s, v_right, gps.t), gps.speed_m_s, gps.t)
        found = ss.estimate()
        if convergence is not None:  # the radius scale's estimate as the drive went on (eq. C1), for the report
            step = max(1, len(ss.history) // 400)
            convergence += [[t, v * s_in_use, sg * s_in_use] for t, v, sg in ss.history[::step]]
    if found is None and len(result.odom) > 1:
        od = result.odom
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(od.x_m), np.diff(od.y_m)))])
        found = calib.displacement_scale(od.t, od.x_m, od.y_m, dist, gps.t, gps.east_m, gps.north_m)
    if found is not None:
        out["radius_scale"] = dataclasses.replace(found, value=found.value * s_in_use, sigma=found.sigma * s_in_use)
    # eq. C3: track width and relative scale against the in-plane yaw rate
    ip = inplane_yaw_rate(drive, vehicle, sl.t)
    if ip is not None:
        k = found.value if found is not None else 1.0  # measured speeds times k are true ones
        track, rel = calib.track_and_relative_scale(sl.t, sl.speed_m_s, v_right, ip[0], ip[1], vehicle.track_width_m, k)
        if track is not None:
            out["track_width_m"] = track
        if rel is not None:
            out["relative_scale"] = dataclasses.replace(rel, value=rel.value + e_in_use)
    # eq. C7: a constant offset of the in-plane yaw rate (gyro g-sensitivity) from the fixes
    od = result.odom
    if ip is not None and len(od) > 1:
        r = calib.yaw_rate_offset(od.t, od.x_m, od.y_m, od.yaw_enu, gps.t, gps.east_m, gps.north_m)
        if r is not None:
            out["yaw_rate_offset_rad_s"] = dataclasses.replace(r, value=r.value + calib.yaw_rate_offset_applied(in_use))
    # eq. C4: compass offset against the course over ground
    h = drive.heading
    if h is not None and len(h):
        odo = result.odom
        ct, cc = calib.course_from_positions(gps.t, gps.east_m, gps.north_m, yaw_t=odo.t if len(odo) else None,
                                             yaw=odo.yaw_enu if len(odo) else None)
        c = calib.compass_offset(h.t, h.yaw_enu, ct, cc)
        if c is not None:
            out["compass_offset_deg"] = c
    return out


def best_initial_yaw(odom: OdometryBatch, gps: GpsData, heading: HeadingData | None,
                     compass_offset_rad: float | None, fit_m: float = ANCHOR_FIT_M) -> tuple[float, str]:
    """Offline, the drive's best estimate of the heading at the anchor (the first fix): the dead-reckoning track
    (anchored with any yaw) rotated onto the fixes of its first ``fit_m`` driven, or the whole drive when shorter
    (robust 2-D alignment: the DR shape is good to about 1 %; the GPS wander makes the rotation's error about
    3 m / half the extent), else the first compass heading less the estimated compass offset, else
    `initial_yaw`. Returns (yaw, how it was found)."""
    assert gps.east_m is not None and gps.north_m is not None
    if len(odom) > 1:
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(odom.x_m), np.diff(odom.y_m)))])
        if dist[-1] >= ANCHOR_FIT_MIN_M:
            fit_m = min(fit_m, float(dist[-1]))
            t_end = float(np.interp(fit_m, dist, odom.t))
            m = (gps.t >= odom.t[0]) & (gps.t <= t_end)
            if m.sum() >= 10:
                from .fusion.track import align_2d

                p = np.column_stack([np.interp(gps.t[m], odom.t, odom.x_m), np.interp(gps.t[m], odom.t, odom.y_m)])
                g = np.column_stack([gps.east_m[m], gps.north_m[m]])
                theta, *_ = align_2d(p, g)
                return float(wrap_angle(float(odom.yaw_enu[0]) + theta)), f"dead reckoning fitted to the fixes of the first {fit_m:.0f} m"
    if heading is not None and len(heading) and compass_offset_rad is not None:
        return float(wrap_angle(float(heading.yaw_enu[0]) - compass_offset_rad)), f"{heading.source} less the compass offset"
    return initial_yaw(heading, gps.t, gps.east_m, gps.north_m)


def _gps_utm(gps: GpsData) -> tuple[F64, F64, dict[str, Any]]:
    from .gnss import UtmProjector

    proj = UtmProjector()
    if not len(gps):
        return np.empty(0), np.empty(0), {"zone": None, "hemisphere": None}
    east, north = proj.to_utm(gps.lat_deg, gps.lon_deg)
    return east, north, {"zone": proj.zone, "hemisphere": "north" if proj.north else "south",
                         "epsg": proj.epsg, "projector": "inertial_gateway.gnss.UtmProjector (pyproj)"}


def run_pipeline(
    drive: Drive,
    vehicle: VehicleConfig,
    filt: FilterConfig,
    origin: tuple[float, float, float],
    progress: Callable[[int, int], None] | None = None,
    yaw_source: str = "differential",
    seed_from: OdometryEstimator | None = None,
    keep: list[OdometryEstimator] | None = None,
    inplane_offset_rad_s: float = 0.0,
) -> tuple[OdometryOutput, dict[str, Any], dict[str, float]]:
    """The daemon's estimation code over the whole drive: returns the outputs, diagnostics and sample rates.
    ``seed_from``: an earlier pass whose in-plane estimators start this one's; ``keep`` receives the estimator;
    ``inplane_offset_rad_s``: the in-plane yaw-rate offset to take out (calibration eq. C7)."""
    rates = drive.imu.sample_rate_hz()
    for w in WHEEL_NAMES:
        if not math.isfinite(rates[w]):
            raise DriveError(drive.path / "imu.csv", None, f"wheel '{w}' has fewer than 2 samples")
    pipe = OdometryEstimator(vehicle, filt, rates, yaw_source=yaw_source, inplane_offset_rad_s=inplane_offset_rad_s)
    pipe.set_origin(*origin)
    if seed_from is not None:
        pipe.seed_inplane_from(seed_from)
    if keep is not None:
        keep.append(pipe)
    out = pipe.run(drive.imu.t, drive.imu.wheel, drive.imu.gyro_rad_s, drive.imu.accel_m_s2, progress=progress)
    return out, pipe.diagnostics(), rates


@dataclass
class CalibratedRun:
    """What `calibrated_run` did: the final pass's outputs, diagnostics and sample rates, the vehicle and origin it
    used, and the calibration (what the file gave, what this drive found, the merged, which were applied)."""

    result: OdometryOutput
    diag: dict[str, Any]
    rates: dict[str, float]
    vehicle: VehicleConfig
    origin: tuple[float, float, float]
    first: OdometryEstimator
    inplane_offset_rad_s: float = 0.0
    yaw_source: str | None = None  # how the initial heading was found (None: the caller's)
    posterior: calib.Calibration | None = None
    found: dict[str, calib.Estimate] = field(default_factory=dict)
    applied_prior: list[str] = field(default_factory=list)
    applied: list[str] = field(default_factory=list)
    convergence: list[list[float]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def calibrated_run(drive: Drive, filt: FilterConfig, odometry: OdometryConfig, cal_cfg: CalibrationConfig,
                   prior: calib.Calibration, gps: GpsData, origin: tuple[float, float, float], show: bool = False,
                   self_calibrate: bool = True) -> CalibratedRun:
    """The estimation passes of offline processing (docs/calibration.md, "Offline"): pass 1 with ``prior``'s
    applied estimates, this drive's own calibration (`drive_calibration`) merged into ``prior``, the best initial
    heading, pass 2 with the merged estimates applied and the in-plane estimators started from pass 1's. Without
    ``self_calibrate``: pass 1 alone, with the configured vehicle. ``gps`` carries the fixes in UTM metres."""
    timings: dict[str, float] = {}
    vehicle, applied_prior = calib.apply(drive.vehicle, prior, cal_cfg) if self_calibrate else (drive.vehicle, [])
    offset = calib.yaw_rate_offset_applied(prior) if self_calibrate else 0.0
    t0 = time.perf_counter()
    keep: list[OdometryEstimator] = []
    result, diag, rates = run_pipeline(drive, vehicle, filt, origin, Progress("pipeline", enabled=show),
                                       yaw_source=odometry.yaw_source, keep=keep, inplane_offset_rad_s=offset)
    timings["pipeline_s"] = time.perf_counter() - t0
    run = CalibratedRun(result, diag, rates, vehicle, origin, keep[0], offset, applied_prior=applied_prior,
                        timings=timings)
    if not self_calibrate:
        return run
    t0 = time.perf_counter()
    found = drive_calibration(drive, result, vehicle, gps, prior, cal_cfg, run.convergence)
    dist = float(np.hypot(np.diff(result.odom.x_m), np.diff(result.odom.y_m)).sum()) if len(result.odom) else 0.0
    posterior = calib.merged(prior, found, dist)
    vehicle, applied = calib.apply(drive.vehicle, posterior, cal_cfg)
    yaw0, how = best_initial_yaw(result.odom, gps, drive.heading, calib.compass_offset_applied(posterior, cal_cfg))
    origin = (origin[0], origin[1], yaw0)
    offset = calib.yaw_rate_offset_applied(posterior)
    timings["self_calibration_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # the second pass starts the in-plane estimators from the first's (offline looks ahead)
    result, diag, rates = run_pipeline(drive, vehicle, filt, origin, Progress("pipeline (calibrated)", enabled=show),
                                       yaw_source=odometry.yaw_source, seed_from=run.first, inplane_offset_rad_s=offset)
    timings["pipeline_calibrated_s"] = time.perf_counter() - t0
    return dataclasses.replace(run, result=result, diag=diag, rates=rates, vehicle=vehicle, origin=origin,
                               inplane_offset_rad_s=offset, yaw_source=how, posterior=posterior, found=found,
                               applied=applied)


def run_fusion(
    out: OdometryOutput,
    gps: GpsData,
    heading: HeadingData | None,
    cfg: FusionConfig,
    track_width_m: float,
) -> tuple[dict[str, F64], dict[str, Any]]:
    """Fused trajectory (arrays t, x_m, y_m, yaw_enu) and the fusion's diagnostics: `fusion.fuse` (online: the
    drive replayed through `OnlineFusion` in time order, one pose per fix; paper: the batch graph). ``gps`` carries
    the fixes in UTM metres (``east_m``, ``north_m``). Calibration is done before, in the pipeline (see
    `process_loaded`), so the fusion gets ``calibrate = False``."""
    from . import fusion

    res = fusion.fuse(out.odom, gps, heading, dataclasses.replace(cfg, calibrate=False), track_width_m)
    traj = {k: np.asarray(res[k], dtype=np.float64) for k in ("t", "x_m", "y_m", "yaw_enu")}
    diag = res.get("diagnostics") or {}
    return traj, diag


def densify_trajectory(traj: dict[str, F64], odom: OdometryBatch, rate_hz: float = TRAJECTORY_RATE_HZ) -> dict[str, F64]:
    """The fused trajectory at every fix state and on a ``rate_hz`` grid between them and after the last one: each
    pose is the previous fused state composed with the dead-reckoning increment since it, so GPS outages (tunnels,
    garages) and the time between fixes have a pose too (interchange.md: trajectory.csv at least at 10 Hz)."""
    ts = np.asarray(traj["t"], dtype=np.float64)
    if ts.size == 0 or len(odom) < 2:
        return traj
    order = np.argsort(ts, kind="stable")
    ts, xs, ys, yaws = ts[order], traj["x_m"][order], traj["y_m"][order], traj["yaw_enu"][order]
    t_end = float(odom.t[-1])
    grid = np.arange(math.ceil(ts[0] * rate_hz) / rate_hz, t_end + 1e-9, 1.0 / rate_hz)
    t_out = np.union1d(ts, grid)
    t_out = t_out[(t_out >= ts[0]) & (t_out <= max(t_end, float(ts[-1])))]
    k = np.searchsorted(ts, t_out, side="right") - 1
    dr_yaw = np.unwrap(odom.yaw_enu)

    def dr(t: F64) -> tuple[F64, F64, F64]:
        return np.interp(t, odom.t, odom.x_m), np.interp(t, odom.t, odom.y_m), np.interp(t, odom.t, dr_yaw)

    xk, yk, wk = dr(ts[k])
    xt, yt, wt = dr(np.clip(t_out, odom.t[0], odom.t[-1]))
    c, s = np.cos(wk), np.sin(wk)
    fwd = c * (xt - xk) + s * (yt - yk)  # the increment in the DR body frame at the state
    left = -s * (xt - xk) + c * (yt - yk)
    cs, sn = np.cos(yaws[k]), np.sin(yaws[k])
    return {
        "t": t_out,
        "x_m": xs[k] + cs * fwd - sn * left,
        "y_m": ys[k] + sn * fwd + cs * left,
        "yaw_enu": wrap_angle(yaws[k] + (wt - wk)),
    }


def _fusion_counts(diag: dict[str, Any]) -> tuple[Any, Any]:
    """(fixes used, rejections by reason) from the diagnostics of either fusion mode."""
    for d in (diag, diag.get("online_pass") or {}):
        if isinstance(d, dict) and "fixes_used" in d:
            return d.get("fixes_used"), d.get("rejected")
    return None, None


def _calibrated_vehicle(vehicle: VehicleConfig, cal: dict[str, Any]) -> VehicleConfig:
    left = dataclasses.replace(vehicle.left, radius_scale=vehicle.left.radius_scale * float(cal["radius_scale_left"]))
    right = dataclasses.replace(
        vehicle.right, radius_scale=vehicle.right.radius_scale * float(cal["radius_scale_right"])
    )
    return dataclasses.replace(vehicle, left=left, right=right, track_width_m=float(cal["track_width_m"]))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def process_drive(
    drive_path: str | Path,
    out_dir: str | Path,
    filter_kind: str | None = None,
    mode: str | None = None,
    config: str | Path | None = None,
    calibrate: bool | None = None,
    plots: bool = True,
    progress: bool | None = None,
    calibration_file: str | Path | None = None,
    self_calibrate: bool = True,
) -> dict[str, Any]:
    """Read the drive folder and process it into ``out_dir``; returns the report (also written as report.json).
    ``calibration_file`` defaults to the config's ``[calibration] file`` (none without a config)."""
    t_start = time.perf_counter()
    gw = load_gateway(config) if config is not None else GatewayConfig()
    filt = gw.filter if filter_kind is None else dataclasses.replace(gw.filter, kind=filter_kind)
    fcfg = gw.fusion if mode is None else dataclasses.replace(gw.fusion, mode=mode)
    if calibrate is not None:
        fcfg = dataclasses.replace(fcfg, calibrate=calibrate)
    if calibration_file is None and gw.calibration.file:
        calibration_file = gw.calibration.file
    drive = read_drive(drive_path, accel=True)
    timings = {"parse_s": time.perf_counter() - t_start}
    timings.update({f"parse_{k}": v for k, v in drive.parse_s.items()})
    return process_loaded(drive, out_dir, filt, fcfg, plots=plots, progress=progress, config=config,
                          timings=timings, t_start=t_start, odometry=gw.odometry, cal_cfg=gw.calibration,
                          calibration_file=calibration_file, self_calibrate=self_calibrate)


def process_loaded(
    drive: Drive,
    out_dir: str | Path,
    filt: FilterConfig,
    fcfg: FusionConfig,
    plots: bool = True,
    progress: bool | None = None,
    config: str | Path | None = None,
    timings: dict[str, float] | None = None,
    t_start: float | None = None,
    odometry: OdometryConfig | None = None,
    cal_cfg: CalibrationConfig | None = None,
    calibration_file: str | Path | None = None,
    self_calibrate: bool = True,
) -> dict[str, Any]:
    """Process a drive already in memory (see `process_drive`).

    With ``self_calibrate`` (the default) the drive calibrates the vehicle (`calibration`, docs/calibration.md):
    starting from ``calibration_file`` when it exists (a corrupt or other vehicle's file is a note, not an error),
    the drive's own estimates are merged in, applied to the whole drive where their sigma is below ``cal_cfg``'s
    thresholds (offline looks ahead: speeds.csv and odometry.csv are computed again with them), the odometry is
    anchored at the best estimate of the initial heading, and the merged calibration is written back to
    ``calibration_file``."""
    odometry = odometry or OdometryConfig()
    cal_cfg = cal_cfg or CalibrationConfig()
    t_start = time.perf_counter() if t_start is None else t_start
    timings = {} if timings is None else dict(timings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    gps = drive.gps
    east, north, utm = _gps_utm(gps)
    if not len(gps):
        raise DriveError(drive.path / gps.source, None, "no valid GPS fix: cannot anchor the drive")
    yaw0, yaw_source = initial_yaw(drive.heading, gps.t, east, north)
    origin = (float(east[0]), float(north[0]), yaw0)
    gps_utm = dataclasses.replace(gps, east_m=east, north_m=north)  # the fixes as the fusion takes them

    show = progress if progress is not None else len(drive.imu) >= PROGRESS_MIN_SAMPLES
    notes: list[str] = []
    prior = calib.Calibration.for_vehicle(drive.vehicle)
    file_usable = True
    if self_calibrate and calibration_file is not None:
        prior, warning = calib.load(calibration_file, drive.vehicle)
        if warning:
            notes.append(warning + " (started from the configured values; the file is left as it is)")
            file_usable = False
    run = calibrated_run(drive, filt, odometry, cal_cfg, prior, gps_utm, origin, show, self_calibrate)
    timings.update(run.timings)
    result, diag, rates, vehicle, origin = run.result, run.diag, run.rates, run.vehicle, run.origin
    if run.yaw_source is not None:
        yaw_source = run.yaw_source
    self_cal: dict[str, Any] | None = None
    if run.posterior is not None:
        posterior = run.posterior
        saved = False
        if calibration_file is not None and file_usable:
            try:
                calib.save(calibration_file, posterior)
                saved = True
            except OSError as exc:
                notes.append(f"{calibration_file}: calibration not saved: {exc.strerror or exc}")
        self_cal = {
            "file": None if calibration_file is None else str(calibration_file),
            "saved": saved,
            "from_file": {k: e.to_json() for k, e in prior.estimates.items()},
            "applied_from_file": run.applied_prior,
            "this_drive": {k: e.to_json() for k, e in run.found.items()},
            "merged": posterior.to_json(),
            "applied": run.applied,
            "thresholds": dataclasses.asdict(cal_cfg),
            "radius_scale_convergence": run.convergence,
            "vehicle": {"radius_scale_left": vehicle.left.radius_scale, "radius_scale_right": vehicle.right.radius_scale,
                        "track_width_m": vehicle.track_width_m,
                        "inplane_yaw_rate_offset_rad_s": calib.yaw_rate_offset_applied(posterior)},
        }

    calibration: dict[str, Any] | None = None
    first_pass_speed: dict[str, Any] | None = None
    if fcfg.calibrate:
        # radius scales and track width from GPS (fusion.calibrate), then the pipeline again with them, so that
        # speeds.csv and odometry.csv are calibrated too
        from . import fusion

        t0 = time.perf_counter()
        calibration = dict(fusion.calibrate(result.odom, gps_utm, drive.heading, vehicle.track_width_m, fcfg))
        timings["calibrate_s"] = time.perf_counter() - t0
        calibration["applied"] = bool(calibration.get("reliable", False))
        if calibration["applied"]:
            if drive.truth is not None:
                first_pass_speed = score_speed(result, drive.truth)
            vehicle = _calibrated_vehicle(vehicle, calibration)
            t0 = time.perf_counter()
            result, diag, rates = run_pipeline(
                drive, vehicle, filt, origin, Progress("pipeline (calibrated)", enabled=show),
                yaw_source=odometry.yaw_source, seed_from=run.first, inplane_offset_rad_s=run.inplane_offset_rad_s,
            )
            timings["pipeline_calibrated_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    trajectory, fusion_diag = run_fusion(result, gps_utm, drive.heading, fcfg, vehicle.track_width_m)
    trajectory = densify_trajectory(trajectory, result.odom)
    timings["fusion_s"] = time.perf_counter() - t0
    fixes_used, rejected = _fusion_counts(fusion_diag)

    t0 = time.perf_counter()
    n_speed = write_speeds(out / "speeds.csv", result.speeds)
    n_odom = write_odometry(out / "odometry.csv", result.odom)
    n_traj = write_trajectory(
        out / "trajectory.csv", trajectory["t"], trajectory["x_m"], trajectory["y_m"], trajectory["yaw_enu"]
    )
    timings["write_s"] = time.perf_counter() - t0

    wheels = diag["wheels"]
    report: dict[str, Any] = {
        "inertial_gateway": __version__,
        "drive": str(drive.path),
        "settings": {
            "filter": dataclasses.asdict(filt),
            "fusion": dataclasses.asdict(fcfg),
            "vehicle": dataclasses.asdict(vehicle),
            "config_file": str(config) if config is not None else None,
            "sample_rate_hz": rates,
        },
        "notes": notes + [f"[filter] output_rate_hz {filt.output_rate_hz:g} is above wheel '{w}''s sample rate "
                          f"{rates[w]:.0f} Hz: outputs repeat between samples" for w in WHEEL_NAMES
                          if filt.output_rate_hz > rates[w]],
        "utm": utm,
        "origin": {"x_m": origin[0], "y_m": origin[1], "yaw_enu": origin[2], "t_gps": float(gps.t[0]),
                   "yaw_source": yaw_source},
        "counts": {
            "imu_rows": len(drive.imu),
            "samples": {w: wheels[w]["samples"] for w in WHEEL_NAMES},
            "frames": None,  # a CSV drive has no radio frames (see `inertial-gateway decode` for recordings)
            "dropped_samples": {w: wheels[w]["dropped_non_increasing"] for w in WHEEL_NAMES},
            "gaps": {w: wheels[w]["gaps"] for w in WHEEL_NAMES},
            "long_gaps": {w: wheels[w]["long_gaps"] for w in WHEEL_NAMES},
            "gps_rows_no_fix": gps.rows_no_fix,
            "gps_fixes": len(gps),
            "gps_fixes_used": fixes_used,
            "gps_rejected": rejected,
            "heading_samples": len(drive.heading) if drive.heading is not None else 0,
            "speeds_rows": n_speed,
            "odometry_rows": n_odom,
            "trajectory_rows": n_traj,
        },
        "pipeline": diag,
        "fusion": fusion_diag,
        "calibration": calibration,
        "self_calibration": self_cal,
        "gps_source": {"file": gps.source, "notes": gps.notes},
        "heading_source": None if drive.heading is None else {"file": drive.heading.source,
                                                              "notes": drive.heading.notes},
    }
    if drive.truth is not None:
        report["accuracy"] = score_against_truth(result, drive.truth, trajectory, gps.t, east, north)
        if first_pass_speed is not None:
            report["accuracy"]["speed_before_calibration"] = first_pass_speed
    if plots:
        from .report import write_report

        t0 = time.perf_counter()
        report["plots"] = write_report(out, result, drive, trajectory, east, north, report)
        timings["plots_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start
    report["timings"] = timings
    report = _jsonable(report)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    if plots:
        from .report import write_html

        write_html(out, report)
    return report
