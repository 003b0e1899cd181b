"""The daemon as a ROS 2 node without ROS: rmw_zenoh's key space, liveliness tokens, attachments and CDR payloads.

ROS 2's Zenoh middleware (rmw_zenoh_cpp, the 0.2.x releases of Jazzy; docs/ros2.md) maps a ROS publisher onto a
plain Zenoh publisher, so a process with eclipse-zenoh alone can take part in a ROS graph:

- a topic's key expression is ``<domain>/<topic without the leading '/'>/<type>/<type hash>``, the type in its DDS
  spelling ``nav_msgs::msg::dds_::Odometry_`` and the hash ``RIHS01_<sha256 hex>`` (REP 2011);
- every entity declares a liveliness token (what ``ros2 node list`` / ``ros2 topic list`` read)::

      @ros2_lv/<domain>/<zid>/<nid>/<eid>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]

  names with '/' mangled to '%' (an empty namespace is ``%``), the QoS as rmw_zenoh's ``qos_to_keyexpr`` writes it;
- every sample carries a 33-byte attachment, Zenoh's own serialisation (zenoh-ext) of
  ``(int64 sequence_number, int64 source_timestamp_ns, bytes[16] source_gid)``: 8 + 8 + 1 (length 16) + 16 bytes;
- the payload is CDR (XCDR1, little endian) behind the 4-byte encapsulation header ``00 01 00 00``.

Messages are built and serialised with ``rosbags`` (its Jazzy type store; it also computes the RIHS01 hashes).
`Ros2Mapper` turns the gateway's outputs (`messages` payloads) into ROS messages; it is pure and shared by the live
`Ros2Output` and by ``export --format ros2`` (`recording.export.export_ros2_bag`). `FrameTracker` keeps the
recent dead reckoning to compose ``map -> odom`` from a fused pose (also used by `foxglove`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from .config import GatewayConfig, Ros2Config

log = logging.getLogger("inertial_gateway.ros2")

ADMIN_SPACE = "@ros2_lv"
ENTITY_KINDS = {"NN": "node", "MP": "publisher", "MS": "subscription", "SS": "service", "SC": "client"}
CDR_HEADER_LE = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE of Jazzy
ATTACHMENT_SIZE = 33
_ATTACHMENT = struct.Struct("<qqB16s")  # zenoh-ext: i64 LE, i64 LE, then a byte sequence: LEB128 length (16), bytes

# rmw QoS enums (rmw/types.h) and rmw_zenoh's default profile, which qos_to_keyexpr leaves out of the token
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
_QOS_DEFAULT = {"reliability": RELIABLE, "durability": VOLATILE, "history": KEEP_LAST, "depth": 42}

ODOMETRY = "nav_msgs/msg/Odometry"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

PLANAR_VAR = 1e-6  # variance of z, roll and pitch: a ground vehicle on the plane (m^2, rad^2)


# ---------------------------------------------------------------------------------------------------- names


def dds_type_name(typename: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_`` (the spelling in keys and tokens)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def resolve_topic(name: str, namespace: str) -> str:
    """A configured topic name made absolute: ``/x`` stays, ``x`` goes under the namespace (``""`` = ``/``)."""
    return name if name.startswith("/") else f"{namespace.rstrip('/')}/{name}"


def topic_key(domain_id: int, topic: str, typename: str, type_hash: str) -> str:
    """The Zenoh key expression of a ROS topic: ``<domain>/<topic>/<dds type>/<hash>`` (slashes stripped)."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash}"


def mangle(name: str) -> str:
    """rmw_zenoh's ``mangle_name``: '/' -> '%' (an empty ROS namespace is ``/``, so ``%``)."""
    return name.replace("/", "%")


def qos_keyexpr(
    reliability: int = RELIABLE, durability: int = VOLATILE, history: int = KEEP_LAST, depth: int = 42
) -> str:
    """rmw_zenoh's ``qos_to_keyexpr``: ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan
    s>,<ns>:<liveliness>,<lease s>,<ns>``, each field empty where it equals rmw_zenoh's default profile (deadline,
    lifespan and liveliness are always the defaults here)."""
    values = {"reliability": reliability, "durability": durability, "history": history, "depth": depth}
    f = {k: "" if v == _QOS_DEFAULT[k] else str(v) for k, v in values.items()}
    return f"{f['reliability']}:{f['durability']}:{f['history']},{f['depth']}:,:,:,,"


