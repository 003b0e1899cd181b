"""Recording of everything the gateway reads and publishes into MCAP, and the tools that use recordings.

File layout (docs/zenoh-payloads.md has the contract with the daemon):

- ``raw/wheels``, ``raw/gps``: the serial bytes exactly as read, one message per read, ``log_time`` = the host time
  in ns of the read; schema-less (schema id 0), message encoding ``application/octet-stream``, channel metadata
  ``format`` (``frames``, ``nmea``, ``vectornav``).
- ``raw/tick``: an empty message at every ``GatewayCore.tick(t_host)`` call, so replay ticks at the same times.
- one channel per output key (topic = the Zenoh key suffix, e.g. ``wheels/left/speed``) with a JSON schema
  (schema encoding ``jsonschema``) and message encoding ``json``: Foxglove Studio opens the file directly.
- a metadata record ``inertial-gateway`` with versions and the gateway configuration (``config_json``).

Durability: messages go into zstd-compressed chunks, and a chunk is closed, written and flushed to the OS at least
every ``chunk_s`` seconds of host time (a background thread closes a chunk that has messages older than
``chunk_s`` even when nothing new arrives), then fsync'ed. A ``kill -9`` therefore loses at most the open chunk,
about the last ``chunk_s`` seconds; the file then has no summary and no footer, and `read_recording` still reads
every complete chunk and stops quietly at the damage.

Host times survive the round trip exactly: ``log_time`` is the exact nearest nanosecond of the float ``t_host`` and
converting back gives the same float for any real clock reading (t_host >= 2^23 s, where a float's spacing exceeds
1 ns; smaller synthetic times are rounded to 1 ns), so replay feeds the core the very times the daemon did.

Tools (``inertial-gateway record | replay | export``):

- `main_record`: run the daemon with recording forced on into a given file.
- `replay`: feed a recording through ``daemon.GatewayCore`` (as fast as possible or in real time), optionally
  compare the outputs with the recorded ones (JSON equality after canonical serialisation) and publish them.
- `export_drive`: write a recording as a drive in the interchange layout (imu.csv, gps.csv, heading.csv,
  vehicle.toml) using the same decoder (`speedcore.FrameDecoder`), clock mapping (`timesync`) and GNSS parser
  (`gnss.GnssParser`) as the daemon.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple, Self

from .config import GatewayConfig, VehicleConfig, load_gateway, load_vehicle, parse_gateway
from .diagnostics import dumps_payload

log = logging.getLogger("inertial_gateway.recording")

RAW_ENCODING = "application/octet-stream"
METADATA_NAME = "inertial-gateway"
TICK_CHANNEL = "raw/tick"
RAW_CHANNELS = ("raw/wheels", "raw/gps")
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


def _json_default(o: Any) -> Any:
    """numpy scalars and arrays in payloads."""
    if hasattr(o, "item") and callable(o.item) and getattr(o, "ndim", 1) == 0:
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, tuple | set):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def canonical(payload: Any) -> str:
    """Canonical JSON (sorted keys, compact) used to compare replayed outputs with recorded ones."""
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), default=_json_default)


# Values in the core's outputs that measure wall-clock time (not a function of the inputs), left out of
# `replay --check` unless --strict: the fusion's update timings inside the diagnostics payload. The core no longer
# records them (`GatewayCore._fusion_diagnostics`); older recordings carry them.
DEFAULT_IGNORE = ("diagnostics:pose.fusion.update_ms", "diagnostics:pose.fusion.init_update_ms")


def _without(payload: Any, paths: list[list[str]]) -> Any:
    """A copy of ``payload`` without the dotted ``paths`` (each a list of keys)."""
    if not paths or not isinstance(payload, dict):
        return payload
    out = dict(payload)
    for path in paths:
        node: Any = out
        for name in path[:-1]:
            child = node.get(name) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                node = None
                break
            child = dict(child)
            node[name] = child
            node = child
        if isinstance(node, dict):
            node.pop(path[-1], None)
    return out


def _parse_ignore(specs: tuple[str, ...] | list[str]) -> dict[str, list[list[str]]]:
    out: dict[str, list[list[str]]] = defaultdict(list)
    for spec in specs:
        key, _, path = spec.partition(":")
        if path:
            out[key].append(path.split("."))
    return out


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
        "logging": {"level": cfg.log_level},
    }


# ---------------------------------------------------------------------------------------------------- writer


class Recorder:
    """Writes one MCAP recording. Thread-safe: the daemon's reader threads may call `raw` concurrently.

    ``raw(channel, t_host, data)`` records serial bytes (channel ``raw/wheels`` or ``raw/gps``; ``wheels`` and
    ``gps`` are accepted too), ``tick(t_host)`` a core tick, ``output(key, t_host, payload)`` a published
    payload. ``config`` (a `GatewayConfig`) is stored in the metadata and gives the raw channels their ``format``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        chunk_s: float = 1.0,
        config: GatewayConfig | None = None,
        metadata: dict[str, str] | None = None,
        compression: str = "zstd",
        fsync: bool = True,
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
        self._formats: dict[str, str] = {}
        if config is not None:
            self._formats = {"raw/wheels": config.wheels_serial.format, "raw/gps": config.gps_serial.format}
        self._chunk_t0: float | None = None  # monotonic time of the oldest message in the open chunk
        self.messages = 0
        self.bytes_raw = 0
        self.chunks = 0
        self.fsync_max_s = 0.0
        self._closed = False
        from . import __version__

        self._writer.start(profile="", library=f"inertial-gateway {__version__}")
        meta = {"version": __version__, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        try:
            from . import speedcore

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
            from .client import json_schema

            schema = json.dumps(json_schema(key)).encode("utf-8")
            sid = self._writer.register_schema(name=key.replace("/", "_"), encoding="jsonschema", data=schema)
            cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid)
            self._channels[key] = cid
        return cid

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
            self._add(self._raw_channel(TICK_CHANNEL), t_host, b"")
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
    the reading early, or None), ``metadata`` (name -> dict), ``channels`` (topic -> metadata).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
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
                        topics[rec.id] = (rec.topic, rec.message_encoding)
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


