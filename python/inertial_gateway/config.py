"""The one configuration loader: gateway.toml (daemon) and vehicle.toml (drives), validated against one schema.

Every key has a type, a default and a check. An unknown key, a wrong type or a bad value raises `ConfigError`
naming the file and the key, e.g. ``gateway.toml: [filter] kind: must be one of 'kf', 'rls', got 'ekf'``.
A drive's ``vehicle.toml`` uses the ``[vehicle]`` and ``[wheels.*]`` sections of the same schema.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

AXLE_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
WHEEL_NAMES = ("left", "right")


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the file and the key."""


Check = Callable[[Any], str | None]


def _positive(v: Any) -> str | None:
    return None if v > 0 and math.isfinite(v) else f"must be a positive finite number, got {v!r}"


def _non_negative(v: Any) -> str | None:
    return None if v >= 0 and math.isfinite(v) else f"must be a non-negative finite number, got {v!r}"


_ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_ZENOH_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def endpoints_problem(v: Any) -> str | None:
    """Zenoh locators ``<protocol>/<address>``; IP protocols need ``host:port``."""
    for e in v:
        if not isinstance(e, str) or "/" not in e:
            return f"{e!r} is not a Zenoh endpoint '<protocol>/<address>' (e.g. 'tcp/192.0.2.10:7447')"
        proto, addr = e.split("/", 1)
        if proto not in _ZENOH_PROTOCOLS:
            return f"{e!r}: unknown protocol {proto!r} (known: {', '.join(_ZENOH_PROTOCOLS)})"
        if proto in _ZENOH_IP_PROTOCOLS:
            host, _, port = addr.split("?", 1)[0].split("#", 1)[0].rpartition(":")
            if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
                return f"{e!r}: the address must be host:port with a port 0..65535"
    return None


def _one_of(*choices: str) -> Check:
    def check(v: Any) -> str | None:
        return None if v in choices else f"must be one of {', '.join(repr(c) for c in choices)}, got {v!r}"

    return check


def _in_range(lo: float, hi: float) -> Check:
    def check(v: Any) -> str | None:
        return None if lo <= v <= hi else f"must be in [{lo}, {hi}], got {v!r}"

    return check


def _port(v: Any) -> str | None:
    return None if isinstance(v, str) else f"must be a device path string, got {v!r}"


@dataclass(frozen=True)
class WheelConfig:
    """One rim sensor ([wheels.left] or [wheels.right]): rolling radius, mounting axis, the node id of its packets."""

    radius_m: float = 0.1651
    axle_axis: str = "+z"
    node: int = 0
    radius_scale: float = 1.0  # calibration factor applied to radius_m (from `process` calibration)

    @property
    def effective_radius_m(self) -> float:
        """Calibrated rolling radius, ``radius_m * radius_scale`` (m): the r of ``v = omega r``."""
        return self.radius_m * self.radius_scale


@dataclass(frozen=True)
class VehicleConfig:
    """The [vehicle] section (name, track width in m) with its two [wheels.*] sections."""

    name: str = "car"
    track_width_m: float = 0.555
    left: WheelConfig = field(default_factory=lambda: WheelConfig(axle_axis="+z", node=0))
    right: WheelConfig = field(default_factory=lambda: WheelConfig(axle_axis="-z", node=1))

    def wheel(self, name: str) -> WheelConfig:
        """The left wheel for ``"left"``, else the right one (the name is not checked)."""
        return self.left if name == "left" else self.right


@dataclass(frozen=True)
class FilterConfig:
    """The [filter] section: per-wheel estimation (paper section III)."""

    kind: str = "kf"  # "kf" (eqs. 4-12) or "rls" (eqs. 13-14)
    gyro: str = "lsm6ds33"  # noise preset: "lsm6ds33" or "l3gd20h"
    noise_density_dps_rthz: float | None = None  # overrides of the preset
    bias_instability_dps: float | None = None
    rate_random_walk_dps_per_s_rthz: float | None = None
    q_omega: float | None = None  # process noise of omega per step, (rad/s)^2; None = library default
    rls_forgetting: float = 0.99  # per sample at 1660 Hz (60 ms memory); the pipeline keeps the memory at other rates
    output_rate_hz: float = 100.0
    standstill_window_s: float = 1.0
    standstill_threshold_rad_s: float = 0.05
    bias_init_min_s: float = 2.0


