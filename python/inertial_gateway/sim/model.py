"""Simulated drives: a differential-drive vehicle with two rim-mounted inertial speed sensors, GPS and a compass.

`simulate(scenario, seed)` returns a `SimulatedDrive` (numpy arrays in memory); `write_drive(drive, out_dir)` writes it in the
interchange layout of ``shared/interchange.md`` (imu.csv, gps.csv, heading.csv, vehicle.toml) plus truth.csv (and
truth.json, the simulation's settings). ``inertial-gateway simulate --scenario NAME --out DRIVE`` does both;
with ``--serial`` it plays the drive in real time into pseudo-terminals instead (see `serialsim`).

Everything random comes from ``seed``: each noise source has its own generator derived from (seed, source name),
so the same seed gives the same drive bit for bit, and changing one model does not reshuffle the others.

Physical models (one section each below; the numbers are in the `*Model` dataclasses):

Vehicle and path (unicycle / differential drive)
    The path is a curvature profile over arc length s: straights, and turns of angle theta at radius R entered and
    left through clothoid ramps of the curvature (and `GnssOutage` markers, see GPS). Heading psi(s) = integral
    kappa ds, position = integral of (cos psi, sin psi) ds, in UTM metres around a real origin (default near IIT
    Kharagpur, zone 45N). The speed profile v(s) is the fastest one under each segment's speed limit with bounded
    acceleration and braking, starting and ending each leg (between stops) at rest; time follows from dt = ds / v,
    then v(t) is smoothed (0.4 s triangle) to bound the jerk. Wheel speeds: v_left = v (1 - kappa b / 2),
    v_right = v (1 + kappa b / 2) with b the track width, so v = (v_l + v_r) / 2 and yaw rate = (v_r - v_l) / b =
    v kappa (paper eq. 16).
    Wheel distance s_left = s - b/2 (psi - psi0); the wheel angle phi = integral v_wheel / r_eff dt (no slip; r_eff
    below). truth.csv holds the ground truth (v_left, v_right are ground speeds of the wheel centres).

Tyres: effective rolling radius (`TyreModel`; the vehicle.toml keeps the nominal radius r0)
    r_eff = r0 (1 + offset + offset_sigma N) (1 + growth (v_wheel / v_ref)^2 - k_load dL): a fixed offset per wheel
    (default -2.7 % +- 0.2 %, as the WID car's 0.292 m for a nominal 0.30 m: a product that does not calibrate is
    2.7 % long), growing with speed (+0.15 % at 10 m/s) and shrinking under load, with the wheel's relative load
    change dL = 2 h (a_long / wheelbase + side a_lat / track) / g (rear wheels, side -1 left, +1 right; the outer
    wheel of a turn and both rear wheels under acceleration carry more): about 0.1-0.2 % in the car's turns, in
    opposite directions on the two wheels. truth.json has the static radius and the mean over the drive (distance /
    wheel angle), the number a radius calibration should find.

Rim sensor kinematics (rigid wheel, vehicle frame x forward, y left, z up)
    The wheel spins about its axle (+y, positive rolling forward) at spin = v_wheel / r_eff and yaws with the vehicle at
    omega_z: omega = spin e_y + omega_z e_z. In the wheel's body frame (b1, b2 in the wheel plane turning with phi,
    b3 = e_y along the axle) the gyro reads (omega_z cos phi, -omega_z sin phi, spin): the axle axis sees the spin,
    the two in-plane axes see the yaw rate turning with the wheel (their magnitude is |omega_z|). The accelerometer at
    p = r_s b1, r_s from the axle, reads the specific force f = a_center + alpha x p + omega x (omega x p) - g, with
    a_center = (dv_wheel/dt, v_wheel omega_z, 0), alpha = (-spin omega_z, dspin/dt, domega_z/dt), g = (0, 0, -9.80665):
    gravity turning with the wheel, the centripetal -spin^2 r_s (along b1, towards the axle) and the tangential
    dspin/dt r_s (along b2) terms.
    Mounting (`MountModel` per wheel): r_s and a tilt. Presets: `RIM_MOUNT` r_s 0.15 m, tilt 2-5.5 deg (the WID car's
    rim IMUs: 0.153 m, 2.1 and 5.2 deg, 21-28 m/s^2 centripetal), `HUB_MOUNT` 0.015 m, 0.5-2 deg (its hub IMUs:
    0.6-1.4 cm, 0.3-1.5 deg); the car has `RIM_MOUNT`, the Husky 0.08 m with the rim tilts. The sensor's axes are
    the body axes rotated by the tilt delta (uniform in the range, per wheel) about a random in-plane axis
    (`tilt_matrix`), gyro and accelerometer alike: the axle axis reads spin cos(delta) (0.4 % low at 5 deg) and the
    spin leaks into the in-plane axes as spin sin(delta) along a direction fixed in the sensor frame. The
    vehicle.toml ``axle_axis`` (e.g. "-z") names the sensor axis k along the axle with the sign s that reads positive
    rolling forward; sensor axis k = s b3', axis k+1 = b1', axis k+2 = s b2' (a proper rotation), with a random
    mounting angle on the rim (phi0).

Gyro errors (per axis, per wheel; paper eq. 1 G_meas = omega + b + eps, extended)
    G_meas = (1 + scale) (omega + vibration) + bias + white: a sensitivity (scale) error per axis and wheel
    (N(0, 0.3 %), independent; the WID car's two gyros differ by 0.2 %); bias = turn-on bias (N(0, 3 dps) on every
    axis, axle and in-plane) + rate random walk + bias instability (Gauss-Markov, tau 100 s) + g-sensitivity G f;
    white noise (ARW, per-sample variance from speedcore.GyroNoise), speed-dependent road vibration (band-limited
    around the suspension/tyre resonance, RMS proportional to speed), then quantisation to the full-scale setting's
    sensitivity (docs/protocol.md table: 70 mdps/LSB at 2000 dps) and saturation at the int16 register
    (-32768 .. 32767 counts, 2294 dps at the 2000 dps setting; the datasheet guarantees 2000): the car's axle gyro
    saturates above 11.7 m/s (`car-tunnel` drives 13 m/s).
    The noise numbers come from `speedcore.GyroNoise.lsm6ds33()` (the LSM6DS33 datasheet, 7 mdps/sqrt(Hz)).
Accelerometer errors
    turn-on bias, white noise (90 ug/sqrt(Hz), LSM6DS33 datasheet), vibration proportional to speed, quantisation at
    the full scale (0.488 mg/LSB at +-16 g) and saturation at the int16 register (15.99 g): on the car's rim
    (0.15 m) the centripetal term alone passes 16 g at about 10 m/s.
Timing and radio
    Each IMU samples at ODR (1 + e) with its own oscillator error e; samples travel in radio packets of 4. A packet
    is sent after its last sample; collisions (probability from docs/protocol.md section 4) cost auto-retransmit
    delays, packets stay in order per node. Packets are lost independently (``loss_prob``) and in rare bursts; a
    lost packet's samples are missing from imu.csv and show as a sequence gap on the serial stream. Node micros()
    clocks and the receiver's have random offsets and drift (tens of ppm). imu.csv rows are interleaved in the
    order the receiver would deliver them (packet arrival), stamped with the true sample time plus jitter.
GPS (5 Hz)
    position error = white noise + first-order Gauss-Markov wander (slowly correlated) + rare multipath outliers of
    tens of metres (lasting one to a few fixes), plus short outages: fix = 0 (gps.csv writes them as 0,0 with
    HDOP 99.99, as loggers do; readers must ignore such rows). HDOP wanders slowly and rises around outages.
    Tunnels: a `GnssOutage(duration_s)` marker in the segments starts an outage (fix = 0) when the vehicle drives
    past it (`car-tunnel`: 60 s while driving at 8 m/s); truth.json lists them (``gps.tunnels_s``).
Compass / INS yaw
    yaw = true yaw (true north, i.e. grid yaw plus the UTM meridian convergence) + offset + Gauss-Markov magnetic
    wander + white noise. The car's compass is -43 deg off (the WID car's is 13-43 deg off) and wanders 5 deg.

truth.json (``SimulatedDrive.meta``) holds the settings (``models``) and, per wheel (``wheels.left`` / ``.right``),
the true value of each drawn error: ``gyro_turn_on_bias_rad_s``, ``gyro_scale_error``, ``accel_turn_on_bias_m_s2``
(sensor axes), ``axle_tilt_deg``, ``axle_tilt_azimuth_deg``, ``axle_in_sensor`` (the true axle in sensor axes),
``mount_radius_m``, ``mount_phase_deg``, ``radius_nominal_m``, ``radius_static_m``, ``radius_offset``,
``radius_mean_m``, ``gyro_saturated_samples``, ``accel_saturated_samples``; vehicle.toml keeps the nominal values.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .. import speedcore
from ..config import VehicleConfig, WheelConfig
from ..gnss import wrap_angle
from ..interchange import Drive, GpsData, HeadingData, ImuData, TruthData

F64 = npt.NDArray[np.float64]

G_M_S2 = 9.80665
DEG = math.pi / 180.0
WHEELS = ("left", "right")
# docs/protocol.md, from speedcore's tables: gyro full scale (dps) -> sensitivity (mdps/LSB); accelerometer full
# scale (g) -> mg/LSB; the output data rates; gyro samples per radio packet
_TABLES = speedcore.PROTOCOL_TABLES
GYRO_SENSITIVITY_MDPS = {dps: mdps for _, dps, mdps in _TABLES["GYRO_FULL_SCALES"]}
ACCEL_SENSITIVITY_MG = {g: mg for _, g, mg in _TABLES["ACCEL_FULL_SCALES"]}
ODR_TABLE_HZ = tuple(hz for _, hz in _TABLES["OUTPUT_DATA_RATES"])
SAMPLES_PER_PACKET = int(_TABLES["MAX_GYRO_SAMPLES"])
KHARAGPUR_LAT_LON = (22.3149, 87.3105)  # IIT Kharagpur campus
# Start of every simulated drive (drive t = 0), UTC; GPS epochs fall on whole 0.2 s of this clock.
DRIVE_EPOCH_UTC = _dt.datetime(2024, 3, 15, 5, 30, 0, tzinfo=_dt.UTC)


# ============================================================================================== models


@dataclass(frozen=True)
class GyroModel:
    """Gyro error model of one rim sensor (all axes alike). Noise numbers default to the speedcore preset."""

    preset: str = "lsm6ds33"  # speedcore.GyroNoise preset for white noise, bias instability and rate random walk
    full_scale_dps: int = 2000
    turn_on_bias_dps: float = 3.0  # sigma per axis; datasheet "zero-rate level" is +-10 dps typical (about 3 sigma)
    bias_tau_s: float = 100.0  # correlation time of the bias-instability Gauss-Markov process
    g_sensitivity_dps_per_g: float = 0.02  # sigma of each entry of the 3x3 g-sensitivity matrix (typical MEMS)
    # sensitivity (scale) error, relative, sigma per axis and wheel; the WID car's two rim gyros differ by 0.2 %
    scale_error_sigma: float = 0.003


@dataclass(frozen=True)
class AccelModel:
    """Accelerometer error model (LSM6DS33 datasheet numbers)."""

    full_scale_g: int = 16
    noise_density_ug_rthz: float = 90.0
    turn_on_bias_mg: float = 20.0  # sigma per axis; datasheet zero-g level +-40 mg typical


@dataclass(frozen=True)
class VibrationModel:
    """Road vibration seen by the rim sensor: band-limited noise with RMS proportional to speed."""

    gyro_rad_s_per_m_s: float = 0.02  # in-plane angular vibration RMS per m/s of wheel speed
    gyro_axle_factor: float = 0.5  # torsional (axle-axis) vibration relative to the in-plane axes
    accel_m_s2_per_m_s: float = 0.5
    resonance_hz: float = 12.0  # tyre / suspension resonance
    q: float = 1.5  # quality factor of the resonance


@dataclass(frozen=True)
class RadioModel:
    """Radio link and clocks (docs/protocol.md section 4)."""

    loss_prob: float = 0.003  # independent loss of a packet after all retries
    burst_rate_hz: float = 1.0 / 60.0  # rate of loss bursts (interference)
    burst_s: tuple[float, float] = (0.01, 0.1)  # duration range of a burst (every packet in it is lost)
    collision_prob: float = 0.24  # first transmission collides with the other node's
    retry_delay_us: tuple[float, float] = (250.0, 500.0)  # auto-retransmit delay, left and right node
    packet_air_us: float = 461.0  # one acknowledged transmission
    odr_error_sigma: float = 0.002  # IMU oscillator: relative ODR error
    node_drift_ppm_sigma: float = 20.0  # node and receiver micros() clocks
    timestamp_jitter_s: float = 1e-4  # imu.csv timestamps: jitter of the logger's time sync


@dataclass(frozen=True)
class GpsModel:
    """Consumer GNSS receiver (the paper: "GPS data is usually off by at least 5 m" in India)."""

    rate_hz: float = 5.0
    white_m: float = 1.5  # per axis
    wander_m: float = 3.0  # per axis, Gauss-Markov
    wander_tau_s: float = 60.0
    outlier_prob: float = 0.01  # per fix, start of a multipath episode
    outlier_m: tuple[float, float] = (15.0, 50.0)
    outlier_len: tuple[int, int] = (1, 3)  # fixes
    outage_rate_hz: float = 1.0 / 90.0  # fix = 0 episodes
    outage_s: tuple[float, float] = (0.6, 3.0)
    hdop: tuple[float, float] = (0.8, 1.6)
    alt_m: float = 30.0  # above mean sea level (Kharagpur)
    geoid_sep_m: float = -63.0
    latency_s: float = 0.08  # serial: a fix is sent this long after its epoch


@dataclass(frozen=True)
class HeadingModel:
    """Compass / INS yaw."""

    rate_hz: float = 10.0
    offset_deg: float = 1.5
    wander_deg: float = 1.0  # Gauss-Markov
    wander_tau_s: float = 100.0
    white_deg: float = 0.3


@dataclass(frozen=True)
class MountModel:
    """Where one wheel's sensor sits: the accelerometer's distance from the axle, and the range of the angle between
    the sensor's axle axis and the true axle (drawn per wheel and seed, uniformly; ``(x, x)`` fixes it)."""

    radius_m: float
    tilt_deg: tuple[float, float]


