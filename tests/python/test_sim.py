"""The simulator: reproducibility, the physics of each sensor model, the written drive layout, and the --serial
mode read back through real pseudo-terminals with real pyserial, the Rust frame decoder and pynmeagps."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyproj
import pytest
import serial
from pynmeagps import VALCKSUM, NMEAReader
from pynmeagps.nmeahelpers import calc_checksum

from inertial_gateway.config import load_vehicle
from inertial_gateway.gnss import GnssFix, GnssParser, Heading
from inertial_gateway.sim import model as sim
from inertial_gateway.sim import player as serialsim

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def short_drive() -> sim.SimulatedDrive:
    """The quick scenario at the paper's 1660 Hz, with the noise-free components kept."""
    return sim.simulate("short", seed=7, rate_hz=1660.0)


@pytest.fixture(scope="module")
def car_drive() -> sim.SimulatedDrive:
    """The car scenario at a low gyro rate (GPS and compass do not depend on it)."""
    return sim.simulate("car", seed=11, rate_hz=104.0)


@pytest.fixture(scope="module")
def tunnel_drive() -> sim.SimulatedDrive:
    """The car through a tunnel (60 s without GNSS), then fast enough to saturate the rim sensors."""
    return sim.simulate("car-tunnel", seed=5, rate_hz=208.0)


def _csv(path: Path) -> list[list[str]]:
    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def _truth_speed(drive: sim.SimulatedDrive, node: int, t: np.ndarray) -> np.ndarray:
    return np.interp(t, drive.truth_t, drive.truth_v_left if node == 0 else drive.truth_v_right)


def _truth_yaw_rate(drive: sim.SimulatedDrive, t: np.ndarray) -> np.ndarray:
    wz = np.gradient(np.unwrap(drive.truth_yaw), drive.truth_t)
    return np.interp(t, drive.truth_t, wz)


def _true_spin(drive: sim.SimulatedDrive, ws: sim.SimulatedWheel) -> np.ndarray:
    """The wheel's true spin (rad/s): ground speed over the tyre's effective rolling radius."""
    assert ws.radius_eff_m is not None
    return _truth_speed(drive, ws.node, ws.t_true) / ws.radius_eff_m


def _sensor_to_body(v: np.ndarray, ws: sim.SimulatedWheel) -> np.ndarray:
    """Sensor axes -> wheel-body axes (b1, b2, b3 = axle) with the tilt undone (the inverse of the mounting)."""
    k, sign = sim.axis_index(ws.axle_axis)
    tilted = np.stack([v[:, (k + 1) % 3], sign * v[:, (k + 2) % 3], sign * v[:, k]], axis=1)
    return tilted @ sim.tilt_matrix(ws.tilt_rad, ws.tilt_azimuth_rad).T


# ---------------------------------------------------------------------------------------------- reproducibility