@dataclass(frozen=True)
class SerialPortConfig:
    """One serial port: the [serial.wheels] (wheel receiver) or [serial.gps] (GPS/INS) section."""

    port: str = ""  # empty: not used
    baud: int = 1_000_000
    format: str = "frames"  # "frames" (wheel receiver), "nmea" or "vectornav"
    timeout_s: float = 0.01
    reconnect_max_s: float = 5.0


@dataclass(frozen=True)
class ZenohTlsConfig:
    """The [zenoh.tls] section: Zenoh's TLS link (paths absolute, resolved against the config file's folder)."""

    ca: str = ""  # the CA certificate that signs every party (PEM)
    cert: str = ""  # this gateway's certificate (PEM; its common name is what others' access control sees)
    key: str = ""  # its private key (PEM, unencrypted)
    client_auth: bool = True  # mTLS: a peer without a certificate signed by `ca` is refused

    @property
    def enabled(self) -> bool:
        """True when the three files are given (the loader requires all three once [zenoh.tls] is there)."""
        return bool(self.ca and self.cert and self.key)


@dataclass(frozen=True)
class ZenohAccessConfig:
    """The [zenoh.access] section: Zenoh's access control by certificate common name (needs [zenoh.tls])."""

    enabled: bool = True  # with [zenoh.tls]: default deny, the rights below under the prefix only
    readers: tuple[str, ...] = ()  # common names that may subscribe, query and see liveliness under the prefix
    writers: tuple[str, ...] = ()  # common names that may also put and delete there


@dataclass(frozen=True)
class ZenohConfig:
    """The [zenoh] section: session, key prefix and publication rates; [zenoh.tls] and [zenoh.access]."""

    prefix: str = ""  # empty: "vehicle/<vehicle.name>"
    mode: str = "peer"
    # without [zenoh.tls], loopback only; a plain endpoint another machine can reach needs allow_insecure
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    allow_insecure: bool = False  # allow plain tcp/udp/ws listen endpoints off loopback (a warning each start)
    tls: ZenohTlsConfig = field(default_factory=ZenohTlsConfig)  # [zenoh.tls]; no files: no TLS
    access: ZenohAccessConfig = field(default_factory=ZenohAccessConfig)  # [zenoh.access]; applies with tls
    multicast_scouting: bool = True
    # a Zenoh JSON5 config file; the keys above override it where they differ from their defaults
    config_file: str = ""
    drop_wait_us: int = 200  # Zenoh waits this long on a full queue before dropping (Zenoh's default: 1000)
    express: bool = False  # send each message at once instead of batching (lower latency, more packets)
    pose_rate_hz: float = 20.0  # fused pose propagated with odometry between GPS fixes, published at this rate
    publish_batch_s: float = 0.0  # 0: publish each output once complete; >0: in batches this far apart (less CPU)
    diagnostics_period_s: float = 1.0

    def key_prefix(self, vehicle_name: str) -> str:
        """Prefix of every published key: ``prefix``, or ``vehicle/<vehicle_name>`` when it is empty."""
        return self.prefix or f"vehicle/{vehicle_name}"


