"""The odometry track of the fusion and the geometry on it: step noise, pre-integration, covariance propagation,
2-D alignment of dead reckoning to the fixes."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from .. import speedcore
from ..config import FusionConfig
from ..pipeline import OdometryBatch

F64 = npt.NDArray[np.float64]

_ODOM_FIELDS = tuple(f.name for f in fields(OdometryBatch))


def as_batch(odom: Any) -> OdometryBatch:
    """An `OdometryBatch` of float arrays from any object with its attributes (duck-typed input)."""
    return OdometryBatch(*(np.asarray(getattr(odom, f), dtype=np.float64) for f in _ODOM_FIELDS))


def pose2(a: F64) -> gtsam.Pose2:
    """The Pose2 of (x, y, theta)."""
    return gtsam.Pose2(float(a[0]), float(a[1]), float(a[2]))


class OdomTrack:
    """A buffer of dead-reckoning samples (the OdometryBatch columns) with interpolation.

    The DR poses are kept continuous: when the given poses jump in a way the wheel distances do not explain (the
    pipeline re-anchoring with ``set_origin`` mid-stream), the rest is re-based so that the step equals the eq. 16
    increment of the wheel distances. Yaw is stored unwrapped.
    """

    def __init__(self, track_width_m: float, keep_s: float | None = 5.0) -> None:
        self.track_width_m = track_width_m
        self.keep_s = keep_s
        self._chunks: list[tuple[F64, ...]] = []  # appended, not yet in the buffer
        # columns t, x, y, yaw, s_left, s_right, v, w in a growable buffer: rows [lo, hi) are live
        self._buf = np.zeros((8, 1024))
        self._lo = 0
        self._hi = 0
        self._last: tuple[float, ...] | None = None  # t, x, y, yaw_unwrapped, sl, sr of the newest sample
        self._cont = speedcore.DrContinuity(track_width_m)  # drops, re-bases and unwraps (continuity.rs)

    def __len__(self) -> int:
        return self._hi - self._lo + sum(len(c[0]) for c in self._chunks)

    # views of the live samples (valid until the next append; call `consolidate` first)
    t = property(lambda self: self._buf[0, self._lo:self._hi])
    x = property(lambda self: self._buf[1, self._lo:self._hi])
    y = property(lambda self: self._buf[2, self._lo:self._hi])
    yaw = property(lambda self: self._buf[3, self._lo:self._hi])
    sl = property(lambda self: self._buf[4, self._lo:self._hi])
    sr = property(lambda self: self._buf[5, self._lo:self._hi])
    v = property(lambda self: self._buf[6, self._lo:self._hi])
    w = property(lambda self: self._buf[7, self._lo:self._hi])

    @property
    def t_last(self) -> float | None:
        """Time of the newest sample (None when empty)."""
        return None if self._last is None else self._last[0]

    @property
    def pending_chunks(self) -> int:
        """Batches appended and not yet moved into the buffer."""
        return len(self._chunks)

    def append(self, batch: Any) -> None:
        """Append a dead-reckoning batch (the `OdometryBatch` attributes)."""
        t = np.asarray(batch.t, dtype=np.float64)
        if len(t) == 0:
            return
        x = np.asarray(batch.x_m, dtype=np.float64)
        y = np.asarray(batch.y_m, dtype=np.float64)
        yaw = np.asarray(batch.yaw_enu, dtype=np.float64)
        sl = np.asarray(batch.s_left_m, dtype=np.float64)
        sr = np.asarray(batch.s_right_m, dtype=np.float64)
        v = np.asarray(batch.v_m_s, dtype=np.float64)
        w = np.asarray(batch.yaw_rate_rad_s, dtype=np.float64)
        # drop samples not newer than what we have or not finite, re-base across re-anchoring jumps, unwrap yaw
        keep, (x, y, yaw) = self._cont.process(t, x, y, yaw, sl, sr)
        if len(x) < len(t):
            t, sl, sr, v, w = (a[keep] for a in (t, sl, sr, v, w))
            if len(t) == 0:
                return
        self._chunks.append((t, x, y, yaw, sl, sr, v, w))
        self._last = (float(t[-1]), float(x[-1]), float(y[-1]), float(yaw[-1]), float(sl[-1]), float(sr[-1]))

    rebases = property(lambda self: self._cont.rebases)  # jumps removed (`speedcore.DrContinuity`)
    dropped = property(lambda self: self._cont.dropped)  # samples dropped (not newer, not finite)

    def consolidate(self) -> None:
        """Move the appended chunks into the buffer (amortised: the buffer doubles when full)."""
        if not self._chunks:
            return
        m = sum(len(c[0]) for c in self._chunks)
        n = self._hi - self._lo
        if self._hi + m > self._buf.shape[1]:
            buf = np.zeros((8, max(self._buf.shape[1], 2 * (n + m))))
            buf[:, :n] = self._buf[:, self._lo:self._hi]
            self._buf, self._lo, self._hi = buf, 0, n
        for c in self._chunks:
            k = len(c[0])
            for i in range(8):
                self._buf[i, self._hi:self._hi + k] = c[i]
            self._hi += k
        self._chunks = []

    def trim(self, t_keep: float) -> None:
        """Forget samples older than ``t_keep - keep_s`` (keeping one before it for interpolation)."""
        if self.keep_s is None:
            return
        self.consolidate()
        i = int(np.searchsorted(self.t, t_keep - self.keep_s)) - 1
        if i > 0:
            self._lo += i

    def pose_at(self, t: float, max_extrapolation_s: float) -> tuple[F64, float]:
        """Interpolated (x, y, yaw_unwrapped, s_left, s_right) at ``t`` and how far it was extrapolated (s)."""
        self.consolidate()
        ts = self.t
        if t <= ts[-1]:
            if t <= ts[0]:
                return np.array([self.x[0], self.y[0], self.yaw[0], self.sl[0], self.sr[0]]), max(0.0, ts[0] - t)
            i = int(np.searchsorted(ts, t))
            t0, t1 = ts[i - 1], ts[i]
            a = (t - t0) / (t1 - t0)
            out = np.empty(5)
            for n, col in enumerate((self.x, self.y, self.yaw, self.sl, self.sr)):
                out[n] = col[i - 1] + a * (col[i] - col[i - 1])
            return out, 0.0
        dt = t - ts[-1]
        de = min(dt, max_extrapolation_s)
        v, w, yaw = self.v[-1], self.w[-1], self.yaw[-1]
        h = yaw + 0.5 * w * de
        ds = v * de
        out = np.array([self.x[-1] + ds * math.cos(h), self.y[-1] + ds * math.sin(h), yaw + w * de, self.sl[-1] + ds,
                        self.sr[-1] + ds])
        return out, dt

    def segment(self, t0: float, t1: float, max_extrapolation_s: float) -> tuple[F64, F64, F64, F64, F64, F64]:
        """Samples in (t0, t1) with interpolated end points: t, x, y, yaw, s_left, s_right."""
        self.consolidate()
        p0, _ = self.pose_at(t0, max_extrapolation_s)
        p1, _ = self.pose_at(t1, max_extrapolation_s)
        i0 = int(np.searchsorted(self.t, t0, side="right"))
        i1 = int(np.searchsorted(self.t, t1, side="left"))
        sl = slice(i0, max(i0, i1))
        t = np.concatenate(([t0], self.t[sl], [t1]))
        cols = [np.concatenate(([p0[n]], col[sl], [p1[n]])) for n, col in enumerate((self.x, self.y, self.yaw, self.sl,
                                                                                       self.sr))]
        return t, cols[0], cols[1], cols[2], cols[3], cols[4]


# ================================================================================================ odometry noise


def step_noise(t: F64, x: F64, y: F64, yaw: F64, cfg: FusionConfig, interval: npt.NDArray[np.int64] | None = None,
               frac: float | None = None, yaw_rad_rtm: float | None = None) -> tuple[F64, F64]:
    """Body-frame increments (dx, dy, dtheta) between successive DR poses (as ``Pose2.between``) and their
    variances (`speedcore.step_noise`):

    - ``odom_noise_frac^2 |d_i| D``: they sum to ``(frac D)^2`` over an interval whose total |increment| is D
      (10 % of the increment, paper; ``interval``: the interval of each step, None: one);
    - ``floor^2 dt``: the random-walk floor (m/sqrt(s), rad/sqrt(s)) so that a still vehicle is not certain;
    - ``odom_noise_yaw_rad_rtm^2 |ds|`` on yaw: differential wheel noise and slip grow the yaw error with the
      distance driven (rad/sqrt(m)); 10 % of a yaw increment says nothing on a straight road.
    """
    return speedcore.step_noise(t, x, y, yaw, interval, *_noise_args(cfg, frac, yaw_rad_rtm))  # type: ignore[no-any-return]


def _noise_args(cfg: FusionConfig, frac: float | None, yaw_rad_rtm: float | None) -> tuple[float, float, float, float]:
    """The step-noise parameters of speedcore (frac, floor_m, floor_rad, yaw_rad_rtm); None: the config's."""
    return (cfg.odom_noise_frac if frac is None else frac, cfg.odom_noise_floor_m, cfg.odom_noise_floor_rad,
            cfg.odom_noise_yaw_rad_rtm if yaw_rad_rtm is None else yaw_rad_rtm)


