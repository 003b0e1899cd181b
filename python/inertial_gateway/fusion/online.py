"""GTSAM fusion of wheel odometry, GPS and compass heading (paper section IV).

The graph (eq. 15: the MAP estimate maximises the product of the factors):

- ``X(k)``: `gtsam.Pose2` states in a local frame (UTM metres minus the first fix, for conditioning). In paper
  mode, one state per odometry sample plus one inserted at each fix's timestamp (paper Fig. 5: the odometry
  increment around the fix is split by linear interpolation of the DR poses). Online, one state per GPS fix, a
  merged state (see Online states below).
- `gtsam.BetweenFactorPose2` between successive states: the increment of the dead-reckoning poses of eq. 16
  (``Pose2.between``). Online, the 100 Hz increments between two fixes are pre-integrated into one factor per fix
  (increment composed, covariance propagated through the adjoints), so the graph grows at GPS rate.
- GPS at each accepted fix, robust (Huber or Cauchy), in UTM metres minus the origin: a
  `gtsam.PoseTranslationPrior2D` (the GPS error treated as white; the fused track then follows the wander), or
  with the GPS wander state (``gps_wander_state = true``; off by default, see Noise) position + ``G(k)``, a
  Point2 GPS wander (slow multipath / atmosphere error) per fix state, a first-order Gauss-Markov chain
  ``G(k) = phi G(k-1) + w``, ``phi = exp(-dt / gps_wander_tau_s)``, ``var(w) = gps_wander_m^2 (1 - phi^2)`` per
  axis, stationary prior ``N(0, gps_wander_m^2)`` on the first; the white part of the fix error is then
  ``sqrt(sigma^2 - gps_wander_m^2)``. Batch graphs: a `gtsam.CustomFactor` ``t(X(k)) + G(k) - z`` (Jacobians
  ``[R 0]`` and ``I``) and the G chain beside the X chain. Whatever the estimator, the mean of the wander over a
  drive is not observable (a drive of T seconds keeps an offset of order ``gps_wander_m / sqrt(T / 2 tau)``),
  and a causal estimator pays it over the start of a drive.
- Compass: ``wrap(theta + b - z)`` on the rotation at heading nodes (one per ``heading_dt_s``; the compass
  samples since the previous node are averaged after removing the DR yaw change, with wrapping), ``b`` the
  compass offset (misalignment, magnetic disturbance: about +43 deg on the real WID drive), a random walk. The
  wheels carry the short term, the slowly varying offset absorbs the compass's wander, and GPS motion makes the
  offset observable. Batch graphs (paper, calibration): a `gtsam.CustomFactor` on X(k) and a `gtsam.Rot2` offset
  B(j) per node, the offsets chained with BetweenFactorRot2. Online: ``b`` is a component of each merged state
  (below), random-walking between fix states, and the compass factor is linear on one state.
- Online states: each is one ``gtsam.Vector8`` (x, y, theta, g_east, g_north, c_d, c_t, b), so that the graph is
  one chain whatever is estimated (a G chain beside the X chain made iSAM2 re-eliminate much of the window: p99
  20 ms instead of 2; a chain of B variables across updates, the whole window). The GPS wander (pinned at zero
  without the wander state) and the compass offset ride on the pose: their Gauss-Markov and random-walk
  transitions are in the odometry factor (`_merged_between_factor`), the GPS and compass factors are on one state
  and linear, so they are C++ factors (`_merged_linear_factor`) and only the odometry factor runs Python. Two more
  odometry states: the yaw drift of eq. 16 per metre driven ``c_d`` (an uncalibrated difference of the wheel
  radii: 1 % turns a car by 0.4 deg/m) and per second ``c_t`` (a difference of the rim gyros' biases after their
  standstill initialisation), random walks with priors ``yaw_drift_*`` / ``gyro_drift_*``; the increment's yaw is
  corrected by ``c_d D + c_t dt``. (An earlier online form had Pose2 states without the wander state and gave
  each new offset a prior from the previous offset's estimate and marginal: that counted the GPS yaw information
  again as compass information and made the yaw sticky; on the real WID drive the merged states give 0.53 / 0.41
  x raw GPS real time / smoothed against 0.58 / 0.43, and p99 0.9-1.2 ms against 3-3.9 ms on the Husky loops.)
- Calibration (`calibrate`): a `gtsam.Vector3` ``C = (k_left, k_right, b)`` (radius scales, track width) in the
  GPS-rate graph, each odometry factor a CustomFactor whose measured increment is the eq. 16 re-integration of
  the wheel distances linearised in ``C``; started from a linear estimate from GPS course and displacement.

Noise (the same model in every mode):

- Odometry, per component of the increment between two fixes: ``odom_noise_frac`` (10 %, paper section IV) of
  its absolute value (``online_odom_noise_frac`` in the GPS-rate graph of `OnlineFusion`). The defaults are the
  paper's 10 % with the GPS error taken as white, right for an uncalibrated vehicle and short drives; a calibrated
  vehicle on long drives does better with 2 % and ``gps_wander_state`` (the rim-gyro odometry is good to ~0.1 %
  over 30 s once its yaw drift is a state; with 10 % the fused track follows the GPS wander: 0.54-0.62 x raw on
  the simulator's 20-min drives, 0.14-0.54 with the long-drive profile; on the real 2-min WID drive, radius 2.7 %
  off, the long-drive profile gives 0.37 / 0.48 x raw online smoothed / real time against 0.41 / 0.53 with
  the defaults, and 0.46 in paper mode against 0.40); plus, in
  quadrature, a random-walk floor so that a still vehicle is not infinitely certain: ``odom_noise_floor_m`` in m/sqrt(s) on x and y, ``odom_noise_floor_rad`` in rad/sqrt(s) on yaw; plus a yaw
  random walk with distance, ``odom_noise_yaw_rad_rtm`` rad/sqrt(m) (10 % of a yaw increment says nothing on a
  straight road, where a 1 % radius difference turns DR by 0.4 deg/m). Paper mode splits each fix interval's
  variance over its 100 Hz steps in proportion to their length, so that the chain of paper factors and the
  pre-integrated online factor are the same Gaussian to first order.
- GPS: ``gps_sigma_m`` (5 m, paper), or ``hdop * gps_uere_m`` when ``gps_uere_m > 0`` and the receiver reports
  HDOP. Dropped and counted: ``fix_quality == 0``, ``hdop > max_hdop``, non-finite, out of order; online, a fix
  farther than ``gate_sigma`` (Mahalanobis, prediction and fix covariances) from the prediction ("gate": its
  state is still added); batch, re-gated on the residuals of a first robust solve.
- Compass: ``heading_sigma_deg`` per heading node, Huber-robust; offset random walk ``heading_offset_rw_deg_rthz``.

Accuracy on the simulator's long drives with the long-drive profile (tests/python/test_fusion.py: car x5, 7.6
km, and the Husky loop x8, 2 km, 22-23 min each, seeds 1-4; GPS 1.5 m white + 3 m / 60 s wander per axis + 15-50 m
outliers): the paper batch graph 0.14-0.48 x raw GPS RMSE, max error 1.8-7.0 m (the oracle, perfect odometry
fitted to the fixes: 0.10-0.25); the online fixed-lag smoother 0.28-0.54 (0.5 missed on car-2 only: the whole
drive smoothed in the online graph gives 0.51 there), max 4.3-8.0 m, and real time 0.31-0.59, max 5.3-11 m,
much of their excess in the first minutes (the yaw from the first 100 m of wandering fixes); batch and online
differ by 1.0-1.7 m RMSE (README's lag sweep: 60 s 1.0-1.5 m at 1.3x the update time, 120 s 0.8-1.3 m at 2x;
no lag, the whole drive: 0.4-0.7 m).

Online (`OnlineFusion`): GTSAM's `IncrementalFixedLagSmoother` (iSAM2 with marginalisation), lag ``lag_s`` (30 s):
variables older than the lag are marginalised, so cost and memory per update stay bounded over a drive of any
length. iSAM2 relinearises on rotation only (translation enters the factors linearly). The smoother starts once
the vehicle has moved enough for its heading to be observable: a robust 2-D alignment of the buffered dead
reckoning to the buffered fixes gives the initial yaw, whatever the compass says. Until then a provisional
position-only filter is published (``sigma_yaw_rad = pi``). After ``gate_reset_s`` with every fix gated out the
smoother restarts from the buffer (counted as "reinit").

Batch Gauss-Newton (paper mode, calibration) is written out (`_gn`): GTSAM's GaussNewtonOptimizer is 20-50x slower
per iteration as soon as the graph holds a Python CustomFactor.

Configuration: every setting is a `FusionConfig` field ([fusion] of gateway.toml; config/gateway.example.toml
documents each). Odometry input is `pipeline.OdometryBatch` (any object with its attributes is converted).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import B, C, G, X

from . import speedcore
from .config import FusionConfig
from .pipeline import OdometryBatch

_DeadReckoning: Any
try:  # the re-integration of eq. 16 for calibration; numpy fallback while speedcore lacks it
    from .speedcore import DeadReckoning as _DeadReckoning
except ImportError:  # pragma: no cover - depends on the build of the extension
    _DeadReckoning = None

F64 = npt.NDArray[np.float64]

_TWO_PI = 2.0 * math.pi

_REJECT_REASONS = ("no_fix", "invalid", "hdop", "out_of_order", "no_odometry", "gate", "init_outlier")


def _wrap(a: Any) -> Any:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % _TWO_PI - math.pi


def _wrapf(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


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


# ================================================================================================ odometry track


class _OdomTrack:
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

    # views of the live samples (valid until the next append)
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
        return None if self._last is None else self._last[0]

    def append(self, batch: Any) -> None:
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

    def _consolidate(self) -> None:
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
        self._consolidate()
        i = int(np.searchsorted(self.t, t_keep - self.keep_s)) - 1
        if i > 0:
            self._lo += i

    def pose_at(self, t: float, max_extrapolation_s: float) -> tuple[F64, float]:
        """Interpolated (x, y, yaw_unwrapped, s_left, s_right) at ``t`` and how far it was extrapolated (s)."""
        self._consolidate()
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
        self._consolidate()
        p0, _ = self.pose_at(t0, max_extrapolation_s)
        p1, _ = self.pose_at(t1, max_extrapolation_s)
        i0 = int(np.searchsorted(self.t, t0, side="right"))
        i1 = int(np.searchsorted(self.t, t1, side="left"))
        sl = slice(i0, max(i0, i1))
        t = np.concatenate(([t0], self.t[sl], [t1]))
        cols = [np.concatenate(([p0[n]], col[sl], [p1[n]])) for n, col in enumerate((self.x, self.y, self.yaw, self.sl,
                                                                                       self.sr))]
        return t, cols[0], cols[1], cols[2], cols[3], cols[4]


# ================================================================================================ noise models


def _step_noise(t: F64, x: F64, y: F64, yaw: F64, cfg: FusionConfig, interval: npt.NDArray[np.int64] | None = None,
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


def _preintegrate(t: F64, x: F64, y: F64, yaw: F64, cfg: FusionConfig, frac: float | None = None,
                  yaw_rad_rtm: float | None = None) -> tuple[gtsam.Pose2, F64]:
    """Pre-integrate the DR steps of one interval into one Pose2 increment and its 3x3 covariance.

    The increment is ``Pose2.between`` of the end poses. With each step perturbed on the right,
    d_i = dbar_i Exp(e_i), the composite error is e = sum_i Ad(P_n^-1 P_i) e_i, so
    Sigma = sum_i Ad_i Sigma_i Ad_i^T (Pose2 adjoint [[R, (y, -x)], [0, 1]]).
    The step variances are those of `_step_noise` (its docstring); computed by `speedcore.preintegrate` (one
    call: this runs at every fix and every propagated pose).
    """
    (dx, dy, dth), cov = speedcore.preintegrate(t, x, y, yaw, *_noise_args(cfg, frac, yaw_rad_rtm))
    return gtsam.Pose2(dx, dy, dth), cov


def _robust(cfg: FusionConfig, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """``base`` with the configured M-estimator (``cfg.robust``) on its whitened residual norm."""
    if cfg.robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), base)
    if cfg.robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(2.3849), base)
    return base


def _gps_noise(cfg: FusionConfig, sigma_m: float) -> gtsam.noiseModel.Base:
    return _robust(cfg, gtsam.noiseModel.Isotropic.Sigma(2, sigma_m))


def _gps_sigma(cfg: FusionConfig, hdop: float | None) -> float:
    if cfg.gps_uere_m > 0 and hdop is not None and math.isfinite(hdop) and hdop > 0:
        return max(hdop * cfg.gps_uere_m, 0.1)
    return cfg.gps_sigma_m


def _bias_on(cfg: FusionConfig) -> bool:
    return bool(cfg.gps_wander_state) and cfg.gps_wander_m > 0


def _white_sigma(cfg: FusionConfig, total_m: float) -> float:
    """The white part of a fix's error when the wander is a state: total^2 = white^2 + wander^2 (at least 30 %
    of the total)."""
    if not _bias_on(cfg):
        return total_m
    w = cfg.gps_wander_m
    return math.sqrt(max(total_m**2 - w**2, (0.3 * total_m) ** 2))


def _gps_bias_error(z: F64) -> Callable[[gtsam.CustomFactor, gtsam.Values, list[F64] | None], F64]:
    """GPS factor with the wander state: error = t(X) + G - z; Jacobians [R 0] on the Pose2 (translation moves in
    the body frame), I on the Point2 bias."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[F64] | None) -> F64:
        keys = this.keys()
        p = values.atPose2(keys[0])
        b = values.atPoint2(keys[1])
        if jacobians is not None:
            c, s = math.cos(p.theta()), math.sin(p.theta())
            jacobians[0] = np.array([[c, -s, 0.0], [s, c, 0.0]])
            jacobians[1] = _H_I2
        return np.array([p.x() + b[0] - z[0], p.y() + b[1] - z[1]])

    return error


