"""``inertial-gateway process DRIVE --out OUT``: a drive in the interchange layout processed offline
(`processing.process_drive`), its summary printed."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from ..config import WHEEL_NAMES, ConfigError
from ..interchange import DriveError
from ..processing import process_drive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway process``."""
    parser.add_argument("drive", help="drive folder (interchange layout: imu.csv, gps.csv, vehicle.toml, ...)")
    parser.add_argument("--out", required=True, help="output folder (speeds.csv, odometry.csv, trajectory.csv, ...)")
    parser.add_argument("--filter", choices=("kf", "rls"), default=None, help="rate filter (default: config, kf)")
    parser.add_argument("--mode", choices=("online", "paper"), default=None,
                        help="fusion: online fixed-lag smoother or the paper's batch graph (default: config, online)")
    parser.add_argument("--config", default=None, help="gateway.toml for [filter] and [fusion] settings")
    parser.add_argument("--calibrate", action="store_true", default=None,
                        help="also the GTSAM calibration graph (both radius scales and the track width from GPS "
                             "positions), then re-run with them")
    parser.add_argument("--calibration", metavar="FILE", default=None,
                        help="the vehicle's calibration: start from FILE when it exists, write it back updated "
                             "(default: the config's [calibration] file)")
    parser.add_argument("--no-self-calibration", action="store_true",
                        help="use the vehicle.toml values as they are (no radius, track or compass calibration "
                             "from this drive, no best initial heading)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots and report.html")
    parser.add_argument("--progress", choices=("auto", "on", "off"), default="auto", help="progress bar on stderr")


def _summary(report: dict[str, Any]) -> str:
    lines = [
        (f"processed {report['drive']}: {report['counts']['imu_rows']} IMU rows, "
         f"{report['counts']['gps_fixes']} GPS fixes, in {report['timings']['total_s']:.2f} s")
    ]
    acc = report.get("accuracy")
    if acc:
        sp = acc["speed"]
        lines.append("speed RMSE: " + ", ".join(
            f"{w} {sp[w]['rmse_m_s']:.4f} m/s ({sp[w]['rmse_pct_of_mean_speed']:.2f} % of mean)" for w in WHEEL_NAMES))
        dr = acc.get("dead_reckoning")
        if dr:
            ta = dr["truth_aligned"]
            lines.append(f"dead reckoning (truth-aligned): final {ta['final_error_m']:.2f} m "
                         f"({ta['final_error_pct_of_path']:.2f} % of {ta['path_length_m']:.0f} m), "
                         f"RMSE {ta['rmse_m']:.2f} m ({ta['rmse_pct_of_path']:.2f} %)")
            an = dr["anchored"]
            lines.append(f"dead reckoning (anchored at GPS + heading): RMSE {an['rmse_m']:.2f} m")
        if "fused" in acc:
            lines.append(f"fused RMSE {acc['fused']['rmse_m']:.2f} m vs raw GPS {acc['raw_gps']['rmse_m']:.2f} m")
    lines += [f"note: {n}" for n in report.get("notes", [])]
    cal = report.get("calibration")
    if cal:
        def num(key: str, fmt: str, scale: float = 1.0) -> str:
            v = cal.get(key)
            return format(scale * v, fmt) if isinstance(v, (int, float)) and math.isfinite(v) else "n/a"

        found = (f"radius scales left {num('radius_scale_left', '.4f')} +- {num('sigma_radius_scale_left', '.2f', 100)}"
                 f" %, right {num('radius_scale_right', '.4f')} +- {num('sigma_radius_scale_right', '.2f', 100)} %, "
                 f"track {num('track_width_m', '.3f')} +- {num('sigma_track_width_m', '.3f')} m")
        lines.append(f"calibration applied: {found}" if cal.get("applied") else
                     f"calibration NOT applied (not reliable: radius sigma over 0.5 % or track over 3 %; a longer "
                     f"drive with turns and straights helps): {found}")
    sc = report.get("self_calibration")
    if sc:
        lines.append("self-calibration: " + _self_calibration_line(sc))
    return "\n".join(lines)


_SHOWN = (("radius_scale", "radius scale", 1.0, ".4f", "%.2f %%", 100.0), ("relative_scale", "relative scale", 1.0,
          "+.4f", "%.2f %%", 100.0), ("track_width_m", "track", 1.0, ".3f", "%.3f m", 1.0),
          ("compass_offset_deg", "compass offset", 1.0, ".1f", "%.1f deg", 1.0))


def _self_calibration_line(sc: dict[str, Any]) -> str:
    """The merged estimates with their sigmas, which were applied, and the file."""
    est = sc["merged"]["estimates"]
    parts = []
    for key, label, _k, fmt, sigma_fmt, sigma_scale in _SHOWN:
        e = est.get(key)
        if e is None:
            continue
        mark = " (applied)" if key in sc["applied"] else ""
        parts.append(f"{label} {format(e['value'], fmt)} +- {sigma_fmt % (sigma_scale * e['sigma'])}{mark}")
    where = f"; written to {sc['file']}" if sc.get("saved") else ""
    return (", ".join(parts) or "nothing observable on this drive") + where


def main(args: argparse.Namespace) -> int:
    """``inertial-gateway process``: 0 on success, 2 on a bad drive or configuration."""
    progress = {"auto": None, "on": True, "off": False}[args.progress]
    try:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"process: --out {args.out}: cannot create the output folder: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        report = process_drive(
            args.drive, args.out, filter_kind=args.filter, mode=args.mode, config=args.config,
            calibrate=args.calibrate, plots=not args.no_plots, progress=progress,
            calibration_file=args.calibration, self_calibrate=not args.no_self_calibration,
        )
    except (DriveError, ConfigError) as exc:
        print(f"process: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # writing the outputs: disk full, permissions
        print(f"process: {exc.filename or args.out}: cannot write: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(_summary(report))
    plots = ", the plots (*.png) and report.html" if not args.no_plots else ""
    print(f"wrote {args.out}/speeds.csv, odometry.csv, trajectory.csv, report.json{plots}")
    return 0