# The WID car (shared/data/README.md): rim IMUs 0.153-0.154 m off the axle, tilted 2.1 and 5.2 deg; hub IMUs
# 0.6-1.4 cm off, tilted 0.3-1.5 deg. The presets are at least that bad.
RIM_MOUNT = MountModel(radius_m=0.15, tilt_deg=(2.0, 5.5))
HUB_MOUNT = MountModel(radius_m=0.015, tilt_deg=(0.5, 2.0))


@dataclass(frozen=True)
class TyreModel:
    """Effective rolling radius of a rear tyre (ground distance per radian of wheel rotation) against the nominal
    radius of vehicle.toml: a fixed offset per wheel, growing with speed, shrinking under load (see the module
    docstring). The WID car rolls on 0.292 m for its nominal 0.30 m (-2.7 %)."""

    offset: float = -0.027  # mean relative offset of the effective radius at rest from the nominal
    offset_sigma: float = 0.002  # per wheel, independent (pressure, wear): the two radii differ
    speed_growth: float = 0.0015  # relative change at speed_ref_m_s, proportional to speed^2 (negative: shrinks)
    speed_ref_m_s: float = 10.0
    load_coeff: float = 0.015  # relative decrease per unit relative increase of the wheel's vertical load

    @classmethod
    def nominal(cls) -> TyreModel:
        """Rolls exactly on the nominal radius (no offset, no speed or load change): the old, too easy, model."""
        return cls(offset=0.0, offset_sigma=0.0, speed_growth=0.0, load_coeff=0.0)


@dataclass(frozen=True)
class VehicleModel:
    """Geometry of the simulated vehicle, its tyres and the mounting of its two rim sensors."""

    name: str = "husky"
    track_width_m: float = 0.555
    radius_m: float = 0.1651  # nominal, as written to vehicle.toml; the tyre model gives the true radius
    axle_axis: tuple[str, str] = ("+z", "-z")  # left, right
    mounts: tuple[MountModel, MountModel] = (MountModel(0.08, RIM_MOUNT.tilt_deg),) * 2  # left, right
    tyre: TyreModel = TyreModel()
    wheelbase_m: float = 0.512  # load transfer (tyre model)
    cg_height_m: float = 0.2
    accel_m_s2: float = 0.8
    brake_m_s2: float = 1.0
    clothoid_m: float = 1.0  # length of the curvature ramps into and out of a turn


@dataclass(frozen=True)
class Stand:
    """Standing still (bias initialisation at the start, or a stop)."""

    duration_s: float


@dataclass(frozen=True)
class Straight:
    """A straight of ``length_m`` driven at ``speed_m_s``."""

    length_m: float
    speed_m_s: float


@dataclass(frozen=True)
class Turn:
    """A turn of ``angle_deg`` (positive left, counter-clockwise) at ``radius_m``."""

    angle_deg: float
    radius_m: float
    speed_m_s: float


@dataclass(frozen=True)
class GnssOutage:
    """A marker (no length): the GNSS receiver has no fix from the moment the vehicle passes here for
    ``duration_s`` (a tunnel)."""

    duration_s: float


Segment = Stand | Straight | Turn | GnssOutage


@dataclass(frozen=True)
class Scenario:
    """A simulated drive: the vehicle, its segments in order, start pose and the sensor, radio and GNSS models."""

    name: str
    description: str
    vehicle: VehicleModel
    segments: tuple[Segment, ...]
    yaw0_enu: float = 0.3  # initial heading (rad, ENU, grid)
    origin_lat_lon: tuple[float, float] = KHARAGPUR_LAT_LON
    gyro: GyroModel = GyroModel()
    accel: AccelModel = AccelModel()
    vibration: VibrationModel = VibrationModel()
    radio: RadioModel = RadioModel()
    gps: GpsModel = GpsModel()
    heading: HeadingModel = HeadingModel()


HUSKY = VehicleModel()
CAR = VehicleModel(
    name="car",
    track_width_m=1.45,
    radius_m=0.30,
    axle_axis=("+y", "-x"),
    mounts=(RIM_MOUNT, RIM_MOUNT),
    wheelbase_m=2.62,
    cg_height_m=0.55,
    accel_m_s2=1.5,
    brake_m_s2=2.5,
    clothoid_m=4.0,
)


