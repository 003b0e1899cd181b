"""The daemon's Zenoh side: session from the gateway config, JSON publishers, liveliness token, state queryable.

Key space (docs/zenoh.md): under ``<prefix>`` (default ``vehicle/<name>``) the telemetry keys
``wheels/left/speed``, ``wheels/right/speed``, ``odometry``, ``pose``, ``gps``, ``heading``, ``diagnostics``;
the liveliness token ``<prefix>/alive`` while the daemon runs; the queryable ``<prefix>/state`` that answers the
latest payload of every key. Payloads are JSON (``Encoding.APPLICATION_JSON``), one message per output sample.

Telemetry publishers use ``CongestionControl.DROP``: a slow or absent subscriber loses messages instead of
blocking the pipeline. Zenoh waits ``wait_before_drop`` before dropping into a full queue (1 ms by default); the
daemon lowers it to ``[zenoh] drop_wait_us`` so that a stuck subscriber costs the pipeline almost nothing.

Security (docs/security.md): with ``[zenoh.tls]`` the session uses Zenoh's TLS link (mTLS by default) and, with
``[zenoh.access]`` (on by default with TLS), Zenoh's access-control interceptor: default deny, the listed
certificate common names may read (``readers``) or also write (``writers``) under the prefix. Without TLS the
daemon listens on loopback only unless ``allow_insecure``; a secure daemon in peer mode never connects by itself
to the peers it discovers (Zenoh's multicast and gossip autoconnect off).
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
from .security import TlsFiles, gateway_acl, insecure_endpoints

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
    tls: TlsFiles | None = None,
    tls_listen: bool = False,
    mtls: bool = True,
    access_control: dict[str, Any] | None = None,
    protocols: Sequence[str] | None = None,
    autoconnect: bool | None = None,
) -> zenoh.Config:
    """The one builder of `zenoh.Config`s (the daemon's, a client's): ``config_file`` (Zenoh JSON5) or the defaults
    as the base, then each setting that is not None inserted over it.

    ``tls``: the CA that verifies the other side, and this side's certificate and key (presented when connecting,
    with ``mtls``; also the listening certificate with ``tls_listen``, where ``mtls`` makes the listener demand
    client certificates). ``access_control``: a Zenoh ``access_control`` block. ``protocols``: the only link
    protocols accepted and opened. ``autoconnect=False``: a peer does not connect to peers it discovers."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()

    def put(key: str, value: Any) -> None:
        conf.insert_json5(key, json.dumps(value))

    if mode is not None:
        put("mode", mode)
    if listen is not None:
        put("listen/endpoints", list(listen))
    if connect is not None:
        put("connect/endpoints", list(connect))
    if multicast_scouting is not None:
        put("scouting/multicast/enabled", multicast_scouting)
    if drop_wait_us is not None:
        put("transport/link/tx/queue/congestion_control/drop/wait_before_drop", drop_wait_us)
    if tls is not None:
        put("transport/link/tls/root_ca_certificate", tls.ca)
        if tls.cert and tls.key:
            put("transport/link/tls/connect_certificate", tls.cert)
            put("transport/link/tls/connect_private_key", tls.key)
            if tls_listen:
                put("transport/link/tls/listen_certificate", tls.cert)
                put("transport/link/tls/listen_private_key", tls.key)
        put("transport/link/tls/enable_mtls", bool(mtls and tls.cert and tls.key))
        # a link closes when the other side's certificate expires (a listener needs mTLS to know it)
        put("transport/link/tls/close_link_on_expiration", True)
    if protocols is not None:
        put("transport/link/protocols", sorted(set(protocols)))
    if autoconnect is False:
        put("scouting/multicast/autoconnect", {"router": [], "peer": []})
        put("scouting/gossip/autoconnect", {"router": [], "peer": []})
    if access_control is not None:
        put("access_control", access_control)
    return conf


def _protocols(endpoints: Sequence[str]) -> set[str]:
    return {e.split("/", 1)[0] for e in endpoints}