_H_I2 = np.eye(2)


def _gm_phi(cfg: FusionConfig, dt: float) -> float:
    return math.exp(-max(dt, 0.0) / cfg.gps_wander_tau_s)


def _gm_factor(cfg: FusionConfig, k0: int, k1: int, dt: float) -> gtsam.CustomFactor:
    """First-order Gauss-Markov transition of the GPS wander: G1 = phi G0 + w, phi = exp(-dt / tau),
    var(w) = wander^2 (1 - phi^2) per axis (the exact discretisation: stationary with std gps_wander_m)."""
    phi = _gm_phi(cfg, dt)
    sigma = cfg.gps_wander_m * math.sqrt(max(1.0 - phi * phi, 1e-9))
    h0 = -phi * np.eye(2)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[F64] | None) -> F64:
        keys = this.keys()
        if jacobians is not None:
            jacobians[0] = h0
            jacobians[1] = _H_I2
        return values.atPoint2(keys[1]) - phi * values.atPoint2(keys[0])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2, sigma), [G(k0), G(k1)], error)


def _bias_prior(cfg: FusionConfig, k: int, mean: F64 | None = None, sigma: float | None = None) -> gtsam.NonlinearFactor:
    s = cfg.gps_wander_m if sigma is None else sigma
    m = np.zeros(2) if mean is None else mean
    return gtsam.PriorFactorPoint2(G(k), m, gtsam.noiseModel.Isotropic.Sigma(2, s))


