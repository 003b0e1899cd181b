"""Foxglove: the gateway's outputs in Foxglove's own schemas (for the Map and 3D panels), in recordings and live.

`FoxgloveViews` maps outputs to Foxglove messages (JSON encoding, the JSON schemas of foxglove-sdk's
``schemas/jsonschema``, trimmed to the fields used): ``gps`` -> ``foxglove/gps`` (``foxglove.LocationFix``);
``pose`` -> ``foxglove/pose/fix`` (``foxglove.LocationFix`` of the fused position, back from UTM),
``foxglove/pose`` (``foxglove.PoseInFrame`` in ``map``) and ``foxglove/tf`` (``foxglove.FrameTransforms``:
map -> odom); ``odometry`` -> ``foxglove/odometry`` (``foxglove.PoseInFrame`` in ``odom``) and ``foxglove/tf``
(odom -> base_link). Frame names are the [ros2] ones, so the ROS topics and these agree.

`RecordingViews` is what `recording.Recorder` takes as ``views``: the recorder thread adds these channels beside
the JSON channels (marked ``derived_from`` in their metadata, so replay and export skip them).
`FoxgloveServer` is the daemon's live WebSocket server (foxglove-sdk, ``[foxglove] listen``) serving the JSON
channels of every key (the recording's schemas) and the Foxglove channels; a channel nobody subscribes costs a
``has_sinks()`` check.
"""

from __future__ import annotations

import json
import logging
import math
from typing import Any

from .config import GatewayConfig
from .gnss import UtmProjector
from .messages import TELEMETRY_KEYS, json_schema
from .ros2 import FrameTracker, yaw_quaternion

log = logging.getLogger("inertial_gateway.foxglove")

LOCATION_FIX = "foxglove.LocationFix"
POSE_IN_FRAME = "foxglove.PoseInFrame"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"

GPS_TOPIC = "foxglove/gps"
POSE_FIX_TOPIC = "foxglove/pose/fix"
POSE_TOPIC = "foxglove/pose"
ODOMETRY_TOPIC = "foxglove/odometry"
TF_TOPIC = "foxglove/tf"

# ---------------------------------------------------------------------------------------------------- schemas
# after foxglove-sdk schemas/jsonschema/{LocationFix,PoseInFrame,FrameTransforms}.json (fields used here)

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object", "required": ["x", "y", "z"],
         "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"title": "foxglove.Quaternion", "type": "object", "required": ["x", "y", "z", "w"],
         "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"title": "foxglove.Color", "type": "object", "required": ["r", "g", "b", "a"],
          "properties": {k: {"type": "number"} for k in "rgba"}}

SCHEMAS: dict[str, dict[str, Any]] = {
    LOCATION_FIX: {
        "title": LOCATION_FIX,
        "description": "A navigation satellite fix for any Global Navigation Satellite System",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "latitude": {"type": "number"},
            "longitude": {"type": "number"},
            "altitude": {"type": "number"},
            "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "position_covariance_type": {"title": "foxglove.PositionCovarianceType",
                                         "oneOf": [{"title": n, "const": i} for i, n in
                                                   enumerate(("UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN", "KNOWN"))]},
            "heading": {"type": "number", "description": "radians, clockwise from north"},
            "color": _COLOR,
        },
        "required": ["timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
                     "position_covariance_type"],
    },
    POSE_IN_FRAME: {
        "title": POSE_IN_FRAME,
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {"title": "foxglove.Pose", "type": "object", "required": ["position", "orientation"],
                     "properties": {"position": _VEC3, "orientation": _QUAT}},
        },
        "required": ["timestamp", "frame_id", "pose"],
    },
    FRAME_TRANSFORMS: {
        "title": FRAME_TRANSFORMS,
        "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {
            "transforms": {"type": "array", "items": {
                "title": "foxglove.FrameTransform", "type": "object",
                "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                               "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT},
                "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]}},
        },
        "required": ["transforms"],
    },
}

# every Foxglove channel and its schema
CHANNELS: dict[str, str] = {
    GPS_TOPIC: LOCATION_FIX,
    POSE_FIX_TOPIC: LOCATION_FIX,
    POSE_TOPIC: POSE_IN_FRAME,
    ODOMETRY_TOPIC: POSE_IN_FRAME,
    TF_TOPIC: FRAME_TRANSFORMS,
}

GPS_COLOR = {"r": 0.95, "g": 0.35, "b": 0.2, "a": 1.0}
FUSED_COLOR = {"r": 0.2, "g": 0.55, "b": 1.0, "a": 1.0}


