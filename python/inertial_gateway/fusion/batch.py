"""The batch graphs over a whole drive: the paper's graph (`fuse_paper`: a Pose2 per odometry sample and per fix,
paper Fig. 5) and the building blocks it shares with the calibration (Gauss-Newton, GPS, compass and GPS-wander
factors of every state, re-gating; docs/fusion.md)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, X

from ..config import FusionConfig
from ..gnss import wrap_angle
from .factors import gm_factor, gps_factor, heading_factor, offset_rw_noise, wander_on, wander_prior
from .online import DriveInputs, OnlineFusion, State, estimate_of, node_of, replay
from .track import pose2, step_noise


def gauss_newton(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 30,
                 rel_tol: float = 1e-7) -> gtsam.Values:
    """Gauss-Newton: linearise, solve the linear system (GTSAM's multifrontal Cholesky, COLAMD ordering),
    retract; until the error stops decreasing.

    Written out rather than `gtsam.GaussNewtonOptimizer`, which is 20-50x slower per iteration here as soon as
    the graph holds a Python `CustomFactor` (measured with gtsam 4.3.0: 8-13 s against 0.35 s on 30,000 poses).
    """
    err = graph.error(values)
    for _ in range(max_iterations):
        new = values.retract(graph.linearize(values).optimize())
        new_err = graph.error(new)
        if new_err > err * (1.0 + 1e-9) + 1e-12:
            break
        values, old = new, err
        err = new_err
        if old - err <= rel_tol * old + 1e-12:
            break
    return values


def heading_graph(states: Sequence[State], cfg: FusionConfig, values: gtsam.Values,
                  key_of: Callable[[State], int]) -> gtsam.NonlinearFactorGraph:
    """Compass factors and the random-walk chain of compass offsets for the whole drive."""
    graph = gtsam.NonlinearFactorGraph()
    prev: State | None = None
    for st in states:
        if st.heading is None or st.node is None or st.est is None:
            continue
        b0 = wrap_angle(st.heading - float(st.est[2]))
        values.insert(B(st.node), gtsam.Rot2(b0))
        if prev is None:
            graph.add(gtsam.PriorFactorRot2(B(st.node), gtsam.Rot2(b0), gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
        else:
            graph.add(gtsam.BetweenFactorRot2(B(node_of(prev)), B(st.node), gtsam.Rot2(0.0),
                                              offset_rw_noise(cfg, st.t - prev.t)))
        graph.add(heading_factor(cfg, key_of(st), B(st.node), st.heading))
        prev = st
    return graph


_CANDIDATE = ("used", "gate", "init_outlier")


def gps_graph(states: Sequence[State], cfg: FusionConfig, key_of: Callable[[State], int],
              accepted: set[int]) -> gtsam.NonlinearFactorGraph:
    """The GPS factors (`gps_factor`) of the accepted fix states (their ``k``)."""
    graph = gtsam.NonlinearFactorGraph()
    for st in states:
        if st.k in accepted:
            graph.add(gps_factor(cfg, key_of(st), st))
    return graph


def wander_graph(states: Sequence[State], cfg: FusionConfig, values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """The GPS wander states of the whole drive (when `wander_on`): G(k) per fix state, a stationary prior on the
    first, Gauss-Markov transitions between successive ones."""
    graph = gtsam.NonlinearFactorGraph()
    if not wander_on(cfg):
        return graph
    prev: State | None = None
    for st in states:
        if prev is not None and st.gnode == prev.gnode:
            continue
        values.insert(G(st.gnode), np.zeros(2))
        graph.add(wander_prior(cfg, st.gnode) if prev is None else gm_factor(cfg, prev.gnode, st.gnode,
                                                                             st.gnode_t - prev.gnode_t))
        prev = st
    return graph


def _regate(states: Sequence[State], result: gtsam.Values, cfg: FusionConfig,
            key_of: Callable[[State], int]) -> set[int]:
    """Fixes whose residual after a robust solve is within ``gate_sigma`` GPS sigmas."""
    keep = set()
    for st in states:
        if st.status not in _CANDIDATE:
            continue
        p = result.atPose2(key_of(st))
        b = result.atPoint2(G(st.gnode)) if wander_on(cfg) else np.zeros(2)
        r = math.hypot(st.gps[0] - p.x() - b[0], st.gps[1] - p.y() - b[1])
        if r <= cfg.gate_sigma * st.gps_sigma:
            keep.add(st.k)
    return keep


def solve_gated(base: gtsam.NonlinearFactorGraph, values: gtsam.Values, states: Sequence[State],
                cfg: FusionConfig, key_of: Callable[[State], int]) -> tuple[gtsam.Values, set[int]]:
    """Gauss-Newton with the online pass's accepted fixes, then re-gate every fix on the residuals and re-solve."""
    accepted = {st.k for st in states if st.status == "used"}
    result = values
    for _ in range(3):
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(base)
        graph.push_back(gps_graph(states, cfg, key_of, accepted))
        result = gauss_newton(graph, result)
        regated = _regate(states, result, cfg, key_of)
        if regated == accepted:
            break
        accepted = regated
    return result, accepted


def fill_estimates(fusion: OnlineFusion) -> None:
    """Give every state an initial estimate: states estimated by the provisional filter (before the smoother
    started) get the aligned dead reckoning, and those without one the DR composed on the previous estimate."""
    align = fusion.init_alignment
    prev: State | None = None
    for st in fusion.history:
        if st.smoothed is not None:
            st.est = st.smoothed.copy()
        elif st.prov and align is not None:
            th, tx, ty = align
            c, s = math.cos(th), math.sin(th)
            x, y = st.dr[0], st.dr[1]
            st.est = np.array([c * x - s * y + tx, s * x + c * y + ty, st.dr[2] + th])
        if st.est is None:
            if prev is not None and prev.est is not None:
                p = gtsam.Pose2(*prev.est).compose(
                    gtsam.Pose2(*prev.dr[:3]).between(gtsam.Pose2(*st.dr[:3])))
                st.est = np.array([p.x(), p.y(), p.theta()])
            else:
                st.est = np.array([st.gps[0], st.gps[1], st.dr[2]])
        prev = st


def fuse_paper(inputs: DriveInputs, cfg: FusionConfig, track_width_m: float, *,
               calibration: dict[str, Any] | None = None, t_start: float | None = None) -> dict[str, Any]:
    """The paper's batch graph over a whole drive, solved by Gauss-Newton (what `fuse_batch` returns; it has
    calibrated the inputs before when asked: ``calibration`` is returned as given, ``t_start`` starts
    ``solve_s``).

    One Pose2 state per odometry sample plus one inserted at each fix's timestamp (Fig. 5), BetweenFactorPose2
    per 100 Hz step, a GPS factor per accepted fix, compass factors with a random-walk offset. Initial values and
    the first gating come from an online pass; the fixes are then re-gated on the residuals of the robust batch
    solution.
    """
    t_start = time.perf_counter() if t_start is None else t_start
    fusion, _ = replay(inputs, cfg, track_width_m, keep_history=True)
    states = fusion.history
    diag: dict[str, Any] = {"online_pass": fusion.diagnostics()}
    if not states or fusion.origin is None:
        return {"t": np.zeros(0), "x_m": np.zeros(0), "y_m": np.zeros(0), "yaw_enu": np.zeros(0),
                "is_fix": np.zeros(0, dtype=bool), "diagnostics": diag, "calibration": calibration}
    fill_estimates(fusion)
    track = fusion.track
    track.consolidate()
    # --- nodes: every odometry sample plus the fix states (a fix on a sample shares its state)
    rec_t = np.array([st.t for st in states])
    samp_t = track.t
    near = np.zeros(len(samp_t), dtype=bool)
    pos = np.searchsorted(samp_t, rec_t)
    for off in (-1, 0):
        idx = np.clip(pos + off, 0, len(samp_t) - 1)
        close = np.abs(samp_t[idx] - rec_t) < 1e-6
        near[idx[close]] = True
    keep_samp = ~near
    t_all = np.concatenate((samp_t[keep_samp], rec_t))
    dr_rec = np.array([st.dr[:3] for st in states])
    x_all = np.concatenate((track.x[keep_samp], dr_rec[:, 0]))
    y_all = np.concatenate((track.y[keep_samp], dr_rec[:, 1]))
    yaw_all = np.concatenate((track.yaw[keep_samp], dr_rec[:, 2]))
    is_rec = np.concatenate((np.zeros(keep_samp.sum(), dtype=bool), np.ones(len(states), dtype=bool)))
    rec_idx = np.concatenate((np.full(keep_samp.sum(), -1), np.arange(len(states))))
    order = np.argsort(t_all, kind="stable")
    t_all, x_all, y_all, yaw_all = (a[order] for a in (t_all, x_all, y_all, yaw_all))
    is_rec, rec_idx = is_rec[order], rec_idx[order]
    n = len(t_all)
    node_of_rec = np.empty(len(states), dtype=np.int64)
    node_of_rec[rec_idx[is_rec]] = np.flatnonzero(is_rec)
    # --- per-step variances: each fix interval's variance split over its steps (docs/fusion.md, Noise)
    group = np.cumsum(is_rec)[:-1]  # steps after the g-th record belong to interval g
    _, var = step_noise(t_all, x_all, y_all, yaw_all, cfg, group)
    # --- initial values: from the preceding (or, before the first, the following) fix state's estimate
    anchor = np.maximum.accumulate(np.where(is_rec, np.arange(n), -1))
    first_rec = int(np.flatnonzero(is_rec)[0])
    anchor[anchor < 0] = first_rec
    values = gtsam.Values()
    dr_poses = [gtsam.Pose2(float(x_all[i]), float(y_all[i]), float(yaw_all[i])) for i in range(n)]
    est_of_node: dict[int, gtsam.Pose2] = {}
    for r, st in enumerate(states):
        est_of_node[int(node_of_rec[r])] = pose2(estimate_of(st))
    for i in range(n):
        a = int(anchor[i])
        if a == i:
            values.insert(X(i), est_of_node[i])
        else:
            values.insert(X(i), est_of_node[a].compose(dr_poses[a].between(dr_poses[i])))
    base = gtsam.NonlinearFactorGraph()
    for i in range(n - 1):
        base.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), dr_poses[i].between(dr_poses[i + 1]),
                                          gtsam.noiseModel.Diagonal.Variances(var[i])))
    base.add(gtsam.PriorFactorPose2(X(int(node_of_rec[0])), pose2(estimate_of(states[0])),
                                    gtsam.noiseModel.Diagonal.Sigmas(np.array([100.0, 100.0, math.pi]))))
    rec_pos = {st.k: r for r, st in enumerate(states)}

    def key_of(st: State) -> int:
        return int(X(int(node_of_rec[rec_pos[st.k]])))

    base.push_back(heading_graph(states, cfg, values, key_of))
    base.push_back(wander_graph(states, cfg, values))
    result, accepted = solve_gated(base, values, states, cfg, key_of)
    xs = np.array([result.atPose2(X(i)).x() for i in range(n)])
    ys = np.array([result.atPose2(X(i)).y() for i in range(n)])
    yaws = np.array([result.atPose2(X(i)).theta() for i in range(n)])
    candidates = sum(1 for st in states if st.status in _CANDIDATE)
    diag.update({
        "mode": "paper",
        "states": n,
        "fix_states": len(states),
        "fixes_total": fusion.counts["fixes_total"],
        "fixes_used": len(accepted),
        "fixes_rejected": fusion.counts["fixes_total"] - len(accepted),
        # hard rejections as in the online pass; "gate": fixes whose residual after the robust batch solve
        # exceeds gate_sigma GPS sigmas
        "rejected": {k: v for k, v in fusion.counts["rejected"].items() if k not in ("gate", "init_outlier")}
        | {"gate": candidates - len(accepted)},
        "heading_factors": sum(1 for st in states if st.node is not None),
        "solve_s": time.perf_counter() - t_start,
    })
    return {"t": t_all, "x_m": xs + fusion.origin[0], "y_m": ys + fusion.origin[1], "yaw_enu": wrap_angle(yaws),
            "is_fix": is_rec, "diagnostics": diag, "calibration": calibration}