def _gps_factor(cfg: FusionConfig, key: int, st: Any) -> gtsam.NonlinearFactor:
    """The GPS factor of a state: position (white GPS) or position + wander (`_bias_on`)."""
    if _bias_on(cfg):
        return gtsam.CustomFactor(_gps_noise(cfg, _white_sigma(cfg, st.gps_sigma)), [key, G(st.gnode)],
                                  _gps_bias_error(st.gps))
    return gtsam.PoseTranslationPrior2D(key, st.gps, _gps_noise(cfg, st.gps_sigma))


def _unwrapped_yaw(est: F64, pred: gtsam.Pose2) -> float:
    """The predicted yaw continued from the previous estimate's (a merged state holds yaw unwrapped)."""
    return float(est[2] + _wrapf(pred.theta() - float(est[2])))


def _add_to_tangent(theta: float) -> F64:
    """d(tangent)/d(additive) for a Pose2 held as a vector (x, y, theta): blockdiag(R(theta)^T, 1)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


# merged online state (`_MERGED_DIM`): x, y, theta, g_east, g_north, yaw drift per metre (rad/m), yaw drift per
# second (rad/s), compass offset (rad)
_MERGED_DIM = 8
# the wander components of the merged states without the wander state: a prior of 1 mm at zero and a random walk
# of 1 mm/sqrt(s), so that they stay at zero (an exact constraint would ill-condition iSAM2)
_PINNED_M = 1e-3


def _merged_between_factor(cfg: FusionConfig, ka: int, kb: int, inc: gtsam.Pose2, inc_cov: F64,
                           dt: float, dist_m: float) -> gtsam.CustomFactor:
    """Online odometry on merged states (a Vector8 per fix: x, y, theta, the GPS wander g_east, g_north, the
    odometry's yaw drift c_d per metre driven and c_t per second, and the compass offset b; everything rides on
    the pose, so the online graph stays one chain). The increment's yaw is corrected by the drift,
    inc_c = inc * (0, 0, -c_d D - c_t dt) (D the signed distance of the interval): an uncalibrated difference of
    the wheel radii turns eq. 16's yaw in proportion to the distance, a difference of the gyro biases in
    proportion to time. Error = (Log(inc_c^-1 (P_a^-1 P_b)), g_b - phi g_a, c_b - c_a, b_b - b_a), covariance
    blockdiag(inc_cov, var(w) I (`_gm_factor`), random walks of the drifts and of the compass offset). Without
    the wander state (`_bias_on` false) the wander components stay pinned at zero (phi 1, var(w) ``_PINNED_M``
    squared per second)."""
    if _bias_on(cfg):
        phi = _gm_phi(cfg, dt)
        var_w = cfg.gps_wander_m**2 * max(1.0 - phi * phi, 1e-9)
    else:
        phi, var_w = 1.0, _PINNED_M**2 * max(dt, 1e-3)
    cov = np.zeros((_MERGED_DIM, _MERGED_DIM))
    cov[:3, :3] = inc_cov
    cov[3, 3] = cov[4, 4] = var_w
    # (floors: standing still, the drifts are not observable, and a near-exact constraint ill-conditions iSAM2)
    cov[5, 5] = cfg.yaw_drift_rw_rad_m_rtm**2 * (abs(dist_m) + 1.0) + 1e-10
    cov[6, 6] = cfg.gyro_drift_rw_rad_s_rts**2 * (max(dt, 0.0) + 0.1) + 1e-10
    cov[7, 7] = math.radians(cfg.heading_offset_rw_deg_rthz) ** 2 * max(dt, 1e-3)  # as `_offset_rw_noise`

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[F64] | None) -> F64:
        keys = this.keys()
        va, vb = values.atVector(keys[0]), values.atVector(keys[1])
        pa = gtsam.Pose2(float(va[0]), float(va[1]), float(va[2]))
        pb = gtsam.Pose2(float(vb[0]), float(vb[1]), float(vb[2]))
        inc_c = gtsam.Pose2(inc.x(), inc.y(), inc.theta() - float(va[5]) * dist_m - float(va[6]) * dt)
        rest = np.array([vb[3] - phi * va[3], vb[4] - phi * va[4], vb[5] - va[5], vb[6] - va[6], vb[7] - va[7]])
        if jacobians is None:
            return np.concatenate((gtsam.Pose2.Logmap(inc_c.between(pa.between(pb))), rest))
        h1 = np.zeros((3, 3), order="F")
        h2 = np.zeros((3, 3), order="F")
        hm = np.zeros((3, 3), order="F")
        hh = np.zeros((3, 3), order="F")
        hl = np.zeros((3, 3), order="F")
        h = pa.between(pb, h1, h2)
        e_pose = inc_c.between(h, hm, hh)
        e3 = np.asarray(gtsam.Pose2.Logmap(e_pose, hl))
        lh = hl @ hh
        lm = (hl @ hm)[:, 2]  # d error / d (yaw of inc_c)
        ja = np.zeros((_MERGED_DIM, _MERGED_DIM))
        jb = np.zeros((_MERGED_DIM, _MERGED_DIM))
        ja[:3, :3] = lh @ h1 @ _add_to_tangent(float(va[2]))
        jb[:3, :3] = lh @ h2 @ _add_to_tangent(float(vb[2]))
        ja[:3, 5] = -dist_m * lm
        ja[:3, 6] = -dt * lm
        ja[3, 3] = ja[4, 4] = -phi
        ja[5, 5] = ja[6, 6] = ja[7, 7] = -1.0
        jb[3, 3] = jb[4, 4] = jb[5, 5] = jb[6, 6] = jb[7, 7] = 1.0
        jacobians[0] = ja
        jacobians[1] = jb
        return np.concatenate((e3, rest))

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov), [ka, kb], error)


def _drift_corrected(inc: gtsam.Pose2, drift: F64, dt: float, dist_m: float) -> gtsam.Pose2:
    """The increment with its yaw corrected by the drift estimate (rad/m, rad/s)."""
    return gtsam.Pose2(inc.x(), inc.y(), inc.theta() - float(drift[0]) * dist_m - float(drift[1]) * dt)


def _interval_distance(a: _State, b: _State) -> float:
    """Signed distance driven between two states (mean of the wheel distances, eq. 16)."""
    return 0.5 * float((b.dr[3] - a.dr[3]) + (b.dr[4] - a.dr[4]))


_H_MERGED_GPS = np.zeros((2, _MERGED_DIM))
_H_MERGED_GPS[0, 0] = _H_MERGED_GPS[0, 3] = _H_MERGED_GPS[1, 1] = _H_MERGED_GPS[1, 4] = 1.0
_H_MERGED_HEADING = np.zeros((1, _MERGED_DIM))
_H_MERGED_HEADING[0, 2] = _H_MERGED_HEADING[0, 7] = 1.0


def _merged_linear_factor(key: int, h: F64, z: F64, sigma: float,
                          noise: Callable[[gtsam.noiseModel.Base], gtsam.noiseModel.Base]) -> gtsam.NonlinearFactor:
    """A measurement ``z = h v + white(sigma)`` that is linear in a merged state ``v`` (the GPS and compass
    factors), as a C++ factor: `gtsam.PriorFactorVector` on the whole state with the square root information
    ``h / sigma`` padded to 8 rows of zeros (a Gaussian model need not be full rank), robust through ``noise``.
    Its error is ``(h v - z) / sigma`` like the CustomFactor it replaces, but no Python runs when iSAM2
    linearises it: a CustomFactor receives a copy of all the window's values at each evaluation, which made the
    update time grow with the lag (p50 4 ms at a 300 s lag)."""
    r = np.zeros((_MERGED_DIM, _MERGED_DIM))
    r[: len(h)] = h / sigma
    # a mean m with h m = z: h's rows pick distinct components, the first of which carries z
    mean = np.zeros(_MERGED_DIM)
    for row, zi in zip(h, z, strict=True):
        mean[int(np.flatnonzero(row)[0])] = zi
    return gtsam.PriorFactorVector(key, mean, noise(gtsam.noiseModel.Gaussian.SqrtInformation(r)))


def _merged_gps_factor(cfg: FusionConfig, key: int, st: Any) -> gtsam.NonlinearFactor:
    """GPS on a merged state: error = ((x, y) + g - z) / sigma_white, robust (`_merged_linear_factor`)."""
    return _merged_linear_factor(key, _H_MERGED_GPS, st.gps, _white_sigma(cfg, st.gps_sigma),
                                 lambda base: _robust(cfg, base))


def _merged_heading_factor(cfg: FusionConfig, key: int, z: float, yaw_plus_offset: float) -> gtsam.NonlinearFactor:
    """`_heading_error` on a merged state, whose compass offset is its last component: error theta + b - z.
    The compass yaw ``z`` (any wrap) is unwrapped to the branch nearest ``yaw_plus_offset`` (the current
    theta + b; both components are continuous, never wrapped), which makes the factor linear
    (`_merged_linear_factor`). A factor on one state: the offset's random walk is in `_merged_between_factor`,
    so the graph stays a chain and nothing is counted twice (the old online form gave each new offset a prior
    from the previous offset's marginal while that one stayed tied to its pose: GPS yaw information came back
    as compass information)."""
    z_unwrapped = yaw_plus_offset + _wrapf(z - yaw_plus_offset)
    return _merged_linear_factor(key, _H_MERGED_HEADING, np.array([z_unwrapped]), math.radians(cfg.heading_sigma_deg),
                                 _huber)


def _heading_error(z: float) -> Callable[[gtsam.CustomFactor, gtsam.Values, list[F64] | None], F64]:
    """Compass factor error wrap(theta_X + b - z); Jacobians [0 0 1] on the Pose2 and [1] on the Rot2 offset."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[F64] | None) -> F64:
        keys = this.keys()
        d = values.atPose2(keys[0]).theta() + values.atRot2(keys[1]).theta() - z
        if jacobians is not None:
            jacobians[0] = _H_POSE_THETA
            jacobians[1] = _H_ONE
        return np.array([_wrapf(d)])

    return error