@dataclass(frozen=True)
class FusionConfig:
    """The [fusion] section: GTSAM fusion (paper section IV)."""

    mode: str = "online"  # "online" (fixed-lag smoother) or "paper" (batch Gauss-Newton)
    odom_noise_frac: float = 0.10  # of the increment (paper section IV)
    odom_noise_floor_m: float = 0.02
    odom_noise_floor_rad: float = 0.002
    gps_sigma_m: float = 5.0
    gps_uere_m: float = 0.0  # >0: sigma = hdop * gps_uere_m when the receiver reports HDOP
    max_hdop: float = 10.0
    heading_sigma_deg: float = 10.0
    use_heading: bool = True
    robust: str = "huber"  # "huber", "cauchy" or "none"
    gate_sigma: float = 5.0
    lag_s: float = 30.0
    calibrate: bool = False
    # odometry noise of the online (GPS-rate) graph: fraction of the increment
    online_odom_noise_frac: float = 0.10
    odom_noise_yaw_rad_rtm: float = 0.01  # yaw random walk per sqrt(metre) driven (slip, radius difference)
    gps_wander_state: bool = False  # a Gauss-Markov GPS wander state (per axis) in the graphs
    gps_wander_m: float = 3.0  # its stationary sigma per axis (m)
    gps_wander_tau_s: float = 60.0  # its correlation time (s)
    # online: yaw drift states of the odometry, per metre (wheel radius difference) and
    # per second (gyro bias difference): prior sigma and random walk
    yaw_drift_prior_rad_m: float = 0.02
    yaw_drift_rw_rad_m_rtm: float = 1e-5
    gyro_drift_prior_rad_s: float = 0.005
    gyro_drift_rw_rad_s_rts: float = 5e-5
    heading_dt_s: float = 1.0  # one compass factor per this many seconds (batch graphs: and an offset variable)
    heading_offset_rw_deg_rthz: float = 0.2  # random walk of the compass offset (deg/sqrt(s))
    init_yaw_sigma_rad: float = 0.05  # start the smoother once the alignment gives yaw to this sigma
    init_buffer_s: float = 120.0  # fixes kept for the (re-)initialisation alignment
    gate_reset_s: float = 10.0  # every fix gated out this long: re-initialise
    max_extrapolation_s: float = 1.0  # odometry may lag a fix by this much (extrapolated at the last velocity)
    calib_odom_noise_frac: float = 0.005  # odometry noise in the calibration graph (systematic errors are states)
    calib_odom_noise_yaw_rad_rtm: float = 0.001


@dataclass(frozen=True)
class RecordConfig:
    """The [record] section: MCAP recording of the raw input and the outputs."""

    enabled: bool = True
    dir: str = "recordings"
    chunk_s: float = 1.0


@dataclass(frozen=True)
class OdometryConfig:
    """The [odometry] section: where dead reckoning takes its heading from."""

    # "auto": the wheels' in-plane yaw rates (docs/inplane.md) fused with the differential (v_R - v_L) / track
    # when accelerometer data come in, else the differential; "inplane": always fuse the in-plane rates (a stream
    # without accelerometer falls back to the differential); "differential": paper eq. 16 only
    yaw_source: str = "auto"


@dataclass(frozen=True)
class CalibrationConfig:
    """The [calibration] section: the vehicle's self-calibration, kept across runs in ``file``."""

    file: str = ""  # JSON file loaded at start and saved atomically (empty: nothing kept); relative to the config
    save_period_s: float = 60.0  # the daemon saves this often (and at shutdown)
    # each estimate is applied once its 1-sigma is below its threshold
    radius_sigma_max: float = 0.002  # relative, per wheel (0.2 %)
    track_sigma_max_m: float = 0.005  # the vehicle.toml track is usually right to 1 %: tyre load shift biases C3
    compass_sigma_max_deg: float = 2.0


@dataclass(frozen=True)
class Ros2Config:
    """The [ros2] section: the daemon as a ROS 2 node over rmw_zenoh's key space (docs/ros2.md)."""

    enabled: bool = False
    domain_id: int = 0  # ROS_DOMAIN_ID: the first chunk of every key expression
    namespace: str = ""  # "" or "/name[/name]": the node's namespace (relative topic names go under it)
    node_name: str = "inertial_gateway"
    map_frame: str = "map"  # UTM of the zone chosen at the first fix (the fused pose's frame)
    odom_frame: str = "odom"  # dead reckoning's frame
    base_frame: str = "base_link"  # the vehicle: mid-point of the rear axle
    odom_topic: str = "odom"  # relative names go under the namespace, "/..." are absolute
    filtered_topic: str = "odometry/filtered"
    gps_topic: str = "gps/fix"
    left_twist_topic: str = "wheels/left/twist"
    right_twist_topic: str = "wheels/right/twist"
    tf: bool = True  # publish /tf (map -> odom -> base_link) and /tf_static (base_link -> wheels)
    gps_uere_m: float = 3.0  # NavSatFix covariance: sigma = HDOP x this (m)


@dataclass(frozen=True)
class FoxgloveConfig:
    """The [foxglove] section: the live Foxglove WebSocket server and Foxglove channels in recordings."""

    listen: str = ""  # "host:port" (e.g. "127.0.0.1:8765") starts the live server; "" = off
    record: bool = True  # recordings get Foxglove-schema channels (LocationFix, PoseInFrame, FrameTransforms)


