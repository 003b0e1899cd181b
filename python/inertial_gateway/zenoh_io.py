"""The daemon's Zenoh side: session from the gateway config, JSON publishers, liveliness token, state queryable.

Key space (docs/zenoh.md): under ``<prefix>`` (default ``vehicle/<name>``) the telemetry keys
``wheels/left/speed``, ``wheels/right/speed``, ``odometry``, ``pose``, ``gps``, ``heading``, ``diagnostics``;
the liveliness token ``<prefix>/alive`` while the daemon runs; the queryable ``<prefix>/state`` that answers the
latest payload of every key. Payloads are JSON (``Encoding.APPLICATION_JSON``), one message per output sample.

Telemetry publishers use ``CongestionControl.DROP``: a slow or absent subscriber loses messages instead of
blocking the pipeline. Zenoh waits ``wait_before_drop`` before dropping into a full queue (1 ms by default); the
daemon lowers it to ``[zenoh] drop_wait_us`` so that a stuck subscriber costs the pipeline almost nothing.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from .config import ZenohConfig
from .messages import ALIVE_KEY, STATE_KEY, TELEMETRY_KEYS, dumps_payload

log = logging.getLogger("inertial_gateway.zenoh")


_DEFAULTS = ZenohConfig()


def zenoh_config(
    *,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    multicast_scouting: bool | None = None,
    drop_wait_us: int | None = None,
    config_file: str | None = None,
) -> zenoh.Config:
    """The one builder of `zenoh.Config`s (the daemon's, a client's): ``config_file`` (Zenoh JSON5) or the defaults
    as the base, then each setting that is not None inserted over it."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if multicast_scouting is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if drop_wait_us is not None:
        conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(drop_wait_us))
    return conf


def build_zenoh_config(zc: ZenohConfig) -> zenoh.Config:
    """The daemon's `zenoh.Config` from the ``[zenoh]`` section.

    Without ``config_file`` every key is applied. With a Zenoh JSON5 ``config_file``, the file is the base and the
    gateway keys override it only where they differ from their defaults (so a file that sets its own listen
    endpoints is not overridden by the default ``tcp/0.0.0.0:7447``). A client does not listen: listen endpoints
    go to a client only when given explicitly.
    """

    def wanted(name: str) -> bool:
        return not zc.config_file or bool(getattr(zc, name) != getattr(_DEFAULTS, name))

    return zenoh_config(
        mode=zc.mode if wanted("mode") else None,
        listen=zc.listen if wanted("listen") and (zc.mode != "client" or zc.listen != _DEFAULTS.listen) else None,
        connect=zc.connect if wanted("connect") else None,
        multicast_scouting=zc.multicast_scouting if wanted("multicast_scouting") else None,
        drop_wait_us=zc.drop_wait_us if wanted("drop_wait_us") else None,
        config_file=zc.config_file,
    )


class ZenohOutput:
    """Publishes the daemon's outputs under one prefix and answers ``<prefix>/state``.

    ``put(suffix, payload)`` serialises once, publishes on a publisher declared for that key (DROP congestion
    control, JSON encoding) and keeps the payload as the latest of its key for the state queryable.
    """

    def __init__(self, zc: ZenohConfig, prefix: str, session: zenoh.Session | None = None) -> None:
        self.prefix = prefix.rstrip("/")
        self._own_session = session is None
        self.session = session if session is not None else zenoh.open(build_zenoh_config(zc))
        self._express = zc.express
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._latest: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self.puts = 0
        self.put_errors = 0
        self.bytes = 0
        self.queries = 0
        self.put_max_s = 0.0
        self.put_total_s = 0.0
        for suffix in TELEMETRY_KEYS:
            self._publisher(suffix)
        self.token = self.session.liveliness().declare_token(f"{self.prefix}/{ALIVE_KEY}")
        self.queryable = self.session.declare_queryable(f"{self.prefix}/{STATE_KEY}", self._on_query)

    def _publisher(self, suffix: str) -> zenoh.Publisher:
        pub = self._publishers.get(suffix)
        if pub is None:
            pub = self.session.declare_publisher(
                f"{self.prefix}/{suffix}",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                express=self._express,
            )
            self._publishers[suffix] = pub
        return pub

    def put(self, suffix: str, payload: dict[str, Any]) -> None:
        """Publish one payload on ``<prefix>/<suffix>``; never raises (errors are counted and logged)."""
        self.put_json(suffix, dumps_payload(payload), payload)

    def put_json(self, suffix: str, text: bytes, payload: dict[str, Any]) -> None:
        """Publish ``text``, the JSON of ``payload`` (kept as the key's latest for the state queryable)."""
        t0 = time.perf_counter()
        try:
            self._publisher(suffix).put(text)
        except zenoh.ZError as exc:  # the session is closing, or a key is invalid
            self.put_errors += 1
            if self.put_errors <= 10:
                log.warning("zenoh put failed", extra={"key": suffix, "error": str(exc)})
            return
        dt = time.perf_counter() - t0
        with self._lock:  # the two serial threads publish concurrently
            self.put_total_s += dt
            self.put_max_s = max(self.put_max_s, dt)
            self.puts += 1
            self.bytes += len(text)
            self._latest[suffix] = payload

    def latest(self) -> dict[str, dict[str, Any]]:
        """A copy of the latest payload of every key published so far."""
        with self._lock:
            return dict(self._latest)

    def _on_query(self, query: zenoh.Query) -> None:
        """Answer ``<prefix>/state[?keys=gps,pose]`` with ``{"prefix", "keys": {suffix: payload}}``."""
        self.queries += 1
        latest = self.latest()
        wanted = query.parameters.get("keys")
        if wanted:
            names = {k.strip() for k in wanted.split(",")}
            latest = {k: v for k, v in latest.items() if k in names}
        body = dumps_payload({"prefix": self.prefix, "keys": latest})
        try:
            query.reply(f"{self.prefix}/{STATE_KEY}", body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:
            log.warning("state reply failed", extra={"error": str(exc)})

    def stats(self, reset_max: bool = True) -> dict[str, Any]:
        """Publication counters; ``put_max_ms`` is the slowest put since the previous call (a congested link)."""
        out = {
            "puts": self.puts,
            "put_errors": self.put_errors,
            "bytes": self.bytes,
            "queries": self.queries,
            "put_max_ms": self.put_max_s * 1e3,
            "put_mean_us": 1e6 * self.put_total_s / self.puts if self.puts else None,
        }
        if reset_max:
            self.put_max_s = 0.0
        return out

    def close(self) -> None:
        """Undeclare the token (subscribers see it go), the queryable and the publishers; close the session."""
        entities: list[Any] = [self.token, self.queryable, *self._publishers.values()]
        for obj in entities:
            try:
                obj.undeclare()
            except zenoh.ZError:
                pass
        self._publishers.clear()
        if self._own_session:
            self.session.close()