_H_POSE_THETA = np.array([[0.0, 0.0, 1.0]])
_H_ONE = np.array([[1.0]])


def _huber(base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), base)


def _heading_noise(cfg: FusionConfig) -> gtsam.noiseModel.Base:
    """Compass noise: ``heading_sigma_deg``, Huber-robust whatever ``cfg.robust`` says."""
    return _huber(gtsam.noiseModel.Isotropic.Sigma(1, math.radians(cfg.heading_sigma_deg)))


def _offset_rw_noise(cfg: FusionConfig, dt: float) -> gtsam.noiseModel.Base:
    sigma = math.radians(cfg.heading_offset_rw_deg_rthz) * math.sqrt(max(dt, 1e-3))
    return gtsam.noiseModel.Isotropic.Sigma(1, sigma)


def _body_to_world_cov(theta: float, cov: F64) -> F64:
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, -s], [s, c]])
    return r @ cov[:2, :2] @ r.T


def _propagate_cov(cov: F64, inc: gtsam.Pose2, inc_cov: F64) -> F64:
    """Covariance of X_k * inc (body frame) given that of X_k and of the increment."""
    a = inc.inverse().AdjointMap()
    return a @ cov @ a.T + inc_cov


# ================================================================================================ alignment


def _align_2d(p: F64, g: F64, w0: F64 | None = None, iterations: int = 10) -> tuple[float, F64, float, F64, float]:
    """Robust 2-D rigid alignment g ~ R p + t (iteratively reweighted Kabsch, Huber weights, hard rejection).

    Returns (theta, t, residual scale, weights, rotation sigma).
    """
    w = np.ones(len(p)) if w0 is None else w0.copy()
    theta, tr, scale = 0.0, np.zeros(2), 1.0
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
        tr = cg - rot @ cp
        r = np.linalg.norm(g - (p @ rot.T + tr), axis=1)
        scale = max(1.4826 * float(np.median(r[w > 0])) if (w > 0).any() else 1.0, 0.5)
        w = np.where(r > 5.0 * scale, 0.0, np.minimum(1.0, 1.5 * scale / np.maximum(r, 1e-9)))
    sw = max(w.sum(), 1e-9)
    cp = (w[:, None] * p).sum(0) / sw
    spread = float((w * ((p - cp) ** 2).sum(1)).sum())
    sigma_rot = max(scale, 1.0) / math.sqrt(max(spread, 1e-9))
    return theta, tr, scale, w, sigma_rot


def _circmean(a: F64) -> float:
    return math.atan2(float(np.mean(np.sin(a))), float(np.mean(np.cos(a))))


# ================================================================================================ online fusion


@dataclass
class _State:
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
    gnode: int = 0  # the key index of this state's GPS wander variable G(j) in the batch graphs (`_bias_on`)
    gnode_t: float = 0.0  # and its time


def _increment(st: _State) -> tuple[gtsam.Pose2, F64]:
    assert st.inc is not None and st.inc_cov is not None
    return st.inc, st.inc_cov


def _heading_of(st: _State) -> float:
    assert st.heading is not None
    return st.heading


def _node(st: _State) -> int:
    assert st.node is not None
    return st.node


def _est(st: _State) -> F64:
    assert st.est is not None
    return st.est


