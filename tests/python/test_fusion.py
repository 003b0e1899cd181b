"""Fusion (paper section IV) on seeded simulated drives with truth.

The drive generator here is self-contained (the product simulator is separate): unicycle truth at 100 Hz, wheel
distances with noise and a configurable radius error, dead reckoning by eq. 16 (truth generation only; fusion.py
uses the DR poses it is given), GPS at 5 Hz with white noise, Gauss-Markov wander and 1 % multipath outliers of
40 m, a compass with a large offset, slow wander and white noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from inertial_gateway.config import FusionConfig
from inertial_gateway.fusion import OnlineFusion, calibrate, fuse_batch, fuse_online, reintegrate

ORIGIN = np.array([500_000.0, 4_100_000.0])  # a UTM-like origin (conditioning is fusion's job)
TRACK_M = 1.45


@dataclass
class Drive:
    truth_t: np.ndarray
    truth_xy: np.ndarray  # UTM
    truth_yaw: np.ndarray
    odom: SimpleNamespace
    gps_t: np.ndarray
    gps_en: np.ndarray
    gps_hdop: np.ndarray
    gps_fix: np.ndarray
    outlier: np.ndarray
    heading_t: np.ndarray
    heading_yaw: np.ndarray
    compass_offset_rad: float


def eq16(dsl: np.ndarray, dsr: np.ndarray, b: float, x0: float, y0: float, yaw0: float):
    """Dead reckoning, paper eq. 16 (test-side truth generation)."""
    ds = 0.5 * (dsl + dsr)
    dth = (dsr - dsl) / b
    th = yaw0 + np.concatenate(([0.0], np.cumsum(dth)))
    mid = th[:-1] + 0.5 * dth
    x = x0 + np.concatenate(([0.0], np.cumsum(ds * np.cos(mid))))
    y = y0 + np.concatenate(([0.0], np.cumsum(ds * np.sin(mid))))
    return x, y, th


def make_drive(seed: int, duration_s: float = 300.0, *, still_s: float = 10.0, radius_err_left: float = 0.0,
               radius_err_right: float = 0.0, track_cfg_m: float = TRACK_M, outlier_rate: float = 0.01,
               wander_m: float = 1.0, gps_white_m: float = 1.5, wheel_noise_m: float = 0.0003,
               compass_offset_deg: float = -43.0, start_yaw: float = 2.5) -> Drive:
    rng = np.random.default_rng(seed)
    dt = 0.01
    n = int(duration_s / dt) + 1
    t = 100.0 + np.arange(n) * dt  # the clock need not start at zero
    # speed: still, then segments of random cruise speed with smooth transitions, a stop in the middle
    v_target = np.zeros(n)
    seg_t = still_s
    while seg_t < duration_s:
        length = rng.uniform(15.0, 40.0)
        i0, i1 = int(seg_t / dt), min(n, int((seg_t + length) / dt))
        v_target[i0:i1] = 0.0 if rng.random() < 0.12 else rng.uniform(3.0, 12.0)
        seg_t += length
    v = np.zeros(n)
    for i in range(1, n):  # first-order lag, |accel| <= 2 m/s^2
        v[i] = v[i - 1] + np.clip((v_target[i] - v[i - 1]) * 0.5, -2.0, 2.0) * dt
    # yaw rate: smoothed random turns, bounded lateral acceleration
    w_raw = np.repeat(rng.normal(0.0, 0.25, n // 500 + 1), 500)[:n]
    kern = np.ones(300) / 300
    w = np.convolve(w_raw, kern, mode="same")
    w = np.clip(w, -3.0 / np.maximum(v, 0.5), 3.0 / np.maximum(v, 0.5)) * (v > 0.05)
    yaw = start_yaw + np.concatenate(([0.0], np.cumsum(w[:-1] * dt)))
    x = np.concatenate(([0.0], np.cumsum(v[:-1] * np.cos(yaw[:-1]) * dt)))
    y = np.concatenate(([0.0], np.cumsum(v[:-1] * np.sin(yaw[:-1]) * dt)))
    truth_xy = np.stack((x, y), 1) + ORIGIN
    # wheels: true distances, measured with the configured (wrong) radius and a little noise
    vl, vr = v - w * TRACK_M / 2, v + w * TRACK_M / 2
    dsl = vl[:-1] * dt * (1 + radius_err_left) + rng.normal(0, wheel_noise_m, n - 1) * (v[:-1] > 0.05)
    dsr = vr[:-1] * dt * (1 + radius_err_right) + rng.normal(0, wheel_noise_m, n - 1) * (v[:-1] > 0.05)
    # GPS at 5 Hz
    gi = np.arange(40, n, 20)  # t = 100.4, 100.6, ...
    gps_t = t[gi]
    m = len(gi)
    a = math.exp(-0.2 / 30.0)
    wander = np.zeros((m, 2))
    for k in range(1, m):
        wander[k] = a * wander[k - 1] + math.sqrt(1 - a * a) * wander_m * rng.normal(size=2)
    gps = truth_xy[gi] + rng.normal(0, gps_white_m, (m, 2)) + wander
    outlier = rng.random(m) < outlier_rate
    ang = rng.uniform(0, 2 * np.pi, m)
    gps[outlier] += 40.0 * np.stack((np.cos(ang), np.sin(ang)), 1)[outlier]
    fix = np.ones(m)
    nofix = rng.random(m) < 0.005
    fix[nofix] = 0
    gps[nofix] = ORIGIN  # garbage where there is no fix
    hdop = np.full(m, 1.2)
    # compass at 50 Hz: offset, slow wander (several degrees), white noise, wrapped to (-pi, pi]
    hi = np.arange(0, n, 2)
    off = math.radians(compass_offset_deg)
    wander_c = np.radians(3.0) * np.sin(2 * np.pi * t[hi] / 180.0 + rng.uniform(0, 6))
    head = yaw[hi] + off + wander_c + rng.normal(0, math.radians(1.0), len(hi))
    head = np.angle(np.exp(1j * head))
    # dead reckoning anchored like the pipeline: first fix position, first compass heading
    x0, y0 = gps[0]
    dx, dy, dyaw = eq16(dsl, dsr, track_cfg_m, x0, y0, head[0])
    sl = np.concatenate(([0.0], np.cumsum(dsl)))
    sr = np.concatenate(([0.0], np.cumsum(dsr)))
    vv = np.concatenate(((dsl + dsr) / 2 / dt, [0.0]))
    ww = np.concatenate(((dsr - dsl) / track_cfg_m / dt, [0.0]))
    odom = SimpleNamespace(t=t, x_m=dx, y_m=dy, yaw_enu=np.angle(np.exp(1j * dyaw)), v_m_s=vv, yaw_rate_rad_s=ww,
                           s_left_m=sl, s_right_m=sr)
    return Drive(t, truth_xy, yaw, odom, gps_t, gps, hdop, fix, outlier & ~nofix, t[hi], head, off)


def truth_at(drive: Drive, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, drive.truth_t, drive.truth_xy[:, i]) for i in range(2)], 1)


def errors(drive: Drive, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.stack((x, y), 1) - truth_at(drive, t), axis=1)


def raw_gps_rmse(drive: Drive) -> float:
    ok = drive.gps_fix > 0
    e = errors(drive, drive.gps_t[ok], drive.gps_en[ok, 0], drive.gps_en[ok, 1])
    return float(np.sqrt(np.mean(e**2)))


def run(drive: Drive, cfg: FusionConfig, fn=fuse_online, track_m: float = TRACK_M):
    return fn(drive.odom, drive.gps_t, drive.gps_en[:, 0], drive.gps_en[:, 1], drive.gps_hdop, drive.heading_t,
              drive.heading_yaw, cfg, track_m, gps_fix=drive.gps_fix)


@pytest.fixture(scope="module")
def drive() -> Drive:
    return make_drive(seed=7, duration_s=300.0)


@pytest.fixture(scope="module")
def online(drive: Drive):
    return run(drive, FusionConfig(mode="online"))


@pytest.fixture(scope="module")
def paper(drive: Drive):
    return run(drive, FusionConfig(mode="paper"), fuse_batch)


def test_simulated_drive_has_what_the_tests_need(drive: Drive) -> None:
    assert drive.outlier.sum() >= 8  # 1 % of 1500 fixes, 40 m each
    e = errors(drive, drive.gps_t, drive.gps_en[:, 0], drive.gps_en[:, 1])
    assert np.all(e[drive.outlier] > 30)
    wrapped = np.angle(np.exp(1j * drive.truth_yaw))
    assert np.any(np.abs(np.diff(wrapped)) > np.pi)  # it turns through the +-pi wrap
    assert np.any(np.abs(np.diff(drive.heading_yaw)) > np.pi)  # and so does the compass


def test_online_rmse_half_of_raw_gps_and_no_outlier_pull(drive: Drive, online) -> None:
    raw = raw_gps_rmse(drive)
    # the poses published in real time at each fix
    e = errors(drive, online["published_t"], online["published_x_m"], online["published_y_m"])
    rmse = float(np.sqrt(np.mean(e**2)))
    assert rmse <= 0.5 * raw, (rmse, raw)
    assert e.max() <= 8.0, e.max()
    assert len(online["published_t"]) == len(drive.gps_t)  # one per fix (those without a fix: propagated)
    # the fixed-lag smoothed trajectory
    e = errors(drive, online["t"], online["x_m"], online["y_m"])
    assert float(np.sqrt(np.mean(e**2))) <= 0.5 * raw
    assert e.max() <= 8.0, e.max()
    assert online["smoothed"].all()
    d = online["diagnostics"]
    # every 40 m outlier after the start was gated out (each rejection counted)
    assert d["rejected"]["gate"] + d["rejected"]["init_outlier"] >= int(drive.outlier.sum()) - 1
    assert d["rejected"]["no_fix"] == int((drive.gps_fix == 0).sum())
    assert d["fixes_used"] + d["fixes_rejected"] == len(drive.gps_t)


def test_paper_rmse_half_of_raw_gps_and_no_outlier_pull(drive: Drive, paper) -> None:
    e = errors(drive, paper["t"], paper["x_m"], paper["y_m"])
    rmse = float(np.sqrt(np.mean(e**2)))
    raw = raw_gps_rmse(drive)
    assert rmse <= 0.5 * raw, (rmse, raw)
    assert e.max() <= 8.0, e.max()
    # the paper graph has a state per 100 Hz odometry sample plus the fix states
    assert len(paper["t"]) >= len(drive.odom.t)
    assert paper["is_fix"].sum() == int((drive.gps_fix > 0).sum())
    assert np.all(np.diff(paper["t"]) >= 0)


def test_batch_and_online_agree(drive: Drive, online, paper) -> None:
    """The online fixed-lag smoother's estimate of each fix state (when it leaves the 30 s window) and the batch
    Gauss-Newton solution of the paper graph agree: the same factors, pre-integrated or not."""
    fix_t = paper["t"][paper["is_fix"]]
    bx, by = paper["x_m"][paper["is_fix"]], paper["y_m"][paper["is_fix"]]
    t = online["t"]
    idx = np.minimum(np.searchsorted(fix_t, t), len(fix_t) - 1)
    ok = np.abs(fix_t[idx] - t) < 1e-6
    assert ok.sum() > 0.95 * len(fix_t)
    d = np.hypot(bx[idx[ok]] - online["x_m"][ok], by[idx[ok]] - online["y_m"][ok])
    assert float(np.sqrt(np.mean(d**2))) <= 0.5, float(np.sqrt(np.mean(d**2)))
    # the poses published in real time (filtered: no later data) are further from the smoothed batch solution
    pt = online["published_t"]
    idx = np.minimum(np.searchsorted(fix_t, pt), len(fix_t) - 1)
    ok = (np.abs(fix_t[idx] - pt) < 1e-6) & (pt > online["diagnostics"]["init_t"])
    d = np.hypot(bx[idx[ok]] - online["published_x_m"][ok], by[idx[ok]] - online["published_y_m"][ok])
    assert float(np.sqrt(np.mean(d**2))) <= 1.0, float(np.sqrt(np.mean(d**2)))


def test_yaw_through_the_wrap_and_compass_offset(drive: Drive, online) -> None:
    d = online["diagnostics"]
    assert d["initialised"]
    t0 = d["init_t"]
    pt = online["published_t"]
    sel = pt > t0
    truth_yaw = np.interp(pt[sel], drive.truth_t, np.unwrap(drive.truth_yaw))
    err = np.angle(np.exp(1j * (online["published_yaw_enu"][sel] - truth_yaw)))
    assert np.degrees(np.median(np.abs(err))) < 3.0
    assert np.degrees(np.abs(err)).max() < 15.0
    # the smoothed trajectory has the right yaw from the start (the states before the smoother started too)
    truth_yaw = np.interp(online["t"], drive.truth_t, np.unwrap(drive.truth_yaw))
    err = np.angle(np.exp(1j * (online["yaw_enu"] - truth_yaw)))
    assert np.degrees(np.median(np.abs(err))) < 3.0
    assert abs(d["compass_offset_deg"] - math.degrees(drive.compass_offset_rad)) < 6.0
    for yaw in (online["yaw_enu"], online["published_yaw_enu"]):
        assert np.all(yaw >= -np.pi) and np.all(yaw < np.pi)


def test_calibration_recovers_a_one_percent_radius_error() -> None:
    # 600 s, 3-4 km: with 1 m of GPS wander the drive's length bounds what any estimator can do (seeds 1-10:
    # worst 0.18 %, rms 0.10 %)
    drv = make_drive(seed=2, duration_s=600.0, radius_err_left=0.01)
    cal = calibrate(drv.odom, drv.gps_t, drv.gps_en[:, 0], drv.gps_en[:, 1], drv.gps_hdop, drv.heading_t,
                    drv.heading_yaw, TRACK_M, FusionConfig(calibrate=True), gps_fix=drv.gps_fix)
    # measured distances were 1 % long on the left: the true scale is 1/1.01
    assert abs(cal["radius_scale_left"] - 1 / 1.01) < 0.002, cal
    assert abs(cal["radius_scale_right"] - 1.0) < 0.002, cal
    assert abs(cal["track_width_m"] - TRACK_M) < 0.03 * TRACK_M, cal
    assert cal["reliable"] and cal["applied"]
    assert cal["sigma_radius_scale_left"] < 0.003
    # applied: dead reckoning re-integrated from the wheel distances with the calibration, then fused
    odom = reintegrate(drv.odom, cal)
    calibrated = fuse_online(odom, drv.gps_t, drv.gps_en[:, 0], drv.gps_en[:, 1], drv.gps_hdop, drv.heading_t,
                             drv.heading_yaw, FusionConfig(), cal["track_width_m"], gps_fix=drv.gps_fix)
    e = errors(drv, calibrated["t"], calibrated["x_m"], calibrated["y_m"])
    assert float(np.sqrt(np.mean(e**2))) < 0.4 * raw_gps_rmse(drv)
    # uncalibrated, the 1 % difference between the wheels turns dead reckoning by 0.4 deg per metre: the fusion
    # follows GPS (worse, but no divergence and no re-initialisation)
    plain = run(drv, FusionConfig())
    assert plain["diagnostics"]["reinit"] == 0
    e = errors(drv, plain["published_t"], plain["published_x_m"], plain["published_y_m"])
    assert e.max() < 15.0


def test_chunking_does_not_change_the_result() -> None:
    drv = make_drive(seed=3, duration_s=60.0, still_s=2.0)

    def feed(chunk: int) -> list:
        f = OnlineFusion(FusionConfig(), TRACK_M)
        od = drv.odom
        out = []
        i = 0
        hi = 0
        for k, t in enumerate(drv.gps_t):
            j = int(np.searchsorted(od.t, t)) + 1
            while i < j:
                e = min(i + chunk, j)
                f.add_odometry(SimpleNamespace(**{n: getattr(od, n)[i:e] for n in vars(od)}))
                i = e
            while hi < len(drv.heading_t) and drv.heading_t[hi] <= t:
                f.add_heading(drv.heading_t[hi], drv.heading_yaw[hi])
                hi += 1
            p = f.add_gps(t, *drv.gps_en[k], drv.gps_hdop[k], int(drv.gps_fix[k]))
            out.append(None if p is None else (p.x_m, p.y_m, p.yaw_enu, p.sigma_x_m))
        return out

    a, b = feed(1), feed(7)
    assert a == b
    assert sum(p is not None for p in a) > 0.9 * len(a)


def test_pose_at_propagates_with_odometry(drive: Drive) -> None:
    f = OnlineFusion(FusionConfig(), TRACK_M)
    od = drive.odom
    stop = int(np.searchsorted(drive.gps_t, 200.0))
    i = 0
    for k in range(stop):
        t = drive.gps_t[k]
        j = int(np.searchsorted(od.t, t)) + 1
        f.add_odometry(SimpleNamespace(**{n: getattr(od, n)[i:j] for n in vars(od)}))
        i = j
        f.add_gps(t, *drive.gps_en[k], 1.2, int(drive.gps_fix[k]))
    t_fix = drive.gps_t[stop - 1]
    j = int(np.searchsorted(od.t, t_fix + 0.5)) + 1
    f.add_odometry(SimpleNamespace(**{n: getattr(od, n)[i:j] for n in vars(od)}))
    at_fix = f.pose_at(t_fix)
    later = f.pose_at(t_fix + 0.5)
    assert at_fix is not None and later is not None
    moved = math.hypot(later.x_m - at_fix.x_m, later.y_m - at_fix.y_m)
    truth = truth_at(drive, np.array([t_fix, t_fix + 0.5]))
    assert abs(moved - float(np.linalg.norm(truth[1] - truth[0]))) < 0.3
    assert later.sigma_x_m >= at_fix.sigma_x_m * 0.999 or later.sigma_y_m >= at_fix.sigma_y_m * 0.999
    assert errors(drive, np.array([later.t]), np.array([later.x_m]), np.array([later.y_m]))[0] < 5.0


def test_dead_reckoning_reanchored_mid_stream(drive: Drive, online) -> None:
    """The pipeline may re-anchor dead reckoning (set_origin) after odometry has started: poses jump."""
    od = drive.odom
    i_jump = int(np.searchsorted(od.t, 150.0))
    jumped = SimpleNamespace(**{n: getattr(od, n).copy() for n in vars(od)})
    jumped.x_m[i_jump:] += 1234.0
    jumped.y_m[i_jump:] -= 321.0
    jumped.yaw_enu[i_jump:] = np.angle(np.exp(1j * (jumped.yaw_enu[i_jump:] + 1.0)))
    # rotate the rest of the trajectory about the jump point too
    c, s = math.cos(1.0), math.sin(1.0)
    px, py = jumped.x_m[i_jump], jumped.y_m[i_jump]
    dx, dy = jumped.x_m[i_jump:] - px, jumped.y_m[i_jump:] - py
    jumped.x_m[i_jump:], jumped.y_m[i_jump:] = px + c * dx - s * dy, py + s * dx + c * dy
    out = fuse_online(jumped, drive.gps_t, drive.gps_en[:, 0], drive.gps_en[:, 1], drive.gps_hdop, drive.heading_t,
                      drive.heading_yaw, FusionConfig(), TRACK_M, gps_fix=drive.gps_fix)
    assert out["diagnostics"]["odom_rebases"] == 1
    d = np.hypot(out["published_x_m"] - online["published_x_m"], out["published_y_m"] - online["published_y_m"])
    assert d.max() < 0.5


def test_hdop_and_uere_weighting() -> None:
    drv = make_drive(seed=5, duration_s=60.0, still_s=2.0)
    drv.gps_hdop[1::10] = 5.0  # above max_hdop: dropped, counted
    out = run(drv, FusionConfig(gps_uere_m=1.0, max_hdop=3.0))
    d = out["diagnostics"]
    assert d["rejected"]["hdop"] == len(drv.gps_hdop[1::10])
    assert len(out["published_t"]) == len(drv.gps_t)  # a pose is still published at every fix
    # sigma = hdop x UERE (1.2 m here) instead of the paper's 5 m: the fused pose is more certain
    paper_sigma = run(drv, FusionConfig(max_hdop=3.0))
    assert np.median(out["published_sigma_x_m"]) < 0.6 * np.median(paper_sigma["published_sigma_x_m"])


def test_bounded_window_over_a_long_drive() -> None:
    """Memory of the fixed-lag smoother stays bounded: variables in the window do not grow with the drive."""
    drv = make_drive(seed=9, duration_s=400.0, still_s=2.0)
    f = OnlineFusion(FusionConfig(lag_s=10.0), TRACK_M)
    od = drv.odom
    i = 0
    sizes = []
    for k, t in enumerate(drv.gps_t):
        j = int(np.searchsorted(od.t, t)) + 1
        f.add_odometry(SimpleNamespace(**{n: getattr(od, n)[i:j] for n in vars(od)}))
        i = j
        f.add_gps(t, *drv.gps_en[k], 1.2, int(drv.gps_fix[k]))
        if f.initialised and k % 100 == 0:
            sizes.append(f._smoother.calculateEstimate().size())
    assert max(sizes) <= 10.0 * 5 + 10  # ~lag x GPS rate, never the whole drive
    assert len(f.history) == 0
    assert f.diagnostics()["update_ms"]["count"] > 1500
    assert isinstance(f._smoother, gtsam.IncrementalFixedLagSmoother)


def test_real_drive_fused_beats_raw_gps(real_drive: Path) -> None:
    """The real WID drive (not made by us): compass 43 deg off course, radius 2.7 % off, 55 s parked first."""
    from inertial_gateway.config import FilterConfig
    from inertial_gateway.drive import read_drive
    from inertial_gateway.gnss import UtmProjector
    from inertial_gateway.pipeline import OdometryPipeline

    drv = read_drive(real_drive)
    gps, head, truth = drv.gps, drv.heading, drv.truth
    assert head is not None and truth is not None
    east, north = UtmProjector().to_utm(gps.lat_deg, gps.lon_deg)
    pipe = OdometryPipeline(drv.vehicle, FilterConfig(), drv.imu.sample_rate_hz())
    pipe.set_origin(float(east[0]), float(north[0]), float(head.yaw_enu[0]))
    odom = pipe.run(drv.imu.t, drv.imu.wheel, drv.imu.gyro_rad_s).odom
    args = (odom, gps.t, east, north, gps.hdop, head.t, head.yaw_enu)

    def rmse(t: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
        e = np.hypot(x - np.interp(t, truth.t, truth.x_m), y - np.interp(t, truth.t, truth.y_m))
        return float(np.sqrt(np.mean(e**2)))

    raw = rmse(gps.t, east, north)
    online = fuse_online(*args, FusionConfig(), drv.vehicle.track_width_m, gps_fix=gps.fix)
    paper = fuse_batch(*args, FusionConfig(mode="paper"), drv.vehicle.track_width_m, gps_fix=gps.fix)
    assert rmse(online["published_t"], online["published_x_m"], online["published_y_m"]) < 0.7 * raw
    assert rmse(online["t"], online["x_m"], online["y_m"]) < 0.5 * raw
    assert rmse(paper["t"], paper["x_m"], paper["y_m"]) < 0.5 * raw
    # the compass offset (heading - course, about +43 deg here) is found
    assert 35.0 < online["diagnostics"]["compass_offset_deg"] < 55.0


def test_memory_bounded_without_fixes() -> None:
    """Odometry and compass for a long time with no GPS at all (receiver dead): buffers stay bounded."""
    drv = make_drive(seed=4, duration_s=1200.0, still_s=2.0)
    f = OnlineFusion(FusionConfig(), TRACK_M)
    od = drv.odom
    for i in range(0, len(od.t), 10):
        f.add_odometry(SimpleNamespace(**{n: getattr(od, n)[i:i + 10] for n in vars(od)}))
    for t, y in zip(drv.heading_t, drv.heading_yaw, strict=True):
        f.add_heading(float(t), float(y))
    assert len(f._odom) < 200 * 10 + 5.0 * 100 + 100
    assert len(f._heading_t) < 20001
    assert f.pose_at(float(od.t[-1])) is None  # nothing to say without a fix
    p = f.add_gps(float(drv.gps_t[-1]), *drv.gps_en[-1], 1.2, 1)
    assert p is not None and p.sigma_yaw_rad == pytest.approx(math.pi)
