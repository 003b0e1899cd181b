"""A typed Python client of the gateway's Zenoh outputs.

    from inertial_gateway.client import GatewayClient

    with GatewayClient(connect="tcp/car:7447", prefix="vehicle/car") as c:
        print(c.alive(), c.state())
        for msg in c.subscribe("wheels/left/speed", count=100):
            print(msg.t, msg.speed_m_s)

Messages are the frozen dataclasses of `messages` (`WheelSpeed`, `Odometry`, `Pose`, `GpsFix`, `HeadingMsg`,
`Diagnostics`), re-exported here, parsed from the JSON payloads described in docs/zenoh-payloads.md.

Over mutual TLS (docs/security.md), with the files `inertial-gateway certs init` made:

    from inertial_gateway.client import GatewayClient, TlsFiles

    tls = TlsFiles(ca="pki/ca.pem", cert="pki/viewer.pem", key="pki/viewer.key")
    with GatewayClient(connect="tls/car.local:7447", prefix="vehicle/car", tls=tls) as c:
        print(c.state())

Zenoh is imported only when a client is created, so the message types can be used without it.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Self

from .messages import (
    ALIVE_KEY,
    MESSAGE_TYPES,
    STATE_KEY,
    Diagnostics,
    GpsFix,
    HeadingMsg,
    Message,
    Odometry,
    PayloadError,
    Pose,
    WheelSpeed,
    json_schema,
    parse_payload,
    to_payload,
)
from .security import TlsFiles

__all__ = [
    "MESSAGE_TYPES",
    "Diagnostics",
    "GatewayClient",
    "GpsFix",
    "HeadingMsg",
    "Message",
    "Odometry",
    "PayloadError",
    "Pose",
    "Subscription",
    "TlsFiles",
    "WheelSpeed",
    "json_schema",
    "make_zenoh_config",
    "parse_payload",
    "to_payload",
]

log = logging.getLogger("inertial_gateway.client")


def make_zenoh_config(
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    mode: str = "peer",
    multicast_scouting: bool | None = None,
    config_file: str | None = None,
    tls: TlsFiles | None = None,
) -> Any:
    """A `zenoh.Config` for a client session (`zenoh_io.zenoh_config`). Multicast scouting defaults to on only when
    no endpoint is given; a peer that connects listens nowhere unless ``listen`` is given. ``tls``: the CA that
    verifies the gateway and this client's certificate and key (mTLS; with ``cert``/``key`` empty, the gateway is
    verified but no certificate is presented); a ``tls/`` listen endpoint uses the same certificate."""
    from .zenoh_io import zenoh_config

    connect_list = [connect] if isinstance(connect, str) else list(connect or [])
    listen_list = [listen] if isinstance(listen, str) else list(listen or [])
    if multicast_scouting is None:
        multicast_scouting = not connect_list and not listen_list
    return zenoh_config(
        mode=mode,
        connect=connect_list or None,
        listen=listen_list if listen_list or (connect_list and mode == "peer") else None,
        multicast_scouting=bool(multicast_scouting),
        config_file=config_file,
        tls=tls,
        tls_listen=tls is not None and any(e.startswith(("tls/", "quic/")) for e in listen_list),
    )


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
    the gateway is not reachable). ``tls``: `TlsFiles` for a ``tls/`` endpoint (the CA, this client's certificate
    and key). ``session`` reuses an open `zenoh.Session` instead (not closed by `close`).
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
        tls: TlsFiles | None = None,
    ) -> None:
        self.prefix = prefix.strip("/")
        self._own = session is None
        if session is None:
            import zenoh

            session = zenoh.open(make_zenoh_config(connect, listen, mode, multicast_scouting, config_file, tls))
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
