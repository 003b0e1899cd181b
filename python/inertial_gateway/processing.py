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
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from . import __version__
from .config import WHEEL_NAMES, FilterConfig, FusionConfig, GatewayConfig, VehicleConfig, load_gateway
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
            "time, rmse over the drive; pct = 100 * error / true path length. anchored: odometry.csv as written "
            "(first GPS fix, first heading); truth_aligned: the same track started at the true initial pose",
        }
        dr["anchored"] = score_track(odom.t, odom.x_m, odom.y_m, truth)
        dr["anchored"]["yaw_rmse_deg"] = _yaw_rmse_deg(odom.t, odom.yaw_enu, truth)
        t0 = float(odom.t[0])
        x0, y0 = float(np.interp(t0, truth.t, truth.x_m)), float(np.interp(t0, truth.t, truth.y_m))
        yaw0 = float(np.interp(t0, truth.t, np.unwrap(truth.yaw_enu)))
        ax, ay, ayaw = _align_to(odom, x0, y0, yaw0)
        dr["truth_aligned"] = score_track(odom.t, ax, ay, truth)
        dr["truth_aligned"]["yaw_rmse_deg"] = _yaw_rmse_deg(odom.t, ayaw, truth)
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
) -> tuple[OdometryOutput, dict[str, Any], dict[str, float]]:
    """The daemon's estimation code over the whole drive: returns the outputs, diagnostics and sample rates."""
    rates = drive.imu.sample_rate_hz()
    for w in WHEEL_NAMES:
        if not math.isfinite(rates[w]):
            raise DriveError(drive.path / "imu.csv", None, f"wheel '{w}' has fewer than 2 samples")
    pipe = OdometryEstimator(vehicle, filt, rates)
    pipe.set_origin(*origin)
    out = pipe.run(drive.imu.t, drive.imu.wheel, drive.imu.gyro_rad_s, progress=progress)
    return out, pipe.diagnostics(), rates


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
) -> dict[str, Any]:
    """Read the drive folder and process it into ``out_dir``; returns the report (also written as report.json)."""
    t_start = time.perf_counter()
    gw = load_gateway(config) if config is not None else GatewayConfig()
    filt = gw.filter if filter_kind is None else dataclasses.replace(gw.filter, kind=filter_kind)
    fcfg = gw.fusion if mode is None else dataclasses.replace(gw.fusion, mode=mode)
    if calibrate is not None:
        fcfg = dataclasses.replace(fcfg, calibrate=calibrate)
    drive = read_drive(drive_path)
    timings = {"parse_s": time.perf_counter() - t_start}
    timings.update({f"parse_{k}": v for k, v in drive.parse_s.items()})
    return process_loaded(drive, out_dir, filt, fcfg, plots=plots, progress=progress, config=config,
                          timings=timings, t_start=t_start)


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
) -> dict[str, Any]:
    """Process a drive already in memory (see `process_drive`)."""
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
    t0 = time.perf_counter()
    result, diag, rates = run_pipeline(drive, drive.vehicle, filt, origin, Progress("pipeline", enabled=show))
    timings["pipeline_s"] = time.perf_counter() - t0

    vehicle = drive.vehicle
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
                drive, vehicle, filt, origin, Progress("pipeline (calibrated)", enabled=show)
            )
            timings["pipeline_calibrated_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    trajectory, fusion_diag = run_fusion(result, gps_utm, drive.heading, fcfg, vehicle.track_width_m)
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
        "notes": [f"[filter] output_rate_hz {filt.output_rate_hz:g} is above wheel '{w}''s sample rate "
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