# ---------------------------------------------------------------------------------------------------- export


def _fmt(v: float | None, spec: str) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def export_drive(
    rec_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    vehicle: VehicleConfig | None = None,
    gps_format: str | None = None,
) -> dict[str, Any]:
    """Write a recording as a drive (interchange layout): imu.csv, gps.csv, heading.csv, vehicle.toml.

    Wheel bytes go through `speedcore.FrameDecoder`; each node's clock is mapped onto the host clock with a
    `timesync.MonotonicMapper` fed one (arrival t_host, newest sample time) pair per read, as the daemon does. GPS
    bytes go through `gnss.GnssParser`; fixes and headings that carry UTC time are mapped onto the host clock the
    same way (a `ClockSync` of UTC against arrival), others get their arrival time. ``vehicle`` defaults to the
    recorded configuration's. Returns a summary (counts, decoder and parser stats).
    """
    import numpy as np

    from . import speedcore
    from .drive import write_vehicle
    from .gnss import GnssFix, GnssParser
    from .timesync import ClockSync, MonotonicMapper

    reader = RecordingReader(rec_path)
    read_metadata(rec_path, into=reader)
    cfg = reader.config()
    if vehicle is None:
        vehicle = cfg.vehicle if cfg is not None else VehicleConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    node_wheel = {vehicle.left.node: "left", vehicle.right.node: "right"}
    decoder = speedcore.FrameDecoder()
    mappers: dict[int, MonotonicMapper] = {}
    last_us: dict[int, int] = {}
    parser: GnssParser | None = None
    # the daemon's GPS clock (GatewayCore.gps_clock and _gps_time): UTC mapped through the lower envelope of
    # arrival - UTC, never later than the arrival
    gps_sync = ClockSync(bin_s=2.0, window_s=60.0, reset_threshold_s=1.0)
    counts: dict[str, int] = defaultdict(int)
    last_t = {"gps": -math.inf, "heading": -math.inf}
    t_first: float | None = None
    t_last: float | None = None
    with (
        open(out / "imu.csv", "w", encoding="ascii", newline="\n") as imu,
        open(out / "gps.csv", "w", encoding="ascii", newline="\n") as gps,
        open(out / "heading.csv", "w", encoding="ascii", newline="\n") as hdg,
    ):
        imu.write("t,wheel,gx,gy,gz,ax,ay,az\n")
        gps.write("t,lat,lon,alt,fix,hdop\n")
        hdg.write("t,yaw\n")
        for rec in reader:
            if rec.kind != "raw":
                continue
            t_host = rec.t_host
            t_first = t_host if t_first is None else t_first
            t_last = t_host
            if rec.channel == "raw/wheels":
                cols = decoder.feed(rec.data)
                node = np.asarray(cols["node"])
                if node.size == 0:
                    continue
                t_node = np.asarray(cols["t_node_s"], dtype=np.float64)
                gyro = np.asarray(cols["gyro_rad_s"], dtype=np.float64).reshape(-1, 3)
                accel = np.asarray(cols["accel_m_s2"], dtype=np.float64).reshape(-1, 3)
                t_us = np.zeros(node.size, dtype=np.int64)  # integer microseconds, as written
                for n in np.unique(node):
                    mask = node == n
                    mapper = mappers.setdefault(int(n), MonotonicMapper(ClockSync()))
                    mapper.update(t_host, float(t_node[mask].max()))
                    us = np.rint(mapper.map_array(t_node[mask]) * 1e6).astype(np.int64)
                    # the mapper keeps times increasing by >= 1 us, but rounding to the 6 decimals written could
                    # still merge two: keep the written times strictly increasing per wheel (moves <= 1 us)
                    steps = np.arange(us.size, dtype=np.int64)
                    floor = last_us.get(int(n), np.iinfo(np.int64).min // 2) + 1
                    us = np.maximum(us, np.maximum.accumulate(np.maximum(us - steps, floor)) + steps)
                    last_us[int(n)] = int(us[-1])
                    t_us[mask] = us
                rows = []
                for i in range(node.size):
                    wheel = node_wheel.get(int(node[i]))
                    if wheel is None:
                        counts["samples_other_nodes"] += 1
                        continue
                    g, a = gyro[i], accel[i]
                    acc = f"{a[0]:.4f},{a[1]:.4f},{a[2]:.4f}" if np.isfinite(a).all() else ",,"
                    sec, frac = divmod(int(t_us[i]), 1_000_000)
                    rows.append(f"{sec}.{frac:06d},{wheel},{g[0]:.6f},{g[1]:.6f},{g[2]:.6f},{acc}\n")
                    counts[f"samples_{wheel}"] += 1
                imu.writelines(rows)
            elif rec.channel == "raw/gps":
                if parser is None:
                    fmt = gps_format or reader.channels.get("raw/gps", {}).get("format")
                    fmt = fmt or (cfg.gps_serial.format if cfg is not None else "nmea")
                    parser = GnssParser(fmt if fmt in ("nmea", "vectornav") else "nmea")
                for item in parser.feed(rec.data, t_host=t_host):
                    t_utc = item.t_utc_s
                    if t_utc is not None and math.isfinite(t_utc):
                        gps_sync.update(t_host, t_utc)
                        t = min(gps_sync.map(t_utc), t_host)
                    else:
                        t = t_host
                    if isinstance(item, GnssFix):
                        if item.lat_deg is None or item.lon_deg is None:
                            counts["fixes_without_position"] += 1
                            continue
                        if round(t, 3) <= last_t["gps"]:  # the drive layout wants increasing times
                            counts["fixes_not_increasing"] += 1
                            continue
                        last_t["gps"] = round(t, 3)
                        gps.write(
                            f"{t:.3f},{item.lat_deg:.9f},{item.lon_deg:.9f},{_fmt(item.alt_m, '.2f')},"
                            f"{item.fix_quality},{_fmt(item.hdop, '.1f')}\n"
                        )
                        counts["fixes"] += 1
                    else:
                        if round(t, 6) <= last_t["heading"]:
                            counts["headings_not_increasing"] += 1
                            continue
                        last_t["heading"] = round(t, 6)
                        hdg.write(f"{t:.6f},{item.yaw_enu:.6f}\n")
                        counts["headings"] += 1
    write_vehicle(out / "vehicle.toml", vehicle)
    return {
        "recording": str(rec_path),
        "out": str(out),
        "complete": reader.complete,
        "read_error": reader.error,
        "t_first": t_first,
        "t_last": t_last,
        "counts": dict(counts),
        "decoder": dict(decoder.stats),
        "gnss": parser.stats if parser is not None else {},
        "clock_resets": {str(n): m.sync.resets for n, m in mappers.items()},
    }


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway export``: the recording, ``--out``, a vehicle override, ``--gps-format``."""
    parser.add_argument("recording", help="MCAP recording (a kill -9 truncated one is fine)")
    parser.add_argument("--out", "-o", required=True, help="output drive folder (interchange layout)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--vehicle", help="vehicle.toml to use instead of the recorded configuration's vehicle")
    group.add_argument("--config", "-c", help="gateway.toml whose vehicle to use instead of the recorded one")
    parser.add_argument("--gps-format", choices=("nmea", "vectornav"), help="override the recorded GPS format")


def main_export(args: argparse.Namespace) -> int:
    """``inertial-gateway export``: write the recording as a drive folder (`export_drive`) and print its summary.

    Returns 0, or 2 on a bad configuration or a missing recording.
    """
    from .config import ConfigError

    try:
        vehicle = None
        if args.vehicle:
            vehicle = load_vehicle(args.vehicle)
        elif args.config:
            vehicle = load_gateway(args.config).vehicle
    except ConfigError as exc:
        print(f"inertial-gateway export: {exc}", file=sys.stderr)
        return 2
    problem = not_a_recording(args.recording)
    if problem:
        print(f"inertial-gateway export: {args.recording}: {problem}", file=sys.stderr)
        return 2
    summary = export_drive(args.recording, args.out, vehicle=vehicle, gps_format=args.gps_format)
    print(json.dumps(summary, indent=2, default=str))
    return 0


# ---------------------------------------------------------------------------------------------------- replay


@dataclasses.dataclass
class ReplayReport:
    """What a replay did; ``mismatches`` lists the first differing outputs (key, index, recorded, produced)."""

    inputs: dict[str, int] = dataclasses.field(default_factory=dict)
    produced: dict[str, int] = dataclasses.field(default_factory=dict)
    recorded: dict[str, int] = dataclasses.field(default_factory=dict)
    compared: int = 0
    equal: int = 0
    mismatch_count: int = 0
    mismatches: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    missing: dict[str, int] = dataclasses.field(default_factory=dict)  # recorded but not produced
    extra: dict[str, int] = dataclasses.field(default_factory=dict)  # produced but not recorded
    complete: bool = True
    read_error: str | None = None
    wall_s: float = 0.0
    span_s: float = 0.0
    ignored: list[str] = dataclasses.field(default_factory=list)  # paths left out of the comparison

    @property
    def ok(self) -> bool:
        """No mismatch and nothing recorded missing; extras are tolerated only for a truncated recording."""
        return (
            self.mismatch_count == 0
            and not any(self.missing.values())
            and (not self.complete or not any(self.extra.values()))
        )


def replay(
    rec_path: str | os.PathLike[str],
    cfg: GatewayConfig | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    check: bool = False,
    publish: Callable[[str, dict[str, Any]], None] | None = None,
    max_mismatches: int = 20,
    core_factory: Callable[[GatewayConfig], Any] | None = None,
    ignore: tuple[str, ...] | list[str] = DEFAULT_IGNORE,
) -> ReplayReport:
    """Feed a recording through ``GatewayCore`` (raw/wheels -> on_wheel_bytes, raw/gps -> on_gps_bytes, raw/tick ->
    tick, all at their recorded host times and in file order).

    With ``check`` the produced outputs are compared key by key, in order, with the recorded ones (canonical JSON
    equality), leaving out the ``ignore`` paths (``"key:dotted.path"``; by default the wall-clock timings of
    `DEFAULT_IGNORE`). ``publish(key, payload)`` is called for every produced output. ``realtime`` paces the inputs by
    their recorded host times (divided by ``speed``).
    """
    reader = RecordingReader(rec_path)
    read_metadata(rec_path, into=reader)
    if cfg is None:
        cfg = reader.config() or GatewayConfig()
    if core_factory is None:
        from .daemon import GatewayCore

        core_factory = GatewayCore
    core = core_factory(cfg)
    report = ReplayReport(ignored=list(ignore))
    skip = _parse_ignore(ignore)
    produced: dict[str, list[str]] = defaultdict(list)
    recorded: dict[str, list[str]] = defaultdict(list)
    inputs: dict[str, int] = defaultdict(int)
    wall0 = time.monotonic()
    t0: float | None = None
    t_end: float | None = None

    def take(outs: list[tuple[str, dict[str, Any]]]) -> None:
        for key, payload in outs:
            if check:
                produced[key].append(canonical(_without(payload, skip.get(key, []))))
            else:
                report.produced[key] = report.produced.get(key, 0) + 1
            if publish is not None:
                publish(key, payload)

    for rec in reader:
        if t0 is None:
            t0 = rec.t_host
        t_end = rec.t_host
        if rec.kind == "output":
            if check:
                recorded[rec.channel].append(canonical(_without(rec.data, skip.get(rec.channel, []))))
            continue
        if realtime:
            wait = (rec.t_host - t0) / speed - (time.monotonic() - wall0)
            if wait > 0:
                time.sleep(wait)
        inputs[rec.channel] += 1
        if rec.channel == "raw/wheels":
            take(core.on_wheel_bytes(rec.t_host, rec.data))
        elif rec.channel == "raw/gps":
            take(core.on_gps_bytes(rec.t_host, rec.data))
        elif rec.channel == TICK_CHANNEL:
            take(core.tick(rec.t_host))
    report.inputs = dict(inputs)
    report.complete = reader.complete
    report.read_error = reader.error
    report.wall_s = time.monotonic() - wall0
    report.span_s = (t_end - t0) if t0 is not None and t_end is not None else 0.0
    if check:
        for key in sorted(set(produced) | set(recorded)):
            p, r = produced.get(key, []), recorded.get(key, [])
            report.produced[key], report.recorded[key] = len(p), len(r)
            n = min(len(p), len(r))
            for i in range(n):
                report.compared += 1
                if p[i] == r[i]:
                    report.equal += 1
                    continue
                report.mismatch_count += 1
                if len(report.mismatches) < max_mismatches:
                    report.mismatches.append(
                        {"key": key, "index": i, "recorded": json.loads(r[i]), "produced": json.loads(p[i])}
                    )
            report.missing[key] = len(r) - n
            report.extra[key] = len(p) - n
    return report


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway replay``: pacing, ``--check`` with its ignores, ``--publish`` over Zenoh."""
    parser.add_argument("recording", help="MCAP recording")
    parser.add_argument("--config", "-c", help="gateway.toml (default: the configuration stored in the recording)")
    parser.add_argument("--realtime", action="store_true", help="pace the inputs by their recorded host times")
    parser.add_argument("--speed", type=float, default=1.0, help="with --realtime: play this many times faster")
    parser.add_argument(
        "--check", action="store_true", help="compare the outputs with the recorded ones; exit 1 if any differ"
    )
    parser.add_argument("--publish", action="store_true", help="also publish the outputs over Zenoh")
    parser.add_argument("--prefix", help="with --publish: key prefix (default: the configuration's)")
    parser.add_argument("--connect", action="append", help="with --publish: Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--listen", action="append", help="with --publish: Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--max-mismatches", type=int, default=20, help="mismatches to print (default 20)")
    parser.add_argument(
        "--ignore",
        action="append",
        default=[],
        metavar="KEY:PATH",
        help="with --check: also leave out this field, e.g. diagnostics:wheels.left.clock (repeatable)",
    )
    parser.add_argument(
        "--strict", action="store_true", help="with --check: compare everything, also the wall-clock timings"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def main_replay(args: argparse.Namespace) -> int:
    """``inertial-gateway replay``: run the recording through `replay` and print the report (``--json``: as JSON).

    Returns 0; 1 if ``--check`` found a difference or nothing to compare; 2 on a bad configuration, a missing
    recording or a file that is not one.
    """
    from .config import ConfigError

    problem = not_a_recording(args.recording)
    if problem:
        print(f"inertial-gateway replay: {args.recording}: {problem}", file=sys.stderr)
        return 2
    if args.speed <= 0 or not math.isfinite(args.speed):
        print(f"inertial-gateway replay: --speed must be a positive number, got {args.speed}", file=sys.stderr)
        return 2
    try:
        cfg = load_gateway(args.config) if args.config else RecordingReader(args.recording).config()
    except ConfigError as exc:
        print(f"inertial-gateway replay: {exc}", file=sys.stderr)
        return 2
    cfg = cfg or GatewayConfig()
    from .diagnostics import setup_logging

    setup_logging(cfg.log_level, "text")  # the core's warnings (a stale wheel, a bad GPS line) with their fields
    publisher = None
    publish = None
    if args.publish:
        from .zenoh_io import ZenohOutput

        zc = cfg.zenoh
        if args.connect:
            zc = dataclasses.replace(zc, connect=tuple(args.connect))
        if args.listen:
            zc = dataclasses.replace(zc, listen=tuple(args.listen))
        publisher = ZenohOutput(zc, args.prefix or zc.key_prefix(cfg.vehicle.name))
        publish = publisher.put
    try:
        report = replay(
            args.recording,
            cfg,
            realtime=args.realtime,
            speed=args.speed,
            check=args.check,
            publish=publish,
            max_mismatches=args.max_mismatches,
            ignore=list(args.ignore) + ([] if args.strict else list(DEFAULT_IGNORE)),
        )
    finally:
        if publisher is not None:
            publisher.close()
    if args.json:
        print(json.dumps(dataclasses.asdict(report) | {"ok": report.ok}, indent=2, default=str))
    else:
        print(
            f"replayed {sum(report.inputs.values())} inputs {report.inputs} spanning {report.span_s:.1f} s "
            f"in {report.wall_s:.2f} s" + ("" if report.complete else f" (truncated recording: {report.read_error})")
        )
        print(f"produced {sum(report.produced.values())} outputs {report.produced}")
        if args.check:
            print(
                f"compared {report.compared}: {report.equal} equal, {report.mismatch_count} differ; "
                f"missing {report.missing}; extra {report.extra}"
            )
            for m in report.mismatches:
                print(f"  {m['key']}[{m['index']}]: recorded {canonical(m['recorded'])}")
                print(f"  {' ' * len(m['key'])}  produced {canonical(m['produced'])}")
            if report.compared == 0:
                print("check: FAILED (the recording holds no outputs to compare)")
            else:
                print("check: OK" if report.ok else "check: FAILED")
    return 0 if not args.check or (report.ok and report.compared > 0) else 1


# ---------------------------------------------------------------------------------------------------- record


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway record``: ``--config``, ``--out``, ``--chunk-s`` and run's log options."""
    parser.add_argument("--config", "-c", required=True, help="gateway.toml")
    parser.add_argument("--out", "-o", required=True, help="MCAP file to record into")
    parser.add_argument("--chunk-s", type=float, help="close a chunk at least this often (default: [record] chunk_s)")
    parser.add_argument("--log-format", choices=("auto", "json", "text"), default="auto", help="as for run")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None,
                        help="as for run")


def main_record(args: argparse.Namespace) -> int:
    """Run the daemon (``daemon.main_run``) with recording forced on into ``--out``.

    The daemon reads the override from ``args.record_path`` (and ``args.record_chunk_s``); everything else is its
    own ``run`` options at their defaults.
    """
    from . import daemon

    run_parser = argparse.ArgumentParser(prog="inertial-gateway run")
    daemon.add_run_arguments(run_parser)
    run_args = run_parser.parse_args(["--config", args.config, "--log-format", args.log_format]
                                     + (["--log-level", args.log_level] if args.log_level else []))
    run_args.command = "run"
    run_args.record_path = str(args.out)
    run_args.record_chunk_s = args.chunk_s
    return int(daemon.main_run(run_args) or 0)