def test_same_seed_same_drive_other_seed_other_drive(tmp_path: Path) -> None:
    a = sim.simulate("short", seed=3, rate_hz=208.0)
    b = sim.simulate("short", seed=3, rate_hz=208.0)
    c = sim.simulate("short", seed=4, rate_hz=208.0)
    for name in ("t", "gyro_rad_s", "accel_m_s2", "wheel"):
        assert np.array_equal(getattr(a.imu, name), getattr(b.imu, name)), name
    assert np.array_equal(a.gps_lat, b.gps_lat, equal_nan=True)
    assert np.array_equal(a.heading_yaw_enu, b.heading_yaw_enu)
    assert not np.array_equal(a.imu.gyro_rad_s[:100], c.imu.gyro_rad_s[:100])
    assert not np.allclose(a.gps_err_east_m, c.gps_err_east_m)
    # the truth (the scenario) is the same for every seed; only the sensors differ
    assert np.array_equal(a.truth_x, c.truth_x)
    sim.write_drive(a, tmp_path / "a")
    sim.write_drive(b, tmp_path / "b")
    for f in ("imu.csv", "gps.csv", "heading.csv", "truth.csv", "vehicle.toml", "truth.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    # every drawn error differs with the seed, and stays put with it
    for key in ("gyro_scale_error", "axle_tilt_deg", "radius_static_m", "gyro_turn_on_bias_rad_s"):
        assert a.meta["wheels"]["left"][key] == b.meta["wheels"]["left"][key]
        assert a.meta["wheels"]["left"][key] != c.meta["wheels"]["left"][key], key
    # one model's change does not reshuffle the others (each source has its own generator)
    no_scale = dataclasses.replace(sim.get_scenario("short"), gyro=sim.GyroModel(scale_error_sigma=0.0))
    d = sim.simulate(no_scale, seed=3, rate_hz=208.0)
    assert np.array_equal(d.gps_lat, a.gps_lat, equal_nan=True) and np.array_equal(d.imu.accel_m_s2, a.imu.accel_m_s2)
    assert d.meta["wheels"]["left"]["axle_tilt_deg"] == a.meta["wheels"]["left"]["axle_tilt_deg"]


# ---------------------------------------------------------------------------------------------- rim sensor physics


def test_axle_axis_reads_wheel_spin_times_sign_plus_bias(short_drive: sim.SimulatedDrive) -> None:
    d = short_drive
    noise = sim.gyro_noise_numbers("lsm6ds33", d.rate_hz)
    for ws in d.wheels:
        assert ws.gyro_true_rad_s is not None and ws.gyro_bias_rad_s is not None
        k, sign = sim.axis_index(ws.axle_axis)
        spin = _true_spin(d, ws)
        assert spin.max() > 8.0  # the wheel really turns (1.8 m/s on a 0.165 m wheel)
        # noise-free axle component = sign * spin cos(tilt), plus the yaw rate the tilt mixes in (truth is 100 Hz, so
        # allow its interpolation error)
        cos_tilt = sign * ws.axle_in_sensor()[k]
        assert cos_tilt == pytest.approx(math.cos(ws.tilt_rad), abs=1e-12)
        slack = 5e-3 + np.abs(_truth_yaw_rate(d, ws.t_true)) * math.sin(ws.tilt_rad)
        assert np.all(np.abs(sign * ws.gyro_true_rad_s[:, k] - spin * cos_tilt) < slack)
        # measurement = (1 + scale) ideal + bias + noise: at rest the residual is white noise of the preset's variance
        resid = ws.gyro_rad_s - (1.0 + ws.gyro_scale_error) * ws.gyro_true_rad_s - ws.gyro_bias_rad_s
        still = spin == 0.0
        assert still.sum() > 4000
        sigma = math.sqrt(noise.white_variance_rad2_s2)
        assert np.all(np.abs(resid[still].mean(axis=0)) < 4 * sigma / math.sqrt(still.sum()) + 1e-4)
        assert np.allclose(resid[still].std(axis=0), sigma, rtol=0.05)
        # moving adds road vibration, less on the axle axis than in the wheel plane
        moving_std = resid[~still].std(axis=0)
        assert np.all(moving_std > 2 * sigma)
        assert moving_std[k] < np.delete(moving_std, k).min()
        # a standstill average of the raw axle reading recovers the bias (what the bias initialisation does)
        first = ws.t_true < 3.5
        assert abs(ws.gyro_rad_s[first, k].mean() - ws.gyro_bias_rad_s[first, k].mean()) < 3e-4
        # quantised to the 2000 dps sensitivity (70 mdps/LSB)
        lsb = 70e-3 * math.pi / 180
        counts = ws.gyro_rad_s / lsb
        assert np.allclose(counts, np.rint(counts), atol=1e-6)


def test_in_plane_axes_see_the_yaw_rate_turning_with_the_wheel(short_drive: sim.SimulatedDrive) -> None:
    d = short_drive
    for ws in d.wheels:
        k, _sign = sim.axis_index(ws.axle_axis)
        assert ws.gyro_true_rad_s is not None
        # without the tilt's leak of the spin (constant in the sensor frame), the in-plane axes see the yaw rate
        leak = np.delete(_true_spin(d, ws)[:, None] * ws.axle_in_sensor()[None, :], k, axis=1)
        inplane = np.delete(ws.gyro_true_rad_s, k, axis=1) - leak
        wz = _truth_yaw_rate(d, ws.t_true)
        assert np.abs(wz).max() > 0.3  # there are turns
        assert np.max(np.abs(np.hypot(inplane[:, 0], inplane[:, 1]) - np.abs(wz))) < 5e-3
        # in a turn the in-plane vector rotates at the wheel's spin rate (it is fixed in space, the sensor turns)
        turning = np.abs(wz) > 0.2
        runs = np.flatnonzero(np.diff(turning.astype(int)) == 1)
        start = runs[0] + 1
        stop = start + np.argmin(turning[start:])
        body = _sensor_to_body(ws.gyro_true_rad_s[start:stop], ws)
        ang = np.unwrap(np.arctan2(body[:, 1], body[:, 0]))
        turned_wheel = np.trapezoid(_true_spin(d, ws)[start:stop], ws.t_true[start:stop])
        assert turned_wheel > 2 * math.pi
        assert abs(abs(ang[-1] - ang[0]) - turned_wheel) < 0.02 * turned_wheel


def test_accelerometer_sees_gravity_turning_with_the_wheel_plus_centripetal(short_drive: sim.SimulatedDrive) -> None:
    d = short_drive
    g = sim.G_M_S2
    for ws in d.wheels:
        r_s = ws.mount_radius_m
        assert r_s == sim.HUSKY.mounts[ws.node].radius_m == 0.08
        v = _truth_speed(d, ws.node, ws.t_true)
        # at rest (each standstill at its own wheel angle) the magnitude is g, plus the bias of tens of mg
        first = ws.t_true < 3.5
        assert np.all(v[first] == 0.0)
        assert abs(np.linalg.norm(ws.accel_m_s2[first].mean(axis=0)) - g) < 0.1 * g
        last = ws.t_true > ws.t_true[-1] - 1.5
        assert np.all(v[last] == 0.0)
        assert abs(np.linalg.norm(ws.accel_m_s2[last].mean(axis=0)) - g) < 0.1 * g
        # cruising straight: in the wheel plane, gravity (magnitude g, turning) plus the centripetal -spin^2 r_s on b1
        a_long = np.gradient(v, ws.t_true)
        cruise = (v > 1.0) & (np.abs(a_long) < 0.05) & (np.abs(_truth_yaw_rate(d, ws.t_true)) < 1e-3)
        assert cruise.sum() > 1000
        spin = _true_spin(d, ws)[cruise]
        body = _sensor_to_body(ws.accel_m_s2[cruise], ws)
        with_centripetal = np.hypot(body[:, 0] + spin**2 * r_s, body[:, 1]).mean()
        without = np.hypot(body[:, 0], body[:, 1]).mean()
        assert abs(with_centripetal - g) < 0.3
        assert abs(without - g) > 1.0  # the centripetal term is about 1 g here: the check above is not trivial
        # and the axle sees no gravity: only the bias, lateral terms and vibration
        assert abs(body[:, 2].mean()) < 1.0
        # the noise-free specific force is that, exactly: mean tangential term dspin/dt r_s is zero at cruise
        assert ws.accel_true_m_s2 is not None
        ideal = _sensor_to_body(ws.accel_true_m_s2[cruise], ws)
        assert np.max(np.abs(np.hypot(ideal[:, 0] + spin**2 * r_s, ideal[:, 1]) - g)) < 0.05


def test_mounting_is_a_rotation_for_every_axle_axis() -> None:
    rng = np.random.default_rng(0)
    body = rng.normal(size=(50, 3))
    for axis in ("+x", "-x", "+y", "-y", "+z", "-z"):
        s = sim.body_to_sensor(body, axis)
        rot = np.linalg.lstsq(body, s, rcond=None)[0]
        assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert np.isclose(np.linalg.det(rot), 1.0)
        k, sign = sim.axis_index(axis)
        assert np.allclose(s[:, k], sign * body[:, 2])


def test_gyro_scale_errors_have_their_size_per_wheel_and_axis(car_drive: sim.SimulatedDrive) -> None:
    d = car_drive
    sigma = sim.get_scenario("car").gyro.scale_error_sigma
    assert sigma == 0.003
    slopes = []
    for ws in d.wheels:
        assert ws.gyro_true_rad_s is not None and ws.gyro_bias_rad_s is not None
        k, _sign = sim.axis_index(ws.axle_axis)
        true = ws.gyro_true_rad_s[:, k]
        moving = np.abs(true) > 5.0
        # the ratio of the measured axle rate (bias removed) to the true one is 1 + the wheel's scale error
        meas = ws.gyro_rad_s[moving, k] - ws.gyro_bias_rad_s[moving, k]
        slope = float(np.dot(meas, true[moving]) / np.dot(true[moving], true[moving]))
        assert slope - 1.0 == pytest.approx(ws.gyro_scale_error[k], abs=2e-4)
        assert d.meta["wheels"][ws.name]["gyro_scale_error"] == ws.gyro_scale_error.tolist()
        slopes.append(slope)
    # the two wheels' ratios differ by the difference of their scale errors (the WID car's: 0.2 %)
    k_l, k_r = (sim.axis_index(ws.axle_axis)[0] for ws in d.wheels)
    diff = d.wheels[0].gyro_scale_error[k_l] - d.wheels[1].gyro_scale_error[k_r]
    assert slopes[0] - slopes[1] == pytest.approx(diff, abs=3e-4)
    # independent per wheel, axis and seed with the configured sigma
    draws = np.array(
        [
            sim.simulate("short", seed=s, rate_hz=104.0, keep_components=False).meta["wheels"][w]["gyro_scale_error"]
            for s in range(12)
            for w in sim.WHEELS
        ]
    ).ravel()
    assert len(set(draws.tolist())) == len(draws)
    assert 0.7 * sigma < draws.std() < 1.3 * sigma and abs(draws.mean()) < 4 * sigma / math.sqrt(len(draws))


def test_axle_tilt_leaks_the_spin_into_the_in_plane_axes(short_drive: sim.SimulatedDrive) -> None:
    d = short_drive
    lo, hi = sim.RIM_MOUNT.tilt_deg
    for ws in d.wheels:
        assert ws.gyro_true_rad_s is not None and ws.gyro_bias_rad_s is not None
        tilt_deg = d.meta["wheels"][ws.name]["axle_tilt_deg"]
        assert lo <= tilt_deg <= hi and tilt_deg == pytest.approx(math.degrees(ws.tilt_rad))
        k, sign = sim.axis_index(ws.axle_axis)
        spin = _true_spin(d, ws)
        straight = (spin > 5.0) & (np.abs(_truth_yaw_rate(d, ws.t_true)) < 1e-3)
        assert straight.sum() > 5000
        # driving straight, the in-plane axes read spin sin(tilt) along a direction fixed in the sensor frame
        per_spin = np.delete(ws.gyro_true_rad_s[straight], k, axis=1) / spin[straight, None]
        assert np.allclose(per_spin, np.delete(ws.axle_in_sensor(), k), atol=2e-4)
        assert np.hypot(*per_spin.mean(axis=0)) == pytest.approx(math.sin(ws.tilt_rad), abs=2e-4)
        # the axle axis reads cos(tilt) of the spin (0.4 % low at 5 deg)
        assert np.allclose(sign * ws.gyro_true_rad_s[straight, k] / spin[straight], math.cos(ws.tilt_rad), atol=2e-4)
        # and the measured gyro shows the leak too (noise, vibration and the scale error on top)
        meas = np.delete(ws.gyro_rad_s[straight] - ws.gyro_bias_rad_s[straight], k, axis=1)
        fit = np.linalg.lstsq(spin[straight, None], meas, rcond=None)[0][0]
        assert np.hypot(*fit) == pytest.approx(math.sin(ws.tilt_rad), rel=0.05)
        # the accelerometer is tilted with the gyro (one chip): its axle axis sees part of the centripetal term
        assert ws.accel_true_m_s2 is not None
        body = _sensor_to_body(ws.accel_true_m_s2[straight], ws)
        assert np.abs(body[:, 2]).max() < 0.05 < np.abs(ws.accel_true_m_s2[straight, k]).max()


def test_mount_radius_and_tilt_are_configurable_per_wheel() -> None:
    hub = sim.HUB_MOUNT
    veh = dataclasses.replace(sim.CAR, mounts=(hub, sim.MountModel(0.2, (3.0, 3.0))))
    sc = dataclasses.replace(sim.get_scenario("short"), vehicle=veh)
    d = sim.simulate(sc, seed=2, rate_hz=208.0)
    left, right = d.wheels
    assert left.mount_radius_m == hub.radius_m == 0.015 and right.mount_radius_m == 0.2
    assert hub.tilt_deg[0] <= math.degrees(left.tilt_rad) <= hub.tilt_deg[1] <= sim.RIM_MOUNT.tilt_deg[0]
    assert math.degrees(right.tilt_rad) == pytest.approx(3.0)
    assert d.meta["models"]["vehicle"]["mounts"][1] == {"radius_m": 0.2, "tilt_deg": (3.0, 3.0)}


def test_centripetal_acceleration_is_spin_squared_times_the_mount_radius(car_drive: sim.SimulatedDrive) -> None:
    """As the WID rim IMUs were measured: the radial accelerometer axis fitted on [spin^2, 1] over the drive (gravity
    turns with the wheel and averages out)."""
    d = car_drive
    for ws in d.wheels:
        assert ws.mount_radius_m == sim.RIM_MOUNT.radius_m == 0.15
        k, _sign = sim.axis_index(ws.axle_axis)
        spin = _true_spin(d, ws)
        moving = spin > 6.0
        radial = ws.accel_m_s2[moving, (k + 1) % 3]  # b1: from the axle out to the sensor
        coef = np.linalg.lstsq(np.stack([spin[moving] ** 2, np.ones(moving.sum())], 1), radial, rcond=None)[0]
        assert -coef[0] == pytest.approx(ws.mount_radius_m, rel=0.02)
        # at the car's 8 m/s the rim sensor feels 112 m/s^2, more than the WID car's 21-28 (which drove slower)
        assert (spin**2 * ws.mount_radius_m).max() > 100.0
        # the tangential term dspin/dt r_s along b2 (gravity and the centre's acceleration turn with the wheel and
        # average out over the revolutions of each speed change)
        assert ws.accel_true_m_s2 is not None
        body = _sensor_to_body(ws.accel_true_m_s2, ws)
        dspin = np.gradient(spin, ws.t_true)
        assert np.abs(dspin).max() * ws.mount_radius_m > 0.5
        sel = moving & (np.abs(_truth_yaw_rate(d, ws.t_true)) < 1e-3)
        tangential = np.dot(body[sel, 1], dspin[sel]) / np.dot(dspin[sel], dspin[sel])
        assert tangential == pytest.approx(ws.mount_radius_m, rel=0.1)


def test_effective_rolling_radius_is_off_nominal_and_changes_with_speed_and_load(car_drive: sim.SimulatedDrive) -> None:
    d = car_drive
    tyre = sim.CAR.tyre
    r0 = d.vehicle.left.radius_m
    assert r0 == sim.CAR.radius_m == 0.30  # vehicle.toml keeps the nominal radius
    offsets = []
    for ws in d.wheels:
        assert ws.radius_eff_m is not None
        meta = d.meta["wheels"][ws.name]
        offsets.append(meta["radius_offset"])
        assert meta["radius_static_m"] == pytest.approx(r0 * (1 + meta["radius_offset"]))
        assert abs(meta["radius_offset"] - tyre.offset) < 4 * tyre.offset_sigma
        v = _truth_speed(d, ws.node, ws.t_true)
        wz = _truth_yaw_rate(d, ws.t_true)
        a = np.gradient(v, ws.t_true)
        rel = ws.radius_eff_m / ws.radius_static_m - 1.0
        # cruising straight: it grows with speed^2 (+0.1 % at 8 m/s)
        cruise = (v > 1.0) & (np.abs(a) < 0.02) & (np.abs(wz) < 1e-3)
        assert np.allclose(rel[cruise], tyre.speed_growth * (v[cruise] / tyre.speed_ref_m_s) ** 2, atol=3e-5)
        assert rel[cruise].max() > 0.0009
        # in a turn the outer wheel carries more load and rolls on a smaller radius than at the same speed straight
        side = -1 if ws.node == 0 else 1
        turning = (np.abs(wz) > 0.2) & (np.abs(a) < 0.02)
        load_part = rel[turning] - tyre.speed_growth * (v[turning] / tyre.speed_ref_m_s) ** 2
        outer = side * wz[turning] > 0  # a right turn (wz < 0) for the left wheel (side -1), a left turn for the right
        assert load_part[outer].max() < -0.001 and load_part[~outer].min() > 0.001
        assert np.abs(rel).max() < 0.004  # 0.1-0.3 %, as the issue asks
        # the gyro sees it: its spin (tilt and scale removed) is the ground speed over the effective radius
        assert ws.gyro_true_rad_s is not None
        moving = v > 3.0
        spin = ws.gyro_true_rad_s[moving] @ ws.axle_in_sensor()  # the rate about the true axle
        assert np.allclose(v[moving] / spin, ws.radius_eff_m[moving], rtol=5e-4)
        # a product that takes the nominal radius is 2.7 % long: the mean radius is what calibration must find
        assert meta["radius_mean_m"] == pytest.approx(
            np.trapezoid(v, ws.t_true) / np.trapezoid(v / ws.radius_eff_m, ws.t_true), rel=2e-4
        )
        assert 0.02 < 1.0 - meta["radius_mean_m"] / r0 < 0.035
    assert offsets[0] != offsets[1]  # the two tyres differ


def test_full_scale_saturation_of_gyro_and_accelerometer(tunnel_drive: sim.SimulatedDrive) -> None:
    d = tunnel_drive
    lsb_g = 70e-3 * math.pi / 180  # 2000 dps setting
    lsb_a = 0.488e-3 * sim.G_M_S2  # 16 g setting
    assert sim.get_scenario("car-tunnel").gyro.full_scale_dps == 2000
    for ws in d.wheels:
        assert ws.gyro_true_rad_s is not None
        k, sign = sim.axis_index(ws.axle_axis)
        counts = np.rint(ws.gyro_rad_s[:, k] / lsb_g)
        assert np.allclose(ws.gyro_rad_s / lsb_g, np.rint(ws.gyro_rad_s / lsb_g), atol=1e-6)
        clipped = counts == (32767 if sign > 0 else -32768)
        fast = np.abs(ws.gyro_true_rad_s[:, k]) * (1 + ws.gyro_scale_error[k]) > 32768 * lsb_g + 0.1
        slow = np.abs(ws.gyro_true_rad_s[:, k]) < 32767 * lsb_g - 0.5
        assert fast.sum() > 1000 and np.all(clipped[fast]) and not np.any(clipped[slow])
        assert ws.gyro_saturated == d.meta["wheels"][ws.name]["gyro_saturated_samples"] >= fast.sum()
        # what the product checks (2000 dps, speedcore.InPlaneYaw): beyond it, never a wrapped or clipped-low value
        assert np.abs(ws.gyro_rad_s[fast, k]).min() > 2000 * math.pi / 180
        a_counts = np.rint(ws.accel_m_s2 / lsb_a)
        assert np.allclose(ws.accel_m_s2 / lsb_a, a_counts, atol=1e-6)
        assert a_counts.max() <= 32767 and a_counts.min() >= -32768
        assert ws.accel_saturated == int(np.any((a_counts >= 32767) | (a_counts <= -32768), axis=1).sum()) > 1000
    # the car scenario (8 m/s) stays inside both full scales
    car = sim.simulate("car", seed=1, rate_hz=104.0, keep_components=False)
    assert all(w["gyro_saturated_samples"] == w["accel_saturated_samples"] == 0 for w in car.meta["wheels"].values())


def test_radio_loss_removes_whole_packets_and_rows_arrive_interleaved(short_drive: sim.SimulatedDrive) -> None:
    d = short_drive
    imu = d.imu
    for ws in d.wheels:
        lost = ws.pkt_lost.sum()
        assert lost > 0
        kept = int(ws.pkt_n[~ws.pkt_lost].sum())
        sel = imu.wheel == ws.node
        assert sel.sum() == kept
        t = imu.t[sel]
        assert np.all(np.diff(t) > 0.19 / ws.odr_hz)  # strictly increasing, well above the 1 us CSV resolution
        dt = np.diff(imu.t_true[sel])
        gaps = dt > 1.5 / ws.odr_hz
        assert 0 < gaps.sum() <= lost
        # timestamps carry jitter around the true sample times
        jitter = t - imu.t_true[sel]
        assert 3e-5 < jitter.std() < 3e-4
    # rows come in packets of 4 of one wheel, the two wheels interleaved
    switches = np.flatnonzero(np.diff(imu.wheel.astype(int)) != 0)
    assert len(switches) > 100
    assert np.median(np.diff(switches)) == sim.SAMPLES_PER_PACKET


def test_gauss_markov_wander_has_its_variance_and_correlation_time() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(40000.0)
    x = sim.gauss_markov(rng, t, 3.0, 20.0, 1)[:, 0]
    assert abs(x.std() - 3.0) < 0.25
    rho = np.corrcoef(x[:-20], x[20:])[0, 1]
    assert abs(rho - math.exp(-1.0)) < 0.06


# ---------------------------------------------------------------------------------------------- GPS and compass


def test_gps_error_statistics_outliers_and_no_fix(car_drive: sim.SimulatedDrive, tmp_path: Path) -> None:
    d = car_drive
    gm = sim.get_scenario("car").gps
    out = sim.write_drive(d, tmp_path / "car")
    table = _csv(out / "gps.csv")
    rows = [dict(zip(table[0], r)) for r in table[1:]]
    assert len(rows) == len(d.gps_t)
    fix = np.array([int(r["fix"]) for r in rows])
    assert (fix == 0).sum() > 0 and (fix == 1).mean() > 0.9
    good = fix == 1
    lat = np.array([float(r["lat"]) for r in rows])[good]
    lon = np.array([float(r["lon"]) for r in rows])[good]
    t = np.array([float(r["t"]) for r in rows])[good]
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{d.utm_epsg}", always_xy=True)
    e, n = to_utm.transform(lon, lat)
    err_e = e - np.interp(t, d.truth_t, d.truth_x)
    err_n = n - np.interp(t, d.truth_t, d.truth_y)
    # the written fixes carry exactly the modelled error (truth is linear over 10 ms: mm-level interpolation)
    assert np.allclose(err_e, d.gps_err_east_m[good], atol=0.02)
    assert np.allclose(err_n, d.gps_err_north_m[good], atol=0.02)
    outl = d.gps_outlier[good]
    mag = np.hypot(err_e, err_n)
    assert outl.sum() >= 3
    assert mag[outl].min() > 5.0 and mag[outl].max() > 20.0
    assert np.mean(mag[~outl] < 15.0) > 0.99
    # white part from fix-to-fix differences (the wander barely changes in 0.2 s)
    clean = ~outl[1:] & ~outl[:-1]
    for err in (err_e, err_n):
        white = np.diff(err)[clean].std() / math.sqrt(2)
        assert abs(white - gm.white_m) < 0.1 * gm.white_m
    # the total error is larger than the white part: slowly correlated wander
    total = np.hypot(err_e[~outl], err_n[~outl]).std()
    assert total > 1.2 * gm.white_m
    lag = int(10 * gm.rate_hz)
    assert np.corrcoef(err_e[~outl][:-lag], err_e[~outl][lag:])[0, 1] > 0.3


def test_tunnel_has_no_fix_for_60_s_while_driving(tunnel_drive: sim.SimulatedDrive, tmp_path: Path) -> None:
    d = tunnel_drive
    ((t_in, t_out),) = d.meta["gps"]["tunnels_s"]
    assert t_out - t_in == pytest.approx(60.0)
    inside = (d.gps_t >= t_in) & (d.gps_t < t_out)
    assert inside.sum() == 300 and np.all(d.gps_fix[inside] == 0) and np.all(np.isnan(d.gps_lat[inside]))
    # driving all the while (8 m/s through a bending tunnel), and fixes again after it
    v = 0.5 * (d.truth_v_left + d.truth_v_right)
    in_truth = (d.truth_t >= t_in) & (d.truth_t < t_out)
    assert v[in_truth].min() > 7.0
    assert abs(np.unwrap(d.truth_yaw)[in_truth][-1] - np.unwrap(d.truth_yaw)[in_truth][0]) > math.radians(20)
    after = (d.gps_t >= t_out) & (d.gps_t < t_out + 10.0)
    assert d.gps_fix[after].mean() > 0.5 and d.gps_fix[d.gps_t < t_in].mean() > 0.9
    # gps.csv: fix 0 rows (0,0, HDOP 99.99) over those 60 s
    out = sim.write_drive(d, tmp_path / "tunnel")
    rows = _csv(out / "gps.csv")[1:]
    t = np.array([float(r[0]) for r in rows])
    fix = np.array([int(r[4]) for r in rows])
    sel = (t >= t_in) & (t < t_out)
    assert sel.sum() == 300 and np.all(fix[sel] == 0)
    assert all(r[1:3] == ["0.000000000", "0.000000000"] for r, s_ in zip(rows, sel) if s_)
    assert json.loads((out / "truth.json").read_text())["gps"]["tunnels_s"] == [[t_in, t_out]]
    # the marker stays between the same segments when the drive is scaled
    scaled = sim.simulate("car-tunnel", seed=5, rate_hz=104.0, duration_scale=0.5, keep_components=False)
    ((s_in, s_out),) = scaled.meta["gps"]["tunnels_s"]
    assert s_out - s_in == pytest.approx(60.0) and s_in < t_in


def test_compass_has_offset_wander_and_noise(car_drive: sim.SimulatedDrive) -> None:
    d = car_drive
    hm = sim.get_scenario("car").heading
    truth_yaw = np.interp(d.heading_t, d.truth_t, np.unwrap(d.truth_yaw))
    err = np.angle(np.exp(1j * (d.heading_yaw_enu - truth_yaw)))
    conv = math.radians(d.meta["meridian_convergence_deg"])
    assert abs(np.median(err) - conv - math.radians(hm.offset_deg)) < math.radians(2 * hm.wander_deg)
    white = np.diff(err).std() / math.sqrt(2)
    assert abs(white - math.radians(hm.white_deg)) < 0.15 * math.radians(hm.white_deg)
    assert err.std() > 2 * white  # wander on top of the white noise
    assert np.all((d.heading_yaw_enu >= -math.pi) & (d.heading_yaw_enu < math.pi))


# ---------------------------------------------------------------------------------------------- truth and layout


def test_truth_wheel_speeds_match_the_trajectory() -> None:
    d = sim.simulate("husky-loop", seed=2, rate_hz=104.0)
    b = d.vehicle.track_width_m
    assert d.vehicle.track_width_m == 0.555 and d.vehicle.left.radius_m == 0.1651
    t = d.truth_t
    assert np.allclose(np.diff(t), 0.01)
    vx = np.gradient(d.truth_x, t)
    vy = np.gradient(d.truth_y, t)
    v = 0.5 * (d.truth_v_left + d.truth_v_right)
    assert np.max(np.abs(np.hypot(vx, vy) - v)) < 2e-3
    assert np.max(np.abs(np.gradient(np.unwrap(d.truth_yaw), t) - (d.truth_v_right - d.truth_v_left) / b)) < 2e-3
    # moving along the heading, forward
    moving = v > 0.5
    heading = np.arctan2(vy, vx)
    assert np.max(np.abs(np.angle(np.exp(1j * (heading[moving] - d.truth_yaw[moving]))))) < 0.01
    # the paper's test: a loop of at least 250 m at about 2 m/s, closing on itself, with stops and turns
    length = np.trapezoid(v, t)
    assert length >= 249.0 and abs(length - d.meta["path_length_m"]) < 0.5
    assert 1.9 <= v.max() <= 2.3
    assert math.hypot(d.truth_x[-1] - d.truth_x[0], d.truth_y[-1] - d.truth_y[0]) < 0.01
    stopped = np.flatnonzero(np.diff((v < 1e-6).astype(int)) == 1)
    assert len(stopped) >= 3  # stops along the way and at the end
    assert (t[np.argmax(v > 0)]) >= 9.5  # standstill for the bias initialisation
    # near IIT Kharagpur, UTM zone 45N
    assert d.utm_epsg == 32645
    lon, lat = pyproj.Transformer.from_crs(f"EPSG:{d.utm_epsg}", "EPSG:4326", always_xy=True).transform(
        d.truth_x[0], d.truth_y[0]
    )
    assert abs(lat - 22.3149) < 1e-6 and abs(lon - 87.3105) < 1e-6


def test_car_scenario_reaches_8_m_s_with_a_car_geometry(car_drive: sim.SimulatedDrive) -> None:
    d = car_drive
    v = 0.5 * (d.truth_v_left + d.truth_v_right)
    assert 7.9 < v.max() <= 8.0 + 1e-6
    assert d.vehicle.track_width_m == 1.45 and d.vehicle.left.radius_m == 0.30
    # 8 m/s on a 0.292 m (effective) wheel is 1570 dps: inside the 2000 dps full scale, never saturated
    lsb = 70e-3 * math.pi / 180
    assert np.abs(d.imu.gyro_rad_s).max() < 2000 * math.pi / 180 < 32767 * lsb


def test_written_drive_follows_the_interchange_layout(short_drive: sim.SimulatedDrive, tmp_path: Path) -> None:
    out = sim.write_drive(short_drive, tmp_path / "short")
    table = _csv(out / "imu.csv")
    assert table[0] == ["t", "wheel", "gx", "gy", "gz", "ax", "ay", "az"]
    rows = table[1:]
    assert len(rows) == len(short_drive.imu.t)
    wheel = np.array([r[1] for r in rows])
    assert set(wheel) == {"left", "right"}
    assert set(wheel[:40]) == {"left", "right"}  # interleaved as the receiver delivers them
    vals = np.array([[float(x) for i, x in enumerate(r) if i != 1] for r in rows])
    for name in ("left", "right"):
        assert np.all(np.diff(vals[wheel == name, 0]) > 0)
    assert np.allclose(vals[:, 1:4], short_drive.imu.gyro_rad_s, atol=5e-7)
    assert _csv(out / "gps.csv")[0] == ["t", "lat", "lon", "alt", "fix", "hdop", "speed_m_s", "course_deg"]
    assert _csv(out / "heading.csv")[0] == ["t", "yaw"]
    truth = _csv(out / "truth.csv")
    assert truth[0] == ["t", "x", "y", "yaw", "v_left", "v_right"]
    assert abs(float(truth[2][0]) - float(truth[1][0]) - 0.01) < 1e-9
    veh = load_vehicle(out / "vehicle.toml")
    assert veh.track_width_m == 0.555
    assert (veh.left.axle_axis, veh.right.axle_axis) == ("+z", "-z")
    meta = json.loads((out / "truth.json").read_text())
    assert meta["seed"] == 7 and meta["utm_zone"] == "45N"
    # the project's own drive reader takes it as is
    from inertial_gateway.interchange import read_drive

    drive = read_drive(out)
    assert len(drive.imu.t) == len(rows)


def test_cli_writes_a_drive(tmp_path: Path) -> None:
    from inertial_gateway.cli import main

    assert main(["simulate", "--scenario", "short", "--rate-hz", "104", "--seed", "1", "--out", str(tmp_path)]) == 0
    for f in ("imu.csv", "gps.csv", "heading.csv", "vehicle.toml", "truth.csv"):
        assert (tmp_path / f).stat().st_size > 0


# ---------------------------------------------------------------------------------------------- serial mode


def _wait_for(path: Path, key: str, proc: subprocess.Popen[bytes], timeout: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            doc = json.loads(path.read_text())
            if key in doc:
                return doc
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f"no {key} in {path}")


def _play(tmp_path: Path, seed: int, extra: list[str], read_s: float) -> tuple[bytes, bytes, dict, str]:
    ports_file = tmp_path / f"ports-{seed}.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "inertial_gateway.cli",
            "simulate",
            "--scenario",
            "short",
            "--seed",
            str(seed),
            "--serial",
            "--ports-file",
            str(ports_file),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
    )
    try:
        ports = _wait_for(ports_file, "wheels", proc)
        wheels = serial.Serial(ports["wheels"], 1_000_000, timeout=0.02)
        gps = serial.Serial(ports["gps"], 115_200, timeout=0.02)
        ports = _wait_for(ports_file, "t0_host", proc)
        wheel_bytes, gps_bytes = bytearray(), bytearray()
        end = time.monotonic() + read_s
        try:
            while time.monotonic() < end:
                wheel_bytes += wheels.read(65536)
                gps_bytes += gps.read(4096)
        except serial.SerialException:
            # the player closed its end: it finished its --duration (slow start on a loaded machine); keep what came
            pass
        finally:
            wheels.close()
            gps.close()
        output, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, output
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return bytes(wheel_bytes), bytes(gps_bytes), ports, output.decode()


