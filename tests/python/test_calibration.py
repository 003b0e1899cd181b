"""Self-calibration (issue 12, item 4; docs/calibration.md): the estimators on synthetic data, the file (atomic,
corrupt, truncated, foreign), merging, and the real WID drives: the rim drive calibrates the car from its nominal
vehicle.toml, and the hub drive of the same wheels uses the file the rim drive wrote."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED

from inertial_gateway import calibration as calib
from inertial_gateway.config import CalibrationConfig, VehicleConfig, WheelConfig
from inertial_gateway.processing import process_drive

CAR = VehicleConfig(name="car", track_width_m=1.45, left=WheelConfig(radius_m=0.30, axle_axis="+z"),
                    right=WheelConfig(radius_m=0.30, axle_axis="-z", node=1))


# ---------------------------------------------------------------------------------------------------- estimators


def test_speed_scale_recovers_the_radius_scale_and_gates_outliers() -> None:
    rng = np.random.default_rng(3)
    v_true = np.abs(8.0 + 4.0 * np.sin(np.arange(1500) / 60.0))
    v_wheels = v_true / 0.973  # the nominal radius is 2.7 % too large: the wheels read fast
    v_gps = v_true + rng.normal(0, 0.05, v_true.size)
    v_gps[::97] += 3.0  # multipath epochs
    ss = calib.SpeedScale()
    ss.add_many(v_wheels, v_gps)
    est = ss.estimate()
    assert est is not None and est.source == "gps speed"
    assert est.value == pytest.approx(0.973, abs=3 * est.sigma) and est.sigma < 1e-3
    assert ss.outliers >= 10
    # slow epochs are not used: a still receiver's speed is noise
    assert not ss.add(0.3, 1.0) and ss.estimate() is not None


def _fixes(rng: np.random.Generator, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    """5 Hz fixes of the track (t, x, y): 3 m / 60 s Gauss-Markov wander (the simulator's model) and 1.5 m white."""
    from inertial_gateway.sim.model import gauss_markov

    gt = t[::20]
    wander = gauss_markov(rng, gt, 3.0, 60.0, dims=2)
    return (gt, np.interp(gt, t, x) + wander[:, 0] + rng.normal(0, 1.5, gt.size),
            np.interp(gt, t, y) + wander[:, 1] + rng.normal(0, 1.5, gt.size))


def test_displacement_scale_from_positions_alone() -> None:
    """A 2 km drive (a rounded rectangle, laps), fixes with 1.5 m white noise + 3 m / 60 s wander, dead reckoning
    1 % long: the scale is found to well under 1 %, with an honest sigma."""
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 400.0, 0.01)
    v = 5.0
    s = v * t
    ang = s / 60.0  # a circle of radius 60 m: 5.3 laps
    x, y = 60.0 * np.sin(ang), 60.0 * (1 - np.cos(ang))
    dr_x, dr_y, dr_s = 1.01 * x, 1.01 * y, 1.01 * s
    gt, ge, gn = _fixes(rng, t, x, y)
    est = calib.displacement_scale(t, dr_x, dr_y, dr_s, gt, ge, gn)
    assert est is not None and est.n >= 4
    assert est.value == pytest.approx(1 / 1.01, abs=max(3 * est.sigma, 1e-3))
    assert 1e-4 < est.sigma < 0.02  # 4 stretches of 500 m: the pessimistic sigma (correlated wander)


def test_track_and_relative_scale_from_the_yaw_rate() -> None:
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 300.0, 0.01)
    v = 6.0 + np.sin(t / 17.0)
    w = 0.3 * np.sin(t / 9.0)  # turning both ways
    b = 1.52
    v_l, v_r = (v - w * b / 2) * (1 - 0.002), (v + w * b / 2) * (1 + 0.002)  # the right reads 0.4 % faster
    yaw = w + rng.normal(0, 0.01, t.size)
    track, rel = calib.track_and_relative_scale(t, v_l, v_r, yaw, np.full(t.size, 1e-4), 1.45)
    assert track is not None and rel is not None
    assert track.value == pytest.approx(b, abs=max(3 * track.sigma, 0.01))
    assert rel.value == pytest.approx(0.004, abs=max(3 * rel.sigma, 2e-4))


def test_compass_offset_against_the_course() -> None:
    t = np.arange(0.0, 300.0, 0.1)
    course = 0.3 * np.sin(t / 40.0)
    yaw = course + math.radians(-43.0) + np.random.default_rng(1).normal(0, 0.02, t.size)
    est = calib.compass_offset(t, yaw, t[::5], course[::5])
    assert est is not None and est.value == pytest.approx(-43.0, abs=max(3 * est.sigma, 0.5))


# ---------------------------------------------------------------------------------------------------- the file