@dataclass(frozen=True)
class GatewayConfig:
    """All of gateway.toml: one field per section, [logging] level as ``log_level``; ``source`` names the file."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    wheels_serial: SerialPortConfig = field(default_factory=SerialPortConfig)
    gps_serial: SerialPortConfig = field(default_factory=lambda: SerialPortConfig(baud=115200, format="nmea"))
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)
    log_level: str = "info"
    source: str = "<defaults>"


_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _ros_name_problem(v: Any, namespace: bool = False, frame: bool = False) -> str | None:
    """A ROS 2 topic name (relative or absolute), a namespace ("" or absolute) or a tf frame id (one token)."""
    what = "a tf frame id" if frame else ("a namespace ('' or '/name[/name]')" if namespace else "a ROS topic name")
    if namespace and v == "":
        return None
    parts = v[1:].split("/") if v.startswith("/") and not frame else v.split("/")
    if (namespace and not v.startswith("/")) or not v or not all(_ROS_TOKEN.fullmatch(p) for p in parts):
        return f"must be {what} (tokens of [A-Za-z0-9_] between '/', not starting with a digit), got {v!r}"
    return None


def _host_port_problem(v: Any) -> str | None:
    host, _, port = v.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"must be 'host:port' with a port 0..65535 (e.g. '127.0.0.1:8765'), got {v!r}"
    return None


# Per-key checks; keys not listed only get a type check against the dataclass default.
_CHECKS: dict[str, dict[str, Check]] = {
    # ground vehicles: a track of 0.05-10 m, a wheel radius of 0.01-3 m (a value in mm or inches is an error)
    "vehicle": {"track_width_m": _in_range(0.05, 10.0)},
    "wheel": {"radius_m": _in_range(0.01, 3.0), "axle_axis": _one_of(*AXLE_AXES), "node": _in_range(0, 15),
              "radius_scale": _in_range(0.5, 2.0)},
    "filter": {
        "kind": _one_of("kf", "rls"),
        "gyro": _one_of("lsm6ds33", "l3gd20h"),
        "noise_density_dps_rthz": _positive,
        "bias_instability_dps": _non_negative,
        "rate_random_walk_dps_per_s_rthz": _non_negative,
        "q_omega": _positive,
        "rls_forgetting": lambda v: None if 0 < v <= 1 else f"must be in (0, 1], got {v!r}",
        "output_rate_hz": _in_range(1, 2000),
        "standstill_window_s": _positive,
        "standstill_threshold_rad_s": _positive,
        "bias_init_min_s": _non_negative,
    },
    "serial": {
        "port": _port,
        "baud": _in_range(1200, 12_000_000),
        "format": _one_of("frames", "nmea", "vectornav"),
        "timeout_s": _positive,
        "reconnect_max_s": _positive,
    },
    "zenoh": {
        "mode": _one_of("peer", "client", "router"),
        "listen": endpoints_problem,
        "connect": endpoints_problem,
        "drop_wait_us": _in_range(0, 1_000_000),
        "pose_rate_hz": _in_range(0.1, 1000),
        "publish_batch_s": _in_range(0.0, 1.0),
        "diagnostics_period_s": _in_range(0.05, 60),
    },
    "fusion": {
        "mode": _one_of("online", "paper"),
        "odom_noise_frac": _positive,
        "odom_noise_floor_m": _positive,
        "odom_noise_floor_rad": _positive,
        "gps_sigma_m": _positive,
        "gps_uere_m": _non_negative,
        "max_hdop": _positive,
        "heading_sigma_deg": _positive,
        "robust": _one_of("huber", "cauchy", "none"),
        "gate_sigma": _positive,
        "lag_s": _positive,
        "online_odom_noise_frac": _positive,
        "odom_noise_yaw_rad_rtm": _non_negative,
        "gps_wander_m": _positive,
        "gps_wander_tau_s": _positive,
        "yaw_drift_prior_rad_m": _positive,
        "yaw_drift_rw_rad_m_rtm": _non_negative,
        "gyro_drift_prior_rad_s": _positive,
        "gyro_drift_rw_rad_s_rts": _non_negative,
        "heading_dt_s": _in_range(0.05, 60.0),
        "heading_offset_rw_deg_rthz": _positive,
        "init_yaw_sigma_rad": _in_range(0.001, 1.0),
        "init_buffer_s": _in_range(5.0, 3600.0),
        "gate_reset_s": _positive,
        "max_extrapolation_s": _non_negative,
        "calib_odom_noise_frac": _positive,
        "calib_odom_noise_yaw_rad_rtm": _non_negative,
    },
    "record": {"chunk_s": _positive},
    "odometry": {"yaw_source": _one_of("auto", "inplane", "differential")},
    "calibration": {
        "save_period_s": _in_range(1.0, 86_400.0),
        "radius_sigma_max": _in_range(1e-5, 0.1),
        "track_sigma_max_m": _in_range(1e-4, 1.0),
        "compass_sigma_max_deg": _in_range(0.01, 90.0),
    },
    "ros2": {
        "domain_id": _in_range(0, 232),
        "namespace": lambda v: _ros_name_problem(v, namespace=True),
        "node_name": lambda v: None if _ROS_TOKEN.fullmatch(v) else f"must be a ROS node name, got {v!r}",
        "map_frame": lambda v: _ros_name_problem(v, frame=True),
        "odom_frame": lambda v: _ros_name_problem(v, frame=True),
        "base_frame": lambda v: _ros_name_problem(v, frame=True),
        "odom_topic": _ros_name_problem,
        "filtered_topic": _ros_name_problem,
        "gps_topic": _ros_name_problem,
        "left_twist_topic": _ros_name_problem,
        "right_twist_topic": _ros_name_problem,
        "gps_uere_m": _positive,
    },
    "foxglove": {"listen": lambda v: None if not v else _host_port_problem(v)},
    "logging": {"level": _one_of("debug", "info", "warning", "error")},
}


def _type_ok(value: Any, default: Any, annotation: str) -> bool:
    if isinstance(default, bool) or annotation == "bool":
        return isinstance(value, bool)
    if "float" in annotation:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation == "str":
        return isinstance(value, str)
    if annotation.startswith("tuple"):
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    return True


def _build(cls: type, table: Any, where: str, checks: Mapping[str, Check], source: str, base: Any = None) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: {where}: must be a table, got {table!r}")
    base = base if base is not None else cls()
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, value in table.items():
        f = fields.get(key)
        if f is None or dataclasses.is_dataclass(getattr(base, key, None)):
            known = ", ".join(k for k in fields if not dataclasses.is_dataclass(getattr(base, k)))
            raise ConfigError(f"{source}: {where} {key}: unknown key (known: {known})")
        default = getattr(base, key)
        if not _type_ok(value, default, str(f.type)):
            raise ConfigError(f"{source}: {where} {key}: expected {f.type}, got {value!r}")
        check = checks.get(key)
        if check is not None and value is not None:
            problem = check(value)
            if problem:
                raise ConfigError(f"{source}: {where} {key}: {problem}")
        values[key] = tuple(value) if isinstance(value, list) else (float(value) if "float" in str(f.type) else value)
    return dataclasses.replace(base, **values)


# the geometry a drive's vehicle.toml must give (interchange.md): defaults of another vehicle give wrong speeds
VEHICLE_FILE_REQUIRED = {"vehicle": ("track_width_m",), "wheels.left": ("radius_m", "axle_axis"),
                         "wheels.right": ("radius_m", "axle_axis")}


def _vehicle(doc: dict[str, Any], source: str, *, require_geometry: bool = False) -> VehicleConfig:
    vehicle_table = doc.get("vehicle", {})  # `_build` checks that it is a table
    vehicle = _build(VehicleConfig, vehicle_table, "[vehicle]", _CHECKS["vehicle"], source, VehicleConfig())
    wheels = doc.get("wheels", {})
    if not isinstance(wheels, dict):
        raise ConfigError(f"{source}: [wheels]: must be a table of wheels")
    for name in wheels:
        if name not in WHEEL_NAMES:
            raise ConfigError(f"{source}: [wheels.{name}]: unknown wheel name (known: left, right)")
    left = _build(WheelConfig, wheels.get("left", {}), "[wheels.left]", _CHECKS["wheel"], source, vehicle.left)
    right = _build(WheelConfig, wheels.get("right", {}), "[wheels.right]", _CHECKS["wheel"], source, vehicle.right)
    if left.node == right.node:
        raise ConfigError(f"{source}: [wheels.right] node: both wheels use node id {left.node}")
    if require_geometry:
        tables = {"vehicle": vehicle_table, "wheels.left": wheels.get("left", {}),
                  "wheels.right": wheels.get("right", {})}
        for section, keys in VEHICLE_FILE_REQUIRED.items():
            for key in keys:
                if key not in tables[section]:
                    raise ConfigError(f"{source}: [{section}] {key}: missing (a drive's vehicle file must give the "
                                      "track width and each wheel's radius and axle axis)")
    return dataclasses.replace(vehicle, left=left, right=right)


def _read(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}): TOML files are UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_vehicle(path: str | Path) -> VehicleConfig:
    """Read a drive's vehicle.toml (sections [vehicle], [wheels.left], [wheels.right])."""
    doc = _read(path)
    unknown = set(doc) - {"vehicle", "wheels"}
    if unknown:
        raise ConfigError(f"{path}: [{min(unknown)}]: unknown section in a vehicle file (known: vehicle, wheels)")
    return _vehicle(doc, str(path), require_geometry=True)


