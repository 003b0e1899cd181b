"""Online fusion at GPS rate: `OnlineFusion` (GTSAM's incremental fixed-lag smoother over one merged state per
fix), its fused poses `FusedPose`, and the replay of a whole drive through it (`replay`; docs/fusion.md)."""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from ..config import FusionConfig
from ..gnss import wrap_angle
from ..pipeline import OdometryBatch
from .factors import (
    PINNED_M,
    add_to_tangent,
    gm_phi,
    gps_sigma,
    merged_between_factor,
    merged_gps_factor,
    merged_heading_factor,
    wander_on,
)
from .track import (
    F64,
    OdomTrack,
    align_2d,
    as_batch,
    body_to_world_cov,
    circmean,
    pose2,
    preintegrate,
    propagate_cov,
)

if TYPE_CHECKING:
    from ..interchange import GpsData, HeadingData

REJECT_REASONS = ("no_fix", "invalid", "hdop", "out_of_order", "no_odometry", "gate", "init_outlier")


@dataclass
class FusedPose:
    """A fused pose in UTM metres (easting x, northing y), ENU yaw, with 1-sigma uncertainties."""

    t: float
    x_m: float
    y_m: float
    yaw_enu: float
    sigma_x_m: float
    sigma_y_m: float
    sigma_yaw_rad: float


@dataclass
class State:
    """One GPS-rate state: its fix, its DR pose, the pre-integrated odometry from the previous state."""

    k: int
    t: float
    dr: F64  # x, y, yaw (unwrapped), s_left, s_right of dead reckoning at t
    inc: gtsam.Pose2 | None  # from the previous state
    inc_cov: F64 | None
    gps: F64  # local east, north (m) of the fix
    gps_sigma: float
    status: str  # "used", "gate", ...
    heading: float | None = None  # aggregated compass yaw at t (heading node)
    node: int | None = None  # heading node index j (key B(j))
    prov: bool = False  # estimated by the provisional filter (before the smoother started)
    counted: str | None = None  # the status this state's fix is counted under in the diagnostics
    est: F64 | None = None  # published (or initial) estimate x, y, yaw in the local frame
    smoothed: F64 | None = None  # fixed-lag smoothed estimate (when it left the window; keep_history only)
    seg: tuple[F64, ...] | None = None  # (t, x, y, yaw, s_left, s_right) of the interval, for calibration
    gnode: int = 0  # the key index of this state's GPS wander variable G(j) in the batch graphs (`wander_on`)
    gnode_t: float = 0.0  # and its time


def increment_of(st: State) -> tuple[gtsam.Pose2, F64]:
    """The state's increment from the previous state and its covariance (not the first state)."""
    assert st.inc is not None and st.inc_cov is not None
    return st.inc, st.inc_cov


def heading_of(st: State) -> float:
    """The state's compass yaw (heading nodes only)."""
    assert st.heading is not None
    return st.heading


def node_of(st: State) -> int:
    """The state's heading node index (heading nodes only)."""
    assert st.node is not None
    return st.node


def estimate_of(st: State) -> F64:
    """The state's estimate x, y, yaw in the local frame (once estimated)."""
    assert st.est is not None
    return st.est


def _interval_distance(a: State, b: State) -> float:
    """Signed distance driven between two states (mean of the wheel distances, eq. 16)."""
    return 0.5 * float((b.dr[3] - a.dr[3]) + (b.dr[4] - a.dr[4]))


def _drift_corrected(inc: gtsam.Pose2, drift: F64, dt: float, dist_m: float) -> gtsam.Pose2:
    """The increment with its yaw corrected by the drift estimate (rad/m, rad/s)."""
    return gtsam.Pose2(inc.x(), inc.y(), inc.theta() - float(drift[0]) * dist_m - float(drift[1]) * dt)


def _unwrapped_yaw(est: F64, pred: gtsam.Pose2) -> float:
    """The predicted yaw continued from the previous estimate's (a merged state holds yaw unwrapped)."""
    return float(est[2] + wrap_angle(pred.theta() - float(est[2])))