def preintegrate(t: F64, x: F64, y: F64, yaw: F64, cfg: FusionConfig, frac: float | None = None,
                 yaw_rad_rtm: float | None = None) -> tuple[gtsam.Pose2, F64]:
    """Pre-integrate the DR steps of one interval into one Pose2 increment and its 3x3 covariance.

    The increment is ``Pose2.between`` of the end poses. With each step perturbed on the right,
    d_i = dbar_i Exp(e_i), the composite error is e = sum_i Ad(P_n^-1 P_i) e_i, so
    Sigma = sum_i Ad_i Sigma_i Ad_i^T (Pose2 adjoint [[R, (y, -x)], [0, 1]]).
    The step variances are those of `step_noise` (its docstring); computed by `speedcore.preintegrate` (one
    call: this runs at every fix and every propagated pose).
    """
    (dx, dy, dth), cov = speedcore.preintegrate(t, x, y, yaw, *_noise_args(cfg, frac, yaw_rad_rtm))
    return gtsam.Pose2(dx, dy, dth), cov


def body_to_world_cov(theta: float, cov: F64) -> F64:
    """The position block of a body-frame pose covariance, rotated to the world frame."""
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, -s], [s, c]])
    return r @ cov[:2, :2] @ r.T


def propagate_cov(cov: F64, inc: gtsam.Pose2, inc_cov: F64) -> F64:
    """Covariance of X_k * inc (body frame) given that of X_k and of the increment."""
    a = inc.inverse().AdjointMap()
    return a @ cov @ a.T + inc_cov


