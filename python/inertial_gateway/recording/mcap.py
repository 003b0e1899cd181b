"""The MCAP recording of everything the gateway reads and publishes: `Recorder` writes it, `RecordingReader` reads it.

File layout (docs/zenoh-payloads.md has the contract with the daemon):

- ``raw/wheels``, ``raw/gps``: the serial bytes exactly as read, one message per read, ``log_time`` = the host time
  in ns of the read; schema-less (schema id 0), message encoding ``application/octet-stream``, channel metadata
  ``format`` (``frames``, ``nmea``, ``vectornav``).
- ``raw/tick``: an empty message at every ``GatewayCore.tick(t_host)`` call, so replay ticks at the same times.
- one channel per output key (topic = the Zenoh key suffix, e.g. ``wheels/left/speed``) with a JSON schema
  (schema encoding ``jsonschema``) and message encoding ``json``: Foxglove Studio opens the file directly.
- a metadata record ``inertial-gateway`` with versions and the gateway configuration (``config_json``).
- with ``views`` (the daemon passes `foxglove.RecordingViews` when ``[foxglove] record``): channels in Foxglove's
  schemas (``foxglove.LocationFix``, ``foxglove.PoseInFrame``, ``foxglove.FrameTransforms``; JSON schema and
  encoding) derived from the outputs, for Foxglove's Map and 3D panels. Their channel metadata ``derived_from``
  names the output key; `RecordingReader` leaves them out (``derived=True`` reads them), so replay and export see
  the same file as before.

Durability: messages go into zstd-compressed chunks, and a chunk is closed, written and flushed to the OS at least
every ``chunk_s`` seconds of host time (a background thread closes a chunk that has messages older than
``chunk_s`` even when nothing new arrives), then fsync'ed. A ``kill -9`` therefore loses at most the open chunk,
about the last ``chunk_s`` seconds; the file then has no summary and no footer, and `read_recording` still reads
every complete chunk and stops quietly at the damage.

Host times survive the round trip exactly: ``log_time`` is the exact nearest nanosecond of the float ``t_host`` and
converting back gives the same float for any real clock reading (t_host >= 2^23 s, where a float's spacing exceeds
1 ns; smaller synthetic times are rounded to 1 ns), so replay feeds the core the very times the daemon did.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple, Self

from ..calibration import Calibration
from ..config import GatewayConfig, parse_gateway
from ..messages import RAW_GPS, RAW_TICK, RAW_WHEELS, dumps_payload, json_default, json_schema

log = logging.getLogger("inertial_gateway.recording")

RAW_ENCODING = "application/octet-stream"
METADATA_NAME = "inertial-gateway"
_NS = 1_000_000_000


def t_to_ns(t_host: float) -> int:
    """POSIX seconds -> integer ns, the exact nearest ns, ties to even (so that `ns_to_t` gives back the same
    float). Integer arithmetic on the float's exact ratio: the same result as ``round(Fraction(t) * 1e9)``."""
    num, den = float(t_host).as_integer_ratio()
    q, r = divmod(num * _NS, den)
    if 2 * r > den or (2 * r == den and q & 1):
        q += 1
    return q


def ns_to_t(ns: int) -> float:
    """Integer ns -> float seconds, correctly rounded."""
    return ns / _NS


def canonical(payload: Any) -> str:
    """Canonical JSON (sorted keys, compact) used to compare replayed outputs with recorded ones."""
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), default=json_default)


# Values in the core's outputs that measure wall-clock time (not a function of the inputs), left out of
# `replay --check` unless --strict: the fusion's update timings inside the diagnostics payload. The core no longer
# records them (`GatewayCore._fusion_diagnostics`); older recordings carry them.
# ---------------------------------------------------------------------------------------------------- config


