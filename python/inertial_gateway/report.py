"""Plots and a self-contained HTML page of a processed drive (matplotlib, Agg backend; no display needed).

`write_report` draws ``trajectory.png`` (truth, raw GPS, dead reckoning, fused), ``speeds.png`` (wheel speeds and
bias estimates, with the true speeds when known) and, with truth, ``errors.png`` (position error over time).
`write_html` writes ``report.html`` with those PNGs embedded (base64) and the numbers of ``report.json``.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt

from .config import WHEEL_NAMES

if TYPE_CHECKING:  # pragma: no cover
    from .interchange import Drive
    from .pipeline import OdometryOutput

F64 = npt.NDArray[np.float64]
MAX_POINTS = 20_000  # per plotted line
PLOTS = ("trajectory.png", "speeds.png", "errors.png", "calibration.png")


def _thin(*arrays: F64) -> list[F64]:
    n = len(arrays[0])
    step = max(1, math.ceil(n / MAX_POINTS))
    return [np.asarray(a)[::step] for a in arrays]


def write_report(
    out_dir: str | Path,
    result: OdometryOutput,
    drive: Drive,
    trajectory: dict[str, F64] | None,
    gps_east: F64,
    gps_north: F64,
    report: dict[str, Any] | None = None,
) -> list[str]:
    """Draw the PNG plots into ``out_dir``; returns their file names."""
    out = Path(out_dir)
    written: list[str] = []
    e0 = float(gps_east[0]) if gps_east.size else 0.0
    n0 = float(gps_north[0]) if gps_north.size else 0.0
    truth = drive.truth
    name = drive.path.name

    # --- trajectory
    fig, ax = plt.subplots(figsize=(8, 7), dpi=110)
    if truth is not None:
        tx, ty = _thin(truth.x_m, truth.y_m)
        ax.plot(tx - e0, ty - n0, color="black", lw=2.0, label="truth")
    if gps_east.size:
        gx, gy = _thin(gps_east, gps_north)
        ax.plot(gx - e0, gy - n0, ".", color="tab:orange", ms=3, alpha=0.6, label="raw GPS")
    odom = result.odom
    if len(odom):
        ox, oy = _thin(odom.x_m, odom.y_m)
        ax.plot(ox - e0, oy - n0, color="tab:blue", lw=1.2, label="dead reckoning (eq. 16)")
    if trajectory is not None and len(trajectory["t"]):
        fx, fy = _thin(trajectory["x_m"], trajectory["y_m"])
        ax.plot(fx - e0, fy - n0, color="tab:green", lw=1.4, label="fused (GTSAM)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"east - {e0:.0f} (m, UTM)")
    ax.set_ylabel(f"north - {n0:.0f} (m, UTM)")
    ax.set_title(f"{name}: trajectory")
    _style(ax)
    written.append(_save(fig, out, "trajectory.png"))

    # --- speeds and bias
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6.5), dpi=110, sharex=True, height_ratios=(3, 1.3))
    colors = {"left": "tab:blue", "right": "tab:red"}
    for w in WHEEL_NAMES:
        b = result.speeds[w]
        if not len(b):
            continue
        t, v, bias = _thin(b.t, b.speed_m_s, b.bias_rad_s)
        a1.plot(t, v, color=colors[w], lw=0.8, label=f"{w} (estimate)")
        a2.plot(t, bias, color=colors[w], lw=0.8, label=w)
    if truth is not None:
        tt, vl, vr = _thin(truth.t, truth.v_left_m_s, truth.v_right_m_s)
        a1.plot(tt, vl, color="navy", lw=0.8, ls="--", label="left (truth)")
        a1.plot(tt, vr, color="darkred", lw=0.8, ls="--", label="right (truth)")
    a1.set_ylabel("wheel speed (m/s)")
    a1.set_title(f"{name}: wheel speeds")
    _style(a1, ncol=2)
    a2.set_ylabel("axle bias (rad/s)")
    a2.set_xlabel("t (s)")
    _style(a2)
    written.append(_save(fig, out, "speeds.png"))

    # --- errors against truth
    if truth is not None:
        fig, ax = plt.subplots(figsize=(10, 4), dpi=110)

        def err(t: F64, x: F64, y: F64) -> tuple[F64, F64]:
            inside = (t >= truth.t[0]) & (t <= truth.t[-1])
            ti = t[inside]
            return ti, np.hypot(x[inside] - np.interp(ti, truth.t, truth.x_m),
                                y[inside] - np.interp(ti, truth.t, truth.y_m))

        if gps_east.size:
            t, e = err(drive.gps.t, gps_east, gps_north)
            ax.plot(t, e, ".", color="tab:orange", ms=2, alpha=0.6, label="raw GPS")
        if len(odom):
            t, e = err(odom.t, odom.x_m, odom.y_m)
            t, e = _thin(t, e)
            ax.plot(t, e, color="tab:blue", lw=1.0, label="dead reckoning (anchored)")
        if trajectory is not None and len(trajectory["t"]):
            t, e = err(trajectory["t"], trajectory["x_m"], trajectory["y_m"])
            t, e = _thin(t, e)
            ax.plot(t, e, color="tab:green", lw=1.2, label="fused")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("position error (m)")
        ax.set_title(f"{name}: position error against truth")
        _style(ax)
        written.append(_save(fig, out, "errors.png"))

    # --- self-calibration: the radius scale's estimate as the drive went on
    sc = (report or {}).get("self_calibration") or {}
    conv = np.asarray(sc.get("radius_scale_convergence") or [], dtype=np.float64)
    if conv.ndim == 2 and len(conv) >= 2:
        fig, ax = plt.subplots(figsize=(10, 3.6), dpi=110)
        t, v, sg = conv[:, 0], conv[:, 1], conv[:, 2]
        ax.fill_between(t, v - sg, v + sg, color="tab:blue", alpha=0.2, label="1 sigma")
        ax.plot(t, v, color="tab:blue", lw=1.2, label="radius scale (GPS speed, eq. C1)")
        if truth is not None and len(truth.t) > 1 and len(result.speeds["left"]):
            b = result.speeds["left"]
            moving = np.abs(np.interp(b.t, truth.t, truth.v_left_m_s)) > 1.0
            if moving.any():
                ratio = float(np.median(np.interp(b.t[moving], truth.t, truth.v_left_m_s) / b.speed_m_s[moving]))
                scale_used = float(sc.get("vehicle", {}).get("radius_scale_left", 1.0))
                ax.axhline(ratio * scale_used, color="black", ls="--", lw=0.8, label="truth (left wheel)")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("radius scale")
        ax.set_title(f"{name}: self-calibration")
        _style(ax)
        written.append(_save(fig, out, "calibration.png"))
    return written


def _style(ax: Any, ncol: int = 1) -> None:
    """The look every plot axis shares: light grid, small legend."""
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, ncol=ncol)


def _save(fig: Any, out: Path, name: str) -> str:
    """Lay out, write ``out / name`` and free the figure; returns ``name``."""
    fig.tight_layout()
    fig.savefig(out / name)
    plt.close(fig)
    return name


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict | list):
        return html.escape(json.dumps(v))
    return html.escape(str(v))


def _table(title: str, rows: list[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in rows)
    return f"<h2>{html.escape(title)}</h2><table>{body}</table>"


def _flatten(prefix: str, d: Any, rows: list[tuple[str, Any]], depth: int = 0) -> None:
    if isinstance(d, dict) and depth < 3:
        for k, v in d.items():
            if k == "definition":
                continue
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, rows, depth + 1)
    else:
        rows.append((prefix, d))


def write_html(out_dir: str | Path, report: dict[str, Any]) -> Path:
    """``report.html``: the plots (embedded) and the report's numbers, one self-contained file."""
    out = Path(out_dir)
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>inertial-gateway: {html.escape(Path(str(report.get('drive', ''))).name)}</title>",
        (
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
            "table{border-collapse:collapse;margin-bottom:1em}th,td{border:1px solid #ccc;padding:3px 8px;"
            "text-align:left;font-size:13px}th{background:#f4f4f4;font-weight:normal}img{max-width:100%}"
            "p.def{font-size:12px;color:#555}</style></head><body>"
        ),
        f"<h1>inertial-gateway process: {html.escape(str(report.get('drive', '')))}</h1>",
    ]
    acc = report.get("accuracy")
    if acc:
        rows: list[tuple[str, Any]] = []
        _flatten("", acc, rows)
        parts.append(_table("Accuracy against truth", rows))
        for key in ("speed", "dead_reckoning"):
            d = acc.get(key, {})
            if isinstance(d, dict) and "definition" in d:
                parts.append(f"<p class='def'>{html.escape(key)}: {html.escape(d['definition'])}</p>")
    for name in PLOTS:
        p = out / name
        if p.exists():
            b64 = base64.b64encode(p.read_bytes()).decode("ascii")
            parts.append(f"<h2>{html.escape(name)}</h2><img alt='{html.escape(name)}' src='data:image/png;base64,{b64}'>")
    for key, title in (("counts", "Counts"), ("utm", "UTM"), ("origin", "Origin"), ("calibration", "Calibration"),
                       ("timings", "Timings (s)")):
        d = report.get(key)
        if isinstance(d, dict):
            rows = []
            _flatten("", d, rows)
            parts.append(_table(title, rows))
    settings = report.get("settings", {})
    if isinstance(settings, dict):
        rows = []
        _flatten("", settings, rows)
        parts.append(_table("Settings", rows))
    parts.append("</body></html>\n")
    path = out / "report.html"
    path.write_text("".join(parts), encoding="utf-8")
    return path