def _pose(a: F64) -> gtsam.Pose2:
    return gtsam.Pose2(float(a[0]), float(a[1]), float(a[2]))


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
        self.history: list[_State] = []
        self._smooth_ptr = 0
        self._smoother_t0 = -math.inf
        self._odom = _OdomTrack(self.track_width_m, keep_s=None if keep_history else 5.0)
        self._heading_t: list[float] = []
        self._heading_yaw: list[float] = []
        self._last_heading: float | None = None
        self._origin: F64 | None = None
        self._states: deque[_State] = deque()  # recent states (init buffer)
        self._last: _State | None = None
        self._k = 0
        self._node = 0
        self._last_node: _State | None = None
        self._smoother: Any = None
        self._est: F64 | None = None  # latest state estimate (local x, y, yaw)
        self._cov: F64 | None = None  # its body-frame covariance
        self._est_state: _State | None = None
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
            "rejected": {r: 0 for r in _REJECT_REASONS},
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
        if len(self._odom._chunks) > 200 and not self.keep_history and self._odom.t_last is not None:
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
        state = self._new_state(t, gps, _gps_sigma(self.cfg, hdop))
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

    def _set_status(self, st: _State, status: str) -> None:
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

    def _new_state(self, t: float, gps: F64, sigma: float) -> _State:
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
            inc, inc_cov = _preintegrate(ts, xs, ys, yaws, self.cfg, self._odom_frac)
            if lag > mx:  # odometry stale: inflate (the vehicle may have moved at up to ~30 m/s)
                gap = lag - mx
                inc_cov = inc_cov + np.diag([(30.0 * gap) ** 2, (30.0 * gap) ** 2, (1.0 * gap) ** 2])
            if self.keep_history:
                seg = (ts, xs, ys, yaws, sls, srs)
        state = _State(self._k, t, dr, inc, inc_cov, gps, sigma, "pending", seg=seg, gnode=self._k, gnode_t=t)
        self._k += 1
        self._heading_node(state)
        self._states.append(state)
        self._last = state
        if self.keep_history:
            self.history.append(state)
        self.counts["states"] += 1
        return state

    def _heading_node(self, state: _State) -> None:
        """Aggregate the compass samples since the previous node into one yaw at ``state.t`` (eq.-16 yaw removed)."""
        if not self._heading_t:
            return
        last = self._last_node
        if last is not None and state.t - last.t < self.cfg.heading_dt_s:
            return
        ht = np.asarray(self._heading_t)
        hy = np.asarray(self._heading_yaw)
        self._odom._consolidate()
        ok = (ht >= self._odom.t[0]) & (ht <= state.t)
        later = ht > state.t
        self.counts["heading_dropped"] += int((~ok & ~later).sum())
        keep_t, keep_y = ht[later].tolist(), hy[later].tolist()
        self._heading_t, self._heading_yaw = keep_t, keep_y
        if not ok.any():
            return
        ts = self._odom.t
        dr_yaw = np.interp(ht[ok], ts, self._odom.yaw)
        resid = _wrap(hy[ok] - dr_yaw)
        state.heading = float(state.dr[2] + _circmean(resid))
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

    def _provisional(self, state: _State) -> FusedPose:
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
        return FusedPose(state.t, float(pos[0] + origin[0]), float(pos[1] + origin[1]), _wrapf(yaw), sig, sig,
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
        theta, tr, _, w, sigma_rot = _align_2d(p, g)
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
        # factors are linear (`_merged_linear_factor`), so the compass offset needs none either. Theta at 0.1 rad:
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
        offsets = np.array([_wrapf(_heading_of(st) - _est(st)[2]) for st in nodes])
        b0 = _circmean(offsets) if len(nodes) else 0.0
        self._heading_seen = bool(nodes)
        prev_st = first
        for st in states:
            est = _est(st)
            values.insert(X(st.k), np.concatenate((est, np.zeros(4), [b0])))
            stamps[X(st.k)] = st.t
            if st is first:
                # position and yaw from the alignment; the wander's stationary prior (pinned at zero without the
                # wander state); the drift priors; the compass offset weak around the buffer's mean (the buffer's
                # compass factors follow), or unknown without a compass so far
                g_sigma = cfg.gps_wander_m if _bias_on(cfg) else _PINNED_M
                sig = np.array([2.0 * cfg.gps_sigma_m, 2.0 * cfg.gps_sigma_m, max(3.0 * sigma_rot, 0.05), g_sigma,
                                g_sigma, cfg.yaw_drift_prior_rad_m, cfg.gyro_drift_prior_rad_s,
                                0.5 if nodes else math.pi])
                graph.add(gtsam.PriorFactorVector(X(st.k), np.concatenate((est, np.zeros(4), [b0])),
                                                  gtsam.noiseModel.Diagonal.Sigmas(sig)))
            else:
                inc, inc_cov = _increment(st)
                graph.add(_merged_between_factor(cfg, X(prev_st.k), X(st.k), inc, inc_cov, st.t - prev_st.t,
                                                 _interval_distance(prev_st, st)))
            prev_st = st
            if st.status == "used":
                graph.add(_merged_gps_factor(cfg, X(st.k), st))
                self._set_status(st, "used")
                self._last_accept_t = st.t
            elif st.status == "init_outlier":
                self._set_status(st, "init_outlier")
            if st.heading is not None and st.node is not None:
                graph.add(_merged_heading_factor(cfg, X(st.k), st.heading, est[2] + b0))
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

    def _after_update(self, st: _State) -> None:
        sm = self._smoother
        v = np.asarray(sm.calculateEstimateVector(X(st.k)), dtype=np.float64)
        self._est = v[:3].copy()
        self._bias = v[3:5].copy()
        self._drift = v[5:7].copy()
        self._offset_state = float(v[7])
        if self._heading_seen:
            self._offset = _wrapf(float(v[7]))
        t = _add_to_tangent(float(v[2]))  # the pose covariance in the body frame, as Pose2 marginals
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

    def _online_update(self, st: _State) -> None:
        cfg = self.cfg
        prev = self._est_state
        assert prev is not None and self._est is not None and self._cov is not None
        inc, inc_cov = _increment(st)
        dist = _interval_distance(prev, st)
        pred = _pose(self._est).compose(_drift_corrected(inc, self._drift, st.t - prev.t, dist))
        pred_cov = _propagate_cov(self._cov, inc, inc_cov)
        b_pred = _gm_phi(cfg, st.t - prev.t) * self._bias if _bias_on(cfg) else np.zeros(2)
        r = st.gps - np.array([pred.x(), pred.y()]) - b_pred
        s = _body_to_world_cov(pred.theta(), pred_cov) + np.eye(2) * st.gps_sigma**2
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
        graph.add(_merged_between_factor(cfg, X(prev.k), X(st.k), inc, inc_cov, st.t - prev.t, dist))
        yaw_pred = _unwrapped_yaw(self._est, pred)
        b_init = self._offset_state
        if st.heading is not None and not self._heading_seen:  # the first compass sample: start there
            b_init = _wrapf(st.heading - yaw_pred)
        values.insert(X(st.k), np.array([pred.x(), pred.y(), yaw_pred, *b_pred, *self._drift, b_init]))
        if accept:
            graph.add(_merged_gps_factor(cfg, X(st.k), st))
            self._set_status(st, "used")
            self._last_accept_t = st.t
            self._gated_run = 0
        else:
            self._set_status(st, "gate")
        if self.keep_history and self.backend == "fixed_lag":
            self._read_smoothed(st.t - cfg.lag_s)  # the states this update will marginalise
        if st.heading is not None and st.node is not None:
            graph.add(_merged_heading_factor(cfg, X(st.k), st.heading, yaw_pred + b_init))
            self._heading_seen = True
        self._update(graph, values, stamps)
        self._after_update(st)

    def _reinit(self, st: _State) -> None:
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

    def _publish(self, st: _State | None) -> FusedPose | None:
        if st is None or self._est is None or self._origin is None:
            return None
        if st is not self._est_state:
            return self.pose_at(st.t)
        est, cov = self._est, self._cov
        assert cov is not None
        wc = _body_to_world_cov(float(est[2]), cov)
        return FusedPose(st.t, float(est[0] + self._origin[0]), float(est[1] + self._origin[1]),
                         _wrapf(float(est[2])), math.sqrt(max(wc[0, 0], 0.0)), math.sqrt(max(wc[1, 1], 0.0)),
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
            return FusedPose(t, float(pos[0] + self._origin[0]), float(pos[1] + self._origin[1]), _wrapf(yaw), sig,
                             sig, math.pi)
        st = self._est_state
        mx = self.cfg.max_extrapolation_s
        if abs(t - st.t) < 1e-9:
            return self._publish(st)
        ts, xs, ys, yaws, _, _ = self._odom.segment(min(st.t, t), max(st.t, t), mx)
        end = 0 if t > st.t else -1  # the state's own DR pose (it may have been extrapolated)
        xs[end], ys[end], yaws[end] = st.dr[0], st.dr[1], st.dr[2]
        inc, inc_cov = _preintegrate(ts, xs, ys, yaws, self.cfg, self._odom_frac)
        if t < st.t:
            inc = inc.inverse()
        assert self._est is not None and self._cov is not None
        pose = _pose(self._est).compose(inc)
        cov = _propagate_cov(self._cov, inc, inc_cov)
        wc = _body_to_world_cov(pose.theta(), cov)
        return FusedPose(t, float(pose.x() + self._origin[0]), float(pose.y() + self._origin[1]), _wrapf(pose.theta()),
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


# ================================================================================================ offline (whole drive)


_ODOM_FIELDS = tuple(f.name for f in fields(OdometryBatch))


def _as_batch(odom: Any) -> OdometryBatch:
    """An `OdometryBatch` of float arrays from any object with its attributes (duck-typed input)."""
    return OdometryBatch(*(np.asarray(getattr(odom, f), dtype=np.float64) for f in _ODOM_FIELDS))


def _as_opt_array(a: Any, n: int) -> F64:
    if a is None:
        return np.full(n, np.nan)
    out = np.array([np.nan if v is None else v for v in a], dtype=np.float64) if not isinstance(a, np.ndarray) \
        else a.astype(np.float64)
    return out if len(out) == n else np.full(n, np.nan)


def _run_online(odom: OdometryBatch, gps_t: F64, gps_e: F64, gps_n: F64, gps_hdop: F64, gps_fix: F64 | None,
                heading_t: F64, heading_yaw: F64, cfg: FusionConfig, track_width_m: float, *,
                keep_history: bool = False, backend: str = "fixed_lag") -> tuple[OnlineFusion, list[FusedPose]]:
    """Replay a whole drive through `OnlineFusion` in time order: odometry up to (and including) the first
    sample at or after each fix, the compass samples up to the fix, then the fix."""
    fusion = OnlineFusion(cfg, track_width_m, keep_history=keep_history, backend=backend)
    order = np.argsort(gps_t, kind="stable")
    i_odom = 0
    i_head = 0
    h_order = np.argsort(heading_t, kind="stable")
    ht, hy = heading_t[h_order], heading_yaw[h_order]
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
        q = 1 if gps_fix is None or not np.isfinite(gps_fix[i]) else int(gps_fix[i])
        pose = fusion.add_gps(t, float(gps_e[i]), float(gps_n[i]), hd if math.isfinite(hd) else None, q)
        if pose is not None:
            published.append(pose)
    if i_odom < n_odom:
        fusion.add_odometry(odom.slice(i_odom, n_odom))
    fusion.finish()
    return fusion, published


def _prepare(odom: Any, gps_t: Any, gps_east_m: Any, gps_north_m: Any, gps_hdop: Any, heading_t: Any,
             heading_yaw_enu: Any, gps_fix: Any) -> tuple[OdometryBatch, F64, F64, F64, F64, F64 | None, F64, F64]:
    od = _as_batch(odom)
    gt = np.asarray(gps_t, dtype=np.float64)
    ge = np.asarray(gps_east_m, dtype=np.float64)
    gn = np.asarray(gps_north_m, dtype=np.float64)
    gh = _as_opt_array(gps_hdop, len(gt))
    gf = None if gps_fix is None else _as_opt_array(gps_fix, len(gt))
    ht = np.zeros(0) if heading_t is None else np.asarray(heading_t, dtype=np.float64)
    hy = np.zeros(0) if heading_yaw_enu is None else np.asarray(heading_yaw_enu, dtype=np.float64)
    return od, gt, ge, gn, gh, gf, ht, hy


def _gn(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 30,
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


def _heading_graph(states: Sequence[_State], cfg: FusionConfig, values: gtsam.Values,
                   key_of: Callable[[_State], int]) -> gtsam.NonlinearFactorGraph:
    """Compass factors and the random-walk chain of compass offsets for the whole drive."""
    graph = gtsam.NonlinearFactorGraph()
    prev: _State | None = None
    for st in states:
        if st.heading is None or st.node is None or st.est is None:
            continue
        b0 = _wrapf(st.heading - float(st.est[2]))
        values.insert(B(st.node), gtsam.Rot2(b0))
        if prev is None:
            graph.add(gtsam.PriorFactorRot2(B(st.node), gtsam.Rot2(b0), gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
        else:
            graph.add(gtsam.BetweenFactorRot2(B(_node(prev)), B(st.node), gtsam.Rot2(0.0),
                                              _offset_rw_noise(cfg, st.t - prev.t)))
        graph.add(gtsam.CustomFactor(_heading_noise(cfg), [key_of(st), B(st.node)], _heading_error(st.heading)))
        prev = st
    return graph


_CANDIDATE = ("used", "gate", "init_outlier")


def _gps_graph(states: Sequence[_State], cfg: FusionConfig, key_of: Callable[[_State], int],
               accepted: set[int]) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    for st in states:
        if st.k in accepted:
            graph.add(_gps_factor(cfg, key_of(st), st))
    return graph


def _bias_graph(states: Sequence[_State], cfg: FusionConfig, values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """The GPS wander states of the whole drive (when `_bias_on`): G(k) per fix state, a stationary prior on the
    first, Gauss-Markov transitions between successive ones."""
    graph = gtsam.NonlinearFactorGraph()
    if not _bias_on(cfg):
        return graph
    prev: _State | None = None
    for st in states:
        if prev is not None and st.gnode == prev.gnode:
            continue
        values.insert(G(st.gnode), np.zeros(2))
        graph.add(_bias_prior(cfg, st.gnode) if prev is None else _gm_factor(cfg, prev.gnode, st.gnode,
                                                                             st.gnode_t - prev.gnode_t))
        prev = st
    return graph


def _regate(states: Sequence[_State], result: gtsam.Values, cfg: FusionConfig,
            key_of: Callable[[_State], int]) -> set[int]:
    """Fixes whose residual after a robust solve is within ``gate_sigma`` GPS sigmas."""
    keep = set()
    for st in states:
        if st.status not in _CANDIDATE:
            continue
        p = result.atPose2(key_of(st))
        b = result.atPoint2(G(st.gnode)) if _bias_on(cfg) else np.zeros(2)
        r = math.hypot(st.gps[0] - p.x() - b[0], st.gps[1] - p.y() - b[1])
        if r <= cfg.gate_sigma * st.gps_sigma:
            keep.add(st.k)
    return keep


def _solve_gated(base: gtsam.NonlinearFactorGraph, values: gtsam.Values, states: Sequence[_State],
                 cfg: FusionConfig, key_of: Callable[[_State], int]) -> tuple[gtsam.Values, set[int]]:
    """Gauss-Newton with the online pass's accepted fixes, then re-gate every fix on the residuals and re-solve."""
    accepted = {st.k for st in states if st.status == "used"}
    result = values
    for _ in range(3):
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(base)
        graph.push_back(_gps_graph(states, cfg, key_of, accepted))
        result = _gn(graph, result)
        regated = _regate(states, result, cfg, key_of)
        if regated == accepted:
            break
        accepted = regated
    return result, accepted


def fuse_batch(odom: Any, gps_t: Any, gps_east_m: Any, gps_north_m: Any, gps_hdop: Any, heading_t: Any,
               heading_yaw_enu: Any, cfg: FusionConfig, track_width_m: float, *,
               gps_fix: Any = None) -> dict[str, Any]:
    """Paper mode: batch Gauss-Newton over the whole drive.

    One Pose2 state per odometry sample plus one inserted at each fix's timestamp (Fig. 5), BetweenFactorPose2
    per 100 Hz step, PoseTranslationPrior2D per accepted fix, compass factors with a random-walk offset. Initial
    values and the first gating come from an online pass; the fixes are then re-gated on the residuals of the
    robust batch solution. With ``cfg.calibrate`` the odometry is first re-integrated with the wheel radius scales
    and track width from `calibrate`.

    Returns arrays ``t, x_m, y_m, yaw_enu`` (UTM metres, ENU yaw) and ``is_fix`` (state at a fix), plus
    ``diagnostics`` (a dict) and, when calibrating, ``calibration`` (the dict of `calibrate`).
    """
    args = _prepare(odom, gps_t, gps_east_m, gps_north_m, gps_hdop, heading_t, heading_yaw_enu, gps_fix)
    calibration = None
    t_start = time.perf_counter()
    if cfg.calibrate:
        calibration = _calibrate(*args, cfg, track_width_m)
        if calibration["applied"]:
            args = (reintegrate(args[0], calibration), *args[1:])
            track_width_m = calibration["track_width_m"]
    fusion, _ = _run_online(*args, cfg, track_width_m, keep_history=True)
    states = fusion.history
    diag: dict[str, Any] = {"online_pass": fusion.diagnostics()}
    if not states or fusion._origin is None:
        return {"t": np.zeros(0), "x_m": np.zeros(0), "y_m": np.zeros(0), "yaw_enu": np.zeros(0),
                "is_fix": np.zeros(0, dtype=bool), "diagnostics": diag, "calibration": calibration}
    _fill_estimates(fusion)
    track = fusion._odom
    track._consolidate()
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
    t_all, x_all, y_all, yaw_all, is_rec, rec_idx = (a[order] for a in (t_all, x_all, y_all, yaw_all, is_rec,
                                                                         rec_idx))
    n = len(t_all)
    node_of_rec = np.empty(len(states), dtype=np.int64)
    node_of_rec[rec_idx[is_rec]] = np.flatnonzero(is_rec)
    # --- per-step variances: each fix interval's variance split over its steps (see module docstring)
    group = np.cumsum(is_rec)[:-1]  # steps after the g-th record belong to interval g
    _, var = _step_noise(t_all, x_all, y_all, yaw_all, cfg, group)
    # --- initial values: from the preceding (or, before the first, the following) fix state's estimate
    anchor = np.maximum.accumulate(np.where(is_rec, np.arange(n), -1))
    first_rec = int(np.flatnonzero(is_rec)[0])
    anchor[anchor < 0] = first_rec
    values = gtsam.Values()
    dr_poses = [gtsam.Pose2(float(x_all[i]), float(y_all[i]), float(yaw_all[i])) for i in range(n)]
    est_of_node: dict[int, gtsam.Pose2] = {}
    for r, st in enumerate(states):
        est_of_node[int(node_of_rec[r])] = _pose(_est(st))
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
    base.add(gtsam.PriorFactorPose2(X(int(node_of_rec[0])), _pose(_est(states[0])),
                                    gtsam.noiseModel.Diagonal.Sigmas(np.array([100.0, 100.0, math.pi]))))
    rec_pos = {st.k: r for r, st in enumerate(states)}

    def key_of(st: _State) -> int:
        return int(X(int(node_of_rec[rec_pos[st.k]])))

    base.push_back(_heading_graph(states, cfg, values, key_of))
    base.push_back(_bias_graph(states, cfg, values))
    result, accepted = _solve_gated(base, values, states, cfg, key_of)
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
    return {"t": t_all, "x_m": xs + fusion._origin[0], "y_m": ys + fusion._origin[1], "yaw_enu": _wrap(yaws),
            "is_fix": is_rec, "diagnostics": diag, "calibration": calibration}


def _fill_estimates(fusion: OnlineFusion) -> None:
    """Give every state an initial estimate: states estimated by the provisional filter (before the smoother
    started) get the aligned dead reckoning, and those without one the DR composed on the previous estimate."""
    align = fusion.init_alignment
    prev: _State | None = None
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


def fuse_online(odom: Any, gps_t: Any, gps_east_m: Any, gps_north_m: Any, gps_hdop: Any, heading_t: Any,
                heading_yaw_enu: Any, cfg: FusionConfig, track_width_m: float, *,
                gps_fix: Any = None) -> dict[str, Any]:
    """Online mode offline: replay the drive through `OnlineFusion`.

    Returns arrays ``t, x_m, y_m, yaw_enu``: the fixed-lag smoother's estimate of each fix state when it left
    the ``lag_s`` window (so using up to ``lag_s`` of later data; ``smoothed`` is False for the few states the
    smoother never held, e.g. parked before the heading became observable, which keep their real-time value);
    ``published_t, published_x_m, published_y_m, published_yaw_enu, published_sigma_x_m, published_sigma_y_m,
    published_sigma_yaw_rad``: the poses published in real time at each fix, as the daemon would (filtered: data
    up to the fix only); ``diagnostics`` and ``calibration``. With ``cfg.calibrate`` the odometry is first re-integrated with the calibration of the whole
    drive (`calibrate`)."""
    args = _prepare(odom, gps_t, gps_east_m, gps_north_m, gps_hdop, heading_t, heading_yaw_enu, gps_fix)
    calibration = None
    if cfg.calibrate:
        calibration = _calibrate(*args, cfg, track_width_m)
        if calibration["applied"]:
            args = (reintegrate(args[0], calibration), *args[1:])
            track_width_m = calibration["track_width_m"]
    fusion, published = _run_online(*args, cfg, track_width_m, keep_history=True)
    out: dict[str, Any] = {}
    # the fixed-lag smoothed estimate of every fix state (what the smoother held when it left the window)
    hist = [st for st in fusion.history if st.smoothed is not None or st.est is not None]
    origin = fusion._origin if fusion._origin is not None else np.zeros(2)
    best = [st.smoothed if st.smoothed is not None else _est(st) for st in hist]
    out["t"] = np.array([st.t for st in hist])
    out["x_m"] = np.array([p[0] + origin[0] for p in best])
    out["y_m"] = np.array([p[1] + origin[1] for p in best])
    out["yaw_enu"] = _wrap(np.array([p[2] for p in best]))
    out["smoothed"] = np.array([st.smoothed is not None for st in hist])
    # the poses published in real time, as the daemon would
    for f in ("t", "x_m", "y_m", "yaw_enu", "sigma_x_m", "sigma_y_m", "sigma_yaw_rad"):
        out[f"published_{f}"] = np.array([getattr(p, f) for p in published])
    out["diagnostics"] = fusion.diagnostics() | {"mode": "online"}
    out["calibration"] = calibration
    return out


def fuse(odom: Any, gps_t: Any, gps_east_m: Any, gps_north_m: Any, gps_hdop: Any, heading_t: Any,
         heading_yaw_enu: Any, cfg: FusionConfig, track_width_m: float, *, gps_fix: Any = None) -> dict[str, Any]:
    """`fuse_batch` when ``cfg.mode == "paper"``, else `fuse_online`."""
    f = fuse_batch if cfg.mode == "paper" else fuse_online
    return f(odom, gps_t, gps_east_m, gps_north_m, gps_hdop, heading_t, heading_yaw_enu, cfg, track_width_m,
             gps_fix=gps_fix)


# ================================================================================================ calibration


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


def reintegrate(odom: Any, calibration: dict[str, Any]) -> OdometryBatch:
    """Dead reckoning (eq. 16) re-integrated from the cumulative wheel distances with the calibration's radius
    scales and track width, starting at the first pose of ``odom``."""
    od = _as_batch(odom)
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


def _calib_between_error(meas: gtsam.Pose2, jac: F64, c0: F64) -> Callable[..., F64]:
    """Odometry factor with calibration: error = Log((meas * Exp(J (c - c0)))^-1 * X_a^-1 X_b)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[F64] | None) -> F64:
        keys = this.keys()
        xa, xb = values.atPose2(keys[0]), values.atPose2(keys[1])
        dc = values.atVector(keys[2]) - c0
        if jacobians is None:
            m = meas.compose(gtsam.Pose2.Expmap(jac @ dc))
            return np.asarray(gtsam.Pose2.Logmap(m.between(xa.between(xb))))
        he = np.zeros((3, 3), order="F")
        h1 = np.zeros((3, 3), order="F")
        h2 = np.zeros((3, 3), order="F")
        hm = np.zeros((3, 3), order="F")
        hh = np.zeros((3, 3), order="F")
        hl = np.zeros((3, 3), order="F")
        m = meas.compose(gtsam.Pose2.Expmap(jac @ dc, he))
        h = xa.between(xb, h1, h2)
        e_pose = m.between(h, hm, hh)
        e = np.asarray(gtsam.Pose2.Logmap(e_pose, hl))
        lh = hl @ hh
        jacobians[0] = lh @ h1
        jacobians[1] = lh @ h2
        jacobians[2] = hl @ hm @ he @ jac
        return e

    return error


def calibrate(odom: Any, gps_t: Any, gps_east_m: Any, gps_north_m: Any, gps_hdop: Any, heading_t: Any,
              heading_yaw_enu: Any, track_width_m: float, cfg: FusionConfig | None = None, *,
              gps_fix: Any = None) -> dict[str, Any]:
    """Estimate each wheel's rolling-radius scale and the track width from GPS over the drive.

    A GPS-rate graph with one extra `gtsam.Vector3` variable ``C = (k_left, k_right, b)``: each odometry factor's
    measured increment is the pre-integrated DR increment corrected to first order in ``C`` (the Jacobian of the
    eq. 16 re-integration of the wheel distances over that interval, by central differences), solved by
    Gauss-Newton with robust GPS factors and re-gating, twice (re-linearising the increments at the estimate).

    The scales multiply the radii that produced ``odom`` (new ``radius_scale`` = old x returned scale). Returns
    ``radius_scale_left, radius_scale_right, track_width_m`` with their 1-sigma (``sigma_*``), ``distance_m``,
    ``fixes_used``, ``reliable`` (sigmas small enough to apply: 0.5 % on the radii, 3 % on the track) and
    ``applied`` (reliable and ``cfg.calibrate``; what `fuse_batch` / `fuse_online` then do).
    """
    cfg = cfg if cfg is not None else FusionConfig()
    args = _prepare(odom, gps_t, gps_east_m, gps_north_m, gps_hdop, heading_t, heading_yaw_enu, gps_fix)
    return _calibrate(*args, cfg, track_width_m)


def _coarse_calibration(od: OdometryBatch, gt: F64, ge: F64, gn: F64, gf: F64 | None, b_nom: float,
                        baseline_s: float = 5.0) -> dict[str, Any]:
    """A first, linear estimate of the calibration from GPS course and displacement (no initial values needed).

    With true wheel distances k_l m_l, k_r m_r and measured m_l, m_r integrated by eq. 16 with track b_nom, the
    true heading is theta = (k b_nom / b) theta_dr + ((k_r - k_l) / b) s_dr (k the mean scale, s_dr the DR
    distance). So the change of (GPS course - DR course) over a baseline is c dtheta_dr + a ds_dr with
    c = k b_nom / b - 1 and a = (k_r - k_l) / b: a robust linear regression on many baselines. The mean scale k is
    the median ratio of GPS to DR displacement over the same baselines.
    """
    track = _OdomTrack(b_nom, keep_s=None)
    track.append(od)
    track._consolidate()
    ok = np.isfinite(ge) & np.isfinite(gn) & (gt >= track.t[0]) & (gt <= track.t[-1])
    if gf is not None:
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
    phi = _wrap(np.arctan2(gn_d, ge_d) - np.arctan2(dn_d, de_d))
    idx = np.flatnonzero(good)
    if len(idx) < 30:
        return out
    # baselines: each good course sample paired with the one baseline_s later
    j = np.searchsorted(t[idx], t[idx] + baseline_s)
    have = j < len(idx)
    i0, i1 = idx[have], idx[j[have]]
    if len(i0) < 20:
        return out
    y = _wrap(phi[i1] - phi[i0])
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


def _calibrate(od: OdometryBatch, gt: F64, ge: F64, gn: F64, gh: F64, gf: F64 | None, ht: F64, hy: F64,
               cfg: FusionConfig, track_width_m: float) -> dict[str, Any]:
    """Coarse linear estimate, re-integration with it, then the graph refinement on the re-integrated odometry."""
    t_start = time.perf_counter()
    coarse = _coarse_calibration(od, gt, ge, gn, gf, float(track_width_m))
    od1 = reintegrate(od, coarse) if coarse["ok"] else od
    fine = _calibrate_graph(od1, gt, ge, gn, gh, gf, ht, hy, cfg, coarse["track_width_m"])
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


def _calibrate_graph(od: OdometryBatch, gt: F64, ge: F64, gn: F64, gh: F64, gf: F64 | None, ht: F64, hy: F64,
                     cfg: FusionConfig, track_width_m: float) -> dict[str, Any]:
    t_start = time.perf_counter()
    b_nom = float(track_width_m)
    fusion, _ = _run_online(od, gt, ge, gn, gh, gf, ht, hy, cfg, b_nom, keep_history=True)
    states = fusion.history
    base_out: dict[str, Any] = {"radius_scale_left": 1.0, "radius_scale_right": 1.0, "track_width_m": b_nom,
                                "sigma_radius_scale_left": math.inf, "sigma_radius_scale_right": math.inf,
                                "sigma_track_width_m": math.inf, "reliable": False, "applied": False}
    if len(states) < 20 or fusion._origin is None:
        return base_out | {"reason": "too few fixes"}
    _fill_estimates(fusion)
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
            values.insert(X(st.k), _pose(_est(st)) if result is None else result.atPose2(X(st.k)))
        values.insert(C(0), estimate.copy() if result is None else result.atVector(C(0)))
        c0 = estimate.copy()
        base.add(gtsam.PriorFactorVector(C(0), nominal, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([0.1, 0.1, 0.2 * b_nom]))))
        base.add(gtsam.PriorFactorPose2(X(states[0].k), _pose(_est(states[0])),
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
            _, cov = _preintegrate(ts_, xs_, ys_, yaws_, cfg, calib_frac, calib_yaw)
            base.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov), [X(st.k - 1), X(st.k),
                                        C(0)], _calib_between_error(meas, jac, c0)))
        base.push_back(_heading_graph(states, cfg, values, lambda st: int(X(st.k))))
        base.push_back(_bias_graph(states, cfg, values))
        result, accepted = _solve_gated(base, values, states, cfg, lambda st: int(X(st.k)))
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(base)
        graph.push_back(_gps_graph(states, cfg, lambda st: int(X(st.k)), accepted))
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