class _Timing:
    """Bounded record of update times (ms)."""

    def __init__(self, n: int = 10000) -> None:
        self.recent: deque[float] = deque(maxlen=n)
        self.count = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, ms: float) -> None:
        self.recent.append(ms)
        self.count += 1
        self.total += ms
        self.max = max(self.max, ms)

    def summary(self) -> dict[str, float]:
        if not self.count:
            return {"count": 0}
        a = np.fromiter(self.recent, dtype=np.float64)
        return {
            "count": self.count,
            "mean_ms": self.total / self.count,
            "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)),
            "max_ms": self.max,
        }


class OnlineFusion:
    """Online fusion at GPS rate with GTSAM's incremental fixed-lag smoother (iSAM2, ``cfg.lag_s``).

    Feed odometry batches (any chunking), compass headings and GPS fixes on one clock. ``add_gps`` returns the
    fused pose at the fix (or None before the first usable fix); ``pose_at`` propagates the latest fused pose with
    odometry. Before the heading is observable (the vehicle has not moved enough yet), poses come from a
    provisional position-only filter with ``sigma_yaw_rad = pi``.

    ``backend`` is "fixed_lag" (the product) or "isam2" (plain iSAM2 without marginalisation, for benchmarks).
    ``keep_history`` keeps every state (used by the batch modes; memory then grows with the drive).
    """

    def __init__(self, cfg: FusionConfig, track_width_m: float, *, backend: str = "fixed_lag",
                 keep_history: bool = False, odom_noise_frac: float | None = None) -> None:
        if backend not in ("fixed_lag", "isam2"):
            raise ValueError(f"backend must be 'fixed_lag' or 'isam2', got {backend!r}")
        self.cfg = cfg
        self.track_width_m = float(track_width_m)
        self.backend = backend
        self.keep_history = keep_history
        self._odom_frac = odom_noise_frac if odom_noise_frac is not None else cfg.online_odom_noise_frac
        self._drift = np.zeros(2)  # latest yaw drift estimate (rad/m, rad/s) of the merged state
        self.history: list[State] = []
        self._smooth_ptr = 0
        self._smoother_t0 = -math.inf
        self._odom = OdomTrack(self.track_width_m, keep_s=None if keep_history else 5.0)
        self._heading_t: list[float] = []
        self._heading_yaw: list[float] = []
        self._last_heading: float | None = None
        self._origin: F64 | None = None
        self._states: deque[State] = deque()  # recent states (init buffer)
        self._last: State | None = None
        self._k = 0
        self._node = 0
        self._last_node: State | None = None
        self._smoother: Any = None
        self._est: F64 | None = None  # latest state estimate (local x, y, yaw)
        self._cov: F64 | None = None  # its body-frame covariance
        self._est_state: State | None = None
        self._offset: float | None = None  # latest compass offset estimate (rad)
        self._offset_state = 0.0  # the offset component of the newest state (not wrapped)
        self._heading_seen = False  # a compass factor is in the graph (the offset is observable)
        self._bias = np.zeros(2)  # latest GPS wander estimate (m, local east/north)
        self._prov: tuple[F64, float] | None = None  # provisional filter: position, variance
        self._last_accept_t: float | None = None
        self._gated_run = 0
        self.initialised = False
        self.init_t: float | None = None
        self.init_alignment: tuple[float, float, float] | None = None  # DR -> local frame at the first start
        self.counts: dict[str, Any] = {
            "fixes_total": 0,
            "fixes_used": 0,
            "rejected": {r: 0 for r in REJECT_REASONS},
            "states": 0,
            "heading_samples": 0,
            "heading_dropped": 0,
            "heading_factors": 0,
            "reinit": 0,
            "odom_extrapolated": 0,
        }
        self.timing = _Timing()
        self.init_timing_ms: float | None = None

    # ------------------------------------------------------------------------------------------------ inputs

    def add_odometry(self, batch: Any) -> None:
        """Append a dead-reckoning batch (attributes t, x_m, y_m, yaw_enu, v_m_s, yaw_rate_rad_s, s_left_m,
        s_right_m); increments are taken between its poses (Pose2.between)."""
        self._odom.append(batch)
        if self._odom.pending_chunks > 200 and not self.keep_history and self._odom.t_last is not None:
            # bounded memory without fixes too: keep what the next state needs, at most 10 minutes
            t_last = self._odom.t_last
            t_keep = t_last if self._last is None else max(self._last.t, t_last - 600.0)
            self._odom.trim(t_keep)

    def add_heading(self, t: float, yaw_enu: float) -> None:
        """A compass / INS yaw sample (ENU, rad, any wrap)."""
        if not self.cfg.use_heading or not (math.isfinite(t) and math.isfinite(yaw_enu)):
            return
        self._heading_t.append(float(t))
        self._heading_yaw.append(float(yaw_enu))
        self._last_heading = float(yaw_enu)
        self.counts["heading_samples"] += 1
        if len(self._heading_t) > 20000:  # no fix for a long time: keep the last 10 s
            i = int(np.searchsorted(np.asarray(self._heading_t), t - 10.0))
            self.counts["heading_dropped"] += i
            del self._heading_t[:i], self._heading_yaw[:i]

    def add_gps(self, t: float, east_m: float, north_m: float, hdop: float | None = None,
                fix_quality: int = 1) -> FusedPose | None:
        """A GPS fix in UTM metres. Returns the fused pose at ``t`` (None before any usable fix/odometry)."""
        t0 = time.perf_counter()
        pose: FusedPose | None
        rej = self.counts["rejected"]
        self.counts["fixes_total"] += 1
        if fix_quality == 0:
            rej["no_fix"] += 1
            return self.pose_at(t)
        if not (math.isfinite(t) and math.isfinite(east_m) and math.isfinite(north_m)):
            rej["invalid"] += 1
            return self.pose_at(t) if math.isfinite(t) else None
        if hdop is not None and math.isfinite(hdop) and hdop > self.cfg.max_hdop:
            rej["hdop"] += 1
            return self.pose_at(t)
        if self._last is not None and t <= self._last.t + 1e-6:
            rej["out_of_order"] += 1
            return self.pose_at(t)
        if len(self._odom) == 0:
            rej["no_odometry"] += 1  # no odometry yet: nothing to anchor a state to
            return None
        if self._origin is None:
            self._origin = np.array([east_m, north_m])
        gps = np.array([east_m, north_m]) - self._origin
        state = self._new_state(t, gps, gps_sigma(self.cfg, hdop))
        if not self.initialised:
            pose = self._provisional(state)
            self._try_init()
            if self.initialised:
                pose = self._publish(self._last)
                self.init_timing_ms = (time.perf_counter() - t0) * 1e3
                self._trim()
                return pose
        else:
            self._online_update(state)
            pose = self._publish(state)
        self._trim()
        self.timing.add((time.perf_counter() - t0) * 1e3)
        return pose

    # ------------------------------------------------------------------------------------------------ states

    def _set_status(self, st: State, status: str) -> None:
        """Set a fix's status and keep the counters consistent when a re-initialisation re-decides it."""
        if st.counted == status:
            return
        if st.counted == "used":
            self.counts["fixes_used"] -= 1
        elif st.counted is not None:
            self.counts["rejected"][st.counted] -= 1
        if status == "used":
            self.counts["fixes_used"] += 1
        else:
            self.counts["rejected"][status] += 1
        st.counted = status
        st.status = status

    def _new_state(self, t: float, gps: F64, sigma: float) -> State:
        mx = self.cfg.max_extrapolation_s
        dr, lag = self._odom.pose_at(t, mx)
        if lag > 0:
            self.counts["odom_extrapolated"] += 1
        prev = self._last
        inc = inc_cov = None
        seg = None
        if prev is not None:
            ts, xs, ys, yaws, sls, srs = self._odom.segment(prev.t, t, mx)
            # the segment starts at the previous state's DR pose (telescoping even when extrapolated then)
            xs[0], ys[0], yaws[0], sls[0], srs[0] = prev.dr
            inc, inc_cov = preintegrate(ts, xs, ys, yaws, self.cfg, self._odom_frac)
            if lag > mx:  # odometry stale: inflate (the vehicle may have moved at up to ~30 m/s)
                gap = lag - mx
                inc_cov = inc_cov + np.diag([(30.0 * gap) ** 2, (30.0 * gap) ** 2, (1.0 * gap) ** 2])
            if self.keep_history:
                seg = (ts, xs, ys, yaws, sls, srs)
        state = State(self._k, t, dr, inc, inc_cov, gps, sigma, "pending", seg=seg, gnode=self._k, gnode_t=t)
        self._k += 1
        self._heading_node(state)
        self._states.append(state)
        self._last = state
        if self.keep_history:
            self.history.append(state)
        self.counts["states"] += 1
        return state

    def _heading_node(self, state: State) -> None:
        """Aggregate the compass samples since the previous node into one yaw at ``state.t`` (eq.-16 yaw removed)."""
        if not self._heading_t:
            return
        last = self._last_node
        if last is not None and state.t - last.t < self.cfg.heading_dt_s:
            return
        ht = np.asarray(self._heading_t)
        hy = np.asarray(self._heading_yaw)
        self._odom.consolidate()
        ok = (ht >= self._odom.t[0]) & (ht <= state.t)
        later = ht > state.t
        self.counts["heading_dropped"] += int((~ok & ~later).sum())
        keep_t, keep_y = ht[later].tolist(), hy[later].tolist()
        self._heading_t, self._heading_yaw = keep_t, keep_y
        if not ok.any():
            return
        ts = self._odom.t
        dr_yaw = np.interp(ht[ok], ts, self._odom.yaw)
        resid = wrap_angle(hy[ok] - dr_yaw)
        state.heading = float(state.dr[2] + circmean(resid))
        state.node = self._node
        self._node += 1
        self._last_node = state
        self.counts["heading_factors"] += 1

    def _trim(self) -> None:
        last = self._last
        if last is None:
            return
        self._odom.trim(last.t)
        horizon = last.t - self.cfg.init_buffer_s
        while self._states and self._states[0].t < horizon:
            self._states.popleft()

    # ------------------------------------------------------------------------------------------------ provisional

    def _provisional(self, state: State) -> FusedPose:
        """Position-only filter used until the heading is observable: the DR displacement (direction unknown)
        inflates the variance; GPS fixes update it (gated once it has converged)."""
        state.prov = True
        if self._prov is None:
            self._prov = (state.gps.copy(), state.gps_sigma**2)
            self._set_status(state, "used")
        else:
            pos, var = self._prov
            move = 0.0
            if state.inc is not None and state.inc_cov is not None:
                move = math.hypot(state.inc.x(), state.inc.y())
                var += move**2 + float(np.trace(state.inc_cov[:2, :2]))
            r = state.gps - pos
            s = var + state.gps_sigma**2
            if float(r @ r) / s > self.cfg.gate_sigma**2 and move < 1.0 and var < state.gps_sigma**2:
                self._set_status(state, "gate")
            else:
                k = var / s
                pos = pos + k * r
                var = (1.0 - k) * var
                self._set_status(state, "used")
            self._prov = (pos, var)
        pos, var = self._prov
        yaw = self._last_heading if self._last_heading is not None else float(state.dr[2])
        state.est = np.array([pos[0], pos[1], yaw])
        sig = math.sqrt(var)
        origin = self._origin_xy()
        return FusedPose(state.t, float(pos[0] + origin[0]), float(pos[1] + origin[1]), wrap_angle(yaw), sig, sig,
                         math.pi)

    def _origin_xy(self) -> F64:
        assert self._origin is not None
        return self._origin

    def _try_init(self) -> None:
        states = list(self._states)
        if len(states) < 10:
            return
        p = np.array([s.dr[:2] for s in states])
        if float(np.max(np.linalg.norm(p - p[0], axis=1))) < 5.0:
            return
        g = np.array([s.gps for s in states])
        theta, tr, _, w, sigma_rot = align_2d(p, g)
        if sigma_rot > self.cfg.init_yaw_sigma_rad:
            return
        for s, wi in zip(states, w, strict=True):
            s.status = "used" if wi > 0 else "init_outlier"
        if self.init_alignment is None:
            self.init_alignment = (theta, float(tr[0]), float(tr[1]))
        self._start_smoother(theta, tr, sigma_rot)

    def _make_smoother(self) -> Any:
        params = gtsam.ISAM2Params()
        params.findUnusedFactorSlots = True  # reuse the slots of marginalised factors: memory stays bounded
        # Relinearise on theta only (of x, y, theta, wander, drifts, compass offset): positions and the wander
        # enter every factor linearly given theta (old positions move by metres as the wander estimate is revised,
        # and a 1 m threshold re-eliminated the whole window: p99 20 ms instead of 2), and the GPS and compass
        # factors are linear (`merged_linear_factor`), so the compass offset needs none either. Theta at 0.1 rad:
        # with 0.05 (and the offset at 0.05), magnetic disturbances and yaw corrections made iSAM2 relinearise
        # tens of states at once and fall back to a batch re-elimination of the window, 10-18 ms, 1-5 % of the
        # updates on the simulator's car drives; 0.1 removed them without changing the result (a yaw off by
        # 0.1 rad moves a 0.2 s odometry increment by ~1 cm to second order).
        thresholds = gtsam.ISAM2ThresholdMap()
        thresholds.insert(("x", np.array([100.0, 100.0, 0.1, 100.0, 100.0, 1.0, 1.0, 100.0])))
        params.setRelinearizeThreshold(thresholds)
        # Back-substitution stops where the solution changes by less than 1 cm / 0.01 rad (GTSAM's default 0.001):
        # with the wander state, each fix shifts every position in the window a little, and solving the whole
        # window at each update made the update time grow with the lag (34 % of it at 300 s).
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(0.01))
        if self.backend == "isam2":
            return gtsam.ISAM2(params)
        return gtsam.IncrementalFixedLagSmoother(self.cfg.lag_s, params)

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float]) -> None:
        if self.backend == "isam2":
            self._smoother.update(graph, values)
        else:
            self._smoother.update(graph, values, stamps)

    def _start_smoother(self, theta: float, tr: F64, sigma_rot: float) -> None:
        """Insert the buffered states (aligned DR as initial values) into a fresh smoother."""
        cfg = self.cfg
        self._smoother = self._make_smoother()
        self._smoother_t0 = self._states[0].t
        c, s = math.cos(theta), math.sin(theta)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        states = list(self._states)
        first = states[0]
        for st in states:
            x, y, yaw = st.dr[0], st.dr[1], st.dr[2]
            st.est = np.array([c * x - s * y + tr[0], s * x + c * y + tr[1], yaw + theta])
            st.prov = False
        nodes = [st for st in states if st.heading is not None and st.node is not None]
        offsets = np.array([wrap_angle(heading_of(st) - estimate_of(st)[2]) for st in nodes])
        b0 = circmean(offsets) if len(nodes) else 0.0
        self._heading_seen = bool(nodes)
        prev_st = first
        for st in states:
            est = estimate_of(st)
            values.insert(X(st.k), np.concatenate((est, np.zeros(4), [b0])))
            stamps[X(st.k)] = st.t
            if st is first:
                # position and yaw from the alignment; the wander's stationary prior (pinned at zero without the
                # wander state); the drift priors; the compass offset weak around the buffer's mean (the buffer's
                # compass factors follow), or unknown without a compass so far
                g_sigma = cfg.gps_wander_m if wander_on(cfg) else PINNED_M
                sig = np.array([2.0 * cfg.gps_sigma_m, 2.0 * cfg.gps_sigma_m, max(3.0 * sigma_rot, 0.05), g_sigma,
                                g_sigma, cfg.yaw_drift_prior_rad_m, cfg.gyro_drift_prior_rad_s,
                                0.5 if nodes else math.pi])
                graph.add(gtsam.PriorFactorVector(X(st.k), np.concatenate((est, np.zeros(4), [b0])),
                                                  gtsam.noiseModel.Diagonal.Sigmas(sig)))
            else:
                inc, inc_cov = increment_of(st)
                graph.add(merged_between_factor(cfg, X(prev_st.k), X(st.k), inc, inc_cov, st.t - prev_st.t,
                                                 _interval_distance(prev_st, st)))
            prev_st = st
            if st.status == "used":
                graph.add(merged_gps_factor(cfg, X(st.k), st))
                self._set_status(st, "used")
                self._last_accept_t = st.t
            elif st.status == "init_outlier":
                self._set_status(st, "init_outlier")
            if st.heading is not None and st.node is not None:
                graph.add(merged_heading_factor(cfg, X(st.k), st.heading, est[2] + b0))
        if self.keep_history and self.backend == "fixed_lag":
            # read the smoothed estimates of the whole buffer before the smoother marginalises its old part
            self._smoother.setSmootherLag(1e12)
            self._update(graph, values, stamps)
            for st in states:
                st.smoothed = self._estimate(st.k)
            self._smoother.setSmootherLag(cfg.lag_s)
        else:
            self._update(graph, values, stamps)
        self._after_update(states[-1])
        self.initialised = True
        self.init_t = states[-1].t
        self._gated_run = 0

    def _estimate(self, k: int) -> F64:
        """The smoother's estimate x, y, theta of state k."""
        return np.asarray(self._smoother.calculateEstimateVector(X(k)), dtype=np.float64)[:3].copy()

    def _after_update(self, st: State) -> None:
        sm = self._smoother
        v = np.asarray(sm.calculateEstimateVector(X(st.k)), dtype=np.float64)
        self._est = v[:3].copy()
        self._bias = v[3:5].copy()
        self._drift = v[5:7].copy()
        self._offset_state = float(v[7])
        if self._heading_seen:
            self._offset = wrap_angle(float(v[7]))
        t = add_to_tangent(float(v[2]))  # the pose covariance in the body frame, as Pose2 marginals
        self._cov = t @ np.asarray(sm.marginalCovariance(X(st.k)))[:3, :3] @ t.T
        self._est_state = st
        st.est = self._est.copy()

    def _read_smoothed(self, t_until: float) -> None:
        """Record the fixed-lag smoothed estimate of the states about to leave the window (keep_history only)."""
        hist = self.history
        assert self._est_state is not None
        t_min = self._est_state.t - self.cfg.lag_s if self.backend == "fixed_lag" else -math.inf
        while self._smooth_ptr < len(hist) and hist[self._smooth_ptr].t < t_until:
            st = hist[self._smooth_ptr]
            if st.t >= t_min and (self.init_t is None or st.t >= self._smoother_t0):
                st.smoothed = self._estimate(st.k)
            self._smooth_ptr += 1

    def finish(self) -> None:
        """End of a drive (keep_history): record the smoothed estimates of the states still in the window."""
        if self.keep_history and self.initialised and self._smoother is not None:
            self._read_smoothed(math.inf)

    def _online_update(self, st: State) -> None:
        cfg = self.cfg
        prev = self._est_state
        assert prev is not None and self._est is not None and self._cov is not None
        inc, inc_cov = increment_of(st)
        dist = _interval_distance(prev, st)
        pred = pose2(self._est).compose(_drift_corrected(inc, self._drift, st.t - prev.t, dist))
        pred_cov = propagate_cov(self._cov, inc, inc_cov)
        b_pred = gm_phi(cfg, st.t - prev.t) * self._bias if wander_on(cfg) else np.zeros(2)
        r = st.gps - np.array([pred.x(), pred.y()]) - b_pred
        s = body_to_world_cov(pred.theta(), pred_cov) + np.eye(2) * st.gps_sigma**2
        d2 = float(r @ np.linalg.solve(s, r))
        accept = d2 <= cfg.gate_sigma**2
        if not accept:
            self._gated_run += 1
            if self._last_accept_t is not None and st.t - self._last_accept_t > cfg.gate_reset_s \
                    and self._gated_run >= 10:
                self._reinit(st)
                return
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = {X(st.k): st.t}
        graph.add(merged_between_factor(cfg, X(prev.k), X(st.k), inc, inc_cov, st.t - prev.t, dist))
        yaw_pred = _unwrapped_yaw(self._est, pred)
        b_init = self._offset_state
        if st.heading is not None and not self._heading_seen:  # the first compass sample: start there
            b_init = wrap_angle(st.heading - yaw_pred)
        values.insert(X(st.k), np.array([pred.x(), pred.y(), yaw_pred, *b_pred, *self._drift, b_init]))
        if accept:
            graph.add(merged_gps_factor(cfg, X(st.k), st))
            self._set_status(st, "used")
            self._last_accept_t = st.t
            self._gated_run = 0
        else:
            self._set_status(st, "gate")
        if self.keep_history and self.backend == "fixed_lag":
            self._read_smoothed(st.t - cfg.lag_s)  # the states this update will marginalise
        if st.heading is not None and st.node is not None:
            graph.add(merged_heading_factor(cfg, X(st.k), st.heading, yaw_pred + b_init))
            self._heading_seen = True
        self._update(graph, values, stamps)
        self._after_update(st)

    def _reinit(self, st: State) -> None:
        """Divergence: every fix gated out for ``gate_reset_s``. Restart from the buffered fixes."""
        self.counts["reinit"] += 1
        self.initialised = False
        self._smoother = None
        self._offset = None
        self._offset_state = 0.0
        self._heading_seen = False
        self._set_status(st, "gate")
        self._prov = (st.gps.copy(), st.gps_sigma**2)
        self._try_init()
        if not self.initialised:
            self._est_state = None

    # ------------------------------------------------------------------------------------------------ outputs

    def _publish(self, st: State | None) -> FusedPose | None:
        if st is None or self._est is None or self._origin is None:
            return None
        if st is not self._est_state:
            return self.pose_at(st.t)
        est, cov = self._est, self._cov
        assert cov is not None
        wc = body_to_world_cov(float(est[2]), cov)
        return FusedPose(st.t, float(est[0] + self._origin[0]), float(est[1] + self._origin[1]),
                         wrap_angle(float(est[2])), math.sqrt(max(wc[0, 0], 0.0)), math.sqrt(max(wc[1, 1], 0.0)),
                         math.sqrt(max(cov[2, 2], 0.0)))

    def pose_at(self, t: float) -> FusedPose | None:
        """The latest fused pose propagated with odometry to ``t`` (None before the first usable fix)."""
        if self._origin is None or len(self._odom) == 0:
            return None
        if not self.initialised or self._est_state is None:
            if self._prov is None:
                return None
            pos, var = self._prov
            yaw = self._last_heading if self._last_heading is not None else 0.0
            sig = math.sqrt(var)
            return FusedPose(t, float(pos[0] + self._origin[0]), float(pos[1] + self._origin[1]), wrap_angle(yaw), sig,
                             sig, math.pi)
        st = self._est_state
        mx = self.cfg.max_extrapolation_s
        if abs(t - st.t) < 1e-9:
            return self._publish(st)
        ts, xs, ys, yaws, _, _ = self._odom.segment(min(st.t, t), max(st.t, t), mx)
        end = 0 if t > st.t else -1  # the state's own DR pose (it may have been extrapolated)
        xs[end], ys[end], yaws[end] = st.dr[0], st.dr[1], st.dr[2]
        inc, inc_cov = preintegrate(ts, xs, ys, yaws, self.cfg, self._odom_frac)
        if t < st.t:
            inc = inc.inverse()
        assert self._est is not None and self._cov is not None
        pose = pose2(self._est).compose(inc)
        cov = propagate_cov(self._cov, inc, inc_cov)
        wc = body_to_world_cov(pose.theta(), cov)
        return FusedPose(t, float(pose.x() + self._origin[0]), float(pose.y() + self._origin[1]), wrap_angle(pose.theta()),
                         math.sqrt(max(wc[0, 0], 0.0)), math.sqrt(max(wc[1, 1], 0.0)), math.sqrt(max(cov[2, 2], 0.0)))

    def diagnostics(self) -> dict[str, Any]:
        """Counters (fixes used, rejected by reason, states, heading factors), update-time statistics (ms),
        the compass offset estimate and whether the smoother is initialised."""
        d: dict[str, Any] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.counts.items()}
        d["fixes_rejected"] = sum(self.counts["rejected"].values())
        d["update_ms"] = self.timing.summary()
        d["init_update_ms"] = self.init_timing_ms
        d["initialised"] = self.initialised
        d["init_t"] = self.init_t
        d["backend"] = self.backend
        d["lag_s"] = self.cfg.lag_s
        d["compass_offset_deg"] = None if self._offset is None else math.degrees(self._offset)
        d["odom_rebases"] = self._odom.rebases
        d["odom_dropped"] = self._odom.dropped
        return d

    @property
    def origin(self) -> F64 | None:
        """The local frame's origin: UTM east, north (m) of the first usable fix (None before it)."""
        return self._origin

    @property
    def track(self) -> OdomTrack:
        """The odometry received (all of it with ``keep_history``)."""
        return self._odom