def test_serial_mode_plays_real_frames_and_nmea_into_ptys(tmp_path: Path) -> None:
    from inertial_gateway.speedcore import FrameDecoder

    wheel_bytes, gps_bytes, ports, output = _play(tmp_path, 5, ["--duration", "4"], 3.5)
    assert ports["wheels"].startswith("/dev/pts/") and ports["gps"].startswith("/dev/pts/")
    assert abs(ports["t0_host"] - time.time()) < 30
    assert "played" in output
    # the wheel stream: zero CRC or COBS errors; samples are exactly the simulated ones, gaps where packets were lost
    dec = FrameDecoder()
    cols = dec.feed(wheel_bytes)
    stats = dec.stats
    assert stats["crc_errors"] == 0 and stats["cobs_errors"] == 0 and stats["bad_packets"] == 0
    assert stats["frames_ok"] > 2 * 415 * 3
    drive = sim.simulate("short", seed=5, rate_hz=1660.0, keep_components=False)
    for ws, sp in zip(drive.wheels, serialsim.serial_packets(drive), strict=True):
        sel = cols["node"] == ws.node
        got = cols["gyro_rad_s"][sel]
        assert len(got) > 1660 * 3
        kept = np.concatenate([ws.gyro_rad_s[f : f + n] for f, n, lost in zip(sp.first, sp.n, sp.lost) if not lost])
        assert np.allclose(got, kept[: len(got)], atol=1e-9)
        t_node = cols["t_node_s"][sel]
        step = np.median(np.diff(t_node))
        assert abs(step * ws.odr_hz - 1.0) < 0.01
    kinds = {e["kind"] for e in dec.events()}
    assert {"node_status", "receiver_status"} <= kinds
    # the GPS stream: RMC + GGA per fix and HDT, every checksum valid (pynmeagps and a plain XOR)
    lines = [ln for ln in gps_bytes.split(b"\r\n") if ln]
    assert len(lines) > 40
    ids = []
    for ln in lines:
        msg = NMEAReader.parse(ln + b"\r\n", validate=VALCKSUM)
        ids.append(msg.msgID)
        body, cks = ln[1:].split(b"*")
        assert calc_checksum(body.decode()) == cks.decode()
    assert {"RMC", "GGA", "HDT"} <= set(ids)
    parser = GnssParser("nmea")
    recs = parser.feed(gps_bytes)
    fixes = [r for r in recs if isinstance(r, GnssFix) and r.valid]
    heads = [r for r in recs if isinstance(r, Heading)]
    assert fixes and heads and parser.stats.get("checksum_errors", 0) == 0
    lat0, lon0 = drive.origin_lat_lon
    assert all(abs((f.lat_deg or 0.0) - lat0) < 5e-4 and abs((f.lon_deg or 0.0) - lon0) < 5e-4 for f in fixes)
    assert abs(np.angle(np.exp(1j * (heads[0].yaw_enu - drive.heading_yaw_enu[0])))) < 1e-3


