"""A typed Python client of the gateway's Zenoh outputs.

    from inertial_gateway.client import GatewayClient

    with GatewayClient(connect="tcp/car:7447", prefix="vehicle/car") as c:
        print(c.alive(), c.state())
        for msg in c.subscribe("wheels/left/speed", count=100):
            print(msg.t, msg.speed_m_s)

Messages are frozen dataclasses (`WheelSpeed`, `Odometry`, `Pose`, `GpsFix`, `HeadingMsg`, `Diagnostics`) parsed
from the JSON payloads described in docs/zenoh-payloads.md; each carries its ``key`` (the suffix under the prefix)
and, in ``extra``, any field the daemon sends that this client does not know. `parse_payload` and `json_schema` are
also used by the recorder and by ``inertial-gateway echo``.

Zenoh is imported only when a client is created, so the message types can be used without it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
import types
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Self, Union, get_args, get_origin, get_type_hints

log = logging.getLogger("inertial_gateway.client")

ALIVE_KEY = "alive"
STATE_KEY = "state"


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
class Diagnostics:
    """``diagnostics``: free-form counters; ``data`` is the whole payload."""

    t: float | None = None
    data: dict[str, Any] = field(default_factory=dict)
    key: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


Message = WheelSpeed | Odometry | Pose | GpsFix | HeadingMsg | Diagnostics

MESSAGE_TYPES: dict[str, type] = {
    "wheels/left/speed": WheelSpeed,
    "wheels/right/speed": WheelSpeed,
    "odometry": Odometry,
    "pose": Pose,
    "gps": GpsFix,
    "heading": HeadingMsg,
    "diagnostics": Diagnostics,
}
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


def make_zenoh_config(
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    mode: str = "peer",
    multicast_scouting: bool | None = None,
    config_file: str | None = None,
) -> Any:
    """A `zenoh.Config` for a client session. Multicast scouting defaults to on only when no endpoint is given."""
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    connect_list = [connect] if isinstance(connect, str) else list(connect or [])
    listen_list = [listen] if isinstance(listen, str) else list(listen or [])
    if connect_list:
        conf.insert_json5("connect/endpoints", json.dumps(connect_list))
    if listen_list or (connect_list and mode == "peer"):
        conf.insert_json5("listen/endpoints", json.dumps(listen_list))
    if multicast_scouting is None:
        multicast_scouting = not connect_list and not listen_list
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    return conf


class Subscription:
    """An open subscription; iterate it for messages (blocks), or use `get(timeout)`. Close it when done."""

    def __init__(self, client: GatewayClient, key: str, raw: bool = False) -> None:
        self._client = client
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=100_000)
        self._raw = raw
        self.dropped = 0
        self.errors = 0
        self.key_expr = client.key(key)
        self._sub = client.session.declare_subscriber(self.key_expr, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            self._queue.put_nowait((str(sample.key_expr), bytes(sample.payload.to_bytes())))
        except queue.Full:
            self.dropped += 1

    def get(self, timeout: float | None = None) -> Message | tuple[str, Any] | None:
        """The next message, or None after ``timeout`` seconds without one. Payloads that do not parse are
        counted in ``errors`` and skipped (with ``raw=True`` every payload is returned as (key, JSON value))."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                # short waits so that Ctrl-C is seen while blocked
                full_key, data = self._queue.get(timeout=0.1 if left is None else min(0.1, left))
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                continue
            suffix = self._client.suffix(full_key)
            if self._raw:
                try:
                    return suffix, json.loads(data)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    return suffix, data.decode("utf-8", errors="replace")
            try:
                return parse_payload(suffix, data)
            except PayloadError:
                self.errors += 1

    def __iter__(self) -> Iterator[Any]:
        while True:
            msg = self.get()
            if msg is not None:
                yield msg

    def close(self) -> None:
        """Undeclare the subscriber (errors ignored: the session may be closed already); queued messages stay."""
        try:
            self._sub.undeclare()
        except Exception as exc:  # noqa: BLE001 - the session may already be closed; nothing left to do
            log.debug("undeclare failed: %s", exc)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class GatewayClient:
    """A Zenoh session bound to one gateway's key prefix.

    ``connect``: endpoint(s) of the gateway (e.g. ``tcp/car:7447``); without it the session discovers peers by
    multicast scouting. ``mode`` is a Zenoh mode ("peer" keeps retrying the connection, "client" fails at once if
    the gateway is not reachable). ``session`` reuses an open `zenoh.Session` instead (not closed by `close`).
    """

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        prefix: str = "vehicle/car",
        mode: str = "peer",
        listen: str | Sequence[str] | None = None,
        multicast_scouting: bool | None = None,
        config_file: str | None = None,
        session: Any = None,
    ) -> None:
        self.prefix = prefix.strip("/")
        self._own = session is None
        if session is None:
            import zenoh

            session = zenoh.open(make_zenoh_config(connect, listen, mode, multicast_scouting, config_file))
        self.session = session
        self._subs: list[Subscription] = []
        self._lock = threading.Lock()

    def key(self, suffix: str) -> str:
        """Full key expression of a suffix (``**`` for everything under the prefix)."""
        return f"{self.prefix}/{suffix.strip('/') or '**'}"

    def suffix(self, full_key: str) -> str:
        """``full_key`` without ``<prefix>/``; a key outside the prefix is returned unchanged."""
        return full_key[len(self.prefix) + 1 :] if full_key.startswith(self.prefix + "/") else full_key

    def open_subscription(self, key: str = "**", raw: bool = False) -> Subscription:
        """Declare a subscriber now (messages queue up from this moment); see `Subscription`."""
        sub = Subscription(self, key, raw=raw)
        with self._lock:
            self._subs.append(sub)
        return sub

    def subscribe(
        self,
        key: str = "**",
        count: int | None = None,
        duration: float | None = None,
        timeout: float | None = None,
        raw: bool = False,
    ) -> Iterator[Any]:
        """Yield messages on ``<prefix>/<key>`` (wildcards allowed) as they arrive.

        Stops after ``count`` messages, after ``duration`` seconds, or when no message came for ``timeout``
        seconds; otherwise runs until the caller breaks out. The subscriber is undeclared when the iterator ends.
        """
        sub = self.open_subscription(key, raw=raw)
        try:
            n = 0
            end = None if duration is None else time.monotonic() + duration
            while count is None or n < count:
                wait = timeout
                if end is not None:
                    left = end - time.monotonic()
                    if left <= 0:
                        return
                    wait = left if wait is None else min(wait, left)
                msg = sub.get(wait)
                if msg is None:
                    if end is not None and time.monotonic() < end and (timeout is None):
                        continue
                    return
                n += 1
                yield msg
        finally:
            sub.close()

    def on(self, key: str, callback: Callable[[Message], None]) -> Any:
        """Call ``callback(message)`` from Zenoh's thread for every parsed message; returns the subscriber
        (undeclare it, or close the client, to stop)."""

        def handler(sample: Any) -> None:
            try:
                msg = parse_payload(self.suffix(str(sample.key_expr)), bytes(sample.payload.to_bytes()))
            except PayloadError:
                return
            callback(msg)

        return self.session.declare_subscriber(self.key(key), handler)

    def state(self, keys: Sequence[str] | None = None, timeout: float = 2.0) -> dict[str, Message] | None:
        """Latest payload of every key from the ``<prefix>/state`` queryable, parsed; None if nobody answered."""
        selector = self.key(STATE_KEY)
        if keys:
            selector += "?keys=" + ",".join(keys)
        for reply in self.session.get(selector, timeout=timeout):
            ok = reply.ok
            if ok is None:
                continue
            try:
                body = json.loads(bytes(ok.payload.to_bytes()))
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            latest = body.get("keys", {}) if isinstance(body, dict) else {}
            out: dict[str, Message] = {}
            for suffix, payload in latest.items():
                try:
                    out[suffix] = parse_payload(suffix, payload)
                except PayloadError:
                    continue
            return out
        return None

    def alive(self, timeout: float = 1.0) -> bool:
        """True if the gateway's liveliness token ``<prefix>/alive`` is present."""
        for reply in self.session.liveliness().get(self.key(ALIVE_KEY), timeout=timeout):
            if reply.ok is not None:
                return True
        return False

    def watch_alive(self, callback: Callable[[bool], None]) -> Any:
        """Call ``callback(True/False)`` when the gateway appears / disappears (current state reported first);
        returns the liveliness subscriber."""
        import zenoh

        def handler(sample: Any) -> None:
            callback(sample.kind == zenoh.SampleKind.PUT)

        return self.session.liveliness().declare_subscriber(self.key(ALIVE_KEY), handler, history=True)

    def close(self) -> None:
        """Undeclare subscriptions and close the session (if this client opened it)."""
        with self._lock:
            subs, self._subs = self._subs, []
        for sub in subs:
            sub.close()
        if self._own:
            self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