CAR_VIBRATION = VibrationModel(gyro_rad_s_per_m_s=0.005, accel_m_s2_per_m_s=0.2, resonance_hz=15.0)
# a car body's magnetometer: the WID car's is 13-43 deg off true course (-43 deg on trial 10), and wanders
CAR_COMPASS = HeadingModel(offset_deg=-43.0, wander_deg=5.0, wander_tau_s=60.0, white_deg=0.8)


def _husky_loop() -> Scenario:
    # Rounded rectangle 68 m x 44 m with four identical 90-degree corners (R 4 m): it closes exactly; 249 m.
    corner = Turn(90.0, 4.0, 1.2)
    segs: tuple[Segment, ...] = (
        Stand(10.0),
        Straight(34.0, 2.0),
        Stand(4.0),
        Straight(34.0, 2.0),
        corner,
        Straight(44.0, 2.0),
        corner,
        Straight(34.0, 1.5),
        Straight(34.0, 2.2),
        corner,
        Straight(22.0, 2.0),
        Stand(3.0),
        Straight(22.0, 2.0),
        corner,
        Stand(5.0),
    )
    return Scenario(
        "husky-loop",
        "Clearpath Husky, 249 m loop at about 2 m/s (the paper's test): standstill, stops, four turns, speed change",
        HUSKY,
        segs,
        yaw0_enu=0.3,
    )


def _car() -> Scenario:
    segs: tuple[Segment, ...] = (
        Stand(15.0),
        Straight(150.0, 8.0),
        Turn(-90.0, 15.0, 4.0),
        Straight(150.0, 8.0),
        Straight(60.0, 5.0),
        Straight(120.0, 8.0),
        Stand(8.0),
        Turn(90.0, 10.0, 3.5),
        Straight(200.0, 6.0),
        Turn(30.0, 40.0, 6.0),
        Turn(-30.0, 40.0, 6.0),
        Straight(250.0, 8.0),
        Turn(180.0, 12.0, 3.5),
        Straight(400.0, 8.0),
        Stand(5.0),
        Turn(-90.0, 15.0, 4.0),
        Straight(150.0, 7.0),
        Stand(10.0),
    )
    return Scenario(
        "car",
        "Car-sized vehicle (track 1.45 m, radius 0.30 m) up to 8 m/s, 1.6 km, with a disturbed compass (-43 deg)",
        CAR,
        segs,
        yaw0_enu=-2.2,
        vibration=CAR_VIBRATION,
        radio=RadioModel(loss_prob=0.005),
        heading=CAR_COMPASS,
    )


def _car_tunnel() -> Scenario:
    segs: tuple[Segment, ...] = (
        Stand(15.0),
        Straight(120.0, 8.0),
        Turn(90.0, 12.0, 4.0),
        Straight(200.0, 8.0),
        GnssOutage(60.0),  # the tunnel: 540 m at 8 m/s, bending on the way
        Straight(180.0, 8.0),
        Turn(-25.0, 250.0, 8.0),
        Straight(250.0, 8.0),
        Straight(300.0, 13.0),  # 47 km/h: above 11.7 m/s the axle gyro saturates, above about 9.5 the accelerometer
        Turn(-90.0, 15.0, 4.0),
        Straight(150.0, 7.0),
        Stand(10.0),
    )
    return Scenario(
        "car-tunnel",
        "Car as 'car', 1.4 km: a 60 s GNSS outage while driving through a bending 540 m tunnel at 8 m/s, then 300 m "
        "at 13 m/s where the rim gyros (2000 dps) and accelerometers (16 g) saturate",
        CAR,
        segs,
        yaw0_enu=0.8,
        vibration=CAR_VIBRATION,
        radio=RadioModel(loss_prob=0.005),
        heading=CAR_COMPASS,
    )


def _short() -> Scenario:
    segs: tuple[Segment, ...] = (
        Stand(4.0),
        Straight(10.0, 1.8),
        Turn(90.0, 3.0, 1.2),
        Straight(7.0, 2.0),
        Stand(1.5),
        Turn(-45.0, 3.0, 1.2),
        Straight(3.0, 1.5),
        Stand(2.0),
    )
    return Scenario("short", "Husky, 29 m quick drive of about 30 s for tests", HUSKY, segs, yaw0_enu=1.0)


SCENARIOS = {"husky-loop": _husky_loop, "car": _car, "car-tunnel": _car_tunnel, "short": _short}


def get_scenario(name: str) -> Scenario:
    """The named built-in scenario (``husky-loop``, ``car``, ``car-tunnel``, ``short``)."""
    try:
        return SCENARIOS[name]()
    except KeyError:
        raise ValueError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})") from None


def scaled(scenario: Scenario, duration_scale: float) -> Scenario:
    """The scenario with straight lengths and standstill durations multiplied by ``duration_scale`` (turns kept).

    Standstills of 3 s or more stay at least 3 s (the bias initialisation needs 2 s of rest)."""
    if duration_scale <= 0:
        raise ValueError("duration_scale must be positive")
    segs: list[Segment] = []
    for seg in scenario.segments:
        if isinstance(seg, Stand):
            d = seg.duration_s * duration_scale
            segs.append(Stand(max(3.0, d) if seg.duration_s >= 3.0 else d))
        elif isinstance(seg, Straight):
            segs.append(Straight(seg.length_m * duration_scale, seg.speed_m_s))
        else:
            segs.append(seg)
    return dataclasses.replace(scenario, segments=tuple(segs))


# ============================================================================================== noise presets


@dataclass(frozen=True)
class GyroNoiseNumbers:
    """A gyro preset's noise: density (deg/s/sqrt(Hz)), bias instability (deg/s), rate random walk
    (deg/s/sqrt(s)) and the white-noise variance per sample at the simulated rate ((rad/s)^2)."""

    noise_density_dps_rthz: float
    bias_instability_dps: float
    rate_random_walk_dps_per_s_rthz: float
    white_variance_rad2_s2: float  # per sample at the simulated rate


def gyro_noise_numbers(preset: str, sample_rate_hz: float) -> GyroNoiseNumbers:
    """The noise of a gyro preset from `speedcore.GyroNoise` (the one source of these numbers)."""

    noise = getattr(speedcore.GyroNoise, preset)()
    return GyroNoiseNumbers(
        float(noise.noise_density_dps_rthz),
        float(noise.bias_instability_dps),
        float(noise.rate_random_walk_dps_per_s_rthz),
        float(noise.white_variance_rad2_s2(sample_rate_hz)),
    )


# ============================================================================================== randomness


def _rng(seed: int, what: str) -> np.random.Generator:
    """An independent generator per noise source: (seed, crc32(name))."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(what.encode())])


def gauss_markov(rng: np.random.Generator, t: F64, sigma: float, tau_s: float, dims: int = 1) -> F64:
    """First-order Gauss-Markov process (stationary, std ``sigma``, correlation time ``tau_s``) at times ``t``.

    Generated exactly at the given (sorted) times: x_k = e^(-dt/tau) x_(k-1) + sqrt(1 - e^(-2 dt/tau)) sigma w_k.
    Returns (len(t), dims)."""
    n = len(t)
    out = np.zeros((n, dims))
    if n == 0 or sigma == 0:
        return out
    w = rng.standard_normal((n, dims))
    dt = np.diff(t, prepend=t[0])
    phi = np.exp(-dt / tau_s)
    q = sigma * np.sqrt(1.0 - phi**2)
    x = sigma * w[0]
    out[0] = x
    for k in range(1, n):  # at coarse rates only (GPS, heading, the bias grid): a few thousand steps
        x = phi[k] * x + q[k] * w[k]
        out[k] = x
    return out


def band_noise(rng: np.random.Generator, n: int, rate_hz: float, f0_hz: float, q: float, dims: int) -> F64:
    """Unit-RMS noise shaped by a second-order resonance at ``f0_hz`` (FFT filtering of white noise), (n, dims)."""
    if n == 0:
        return np.zeros((0, dims))
    w = rng.standard_normal((n, dims))
    spec = np.fft.rfft(w, axis=0)
    f = np.fft.rfftfreq(n, 1.0 / rate_hz)
    # band-pass |H| of a resonator: (f f0 / Q) / sqrt((f0^2 - f^2)^2 + (f f0 / Q)^2)
    h = (f * f0_hz / q) / np.sqrt((f0_hz**2 - f**2) ** 2 + (f * f0_hz / q) ** 2 + 1e-30)
    x = np.fft.irfft(spec * h[:, None], n=n, axis=0)
    rms = np.sqrt(np.mean(x**2, axis=0))
    return x / np.where(rms > 0, rms, 1.0)


# ============================================================================================== path and motion


@dataclass
class Path2D:
    """The path on an arc-length grid (local frame, origin at the start, heading psi relative to the start)."""

    s: F64
    kappa: F64
    dkappa_ds: F64
    psi: F64
    x: F64
    y: F64
    vlim: F64
    length_m: float
    outages: list[tuple[float, float]] = field(default_factory=list)  # GnssOutage markers: (arc length, duration)


@dataclass
class Motion:
    """The vehicle's motion on a uniform time grid: arc length, speed, acceleration."""

    dt_s: float
    t: F64
    s: F64
    v: F64
    a: F64
    duration_s: float


