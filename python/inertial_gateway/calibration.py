"""Self-calibration of the vehicle from GPS, kept across runs (docs/calibration.md, eqs. C1-C8).

Estimated, each with its 1-sigma:

- ``radius_scale``: the wheels' effective rolling radius over the configured one (a tyre rolls on less than its
  nominal radius: 2.7 % less on the WID car). From the receiver's Doppler speed when it gives one (`SpeedScale`,
  eq. C1), else from GPS displacement against dead reckoning over long stretches (`displacement_scale`, eq. C2).
- ``relative_scale``: how much faster the right wheel reads than the left, minus one, with the configured radii
  (tyre pressure, gyro sensitivity, axle tilt), and
  ``track_width_m``: both from the wheels' in-plane yaw rate (docs/inplane.md) against the wheel-speed
  difference (`track_and_relative_scale`, eq. C3).
- ``compass_offset_deg``: compass yaw minus the true course while driving straight (`compass_offset`, eq. C4).

`Calibration` holds them; `load` / `save` keep it in a JSON file (atomic replace), `combine` merges a drive's
estimates into what earlier drives left (inverse variance, eq. C5), `apply` gives the vehicle with the estimates
whose sigma is below the configured thresholds (eq. C6). A missing, corrupt or other vehicle's file is a warning
and the configured values, never an exception.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import tempfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .config import CalibrationConfig, VehicleConfig
from .fusion.track import align_2d_scale
from .gnss import wrap_angle

F64 = npt.NDArray[np.float64]

FORMAT = "inertial-gateway calibration"
VERSION = 1
ESTIMATES = ("radius_scale", "relative_scale", "track_width_m", "compass_offset_deg", "yaw_rate_offset_rad_s")
MIN_GPS_SPEED_M_S = 0.5  # Doppler speeds below this are left out of eq. C1 (a still receiver's speed is noise)
SPEED_GATE_SIGMA = 4.0  # eq. C1: a residual beyond this many sigma (robust) is an outlier epoch
WINDOW_M = (150.0, 500.0)  # eq. C2: stretches of a quarter of the drive, within these bounds (m driven)
COURSE_STEP_M = 10.0  # eq. C4: course over ground between fixes this far apart (1.5 m noise: about 12 deg)
MIN_CHORD_FRACTION = 0.3  # eq. C2: a stretch whose GPS extent is below this fraction of its length says little
CHANGE_SIGMA = 4.0  # eq. C5: a drive this many sigmas from the kept value means the vehicle has changed
PRIOR_SIGMA_FLOOR = {"radius_scale": 2e-4, "relative_scale": 2e-4, "track_width_m": 2e-3, "compass_offset_deg": 0.5,
                     "yaw_rate_offset_rad_s": 2e-5}
# eq. C7: the prior of the in-plane yaw-rate offset (MEMS gyros' g-sensitivity, 0.01-0.1 deg/s per g, gives a few
# 1e-4 rad/s): the estimate is applied as its posterior mean with this prior, whatever its own sigma
YAW_OFFSET_PRIOR_SIGMA_RAD_S = 2e-4
GPS_WANDER_TAU_S = 60.0  # eq. C7: the fixes' errors are correlated over about this long


@dataclass(frozen=True)
class Estimate:
    """A calibrated quantity: value, 1-sigma, and how much went into it (epochs, stretches or samples)."""

    value: float
    sigma: float
    n: int = 0
    source: str = ""

    def ok(self, sigma_max: float) -> bool:
        """Finite and known to better than ``sigma_max``."""
        return math.isfinite(self.value) and math.isfinite(self.sigma) and self.sigma <= sigma_max

    def to_json(self) -> dict[str, Any]:
        """The JSON form of the file."""
        return {"value": self.value, "sigma": self.sigma, "n": self.n, "source": self.source}


@dataclass
class Calibration:
    """What is known of one vehicle: the estimates by name (`ESTIMATES`), the vehicle they belong to (its name and
    configured geometry: a file of another vehicle is refused), distance and drives that went into them."""

    vehicle: str
    track_width_m: float
    radius_m: tuple[float, float]
    estimates: dict[str, Estimate] = field(default_factory=dict)
    distance_m: float = 0.0
    drives: int = 0
    updated_utc: str = ""

    @classmethod
    def for_vehicle(cls, vehicle: VehicleConfig) -> Calibration:
        """An empty calibration of ``vehicle`` (nothing estimated yet)."""
        return cls(vehicle.name, vehicle.track_width_m, (vehicle.left.radius_m, vehicle.right.radius_m))

    def belongs_to(self, vehicle: VehicleConfig) -> str | None:
        """None when this calibration is ``vehicle``'s, else why not."""
        if self.vehicle != vehicle.name:
            return f"it is vehicle '{self.vehicle}''s, this is '{vehicle.name}'"
        mine = (vehicle.track_width_m, vehicle.left.radius_m, vehicle.right.radius_m)
        theirs = (self.track_width_m, *self.radius_m)
        if any(abs(a - b) > 1e-9 for a, b in zip(mine, theirs, strict=True)):
            return (f"it was made for track {theirs[0]} m, radii {theirs[1]}/{theirs[2]} m; the configuration has "
                    f"{mine[0]} m, {mine[1]}/{mine[2]} m")
        return None

    def to_json(self) -> dict[str, Any]:
        """The file's document."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "vehicle": {"name": self.vehicle, "track_width_m": self.track_width_m,
                        "radius_m": {"left": self.radius_m[0], "right": self.radius_m[1]}},
            "updated_utc": self.updated_utc,
            "distance_m": self.distance_m,
            "drives": self.drives,
            "estimates": {k: e.to_json() for k, e in self.estimates.items()},
        }

    @classmethod
    def from_json(cls, doc: Any) -> Calibration:
        """Parse the file's document; ValueError naming what is wrong."""
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"not a calibration file (no \"format\": \"{FORMAT}\")")
        if doc.get("version") != VERSION:
            raise ValueError(f"version {doc.get('version')!r}, this program reads version {VERSION}")
        try:
            v = doc["vehicle"]
            cal = cls(str(v["name"]), float(v["track_width_m"]),
                      (float(v["radius_m"]["left"]), float(v["radius_m"]["right"])),
                      distance_m=float(doc.get("distance_m", 0.0)), drives=int(doc.get("drives", 0)),
                      updated_utc=str(doc.get("updated_utc", "")))
            for name, e in dict(doc.get("estimates", {})).items():
                if name not in ESTIMATES:
                    raise ValueError(f"unknown estimate {name!r}")
                est = Estimate(float(e["value"]), float(e["sigma"]), int(e.get("n", 0)), str(e.get("source", "")))
                if not (math.isfinite(est.value) and est.sigma > 0):
                    raise ValueError(f"estimate {name!r}: value {est.value} sigma {est.sigma}")
                cal.estimates[name] = est
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"missing or malformed field: {exc}") from None
        return cal


