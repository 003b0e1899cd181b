"""The factors of the fusion graphs: error functions, factor constructors and noise models (docs/fusion.md).

Each Python factor's error is a module-level function ``error_*(measurement, this, values, jacobians)``, the
measurement bound with `functools.partial` (the shape of GTSAM's ``python/gtsam/examples/CustomFactorExample.py``);
its docstring states the residual and the Jacobians. Factors that are linear in one state are C++ factors
(`merged_linear_factor`), so no Python runs when iSAM2 linearises them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import G

from ..config import FusionConfig
from ..gnss import wrap_angle

F64 = npt.NDArray[np.float64]

_TWO_PI = 2.0 * math.pi

# the merged online state: x, y, theta, g_east, g_north, yaw drift per metre (rad/m), yaw drift per second
# (rad/s), compass offset (rad)
MERGED_DIM = 8
# the wander components of the merged states without the wander state: a prior of 1 mm at zero and a random walk
# of 1 mm/sqrt(s), so that they stay at zero (an exact constraint would ill-condition iSAM2)
PINNED_M = 1e-3

_H_I2 = np.eye(2)
_H_POSE_THETA = np.array([[0.0, 0.0, 1.0]])
_H_ONE = np.array([[1.0]])
_H_MERGED_GPS = np.zeros((2, MERGED_DIM))
_H_MERGED_GPS[0, 0] = _H_MERGED_GPS[0, 3] = _H_MERGED_GPS[1, 1] = _H_MERGED_GPS[1, 4] = 1.0
_H_MERGED_HEADING = np.zeros((1, MERGED_DIM))
_H_MERGED_HEADING[0, 2] = _H_MERGED_HEADING[0, 7] = 1.0


def add_to_tangent(theta: float) -> F64:
    """d(tangent)/d(additive) for a Pose2 held as a vector (x, y, theta): blockdiag(R(theta)^T, 1)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


# ================================================================================================ noise models


def robust(cfg: FusionConfig, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """``base`` with the configured M-estimator (``cfg.robust``) on its whitened residual norm."""
    if cfg.robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), base)
    if cfg.robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(2.3849), base)
    return base


def huber(base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """``base`` with a Huber M-estimator (k = 1.345)."""
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), base)


def _gps_noise(cfg: FusionConfig, sigma_m: float) -> gtsam.noiseModel.Base:
    return robust(cfg, gtsam.noiseModel.Isotropic.Sigma(2, sigma_m))


def gps_sigma(cfg: FusionConfig, hdop: float | None) -> float:
    """A fix's 1-sigma per axis (m): ``hdop * gps_uere_m`` when configured and reported, else ``gps_sigma_m``."""
    if cfg.gps_uere_m > 0 and hdop is not None and math.isfinite(hdop) and hdop > 0:
        return max(hdop * cfg.gps_uere_m, 0.1)
    return cfg.gps_sigma_m


def wander_on(cfg: FusionConfig) -> bool:
    """Whether the GPS wander is a state (``gps_wander_state`` and a non-zero ``gps_wander_m``)."""
    return bool(cfg.gps_wander_state) and cfg.gps_wander_m > 0


def white_sigma(cfg: FusionConfig, total_m: float) -> float:
    """The white part of a fix's error when the wander is a state: total^2 = white^2 + wander^2 (at least 30 %
    of the total)."""
    if not wander_on(cfg):
        return total_m
    w = cfg.gps_wander_m
    return math.sqrt(max(total_m**2 - w**2, (0.3 * total_m) ** 2))


def gm_phi(cfg: FusionConfig, dt: float) -> float:
    """The Gauss-Markov coefficient of the GPS wander over ``dt``: exp(-dt / gps_wander_tau_s)."""
    return math.exp(-max(dt, 0.0) / cfg.gps_wander_tau_s)


def heading_noise(cfg: FusionConfig) -> gtsam.noiseModel.Base:
    """Compass noise: ``heading_sigma_deg``, Huber-robust whatever ``cfg.robust`` says."""
    return huber(gtsam.noiseModel.Isotropic.Sigma(1, math.radians(cfg.heading_sigma_deg)))