def test_serial_mode_carries_the_accelerometer_at_over_200_hz_per_wheel(tmp_path: Path) -> None:
    """The played wheel stream (GYRO_ACCEL packets, the firmware's default) decodes with the drive's accelerometer
    on the first sample of every packet, NaN on the others: a third of 1660 Hz per wheel, well above 200 Hz."""
    from inertial_gateway.speedcore import FrameDecoder

    wheel_bytes, _, ports, _ = _play(tmp_path, 6, ["--duration", "3"], 2.5)
    assert ports["packets"] == "gyro_accel"
    dec = FrameDecoder()
    cols = dec.feed(wheel_bytes)
    assert dec.stats["crc_errors"] == 0 and dec.stats["bad_packets"] == 0
    drive = sim.simulate("short", seed=6, rate_hz=1660.0, keep_components=False)
    # the simulated drive's accelerometer is already quantised to its full scale: the packets carry it exactly
    lsb = sim.ACCEL_SENSITIVITY_MG[int(drive.meta["models"]["accel"]["full_scale_g"])] * 1e-3 * sim.G_M_S2
    tol = lsb / 2 + 1e-9
    for ws, sp in zip(drive.wheels, serialsim.serial_packets(drive), strict=True):
        sel = cols["node"] == ws.node
        accel, t = cols["accel_m_s2"][sel], cols["t_node_s"][sel]
        has = np.isfinite(accel).all(axis=1)
        assert np.isnan(accel[~has]).all()
        span = t[-1] - t[0]
        assert span > 1.5
        rate = has.sum() / span
        assert 200.0 <= rate <= 1.02 * ws.odr_hz / 3, rate  # 553 Hz less the packets lost on the radio
        # exactly the drive's accelerometer at each delivered packet's first sample
        firsts = np.array([f for f, lost in zip(sp.first, sp.lost, strict=True) if not lost])
        want = ws.accel_m_s2[firsts[: has.sum()]]
        assert np.allclose(accel[has], want, atol=tol)
        assert np.array_equal(np.flatnonzero(has) % 3, np.zeros(has.sum(), int))  # on sample 0 of 3-sample packets