# ================================================================================================ alignment


def align_2d(p: F64, g: F64, w0: F64 | None = None, iterations: int = 10,
             with_scale: bool = False) -> tuple[float, F64, float, F64, float]:
    """Robust 2-D rigid alignment g ~ R p + t (iteratively reweighted Kabsch, Huber weights, hard rejection); with
    ``with_scale`` a similarity g ~ s R p + t (Umeyama), its scale in `align_2d_scale`.

    Returns (theta, t, residual scale, weights, rotation sigma).
    """
    theta, tr, scale, w, sigma_rot, _ = _align(p, g, w0, iterations, with_scale)
    return theta, tr, scale, w, sigma_rot


def align_2d_scale(p: F64, g: F64, iterations: int = 10) -> tuple[float, float, float, F64, float]:
    """Robust 2-D similarity g ~ s R p + t: returns (s, theta, residual scale, weights, spread), ``spread`` the
    weighted sum of squared distances of p from its centroid (m^2): the scale's sigma is about residual / sqrt(spread)."""
    theta, _tr, scale, w, _sig, s = _align(p, g, None, iterations, True)
    sw = max(w.sum(), 1e-9)
    cp = (w[:, None] * p).sum(0) / sw
    return s, theta, scale, w, float((w * ((p - cp) ** 2).sum(1)).sum())


def _align(p: F64, g: F64, w0: F64 | None, iterations: int,
           with_scale: bool) -> tuple[float, F64, float, F64, float, float]:
    w = np.ones(len(p)) if w0 is None else w0.copy()
    theta, tr, scale, sim = 0.0, np.zeros(2), 1.0, 1.0
    for _ in range(iterations):
        sw = w.sum()
        if sw <= 0:
            break
        cp = (w[:, None] * p).sum(0) / sw
        cg = (w[:, None] * g).sum(0) / sw
        dp, dg = p - cp, g - cg
        h = (w[:, None, None] * dp[:, :, None] * dg[:, None, :]).sum(0)
        theta = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        c, s = math.cos(theta), math.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        if with_scale:
            sim = float(math.hypot(h[0, 0] + h[1, 1], h[0, 1] - h[1, 0]) / max((w * (dp**2).sum(1)).sum(), 1e-12))
            rot = sim * rot
        tr = cg - rot @ cp
        r = np.linalg.norm(g - (p @ rot.T + tr), axis=1)
        scale = max(1.4826 * float(np.median(r[w > 0])) if (w > 0).any() else 1.0, 0.5)
        w = np.where(r > 5.0 * scale, 0.0, np.minimum(1.0, 1.5 * scale / np.maximum(r, 1e-9)))
    sw = max(w.sum(), 1e-9)
    cp = (w[:, None] * p).sum(0) / sw
    spread = float((w * ((p - cp) ** 2).sum(1)).sum())
    sigma_rot = max(scale, 1.0) / math.sqrt(max(spread, 1e-9))
    return theta, tr, scale, w, sigma_rot, sim


def circmean(a: F64) -> float:
    """Circular mean of angles (rad)."""
    return math.atan2(float(np.mean(np.sin(a))), float(np.mean(np.cos(a))))
