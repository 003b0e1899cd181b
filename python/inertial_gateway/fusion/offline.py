"""The fusion of a whole recorded drive: `fuse_online` (the drive replayed through `OnlineFusion`), `fuse_batch`
(the paper's batch graph) and `fuse` (the configured one), each after `calibrate` when ``cfg.calibrate``."""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import FusionConfig
from ..gnss import wrap_angle
from ..pipeline import OdometryBatch
from .batch import fuse_paper
from .calibration import calibrate_inputs, reintegrate
from .online import DriveInputs, estimate_of, replay

if TYPE_CHECKING:
    from ..interchange import GpsData, HeadingData


def _calibrated(inputs: DriveInputs, cfg: FusionConfig,
                track_width_m: float) -> tuple[DriveInputs, float, dict[str, Any] | None]:
    """With ``cfg.calibrate``: the inputs re-integrated with the drive's calibration when it is applied, the
    track width to fuse with, and the calibration (None without ``cfg.calibrate``)."""
    if not cfg.calibrate:
        return inputs, track_width_m, None
    calibration = calibrate_inputs(inputs, cfg, track_width_m)
    if calibration["applied"]:
        inputs = dataclasses.replace(inputs, odom=reintegrate(inputs.odom, calibration))
        track_width_m = calibration["track_width_m"]
    return inputs, track_width_m, calibration


def fuse_batch(odom: OdometryBatch, gps: GpsData, heading: HeadingData | None, cfg: FusionConfig,
               track_width_m: float) -> dict[str, Any]:
    """Paper mode: batch Gauss-Newton over the whole drive (`batch.fuse_paper`).

    ``gps`` must carry the fixes in UTM metres (``east_m``, ``north_m``; ValueError otherwise). With
    ``cfg.calibrate`` the odometry is first re-integrated with the wheel radius scales and track width from
    `calibrate`.

    Returns arrays ``t, x_m, y_m, yaw_enu`` (UTM metres, ENU yaw) and ``is_fix`` (state at a fix), plus
    ``diagnostics`` (a dict) and ``calibration`` (the dict of `calibrate`, None without ``cfg.calibrate``).
    """
    inputs = DriveInputs.of(odom, gps, heading)
    t_start = time.perf_counter()
    inputs, track_width_m, calibration = _calibrated(inputs, cfg, track_width_m)
    return fuse_paper(inputs, cfg, track_width_m, calibration=calibration, t_start=t_start)


def fuse_online(odom: OdometryBatch, gps: GpsData, heading: HeadingData | None, cfg: FusionConfig,
                track_width_m: float) -> dict[str, Any]:
    """Online mode offline: replay the drive through `OnlineFusion`.

    ``gps`` must carry the fixes in UTM metres (``east_m``, ``north_m``; ValueError otherwise). Returns arrays
    ``t, x_m, y_m, yaw_enu``: the fixed-lag smoother's estimate of each fix state when it left the ``lag_s``
    window (so using up to ``lag_s`` of later data; ``smoothed`` is False for the few states the smoother never
    held, e.g. parked before the heading became observable, which keep their real-time value);
    ``published_t, published_x_m, published_y_m, published_yaw_enu, published_sigma_x_m, published_sigma_y_m,
    published_sigma_yaw_rad``: the poses published in real time at each fix, as the daemon would (filtered: data
    up to the fix only); ``diagnostics`` and ``calibration``. With ``cfg.calibrate`` the odometry is first
    re-integrated with the calibration of the whole drive (`calibrate`).
    """
    inputs, track_width_m, calibration = _calibrated(DriveInputs.of(odom, gps, heading), cfg, track_width_m)
    fusion, published = replay(inputs, cfg, track_width_m, keep_history=True)
    out: dict[str, Any] = {}
    # the fixed-lag smoothed estimate of every fix state (what the smoother held when it left the window)
    hist = [st for st in fusion.history if st.smoothed is not None or st.est is not None]
    origin = fusion.origin if fusion.origin is not None else np.zeros(2)
    best = [st.smoothed if st.smoothed is not None else estimate_of(st) for st in hist]
    out["t"] = np.array([st.t for st in hist])
    out["x_m"] = np.array([p[0] + origin[0] for p in best])
    out["y_m"] = np.array([p[1] + origin[1] for p in best])
    out["yaw_enu"] = wrap_angle(np.array([p[2] for p in best]))
    out["smoothed"] = np.array([st.smoothed is not None for st in hist])
    # the poses published in real time, as the daemon would
    for f in ("t", "x_m", "y_m", "yaw_enu", "sigma_x_m", "sigma_y_m", "sigma_yaw_rad"):
        out[f"published_{f}"] = np.array([getattr(p, f) for p in published])
    out["diagnostics"] = fusion.diagnostics() | {"mode": "online"}
    out["calibration"] = calibration
    return out


def fuse(odom: OdometryBatch, gps: GpsData, heading: HeadingData | None, cfg: FusionConfig,
         track_width_m: float) -> dict[str, Any]:
    """`fuse_batch` when ``cfg.mode == "paper"``, else `fuse_online`."""
    f = fuse_batch if cfg.mode == "paper" else fuse_online
    return f(odom, gps, heading, cfg, track_width_m)