def liveliness_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node_name: str,
    topic: str | None = None,
    typename: str | None = None,
    type_hash: str | None = None,
    qos: str | None = None,
    enclave: str = "/",
) -> str:
    """The key of an entity's liveliness token (module docstring); ``kind`` is ``NN`` or ``MP`` here."""
    parts = [ADMIN_SPACE, str(domain_id), zid, str(node_id), str(entity_id), kind, mangle(enclave),
             mangle(namespace or "/"), mangle(node_name)]
    if kind != "NN":
        assert topic is not None and typename is not None and type_hash is not None and qos is not None
        parts += [mangle(topic), mangle(dds_type_name(typename)), type_hash, qos]
    return "/".join(parts)


def parse_liveliness(key: str) -> dict[str, Any]:
    """A liveliness key by rmw_zenoh's grammar (``Entity::make(keyexpr)``): domain, zid, ids, kind, enclave,
    namespace, node and, for the other entities, topic, type, hash and the QoS fields. Raises ValueError."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(not p for p in parts):
        raise ValueError(f"not an rmw_zenoh liveliness token: {key!r}")
    if parts[5] not in ENTITY_KINDS:
        raise ValueError(f"unknown entity kind {parts[5]!r} in {key!r}")
    out: dict[str, Any] = {
        "domain_id": int(parts[1]), "zid": parts[2], "node_id": int(parts[3]), "entity_id": int(parts[4]),
        "kind": parts[5], "enclave": parts[6].replace("%", "/"), "namespace": parts[7].replace("%", "/"),
        "node": parts[8].replace("%", "/"),
    }
    if parts[5] == "NN":
        if len(parts) != 9:
            raise ValueError(f"a node token has 9 parts: {key!r}")
        return out
    if len(parts) != 13:
        raise ValueError(f"an endpoint token has 13 parts: {key!r}")
    qos = parts[12].split(":")
    if len(qos) != 6 or [len(q.split(",")) for q in qos] != [1, 1, 2, 2, 2, 3]:
        raise ValueError(f"bad QoS field {parts[12]!r}")
    history, depth = qos[2].split(",")
    out.update(
        topic=parts[9].replace("%", "/"),
        type=parts[10].replace("%", "/"),
        type_hash=parts[11],
        reliability=int(qos[0]) if qos[0] else _QOS_DEFAULT["reliability"],
        durability=int(qos[1]) if qos[1] else _QOS_DEFAULT["durability"],
        history=int(history) if history else _QOS_DEFAULT["history"],
        depth=int(depth) if depth else _QOS_DEFAULT["depth"],
    )
    return out


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of a sample (module docstring)."""
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE, gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(sequence_number, source_timestamp_ns, gid)`` of an attachment; ValueError if it is not 33 bytes."""
    if len(data) != ATTACHMENT_SIZE or data[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    seq, ts, _n, gid = _ATTACHMENT.unpack(data)
    return seq, ts, gid


def entity_gid(token: str) -> bytes:
    """A 16-byte GID of an entity from its liveliness key (rmw_zenoh hashes the key too, with XXH3-128)."""
    return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


# ---------------------------------------------------------------------------------------------------- frames


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def compose_map_odom(
    x_map: float, y_map: float, yaw_map: float, x_odom: float, y_odom: float, yaw_odom: float
) -> tuple[float, float, float]:
    """``map -> odom`` = (map -> base) * inverse(odom -> base), planar: (x, y, yaw)."""
    dyaw = math.remainder(yaw_map - yaw_odom, 2.0 * math.pi)
    c, s = math.cos(dyaw), math.sin(dyaw)
    return x_map - (c * x_odom - s * y_odom), y_map - (s * x_odom + c * y_odom), dyaw


class FrameTracker:
    """The recent dead-reckoning rows (t, x, y, yaw, v, yaw rate), to put a fused pose over the odom frame."""

    def __init__(self, keep: int = 256) -> None:
        self.rows: deque[tuple[float, float, float, float, float, float]] = deque(maxlen=keep)

    def add_odometry(self, p: dict[str, Any]) -> tuple[float, float, float, float, float, float] | None:
        """Keep an odometry payload's row (None if it has no pose)."""
        x, y, yaw = p.get("x_m"), p.get("y_m"), p.get("yaw_enu")
        if x is None or y is None or yaw is None:
            return None
        row = (float(p["t"]), float(x), float(y), float(yaw), float(p.get("v_m_s") or 0.0),
               float(p.get("yaw_rate_rad_s") or 0.0))
        self.rows.append(row)
        return row

    def at(self, t: float) -> tuple[float, float, float, float, float, float] | None:
        """The kept row nearest in time to ``t`` (None before the first)."""
        rows = self.rows
        if not rows:
            return None
        if t >= rows[-1][0]:
            return rows[-1]
        return min(reversed(rows), key=lambda r: abs(r[0] - t))

    def map_odom(self, pose: dict[str, Any]) -> tuple[float, float, float] | None:
        """``map -> odom`` (x, y, yaw) from a fused pose payload and the odometry at its time."""
        row = self.at(float(pose["t"]))
        if row is None or pose.get("x_m") is None or pose.get("y_m") is None or pose.get("yaw_enu") is None:
            return None
        return compose_map_odom(float(pose["x_m"]), float(pose["y_m"]), float(pose["yaw_enu"]), row[1], row[2], row[3])


