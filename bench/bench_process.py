"""Offline processing speed: a one-hour, two-wheel drive at 1.66 kHz (11.95 million imu.csv rows, ~0.8 GB).

Measured (wall clock, this machine): parsing imu.csv (`interchange.read_imu`), the estimation pipeline
(`pipeline.OdometryEstimator.run`: axle rate, standstill detection, BiasInit, KalmanRate, 100 Hz output, dead
reckoning; per sample in Rust, speedcore.OdometryPipeline), and writing speeds.csv + odometry.csv. Target: parse +
pipeline under 20 s. GTSAM fusion is not part of this figure (see bench_fusion.py). Beside it, the daemon's view: the
cost of one `OdometryEstimator.feed` call on 10 ms chunks of both wheels (~33 samples, as the daemon feeds the pipeline
at full rate), over the first minute of the drive; target under 15 us per call.

The drive is generated once (synthetic, vectorised: stops every two minutes, cruising up to 8 m/s, gentle curves,
gyro bias and noise, packets of 4 samples interleaved as a receiver delivers them, 8 columns as the simulator
writes them) into a temporary folder and reused by later runs (``--dir`` to choose it, ``--regenerate`` to force).

Alternatives, on the first ``--baseline-rows`` rows of the same file (their time scaled to the hour is printed): the
numpy text readers ``np.loadtxt`` (numeric columns only, the wheel name skipped, so the baseline is favoured) and
``np.fromstring`` on the bytes, and the standard library ``csv`` module with ``float()``.
"""

from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import math
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from inertial_gateway import interchange as dv
from inertial_gateway.config import FilterConfig, VehicleConfig, WheelConfig, load_vehicle
from inertial_gateway.pipeline import OdometryEstimator

RATE_HZ = 1660.0
RADIUS_M = 0.30
TRACK_M = 1.45


def _speed_profile(t: np.ndarray) -> np.ndarray:
    """Vehicle speed (m/s): a 120 s cycle of 10 s standing, 2 m/s^2 up to 8 m/s, cruise, 2.5 m/s^2 braking."""
    c = np.mod(t, 120.0)
    v = np.clip(np.minimum((c - 10.0) * 2.0, (117.0 - c) * 2.5), 0.0, 8.0)
    return np.where(c < 10.0, 0.0, v)