def build_path(
    segments: tuple[Segment, ...], clothoid_m: float, ds: float = 0.01
) -> tuple[Path2D, list[tuple[float, float]]]:
    """Curvature profile over arc length, integrated to heading and position. Returns the path (with its GNSS
    outage markers) and the stops (arc length, duration) in order, including the initial and final standstill."""
    pieces: list[tuple[float, float, float, float, float]] = []  # (s0, length, kappa_max, ramp, speed)
    stops: list[tuple[float, float]] = []
    outages: list[tuple[float, float]] = []
    s0 = 0.0
    for seg in segments:
        if isinstance(seg, Stand):
            stops.append((s0, seg.duration_s))
        elif isinstance(seg, GnssOutage):
            outages.append((s0, seg.duration_s))
        elif isinstance(seg, Straight):
            pieces.append((s0, seg.length_m, 0.0, 0.0, seg.speed_m_s))
            s0 += seg.length_m
        else:
            theta = abs(seg.angle_deg) * DEG
            ramp = min(clothoid_m, 0.5 * theta * seg.radius_m)
            length = theta * seg.radius_m + ramp  # ramps in and out, each adds half its length of full curvature
            kmax = math.copysign(1.0 / seg.radius_m, seg.angle_deg)
            pieces.append((s0, length, kmax, ramp, seg.speed_m_s))
            s0 += length
    total = s0
    n = math.ceil(total / ds) + 1
    s = np.linspace(0.0, total, n)
    kappa = np.zeros(n)
    vlim = np.zeros(n)
    for p0, length, kmax, ramp, speed in pieces:
        m = (s >= p0 - 1e-9) & (s <= p0 + length + 1e-9)
        u = s[m] - p0
        if kmax != 0.0:
            shape = np.clip(np.minimum(u, length - u) / ramp, 0.0, 1.0)
            kappa[m] = kmax * shape
        vlim[m] = np.where(vlim[m] > 0, np.minimum(vlim[m], speed), speed)
    # heading and position by trapezoidal integration (kappa is piecewise linear: exact heading at grid points)
    dsv = np.diff(s)
    psi = np.concatenate(([0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * dsv)))
    # position: integrate the chord of each step at the mid heading (second-order accurate)
    psi_mid = 0.5 * (psi[1:] + psi[:-1])
    x = np.concatenate(([0.0], np.cumsum(np.cos(psi_mid) * dsv)))
    y = np.concatenate(([0.0], np.cumsum(np.sin(psi_mid) * dsv)))
    dkappa = np.gradient(kappa, s)
    return Path2D(s, kappa, dkappa, psi, x, y, vlim, total, outages), stops


def _leg_speed(s: F64, vlim: F64, accel: float, brake: float) -> F64:
    """Fastest speed profile over a leg under vlim with |dv/dt| bounds, at rest at both ends (vectorised passes):
    forward v^2(s_i) = min_j<=i (vlim_j^2 + 2 a (s_i - s_j)), backward likewise with the braking bound."""
    lim2 = vlim**2
    lim2[0] = 0.0
    lim2[-1] = 0.0
    fwd = 2 * accel * s + np.minimum.accumulate(lim2 - 2 * accel * s)
    bwd = -2 * brake * s + np.minimum.accumulate((lim2 + 2 * brake * s)[::-1])[::-1]
    return np.sqrt(np.maximum(np.minimum(fwd, bwd), 0.0))


def build_motion(path: Path2D, stops: list[tuple[float, float]], vehicle: VehicleModel, dt_s: float = 1e-3) -> Motion:
    """Speed profile along the path with the stops, on a uniform time grid."""
    # split the path into legs at the stops
    stop_s = sorted({0.0, path.length_m, *[p for p, _ in stops]})
    dwell = {p: 0.0 for p in stop_s}
    for p, d in stops:
        dwell[p] += d
    t_tab: list[F64] = []
    s_tab: list[F64] = []
    v_tab: list[F64] = []
    t_now = 0.0
    for i, p in enumerate(stop_s):
        if dwell[p] > 0 or i == 0:
            t_tab.append(np.array([t_now, t_now + dwell[p]]))
            s_tab.append(np.array([p, p]))
            v_tab.append(np.zeros(2))
            t_now += dwell[p]
        if i + 1 == len(stop_s):
            break
        q = stop_s[i + 1]
        m = (path.s > p) & (path.s < q)
        s_leg = np.concatenate(([p], path.s[m], [q]))
        vl = np.concatenate(([0.0], path.vlim[m], [0.0]))
        v_leg = _leg_speed(s_leg - p, vl, vehicle.accel_m_s2, vehicle.brake_m_s2)
        dt_leg = 2.0 * np.diff(s_leg) / np.maximum(v_leg[1:] + v_leg[:-1], 1e-9)
        t_leg = t_now + np.concatenate(([0.0], np.cumsum(dt_leg)))
        t_tab.append(t_leg[1:])
        s_tab.append(s_leg[1:])
        v_tab.append(v_leg[1:])
        t_now = float(t_leg[-1])
    if dwell[stop_s[-1]] > 0:
        t_tab.append(np.array([t_now + dwell[stop_s[-1]]]))
        s_tab.append(np.array([path.length_m]))
        v_tab.append(np.zeros(1))
        t_now += dwell[stop_s[-1]]
    tt = np.concatenate(t_tab)
    vv = np.concatenate(v_tab)
    duration = t_now
    t = np.arange(0.0, duration + dt_s / 2, dt_s)
    v = np.interp(t, tt, vv)
    # bound the jerk: two passes of a 0.2 s moving average (a 0.4 s triangle), preserving the distance
    k = max(1, round(0.2 / dt_s))
    for _ in range(2):
        c = np.concatenate(([0.0], np.cumsum(v)))
        lo = np.clip(np.arange(len(v)) - k // 2, 0, len(v))
        hi = np.clip(lo + k, 0, len(v))
        v = (c[hi] - c[lo]) / np.maximum(hi - lo, 1)
    v[0] = 0.0
    v[-1] = 0.0
    s = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt_s)))
    s *= path.length_m / max(s[-1], 1e-12)  # the smoothing loses a hair at the ends; keep the path length exact
    a = np.gradient(v, dt_s)
    return Motion(dt_s, t, s, v, a, duration)


@dataclass
class Kinematics:
    """Vehicle kinematics at arbitrary times (vectorised lookups into the path and the motion)."""

    path: Path2D
    motion: Motion
    track_width_m: float

    def at(self, t: F64) -> dict[str, F64]:
        """The vehicle at drive times ``t`` (s), interpolated: arc length ``s`` (m), ``v`` (m/s), ``a`` (m/s^2),
        curvature ``kappa`` (1/m) and ``dkappa`` (its derivative along the path, 1/m^2), heading ``psi`` (rad,
        relative to the start), ``x``, ``y`` (m, local frame), yaw rate ``wz`` (rad/s) and its rate ``dwz`` (rad/s^2).
        """
        m, p = self.motion, self.path
        s = np.interp(t, m.t, m.s)
        v = np.interp(t, m.t, m.v)
        a = np.interp(t, m.t, m.a)
        kappa = np.interp(s, p.s, p.kappa)
        dk = np.interp(s, p.s, p.dkappa_ds)
        psi = np.interp(s, p.s, p.psi)
        x = np.interp(s, p.s, p.x)
        y = np.interp(s, p.s, p.y)
        wz = v * kappa  # yaw rate
        dwz = a * kappa + v * v * dk
        return {"s": s, "v": v, "a": a, "kappa": kappa, "dkappa": dk, "psi": psi, "x": x, "y": y, "wz": wz, "dwz": dwz}

    def wheel(self, k: dict[str, F64], side: int) -> dict[str, F64]:
        """Per-wheel quantities (side -1 left, +1 right): distance, speed and tangential acceleration."""
        h = side * 0.5 * self.track_width_m
        return {
            "s": k["s"] + h * k["psi"],
            "v": k["v"] * (1.0 + h * k["kappa"]),
            "a": k["a"] * (1.0 + h * k["kappa"]) + h * k["v"] ** 2 * k["dkappa"],
        }


# ============================================================================================== sensors


def axis_index(axle_axis: str) -> tuple[int, float]:
    """'+z' -> (2, +1.0)."""
    if len(axle_axis) != 2 or axle_axis[0] not in "+-" or axle_axis[1] not in "xyz":
        raise ValueError(f"axle_axis must be one of +x -x +y -y +z -z, got {axle_axis!r}")
    return "xyz".index(axle_axis[1]), (1.0 if axle_axis[0] == "+" else -1.0)


def body_to_sensor(v_body: F64, axle_axis: str) -> F64:
    """Map (N, 3) wheel-body components (b1, b2, b3 = axle) to the sensor axes of this mounting (a rotation)."""
    k, sign = axis_index(axle_axis)
    out = np.empty_like(v_body)
    out[:, k] = sign * v_body[:, 2]
    out[:, (k + 1) % 3] = v_body[:, 0]
    out[:, (k + 2) % 3] = sign * v_body[:, 1]
    return out


def tilt_matrix(tilt_rad: float, azimuth_rad: float) -> F64:
    """Rotation R of a sensor tilted by ``tilt_rad`` about the in-plane axis u = (cos azimuth, sin azimuth, 0) of the
    wheel-body frame: the columns of R are the sensor's nominal axes (b1', b2', b3') in body coordinates, so a body
    vector v reads ``v @ R`` (= R^T v) in them. b3' is off the axle by ``tilt_rad``."""
    u = np.array([math.cos(azimuth_rad), math.sin(azimuth_rad), 0.0])
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    return c * np.eye(3) + s * ux + (1.0 - c) * np.outer(u, u)