# ---------------------------------------------------------------------------------------------------- mapping


@dataclass(frozen=True)
class TopicSpec:
    """One ROS topic the gateway publishes: absolute name, ROS type, RIHS01 hash and its QoS."""

    name: str
    typename: str
    type_hash: str
    reliability: int = RELIABLE
    durability: int = VOLATILE
    depth: int = 10

    @property
    def qos(self) -> str:
        """The QoS field of its liveliness token."""
        return qos_keyexpr(self.reliability, self.durability, KEEP_LAST, self.depth)


def _stamp(ts: Any, t: float) -> Any:
    sec = math.floor(t)
    nsec = min(round((t - sec) * 1e9), 999_999_999)
    return ts.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nsec)


def stamp_ns(t: float) -> int:
    """POSIX seconds -> integer ns (header stamps and bag times)."""
    return round(t * 1e9)


class Ros2Mapper:
    """The gateway's outputs as ROS 2 messages (pure; rosbags' Jazzy type store).

    ``convert(key, payload)`` returns ``[(TopicSpec, message, stamp_ns)]``: ``odometry`` -> /odom (odom ->
    base_link, covariance from the [fusion] odometry noise over the distance driven) and /tf (odom -> base_link);
    ``pose`` -> /odometry/filtered (in map, covariance from the fused sigmas) and /tf (map -> odom); ``gps`` ->
    /gps/fix (status from the GGA quality, covariance from HDOP); ``wheels/*/speed`` -> the wheels' TwistStamped
    (linear.x = speed, angular.y = spin rate). `static_messages` is /tf_static: base_link -> each wheel.
    """

    KEYS = ("odometry", "pose", "gps", "wheels/left/speed", "wheels/right/speed")

    def __init__(self, cfg: GatewayConfig) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.cfg = cfg
        rc: Ros2Config = cfg.ros2
        self.rc = rc
        self.typestore = ts = get_typestore(Stores.ROS2_JAZZY)
        self._t = ts.types

        def spec(name: str, typename: str, **kw: Any) -> TopicSpec:
            return TopicSpec(resolve_topic(name, rc.namespace), typename, ts.hash_rihs01(typename), **kw)

        self.odom = spec(rc.odom_topic, ODOMETRY)
        self.filtered = spec(rc.filtered_topic, ODOMETRY)
        self.gps = spec(rc.gps_topic, NAVSATFIX)
        self.twist = {"left": spec(rc.left_twist_topic, TWIST_STAMPED), "right": spec(rc.right_twist_topic, TWIST_STAMPED)}
        self.tf = spec("/tf", TF_MESSAGE, depth=100)
        self.tf_static = spec("/tf_static", TF_MESSAGE, durability=TRANSIENT_LOCAL, depth=1)
        self.frames = FrameTracker()
        self._last_twist: tuple[float, float] = (0.0, 0.0)
        self.wheel_frames = {"left": "left_wheel", "right": "right_wheel"}

    def topics(self) -> list[TopicSpec]:
        """Every topic, in declaration order."""
        out = [self.odom, self.filtered, self.gps, self.twist["left"], self.twist["right"]]
        return out + ([self.tf, self.tf_static] if self.rc.tf else [])

    def serialize(self, spec: TopicSpec, msg: Any) -> bytes:
        """CDR (XCDR1 little endian, with the 4-byte encapsulation header)."""
        return bytes(self.typestore.serialize_cdr(msg, spec.typename))

    # ------------------------------------------------------------------------------------------------ builders

    def _header(self, t: float, frame: str) -> Any:
        return self._t["std_msgs/msg/Header"](stamp=_stamp(self.typestore, t), frame_id=frame)

    def _transform(self, t: float, parent: str, child: str, x: float, y: float, z: float, yaw: float) -> Any:
        T = self._t
        qx, qy, qz, qw = yaw_quaternion(yaw)
        return T["geometry_msgs/msg/TransformStamped"](
            header=self._header(t, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
        )

    def _odometry(self, t: float, frame: str, x: float, y: float, yaw: float, var_xy: tuple[float, float],
                  var_yaw: float, v: float, r: float) -> Any:
        import numpy as np

        T = self._t
        qx, qy, qz, qw = yaw_quaternion(yaw)
        pcov = np.zeros(36)
        pcov[[0, 7, 14, 21, 28, 35]] = (var_xy[0], var_xy[1], PLANAR_VAR, PLANAR_VAR, PLANAR_VAR, var_yaw)
        f = self.cfg.fusion.odom_noise_frac
        tcov = np.zeros(36)
        tcov[[0, 7, 14, 21, 28, 35]] = ((f * v) ** 2 + 1e-4, PLANAR_VAR, PLANAR_VAR, PLANAR_VAR, PLANAR_VAR,
                                        (f * r) ** 2 + 1e-4)
        return T[ODOMETRY](
            header=self._header(t, frame),
            child_frame_id=self.rc.base_frame,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                ),
                covariance=pcov,
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=r),
                ),
                covariance=tcov,
            ),
        )

    def _tf_message(self, *transforms: Any) -> Any:
        return self._t[TF_MESSAGE](transforms=list(transforms))

    # ------------------------------------------------------------------------------------------------ convert

    def convert(self, key: str, p: dict[str, Any]) -> list[tuple[TopicSpec, Any, int]]:
        """The ROS messages of one output payload (see the class docstring); [] for keys without a topic."""
        if key == "odometry":
            return self._from_odometry(p)
        if key == "pose":
            return self._from_pose(p)
        if key == "gps":
            return self._from_gps(p)
        if key.startswith("wheels/") and key.endswith("/speed"):
            return self._from_speed(key.split("/")[1], p)
        return []

    def _from_odometry(self, p: dict[str, Any]) -> list[tuple[TopicSpec, Any, int]]:
        row = self.frames.add_odometry(p)
        if row is None:
            return []
        t, x, y, yaw, v, r = row
        self._last_twist = (v, r)
        fc = self.cfg.fusion
        dist = 0.5 * (abs(float(p.get("s_left_m") or 0.0)) + abs(float(p.get("s_right_m") or 0.0)))
        var_xy = (fc.odom_noise_frac * dist) ** 2 + fc.odom_noise_floor_m**2
        var_yaw = fc.odom_noise_yaw_rad_rtm**2 * dist + fc.odom_noise_floor_rad**2
        ns = stamp_ns(t)
        out = [(self.odom, self._odometry(t, self.rc.odom_frame, x, y, yaw, (var_xy, var_xy), var_yaw, v, r), ns)]
        if self.rc.tf:
            tf = self._transform(t, self.rc.odom_frame, self.rc.base_frame, x, y, 0.0, yaw)
            out.append((self.tf, self._tf_message(tf), ns))
        return out

    def _from_pose(self, p: dict[str, Any]) -> list[tuple[TopicSpec, Any, int]]:
        if p.get("x_m") is None or p.get("y_m") is None or p.get("yaw_enu") is None:
            return []
        t = float(p["t"])
        sx, sy, syaw = (float(p.get(k) or 0.0) for k in ("sigma_x_m", "sigma_y_m", "sigma_yaw_rad"))
        v, r = self._last_twist
        msg = self._odometry(t, self.rc.map_frame, float(p["x_m"]), float(p["y_m"]), float(p["yaw_enu"]),
                             (sx * sx, sy * sy), syaw * syaw, v, r)
        ns = stamp_ns(t)
        out = [(self.filtered, msg, ns)]
        mo = self.frames.map_odom(p) if self.rc.tf else None
        if mo is not None:
            tf = self._transform(t, self.rc.map_frame, self.rc.odom_frame, mo[0], mo[1], 0.0, mo[2])
            out.append((self.tf, self._tf_message(tf), ns))
        return out

    def _from_gps(self, p: dict[str, Any]) -> list[tuple[TopicSpec, Any, int]]:
        T = self._t
        Status: Any = T["sensor_msgs/msg/NavSatStatus"]  # (its constants are class attributes)
        Fix: Any = T[NAVSATFIX]
        import numpy as np

        t = float(p["t"])
        q = int(p.get("fix_quality") or 0)
        lat, lon = p.get("lat_deg"), p.get("lon_deg")
        if lat is None or lon is None or q == 0:
            status = Status.STATUS_NO_FIX
        else:  # GGA: 1 GPS, 2 DGPS/SBAS, 4 RTK fixed, 5 RTK float, 6 dead reckoning
            status = {2: Status.STATUS_SBAS_FIX, 4: Status.STATUS_GBAS_FIX, 5: Status.STATUS_GBAS_FIX}.get(
                q, Status.STATUS_FIX)
        hdop = p.get("hdop")
        cov = np.zeros(9)
        cov_type = Fix.COVARIANCE_TYPE_UNKNOWN
        if hdop is not None and status != Status.STATUS_NO_FIX:
            s = float(hdop) * self.rc.gps_uere_m
            cov[[0, 4, 8]] = (s * s, s * s, 4.0 * s * s)  # vertical: about twice the horizontal error
            cov_type = Fix.COVARIANCE_TYPE_APPROXIMATED
        alt = p.get("alt_m")
        msg = Fix(
            header=self._header(t, self.rc.base_frame),
            status=Status(status=status, service=Status.SERVICE_GPS),
            latitude=math.nan if lat is None else float(lat),
            longitude=math.nan if lon is None else float(lon),
            altitude=math.nan if alt is None else float(alt),
            position_covariance=cov,
            position_covariance_type=cov_type,
        )
        return [(self.gps, msg, stamp_ns(t))]

    def _from_speed(self, wheel: str, p: dict[str, Any]) -> list[tuple[TopicSpec, Any, int]]:
        spec = self.twist.get(wheel)
        if spec is None:
            return []
        T = self._t
        t = float(p["t"])
        speed, omega = p.get("speed_m_s"), p.get("omega_rad_s")
        msg = T[TWIST_STAMPED](
            header=self._header(t, self.wheel_frames[wheel]),
            twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=math.nan if speed is None else float(speed), y=0.0, z=0.0),
                angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=math.nan if omega is None else float(omega), z=0.0),
            ),
        )
        return [(spec, msg, stamp_ns(t))]

    def static_messages(self, t: float) -> list[tuple[TopicSpec, Any, int]]:
        """/tf_static: base_link -> left_wheel / right_wheel (on the axle, half the track each side, at the
        wheel's radius above the ground plane of base_link)."""
        if not self.rc.tf:
            return []
        veh = self.cfg.vehicle
        half = 0.5 * veh.track_width_m
        tfs = [
            self._transform(t, self.rc.base_frame, self.wheel_frames["left"], 0.0, half, veh.left.radius_m, 0.0),
            self._transform(t, self.rc.base_frame, self.wheel_frames["right"], 0.0, -half, veh.right.radius_m, 0.0),
        ]
        return [(self.tf_static, self._tf_message(*tfs), stamp_ns(t))]


