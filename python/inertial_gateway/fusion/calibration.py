"""Calibration of the odometry from GPS over a drive: each wheel's rolling-radius scale and the track width
(`calibrate`), and dead reckoning re-integrated with them (`reintegrate`, paper eq. 16; docs/fusion.md)."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import C, X

from ..config import FusionConfig
from ..gnss import wrap_angle
from ..pipeline import OdometryBatch
from .batch import fill_estimates, gps_graph, heading_graph, solve_gated, wander_graph
from .factors import CalibratedIncrement, calibrated_between_factor
from .online import DriveInputs, estimate_of, replay
from .track import F64, OdomTrack, as_batch, pose2, preintegrate

if TYPE_CHECKING:
    from ..interchange import GpsData, HeadingData

_DeadReckoning: Any
try:  # the re-integration of eq. 16; numpy fallback while speedcore lacks it
    from ..speedcore import DeadReckoning as _DeadReckoning
except ImportError:  # pragma: no cover - depends on the build of the extension
    _DeadReckoning = None


def _eq16_end(dsl: F64, dsr: F64, k_left: float, k_right: float, b: float) -> tuple[float, float, float]:
    """End pose of eq. 16 integrated from the origin over scaled wheel-distance increments."""
    l, r = k_left * dsl, k_right * dsr
    if _DeadReckoning is not None:
        dr = _DeadReckoning(b)
        x, y, yaw = dr.process(np.ascontiguousarray(l), np.ascontiguousarray(r))
        return float(x[-1]), float(y[-1]), float(yaw[-1])
    ds = 0.5 * (l + r)
    dth = (r - l) / b
    th = np.cumsum(dth)
    mid = th - 0.5 * dth
    return float(np.sum(ds * np.cos(mid))), float(np.sum(ds * np.sin(mid))), float(th[-1])


def reintegrate(odom: OdometryBatch, calibration: dict[str, Any]) -> OdometryBatch:
    """Dead reckoning (eq. 16) re-integrated from the cumulative wheel distances with the calibration's radius
    scales and track width, starting at the first pose of ``odom``."""
    od = as_batch(odom)
    kl, kr, b = calibration["radius_scale_left"], calibration["radius_scale_right"], calibration["track_width_m"]
    dsl = np.diff(od.s_left_m) * kl
    dsr = np.diff(od.s_right_m) * kr
    x0, y0, yaw0 = float(od.x_m[0]), float(od.y_m[0]), float(od.yaw_enu[0])
    if _DeadReckoning is not None:
        dr = _DeadReckoning(b, x0, y0, yaw0)
        x, y, yaw = (np.asarray(a) for a in dr.process(np.ascontiguousarray(dsl), np.ascontiguousarray(dsr)))
    else:
        ds = 0.5 * (dsl + dsr)
        dth = (dsr - dsl) / b
        th = yaw0 + np.cumsum(dth)
        mid = th - 0.5 * dth
        x = x0 + np.cumsum(ds * np.cos(mid))
        y = y0 + np.cumsum(ds * np.sin(mid))
        yaw = th
    x, y, yaw = (np.concatenate(([v0], a)) for v0, a in ((x0, x), (y0, y), (yaw0, yaw)))
    dt = np.diff(od.t)
    w = np.concatenate(([0.0], np.diff(yaw) / np.where(dt > 0, dt, np.inf)))
    return OdometryBatch(od.t.copy(), x, y, yaw, od.v_m_s * 0.5 * (kl + kr), w, od.s_left_m * kl, od.s_right_m * kr)


def calibrate(odom: OdometryBatch, gps: GpsData, heading: HeadingData | None, track_width_m: float,
              cfg: FusionConfig | None = None) -> dict[str, Any]:
    """Estimate each wheel's rolling-radius scale and the track width from GPS over the drive.

    ``gps`` must carry the fixes in UTM metres (``east_m``, ``north_m``; ValueError otherwise). A GPS-rate graph
    with one extra `gtsam.Vector3` variable ``C = (k_left, k_right, b)``: each odometry factor's measured
    increment is the pre-integrated DR increment corrected to first order in ``C`` (the Jacobian of the eq. 16
    re-integration of the wheel distances over that interval, by central differences), solved by Gauss-Newton
    with robust GPS factors and re-gating, twice (re-linearising the increments at the estimate); started from
    a linear estimate from GPS course and displacement.

    The scales multiply the radii that produced ``odom`` (new ``radius_scale`` = old x returned scale). Returns
    ``radius_scale_left, radius_scale_right, track_width_m`` with their 1-sigma (``sigma_*``), ``distance_m``,
    ``fixes_used``, ``reliable`` (sigmas small enough to apply: 0.5 % on the radii, 3 % on the track) and
    ``applied`` (reliable and ``cfg.calibrate``; what `fuse_batch` / `fuse_online` then do).
    """
    cfg = cfg if cfg is not None else FusionConfig()
    return calibrate_inputs(DriveInputs.of(odom, gps, heading), cfg, track_width_m)


def calibrate_inputs(inputs: DriveInputs, cfg: FusionConfig, track_width_m: float) -> dict[str, Any]:
    """`calibrate` on a drive's inputs: the coarse linear estimate, re-integration with it, then the graph
    refinement on the re-integrated odometry."""
    t_start = time.perf_counter()
    od = inputs.odom
    coarse = _coarse_calibration(inputs, float(track_width_m))
    od1 = reintegrate(od, coarse) if coarse["ok"] else od
    fine = _calibrate_graph(dataclasses.replace(inputs, odom=od1), cfg, coarse["track_width_m"])
    kl0, kr0 = coarse["radius_scale_left"], coarse["radius_scale_right"]
    out = dict(fine)
    out["radius_scale_left"] = kl0 * fine["radius_scale_left"]
    out["radius_scale_right"] = kr0 * fine["radius_scale_right"]
    # the graph's sigma assumes white GPS errors; the slow wander of the fixes (gps_wander_m) bounds what a drive
    # of this length can tell about the scale, whatever the estimator
    distance = float(np.sum(np.abs(np.diff(0.5 * (od.s_left_m + od.s_right_m)))))
    wander = cfg.gps_wander_m * math.sqrt(2.0) / max(distance, 1.0)
    out["sigma_radius_scale_left"] = math.hypot(kl0 * fine["sigma_radius_scale_left"], wander)
    out["sigma_radius_scale_right"] = math.hypot(kr0 * fine["sigma_radius_scale_right"], wander)
    b_nom = float(track_width_m)
    out["reliable"] = bool(out["sigma_radius_scale_left"] < 0.005 and out["sigma_radius_scale_right"] < 0.005
                           and fine["sigma_track_width_m"] < 0.03 * b_nom)
    out["applied"] = out["reliable"] and bool(cfg.calibrate)
    out["coarse"] = {k: coarse[k] for k in ("radius_scale_left", "radius_scale_right", "track_width_m", "ok")}
    out["solve_s"] = time.perf_counter() - t_start
    out["distance_m"] = distance
    return out


def _coarse_calibration(inputs: DriveInputs, b_nom: float, baseline_s: float = 5.0) -> dict[str, Any]:
    """A first, linear estimate of the calibration from GPS course and displacement (no initial values needed).

    With true wheel distances k_l m_l, k_r m_r and measured m_l, m_r integrated by eq. 16 with track b_nom, the
    true heading is theta = (k b_nom / b) theta_dr + ((k_r - k_l) / b) s_dr (k the mean scale, s_dr the DR
    distance). So the change of (GPS course - DR course) over a baseline is c dtheta_dr + a ds_dr with
    c = k b_nom / b - 1 and a = (k_r - k_l) / b: a robust linear regression on many baselines. The mean scale k is
    the median ratio of GPS to DR displacement over the same baselines.
    """
    gt, ge, gn, gf = inputs.gps_t, inputs.gps_east_m, inputs.gps_north_m, inputs.gps_fix
    track = OdomTrack(b_nom, keep_s=None)
    track.append(inputs.odom)
    track.consolidate()
    ok = np.isfinite(ge) & np.isfinite(gn) & (gt >= track.t[0]) & (gt <= track.t[-1])
    ok &= ~(gf == 0)
    t, e, n = gt[ok], ge[ok], gn[ok]
    out: dict[str, Any] = {"radius_scale_left": 1.0, "radius_scale_right": 1.0, "track_width_m": b_nom, "ok": False}
    if len(t) < 50:
        return out
    dx, dy, dyaw = (np.interp(t, track.t, c) for c in (track.x, track.y, track.yaw))
    s_dr = np.interp(t, track.t, 0.5 * (track.sl + track.sr))
    # course over +-1 s around each fix, GPS and DR
    lo = np.searchsorted(t, t - 1.0)
    hi = np.minimum(np.searchsorted(t, t + 1.0, side="right") - 1, len(t) - 1)
    ge_d, gn_d = e[hi] - e[lo], n[hi] - n[lo]
    de_d, dn_d = dx[hi] - dx[lo], dy[hi] - dy[lo]
    dist_dr = np.hypot(de_d, dn_d)
    straight = np.abs(dyaw[hi] - dyaw[lo]) < 0.15
    good = (dist_dr > 6.0) & straight & (hi > lo)
    phi = wrap_angle(np.arctan2(gn_d, ge_d) - np.arctan2(dn_d, de_d))
    idx = np.flatnonzero(good)
    if len(idx) < 30:
        return out
    # baselines: each good course sample paired with the one baseline_s later
    j = np.searchsorted(t[idx], t[idx] + baseline_s)
    have = j < len(idx)
    i0, i1 = idx[have], idx[j[have]]
    if len(i0) < 20:
        return out
    y = wrap_angle(phi[i1] - phi[i0])
    a_mat = np.stack((dyaw[i1] - dyaw[i0], s_dr[i1] - s_dr[i0]), 1)
    w = np.ones(len(y))
    coef = np.zeros(2)
    for _ in range(10):  # IRLS, Huber weights on a MAD scale
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(a_mat * sw[:, None], y * sw, rcond=None)[0]
        r = y - a_mat @ coef
        scale = max(1.4826 * float(np.median(np.abs(r))), 1e-3)
        w = np.where(np.abs(r) > 5 * scale, 0.0, np.minimum(1.0, 1.5 * scale / np.maximum(np.abs(r), 1e-12)))
    c, a = float(coef[0]), float(coef[1])
    # mean scale: median ratio of GPS to DR displacement over long baselines (>= 20 s and 40 m)
    ok_fix = np.flatnonzero(np.isfinite(e))
    j2 = np.searchsorted(t, t[ok_fix] + 4.0 * baseline_s)
    have2 = j2 < len(t)
    k0, k1 = ok_fix[have2], j2[have2]
    g_disp = np.hypot(e[k1] - e[k0], n[k1] - n[k0])
    d_disp = np.hypot(dx[k1] - dx[k0], dy[k1] - dy[k0])
    long = d_disp > 40.0
    if long.sum() < 10:
        return out
    k = float(np.median(g_disp[long] / d_disp[long]))
    turned = float(np.sum(np.abs(np.diff(track.yaw))))
    b = k * b_nom / (1.0 + c) if turned > 2 * math.pi and abs(c) < 0.5 else b_nom
    out.update({"radius_scale_left": k - 0.5 * a * b, "radius_scale_right": k + 0.5 * a * b, "track_width_m": b,
                "ok": True, "baselines": len(y)})
    return out


def _calibrate_graph(inputs: DriveInputs, cfg: FusionConfig, track_width_m: float) -> dict[str, Any]:
    """The GPS-rate graph with the calibration C a variable (`calibrate`), around the nominal (1, 1, b)."""
    t_start = time.perf_counter()
    od = inputs.odom
    b_nom = float(track_width_m)
    fusion, _ = replay(inputs, cfg, b_nom, keep_history=True)
    states = fusion.history
    base_out: dict[str, Any] = {"radius_scale_left": 1.0, "radius_scale_right": 1.0, "track_width_m": b_nom,
                                "sigma_radius_scale_left": math.inf, "sigma_radius_scale_right": math.inf,
                                "sigma_track_width_m": math.inf, "reliable": False, "applied": False}
    if len(states) < 20 or fusion.origin is None:
        return base_out | {"reason": "too few fixes"}
    fill_estimates(fusion)
    nominal = np.array([1.0, 1.0, b_nom])
    estimate = nominal.copy()
    # the systematic odometry errors are variables here: the factors carry the random part only
    calib_frac = cfg.calib_odom_noise_frac
    calib_yaw = cfg.calib_odom_noise_yaw_rad_rtm
    h_step = np.array([1e-4, 1e-4, 1e-4 * b_nom])
    accepted: set[int] = set()
    result = None
    graph = None
    for _outer in range(2):
        values = gtsam.Values()
        base = gtsam.NonlinearFactorGraph()
        for st in states:
            values.insert(X(st.k), pose2(estimate_of(st)) if result is None else result.atPose2(X(st.k)))
        values.insert(C(0), estimate.copy() if result is None else result.atVector(C(0)))
        c0 = estimate.copy()
        base.add(gtsam.PriorFactorVector(C(0), nominal, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([0.1, 0.1, 0.2 * b_nom]))))
        base.add(gtsam.PriorFactorPose2(X(states[0].k), pose2(estimate_of(states[0])),
                                        gtsam.noiseModel.Diagonal.Sigmas(np.array([100.0, 100.0, math.pi]))))
        for st in states[1:]:
            assert st.seg is not None and st.inc is not None and st.inc_cov is not None
            ts_, xs_, ys_, yaws_, sls, srs = st.seg
            dsl, dsr = np.diff(sls), np.diff(srs)
            if len(dsl) == 0:
                dsl = dsr = np.zeros(1)
            e_nom = gtsam.Pose2(*_eq16_end(dsl, dsr, *nominal))
            e_c0 = gtsam.Pose2(*_eq16_end(dsl, dsr, *c0))
            meas = st.inc.compose(e_nom.between(e_c0))  # DR increment re-linearised at c0
            jac = np.zeros((3, 3))
            for i in range(3):
                cp, cm = c0.copy(), c0.copy()
                cp[i] += h_step[i]
                cm[i] -= h_step[i]
                ep = gtsam.Pose2(*_eq16_end(dsl, dsr, *cp))
                em = gtsam.Pose2(*_eq16_end(dsl, dsr, *cm))
                jac[:, i] = (gtsam.Pose2.Logmap(e_c0.between(ep)) - gtsam.Pose2.Logmap(e_c0.between(em))) / (
                    2.0 * h_step[i])
            _, cov = preintegrate(ts_, xs_, ys_, yaws_, cfg, calib_frac, calib_yaw)
            base.add(calibrated_between_factor(X(st.k - 1), X(st.k), C(0), cov, CalibratedIncrement(meas, jac, c0)))
        base.push_back(heading_graph(states, cfg, values, lambda st: int(X(st.k))))
        base.push_back(wander_graph(states, cfg, values))
        result, accepted = solve_gated(base, values, states, cfg, lambda st: int(X(st.k)))
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(base)
        graph.push_back(gps_graph(states, cfg, lambda st: int(X(st.k)), accepted))
        estimate = np.asarray(result.atVector(C(0)))
    assert result is not None and graph is not None
    try:
        cov = gtsam.Marginals(graph, result).marginalCovariance(C(0))
        sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except RuntimeError:
        sig = np.full(3, math.inf)
    distance = float(np.sum(np.abs(np.diff(0.5 * (od.s_left_m + od.s_right_m)))))
    reliable = bool(sig[0] < 0.005 and sig[1] < 0.005 and sig[2] < 0.03 * b_nom)
    return {
        "radius_scale_left": float(estimate[0]),
        "radius_scale_right": float(estimate[1]),
        "track_width_m": float(estimate[2]),
        "sigma_radius_scale_left": float(sig[0]),
        "sigma_radius_scale_right": float(sig[1]),
        "sigma_track_width_m": float(sig[2]),
        "distance_m": distance,
        "fixes_used": len(accepted),
        "reliable": reliable,
        "applied": reliable and cfg.calibrate,
        "reintegration": "speedcore.DeadReckoning" if _DeadReckoning is not None else "numpy eq. 16",
        "solve_s": time.perf_counter() - t_start,
    }