def generate(folder: Path, minutes: float, seed: int = 1) -> None:
    """Write the synthetic drive (imu.csv, gps.csv, heading.csv, vehicle.toml) into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    duration = minutes * 60.0
    n = int(duration * RATE_HZ)
    vehicle = VehicleConfig(
        name="bench", track_width_m=TRACK_M,
        left=WheelConfig(radius_m=RADIUS_M, axle_axis="+y", node=0),
        right=WheelConfig(radius_m=RADIUS_M, axle_axis="-x", node=1),
    )
    dv.write_vehicle(folder / "vehicle.toml", vehicle)
    parts_t, parts_w, parts_g, parts_a, parts_order = [], [], [], [], []
    for wi, (axis, bias) in enumerate((("+y", (0.02, -0.03, 0.01)), ("-x", (-0.015, 0.025, -0.04)))):
        t_true = np.arange(n) / (RATE_HZ * (1 + 1e-4 * (wi - 0.5)))
        v = _speed_profile(t_true)
        kappa = 0.01 * np.sin(2 * np.pi * t_true / 300.0)  # curvature 1/m
        yaw_rate = v * kappa
        v_wheel = v * (1 + (TRACK_M / 2) * kappa * (1 if wi else -1))
        spin = v_wheel / RADIUS_M
        phi = np.cumsum(spin) / RATE_HZ
        g = np.empty((n, 3))
        k = "xyz".index(axis[1])
        sign = -1.0 if axis[0] == "-" else 1.0
        g[:, k] = sign * spin
        g[:, (k + 1) % 3] = yaw_rate * np.cos(phi)
        g[:, (k + 2) % 3] = -yaw_rate * np.sin(phi)
        g += np.asarray(bias) + 0.005 * rng.standard_normal((n, 3))
        acc = 9.81 * np.column_stack([np.cos(phi), np.sin(phi), np.zeros(n)]) + 0.05 * rng.standard_normal((n, 3))
        t = t_true + 1e-4 * rng.standard_normal(n)
        t = np.maximum.accumulate(t)
        t[1:] = np.maximum(t[1:], t[:-1] + 1e-6)  # strictly increasing per wheel
        parts_t.append(t)
        parts_w.append(np.full(n, wi, dtype=np.uint8))
        parts_g.append(g)
        parts_a.append(acc)
        parts_order.append(t_true[np.minimum((np.arange(n) // 4) * 4 + 3, n - 1)])  # packet of 4: sent after its last
    order = np.lexsort((np.concatenate([np.arange(n), np.arange(n)]), np.concatenate(parts_w),
                        np.concatenate(parts_order)))
    t = np.concatenate(parts_t)[order]
    w = np.concatenate(parts_w)[order]
    g = np.concatenate(parts_g)[order]
    a = np.concatenate(parts_a)[order]
    del parts_t, parts_g, parts_a
    dv.write_imu(folder / "imu.csv.tmp", t, w, g, a)
    os.replace(folder / "imu.csv.tmp", folder / "imu.csv")
    tg = np.arange(0.0, duration, 0.2)
    lat = 22.3149 + 1e-6 * np.cumsum(_speed_profile(tg)) * 0.2 / 0.111
    lon = np.full(tg.size, 87.3105)
    dv.write_gps(folder / "gps.csv", tg, lat, lon, np.full(tg.size, 30.0), np.ones(tg.size, dtype=int),
                 np.full(tg.size, 1.0))
    th = np.arange(0.0, duration, 0.1)
    dv.write_heading(folder / "heading.csv", th, np.full(th.size, math.pi / 2))


def feed_cost_us(
    vehicle: VehicleConfig, filt: FilterConfig, rates: dict[str, float], t: np.ndarray, w: np.ndarray, g: np.ndarray,
    seconds: float = 60.0,
) -> dict[str, float]:
    """Per-call cost of `OdometryEstimator.feed` on consecutive 10 ms chunks of the first ``seconds`` of the drive
    (each call timed alone; best of 3 passes for the mean)."""
    n = int(np.searchsorted(t, t[0] + seconds))
    edges = np.searchsorted(t[:n], np.arange(t[0], t[n - 1], 0.01))
    chunks = [(t[a:b], w[a:b], np.ascontiguousarray(g[a:b])) for a, b in itertools.pairwise(edges)]
    best = math.inf
    per_call = np.empty(len(chunks))
    for _ in range(3):
        pipe = OdometryEstimator(vehicle, filt, rates)
        for i, c in enumerate(chunks):
            t0 = time.perf_counter()
            pipe.feed(*c)
            per_call[i] = time.perf_counter() - t0
        if per_call.mean() < best:
            best = float(per_call.mean())
            p99 = float(np.percentile(per_call, 99))
    return {"mean_us": round(best * 1e6, 2), "p99_us": round(p99 * 1e6, 2),
            "samples_per_call": round(float(np.mean(np.diff(edges))), 1)}


def _rss_mb() -> float:
    try:
        import psutil

        return psutil.Process().memory_info().rss / 1e6
    except ImportError:  # pragma: no cover
        return math.nan


def baselines(path: Path, rows: int) -> dict[str, float]:
    """Seconds per row of the alternative readers on the first ``rows`` data rows of ``path``."""
    with path.open("rb") as fh:
        header = fh.readline()
        body = b"".join(fh.readline() for _ in range(rows))
    out: dict[str, float] = {}
    tmp = Path(tempfile.mkdtemp()) / "imu.csv"
    tmp.write_bytes(header + body)
    t0 = time.perf_counter()
    dv.read_imu(tmp)
    out["ours: interchange.read_imu"] = (time.perf_counter() - t0) / rows
    t0 = time.perf_counter()
    np.loadtxt(io.BytesIO(body), delimiter=",", usecols=(0, 2, 3, 4, 5, 6, 7))
    out["np.loadtxt (numeric columns only)"] = (time.perf_counter() - t0) / rows
    t0 = time.perf_counter()
    b = body.replace(b"left", b"0").replace(b"right", b"1").replace(b",", b" ")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        np.fromstring(b, dtype=np.float64, sep=" ")  # type: ignore[call-overload]
    out["np.fromstring on the bytes"] = (time.perf_counter() - t0) / rows
    t0 = time.perf_counter()
    for r in csv.reader(io.StringIO(body.decode())):
        (float(r[0]), r[1], float(r[2]), float(r[3]), float(r[4]))
    out["csv module + float()"] = (time.perf_counter() - t0) / rows
    tmp.unlink()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="drive length (default 60)")
    ap.add_argument("--dir", default=None, help="where to generate / find the drive")
    ap.add_argument("--regenerate", action="store_true")
    ap.add_argument("--baseline-rows", type=int, default=500_000)
    ap.add_argument("--filter", choices=("kf", "rls"), default="kf")
    args, _ = ap.parse_known_args()
    folder = Path(args.dir) if args.dir else Path(tempfile.gettempdir()) / f"ig-bench-drive-{args.minutes:g}min"
    imu_path = folder / "imu.csv"
    if args.regenerate or not imu_path.exists():
        t0 = time.perf_counter()
        generate(folder, args.minutes)
        print(f"generated {imu_path} ({imu_path.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.1f} s")
    size_mb = imu_path.stat().st_size / 1e6

    t0 = time.perf_counter()
    imu = dv.read_imu(imu_path)
    parse_s = time.perf_counter() - t0
    rss_after_parse = _rss_mb()
    vehicle = load_vehicle(folder / "vehicle.toml")
    rates = imu.sample_rate_hz()
    t0 = time.perf_counter()
    pipe = OdometryEstimator(vehicle, FilterConfig(kind=args.filter), rates)
    out = pipe.run(imu.t, imu.wheel, imu.gyro_rad_s)
    pipeline_s = time.perf_counter() - t0
    rss_after_pipeline = _rss_mb()
    feed_us = feed_cost_us(vehicle, FilterConfig(kind=args.filter), rates, imu.t, imu.wheel, imu.gyro_rad_s)
    outdir = Path(tempfile.mkdtemp())
    t0 = time.perf_counter()
    n_speed = dv.write_speeds(outdir / "speeds.csv", out.speeds)
    n_odom = dv.write_odometry(outdir / "odometry.csv", out.odom)
    write_s = time.perf_counter() - t0
    for p in outdir.iterdir():
        p.unlink()
    outdir.rmdir()
    diag = pipe.diagnostics()

    rows = len(imu)
    print(f"drive: {args.minutes:g} min, {rows} imu.csv rows ({size_mb:.0f} MB), {rates['left']:.1f} Hz per wheel")
    print(f"{'step':<34}{'seconds':>10}{'rows/s':>14}")
    print(f"{'parse imu.csv (interchange.read_imu)':<34}{parse_s:>10.2f}{rows / parse_s:>14.3g}")
    print(f"{'pipeline (' + args.filter + ', 100 Hz, eq. 16)':<34}{pipeline_s:>10.2f}{rows / pipeline_s:>14.3g}")
    print(f"{'parse + pipeline':<34}{parse_s + pipeline_s:>10.2f}   target < 20 s: "
          f"{'met' if parse_s + pipeline_s < 20 else 'NOT met'}")
    print(f"{'write speeds.csv + odometry.csv':<34}{write_s:>10.2f}   ({n_speed} + {n_odom} rows)")
    print(f"OdometryEstimator.feed on 10 ms chunks: {feed_us['mean_us']:.1f} us per call mean, "
          f"{feed_us['p99_us']:.1f} us p99 ({feed_us['samples_per_call']:.1f} samples per call; target < 15 us: "
          f"{'met' if feed_us['mean_us'] < 15 else 'NOT met'})")
    print(f"RSS after parse {rss_after_parse:.0f} MB, after pipeline {rss_after_pipeline:.0f} MB")
    print(f"standstill re-seeds: {diag['wheels']['left']['bias_reseeds']} left, "
          f"{diag['wheels']['right']['bias_reseeds']} right; gaps {diag['wheels']['left']['gaps']}")

    base_rows = min(args.baseline_rows, rows)
    base = baselines(imu_path, base_rows)
    print(f"\nreaders on the first {base_rows} rows (time scaled to the {rows} rows of the drive):")
    ours = base["ours: interchange.read_imu"]
    for name, per_row in base.items():
        print(f"  {name:<38}{per_row * rows:>8.1f} s   {per_row / ours:>5.1f}x ours")
    print(json.dumps({
        "bench": "process", "minutes": args.minutes, "rows": rows, "mb": round(size_mb, 1),
        "parse_s": round(parse_s, 3), "pipeline_s": round(pipeline_s, 3), "write_s": round(write_s, 3),
        "feed_10ms_us": feed_us,
        "baseline_hour_s": {k: round(v * rows, 2) for k, v in base.items()},
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
