"""What the gateway publishes: the key space, the payload dataclasses and schemas, the one JSON encoder.

Keys (docs/zenoh.md) are suffixes under the prefix ``vehicle/<name>``: `TELEMETRY_KEYS` (one message per output
sample), the liveliness token `ALIVE_KEY` and the queryable `STATE_KEY`. A recording (`recording.mcap`) keeps the
same keys as its output channels, beside the raw input channels `RAW_WHEELS`, `RAW_GPS` and `RAW_TICK`.

Messages are frozen dataclasses (`WheelSpeed`, `Odometry`, `Pose`, `GpsFix`, `HeadingMsg`, `Diagnostics`) parsed
from the JSON payloads described in docs/zenoh-payloads.md; each carries its ``key`` and, in ``extra``, any field the
daemon sends that this module does not know. `dumps_payload` is the one serialisation of payloads, for Zenoh and the
recording alike. Pure: no Zenoh, no I/O.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
from dataclasses import dataclass, field
from typing import Any, Union, get_args, get_origin, get_type_hints

ALIVE_KEY = "alive"  # liveliness token <prefix>/alive while the daemon runs
STATE_KEY = "state"  # queryable <prefix>/state: the latest payload of every key

# raw input channels of a recording: the serial bytes of the [serial.wheels] and [serial.gps] ports as read, and an
# empty message at every GatewayCore.tick
RAW_WHEELS = "raw/wheels"
RAW_GPS = "raw/gps"
RAW_TICK = "raw/tick"


@dataclass(frozen=True)
class WheelSpeed:
    """``wheels/<left|right>/speed``: one estimated wheel speed sample (paper section III)."""

    t: float
    wheel: str | None = None
    omega_rad_s: float | None = None
    bias_rad_s: float | None = None
    speed_m_s: float | None = None
    lost_packets: int | None = None  # radio packets lost since the previous message of this wheel
    t_host: float | None = None  # arrival of the serial bytes that produced it
    seq: int | None = None  # per-key counter from 0 at daemon start: gaps show lost messages
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Odometry:
    """``odometry``: dead reckoning (paper eq. 16) in UTM metres, ENU yaw."""

    t: float
    x_m: float | None = None
    y_m: float | None = None
    yaw_enu: float | None = None
    v_m_s: float | None = None
    yaw_rate_rad_s: float | None = None
    s_left_m: float | None = None
    s_right_m: float | None = None
    frame: str | None = None  # "local" until anchored at the first fix and heading, then "utm"
    t_host: float | None = None  # arrival of the serial bytes that produced it
    seq: int | None = None  # per-key counter from 0 at daemon start: gaps show lost messages
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Pose:
    """``pose``: fused pose (factor graph, paper section IV) with its standard deviations."""

    t: float
    x_m: float | None = None
    y_m: float | None = None
    yaw_enu: float | None = None
    sigma_x_m: float | None = None
    sigma_y_m: float | None = None
    sigma_yaw_rad: float | None = None
    source: str | None = None  # "gps" (a fused fix) or "odometry" (propagated between fixes)
    zone: int | None = None
    north: bool | None = None
    t_host: float | None = None  # arrival of the serial bytes that produced it
    seq: int | None = None  # per-key counter from 0 at daemon start: gaps show lost messages
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class GpsFix:
    """``gps``: one receiver fix, also projected to the session's UTM zone."""

    t: float
    t_utc_s: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    east_m: float | None = None
    north_m: float | None = None
    zone: int | None = None
    north: bool | None = None
    fix_quality: int | None = None
    num_sv: int | None = None
    hdop: float | None = None
    speed_m_s: float | None = None
    course_deg: float | None = None
    source: str | None = None  # sentence: GGA, RMC, VNINS, VNGPS
    t_host: float | None = None  # arrival of the serial bytes that produced it
    seq: int | None = None  # per-key counter from 0 at daemon start: gaps show lost messages
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class HeadingMsg:
    """``heading``: a compass / INS heading as ENU yaw."""

    t: float
    yaw_enu: float | None = None
    source: str | None = None
    t_utc_s: float | None = None
    t_host: float | None = None  # arrival of the serial bytes that produced it
    seq: int | None = None  # per-key counter from 0 at daemon start: gaps show lost messages
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CalibrationMsg:
    """``calibration``: the vehicle's self-calibration (docs/calibration.md): each estimate with its 1-sigma, as
    kept in the calibration file plus what this run has found; ``applied`` lists those in use (comma-separated)."""

    t: float
    radius_scale: float | None = None
    radius_scale_sigma: float | None = None
    relative_scale: float | None = None
    relative_scale_sigma: float | None = None
    track_width_m: float | None = None
    track_width_m_sigma: float | None = None
    compass_offset_deg: float | None = None
    compass_offset_deg_sigma: float | None = None
    yaw_rate_offset_rad_s: float | None = None
    yaw_rate_offset_rad_s_sigma: float | None = None
    applied: str | None = None
    distance_m: float | None = None  # driven under calibration, earlier runs included
    t_host: float | None = None
    seq: int | None = None  # per-key counter from 0 at daemon start: gaps show lost messages
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Diagnostics:
    """``diagnostics``: free-form counters; ``data`` is the whole payload."""

    t: float | None = None
    data: dict[str, Any] = field(default_factory=dict)
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


