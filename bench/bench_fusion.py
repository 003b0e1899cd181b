"""Fusion: time per online update and process memory against the length of the drive.

One synthetic drive (unicycle at 100 Hz, GPS 5 Hz with white noise, Gauss-Markov wander and 1 % outliers of 40 m,
a compass with an offset at 10 Hz) is fed to `fusion.OnlineFusion` fix by fix, exactly as the daemon does: an
odometry batch of the 20 samples since the previous fix, the compass samples, then ``add_gps``. The time of each
``add_gps`` call is measured (pre-integration, gating, smoother update, estimate and marginal covariance of the
new state: everything the daemon waits for), and the process RSS at 100, 1,000, 10,000 and 50,000 fixes.

Side by side, each in a fresh process so that memory is its own:

- ours: GTSAM's IncrementalFixedLagSmoother (iSAM2 with marginalisation), lag 30 s;
- plain iSAM2: the same factors into `gtsam.ISAM2`, nothing marginalised (the graph grows with the drive);
- batch Gauss-Newton re-solve: the whole GPS-rate graph of that size (every factor the online fusion created),
  solved from scratch by Gauss-Newton (every factor re-linearised, the full system factorised; initialised at the
  values the factors were inserted with, iterations counted) - the cost of recomputing a batch solution once.

Update times are the median and 99th percentile over the fixes just before each checkpoint (the last 10 %, at
least 100). Memory is the growth of the process RSS since the first fix (the drive itself is generated before).
Plain iSAM2 is capped at 20,000 fixes by default (it grows: 50,000 fixes take about 12 minutes here). Timings are
wall-clock on this (shared) machine.

Target (issue 12 item 9): the online update's p99 under 2 ms on a long drive. The last lines give ours against it
at each size up to the longest (50,000 fixes: 2.8 hours at 5 Hz), for the benchmarked profile and for the
long-drive profile that the acceptance drives of tests/python/test_fusion.py use (one more fixed-lag run when it
is not the one benchmarked).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

CHECKPOINTS = (100, 1_000, 10_000, 20_000, 50_000)
TRACK_M = 1.45
# --profile: the FusionConfig overrides benchmarked. "long-drive" is the profile for a calibrated vehicle on long
# drives (tests/python/test_fusion.py LONG_DRIVE, docs/fusion.md): tight odometry noise, the in-plane heading's
# yaw random walk and the GPS wander state (both profiles have one Vector8 state per fix: pose, GPS wander, yaw
# drifts, compass offset).
PROFILES: dict[str, dict[str, Any]] = {
    "default": {},
    "long-drive": {"odom_noise_frac": 0.02, "online_odom_noise_frac": 0.02, "odom_noise_yaw_rad_rtm": 0.0003,
                   "odom_noise_floor_rad": 0.0005, "gps_wander_state": True},
}
P99_TARGET_MS = 2.0  # issue 12 item 9: online update p99


def make_drive(n_fixes: int, seed: int = 1) -> dict[str, Any]:
    """A long synthetic drive, vectorised: cruise segments with stops, smooth turns."""
    rng = np.random.default_rng(seed)
    dt = 0.01
    n = n_fixes * 20 + 41
    t = np.arange(n) * dt
    seg = 3000  # 30 s segments of constant target speed, smoothed
    v_seg = rng.uniform(3.0, 12.0, n // seg + 2) * (rng.random(n // seg + 2) > 0.1)
    v = np.convolve(np.repeat(v_seg, seg)[:n], np.ones(500) / 500, mode="same")
    w = np.convolve(np.repeat(rng.normal(0, 0.2, n // 500 + 2), 500)[:n], np.ones(300) / 300, mode="same")
    w = np.clip(w, -3.0 / np.maximum(v, 0.5), 3.0 / np.maximum(v, 0.5)) * (v > 0.05)
    yaw = np.concatenate(([0.0], np.cumsum(w[:-1] * dt)))
    x = np.concatenate(([0.0], np.cumsum(v[:-1] * np.cos(yaw[:-1]) * dt)))
    y = np.concatenate(([0.0], np.cumsum(v[:-1] * np.sin(yaw[:-1]) * dt)))
    dsl = (v - w * TRACK_M / 2)[:-1] * dt + rng.normal(0, 3e-4, n - 1)
    dsr = (v + w * TRACK_M / 2)[:-1] * dt + rng.normal(0, 3e-4, n - 1)
    ds, dth = 0.5 * (dsl + dsr), (dsr - dsl) / TRACK_M
    th = np.concatenate(([0.0], np.cumsum(dth)))
    mid = th[:-1] + 0.5 * dth
    odom = SimpleNamespace(
        t=t, x_m=np.concatenate(([0.0], np.cumsum(ds * np.cos(mid)))),
        y_m=np.concatenate(([0.0], np.cumsum(ds * np.sin(mid)))), yaw_enu=np.angle(np.exp(1j * th)),
        v_m_s=np.concatenate((ds / dt, [0.0])), yaw_rate_rad_s=np.concatenate((dth / dt, [0.0])),
        s_left_m=np.concatenate(([0.0], np.cumsum(dsl))), s_right_m=np.concatenate(([0.0], np.cumsum(dsr))))
    gi = np.arange(40, n, 20)[:n_fixes]
    m = len(gi)
    a = math.exp(-0.2 / 30.0)
    drive_noise = rng.normal(size=(m, 2)) * math.sqrt(1 - a * a)
    wander = np.zeros((m, 2))
    for k in range(1, m):
        wander[k] = a * wander[k - 1] + drive_noise[k]
    gps = np.stack((x[gi], y[gi]), 1) + 500_000.0 + rng.normal(0, 1.5, (m, 2)) + wander
    out = rng.random(m) < 0.01
    ang = rng.uniform(0, 2 * np.pi, m)
    gps[out] += 40.0 * np.stack((np.cos(ang), np.sin(ang)), 1)[out]
    hi = np.arange(0, n, 10)
    head = np.angle(np.exp(1j * (yaw[hi] + 0.7 + rng.normal(0, 0.02, len(hi)))))
    return {"odom": odom, "gps_t": t[gi], "gps": gps, "head_t": t[hi], "head": head}


def _gn_timed(graph: Any, values: Any) -> tuple[float, int]:
    """`fusion.batch.gauss_newton`, timed, counting iterations."""
    t0 = time.perf_counter()
    err = graph.error(values)
    iters = 0
    for iters in range(1, 31):
        new = values.retract(graph.linearize(values).optimize())
        new_err = graph.error(new)
        if new_err > err * (1 + 1e-9):
            break
        values, old, err = new, err, new_err
        if old - err <= 1e-7 * old:
            break
    return time.perf_counter() - t0, iters


def worker(kind: str, max_fixes: int, batch_max: int, profile: str = "default") -> None:
    """Run one kind over the drive; print one JSON line per checkpoint."""
    import gtsam

    from inertial_gateway import fusion
    from inertial_gateway.config import FusionConfig

    class Collecting(fusion.OnlineFusion):
        """The product's fixed-lag fusion that also keeps every factor and initial value it creates."""

        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            self.all_graph = gtsam.NonlinearFactorGraph()
            self.all_values = gtsam.Values()

        def _update(self, graph: Any, values: Any, stamps: Any) -> None:
            self.all_graph.push_back(graph)
            self.all_values.insert(values)
            super()._update(graph, values, stamps)

    drv = make_drive(max_fixes)
    od = drv["odom"]
    proc = psutil.Process()
    cfg = FusionConfig(lag_s=30.0, **PROFILES[profile])
    if kind == "batch":
        f: Any = Collecting(cfg, TRACK_M)
    else:
        f = fusion.OnlineFusion(cfg, TRACK_M, backend=kind)
    rss0 = proc.memory_info().rss
    times = np.zeros(max_fixes)
    i_odom = i_head = 0
    cols = list(vars(od))
    head_t, head = drv["head_t"], drv["head"]
    checkpoints = [c for c in CHECKPOINTS if c <= max_fixes]
    for k in range(max_fixes):
        t = float(drv["gps_t"][k])
        j = int(np.searchsorted(od.t, t)) + 1
        f.add_odometry(SimpleNamespace(**{c: getattr(od, c)[i_odom:j] for c in cols}))
        i_odom = j
        jh = int(np.searchsorted(head_t, t, side="right"))
        for m in range(i_head, jh):
            f.add_heading(float(head_t[m]), float(head[m]))
        i_head = jh
        t0 = time.perf_counter()
        f.add_gps(t, float(drv["gps"][k, 0]), float(drv["gps"][k, 1]), 1.2, 1)
        times[k] = time.perf_counter() - t0
        n = k + 1
        if n not in checkpoints:
            continue
        row: dict[str, Any] = {"kind": kind, "fixes": n}
        if kind == "batch":
            if n <= batch_max:
                row["batch_s"], row["batch_iterations"] = _gn_timed(
                    gtsam.NonlinearFactorGraph(f.all_graph), gtsam.Values(f.all_values))
                row["graph_factors"] = int(f.all_graph.size())
        else:
            start = f.init_t if f.init_t is not None else -math.inf
            sel = np.arange(max(0, n - max(n // 10, 100)), n)
            sel = sel[drv["gps_t"][sel] > start + 0.01]
            window = times[sel]
            rss = proc.memory_info().rss
            row.update({"p50_ms": float(np.median(window) * 1e3), "p99_ms": float(np.percentile(window, 99) * 1e3),
                        "max_ms": float(window.max() * 1e3), "rss_mb": rss / 1e6, "rss_growth_mb": (rss - rss0) / 1e6})
            if kind == "fixed_lag":
                row["window_values"] = int(f._smoother.calculateEstimate().size())
            else:
                row["graph_factors"] = int(f._smoother.getFactorsUnsafe().nrFactors())
        print(json.dumps(row), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-fixes", type=int, default=50_000)
    ap.add_argument("--isam2-max", type=int, default=10_000,
                    help="plain iSAM2 is run up to this many fixes (it grows: 50,000 take ~12 min here)")
    ap.add_argument("--batch-max", type=int, default=50_000, help="largest graph re-solved in batch")
    ap.add_argument("--profile", choices=tuple(PROFILES), default="default",
                    help="fusion settings: the defaults, or the long-drive profile (GPS wander state)")
    ap.add_argument("--worker", choices=("fixed_lag", "isam2", "batch"))
    args, _ = ap.parse_known_args()
    if args.worker:
        worker(args.worker, args.max_fixes, args.batch_max, args.profile)
        return 0
    rows: dict[str, dict[int, dict[str, Any]]] = {}
    for kind in ("fixed_lag", "isam2", "batch"):
        n = min(args.max_fixes, args.isam2_max) if kind == "isam2" else args.max_fixes
        if kind == "batch":
            n = min(n, args.batch_max)
        got = _run_worker(kind, n, args.batch_max, args.profile)
        if got is None:
            return 1
        rows[kind] = got
    print(f"\nProfile: {args.profile} {PROFILES[args.profile]}")
    print("\nTime per online update (add_gps: pre-integration, gating, smoother update, estimate and covariance of the "
          "new state), ms,\nover the last 10 % of fixes before each size; RSS growth of the process since the first "
          "fix, MB. Batch: one\nGauss-Newton solve of the whole GPS-rate graph (same factors), s.")
    head = (f"{'fixes':>7} | {'ours: fixed-lag smoother, 30 s':^31} | {'plain iSAM2 (no marginalisation)':^31} |"
            f" {'batch GN re-solve':^19}")
    print(head)
    print(f"{'':>7} | {'p50':>7} {'p99':>7} {'max':>7} {'+RSS':>6} | {'p50':>7} {'p99':>7} {'max':>7} {'+RSS':>6} |"
          f" {'s':>7} {'iter':>4} {'factors':>7}")
    print("-" * len(head))

    def cells(r: dict[str, Any] | None) -> str:
        if r is None:
            return f"{'(capped)':>31}"
        return f"{r['p50_ms']:7.3f} {r['p99_ms']:7.3f} {r['max_ms']:7.2f} {r['rss_growth_mb']:6.1f}"

    for n in CHECKPOINTS:
        a, b, c = rows["fixed_lag"].get(n), rows["isam2"].get(n), rows["batch"].get(n)
        if a is None:
            continue
        batch = (f"{c['batch_s']:7.3f} {c['batch_iterations']:4d} {c['graph_factors']:7d}" if c and "batch_s" in c
                 else f"{'(capped)':>20}")
        print(f"{n:>7} | {cells(a)} | {cells(b)} | {batch}")
    last = rows["fixed_lag"][max(rows["fixed_lag"])]
    print(f"\nours: {last['window_values']} variables in the smoother at {last['fixes']} fixes (bounded by the lag); "
          "plain iSAM2 and the batch graph keep every factor.")
    print(f"Plain iSAM2 is run to {args.isam2_max} fixes and batch re-solves to {args.batch_max} (--isam2-max, "
          "--batch-max); larger sizes show (capped).")
    ours = {args.profile: rows["fixed_lag"]}
    if args.profile != "long-drive":
        got = _run_worker("fixed_lag", args.max_fixes, args.batch_max, "long-drive")
        if got is None:
            return 1
        ours["long-drive"] = got
    print(f"\nTarget (issue 12 item 9): online update p99 < {P99_TARGET_MS:g} ms on a long drive (ours, fixed-lag "
          "smoother, 30 s lag; 5 fixes per second of driving)")
    for profile, by_size in ours.items():
        cells = ", ".join(f"{n} fixes {r['p99_ms']:.2f} ms" for n, r in sorted(by_size.items()))
        worst = max(r["p99_ms"] for r in by_size.values())
        verdict = "met" if worst < P99_TARGET_MS else "MISSED"
        print(f"  {profile:>10}: p99 {cells}: {verdict} (worst {worst:.2f} ms)")
    return 0


def _run_worker(kind: str, n: int, batch_max: int, profile: str) -> dict[int, dict[str, Any]] | None:
    """One worker in a fresh process: its JSON rows by size (None, after printing its output, if it failed)."""
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"))
    res = subprocess.run([sys.executable, __file__, "--worker", kind, "--max-fixes", str(n), "--batch-max",
                          str(batch_max), "--profile", profile], capture_output=True, text=True, env=env, check=False)
    if res.returncode != 0:
        print(res.stdout, res.stderr)
        return None
    print(f"({kind}, {profile}: {n} fixes in {time.perf_counter() - t0:.0f} s)", flush=True)
    return {r["fixes"]: r for r in map(json.loads, res.stdout.split("\n")[:-1])}


if __name__ == "__main__":
    sys.exit(main())