def parse_gateway(doc: dict[str, Any], source: str = "<dict>") -> GatewayConfig:
    """Validate an already-parsed gateway document (the tables of gateway.toml)."""
    known = {"vehicle", "wheels", "filter", "serial", "zenoh", "fusion", "record", "odometry", "calibration", "logging"}
    known |= {"ros2", "foxglove"}
    for section in doc:
        if section not in known:
            raise ConfigError(f"{source}: [{section}]: unknown section (known: {', '.join(sorted(known))})")
    cfg = GatewayConfig(source=source)
    serial = doc.get("serial", {})
    if not isinstance(serial, dict):
        raise ConfigError(f"{source}: [serial]: must be a table")
    for name in serial:
        if name not in ("wheels", "gps"):
            raise ConfigError(f"{source}: [serial.{name}]: unknown serial port (known: wheels, gps)")
    logging_table = doc.get("logging", {})
    if not isinstance(logging_table, dict) or set(logging_table) - {"level"}:
        raise ConfigError(f"{source}: [logging]: only the key 'level' is known")
    level = logging_table.get("level", cfg.log_level)
    problem = _CHECKS["logging"]["level"](level)
    if problem:
        raise ConfigError(f"{source}: [logging] level: {problem}")
    return dataclasses.replace(
        cfg,
        vehicle=_vehicle(doc, source),
        filter=_build(FilterConfig, doc.get("filter", {}), "[filter]", _CHECKS["filter"], source),
        wheels_serial=_build(
            SerialPortConfig, serial.get("wheels", {}), "[serial.wheels]", _CHECKS["serial"], source, cfg.wheels_serial
        ),
        gps_serial=_build(
            SerialPortConfig, serial.get("gps", {}), "[serial.gps]", _CHECKS["serial"], source, cfg.gps_serial
        ),
        zenoh=_zenoh(doc, source),
        fusion=_build(FusionConfig, doc.get("fusion", {}), "[fusion]", _CHECKS["fusion"], source),
        record=_build(RecordConfig, doc.get("record", {}), "[record]", _CHECKS["record"], source),
        odometry=_build(OdometryConfig, doc.get("odometry", {}), "[odometry]", _CHECKS["odometry"], source),
        calibration=_calibration(doc, source),
        ros2=_build(Ros2Config, doc.get("ros2", {}), "[ros2]", _CHECKS["ros2"], source),
        foxglove=_build(FoxgloveConfig, doc.get("foxglove", {}), "[foxglove]", _CHECKS["foxglove"], source),
        log_level=level,
    )