Message = WheelSpeed | Odometry | Pose | GpsFix | HeadingMsg | CalibrationMsg | Diagnostics

MESSAGE_TYPES: dict[str, type] = {
    "wheels/left/speed": WheelSpeed,
    "wheels/right/speed": WheelSpeed,
    "odometry": Odometry,
    "pose": Pose,
    "gps": GpsFix,
    "heading": HeadingMsg,
    "calibration": CalibrationMsg,
    "diagnostics": Diagnostics,
}
TELEMETRY_KEYS = tuple(MESSAGE_TYPES)  # every output key, in the order docs/zenoh.md lists them
_META = ("key", "extra")


class PayloadError(ValueError):
    """A payload is not a JSON object or a known field has the wrong type."""


def _field_types(cls: type) -> dict[str, Any]:
    hints = get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.name not in _META}


def _base_types(tp: Any) -> tuple[type, ...]:
    if get_origin(tp) in (Union, types.UnionType):
        return tuple(t for t in get_args(tp) if t is not type(None))
    return (get_origin(tp) or tp,)


def _coerce(name: str, value: Any, tp: Any) -> Any:
    if value is None:
        return None
    kinds = _base_types(tp)
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    if bool in kinds:
        ok = isinstance(value, bool)
    elif int in kinds:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        ok = is_number and isinstance(value, int)
    elif float in kinds:
        if is_number:
            return float(value)
        ok = False
    elif str in kinds:
        ok = isinstance(value, str)
    else:
        ok = dict in kinds and isinstance(value, dict)
    if ok:
        return value
    raise PayloadError(f"field {name!r}: expected {tp}, got {value!r}")


def parse_payload(key: str, payload: dict[str, Any] | bytes | str) -> Message:
    """Turn one payload of ``key`` (suffix under the prefix) into its dataclass; unknown fields go to ``extra``.

    Raises `PayloadError` on a payload that is not a JSON object or has a known field of the wrong type.
    """
    if isinstance(payload, bytes | bytearray | memoryview):
        payload = bytes(payload).decode("utf-8", errors="replace")
    if isinstance(payload, str):
        try:
            payload = json.loads(payload)
        except json.JSONDecodeError as exc:
            raise PayloadError(f"{key}: not JSON: {exc}") from None
    if not isinstance(payload, dict):
        raise PayloadError(f"{key}: payload must be a JSON object, got {type(payload).__name__}")
    cls = MESSAGE_TYPES.get(key)
    if cls is None:
        raise PayloadError(f"unknown key {key!r} (known: {', '.join(MESSAGE_TYPES)})")
    if cls is Diagnostics:
        t = payload.get("t")
        return Diagnostics(t=_coerce("t", t, float | None), data=dict(payload), key=key)
    types = _field_types(cls)
    values: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    for name, value in payload.items():
        if name in types:
            values[name] = _coerce(name, value, types[name])
        else:
            extra[name] = value
    if values.get("t") is None:
        raise PayloadError(f"{key}: payload without a time 't'")
    return cls(**values, key=key, extra=extra)  # type: ignore[no-any-return]


def to_payload(msg: Message) -> dict[str, Any]:
    """The JSON payload of a message (inverse of `parse_payload`)."""
    if isinstance(msg, Diagnostics):
        return dict(msg.data)
    out = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg) if f.name not in _META}
    out.update(msg.extra)
    return out


def json_schema(key: str) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a key's payload, for MCAP channels (Foxglove reads it)."""
    cls = MESSAGE_TYPES.get(key)
    title = key.replace("/", "_")
    if cls is None or cls is Diagnostics:
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "type": "object",
            "properties": {"t": {"type": "number", "description": "host time, POSIX seconds"}},
        }
    json_types = {bool: "boolean", int: "integer", float: "number", str: "string", dict: "object"}
    props: dict[str, Any] = {}
    for name, tp in _field_types(cls).items():
        kinds = [json_types[k] for k in _base_types(tp) if k in json_types]
        nullable = type(None) in get_args(tp)
        props[name] = {"type": kinds + ["null"] if nullable else (kinds[0] if len(kinds) == 1 else kinds)}
    props["t"]["description"] = "host time, POSIX seconds"
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": (cls.__doc__ or "").strip().splitlines()[0],
        "type": "object",
        "properties": props,
        "required": ["t"],
    }


# ---------------------------------------------------------------------------------------------------- JSON


def finite_float(x: Any) -> float | None:
    """A JSON-safe float of a number (numpy scalars too): NaN, infinities and None become None (JSON has no NaN)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def json_safe(obj: Any) -> Any:
    """Recursively convert numpy scalars/arrays, tuples and non-finite floats into plain JSON values."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return json_safe(obj.tolist())
    if isinstance(obj, float):
        return finite_float(obj)
    return obj


def dumps_payload(payload: dict[str, Any]) -> bytes:
    """The one JSON serialisation of output payloads (compact UTF-8), for Zenoh and the recording alike. Payloads
    are JSON-safe by contract; one that is not (NaN, numpy values) is passed through `json_safe` first."""
    try:
        text = json.dumps(payload, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError):
        text = json.dumps(json_safe(payload), separators=(",", ":"), allow_nan=False)
    return text.encode()


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays, tuples and sets."""
    if hasattr(o, "item") and callable(o.item) and getattr(o, "ndim", 1) == 0:
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, tuple | set):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