# ---------------------------------------------------------------------------------------------------- output


class _Endpoint:
    """One declared ROS publisher: its Zenoh publisher, liveliness token, GID and sequence counter."""

    def __init__(self, spec: TopicSpec, key: str, token_key: str, publisher: Any, token: Any) -> None:
        self.spec = spec
        self.key = key
        self.token_key = token_key
        self.publisher = publisher
        self.token = token
        self.gid = entity_gid(token_key)
        self.seq = 0
        self.bytes = 0


class Ros2Output:
    """Publishes the gateway's outputs as a ROS 2 node on the daemon's Zenoh session (rmw_zenoh's key space).

    Declares the node token, one publisher and token per topic (/tf_static as a Zenoh advanced publisher with a
    cache of its last sample: late subscribers get it, as rmw_zenoh's transient-local publishers do), then
    ``put(key, payload)`` maps an output (`Ros2Mapper`) and puts each message with its attachment. Thread-safe
    (the daemon's two reader threads publish); never raises from ``put``.
    """

    def __init__(self, cfg: GatewayConfig, session: Any, mapper: Ros2Mapper | None = None) -> None:
        import zenoh

        self._zenoh = zenoh
        self.rc = cfg.ros2
        self.session = session
        self.mapper = mapper if mapper is not None else Ros2Mapper(cfg)
        self.zid = str(session.zid())
        self._lock = threading.Lock()
        self.puts = 0
        self.put_errors = 0
        rc = self.rc
        node_id = 0
        self.node_token_key = liveliness_token(rc.domain_id, self.zid, node_id, node_id, "NN", rc.namespace,
                                               rc.node_name)
        self.node_token = session.liveliness().declare_token(self.node_token_key)
        self.endpoints: dict[str, _Endpoint] = {}
        for i, spec in enumerate(self.mapper.topics(), start=1):
            key = topic_key(rc.domain_id, spec.name, spec.typename, spec.type_hash)
            token_key = liveliness_token(rc.domain_id, self.zid, node_id, i, "MP", rc.namespace, rc.node_name,
                                         spec.name, spec.typename, spec.type_hash, spec.qos)
            if spec.durability == TRANSIENT_LOCAL:
                import zenoh.ext as zext

                # sequence numbers for the cache (without sample-miss detection it needs [timestamping] on)
                pub = zext.declare_advanced_publisher(session, key, cache=zext.CacheConfig(max_samples=spec.depth),
                                                      sample_miss_detection=zext.MissDetectionConfig(
                                                          heartbeat=None, sporadic_heartbeat=None),
                                                      publisher_detection=True)
            else:
                pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
            token = session.liveliness().declare_token(token_key)
            self.endpoints[spec.name] = _Endpoint(spec, key, token_key, pub, token)
        for spec, msg, _ns in self.mapper.static_messages(time.time()):
            self._put(self.endpoints[spec.name], msg)

    def _put(self, ep: _Endpoint, msg: Any) -> None:
        data = self.mapper.serialize(ep.spec, msg)
        ep.seq += 1  # rmw_zenoh's first sample has sequence number 1
        att = attachment(ep.seq, time.time_ns(), ep.gid)
        try:
            ep.publisher.put(data, attachment=att)
        except self._zenoh.ZError as exc:
            self.put_errors += 1
            if self.put_errors <= 10:
                log.warning("ROS 2 put failed", extra={"topic": ep.spec.name, "error": str(exc)})
            return
        ep.bytes += len(data)
        self.puts += 1

    def put(self, key: str, payload: dict[str, Any]) -> None:
        """Publish the ROS messages of one gateway output (`Ros2Mapper.convert`)."""
        if key not in Ros2Mapper.KEYS:
            return
        with self._lock:
            try:
                msgs = self.mapper.convert(key, payload)
            except (TypeError, ValueError, KeyError) as exc:
                self.put_errors += 1
                if self.put_errors <= 10:
                    log.warning("ROS 2 conversion failed", extra={"key": key, "error": repr(exc)})
                return
            for spec, msg, _ns in msgs:
                self._put(self.endpoints[spec.name], msg)

    def stats(self) -> dict[str, Any]:
        """Counters: messages put, errors, per topic the sequence number reached."""
        return {"puts": self.puts, "put_errors": self.put_errors,
                "topics": {name: ep.seq for name, ep in self.endpoints.items()}}

    def close(self) -> None:
        """Undeclare the tokens (the node leaves the ROS graph) and the publishers."""
        with self._lock:
            for ep in self.endpoints.values():
                for obj in (ep.token, ep.publisher):
                    try:
                        obj.undeclare()
                    except self._zenoh.ZError:
                        pass
            self.endpoints.clear()
            try:
                self.node_token.undeclare()
            except self._zenoh.ZError:
                pass