# ---------------------------------------------------------------------------------------------------- the file


def load(path: str | os.PathLike[str], vehicle: VehicleConfig) -> tuple[Calibration, str | None]:
    """The calibration kept in ``path`` for ``vehicle``, and a warning (None when all is well).

    A file that does not exist yet gives an empty calibration and no warning; a corrupt, truncated, unreadable or
    other vehicle's file gives an empty calibration and the warning saying why (the file is left as it is)."""
    p = Path(path)
    empty = Calibration.for_vehicle(vehicle)
    if not p.exists():
        return empty, None
    try:
        cal = Calibration.from_json(json.loads(p.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        return empty, f"{p}: calibration not used: {exc}"
    foreign = cal.belongs_to(vehicle)
    if foreign:
        return empty, f"{p}: calibration not used: {foreign}"
    return cal, None


def save(path: str | os.PathLike[str], cal: Calibration) -> None:
    """Write ``cal`` to ``path`` atomically: a temporary file in the same folder, fsync'ed, then renamed over it,
    so a crash leaves the old file or the new one, never half of one. OSError on failure."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cal.updated_utc = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    text = json.dumps(cal.to_json(), indent=1) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------------- merging


def combine(prior: Estimate | None, new: Estimate | None, floor: float = 0.0) -> Estimate | None:
    """Eq. C5: inverse-variance mean of what earlier drives left (its sigma kept above ``floor``, so that a tyre
    change can still move it) and this drive's estimate; when the two disagree by more than `CHANGE_SIGMA`
    combined sigmas, the vehicle has changed (a tyre, a re-mounted sensor) and this drive's estimate replaces the
    old one (its ``source`` says so)."""
    if new is None or not (math.isfinite(new.value) and math.isfinite(new.sigma) and new.sigma > 0):
        return prior
    if prior is None:
        return new
    sp = max(prior.sigma, floor)
    if abs(new.value - prior.value) > CHANGE_SIGMA * math.hypot(sp, new.sigma):
        return dataclasses.replace(new, source=f"{new.source} (replaced {prior.value:.6g} +- {prior.sigma:.2g})")
    wp, wn = 1.0 / sp**2, 1.0 / new.sigma**2
    return Estimate((wp * prior.value + wn * new.value) / (wp + wn), 1.0 / math.sqrt(wp + wn), prior.n + new.n,
                    "+".join(dict.fromkeys(filter(None, (prior.source, new.source)))))


def merged(prior: Calibration, drive: dict[str, Estimate], distance_m: float) -> Calibration:
    """``prior`` with one more drive's estimates combined in (eq. C5)."""
    out = dataclasses.replace(prior, estimates=dict(prior.estimates), distance_m=prior.distance_m + distance_m,
                              drives=prior.drives + 1)
    for name in ESTIMATES:
        e = combine(prior.estimates.get(name), drive.get(name), PRIOR_SIGMA_FLOOR[name])
        if e is not None:
            out.estimates[name] = e
    return out


def apply(vehicle: VehicleConfig, cal: Calibration, thresholds: CalibrationConfig) -> tuple[VehicleConfig, list[str]]:
    """Eq. C6: the vehicle with each estimate whose sigma is below its threshold applied; and the names applied.

    Wheel scales: ``radius_scale_left = s (1 + e / 2)``, ``radius_scale_right = s (1 - e / 2)`` times the
    configured ``radius_scale``, with ``s`` the radius scale and ``e`` the relative scale (0 until known): ``e`` is
    how much faster the right wheel reads than the left with the configured radii, so it is taken out."""
    est = cal.estimates
    applied: list[str] = []
    s = est.get("radius_scale")
    e = est.get("relative_scale")
    scale = s.value if s is not None and s.ok(thresholds.radius_sigma_max) else 1.0
    rel = e.value if e is not None and e.ok(thresholds.radius_sigma_max) else 0.0
    applied += [n for n, v in (("radius_scale", scale != 1.0), ("relative_scale", rel != 0.0)) if v]
    left = dataclasses.replace(vehicle.left, radius_scale=vehicle.left.radius_scale * scale * (1.0 + rel / 2.0))
    right = dataclasses.replace(vehicle.right, radius_scale=vehicle.right.radius_scale * scale * (1.0 - rel / 2.0))
    track = est.get("track_width_m")
    track_m = vehicle.track_width_m
    if track is not None and track.ok(thresholds.track_sigma_max_m):
        track_m = track.value
        applied.append("track_width_m")
    return dataclasses.replace(vehicle, left=left, right=right, track_width_m=track_m), applied


def yaw_rate_offset_applied(cal: Calibration) -> float:
    """The in-plane yaw-rate offset to take out (rad/s, eq. C7): the estimate's posterior mean with the prior
    N(0, `YAW_OFFSET_PRIOR_SIGMA_RAD_S`^2), so a poorly known one is mostly left out (0 before any)."""
    e = cal.estimates.get("yaw_rate_offset_rad_s")
    if e is None or not (math.isfinite(e.value) and math.isfinite(e.sigma) and e.sigma > 0):
        return 0.0
    p2 = YAW_OFFSET_PRIOR_SIGMA_RAD_S**2
    return e.value * p2 / (p2 + e.sigma**2)


def compass_offset_applied(cal: Calibration, thresholds: CalibrationConfig) -> float | None:
    """The compass offset (rad, compass minus true course) when known to better than the threshold."""
    c = cal.estimates.get("compass_offset_deg")
    return math.radians(c.value) if c is not None and c.ok(thresholds.compass_sigma_max_deg) else None


# ---------------------------------------------------------------------------------------------------- estimators


class SpeedScale:
    """Eq. C1: the radius scale from GPS Doppler speed, v_gps = s v_wheels, by least squares through the origin,
    fed epoch by epoch (the daemon) or in one batch (offline); the same sums either way.

    ``v_wheels`` is the mean of both wheels' speeds at the fix time with the radius in use, so ``s`` multiplies the
    radius scale in use. Epochs below `MIN_GPS_SPEED_M_S` are left out; once 20 epochs are in, an epoch whose
    residual is beyond `SPEED_GATE_SIGMA` robust sigmas is counted as an outlier and left out.
    """

    def __init__(self) -> None:
        self.sww = 0.0  # sum v_w^2
        self.swg = 0.0  # sum v_w v_g
        self.sgg = 0.0  # sum v_g^2
        self.n = 0
        self.outliers = 0
        self._abs_res: list[float] = []  # |residual| of the last epochs, for the robust gate
        self._prev_res: float | None = None
        self.srr1 = 0.0  # sum of products of successive residuals (at the time of each epoch): their correlation
        self.srr = 0.0
        self.history: list[tuple[float, float, float]] = []  # (t, value, sigma) after each timed epoch, from 10 on

    def add(self, v_wheels_m_s: float, v_gps_m_s: float, t: float | None = None) -> bool:
        """One epoch (at time ``t``, kept in `history` with the estimate after it); True when it was used."""
        if not (math.isfinite(v_wheels_m_s) and math.isfinite(v_gps_m_s)) or v_gps_m_s < MIN_GPS_SPEED_M_S:
            return False
        if self.n >= 20:
            res = v_gps_m_s - self.value * v_wheels_m_s
            sigma = 1.4826 * float(np.median(self._abs_res)) + 1e-3
            if abs(res) > SPEED_GATE_SIGMA * sigma:
                self.outliers += 1
                return False
        self.sww += v_wheels_m_s * v_wheels_m_s
        self.swg += v_wheels_m_s * v_gps_m_s
        self.sgg += v_gps_m_s * v_gps_m_s
        self.n += 1
        if self.n > 1:
            res = v_gps_m_s - self.value * v_wheels_m_s
            self._abs_res.append(abs(res))
            del self._abs_res[:-200]
            if self._prev_res is not None:
                self.srr1 += res * self._prev_res
                self.srr += res * res
            self._prev_res = res
        if t is not None and self.n >= 10:
            e = self.estimate()
            if e is not None:
                self.history.append((t, e.value, e.sigma))
        return True

    def add_many(self, v_wheels_m_s: F64, v_gps_m_s: F64, t: F64 | None = None) -> None:
        """Epochs in time order (the same as calling `add` for each)."""
        times = np.full(len(v_gps_m_s), np.nan) if t is None else np.asarray(t, float)
        for vw, vg, ti in zip(np.asarray(v_wheels_m_s, float), np.asarray(v_gps_m_s, float), times, strict=True):
            self.add(float(vw), float(vg), None if t is None else float(ti))

    @property
    def value(self) -> float:
        """The scale s (1.0 before any epoch)."""
        return self.swg / self.sww if self.sww > 0 else 1.0

    def estimate(self) -> Estimate | None:
        """s with its sigma: the residual RMS over sqrt(sum v_w^2), times sqrt((1 + rho) / (1 - rho)) for the
        residuals' lag-1 correlation rho (slow GPS speed errors, the wheels' lag while accelerating), at least 0
        (None with fewer than 10 epochs)."""
        if self.n < 10 or self.sww <= 0:
            return None
        s = self.value
        rss = max(self.sgg - 2.0 * s * self.swg + s * s * self.sww, 0.0)
        sigma_v = math.sqrt(rss / (self.n - 1))
        rho = min(max(self.srr1 / self.srr, 0.0), 0.95) if self.srr > 0 else 0.0
        return Estimate(s, sigma_v / math.sqrt(self.sww) * math.sqrt((1 + rho) / (1 - rho)), self.n, "gps speed")


def wheel_speed_at(t_speed: F64, v_left: F64, v_right: F64, t: F64) -> F64:
    """The mean of both wheels' speeds interpolated at times ``t`` (NaN outside the speeds' span)."""
    v = 0.5 * (np.interp(t, t_speed, v_left) + np.interp(t, t_speed, v_right))
    return np.where((t >= t_speed[0]) & (t <= t_speed[-1]), v, np.nan)


def displacement_scale(dr_t: F64, dr_x: F64, dr_y: F64, dr_s: F64, gps_t: F64, gps_e: F64, gps_n: F64,
                       sigma_gps_m: float = 3.5) -> Estimate | None:
    """Eq. C2: the radius scale from GPS positions alone. The drive is cut into stretches of a quarter of it driven
    (150-500 m, `WINDOW_M`; ``dr_s`` is the cumulative distance); on each, the fixes are fitted by a similarity of the dead-reckoning track
    (robust Umeyama: scale, rotation, translation), so the stretch's own heading error does not matter. The
    stretches' scales are averaged with weights spread / residual^2; the sigma is their weighted scatter over
    sqrt(n - 1) with 5 stretches or more, else the pessimistic max(residual, ``sigma_gps_m``) / sqrt(spread) per
    stretch with only 4 independent fixes each (the GPS wander correlates a stretch's fixes). None when no stretch
    has extent."""
    if gps_t.size < 10 or dr_t.size < 2:
        return None
    s_at_fix = np.interp(gps_t, dr_t, dr_s)
    inside = (gps_t >= dr_t[0]) & (gps_t <= dr_t[-1])
    scales, weights, pessimistic = [], [], []
    start = float(s_at_fix[inside][0]) if inside.any() else 0.0
    total = float(dr_s[-1])
    window = min(max((total - start) / 4.0, WINDOW_M[0]), WINDOW_M[1])
    while start + window <= total + 1e-9:
        m = inside & (s_at_fix >= start) & (s_at_fix < start + window)
        start += window
        if m.sum() < 10:
            continue
        p = np.column_stack([np.interp(gps_t[m], dr_t, dr_x), np.interp(gps_t[m], dr_t, dr_y)])
        g = np.column_stack([gps_e[m], gps_n[m]])
        s, _theta, resid, _w, spread = align_2d_scale(p, g)
        extent = math.sqrt(spread / max(float(m.sum()), 1.0))
        if extent < MIN_CHORD_FRACTION * window / 4.0 or not math.isfinite(s):
            continue
        white = max(resid, 0.5) / math.sqrt(spread)
        scales.append(s)
        weights.append(1.0 / white**2)
        # the wander correlates a stretch's fixes: as few as 4 independent ones
        pessimistic.append(max(resid, sigma_gps_m) / math.sqrt(spread) * math.sqrt(float(m.sum()) / 4.0))
    if not scales:
        return None
    w = np.asarray(weights)
    sc = np.asarray(scales)
    s_mean = float(np.sum(w * sc) / w.sum())
    if len(scales) >= 5:  # the stretches' scatter says how good they are
        sigma = float(np.sqrt(np.sum(w * (sc - s_mean) ** 2) / w.sum() / (len(scales) - 1)))
        sigma = max(sigma, 1.0 / math.sqrt(float(w.sum())))
    else:
        sigma = 1.0 / math.sqrt(float(np.sum(1.0 / np.square(pessimistic))))
    return Estimate(s_mean, sigma, len(scales), "gps positions")


def track_and_relative_scale(t: F64, v_left: F64, v_right: F64, yaw_rate_rad_s: F64, yaw_var: F64,
                             track_width_m: float, radius_scale: float = 1.0, min_speed_m_s: float = 1.0,
                             straight_rad_s: float = 0.02,
                             turning_rad_s: float = 0.05) -> tuple[Estimate | None, Estimate | None]:
    """Eq. C3 with the in-plane yaw rate w (independent of the wheels' scales): on straights (|w| below
    ``straight_rad_s``) ``v_R - v_L - b w = e v`` gives the relative scale e, whatever the track and the yaw rate's
    gain; in turns (|w| above ``turning_rad_s``) ``v_R - v_L - e v = (b / k) w`` gives the track b, with k the
    radius scale that turns the measured speeds into true ones (``radius_scale``). Samples below
    ``min_speed_m_s`` are left out; sigmas from the residuals, with one independent sample per 0.5 s (the yaw
    noise is low-passed). Returns (track, relative scale), None where not observable."""
    ok = np.isfinite(yaw_rate_rad_s) & np.isfinite(yaw_var) & (np.abs(0.5 * (v_left + v_right)) > min_speed_m_s)
    if ok.sum() < 200:
        return None, None
    v = 0.5 * (v_left + v_right)
    dv = v_right - v_left
    w = yaw_rate_rad_s
    dt = max(float(np.median(np.diff(t))), 1e-3)
    corr = math.sqrt(max(1.0, 0.5 / dt))
    rel = None
    st = ok & (np.abs(w) < straight_rad_s)
    if st.sum() >= 100:
        y = dv[st] - track_width_m * w[st]
        e = float(np.dot(y, v[st]) / np.dot(v[st], v[st]))
        res = y - e * v[st]
        sigma = math.sqrt(float(res @ res) / max(st.sum() - 1, 1) / float(np.dot(v[st], v[st]))) * corr
        rel = Estimate(e, sigma, int(st.sum()), "in-plane yaw, straights")
    track = None
    tu = ok & (np.abs(w) > turning_rad_s)
    if tu.sum() >= 100:
        y = dv[tu] - (rel.value if rel is not None else 0.0) * v[tu]
        wt = w[tu] / np.sqrt(track_width_m**2 * yaw_var[tu] + 1e-4)  # weights from the yaw rate's variance
        yt = y / np.sqrt(track_width_m**2 * yaw_var[tu] + 1e-4)
        coef = float(np.dot(yt, wt) / np.dot(wt, wt))
        res = yt - coef * wt
        sigma = math.sqrt(max(float(res @ res) / max(tu.sum() - 1, 1), 1.0) / float(np.dot(wt, wt))) * corr
        track = Estimate(coef * radius_scale, sigma * radius_scale, int(tu.sum()), "in-plane yaw, turns")
    return track, rel


def course_from_positions(t: F64, east: F64, north: F64, min_step_m: float = COURSE_STEP_M,
                          yaw_t: F64 | None = None, yaw: F64 | None = None,
                          max_turn_rad: float = math.radians(3.0)) -> tuple[F64, F64]:
    """Course over ground (rad, ENU) from successive fixes at least ``min_step_m`` apart, at their mid times; given
    a heading track (``yaw_t``, ``yaw``: dead reckoning), only over steps where it turned less than ``max_turn_rad``
    (the chord of a turn lags the heading by half the turn: a loop turning one way biased the compass offset by
    3 deg)."""
    yaw_u = None if yaw is None else np.unwrap(yaw)
    out_t, out_c = [], []
    i = 0
    for j in range(1, t.size):
        d = math.hypot(east[j] - east[i], north[j] - north[i])
        if d >= min_step_m:
            straight = yaw_t is None or yaw_u is None or abs(
                float(np.interp(t[j], yaw_t, yaw_u) - np.interp(t[i], yaw_t, yaw_u))) < max_turn_rad
            if straight:
                out_t.append(0.5 * (t[i] + t[j]))
                out_c.append(math.atan2(north[j] - north[i], east[j] - east[i]))
            i = j
    return np.asarray(out_t), np.asarray(out_c)


class CompassOffset:
    """Eq. C4: compass yaw minus course over ground, fed pair by pair (the daemon) or in one batch (offline).

    Robust to the pairs that are not the offset (turns, courses from noisy fixes, magnetic disturbances): the
    estimate is the circular mean of the pairs within 30 deg of the mode of their distribution (a 5-deg
    histogram, smoothed over three bins); its sigma is the spread of the means of `block_s` blocks (the compass
    wanders slowly, so the samples within a block are not independent) over sqrt(blocks), at least 1 deg. The
    last `MAX_PAIRS` pairs are kept."""

    MAX_PAIRS = 20_000

    REFRESH_PAIRS = 16  # the estimate is recomputed after this many new pairs (the daemon asks every second)

    def __init__(self, block_s: float = 60.0) -> None:
        self.block_s = block_s
        self._pairs: deque[tuple[float, float]] = deque(maxlen=self.MAX_PAIRS)  # (t, compass - course) rad
        self._added = 0
        self._cached: tuple[int, Estimate | None] = (-1, None)

    def add(self, t: float, compass_yaw_enu: float, course_enu: float) -> bool:
        """One (compass, course) pair at time ``t``; True when it is a number."""
        d = float(wrap_angle(compass_yaw_enu - course_enu))
        if not (math.isfinite(d) and math.isfinite(t)):
            return False
        self._pairs.append((t, d))
        self._added += 1
        return True

    @property
    def n(self) -> int:
        """Pairs kept."""
        return len(self._pairs)

    def estimate(self) -> Estimate | None:
        """The offset in degrees with its sigma (None before 5 pairs near the mode); recomputed once
        `REFRESH_PAIRS` pairs have come since the last time (up to about 5 ms with `MAX_PAIRS` kept)."""
        at, cached = self._cached
        if at >= 0 and self._added - at < self.REFRESH_PAIRS:
            return cached
        est = self._estimate()
        self._cached = (self._added, est)
        return est

    def _estimate(self) -> Estimate | None:
        if len(self._pairs) < 5:
            return None
        a = np.asarray(self._pairs, dtype=np.float64)
        t, d = a[:, 0], a[:, 1]
        hist, edges = np.histogram(d, bins=72, range=(-math.pi, math.pi))
        smooth = hist + np.roll(hist, 1) + np.roll(hist, -1)
        k = int(np.argmax(smooth))
        mode = 0.5 * (edges[k] + edges[k + 1])
        near = np.abs(wrap_angle(d - mode)) < math.radians(30.0)
        if near.sum() < 5:
            return None
        d, t = d[near], t[near]
        mean = math.atan2(float(np.mean(np.sin(d))), float(np.mean(np.cos(d))))
        blocks = np.floor((t - t[0]) / self.block_s).astype(np.int64)
        blocks -= blocks.min()
        used = np.bincount(blocks) > 0  # one pass for all blocks (the daemon asks every second)
        means = np.arctan2(np.bincount(blocks, np.sin(d))[used], np.bincount(blocks, np.cos(d))[used])
        spread = float(np.std(wrap_angle(means - mean))) if len(means) > 1 else math.radians(10.0)
        sigma = max(spread, math.radians(1.0)) / math.sqrt(len(means))
        return Estimate(math.degrees(mean), math.degrees(sigma), int(near.sum()), "gps course")


def compass_offset(heading_t: F64, heading_yaw_enu: F64, course_t: F64, course_enu: F64,
                   block_s: float = 60.0) -> Estimate | None:
    """Eq. C4 offline: `CompassOffset` fed the compass (interpolated, unwrapped) at every course time."""
    if heading_t.size < 2:
        return None
    inside = (course_t >= heading_t[0]) & (course_t <= heading_t[-1])
    est = CompassOffset(block_s)
    yaw = np.interp(course_t[inside], heading_t, np.unwrap(heading_yaw_enu))
    for t, y, c in zip(course_t[inside], yaw, course_enu[inside], strict=True):
        est.add(float(t), float(y), float(c))
    return est.estimate()


def yaw_rate_offset(dr_t: F64, dr_x: F64, dr_y: F64, dr_yaw: F64, gps_t: F64, gps_e: F64, gps_n: F64,
                    min_duration_s: float = 120.0, step_s: float = 1.0) -> Estimate | None:
    """Eq. C7: a constant offset ``r`` of the dead reckoning's yaw rate (the in-plane gyros' g-sensitivity: docs/
    inplane.md) from GPS positions. The track is re-integrated from its own steps with the heading
    ``theta0 + (psi - psi0) - r (t - t0)`` and fitted to the fixes with (x0, y0, theta0, r) free, by robust Gauss-Newton
    (Huber, 2 sigma of the residuals); the heading error a yaw-rate offset makes grows with time, so its position
    error with the square of it: minutes of driving pin it. Sigma from the fit's covariance with the residual
    scale, times sqrt(`GPS_WANDER_TAU_S` / fix interval) (the wander correlates the fixes). None on drives shorter
    than ``min_duration_s`` or with fewer than 30 fixes."""
    inside = (gps_t >= dr_t[0]) & (gps_t <= dr_t[-1])
    if gps_t[inside].size < 30 or dr_t[-1] - dr_t[0] < min_duration_s:
        return None
    tk = np.arange(dr_t[0], dr_t[-1], step_s)
    xk, yk = np.interp(tk, dr_t, dr_x), np.interp(tk, dr_t, dr_y)
    psi = np.interp(tk, dr_t, np.unwrap(dr_yaw))
    dx, dy = np.diff(xk), np.diff(yk)
    ds = np.hypot(dx, dy)
    heading = np.arctan2(dy, dx) - psi[:-1]  # each step's direction relative to the DR heading (side slip, none)
    tm = 0.5 * (tk[1:] + tk[:-1]) - tk[0]
    gt, ge, gn = gps_t[inside], gps_e[inside], gps_n[inside]

    def track(p: F64) -> tuple[F64, F64]:
        x0, y0, th0, r = p
        a = th0 + (psi[:-1] - psi[0]) + heading - r * tm
        x = x0 + np.concatenate([[0.0], np.cumsum(ds * np.cos(a))])
        y = y0 + np.concatenate([[0.0], np.cumsum(ds * np.sin(a))])
        return np.interp(gt, tk, x), np.interp(gt, tk, y)

    p = np.array([xk[0], yk[0], psi[0], 0.0])
    w = np.ones(gt.size)
    scale = 1.0
    jac = np.zeros((2 * gt.size, 4))
    for _ in range(8):
        px, py = track(p)
        res = np.concatenate([ge - px, gn - py])
        steps = (1.0, 1.0, 1e-4, 1e-7)
        for j, h in enumerate(steps):
            q = p.copy()
            q[j] += h
            qx, qy = track(q)
            jac[:, j] = np.concatenate([qx - px, qy - py]) / h
        r2 = np.hypot(res[: gt.size], res[gt.size:])
        scale = max(1.4826 * float(np.median(r2)), 0.5)
        w = np.minimum(1.0, 2.0 * scale / np.maximum(r2, 1e-9))
        ww = np.concatenate([w, w])
        a = jac * ww[:, None]
        try:
            delta = np.linalg.solve(jac.T @ a, a.T @ res)
        except np.linalg.LinAlgError:
            return None
        p = p + delta
        if abs(delta[3]) < 1e-9:
            break
    ww = np.concatenate([w, w])
    try:
        cov = np.linalg.inv(jac.T @ (jac * ww[:, None])) * scale**2
    except np.linalg.LinAlgError:
        return None
    dt_fix = float(np.median(np.diff(gt)))
    sigma = math.sqrt(max(cov[3, 3], 0.0)) * math.sqrt(max(1.0, GPS_WANDER_TAU_S / max(dt_fix, 1e-3)))
    # p[3] is the rate to take out of the DR heading: the offset the in-plane rates carry
    return Estimate(float(p[3]), sigma, int(gt.size), "gps positions")