def schema_bytes(name: str) -> bytes:
    """The JSON schema of a Foxglove schema name, as stored in MCAP and advertised live."""
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


def _time(t: float) -> dict[str, int]:
    sec = math.floor(t)
    return {"sec": int(sec), "nsec": min(round((t - sec) * 1e9), 999_999_999)}


def _pose(x: float, y: float, yaw: float) -> dict[str, Any]:
    qx, qy, qz, qw = yaw_quaternion(yaw)
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}


def _transform(t: float, parent: str, child: str, x: float, y: float, yaw: float) -> dict[str, Any]:
    p = _pose(x, y, yaw)
    return {"timestamp": _time(t), "parent_frame_id": parent, "child_frame_id": child,
            "translation": p["position"], "rotation": p["orientation"]}


class FoxgloveViews:
    """Outputs -> Foxglove messages (module docstring); keeps the recent odometry for map -> odom."""

    KEYS = frozenset(("gps", "pose", "odometry"))

    def __init__(self, cfg: GatewayConfig) -> None:
        self.cfg = cfg
        rc = cfg.ros2
        self.map_frame, self.odom_frame, self.base_frame = rc.map_frame, rc.odom_frame, rc.base_frame
        self.uere_m = rc.gps_uere_m
        self.frames = FrameTracker()
        self._utm: dict[tuple[int, bool], UtmProjector] = {}

    def track(self, key: str, p: dict[str, Any]) -> None:
        """Only remember an odometry row (when nobody looks at the Foxglove channels)."""
        if key == "odometry":
            self.frames.add_odometry(p)

    def convert(self, key: str, p: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        """``[(topic, message)]`` of one output payload; [] for other keys or a payload without position."""
        if key == "gps":
            return self._gps(p)
        if key == "pose":
            return self._fused(p)
        if key == "odometry":
            row = self.frames.add_odometry(p)
            if row is None:
                return []
            t, x, y, yaw = row[:4]
            return [
                (ODOMETRY_TOPIC, {"timestamp": _time(t), "frame_id": self.odom_frame, "pose": _pose(x, y, yaw)}),
                (TF_TOPIC, {"transforms": [_transform(t, self.odom_frame, self.base_frame, x, y, yaw)]}),
            ]
        return []

    def _location(self, t: float, lat: float, lon: float, alt: float | None, sigma_e: float | None,
                  sigma_n: float | None, color: dict[str, float], heading: float | None = None) -> dict[str, Any]:
        cov = [0.0] * 9
        cov_type = 0
        if sigma_e is not None and sigma_n is not None:
            cov[0], cov[4], cov[8] = sigma_e**2, sigma_n**2, 4.0 * max(sigma_e, sigma_n) ** 2
            cov_type = 2  # DIAGONAL_KNOWN
        msg = {"timestamp": _time(t), "frame_id": self.base_frame, "latitude": lat, "longitude": lon,
               "altitude": 0.0 if alt is None else alt, "position_covariance": cov,
               "position_covariance_type": cov_type, "color": color}
        if heading is not None:
            msg["heading"] = heading
        return msg

    def _gps(self, p: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        lat, lon = p.get("lat_deg"), p.get("lon_deg")
        if lat is None or lon is None or not p.get("fix_quality"):
            return []
        hdop = p.get("hdop")
        s = None if hdop is None else float(hdop) * self.uere_m
        return [(GPS_TOPIC, self._location(float(p["t"]), float(lat), float(lon), p.get("alt_m"), s, s, GPS_COLOR))]

    def _fused(self, p: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        x, y, yaw = p.get("x_m"), p.get("y_m"), p.get("yaw_enu")
        if x is None or y is None or yaw is None:
            return []
        t = float(p["t"])
        out: list[tuple[str, dict[str, Any]]] = [
            (POSE_TOPIC, {"timestamp": _time(t), "frame_id": self.map_frame, "pose": _pose(float(x), float(y),
                                                                                         float(yaw))})]
        zone, north = p.get("zone"), p.get("north")
        if zone is not None:
            utm = self._utm.get((int(zone), bool(north)))
            if utm is None:
                utm = self._utm[(int(zone), bool(north))] = UtmProjector(int(zone), bool(north))
            lat, lon = utm.from_utm(float(x), float(y))
            heading = math.remainder(0.5 * math.pi - float(yaw), 2.0 * math.pi)  # ENU yaw -> clockwise from north
            out.append((POSE_FIX_TOPIC, self._location(t, lat, lon, None, p.get("sigma_x_m"), p.get("sigma_y_m"),
                                                       FUSED_COLOR, heading)))
        mo = self.frames.map_odom(p)
        if mo is not None:
            out.append((TF_TOPIC, {"transforms": [_transform(t, self.map_frame, self.odom_frame, *mo)]}))
        return out


def _dumps(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


class RecordingViews:
    """The ``views`` of `recording.Recorder`: ``(key, payload) -> [(topic, schema name, schema, data)]``."""

    def __init__(self, cfg: GatewayConfig) -> None:
        self.views = FoxgloveViews(cfg)
        self.keys = FoxgloveViews.KEYS
        self._schemas = {name: schema_bytes(name) for name in SCHEMAS}

    def __call__(self, key: str, payload: dict[str, Any]) -> list[tuple[str, str, bytes, bytes]]:
        out = []
        for topic, msg in self.views.convert(key, payload):
            name = CHANNELS[topic]
            try:
                out.append((topic, name, self._schemas[name], _dumps(msg)))
            except ValueError:  # a NaN somewhere: leave the message out
                continue
        return out


def parse_listen(listen: str) -> tuple[str, int]:
    """``"host:port"`` -> (host, port)."""
    host, _, port = listen.rpartition(":")
    return host.strip("[]"), int(port)


class FoxgloveServer:
    """The live Foxglove WebSocket server (foxglove-sdk) of the daemon: one JSON channel per output key (topic =
    the key, the recording's JSON schema) and the Foxglove channels of `FoxgloveViews`.

    ``put(key, text, payload)`` logs the already-encoded JSON to the key's channel and the Foxglove messages to
    theirs, each only when a client subscribed. Thread-safe as far as the views' odometry memory goes (a deque)."""

    def __init__(self, cfg: GatewayConfig, listen: str | None = None) -> None:
        import foxglove

        host, port = parse_listen(listen or cfg.foxglove.listen)
        self.ctx = foxglove.Context()
        self.views = FoxgloveViews(cfg)
        self.channels: dict[str, Any] = {}
        for key in TELEMETRY_KEYS:
            schema = foxglove.Schema(name=key.replace("/", "_"), encoding="jsonschema",
                                     data=json.dumps(json_schema(key)).encode())
            self.channels[key] = foxglove.Channel(key, schema=schema, message_encoding="json", context=self.ctx)
        self.view_channels: dict[str, Any] = {}
        for topic, name in CHANNELS.items():
            schema = foxglove.Schema(name=name, encoding="jsonschema", data=schema_bytes(name))
            self.view_channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                         context=self.ctx)
        self.server = foxglove.start_server(name="inertial-gateway", host=host, port=port, context=self.ctx)
        self.host = host
        self.messages = 0
        self.errors = 0

    @property
    def port(self) -> int:
        """The port it listens on (the one asked for, or the one chosen for port 0)."""
        return int(self.server.port)

    @property
    def address(self) -> str:
        """``ws://host:port``: what Foxglove's "Open connection" takes."""
        return f"ws://{self.host}:{self.port}"

    def put(self, key: str, text: bytes, payload: dict[str, Any]) -> None:
        """Log one output (its JSON ``text``) and its Foxglove messages; never raises."""
        try:
            t = payload.get("t")
            ns = None if t is None else round(float(t) * 1e9)
            ch = self.channels.get(key)
            if ch is not None and ch.has_sinks():
                ch.log(text, log_time=ns)
                self.messages += 1
            if key not in FoxgloveViews.KEYS:
                return
            if not any(c.has_sinks() for c in self.view_channels.values()):
                self.views.track(key, payload)
                return
            for topic, msg in self.views.convert(key, payload):
                vc = self.view_channels[topic]
                if vc.has_sinks():
                    vc.log(_dumps(msg), log_time=ns)
                    self.messages += 1
        except Exception as exc:  # noqa: BLE001 - a viewer must never stop the data path
            self.errors += 1
            if self.errors <= 10:
                log.warning("Foxglove log failed", extra={"key": key, "error": repr(exc)})

    def stats(self) -> dict[str, Any]:
        """Messages logged to subscribed channels, errors."""
        return {"address": self.address, "messages": self.messages, "errors": self.errors}

    def close(self) -> None:
        """Stop the server (clients are disconnected)."""
        self.server.stop()