def offset_rw_noise(cfg: FusionConfig, dt: float) -> gtsam.noiseModel.Base:
    """The compass offset's random walk over ``dt``: ``heading_offset_rw_deg_rthz`` sqrt(dt)."""
    sigma = math.radians(cfg.heading_offset_rw_deg_rthz) * math.sqrt(max(dt, 1e-3))
    return gtsam.noiseModel.Isotropic.Sigma(1, sigma)


# ================================================================================================ error functions


@dataclass(frozen=True, slots=True)
class MergedIncrement:
    """The measurement of `error_merged_odometry`: the pre-integrated increment between two fix states, the
    interval's duration (s) and signed distance driven (m), and the wander's Gauss-Markov coefficient."""

    inc: gtsam.Pose2
    dt: float
    dist_m: float
    phi: float


@dataclass(frozen=True, slots=True)
class CalibratedIncrement:
    """The measurement of `error_calibrated_odometry`: the DR increment re-linearised at the calibration ``c0``
    and its Jacobian ``jac`` (3x3) in the calibration (k_left, k_right, b)."""

    meas: gtsam.Pose2
    jac: F64
    c0: F64


def error_gps_wander(measurement: F64, this: gtsam.CustomFactor, values: gtsam.Values,
                     jacobians: list[F64] | None) -> F64:
    """GPS fix ``z = measurement`` (local east, north) on a Pose2 X and its GPS wander G (Point2).

    Residual ``t(X) + G - z``. Jacobians ``[R 0]`` on the Pose2 (its translation moves in the body frame) and
    ``I`` on the Point2.
    """
    keys = this.keys()
    p = values.atPose2(keys[0])
    b = values.atPoint2(keys[1])
    if jacobians is not None:
        c, s = math.cos(p.theta()), math.sin(p.theta())
        jacobians[0] = np.array([[c, -s, 0.0], [s, c, 0.0]])
        jacobians[1] = _H_I2
    return np.array([p.x() + b[0] - measurement[0], p.y() + b[1] - measurement[1]])


def error_gauss_markov(measurement: float, this: gtsam.CustomFactor, values: gtsam.Values,
                       jacobians: list[F64] | None) -> F64:
    """First-order Gauss-Markov transition of the GPS wander, ``measurement`` the coefficient ``phi``.

    Residual ``G1 - phi G0`` (Point2s). Jacobians ``-phi I`` on G0 and ``I`` on G1.
    """
    keys = this.keys()
    if jacobians is not None:
        jacobians[0] = -measurement * np.eye(2)
        jacobians[1] = _H_I2
    return values.atPoint2(keys[1]) - measurement * values.atPoint2(keys[0])


def error_heading(measurement: float, this: gtsam.CustomFactor, values: gtsam.Values,
                  jacobians: list[F64] | None) -> F64:
    """Compass yaw ``z = measurement`` (rad, any wrap) on a Pose2 X and the compass offset B (Rot2).

    Residual ``wrap_angle(theta_X + b - z)``. Jacobians ``[0 0 1]`` on the Pose2 and ``[1]`` on the Rot2.
    """
    keys = this.keys()
    d = values.atPose2(keys[0]).theta() + values.atRot2(keys[1]).theta() - measurement
    if jacobians is not None:
        jacobians[0] = _H_POSE_THETA
        jacobians[1] = _H_ONE
    return np.array([wrap_angle(d)])


def error_merged_odometry(measurement: MergedIncrement, this: gtsam.CustomFactor, values: gtsam.Values,
                          jacobians: list[F64] | None) -> F64:
    """Online odometry between two merged states ``v = (x, y, theta, g_e, g_n, c_d, c_t, b)``.

    With ``inc_c = inc * (0, 0, -c_d D - c_t dt)`` (the increment's yaw corrected by the drifts of state a; D the
    signed distance, dt the duration), residual ``(Log(inc_c^-1 (P_a^-1 P_b)), g_b - phi g_a, c_b - c_a,
    b_b - b_a)`` (8). Jacobians (8x8 on each state): on the pose block, those of ``Log`` and ``between`` times
    `add_to_tangent` (the states hold the pose as a vector); ``-D`` and ``-dt`` times d(error)/d(yaw of inc_c)
    in the drift columns of a; ``-phi I`` / ``I`` on the wander; ``-I`` / ``I`` on the drifts and the offset.
    """
    m = measurement
    inc, dt, dist_m, phi = m.inc, m.dt, m.dist_m, m.phi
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
    ja = np.zeros((MERGED_DIM, MERGED_DIM))
    jb = np.zeros((MERGED_DIM, MERGED_DIM))
    ja[:3, :3] = lh @ h1 @ add_to_tangent(float(va[2]))
    jb[:3, :3] = lh @ h2 @ add_to_tangent(float(vb[2]))
    ja[:3, 5] = -dist_m * lm
    ja[:3, 6] = -dt * lm
    ja[3, 3] = ja[4, 4] = -phi
    ja[5, 5] = ja[6, 6] = ja[7, 7] = -1.0
    jb[3, 3] = jb[4, 4] = jb[5, 5] = jb[6, 6] = jb[7, 7] = 1.0
    jacobians[0] = ja
    jacobians[1] = jb
    return np.concatenate((e3, rest))