def build_zenoh_config(zc: ZenohConfig, prefix: str | None = None) -> zenoh.Config:
    """The daemon's `zenoh.Config` from the ``[zenoh]`` section (``prefix``: the key prefix, for access control;
    default ``[zenoh] prefix``).

    Without ``config_file`` every key is applied. With a Zenoh JSON5 ``config_file``, the file is the base and the
    gateway keys override it only where they differ from their defaults (so a file that sets its own listen
    endpoints is not overridden by the default ``tcp/127.0.0.1:7447``). A client does not listen: listen endpoints
    go to a client only when given explicitly. ``[zenoh.tls]`` and ``[zenoh.access]`` always apply: TLS on the
    listen and connect side, only the endpoints' protocols (and tls) accepted, and the access-control block of
    `security.gateway_acl`. A secure daemon (``allow_insecure`` false) in peer mode does not autoconnect.
    """

    def wanted(name: str) -> bool:
        return not zc.config_file or bool(getattr(zc, name) != getattr(_DEFAULTS, name))

    listen = zc.listen if wanted("listen") and (zc.mode != "client" or zc.listen != _DEFAULTS.listen) else None
    tls = TlsFiles(zc.tls.ca, zc.tls.cert, zc.tls.key) if zc.tls.enabled else None
    acl = None
    if zc.tls.enabled and zc.access.enabled:
        key_prefix = (prefix if prefix is not None else zc.prefix).strip("/")
        if not key_prefix:
            raise ValueError("access control needs the key prefix: pass prefix= or set [zenoh] prefix")
        acl = gateway_acl(key_prefix, zc.access.readers, zc.access.writers)
    protocols = None
    if tls is not None:
        protocols = {"tls"} | _protocols(listen or ()) | _protocols(zc.connect)
    return zenoh_config(
        mode=zc.mode if wanted("mode") else None,
        listen=listen,
        connect=zc.connect if wanted("connect") else None,
        multicast_scouting=zc.multicast_scouting if wanted("multicast_scouting") else None,
        drop_wait_us=zc.drop_wait_us if wanted("drop_wait_us") else None,
        config_file=zc.config_file,
        tls=tls,
        tls_listen=True,
        mtls=zc.tls.client_auth if zc.tls.enabled else True,
        access_control=acl,
        protocols=sorted(protocols) if protocols is not None else None,
        autoconnect=False if zc.mode == "peer" and not zc.allow_insecure and not zc.config_file else None,
    )


def security_warnings(zc: ZenohConfig, conf: zenoh.Config | None = None) -> list[str]:
    """What the daemon warns about at each start: plain endpoints another machine can reach (allowed by
    ``allow_insecure``, or set by a ``config_file`` the loader does not check), plain connections off loopback,
    TLS without access control, access control without readers."""
    out = []
    listen = list(zc.listen)
    if conf is not None and zc.config_file:
        try:
            raw = json.loads(conf.get_json("listen/endpoints"))
        except (zenoh.ZError, ValueError):
            raw = []
        if isinstance(raw, dict):  # per mode: {router: [...], peer: [...]}
            raw = raw.get(zc.mode, [])
        listen = [e for e in raw if isinstance(e, str)] if isinstance(raw, list) else []
    open_plain = insecure_endpoints(listen)
    if open_plain:
        out.append(f"listening without TLS on {', '.join(open_plain)}: anyone on that network can read every "
                   "output and publish fake ones ([zenoh] allow_insecure" + (" or config_file" if zc.config_file
                                                                             else "") + ")")
    plain_out = insecure_endpoints(zc.connect)
    if plain_out:
        out.append(f"connecting without TLS to {', '.join(plain_out)}: the link is neither encrypted nor "
                   "authenticated")
    if zc.tls.enabled and not zc.access.enabled:
        out.append("TLS without access control ([zenoh.access] enabled = false): every holder of a certificate "
                   "from the CA may read and publish everything")
    elif zc.tls.enabled and not (zc.access.readers or zc.access.writers):
        out.append("access control lists no readers ([zenoh.access] readers): no remote peer receives anything")
    return out


class ZenohOutput:
    """Publishes the daemon's outputs under one prefix and answers ``<prefix>/state``.

    ``put(suffix, payload)`` serialises once, publishes on a publisher declared for that key (DROP congestion
    control, JSON encoding) and keeps the payload as the latest of its key for the state queryable.
    """

    def __init__(self, zc: ZenohConfig, prefix: str, session: zenoh.Session | None = None) -> None:
        self.prefix = prefix.rstrip("/")
        self._own_session = session is None
        if session is None:
            conf = build_zenoh_config(zc, self.prefix)
            for text in security_warnings(zc, conf):
                log.warning(text)
            session = zenoh.open(conf)
        self.session = session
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