def _calibration(doc: dict[str, Any], source: str) -> CalibrationConfig:
    """[calibration], with ``file`` made relative to the config file's folder."""
    c: CalibrationConfig = _build(
        CalibrationConfig, doc.get("calibration", {}), "[calibration]", _CHECKS["calibration"], source
    )
    if c.file and not Path(c.file).is_absolute() and not source.startswith("<"):
        c = dataclasses.replace(c, file=str(Path(source).parent / c.file))
    return c


def _zenoh_tls(table: Any, source: str) -> ZenohTlsConfig:
    """[zenoh.tls]: ca, cert and key given, readable, valid now, the cert signed by the CA, the key the cert's."""
    from .security import check_tls_files

    t: ZenohTlsConfig = _build(ZenohTlsConfig, table, "[zenoh.tls]", {}, source)
    here = Path(source).resolve().parent if not source.startswith("<") else None
    paths = {}
    for key in ("ca", "cert", "key"):
        value = getattr(t, key)
        if not value:
            raise ConfigError(f"{source}: [zenoh.tls] {key}: missing (TLS needs ca, cert and key files)")
        path = Path(value).expanduser()
        paths[key] = str(path if path.is_absolute() or here is None else here / path)
    problem = check_tls_files(paths["ca"], paths["cert"], paths["key"])
    if problem:
        which, text = problem
        raise ConfigError(f"{source}: [zenoh.tls] {which}: {paths[which]}: {text}")
    return dataclasses.replace(t, ca=paths["ca"], cert=paths["cert"], key=paths["key"])