def config_to_doc(cfg: GatewayConfig) -> dict[str, Any]:
    """The gateway.toml document (tables) of a config, so that `parse_gateway` rebuilds the same config."""

    def table(obj: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is None or dataclasses.is_dataclass(v):
                continue
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    return {
        "vehicle": table(cfg.vehicle),
        "wheels": {"left": table(cfg.vehicle.left), "right": table(cfg.vehicle.right)},
        "filter": table(cfg.filter),
        "serial": {"wheels": table(cfg.wheels_serial), "gps": table(cfg.gps_serial)},
        "zenoh": table(cfg.zenoh),
        "fusion": table(cfg.fusion),
        "record": table(cfg.record),
        "odometry": table(cfg.odometry),
        "ros2": table(cfg.ros2),
        "foxglove": table(cfg.foxglove),
        "logging": {"level": cfg.log_level},
    }


# ---------------------------------------------------------------------------------------------------- writer


class Recorder:
    """Writes one MCAP recording. Thread-safe: the daemon's reader threads may call `raw` concurrently.

    ``raw(channel, t_host, data)`` records serial bytes (channel ``raw/wheels`` or ``raw/gps``; ``wheels`` and
    ``gps`` are accepted too), ``tick(t_host)`` a core tick, ``output(key, t_host, payload)`` a published
    payload. ``config`` (a `GatewayConfig`) is stored in the metadata and gives the raw channels their ``format``.
    ``views`` (optional): an object with ``keys`` (the output keys it maps) that is called ``views(key, payload)``
    for each output of those keys and returns ``[(topic, schema name, JSON schema bytes, JSON message bytes)]``,
    written as derived channels (module docstring).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        chunk_s: float = 1.0,
        config: GatewayConfig | None = None,
        metadata: dict[str, str] | None = None,
        compression: str = "zstd",
        fsync: bool = True,
        views: Any = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        if not chunk_s > 0:
            raise ValueError(f"chunk_s must be positive, got {chunk_s}")
        self.path = Path(path)
        self.chunk_s = float(chunk_s)
        self._fsync = fsync
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        # chunk_size only bounds memory; chunks are closed on time (see _maybe_flush)
        self._writer = Writer(self._fh, chunk_size=16 * 1024 * 1024, compression=comp)
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._views = views
        self._view_keys: frozenset[str] = frozenset(getattr(views, "keys", ())) if views is not None else frozenset()
        self._view_channels: dict[str, int] = {}
        self.view_errors = 0
        self._formats: dict[str, str] = {}
        if config is not None:
            self._formats = {RAW_WHEELS: config.wheels_serial.format, RAW_GPS: config.gps_serial.format}
        self._chunk_t0: float | None = None  # monotonic time of the oldest message in the open chunk
        self.messages = 0
        self.bytes_raw = 0
        self.chunks = 0
        self.fsync_max_s = 0.0
        self._closed = False
        from .. import __version__

        self._writer.start(profile="", library=f"inertial-gateway {__version__}")
        meta = {"version": __version__, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        try:
            from .. import speedcore

            meta["speedcore"] = str(getattr(speedcore, "__version__", ""))
        except ImportError:
            pass
        if config is not None:
            meta["config_json"] = json.dumps(config_to_doc(config), sort_keys=True)
            meta["config_source"] = config.source
        meta.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, meta)
        self._fh.flush()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flusher, name="recorder-flush", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------------------------ channels

    def _raw_channel(self, channel: str) -> int:
        name = channel if channel.startswith("raw/") else f"raw/{channel}"
        cid = self._channels.get(name)
        if cid is None:
            meta = {"format": self._formats[name]} if name in self._formats else {}
            cid = self._writer.register_channel(topic=name, message_encoding=RAW_ENCODING, schema_id=0, metadata=meta)
            self._channels[name] = cid
        return cid

    def _output_channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            schema = json.dumps(json_schema(key)).encode("utf-8")
            sid = self._writer.register_schema(name=key.replace("/", "_"), encoding="jsonschema", data=schema)
            cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid)
            self._channels[key] = cid
        return cid

    def _view_channel(self, topic: str, schema_name: str, schema: bytes, key: str) -> int:
        cid = self._view_channels.get(topic)
        if cid is None:
            sid = self._writer.register_schema(name=schema_name, encoding="jsonschema", data=schema)
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                                metadata={"derived_from": key})
            self._view_channels[topic] = cid
        return cid

    def _add_views(self, key: str, t_host: float, data: bytes) -> None:
        """The derived channels of one output (lock held); a failing view is counted, never raised."""
        assert self._views is not None
        try:
            views = self._views(key, json.loads(data))
        except Exception as exc:  # noqa: BLE001 - a view must not lose the recording
            self.view_errors += 1
            if self.view_errors <= 5:
                log.warning("recording view failed: %s: %r", key, exc)
            return
        for topic, schema_name, schema, msg in views:
            self._add(self._view_channel(topic, schema_name, schema, key), t_host, msg)

    # ------------------------------------------------------------------------------------------------ writing

    def _add(self, cid: int, t_host: float, data: bytes) -> None:
        ns = t_to_ns(t_host)
        self._writer.add_message(channel_id=cid, log_time=ns, data=data, publish_time=ns)
        self.messages += 1
        if self._chunk_t0 is None:
            self._chunk_t0 = time.monotonic()

    def raw(self, channel: str, t_host: float, data: bytes | bytearray | memoryview) -> None:
        """Record serial bytes read at host time ``t_host`` (POSIX seconds)."""
        data = bytes(data)
        with self._lock:
            if self._closed:
                return
            self._add(self._raw_channel(channel), t_host, data)
            self.bytes_raw += len(data)
            sync = self._maybe_flush()
        if sync:
            self._sync()

    def tick(self, t_host: float) -> None:
        """Record a ``GatewayCore.tick(t_host)`` call."""
        with self._lock:
            if self._closed:
                return
            self._add(self._raw_channel(RAW_TICK), t_host, b"")
            sync = self._maybe_flush()
        if sync:
            self._sync()

    def output(self, key: str, t_host: float, payload: dict[str, Any]) -> None:
        """Record a published payload of ``key`` (Zenoh key suffix)."""
        self.output_json(key, t_host, dumps_payload(payload))

    def output_json(self, key: str, t_host: float, data: bytes) -> None:
        """Record a payload of ``key`` already serialised by `dumps_payload` (the daemon encodes once for the
        recording and Zenoh)."""
        with self._lock:
            if self._closed:
                return
            self._add(self._output_channel(key), t_host, data)
            if key in self._view_keys:
                self._add_views(key, t_host, data)
            sync = self._maybe_flush()
        if sync:
            self._sync()

    def _maybe_flush(self, force: bool = False) -> bool:
        """Close the open chunk if its oldest message is ``chunk_s`` old (lock held). Returns True if flushed."""
        if self._chunk_t0 is None:
            return False
        if not force and time.monotonic() - self._chunk_t0 < self.chunk_s:
            return False
        self._writer.flush()  # finishes the chunk (and its message indexes), writes and flushes the stream
        self._chunk_t0 = None
        self.chunks += 1
        return True

    def _sync(self) -> None:
        if not self._fsync:
            return
        t0 = time.perf_counter()
        try:
            os.fsync(self._fh.fileno())
        except (OSError, ValueError):  # closed meanwhile, or a file system without fsync
            return
        self.fsync_max_s = max(self.fsync_max_s, time.perf_counter() - t0)

    def _flusher(self) -> None:
        period = min(0.1, self.chunk_s / 4)
        while not self._stop.wait(period):
            with self._lock:
                if self._closed:
                    return
                sync = self._maybe_flush()
            if sync:
                self._sync()

    def flush(self) -> None:
        """Close the open chunk now and fsync."""
        with self._lock:
            if self._closed:
                return
            sync = self._maybe_flush(force=True)
        if sync:
            self._sync()

    def stats(self) -> dict[str, Any]:
        """Counters for diagnostics."""
        return {
            "path": str(self.path),
            "messages": self.messages,
            "bytes_raw": self.bytes_raw,
            "chunks": self.chunks,
            "fsync_max_ms": self.fsync_max_s * 1e3,
        }

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._fh.flush()
        self._sync()
        self._fh.close()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------- reader


class Record(NamedTuple):
    """One recorded message: ``kind`` "raw" (bytes; channels raw/wheels, raw/gps, raw/tick) or "output" (dict)."""

    kind: str
    channel: str
    t_host: float
    data: Any


class RecordingReader:
    """Sequential reader of a recording that tolerates a truncated file (no summary, no footer, a partial chunk).

    Iterate it for `Record` s in file order. After iteration: ``complete`` (footer read), ``error`` (what stopped
    the reading early, or None), ``metadata`` (name -> dict), ``channels`` (topic -> metadata). Channels derived
    from the outputs (metadata ``derived_from``: the Foxglove channels) are left out unless ``derived`` (then
    their messages come as kind "derived", data the decoded JSON).
    """

    def __init__(self, path: str | os.PathLike[str], derived: bool = False) -> None:
        self.path = Path(path)
        self.derived = derived
        self.complete = False
        self.error: str | None = None
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[str, dict[str, str]] = {}
        self.bad_payloads = 0

    def __iter__(self) -> Iterator[Record]:
        from mcap.records import Channel, Footer, Message, Metadata
        from mcap.stream_reader import StreamReader

        topics: dict[int, tuple[str, str]] = {}
        with open(self.path, "rb") as fh:
            reader = StreamReader(fh, validate_crcs=True, record_size_limit=256 * 1024 * 1024)
            try:
                for rec in reader.records:
                    if isinstance(rec, Message):
                        topic, enc = topics.get(rec.channel_id, ("", ""))
                        t = ns_to_t(rec.log_time)
                        if enc == "derived":
                            if self.derived:
                                yield Record("derived", topic, t, json.loads(rec.data))
                            continue
                        if enc == "json":
                            try:
                                payload = json.loads(rec.data)
                            except (json.JSONDecodeError, UnicodeDecodeError):
                                self.bad_payloads += 1
                                continue
                            yield Record("output", topic, t, payload)
                        else:
                            yield Record("raw", topic, t, bytes(rec.data))
                    elif isinstance(rec, Channel):
                        derived = "derived_from" in rec.metadata
                        topics[rec.id] = (rec.topic, "derived" if derived else rec.message_encoding)
                        if not derived or self.derived:
                            self.channels[rec.topic] = dict(rec.metadata)
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Footer):
                        self.complete = True
            except Exception as exc:  # noqa: BLE001 - any damage ends the file: EndOfFile, CRC mismatch, struct.error,
                # a zstd error in a chunk cut short, a record length beyond the limit
                self.error = f"{type(exc).__name__}: {exc}".rstrip(": ")

    def config(self) -> GatewayConfig | None:
        """The gateway configuration stored in the recording (None if absent); read the metadata first."""
        if not self.metadata:
            read_metadata(self.path, into=self)
        text = self.metadata.get(METADATA_NAME, {}).get("config_json")
        if not text:
            return None
        return parse_gateway(json.loads(text), f"{self.path} (recorded config)")

    def calibration(self) -> Calibration | None:
        """The calibration the daemon started from (its file, kept in the metadata), None if it had none."""
        if not self.metadata:
            read_metadata(self.path, into=self)
        text = self.metadata.get(METADATA_NAME, {}).get("calibration_json")
        return Calibration.from_json(json.loads(text)) if text else None


def not_a_recording(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be a recording (missing, not a file, no MCAP magic at its start), or None. A truncated
    recording still starts with the magic; anything else (a CSV, an empty file) is refused rather than read as a
    recording with nothing in it."""
    import struct

    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import EndOfFile, InvalidMagic
    from mcap.stream_reader import read_magic

    p = Path(path)
    if not p.exists():
        return "file not found"
    if not p.is_file():
        return "not a file"
    try:
        with open(p, "rb") as fh:
            read_magic(ReadDataStream(fh))
    except (InvalidMagic, EndOfFile, struct.error):
        return "not an MCAP recording (it does not start with the MCAP magic)"
    except OSError as exc:
        return f"cannot read: {exc.strerror or exc}"
    return None


def read_recording(path: str | os.PathLike[str]) -> Iterator[Record]:
    """Iterate the records of a recording (see `Record`); a truncated file yields what it has, without raising."""
    return iter(RecordingReader(path))


def read_metadata(path: str | os.PathLike[str], into: RecordingReader | None = None) -> dict[str, dict[str, str]]:
    """The metadata records (written at the start of the file), without reading the messages further than needed."""
    from mcap.records import Chunk, Metadata
    from mcap.stream_reader import StreamReader

    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, emit_chunks=True).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Chunk) and out:
                    break
        except Exception as exc:  # noqa: BLE001 - truncated or damaged: what was read is the answer
            log.debug("%s: metadata read stopped: %s", path, exc)
    if into is not None:
        into.metadata.update(out)
    return out


def summarize(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Counts and time span per channel, and whether the file is complete."""
    reader = RecordingReader(path)
    per: dict[str, dict[str, Any]] = {}
    for rec in reader:
        s = per.setdefault(rec.channel, {"kind": rec.kind, "messages": 0, "bytes": 0, "t_first": rec.t_host})
        s["messages"] += 1
        s["bytes"] += len(rec.data) if isinstance(rec.data, bytes) else 0
        s["t_last"] = rec.t_host
    return {"path": str(path), "complete": reader.complete, "error": reader.error, "channels": per}