def effective_radius(r_static_m: float, vehicle: VehicleModel, side: int, v_wheel: F64, a_long: F64, a_lat: F64) -> F64:
    """Effective rolling radius of a rear tyre (side -1 left, +1 right) at wheel speed ``v_wheel``, vehicle
    longitudinal and lateral (left positive) acceleration: r_static (1 + growth (v / v_ref)^2 - k_load dL), with the
    wheel's relative load change dL = 2 h (a_long / wheelbase + side a_lat / track) / g (rear axle, half the mass)."""
    tyre = vehicle.tyre
    d_load = 2.0 * vehicle.cg_height_m * (a_long / vehicle.wheelbase_m + side * a_lat / vehicle.track_width_m) / G_M_S2
    return r_static_m * (1.0 + tyre.speed_growth * (v_wheel / tyre.speed_ref_m_s) ** 2 - tyre.load_coeff * d_load)


def rim_kinematics(
    wz: F64, dwz: F64, v_w: F64, a_w: F64, spin: F64, dspin: F64, phi: F64, r_sensor_m: float
) -> tuple[F64, F64]:
    """Ideal gyro (rad/s) and specific force (m/s^2) of a rim sensor in the wheel-body frame (b1, b2, b3 = axle):
    vehicle yaw rate and its rate, wheel-centre speed and acceleration, wheel spin, its rate and the wheel angle."""
    c, sn = np.cos(phi), np.sin(phi)
    n = len(wz)
    # body axes in the vehicle frame: b1 = (sin phi, 0, cos phi), b2 = (cos phi, 0, -sin phi), b3 = e_y
    b1 = np.stack([sn, np.zeros(n), c], axis=1)
    b2 = np.stack([c, np.zeros(n), -sn], axis=1)
    omega = np.stack([np.zeros(n), spin, wz], axis=1)
    alpha = np.stack([-spin * wz, dspin, dwz], axis=1)
    p = r_sensor_m * b1
    a_center = np.stack([a_w, v_w * wz, np.zeros(n)], axis=1)
    a_p = a_center + np.cross(alpha, p) + np.cross(omega, np.cross(omega, p))
    f = a_p + np.array([0.0, 0.0, G_M_S2])  # specific force = a - g, g = (0, 0, -9.80665)
    gyro_body = np.stack([wz * c, -wz * sn, spin], axis=1)
    f_body = np.stack([np.einsum("ij,ij->i", f, b1), np.einsum("ij,ij->i", f, b2), f[:, 1]], axis=1)
    return gyro_body, f_body


@dataclass
class SimulatedWheel:
    """Every sample one rim sensor produced (lost packets included), and its radio packets.

    Sample arrays are per sample (M); packet arrays per GYRO packet (P); status arrays per node STATUS packet."""

    name: str
    node: int
    axle_axis: str
    odr_hz: float  # the IMU's actual rate
    t_true: F64  # true sample times (drive clock)
    gyro_rad_s: F64  # (M, 3) measured, quantised
    accel_m_s2: F64  # (M, 3) measured, quantised
    gyro_true_rad_s: F64 | None  # (M, 3) kinematic (tilt included), noise free, before the scale error
    gyro_bias_rad_s: F64 | None  # (M, 3) total bias (turn-on, random walk, instability, g-sensitivity)
    pkt_first: npt.NDArray[np.int64]  # first sample index of each packet
    pkt_n: npt.NDArray[np.int64]  # samples in each packet (4, the last may be fewer)
    pkt_t_arrival: F64  # arrival at the receiver (drive clock)
    pkt_lost: npt.NDArray[np.bool_]
    status_t: F64  # node STATUS packets: sending time (drive clock)
    status_after_pkt: npt.NDArray[np.int64]  # sent right after this GYRO packet (seq order)
    status_lost: npt.NDArray[np.bool_]
    status_t_arrival: F64
    clock_offset_us: float  # node micros() at drive t = 0 (mod 2^32)
    clock_drift_ppm: float
    battery_mv: F64  # at each status packet
    # the true values of the sensor's errors and mounting (written to truth.json)
    gyro_scale_error: F64  # (3,) relative sensitivity error per sensor axis
    gyro_turn_on_bias_rad_s: F64  # (3,)
    accel_turn_on_bias_m_s2: F64  # (3,)
    tilt_rad: float  # angle between the sensor's axle axis and the true axle
    tilt_azimuth_rad: float  # in-plane axis of the tilt (`tilt_matrix`)
    mount_radius_m: float  # the accelerometer's distance from the axle
    mount_phase_rad: float  # wheel angle of the sensor at drive t = 0
    radius_static_m: float  # effective rolling radius at rest (nominal x (1 + offset))
    radius_mean_m: float  # wheel distance / wheel angle over the drive: what a radius calibration should find
    gyro_saturated: int  # samples with a gyro axis at the int16 limit
    accel_saturated: int
    radius_eff_m: F64 | None  # (M,) effective rolling radius per sample
    accel_true_m_s2: F64 | None  # (M, 3) kinematic specific force (tilt included), noise free

    def node_us(self, t: F64) -> npt.NDArray[np.uint32]:
        """The node's micros() at drive times ``t`` (wrapping u32)."""
        us = self.clock_offset_us + np.asarray(t) * (1.0 + self.clock_drift_ppm * 1e-6) * 1e6
        return (np.floor(us).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)

    def axle_in_sensor(self) -> F64:
        """The true axle (unit, forward rolling positive) in sensor axes: what the noise-free gyro reads per rad/s of
        wheel spin. Its axle-axis component is cos(tilt), the rest the tilt leak."""
        leak_body = tilt_matrix(self.tilt_rad, self.tilt_azimuth_rad)[2]  # R^T e3
        return body_to_sensor(leak_body[None, :], self.axle_axis)[0]


@dataclass
class ImuTable:
    """The rows of imu.csv: received samples of both wheels in delivery order."""

    t: F64  # common-clock timestamp (true sample time + jitter)
    t_true: F64
    wheel: npt.NDArray[np.uint8]  # 0 left, 1 right
    gyro_rad_s: F64
    accel_m_s2: F64
    gyro_true_rad_s: F64 | None
    gyro_bias_rad_s: F64 | None


@dataclass
class SimulatedDrive:
    """A simulated drive in memory. Positions are UTM metres (easting x, northing y) in ``utm_epsg``."""

    scenario: str
    seed: int
    rate_hz: float
    vehicle: VehicleConfig
    utm_epsg: int
    utm_zone: str
    origin_lat_lon: tuple[float, float]
    epoch_utc: _dt.datetime
    duration_s: float
    wheels: tuple[SimulatedWheel, SimulatedWheel]
    imu: ImuTable
    # GPS at 5 Hz: fix 0 rows carry NaN position
    gps_t: F64
    gps_lat: F64
    gps_lon: F64
    gps_alt: F64
    gps_fix: npt.NDArray[np.int64]
    gps_hdop: F64
    gps_num_sv: npt.NDArray[np.int64]
    gps_outlier: npt.NDArray[np.bool_]
    gps_err_east_m: F64  # error of the reported fix (white + wander + outlier)
    gps_err_north_m: F64
    gps_speed_m_s: F64
    gps_course_deg: F64
    heading_t: F64
    heading_yaw_enu: F64
    # truth at 100 Hz
    truth_t: F64
    truth_x: F64
    truth_y: F64
    truth_yaw: F64  # ENU, grid, wrapped to [-pi, pi)
    truth_v_left: F64
    truth_v_right: F64
    meta: dict[str, Any] = field(default_factory=dict)
    receiver_clock_offset_us: float = 0.0  # receiver micros() at drive t = 0
    receiver_clock_drift_ppm: float = 0.0

    def receiver_us(self, t: F64) -> npt.NDArray[np.uint32]:
        """The receiver's micros() at drive times ``t`` (wrapping u32)."""
        us = self.receiver_clock_offset_us + np.asarray(t) * (1.0 + self.receiver_clock_drift_ppm * 1e-6) * 1e6
        return (np.floor(us).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)

    def truth_at(self, t: F64) -> dict[str, F64]:
        """Truth interpolated at drive times ``t`` (yaw unwrapped before interpolating)."""
        t = np.asarray(t, dtype=float)
        yaw = np.unwrap(self.truth_yaw)
        return {
            "x": np.interp(t, self.truth_t, self.truth_x),
            "y": np.interp(t, self.truth_t, self.truth_y),
            "yaw": wrap_angle(np.interp(t, self.truth_t, yaw)),
            "v_left": np.interp(t, self.truth_t, self.truth_v_left),
            "v_right": np.interp(t, self.truth_t, self.truth_v_right),
        }

    def as_drive(self, gps_speed: bool = True) -> Drive:
        """The drive as `interchange` data in memory, as `write_drive` then `interchange.read_drive` would give it
        (fix-0 epochs dropped, Doppler course empty below 0.5 m/s) without the CSV round trip and its rounding."""
        ok = self.gps_fix != 0
        speed = self.gps_speed_m_s[ok] if gps_speed else None
        course = np.where(self.gps_speed_m_s >= 0.5, self.gps_course_deg, np.nan)[ok] if gps_speed else None
        return Drive(
            path=Path(f"sim-{self.scenario}-{self.seed}"),
            vehicle=self.vehicle,
            imu=ImuData(self.imu.t, self.imu.wheel, self.imu.gyro_rad_s, self.imu.accel_m_s2),
            gps=GpsData(self.gps_t[ok], self.gps_lat[ok], self.gps_lon[ok], self.gps_alt[ok], self.gps_fix[ok],
                        self.gps_hdop[ok], source="sim", rows_no_fix=int((~ok).sum()), speed_m_s=speed,
                        course_deg=course),
            heading=HeadingData(self.heading_t, self.heading_yaw_enu, source="sim"),
            truth=TruthData(self.truth_t, self.truth_x, self.truth_y, self.truth_yaw, self.truth_v_left,
                            self.truth_v_right),
        )