def test_serial_packets_gyro_accel_follow_the_drive_radio_and_gyro_kind_is_the_old_stream(
    short_drive: sim.SimulatedDrive,
) -> None:
    from inertial_gateway.speedcore import FrameDecoder

    d = short_drive
    ga, gy = serialsim.serial_packets(d), serialsim.serial_packets(d, "gyro")
    for ws, p, q in zip(d.wheels, ga, gy, strict=True):
        assert set(np.unique(p.n)) <= {1, 2, 3} and p.n.sum() == len(ws.t_true) == q.n.sum()
        assert np.all(np.diff(p.t_arrival) >= 0) and np.all(p.t_arrival > ws.t_true[p.first + p.n - 1])
        # losses come from the drive's radio: about the same share of packets, bursts kept
        assert abs(p.lost.mean() - ws.pkt_lost.mean()) < 0.02
        assert np.array_equal(q.first, ws.pkt_first) and np.array_equal(q.lost, ws.pkt_lost)
        assert np.all(p.status_after >= 0) and np.all(p.status_after < len(p.first))
    with pytest.raises(ValueError):
        serialsim.serial_packets(d, "imu")
    # both kinds encode the same samples; only GYRO_ACCEL carries the accelerometer
    for kind, want_accel in (("gyro_accel", True), ("gyro", False)):
        plan = serialsim.serial_packets(d, kind)
        sched = serialsim.wheel_schedule(d, plan)
        enc = serialsim.WheelEncoder(d, plan)
        data = b"".join(
            enc.frame(float(sched.t_arrival[i]), int(sched.kind[i]), int(sched.node[i]), int(sched.index[i]))[0]
            for i in range(min(len(sched.t_arrival), 3000))
        )
        dec = FrameDecoder()
        cols = dec.feed(data)
        assert dec.stats["bad_packets"] == 0 and dec.stats["crc_errors"] == 0
        assert bool(np.isfinite(cols["accel_m_s2"]).any()) == want_accel