def error_calibrated_odometry(measurement: CalibratedIncrement, this: gtsam.CustomFactor, values: gtsam.Values,
                              jacobians: list[F64] | None) -> F64:
    """Odometry between Pose2s X_a, X_b with the calibration C = (k_left, k_right, b) (Vector3) a variable.

    Residual ``Log((meas * Exp(J (C - c0)))^-1 * X_a^-1 X_b)``: the measured increment corrected to first order
    in C. Jacobians: those of ``Log`` and ``between`` on X_a and X_b; on C, d(Log)/d(meas') d(meas')/d(Exp)
    d(Exp) J.
    """
    meas, jac, c0 = measurement.meas, measurement.jac, measurement.c0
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


# ================================================================================================ factors


def gm_factor(cfg: FusionConfig, k0: int, k1: int, dt: float) -> gtsam.CustomFactor:
    """First-order Gauss-Markov transition of the GPS wander G(k0) -> G(k1): G1 = phi G0 + w,
    phi = exp(-dt / tau), var(w) = wander^2 (1 - phi^2) per axis (the exact discretisation: stationary with std
    gps_wander_m); error `error_gauss_markov`."""
    phi = gm_phi(cfg, dt)
    sigma = cfg.gps_wander_m * math.sqrt(max(1.0 - phi * phi, 1e-9))
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2, sigma), [G(k0), G(k1)],
                              partial(error_gauss_markov, phi))


def wander_prior(cfg: FusionConfig, k: int, mean: F64 | None = None,
                 sigma: float | None = None) -> gtsam.NonlinearFactor:
    """Prior on the GPS wander G(k): the stationary N(0, gps_wander_m^2) unless given."""
    s = cfg.gps_wander_m if sigma is None else sigma
    m = np.zeros(2) if mean is None else mean
    return gtsam.PriorFactorPoint2(G(k), m, gtsam.noiseModel.Isotropic.Sigma(2, s))


def gps_factor(cfg: FusionConfig, key: int, st: Any) -> gtsam.NonlinearFactor:
    """The GPS factor of a batch state ``st`` (its ``gps``, ``gps_sigma``, ``gnode``) on Pose2 ``key``: position
    (white GPS, `gtsam.PoseTranslationPrior2D`) or position + wander (`wander_on`, `error_gps_wander`)."""
    if wander_on(cfg):
        return gtsam.CustomFactor(_gps_noise(cfg, white_sigma(cfg, st.gps_sigma)), [key, G(st.gnode)],
                                  partial(error_gps_wander, st.gps))
    return gtsam.PoseTranslationPrior2D(key, st.gps, _gps_noise(cfg, st.gps_sigma))


def heading_factor(cfg: FusionConfig, pose_key: int, offset_key: int, z: float) -> gtsam.CustomFactor:
    """Compass yaw ``z`` on a Pose2 and a Rot2 compass offset (`error_heading`, `heading_noise`)."""
    return gtsam.CustomFactor(heading_noise(cfg), [pose_key, offset_key], partial(error_heading, z))