# ================================================================================================ a whole drive


def _as_opt_array(a: Any, n: int) -> F64:
    if a is None:
        return np.full(n, np.nan)
    out = np.array([np.nan if v is None else v for v in a], dtype=np.float64) if not isinstance(a, np.ndarray) \
        else a.astype(np.float64)
    return out if len(out) == n else np.full(n, np.nan)


@dataclass
class DriveInputs:
    """A whole drive as the fusion reads it: dead reckoning, the fixes in UTM metres (``gps_hdop`` NaN where not
    reported, ``gps_fix`` the fix quality), the compass samples (empty without a compass)."""

    odom: OdometryBatch
    gps_t: F64
    gps_east_m: F64
    gps_north_m: F64
    gps_hdop: F64
    gps_fix: F64
    heading_t: F64
    heading_yaw: F64

    @classmethod
    def of(cls, odom: OdometryBatch, gps: GpsData, heading: HeadingData | None) -> DriveInputs:
        """The inputs of a drive; ``gps.east_m`` and ``gps.north_m`` (UTM) must be filled (ValueError)."""
        if gps.east_m is None or gps.north_m is None:
            raise ValueError("the fusion needs the fixes in UTM metres: fill GpsData.east_m and GpsData.north_m")
        gt = np.asarray(gps.t, dtype=np.float64)
        return cls(
            as_batch(odom), gt, np.asarray(gps.east_m, dtype=np.float64), np.asarray(gps.north_m, dtype=np.float64),
            _as_opt_array(gps.hdop, len(gt)), _as_opt_array(gps.fix, len(gt)),
            np.zeros(0) if heading is None else np.asarray(heading.t, dtype=np.float64),
            np.zeros(0) if heading is None else np.asarray(heading.yaw_enu, dtype=np.float64),
        )