def _cal(scale: float = 0.975, sigma: float = 0.001) -> calib.Calibration:
    cal = calib.Calibration.for_vehicle(CAR)
    cal.estimates["radius_scale"] = calib.Estimate(scale, sigma, 100, "gps speed")
    return cal


def test_save_load_round_trip_and_apply(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "car.json"
    calib.save(path, _cal())
    assert [p.name for p in path.parent.iterdir()] == ["car.json"]  # no temporary file left
    cal, warning = calib.load(path, CAR)
    assert warning is None and cal.estimates["radius_scale"].value == 0.975
    cfg = CalibrationConfig()
    vehicle, applied = calib.apply(CAR, cal, cfg)
    assert applied == ["radius_scale"] and vehicle.left.effective_radius_m == pytest.approx(0.2925)
    # a sigma above the threshold is not applied
    _, applied = calib.apply(CAR, _cal(sigma=0.01), cfg)
    assert applied == []


@pytest.mark.parametrize(
    "content, why",
    [
        ("{not json", "calibration not used"),
        ('{"format": "inertial-gateway calibration", "version": 1, "vehicle": {"name": "car"', "calibration not used"),
        ('{"format": "something else"}', "not a calibration file"),
        ('{"format": "inertial-gateway calibration", "version": 99}', "version 99"),
        (('{"format": "inertial-gateway calibration", "version": 1, "vehicle": {"name": "car", "track_width_m": 1.45,'
         ' "radius_m": {"left": 0.3, "right": 0.3}}, "estimates": {"radius_scale": {"value": "x", "sigma": 1}}}'),
         "calibration not used"),
    ],
)
def test_a_corrupt_or_truncated_file_is_a_warning_and_the_configured_values(tmp_path: Path, content: str,
                                                                             why: str) -> None:
    path = tmp_path / "car.json"
    path.write_text(content)
    cal, warning = calib.load(path, CAR)
    assert warning is not None and why in warning and str(path) in warning
    assert cal.estimates == {}


def test_another_vehicles_file_is_not_used(tmp_path: Path) -> None:
    path = tmp_path / "car.json"
    calib.save(path, _cal())
    other = VehicleConfig(name="husky")
    cal, warning = calib.load(path, other)
    assert warning is not None and "'car'" in warning and cal.estimates == {}
    resized = VehicleConfig(name="car", track_width_m=1.50, left=CAR.left, right=CAR.right)
    cal, warning = calib.load(path, resized)
    assert warning is not None and "track" in warning and cal.estimates == {}


def test_merging_converges_and_a_changed_vehicle_replaces_the_old_value() -> None:
    prior = _cal(0.975, 0.002)
    m = calib.merged(prior, {"radius_scale": calib.Estimate(0.977, 0.002, 50, "gps speed")}, 1000.0)
    e = m.estimates["radius_scale"]
    assert e.value == pytest.approx(0.976) and e.sigma == pytest.approx(0.002 / math.sqrt(2))
    assert m.drives == 1 and m.distance_m == 1000.0
    changed = calib.merged(prior, {"radius_scale": calib.Estimate(0.995, 0.001, 50, "gps speed")}, 1000.0)
    assert changed.estimates["radius_scale"].value == 0.995 and "replaced" in changed.estimates["radius_scale"].source


# ---------------------------------------------------------------------------------------------------- real drives


def _dr_drift_pct(report: dict) -> float:
    return float(report["accuracy"]["dead_reckoning"]["course_aligned"]["max_error_pct_of_path"])


def _speed_rmse(report: dict) -> float:
    sp = report["accuracy"]["speed"]
    return max(sp["left"]["rmse_m_s"], sp["right"]["rmse_m_s"])


def test_rim_drive_calibrates_then_hub_drive_uses_its_file(tmp_path: Path) -> None:
    """Issue 12: wid-trial10-rim (rim IMUs, GPS with speed) from its nominal vehicle.toml: DR drift <= 1.5 % of
    path, speed RMSE <= 0.05 m/s; then wid-trial10 (hub IMUs of the same wheels, no GPS speed) with the
    calibration file the rim drive wrote: DR drift <= 1.5 %, speed RMSE <= 0.03 m/s. Without the file the hub drive
    cannot learn the radius (190 m of positions: sigma 4 %) and its speed is 2.7 % off."""
    data = SHARED / "data"
    cal_file = tmp_path / "wid-car.json"
    rim = process_drive(data / "wid-trial10-rim", tmp_path / "rim", plots=False, progress=False,
                        calibration_file=cal_file)
    assert "radius_scale" in rim["self_calibration"]["applied"]
    assert rim["self_calibration"]["saved"] and cal_file.exists()
    assert _dr_drift_pct(rim) <= 1.5
    assert _speed_rmse(rim) <= 0.05
    kept = json.loads(cal_file.read_text())
    # the effective rolling radius from RTK is 0.292 m; the rim IMUs' z rates read 0.2927 m because their axes are
    # 2 and 5 deg off the axle: the in-plane estimator takes the tilt out (docs/inplane.md eq. I15)
    assert kept["estimates"]["radius_scale"]["value"] == pytest.approx(0.292 / 0.30, abs=0.002)

    hub = process_drive(data / "wid-trial10", tmp_path / "hub", plots=False, progress=False,
                        calibration_file=cal_file)
    assert "radius_scale" in hub["self_calibration"]["applied_from_file"]
    assert _dr_drift_pct(hub) <= 1.5
    assert _speed_rmse(hub) <= 0.03

    alone = process_drive(data / "wid-trial10", tmp_path / "alone", plots=False, progress=False)
    assert "radius_scale" not in alone["self_calibration"]["applied"]
    assert _speed_rmse(alone) > 0.05


def test_process_with_a_foreign_file_notes_it_and_leaves_it(tmp_path: Path) -> None:
    path = tmp_path / "husky.json"
    calib.save(path, calib.Calibration.for_vehicle(VehicleConfig(name="husky")))
    before = path.read_bytes()
    drive = tmp_path / "drive"
    shutil.copytree(SHARED / "data" / "wid-trial10", drive)
    report = process_drive(drive, tmp_path / "out", plots=False, progress=False, calibration_file=path)
    assert any("calibration not used" in n and "husky" in n for n in report["notes"])
    assert not report["self_calibration"]["saved"] and path.read_bytes() == before


# ---------------------------------------------------------------------------------------------------- online


def test_the_daemons_core_calibrates_online_and_publishes_it() -> None:
    """GatewayCore fed receiver frames (both wheels at 20 rad/s, radius 0.1651 m: 3.30 m/s by the wheels) and RMC
    fixes whose Doppler speed says 3 % less: the core's `calibration` key converges to a radius scale of 0.97, and
    a core started from a file that holds it applies it to the wheel speeds."""
    from test_recording import _synthetic_streams

    from inertial_gateway.config import GatewayConfig
    from inertial_gateway.core import GatewayCore
    from inertial_gateway.gnss import KNOT_M_S

    cfg = GatewayConfig()
    v_wheels = 20.0 * cfg.vehicle.left.effective_radius_m
    reads, _ = _synthetic_streams(12.0, omega=20.0, speed_knots=0.97 * v_wheels / KNOT_M_S)

    def run(core: GatewayCore) -> list[tuple[str, dict]]:
        outs: list[tuple[str, dict]] = []
        next_tick = reads[0][0] + 1.0
        for t, ch, data in reads:
            while t >= next_tick:
                outs += core.tick(next_tick)
                next_tick += 1.0
            outs += core.on_wheel_bytes(t, data) if ch == "raw/wheels" else core.on_gps_bytes(t, data)
        return outs

    outs = run(GatewayCore(cfg))
    cals = [p for k, p in outs if k == "calibration"]
    assert len(cals) >= 10 and cals[0]["radius_scale"] is None  # nothing known at the start
    last = cals[-1]
    assert last["radius_scale"] == pytest.approx(0.97, abs=0.002) and last["radius_scale_sigma"] < 0.002
    # applied mid-drive once known to 0.2 %: later speeds are the Doppler speed's, the distance so far is kept
    assert last["applied"] == "radius_scale"
    first_applied = next(i for i, p in enumerate(cals) if p["applied"])
    assert 0 < first_applied < len(cals) - 1
    speeds = [(p["t"], p["speed_m_s"]) for k, p in outs if k == "wheels/left/speed" and p["speed_m_s"]]
    assert np.median([v for _, v in speeds[-100:]]) == pytest.approx(0.97 * v_wheels, rel=0.002)
    s_left = np.array([p["s_left_m"] for k, p in outs if k == "odometry" and p["s_left_m"] is not None])
    steps = np.diff(s_left)
    assert steps.max() < 1.01 * v_wheels * 0.01 and steps[-100:].min() > 0.96 * v_wheels * 0.01  # no jump
    from inertial_gateway.messages import parse_payload

    assert parse_payload("calibration", last).radius_scale == last["radius_scale"]

    kept = calib.Calibration.for_vehicle(cfg.vehicle)
    kept.estimates["radius_scale"] = calib.Estimate(0.97, 0.001, 100, "gps speed")
    core = GatewayCore(cfg, kept)
    assert core.calibration_applied == ["radius_scale"]
    speeds = [p["speed_m_s"] for k, p in run(core) if k == "wheels/left/speed" and p["speed_m_s"]]
    assert np.median(speeds[-100:]) == pytest.approx(0.97 * v_wheels, rel=0.002)


# ---------------------------------------------------------------------------------------------------- simulated


def _speed_bias_pct(report: dict) -> list[float]:
    sp = report["accuracy"]["speed"]
    return [100.0 * sp[w]["mean_error_m_s"] / sp[w]["mean_speed_m_s"] for w in ("left", "right")]


def test_radius_within_0_2_percent_in_5_minutes_with_gps_speed(tmp_path: Path) -> None:
    """Issue 12: the simulated car (tyres 2.7 % below nominal, gyro scale errors, axle tilt), 5 minutes and 1.6 km
    with the receiver's Doppler speed: the radius is found to 0.2 % (the speeds' bias after calibration)."""
    from inertial_gateway.config import FilterConfig, FusionConfig
    from inertial_gateway.processing import process_loaded
    from inertial_gateway.sim import model as sim

    d = sim.simulate("car", seed=1, rate_hz=208.0, keep_components=False)
    assert d.duration_s <= 310
    report = process_loaded(d.as_drive(), tmp_path, FilterConfig(), FusionConfig(), plots=False)
    assert report["self_calibration"]["this_drive"]["radius_scale"]["source"] == "gps speed"
    assert "radius_scale" in report["self_calibration"]["applied"]
    assert all(abs(b) <= 0.2 for b in _speed_bias_pct(report)), _speed_bias_pct(report)
    conv = np.asarray(report["self_calibration"]["radius_scale_convergence"])
    assert conv.shape[1] == 3 and conv[-1, 2] < conv[0, 2]  # the sigma shrinks as the drive goes on


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_radius_within_0_5_percent_over_2_km_from_positions_only(seed: int, tmp_path: Path) -> None:
    """Issue 12: without Doppler speed, GPS positions over 2.2 km find the radius to 0.5 % (measured 0.04-0.48 %)."""
    from inertial_gateway.config import CalibrationConfig, FilterConfig, FusionConfig
    from inertial_gateway.processing import process_loaded
    from inertial_gateway.sim import model as sim

    d = sim.simulate("car", seed=seed, rate_hz=208.0, duration_scale=1.4, keep_components=False)
    assert d.meta["path_length_m"] > 2000
    # applied whatever its sigma here (the default threshold is 0.2 %), to measure what it is worth
    report = process_loaded(d.as_drive(gps_speed=False), tmp_path, FilterConfig(), FusionConfig(), plots=False,
                            cal_cfg=CalibrationConfig(radius_sigma_max=0.01))
    assert report["self_calibration"]["this_drive"]["radius_scale"]["source"] == "gps positions"
    assert all(abs(b) <= 0.5 for b in _speed_bias_pct(report)), _speed_bias_pct(report)


def test_yaw_rate_offset_from_positions() -> None:
    """Eq. C7: a track whose heading drifts by 3e-4 rad/s (5 min of a car on a figure of eight), fixes with 1.5 m
    white noise and 3 m / 60 s wander: the offset is found within its sigma, and a track without it gives ~0."""
    rng = np.random.default_rng(11)
    t = np.arange(0.0, 300.0, 0.01)
    yaw_true = 0.8 * np.sin(2 * np.pi * t / 100.0)
    v = 8.0
    x = np.cumsum(v * np.cos(yaw_true)) * 0.01
    y = np.cumsum(v * np.sin(yaw_true)) * 0.01
    gt, ge, gn = _fixes(rng, t, x, y)
    for r_true in (3e-4, 0.0):
        yaw_dr = yaw_true + r_true * t
        dx = np.cumsum(v * np.cos(yaw_dr)) * 0.01
        dy = np.cumsum(v * np.sin(yaw_dr)) * 0.01
        est = calib.yaw_rate_offset(t, dx, dy, yaw_dr, gt, ge, gn)
        assert est is not None and est.sigma < 2e-4
        assert est.value == pytest.approx(r_true, abs=max(3 * est.sigma, 5e-5)), (r_true, est)
    # applied as the posterior with its prior: a poorly known offset is mostly left out
    cal = calib.Calibration.for_vehicle(CAR)
    cal.estimates["yaw_rate_offset_rad_s"] = calib.Estimate(1e-3, 1e-3, 10, "gps positions")
    assert abs(calib.yaw_rate_offset_applied(cal)) < 1e-4
    cal.estimates["yaw_rate_offset_rad_s"] = calib.Estimate(3e-4, 2e-5, 10, "gps positions")
    assert calib.yaw_rate_offset_applied(cal) == pytest.approx(3e-4, rel=0.02)


def test_the_calibration_message_has_every_estimate() -> None:
    """The calibration key's dataclass knows every estimate of the file (nothing lands in `extra`)."""
    import dataclasses

    from inertial_gateway.messages import CalibrationMsg

    names = {f.name for f in dataclasses.fields(CalibrationMsg)}
    assert {n for e in calib.ESTIMATES for n in (e, f"{e}_sigma")} <= names