def _zenoh_access(table: Any, source: str) -> ZenohAccessConfig:
    """[zenoh.access]: lists of certificate common names, each a non-empty string."""
    a: ZenohAccessConfig = _build(ZenohAccessConfig, table, "[zenoh.access]", {}, source)
    for key in ("readers", "writers"):
        for name in getattr(a, key):
            if not name.strip() or name != name.strip():
                raise ConfigError(f"{source}: [zenoh.access] {key}: {name!r} is not a certificate common name")
    return a


def _zenoh(doc: dict[str, Any], source: str) -> ZenohConfig:
    """[zenoh] with [zenoh.tls] and [zenoh.access]; a plain endpoint off loopback needs allow_insecure."""
    table = doc.get("zenoh", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [zenoh]: must be a table, got {table!r}")
    table = dict(table)
    tls_table, access_table = table.pop("tls", None), table.pop("access", None)
    z: ZenohConfig = _build(ZenohConfig, table, "[zenoh]", _CHECKS["zenoh"], source)
    if z.mode == "client" and not z.connect and not z.multicast_scouting and not z.config_file:
        raise ConfigError(f"{source}: [zenoh] connect: mode 'client' without multicast scouting needs an endpoint "
                          "to connect to (a router)")
    tls = _zenoh_tls(tls_table, source) if tls_table is not None else z.tls
    access = _zenoh_access(access_table, source) if access_table is not None else z.access
    if access_table is not None and not tls.enabled and access.enabled:
        raise ConfigError(f"{source}: [zenoh.access]: needs [zenoh.tls] (its subjects are certificate common names)")
    if tls.enabled and access.enabled and not tls.client_auth:
        raise ConfigError(f"{source}: [zenoh.tls] client_auth: access control needs it true (without client "
                          "certificates no peer has a common name); or set [zenoh.access] enabled = false")
    z = dataclasses.replace(z, tls=tls, access=access)
    # a recording's config (recording.mcap) describes a past run and holds no [zenoh.tls]: not checked here, but
    # by `replay --publish` before it opens a session
    problem = None if source.endswith(RECORDED_CONFIG_SUFFIX) else zenoh_exposure_problem(z)
    if problem:
        raise ConfigError(f"{source}: {problem}")
    return z


RECORDED_CONFIG_SUFFIX = "(recorded config)"


def zenoh_exposure_problem(z: ZenohConfig) -> str | None:
    """Why this [zenoh] section must not be run, or None: a tls/quic endpoint without [zenoh.tls], or a plain
    (tcp, udp, ws) listen endpoint off loopback without ``allow_insecure`` (the message starts with the key)."""
    from .security import TLS_PROTOCOLS, insecure_endpoints

    if not z.tls.enabled and not z.config_file:
        for key in ("listen", "connect"):
            needs = [e for e in getattr(z, key) if e.split("/", 1)[0] in TLS_PROTOCOLS]
            if needs:
                return f"[zenoh] {key}: {needs[0]!r} needs [zenoh.tls] (ca, cert, key)"
    open_plain = insecure_endpoints(z.listen)
    if open_plain and not z.allow_insecure:
        return (f"[zenoh] listen: {open_plain[0]!r} accepts unauthenticated plain links from other machines: "
                "listen on tls/ with [zenoh.tls], or on loopback (tcp/127.0.0.1:7447), or set allow_insecure = true")
    return None


def load_gateway(path: str | Path) -> GatewayConfig:
    """Read and validate gateway.toml; raises ConfigError naming the file and key on any problem."""
    return parse_gateway(_read(path), str(path))