def replay(inputs: DriveInputs, cfg: FusionConfig, track_width_m: float, *, keep_history: bool = False,
           backend: str = "fixed_lag") -> tuple[OnlineFusion, list[FusedPose]]:
    """Replay a whole drive through `OnlineFusion` in time order: odometry up to (and including) the first
    sample at or after each fix, the compass samples up to the fix, then the fix. Returns the fusion (its
    ``history`` with ``keep_history``) and the poses published at the fixes."""
    odom = inputs.odom
    gps_t, gps_fix, gps_hdop = inputs.gps_t, inputs.gps_fix, inputs.gps_hdop
    fusion = OnlineFusion(cfg, track_width_m, keep_history=keep_history, backend=backend)
    order = np.argsort(gps_t, kind="stable")
    i_odom = 0
    i_head = 0
    h_order = np.argsort(inputs.heading_t, kind="stable")
    ht, hy = inputs.heading_t[h_order], inputs.heading_yaw[h_order]
    published: list[FusedPose] = []
    n_odom = len(odom.t)
    for i in order:
        t = float(gps_t[i])
        j = min(int(np.searchsorted(odom.t, t, side="left")) + 1, n_odom)
        if j > i_odom:
            fusion.add_odometry(odom.slice(i_odom, j))
            i_odom = j
        jh = int(np.searchsorted(ht, t, side="right"))
        for m in range(i_head, jh):
            fusion.add_heading(float(ht[m]), float(hy[m]))
        i_head = max(i_head, jh)
        hd = float(gps_hdop[i])
        q = 1 if not np.isfinite(gps_fix[i]) else int(gps_fix[i])
        pose = fusion.add_gps(t, float(inputs.gps_east_m[i]), float(inputs.gps_north_m[i]),
                              hd if math.isfinite(hd) else None, q)
        if pose is not None:
            published.append(pose)
    if i_odom < n_odom:
        fusion.add_odometry(odom.slice(i_odom, n_odom))
    fusion.finish()
    return fusion, published
