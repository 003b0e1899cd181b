"""The estimation pipeline (pipeline.py) on the real speedcore estimators: chunking invariance, standstill bias
initialisation, both rate filters, the output grid, radio gaps, the sample rate taken from the data, and the heading
from the in-plane yaw rates (issue 12).

Drives: the real WID trial-10 drive (120 Hz), seeded simulated drives (sim.simulate, 1660 Hz, with radio losses),
and small synthetic wheels generated here where a test needs a bias or a gap it controls exactly."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from inertial_gateway.config import FilterConfig, VehicleConfig, WheelConfig
from inertial_gateway.interchange import read_imu
from inertial_gateway.pipeline import (
    GAP_BRIDGE_S,
    SILENT_WHEEL_S,
    OdometryBatch,
    OdometryEstimator,
    OdometryOutput,
    SpeedBatch,
    WheelEstimator,
)
from inertial_gateway.sim import model as sim

RADIUS_M = 0.1651


@pytest.fixture(scope="module")
def short_sim() -> sim.Drive:
    """The quick simulated Husky drive at the paper's 1660 Hz, with packet losses and timestamp jitter."""
    return sim.simulate("short", seed=5, rate_hz=1660.0, keep_components=False)


def _synthetic_wheel(
    rate_hz: float,
    segments: list[tuple[float, float, tuple[float, float, float]]],
    axle_axis: str = "+z",
    noise_rad_s: float = 0.005,
    seed: int = 0,
    t0: float = 100.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rim gyro through segments of (duration_s, wheel rate rad/s, 3-axis bias rad/s); ramps of 0.5 s between
    rates. Returns t, gyro (N, 3), true wheel rate (N)."""
    rng = np.random.default_rng(seed)
    n_total = round(sum(d for d, _, _ in segments) * rate_hz)
    t_rel = np.arange(n_total) / rate_hz
    omega = np.zeros(n_total)
    bias = np.zeros((n_total, 3))
    start = 0.0
    prev = segments[0][1]
    for dur, w, b in segments:
        sel = (t_rel >= start) & (t_rel < start + dur)
        ramp = np.clip((t_rel[sel] - start) / 0.5, 0.0, 1.0)
        omega[sel] = prev + (w - prev) * ramp
        bias[sel] = b
        prev = w
        start += dur
    k = "xyz".index(axle_axis[1])
    sign = -1.0 if axle_axis[0] == "-" else 1.0
    g = bias + noise_rad_s * rng.standard_normal((n_total, 3))
    g[:, k] += sign * omega
    return t0 + t_rel, g, omega


def _assert_outputs_equal(a: OdometryOutput, b: OdometryOutput) -> None:
    for w in ("left", "right"):
        for f in ("t", "omega_rad_s", "bias_rad_s", "speed_m_s"):
            x, y = getattr(a.speeds[w], f), getattr(b.speeds[w], f)
            assert x.shape == y.shape and np.array_equal(x, y), (w, f)
    for f in dataclasses.fields(a.odom):
        x, y = getattr(a.odom, f.name), getattr(b.odom, f.name)
        assert x.shape == y.shape and np.array_equal(x, y), f.name


def _feed_chunks(pipe: OdometryEstimator, t: np.ndarray, w: np.ndarray, g: np.ndarray, sizes: list[int]) -> OdometryOutput:
    outs, i = [], 0
    for s in sizes:
        outs.append(pipe.feed(t[i : i + s], w[i : i + s], g[i : i + s]))
        i += s
    assert i >= len(t)
    return OdometryOutput.concat(outs)


# ---------------------------------------------------------------------------------------------- chunking


@pytest.mark.parametrize("kind", ["kf", "rls"])
def test_one_feed_and_random_chunks_give_identical_arrays_real_drive(real_drive: Path, kind: str) -> None:
    from inertial_gateway.config import load_vehicle

    imu = read_imu(real_drive / "imu.csv")
    vehicle = load_vehicle(real_drive / "vehicle.toml")
    filt = FilterConfig(kind=kind)
    rates = imu.sample_rate_hz()
    one = OdometryEstimator(vehicle, filt, rates)
    a = one.feed(imu.t, imu.wheel, imu.gyro_rad_s)
    rng = np.random.default_rng(1)
    sizes = list(rng.integers(1, 400, size=len(imu) // 100 + 10))
    sizes += [len(imu)]
    many = OdometryEstimator(vehicle, filt, rates)
    b = _feed_chunks(many, imu.t, imu.wheel, imu.gyro_rad_s, sizes)
    assert len(a.odom) > 11000 and len(a.speeds["left"]) > 11000
    _assert_outputs_equal(a, b)
    assert one.diagnostics() == many.diagnostics()
    # the drive has standstills: the bias was initialised on both wheels
    assert all(one.diagnostics()["wheels"][w]["bias_reseeds"] >= 1 for w in ("left", "right"))


def test_one_feed_and_random_chunks_give_identical_arrays_simulated(short_sim: sim.Drive) -> None:
    imu = short_sim.imu
    filt = FilterConfig()
    one = OdometryEstimator(short_sim.vehicle, filt, short_sim.rate_hz)
    a = one.feed(imu.t, imu.wheel, imu.gyro_rad_s)
    rng = np.random.default_rng(2)
    # mostly small chunks (as the daemon's serial reads), some single samples, some large
    sizes = list(rng.choice([1, 3, 8, 37, 250, 5000], size=4000, p=[0.1, 0.2, 0.3, 0.2, 0.15, 0.05]))
    sizes += [len(imu.t)]
    many = OdometryEstimator(short_sim.vehicle, filt, short_sim.rate_hz)
    b = _feed_chunks(many, imu.t, imu.wheel, imu.gyro_rad_s, sizes)
    _assert_outputs_equal(a, b)
    assert one.diagnostics() == many.diagnostics()
    assert one.diagnostics()["wheels"]["left"]["gaps"] > 0  # the simulated radio lost packets


# ---------------------------------------------------------------------------------------------- standstill


def test_standstill_initialises_and_reseeds_the_bias_and_cruising_is_not_standstill() -> None:
    rate = 1660.0
    b1 = (0.012, -0.03, 0.15)  # axle (z) bias 0.15 rad/s = 8.6 deg/s, a large MEMS zero-rate offset
    b2 = (0.010, -0.02, 0.11)  # the bias moved while driving: the second stop must pick it up
    segs = [(4.0, 0.0, b1), (6.0, 12.0, b1), (4.0, 0.0, b2), (6.0, 12.0, b2)]
    t, g, _ = _synthetic_wheel(rate, segs, axle_axis="+z")
    wheel = WheelConfig(radius_m=RADIUS_M, axle_axis="+z")
    wp = WheelEstimator("left", wheel, FilterConfig(), rate)
    out = wp.feed(t, g)
    d = wp.diagnostics()
    reseeds = d["bias_reseed_list"]
    assert len(reseeds) == 2, reseeds
    # re-seeded when each standstill ended, with the bias of that standstill
    assert abs(reseeds[0][0] - (t[0] + 4.0)) < 0.1 and abs(reseeds[1][0] - (t[0] + 14.0)) < 0.1
    assert abs(reseeds[0][1] - 0.15) < 1e-3
    assert abs(reseeds[1][1] - 0.11) < 1e-3
    rel = out.t - t[0]
    # standing: zero speed (after the 1 s detection window), the bias output is the standstill estimate
    # standing from the start (seen after 0.1 s) and from 10.5 s (seen once the 1 s window is quiet)
    still = ((rel > 0.11) & (rel < 3.9)) | ((rel > 11.55) & (rel < 13.9))
    assert np.all(out.speed_m_s[still] == 0.0)
    assert np.all(np.abs(out.bias_rad_s[(rel > 2.0) & (rel < 3.9)] - 0.15) < 2e-3)
    # cruising at a constant 12 rad/s is quiet too but far from the bias: not standstill
    assert 6.0 < d["standstill_s"] < 6.8  # (4 - 0.1 s) + (4 - 0.5 s ramp - 1 s window)
    for a, b in ((5.0, 9.9), (15.0, 19.9)):
        cruise = (rel > a) & (rel < b)
        assert abs(np.mean(out.speed_m_s[cruise]) / (12.0 * RADIUS_M) - 1.0) < 1e-3
    # after the second stop the rate filter uses the new bias: an old one would read 0.04 rad/s too fast
    assert np.all(np.abs(out.bias_rad_s[(rel > 15.0) & (rel < 19.9)] - 0.11) < 2e-3)


def test_a_stop_shorter_than_bias_init_min_s_does_not_reseed() -> None:
    rate = 1660.0
    b = (0.0, 0.0, 0.05)
    segs = [(4.0, 0.0, b), (3.0, 10.0, b), (1.5, 0.0, b), (3.0, 10.0, b)]
    t, g, _ = _synthetic_wheel(rate, segs)
    wp = WheelEstimator("left", WheelConfig(radius_m=RADIUS_M, axle_axis="+z"), FilterConfig(), rate)
    wp.feed(t, g)
    assert wp.diagnostics()["bias_reseeds"] == 1


# ---------------------------------------------------------------------------------------------- filters


def test_kf_and_rls_both_track_the_simulated_wheel_speeds(short_sim: sim.Drive) -> None:
    imu = short_sim.imu
    got = {}
    for kind in ("kf", "rls"):
        pipe = OdometryEstimator(short_sim.vehicle, FilterConfig(kind=kind), short_sim.rate_hz)
        out = pipe.feed(imu.t, imu.wheel, imu.gyro_rad_s)
        for w, v_true in (("left", short_sim.truth_v_left), ("right", short_sim.truth_v_right)):
            b = out.speeds[w]
            vt = np.interp(b.t, short_sim.truth_t, v_true)
            moving = vt > 0.1
            # the simulated tyre rolls 2.7 % below its nominal radius and the gyro has its own scale error: a
            # static scale that the self-calibration finds (docs/calibration.md); the filter's tracking is the rest
            scale = float(np.dot(vt, b.speed_m_s) / np.dot(b.speed_m_s, b.speed_m_s))
            assert 0.95 < scale < 1.0
            rmse = float(np.sqrt(np.mean((scale * b.speed_m_s - vt) ** 2)))
            mean_speed = float(vt[moving].mean())
            got[(kind, w)] = (rmse, b.speed_m_s)
            # measured: KF 0.2 %, RLS (forgetting 0.99: 60 ms memory) 0.3 % of the mean speed
            assert rmse < 0.006 * mean_speed, (kind, w, rmse)
    assert not np.array_equal(got[("kf", "left")][1], got[("rls", "left")][1])


# ---------------------------------------------------------------------------------------------- grid and rate


@pytest.mark.parametrize("rate_hz,out_hz", [(120.0, 100.0), (1660.0, 100.0), (208.0, 250.0)])
def test_outputs_sit_on_the_output_grid_whatever_the_sample_rate(rate_hz: float, out_hz: float) -> None:
    segs = [(3.0, 0.0, (0.0, 0.0, 0.01)), (5.0, 8.0, (0.0, 0.0, 0.01))]
    t_l, g_l, _ = _synthetic_wheel(rate_hz, segs, "+z", seed=1, t0=1000.0037)
    t_r, g_r, _ = _synthetic_wheel(rate_hz, segs, "-z", seed=2, t0=1000.0041)
    t = np.concatenate([t_l, t_r])
    w = np.concatenate([np.zeros(t_l.size, np.uint8), np.ones(t_r.size, np.uint8)])
    g = np.concatenate([g_l, g_r])
    order = np.argsort(t, kind="stable")
    vehicle = VehicleConfig(track_width_m=0.555, left=WheelConfig(RADIUS_M, "+z", 0), right=WheelConfig(RADIUS_M, "-z", 1))
    pipe = OdometryEstimator(vehicle, FilterConfig(output_rate_hz=out_hz), rate_hz)
    out = pipe.feed(t[order], w[order], g[order])
    # odometry on the grid j / rate; speeds average the grid intervals [j, j + 1] / rate, stamped at their centres
    for series, half in ((out.speeds["left"].t, 0.5), (out.speeds["right"].t, 0.5), (out.odom.t, 0.0)):
        j = np.rint(series * out_hz - half)
        assert np.array_equal(series, (j + half) / out_hz)
        assert np.all(np.diff(j) == 1)
        assert series[0] - half / out_hz >= 1000.0037 and series[-1] + half / out_hz <= t.max()
    # speed = omega * radius, and cruising reads 8 rad/s
    b = out.speeds["left"]
    assert np.allclose(b.speed_m_s, b.omega_rad_s * RADIUS_M, rtol=0, atol=1e-12)
    cruise = b.t > 1000.0037 + 4.0
    assert abs(np.mean(b.omega_rad_s[cruise]) - 8.0) < 0.02
    assert abs(pipe.diagnostics()["wheels"]["left"]["measured_rate_hz"] - rate_hz) < 0.01 * rate_hz


# ---------------------------------------------------------------------------------------------- gaps


def _drop(imu: sim.ImuTable, wheel: int, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keep = ~((imu.wheel == wheel) & (imu.t > t0) & (imu.t < t1))
    return imu.t[keep], imu.wheel[keep], imu.gyro_rad_s[keep]


def test_a_long_radio_gap_is_reported_and_holds_distance_without_inventing_a_turn(short_sim: sim.Drive) -> None:
    imu = short_sim.imu
    t_gap = (6.5, 8.0)  # 1.5 s without the left wheel, driving straight at 1.8 m/s
    t, w, g = _drop(imu, 0, *t_gap)
    pipe = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz)
    out = pipe.feed(t, w, g)
    d = pipe.diagnostics()
    left = d["wheels"]["left"]
    assert left["long_gaps"] == 1 and d["wheels"]["right"]["long_gaps"] == 0
    (g0, g1), = left["long_gap_list"]
    assert t_gap[0] - 0.01 < g0 <= t_gap[0] and t_gap[1] <= g1 < t_gap[1] + 0.01
    # no speed output inside the gap, outputs on both sides
    sl = out.speeds["left"].t
    assert not np.any((sl > t_gap[0] + 0.01) & (sl < t_gap[1] - 0.01))
    assert np.any(sl < t_gap[0]) and np.any(sl > t_gap[1])
    od = out.odom
    assert np.all(np.diff(np.rint(od.t * 100)) == 1)  # the odometry grid continues through the gap
    inside = (od.t > g0 + 0.02) & (od.t < g1 - 0.02)
    assert np.ptp(od.s_left_m[inside]) == 0.0  # the left wheel's distance is held
    assert np.ptp(od.s_right_m[inside]) > 1.0  # the right wheel kept measuring
    assert np.ptp(od.x_m[inside]) == 0.0 and np.ptp(od.yaw_enu[inside]) == 0.0  # pose held, no invented turn
    assert d["odometry"]["frozen_steps"] >= int((g1 - g0) * 100) - 1
    # the heading after the gap is that without the gap (holding one wheel while the other rolls 2.7 m would have
    # turned the track by 2.7 / 0.555 rad); the position lags by the distance driven in the gap
    ref = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz).feed(imu.t, imu.wheel, imu.gyro_rad_s)
    k = int(np.searchsorted(od.t, 9.0))
    assert ref.odom.t[k] == od.t[k]
    # (the reference's own differential drifts over those 2.7 m: the simulated wheels differ in scale by up to 0.5 %,
    # 2.7 x 0.005 / 0.555 = 0.024 rad)
    assert abs(od.yaw_enu[k] - ref.odom.yaw_enu[k]) < 0.03
    lag = math.hypot(ref.odom.x_m[k] - od.x_m[k], ref.odom.y_m[k] - od.y_m[k])
    assert 2.4 < lag < 3.0


def test_short_gaps_are_bridged_and_counted(short_sim: sim.Drive) -> None:
    imu = short_sim.imu
    t, w, g = _drop(imu, 1, 10.0, 10.0 + 0.8 * GAP_BRIDGE_S)
    pipe = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz)
    out = pipe.feed(t, w, g)
    right = pipe.diagnostics()["wheels"]["right"]
    assert right["long_gaps"] == 0
    base = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz)
    base.feed(imu.t, imu.wheel, imu.gyro_rad_s)
    assert right["gap_lost_s"] - base.diagnostics()["wheels"]["right"]["gap_lost_s"] > 0.7 * GAP_BRIDGE_S
    rt = out.speeds["right"].t
    assert np.any((rt > 10.05) & (rt < 10.0 + 0.8 * GAP_BRIDGE_S - 0.05))  # bridged: outputs inside the gap


def test_a_silent_wheel_does_not_stall_the_odometry(short_sim: sim.Drive) -> None:
    imu = short_sim.imu
    t, w, g = _drop(imu, 1, 20.0, 1e9)  # the right node dies at 20 s
    pipe = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz)
    out = pipe.feed(t, w, g)
    t_left_end = t[w == 0][-1]
    assert out.odom.t[-1] > t_left_end - 1.1  # advanced to within SILENT_WHEEL_S of the live wheel
    assert pipe.diagnostics()["odometry"]["held_outputs"]["right"] > 0
    after = out.odom.t > 20.05
    assert np.ptp(out.odom.x_m[after]) == 0.0  # pose held


def test_a_gap_longer_than_silent_wheel_s_gives_the_same_outputs_however_chunked(short_sim: sim.Drive) -> None:
    # the right wheel is silent for 1.6 s (> SILENT_WHEEL_S) and comes back: the odometry grid advances into the
    # gap while it is silent (pose held); feeding it at once must give the same arrays and counters
    imu = short_sim.imu
    t, w, g = _drop(imu, 1, 12.0, 12.0 + SILENT_WHEEL_S + 0.6)
    one = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz)
    a = one.feed(t, w, g)
    edges = [*np.searchsorted(t, np.arange(t[0], t[-1], 0.01)), len(t)]
    many = OdometryEstimator(short_sim.vehicle, FilterConfig(), short_sim.rate_hz)
    b = _feed_chunks(many, t, w, g, list(np.diff(edges)))
    _assert_outputs_equal(a, b)
    d = one.diagnostics()
    assert d == many.diagnostics()
    assert d["wheels"]["right"]["long_gaps"] == 1
    assert d["odometry"]["held_outputs"]["right"] > 0 and d["odometry"]["frozen_steps"] >= 150
    inside = (a.odom.t > 12.02) & (a.odom.t < 13.58)
    assert np.ptp(a.odom.x_m[inside]) == 0.0 and np.ptp(a.odom.s_right_m[inside]) == 0.0


def test_non_increasing_and_non_finite_samples_are_dropped_and_counted() -> None:
    segs = [(3.0, 0.0, (0.0, 0.0, 0.02)), (3.0, 5.0, (0.0, 0.0, 0.02))]
    t, g, _ = _synthetic_wheel(400.0, segs)
    t_bad = t.copy()
    g_bad = g.copy()
    t_bad[500] = t_bad[499]  # duplicate
    t_bad[900] = t_bad[850]  # backwards
    t_bad[1000] = np.nan
    g_bad[1100, 1] = np.inf
    wheel = WheelConfig(radius_m=RADIUS_M, axle_axis="+z")
    a = WheelEstimator("left", wheel, FilterConfig(), 400.0)
    out_a = a.feed(t_bad, g_bad)
    keep = np.ones(t.size, bool)
    keep[[500, 900, 1000, 1100]] = False
    b = WheelEstimator("left", wheel, FilterConfig(), 400.0)
    out_b = b.feed(t[keep], g[keep])
    assert a.diagnostics()["dropped_non_increasing"] == 4
    assert np.array_equal(out_a.speed_m_s, out_b.speed_m_s) and np.array_equal(out_a.t, out_b.t)


def test_bad_input_is_refused() -> None:
    pipe = OdometryEstimator(VehicleConfig(), FilterConfig(), 1660.0)
    with pytest.raises(ValueError, match="wheel_index"):
        pipe.feed(np.array([1.0]), np.array([2]), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="wheel_index"):
        pipe.feed(np.array([1.0]), np.array([256]), np.zeros((1, 3)))  # would wrap to 0 as uint8
    with pytest.raises(ValueError, match="length"):
        pipe.feed(np.array([1.0, 2.0]), np.array([0]), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        pipe.feed(np.array([1.0]), np.array([0]), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="sample_rate_hz"):
        WheelEstimator("left", WheelConfig(), FilterConfig(), 0.0)
    assert len(SpeedBatch.empty("left")) == 0
    assert math.isfinite(pipe.diagnostics()["odometry"]["track_width_m"])


# ---------------------------------------------------------------------------------------------- heading (issue 12)


def _drift_from_50_m(odom: OdometryBatch, truth: np.ndarray) -> float:
    """Max position error / distance travelled from 50 m on (%), the DR track started at the truth's position and
    turned so that its chord over the first 2-10 m of travel has the truth track's direction (docs/inplane.md)."""
    tx, ty = (np.interp(odom.t, truth["t"], truth[c]) for c in ("x", "y"))
    dist = np.r_[0.0, np.cumsum(np.hypot(np.diff(tx), np.diff(ty)))]
    i0, i1 = int(np.argmax(dist > 2.0)), int(np.argmax(dist > 10.0))
    dx, dy = odom.x_m - odom.x_m[0], odom.y_m - odom.y_m[0]
    off = math.atan2(ty[i1] - ty[i0], tx[i1] - tx[i0]) - math.atan2(dy[i1] - dy[i0], dx[i1] - dx[i0])
    x = tx[0] + math.cos(off) * dx - math.sin(off) * dy
    y = ty[0] + math.sin(off) * dx + math.cos(off) * dy
    m = dist >= 50.0
    return float(100.0 * np.max(np.hypot(x - tx, y - ty)[m] / dist[m]))


@pytest.mark.parametrize("name", ["wid-trial10", "wid-trial10-rim"])
def test_inplane_heading_removes_the_differential_drift_on_the_real_drives(real_drive: Path, name: str) -> None:
    """Issue 12: yaw_source auto (in-plane yaw rates of both wheels and the scale-corrected differential) against
    eq. 16's (v_R - v_L) / track, radius 0.292 m; without accelerometer, auto gives eq. 16 bit for bit."""
    from inertial_gateway.interchange import read_drive

    path = real_drive.parent / name
    drv = read_drive(path, accel=True)
    assert drv.imu.accel_m_s2 is not None
    scale = 0.292 / 0.30
    veh = dataclasses.replace(
        drv.vehicle,
        left=dataclasses.replace(drv.vehicle.left, radius_scale=scale),
        right=dataclasses.replace(drv.vehicle.right, radius_scale=scale),
    )
    truth = np.genfromtxt(path / "truth.csv", delimiter=",", names=True)
    rates = drv.imu.sample_rate_hz()
    imu = drv.imu

    diff = OdometryEstimator(veh, FilterConfig(), rates, yaw_source="differential")
    od_diff = diff.run(imu.t, imu.wheel, imu.gyro_rad_s, imu.accel_m_s2).odom
    auto = OdometryEstimator(veh, FilterConfig(), rates, yaw_source="auto")
    out = auto.run(imu.t, imu.wheel, imu.gyro_rad_s, imu.accel_m_s2)
    od = out.odom
    d_diff, d_auto = _drift_from_50_m(od_diff, truth), _drift_from_50_m(od, truth)
    assert d_diff > 5.0, d_diff  # 10-12 %: the wheels' relative scale
    assert d_auto < 1.5, d_auto  # about 1 %
    # the heading's uncertainty: finite variances, the accumulated one growing
    assert np.all(np.isfinite(od.yaw_rate_var) & (od.yaw_rate_var > 0))
    assert np.all(np.diff(od.yaw_var) >= 0) and od.yaw_var[-1] > 0
    diag = auto.diagnostics()
    heading = diag["odometry"]["heading"]
    assert heading["yaw_source"] == "auto" and heading["inplane_seen"] and heading["fit_steps"] > 3000
    assert abs(heading["relative_scale"]) < 0.01
    for w in ("left", "right"):
        ip = diag["wheels"][w]["inplane"]
        assert ip["locked"] and ip["saturated"] == 0 and 0.99 < ip["axle_scale"] <= 1.0
        assert diag["wheels"][w]["accel_samples"] == diag["wheels"][w]["samples"]
    assert "inplane" not in diff.diagnostics()["wheels"]["left"]  # differential: the diagnostics of eq. 16

    # without accelerometer: eq. 16, bit for bit (every column)
    plain = OdometryEstimator(veh, FilterConfig(), rates, yaw_source="auto").run(imu.t, imu.wheel, imu.gyro_rad_s)
    for c in ("t", "x_m", "y_m", "yaw_enu", "v_m_s", "yaw_rate_rad_s", "s_left_m", "s_right_m", "yaw_rate_var"):
        assert np.array_equal(getattr(plain.odom, c), getattr(od_diff, c)), c
    # chunked feeding with the accelerometer gives the same arrays
    many = OdometryEstimator(veh, FilterConfig(), rates, yaw_source="auto")
    rng = np.random.default_rng(3)
    outs, i = [], 0
    while i < len(imu):
        n = int(rng.integers(1, 300))
        outs.append(many.feed(imu.t[i : i + n], imu.wheel[i : i + n], imu.gyro_rad_s[i : i + n],
                              imu.accel_m_s2[i : i + n]))
        i += n
    _assert_outputs_equal(out, OdometryOutput.concat(outs))
    assert np.array_equal(OdometryOutput.concat(outs).odom.yaw_var, od.yaw_var)


def test_odometry_batch_heading_columns_default_to_nan_and_follow_concat_and_slice() -> None:
    cols = [np.arange(4.0) + k for k in range(8)]
    b = OdometryBatch(*cols)
    assert [f.name for f in dataclasses.fields(b)][-1] == "s_right_m"  # the pose columns only
    assert np.isnan(b.yaw_rate_var).all() and np.isnan(b.yaw_var).all() and b.yaw_var.shape == (4,)
    c = OdometryBatch(*cols, yaw_rate_var=np.full(4, 2.0), yaw_var=np.arange(4.0))
    j = OdometryBatch.concat([b, c])
    assert len(j) == 8 and np.isnan(j.yaw_var[:4]).all() and np.array_equal(j.yaw_var[4:], np.arange(4.0))
    s = j.slice(5, 7)
    assert np.array_equal(s.yaw_rate_var, [2.0, 2.0]) and np.array_equal(s.yaw_var, [1.0, 2.0])
    assert len(OdometryBatch.empty().yaw_var) == 0
    with pytest.raises(ValueError, match="yaw_source"):
        OdometryEstimator(VehicleConfig(), FilterConfig(), 1660.0, yaw_source="gyro")
    with pytest.raises(ValueError, match="accel_m_s2"):
        OdometryEstimator(VehicleConfig(), FilterConfig(), 1660.0, yaw_source="auto").feed(
            np.array([1.0]), np.array([0]), np.zeros((1, 3)), np.zeros((2, 3)))


def test_a_wheel_estimator_with_inplane_corrects_its_axle_rate_by_the_tilt(real_drive: Path) -> None:
    """The rim sensor of the right wheel sits 5.2 deg off the axle: its in-plane estimator finds the tilt, and the
    wheel's speed is its axle rate over cos(tilt) (eq. I15) once the tilt is known."""
    from inertial_gateway.interchange import read_drive

    drv = read_drive(real_drive.parent / "wid-trial10-rim", accel=True)
    assert drv.imu.accel_m_s2 is not None
    m = drv.imu.wheel == 1
    t, g, a = drv.imu.t[m], drv.imu.gyro_rad_s[m], drv.imu.accel_m_s2[m]
    wheel, rate = drv.vehicle.right, drv.imu.sample_rate_hz()["right"]
    plain = WheelEstimator("right", wheel, FilterConfig(), rate).feed(t, g, a)  # the accelerometer is ignored
    est = WheelEstimator("right", wheel, FilterConfig(), rate, inplane=True)
    out = est.feed(t, g, a)
    ip = est.diagnostics()["inplane"]
    assert ip["locked"] and abs(math.degrees(ip["tilt_rad"]) - 5.2) < 0.5, ip
    late = (out.t > out.t[-1] - 20.0) & (np.abs(plain.speed_m_s) > 2.0)
    ratio = out.speed_m_s[late] / plain.speed_m_s[late]
    assert np.allclose(ratio, 1.0 / ip["axle_scale"], rtol=2e-4), (ratio.min(), ratio.max(), ip["axle_scale"])
    assert "inplane" not in WheelEstimator("right", wheel, FilterConfig(), rate).diagnostics()