def test_vectornav_ins_sentences_carry_yaw_and_a_valid_checksum(short_drive: sim.SimulatedDrive) -> None:
    d = short_drive
    sentences = [s for _, s in serialsim.gps_schedule(d, "vectornav")]
    assert len(sentences) == len(d.gps_t)
    parser = GnssParser("vectornav")
    recs = parser.feed(b"".join(sentences))
    assert parser.stats.get("checksum_errors", 0) == 0
    heads = [r for r in recs if isinstance(r, Heading)]
    fixes = [r for r in recs if isinstance(r, GnssFix)]
    assert len(heads) == len(d.gps_t) and len(fixes) == len(d.gps_t)
    for s in sentences[:5]:
        body, cks = s.strip()[1:].split(b"*")
        assert body.startswith(b"VNINS,") and calc_checksum(body.decode()) == cks.decode()
    j = np.searchsorted(d.heading_t, d.gps_t[10])
    assert abs(np.angle(np.exp(1j * (heads[10].yaw_enu - d.heading_yaw_enu[j])))) < 1e-3
    valid = [f for f in fixes if f.valid]
    assert len(valid) == int(d.gps_fix.sum())


# ---------------------------------------------------------------------------------------------- demo pieces


def test_demo_config_points_the_daemon_at_the_ptys_and_monitor_scores_against_truth(
    short_drive: sim.SimulatedDrive, tmp_path: Path
) -> None:
    from inertial_gateway.client import Pose, WheelSpeed
    from inertial_gateway.commands import demo
    from inertial_gateway.config import load_gateway

    out = sim.write_drive(short_drive, tmp_path / "drive")
    ports = {"wheels": "/dev/pts/98", "gps": "/dev/pts/99", "gps_format": "nmea"}
    (tmp_path / "gateway.toml").write_text(demo.gateway_toml(out / "vehicle.toml", ports, 17999, tmp_path / "rec"))
    cfg = load_gateway(tmp_path / "gateway.toml")
    assert cfg.wheels_serial.port == "/dev/pts/98" and cfg.wheels_serial.format == "frames"
    assert cfg.gps_serial.port == "/dev/pts/99" and cfg.gps_serial.format == "nmea"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:17999",)  # loopback only without --tls
    assert cfg.vehicle.track_width_m == short_drive.vehicle.track_width_m
    assert (cfg.vehicle.left.axle_axis, cfg.vehicle.right.axle_axis) == ("+z", "-z")
    # the monitor maps host time to drive time with t0_host and compares with truth.csv
    t0_host = 1.7e9
    mon = demo.TruthMonitor.from_drive(out, t0_host)
    t = 12.0
    truth = short_drive.truth_at(np.array([t]))
    mon.on_message(
        WheelSpeed(t=t0_host + t, wheel="left", speed_m_s=float(truth["v_left"][0]) + 0.1, key="wheels/left/speed")
    )
    mon.on_message(
        Pose(
            t=t0_host + t,
            x_m=float(truth["x"][0]) + 3.0,
            y_m=float(truth["y"][0]) + 4.0,
            yaw_enu=float(truth["yaw"][0]),
            key="pose",
        )
    )
    summary = mon.summary()
    assert summary["speed_error_m_s"]["left"]["rms"] == pytest.approx(0.1, abs=1e-3)
    assert summary["pose_position_error_m"]["last"] == pytest.approx(5.0, abs=0.01)
    assert "pose error  5.00 m" in mon.line(t0_host + t)