def utm_epsg_for(lat: float, lon: float) -> tuple[int, str]:
    """EPSG code and name ('45N') of the standard UTM zone of a point."""
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    north = lat >= 0
    return (32600 if north else 32700) + zone, f"{zone}{'N' if north else 'S'}"


def _quantise(x: F64, lsb: float) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Quantised to ``lsb`` and saturated at the int16 register (-32768 .. 32767 counts); and which rows (samples)
    hit the limit on any axis."""
    raw = np.rint(x / lsb)
    counts = np.clip(raw, -32768, 32767)
    return counts * lsb, np.any((raw >= 32767) | (raw <= -32768), axis=1)


def _simulate_wheel(
    sc: Scenario,
    kin: Kinematics,
    side_index: int,
    seed: int,
    rate_hz: float,
    duration_s: float,
    keep_components: bool,
) -> SimulatedWheel:
    name = WHEELS[side_index]
    side = -1 if side_index == 0 else 1
    veh, radio = sc.vehicle, sc.radio
    rng_t = _rng(seed, f"{name}/timing")
    odr = rate_hz * (1.0 + radio.odr_error_sigma * rng_t.standard_normal())
    period = 1.0 / odr
    t_first = rng_t.uniform(0.0, period)
    m = math.floor((duration_s - t_first) / period) + 1
    t_true: F64 = t_first + np.arange(m, dtype=np.float64) * period

    # ---- the wheel's rotation, on the motion's 1 ms grid: effective rolling radius, spin, its rate, wheel angle
    mount = veh.mounts[side_index]
    rng_m = _rng(seed, f"{name}/mount")
    phi0 = rng_m.uniform(0, 2 * math.pi)
    tilt = rng_m.uniform(*mount.tilt_deg) * DEG
    tilt_azimuth = rng_m.uniform(0, 2 * math.pi)
    tyre = veh.tyre
    r_static = veh.radius_m * (1.0 + tyre.offset + tyre.offset_sigma * _rng(seed, f"{name}/tyre").standard_normal())
    mo = kin.motion
    km = kin.at(mo.t)
    wm = kin.wheel(km, side)
    radius_grid = effective_radius(r_static, veh, side, wm["v"], km["a"], km["v"] * km["wz"])
    spin_grid = wm["v"] / radius_grid
    phi_grid = phi0 + np.concatenate(([0.0], np.cumsum(0.5 * (spin_grid[1:] + spin_grid[:-1]) * mo.dt_s)))
    dspin_grid = np.gradient(spin_grid, mo.dt_s)
    radius_mean = float((wm["s"][-1] - wm["s"][0]) / max(phi_grid[-1] - phi0, 1e-12))
    del km, wm

    k = kin.at(t_true)
    w = kin.wheel(k, side)
    spin = np.interp(t_true, mo.t, spin_grid)
    dspin = np.interp(t_true, mo.t, dspin_grid)
    phi = np.interp(t_true, mo.t, phi_grid)
    radius_eff = np.interp(t_true, mo.t, radius_grid) if keep_components else None
    del spin_grid, dspin_grid, phi_grid, radius_grid
    gyro_body = np.empty((m, 3))
    f_body = np.empty((m, 3))
    for i in range(0, m, 200_000):  # in blocks: the rigid-body terms need a dozen (n, 3) temporaries
        sl = slice(i, i + 200_000)
        gyro_body[sl], f_body[sl] = rim_kinematics(
            k["wz"][sl], k["dwz"][sl], w["v"][sl], w["a"][sl], spin[sl], dspin[sl], phi[sl], mount.radius_m
        )
    # the sensor's axes are tilted off the wheel-body frame (gyro and accelerometer alike: one chip)
    rot = tilt_matrix(tilt, tilt_azimuth)
    axle = veh.axle_axis[side_index]
    gyro_true = body_to_sensor(gyro_body @ rot, axle)
    f_true = body_to_sensor(f_body @ rot, axle)
    del gyro_body, f_body

    # ---- gyro errors (paper eq. 1 extended: (1 + scale) omega + b(t) + eps)
    gm = sc.gyro
    noise = gyro_noise_numbers(gm.preset, rate_hz)
    rng_b = _rng(seed, f"{name}/gyro-bias")
    bias0 = gm.turn_on_bias_dps * DEG * rng_b.standard_normal(3)
    # rate random walk and bias instability on a 10 Hz grid, interpolated (both are slow)
    t_grid = np.arange(0.0, duration_s + 0.2, 0.1)
    rrw = noise.rate_random_walk_dps_per_s_rthz * DEG * math.sqrt(0.1)
    walk = np.cumsum(rrw * rng_b.standard_normal((len(t_grid), 3)), axis=0)
    walk -= walk[0]
    instab = gauss_markov(rng_b, t_grid, noise.bias_instability_dps * DEG, gm.bias_tau_s, 3)
    slow = walk + instab
    bias = bias0 + np.stack([np.interp(t_true, t_grid, slow[:, i]) for i in range(3)], axis=1)
    gsens = gm.g_sensitivity_dps_per_g * DEG / G_M_S2 * rng_b.standard_normal((3, 3))  # (rad/s) per (m/s^2)
    bias += f_true @ gsens.T
    scale = gm.scale_error_sigma * _rng(seed, f"{name}/gyro-scale").standard_normal(3)
    rng_n = _rng(seed, f"{name}/gyro-noise")
    white = math.sqrt(noise.white_variance_rad2_s2) * rng_n.standard_normal((m, 3))
    vib = sc.vibration
    speed = np.abs(w["v"])
    shape = band_noise(_rng(seed, f"{name}/vibration"), m, odr, vib.resonance_hz, vib.q, 6)
    vib_gyro = shape[:, :3] * (vib.gyro_rad_s_per_m_s * speed)[:, None]
    k_ax, _ = axis_index(axle)
    vib_gyro[:, k_ax] *= vib.gyro_axle_factor
    lsb_g = GYRO_SENSITIVITY_MDPS[gm.full_scale_dps] * 1e-3 * DEG
    gyro, gyro_sat = _quantise((1.0 + scale) * (gyro_true + vib_gyro) + bias + white, lsb_g)
    del white, vib_gyro

    # ---- accelerometer
    am = sc.accel
    rng_a = _rng(seed, f"{name}/accel")
    a_bias = am.turn_on_bias_mg * 1e-3 * G_M_S2 * rng_a.standard_normal(3)
    # per-sample sigma = density * sqrt(rate), the convention of speedcore.GyroNoise.white_variance_rad2_s2
    a_white = am.noise_density_ug_rthz * 1e-6 * G_M_S2 * math.sqrt(odr) * rng_a.standard_normal((m, 3))
    a_vib = shape[:, 3:] * (vib.accel_m_s2_per_m_s * speed)[:, None]
    lsb_a = ACCEL_SENSITIVITY_MG[am.full_scale_g] * 1e-3 * G_M_S2
    accel, accel_sat = _quantise(f_true + a_bias + a_white + a_vib, lsb_a)
    del a_white, a_vib, shape

    # ---- packets and radio
    n_pkt = (m + SAMPLES_PER_PACKET - 1) // SAMPLES_PER_PACKET
    pkt_first = np.arange(n_pkt, dtype=np.int64) * SAMPLES_PER_PACKET
    pkt_n = np.minimum(SAMPLES_PER_PACKET, m - pkt_first)
    t_ready = t_true[pkt_first + pkt_n - 1] + 150e-6  # FIFO read and packet assembly after the last sample
    rng_r = _rng(seed, f"{name}/radio")
    retries = rng_r.geometric(1.0 - radio.collision_prob, n_pkt) - 1
    air = radio.packet_air_us * 1e-6
    delay = air + retries * (radio.retry_delay_us[side_index] * 1e-6 + air)
    t_arr = t_ready + delay
    # the node sends one packet at a time: a packet cannot arrive before the previous one plus its airtime
    t_arr = np.maximum.accumulate(t_arr - np.arange(n_pkt) * air) + np.arange(n_pkt) * air
    lost = rng_r.random(n_pkt) < radio.loss_prob
    n_bursts = rng_r.poisson(radio.burst_rate_hz * duration_s)
    for t_burst in rng_r.uniform(0.0, duration_s, n_bursts):
        length = rng_r.uniform(*radio.burst_s)
        lost[(t_ready >= t_burst) & (t_ready < t_burst + length)] = True
    # node STATUS once a second, right after the GYRO packet in flight at that time
    status_t = np.arange(1.0, duration_s, 1.0) + rng_r.uniform(0, 1.0)
    status_t = status_t[status_t < t_ready[-1]]
    after = np.searchsorted(t_ready, status_t, side="right") - 1
    after = np.clip(after, 0, n_pkt - 1)
    status_t = t_ready[after] + 1e-5
    status_t_arr = t_arr[after] + air
    status_lost = rng_r.random(len(status_t)) < radio.loss_prob
    drift = radio.node_drift_ppm_sigma * rng_t.standard_normal()
    offset_us = rng_t.uniform(0, 2**32)
    battery = 4050.0 - 0.4 * status_t + rng_r.normal(0, 4.0, len(status_t))  # a slowly draining Li-ion cell
    return SimulatedWheel(
        name=name,
        node=side_index,
        axle_axis=axle,
        odr_hz=odr,
        t_true=t_true,
        gyro_rad_s=gyro,
        accel_m_s2=accel,
        gyro_true_rad_s=gyro_true if keep_components else None,
        gyro_bias_rad_s=bias if keep_components else None,
        pkt_first=pkt_first,
        pkt_n=pkt_n,
        pkt_t_arrival=t_arr,
        pkt_lost=lost,
        status_t=status_t,
        status_after_pkt=after,
        status_lost=status_lost,
        status_t_arrival=status_t_arr,
        clock_offset_us=offset_us,
        clock_drift_ppm=drift,
        battery_mv=battery,
        gyro_scale_error=scale,
        gyro_turn_on_bias_rad_s=bias0,
        accel_turn_on_bias_m_s2=a_bias,
        tilt_rad=tilt,
        tilt_azimuth_rad=tilt_azimuth,
        mount_radius_m=mount.radius_m,
        mount_phase_rad=phi0,
        radius_static_m=r_static,
        radius_mean_m=radius_mean,
        gyro_saturated=int(gyro_sat.sum()),
        accel_saturated=int(accel_sat.sum()),
        radius_eff_m=radius_eff,
        accel_true_m_s2=f_true if keep_components else None,
    )


def _imu_table(wheels: tuple[SimulatedWheel, SimulatedWheel], seed: int, jitter_s: float, keep: bool) -> ImuTable:
    """Received samples of both wheels, in packet arrival order, with jittered timestamps."""
    idx_parts, wheel_parts, arr_parts = [], [], []
    for ws in wheels:
        keep_pkt = ~ws.pkt_lost
        first, n = ws.pkt_first[keep_pkt], ws.pkt_n[keep_pkt]
        # sample indices of the kept packets, packet by packet
        rep = np.repeat(first, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
        idx_parts.append(rep)
        wheel_parts.append(np.full(len(rep), ws.node, dtype=np.uint8))
        arr_parts.append(np.repeat(ws.pkt_t_arrival[keep_pkt], n))
    wheel = np.concatenate(wheel_parts)
    idx = np.concatenate(idx_parts)
    arrival = np.concatenate(arr_parts)
    order = np.lexsort((idx, wheel, arrival))  # by arrival; within a packet by sample
    wheel, idx = wheel[order], idx[order]

    def gather(attr: str) -> F64:
        out = np.empty((len(idx), 3))
        for ws in wheels:
            sel = wheel == ws.node
            out[sel] = getattr(ws, attr)[idx[sel]]
        return out

    t_true = np.empty(len(idx))
    t = np.empty(len(idx))
    rng = _rng(seed, "imu/jitter")
    for ws in wheels:
        sel = wheel == ws.node
        tt = ws.t_true[idx[sel]]
        t_true[sel] = tt
        # Gaussian jitter, clipped to +-0.4 sample periods so that each wheel's own timestamps still increase
        # (by at least 0.2 periods, far above the 1 us resolution of imu.csv)
        bound = 0.4 / ws.odr_hz
        t[sel] = tt + np.clip(jitter_s * rng.standard_normal(len(tt)), -bound, bound)
    return ImuTable(
        t=t,
        t_true=t_true,
        wheel=wheel,
        gyro_rad_s=gather("gyro_rad_s"),
        accel_m_s2=gather("accel_m_s2"),
        gyro_true_rad_s=gather("gyro_true_rad_s") if keep else None,
        gyro_bias_rad_s=gather("gyro_bias_rad_s") if keep else None,
    )


def _episodes(rng: np.random.Generator, n: int, expected: float, length: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """At least one episode (``expected`` on average, Poisson) of ``length`` samples, placed at random."""
    mask = np.zeros(n, dtype=bool)
    if n == 0:
        return mask
    count = max(1, int(rng.poisson(expected)))
    for start in rng.integers(0, n, count):
        mask[start : start + int(rng.integers(length[0], length[1] + 1))] = True
    return mask


def simulate(
    scenario: str | Scenario,
    seed: int = 0,
    rate_hz: float = 1660.0,
    duration_scale: float = 1.0,
    keep_components: bool = True,
) -> SimulatedDrive:
    """Simulate a drive. ``rate_hz`` is the gyro output data rate per wheel (1660 Hz as the paper; 208 or 104 for
    quick tests); ``duration_scale`` scales straights and standstills; ``keep_components`` keeps the noise-free
    gyro and the bias per sample (for tests; costs memory)."""
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    if duration_scale != 1.0:
        sc = scaled(sc, duration_scale)
    if not rate_hz > 0:
        raise ValueError("rate_hz must be positive")
    veh = sc.vehicle
    path, stops = build_path(sc.segments, veh.clothoid_m)
    motion = build_motion(path, stops, veh)
    kin = Kinematics(path, motion, veh.track_width_m)
    duration = motion.duration_s

    import pyproj

    lat0, lon0 = sc.origin_lat_lon
    epsg, zone = utm_epsg_for(lat0, lon0)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    e0, n0 = to_utm.transform(lon0, lat0)
    cy, sy = math.cos(sc.yaw0_enu), math.sin(sc.yaw0_enu)

    def to_world(k: dict[str, F64]) -> tuple[F64, F64, F64]:
        x = e0 + cy * k["x"] - sy * k["y"]
        y = n0 + sy * k["x"] + cy * k["y"]
        return x, y, sc.yaw0_enu + k["psi"]

    # meridian convergence: grid azimuth of true north (true ENU yaw = grid ENU yaw + gamma)
    e1, n1 = to_utm.transform(lon0, lat0 + 1e-3)
    gamma = math.atan2(e1 - e0, n1 - n0)

    wheels = (
        _simulate_wheel(sc, kin, 0, seed, rate_hz, duration, keep_components),
        _simulate_wheel(sc, kin, 1, seed, rate_hz, duration, keep_components),
    )
    imu = _imu_table(wheels, seed, sc.radio.timestamp_jitter_s, keep_components)

    # ---- truth at 100 Hz
    truth_t = np.arange(0.0, duration + 1e-9, 0.01)
    kt = kin.at(truth_t)
    tx, ty, tyaw = to_world(kt)
    v_left = kin.wheel(kt, -1)["v"]
    v_right = kin.wheel(kt, 1)["v"]

    # ---- GPS
    gm = sc.gps
    rng_g = _rng(seed, "gps")
    gps_t = np.arange(0.0, duration + 1e-9, 1.0 / gm.rate_hz)
    ng = len(gps_t)
    kg = kin.at(gps_t)
    gx, gy, _ = to_world(kg)
    err = gm.white_m * rng_g.standard_normal((ng, 2)) + gauss_markov(rng_g, gps_t, gm.wander_m, gm.wander_tau_s, 2)
    outlier = _episodes(rng_g, ng, gm.outlier_prob * ng, gm.outlier_len)
    mag = rng_g.uniform(*gm.outlier_m, ng)
    ang = rng_g.uniform(0, 2 * math.pi, ng)
    err[outlier] += np.stack([mag * np.cos(ang), mag * np.sin(ang)], axis=1)[outlier]
    # outages (fix 0), a few fixes long; not on top of the first second so the drive starts with a fix
    outage_len = (max(1, int(gm.outage_s[0] * gm.rate_hz)), max(1, int(gm.outage_s[1] * gm.rate_hz)))
    no_fix = _episodes(rng_g, ng, gm.outage_rate_hz * duration, outage_len)
    no_fix[: int(gm.rate_hz)] = False
    # the scenario's tunnels (GnssOutage markers): from when the vehicle drives past the marker, for its duration
    tunnels: list[list[float]] = []
    for s_mark, length_s in path.outages:
        i = min(int(np.searchsorted(motion.s, s_mark, side="right")), len(motion.t) - 1)
        t_in = float(motion.t[i])
        no_fix[(gps_t >= t_in) & (gps_t < t_in + length_s)] = True
        tunnels.append([t_in, t_in + length_s])
    outlier &= ~no_fix
    to_ll = pyproj.Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform(gx + err[:, 0], gy + err[:, 1])
    lat = np.where(no_fix, np.nan, lat)
    lon = np.where(no_fix, np.nan, lon)
    hdop = gauss_markov(rng_g, gps_t, 0.25 * (gm.hdop[1] - gm.hdop[0]), 120.0)[:, 0] + 0.5 * sum(gm.hdop)
    hdop = np.clip(hdop, gm.hdop[0], gm.hdop[1])
    # HDOP rises around outages (fewer satellites)
    near = np.convolve(no_fix.astype(float), np.ones(11), mode="same") > 0
    hdop = np.where(near, hdop * 2.0, hdop)
    num_sv = np.clip(np.rint(12.0 - 3.0 * hdop + rng_g.normal(0, 0.7, ng)), 4, 14).astype(np.int64)
    num_sv[no_fix] = 0
    alt = gm.alt_m + gauss_markov(rng_g, gps_t, 2.5, 30.0)[:, 0] + 1.0 * rng_g.standard_normal(ng)
    alt = np.where(no_fix, np.nan, alt)
    fix = np.where(no_fix, 0, 1).astype(np.int64)
    gps_speed = np.abs(kg["v"]) + 0.05 * rng_g.standard_normal(ng)
    gps_course = np.degrees(np.pi / 2 - (sc.yaw0_enu + kg["psi"] + gamma)) % 360.0

    # ---- compass / INS yaw
    hm = sc.heading
    rng_h = _rng(seed, "heading")
    heading_t = np.arange(0.0, duration + 1e-9, 1.0 / hm.rate_hz)
    kh = kin.at(heading_t)
    _, _, yaw_grid = to_world(kh)
    yaw_meas = (
        yaw_grid
        + gamma
        + hm.offset_deg * DEG
        + gauss_markov(rng_h, heading_t, hm.wander_deg * DEG, hm.wander_tau_s)[:, 0]
        + hm.white_deg * DEG * rng_h.standard_normal(len(heading_t))
    )

    vehicle = VehicleConfig(
        name=veh.name,
        track_width_m=veh.track_width_m,
        left=WheelConfig(radius_m=veh.radius_m, axle_axis=veh.axle_axis[0], node=0),
        right=WheelConfig(radius_m=veh.radius_m, axle_axis=veh.axle_axis[1], node=1),
    )
    rng_rx = _rng(seed, "receiver")
    noise = gyro_noise_numbers(sc.gyro.preset, rate_hz)
    meta = {
        "scenario": sc.name,
        "description": sc.description,
        "seed": int(seed),
        "rate_hz": float(rate_hz),
        "duration_scale": float(duration_scale),
        "duration_s": float(duration),
        "path_length_m": float(path.length_m),
        "utm_epsg": epsg,
        "utm_zone": zone,
        "origin_lat_lon": list(sc.origin_lat_lon),
        "meridian_convergence_deg": math.degrees(gamma),
        "epoch_utc": DRIVE_EPOCH_UTC.isoformat(),
        "gyro_noise": dataclasses.asdict(noise),
        "models": {
            "vehicle": dataclasses.asdict(veh),
            "gyro": dataclasses.asdict(sc.gyro),
            "accel": dataclasses.asdict(sc.accel),
            "vibration": dataclasses.asdict(sc.vibration),
            "radio": dataclasses.asdict(sc.radio),
            "gps": dataclasses.asdict(sc.gps),
            "heading": dataclasses.asdict(sc.heading),
        },
        # per wheel: the true value of every error the product has to find (sensor axes x, y, z for vectors)
        "wheels": {
            ws.name: {
                "odr_hz": ws.odr_hz,
                "samples": len(ws.t_true),
                "packets": len(ws.pkt_first),
                "packets_lost": int(ws.pkt_lost.sum()),
                "clock_drift_ppm": ws.clock_drift_ppm,
                "gyro_turn_on_bias_rad_s": ws.gyro_turn_on_bias_rad_s.tolist(),
                "gyro_scale_error": ws.gyro_scale_error.tolist(),
                "accel_turn_on_bias_m_s2": ws.accel_turn_on_bias_m_s2.tolist(),
                "axle_tilt_deg": math.degrees(ws.tilt_rad),
                "axle_tilt_azimuth_deg": math.degrees(ws.tilt_azimuth_rad),
                "axle_in_sensor": ws.axle_in_sensor().tolist(),
                "mount_radius_m": ws.mount_radius_m,
                "mount_phase_deg": math.degrees(ws.mount_phase_rad),
                "radius_nominal_m": veh.radius_m,
                "radius_static_m": ws.radius_static_m,
                "radius_offset": ws.radius_static_m / veh.radius_m - 1.0,
                "radius_mean_m": ws.radius_mean_m,
                "gyro_saturated_samples": ws.gyro_saturated,
                "accel_saturated_samples": ws.accel_saturated,
            }
            for ws in wheels
        },
        "gps": {
            "fixes": int(ng),
            "no_fix": int(no_fix.sum()),
            "outliers": int(outlier.sum()),
            "tunnels_s": tunnels,  # [start, end) of each scenario GNSS outage, drive time
        },
    }
    return SimulatedDrive(
        scenario=sc.name,
        seed=int(seed),
        rate_hz=float(rate_hz),
        vehicle=vehicle,
        utm_epsg=epsg,
        utm_zone=zone,
        origin_lat_lon=sc.origin_lat_lon,
        epoch_utc=DRIVE_EPOCH_UTC,
        duration_s=float(duration),
        wheels=wheels,
        imu=imu,
        gps_t=gps_t,
        gps_lat=np.asarray(lat),
        gps_lon=np.asarray(lon),
        gps_alt=alt,
        gps_fix=fix,
        gps_hdop=hdop,
        gps_num_sv=num_sv,
        gps_outlier=outlier,
        gps_err_east_m=err[:, 0],
        gps_err_north_m=err[:, 1],
        gps_speed_m_s=gps_speed,
        gps_course_deg=gps_course,
        heading_t=heading_t,
        heading_yaw_enu=wrap_angle(yaw_meas),
        truth_t=truth_t,
        truth_x=tx,
        truth_y=ty,
        truth_yaw=wrap_angle(tyaw),
        truth_v_left=v_left,
        truth_v_right=v_right,
        meta=meta,
        receiver_clock_offset_us=float(rng_rx.uniform(5e6, 120e6)),  # the receiver booted 5..120 s earlier
        receiver_clock_drift_ppm=float(sc.radio.node_drift_ppm_sigma * rng_rx.standard_normal()),
    )


# ============================================================================================== writing


def _write_rows(path: Path, header: str, fmt: str, columns: list[F64]) -> None:
    rows = np.column_stack(columns).tolist() if columns and len(columns[0]) else []
    with path.open("w") as fh:
        fh.write(header + "\n")
        fh.write("".join([fmt % tuple(r) for r in rows]))


def write_drive(drive: SimulatedDrive, out_dir: str | Path, gps_speed: bool = True) -> Path:
    """Write the drive in the interchange layout (imu.csv, gps.csv, heading.csv, vehicle.toml) plus truth.csv and
    truth.json (settings and counts); gps.csv with the receiver's Doppler speed and course unless not
    ``gps_speed`` (a receiver that gives positions only). Returns the folder."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    imu = drive.imu
    fmts = tuple(f"%.6f,{w},%.6f,%.6f,%.6f,%.5f,%.5f,%.5f\n" for w in WHEELS)
    with (out / "imu.csv").open("w") as fh:
        fh.write("t,wheel,gx,gy,gz,ax,ay,az\n")
        chunk = 100_000  # rows formatted per block: bounded memory for hour-long drives
        for i in range(0, len(imu.t), chunk):
            sl = slice(i, i + chunk)
            rows = np.column_stack([imu.t[sl], imu.gyro_rad_s[sl], imu.accel_m_s2[sl]]).tolist()
            fh.write("".join([fmts[w] % tuple(r) for w, r in zip(imu.wheel[sl].tolist(), rows)]))

    with (out / "gps.csv").open("w") as fh:
        # interchange.md: the optional Doppler columns speed_m_s, course_deg (course empty below 0.5 m/s)
        fh.write("t,lat,lon,alt,fix,hdop" + (",speed_m_s,course_deg\n" if gps_speed else "\n"))
        lines = []
        for t, la, lo, al, fx, hd, sp, co in zip(
            drive.gps_t.tolist(),
            drive.gps_lat.tolist(),
            drive.gps_lon.tolist(),
            drive.gps_alt.tolist(),
            drive.gps_fix.tolist(),
            drive.gps_hdop.tolist(),
            drive.gps_speed_m_s.tolist(),
            drive.gps_course_deg.tolist(),
            strict=True,
        ):
            doppler = (f",{sp:.3f}," + (f"{co:.2f}" if sp >= 0.5 else "")) if gps_speed else ""
            if fx:
                lines.append(f"{t:.3f},{la:.9f},{lo:.9f},{al:.2f},{fx},{hd:.1f}{doppler}\n")
            else:
                # no fix: loggers write 0,0 (Null Island) and HDOP 99.99; the row must be ignored
                lines.append(f"{t:.3f},0.000000000,0.000000000,0.00,0,99.99" + (",," if gps_speed else "") + "\n")
        fh.write("".join(lines))
    _write_rows(out / "heading.csv", "t,yaw", "%.3f,%.6f\n", [drive.heading_t, drive.heading_yaw_enu])
    _write_rows(
        out / "truth.csv",
        "t,x,y,yaw,v_left,v_right",
        "%.2f,%.4f,%.4f,%.6f,%.5f,%.5f\n",
        [drive.truth_t, drive.truth_x, drive.truth_y, drive.truth_yaw, drive.truth_v_left, drive.truth_v_right],
    )
    v = drive.vehicle
    (out / "vehicle.toml").write_text(
        f"# simulated {drive.scenario} (seed {drive.seed}): {drive.meta.get('description', '')}\n"
        "[vehicle]\n"
        f'name = "{v.name}"\n'
        f"track_width_m = {v.track_width_m}\n\n"
        "[wheels.left]\n"
        f"radius_m = {v.left.radius_m}\n"
        f'axle_axis = "{v.left.axle_axis}"\n'
        f"node = {v.left.node}\n\n"
        "[wheels.right]\n"
        f"radius_m = {v.right.radius_m}\n"
        f'axle_axis = "{v.right.axle_axis}"\n'
        f"node = {v.right.node}\n"
    )
    (out / "truth.json").write_text(json.dumps(drive.meta, indent=2) + "\n")
    return out