def merged_between_factor(cfg: FusionConfig, ka: int, kb: int, inc: gtsam.Pose2, inc_cov: F64,
                          dt: float, dist_m: float) -> gtsam.CustomFactor:
    """Online odometry on merged states (`error_merged_odometry`): everything rides on the pose, so the online
    graph stays one chain. Covariance blockdiag(inc_cov, var(w) I (`gm_factor`), random walks of the drifts and
    of the compass offset). Without the wander state (`wander_on` false) the wander components stay pinned at
    zero (phi 1, var(w) ``PINNED_M`` squared per second)."""
    if wander_on(cfg):
        phi = gm_phi(cfg, dt)
        var_w = cfg.gps_wander_m**2 * max(1.0 - phi * phi, 1e-9)
    else:
        phi, var_w = 1.0, PINNED_M**2 * max(dt, 1e-3)
    cov = np.zeros((MERGED_DIM, MERGED_DIM))
    cov[:3, :3] = inc_cov
    cov[3, 3] = cov[4, 4] = var_w
    # (floors: standing still, the drifts are not observable, and a near-exact constraint ill-conditions iSAM2)
    cov[5, 5] = cfg.yaw_drift_rw_rad_m_rtm**2 * (abs(dist_m) + 1.0) + 1e-10
    cov[6, 6] = cfg.gyro_drift_rw_rad_s_rts**2 * (max(dt, 0.0) + 0.1) + 1e-10
    cov[7, 7] = math.radians(cfg.heading_offset_rw_deg_rthz) ** 2 * max(dt, 1e-3)  # as `offset_rw_noise`
    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov), [ka, kb],
                              partial(error_merged_odometry, MergedIncrement(inc, dt, dist_m, phi)))


def merged_linear_factor(key: int, h: F64, z: F64, sigma: float,
                         noise: Callable[[gtsam.noiseModel.Base], gtsam.noiseModel.Base]) -> gtsam.NonlinearFactor:
    """A measurement ``z = h v + white(sigma)`` that is linear in a merged state ``v`` (the GPS and compass
    factors), as a C++ factor: `gtsam.PriorFactorVector` on the whole state with the square root information
    ``h / sigma`` padded to 8 rows of zeros (a Gaussian model need not be full rank), robust through ``noise``.
    Its error is ``(h v - z) / sigma``; no Python runs when iSAM2 linearises it (a CustomFactor receives a copy
    of all the window's values at each evaluation)."""
    r = np.zeros((MERGED_DIM, MERGED_DIM))
    r[: len(h)] = h / sigma
    # a mean m with h m = z: h's rows pick distinct components, the first of which carries z
    mean = np.zeros(MERGED_DIM)
    for row, zi in zip(h, z, strict=True):
        mean[int(np.flatnonzero(row)[0])] = zi
    return gtsam.PriorFactorVector(key, mean, noise(gtsam.noiseModel.Gaussian.SqrtInformation(r)))


def merged_gps_factor(cfg: FusionConfig, key: int, st: Any) -> gtsam.NonlinearFactor:
    """GPS on a merged state (``st``: its ``gps`` and ``gps_sigma``): error ((x, y) + g - z) / sigma_white,
    robust (`merged_linear_factor`)."""
    return merged_linear_factor(key, _H_MERGED_GPS, st.gps, white_sigma(cfg, st.gps_sigma),
                                lambda base: robust(cfg, base))


def merged_heading_factor(cfg: FusionConfig, key: int, z: float, yaw_plus_offset: float) -> gtsam.NonlinearFactor:
    """The compass on a merged state, whose compass offset is its last component: error theta + b - z, Huber.
    The compass yaw ``z`` (any wrap) is unwrapped to the branch nearest ``yaw_plus_offset`` (the current
    theta + b; both components are continuous, never wrapped), which makes the factor linear
    (`merged_linear_factor`). A factor on one state: the offset's random walk is in `merged_between_factor`."""
    z_unwrapped = yaw_plus_offset + wrap_angle(z - yaw_plus_offset)
    return merged_linear_factor(key, _H_MERGED_HEADING, np.array([z_unwrapped]), math.radians(cfg.heading_sigma_deg),
                                huber)


def calibrated_between_factor(ka: int, kb: int, kc: int, cov: F64,
                              measurement: CalibratedIncrement) -> gtsam.CustomFactor:
    """Odometry with the calibration a variable (`error_calibrated_odometry`), Gaussian with covariance ``cov``."""
    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov), [ka, kb, kc],
                              partial(error_calibrated_odometry, measurement))
