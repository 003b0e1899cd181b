"""Raw captures decoded to JSON lines (the library of ``inertial-gateway decode FILE --format frames|nmea|vectornav``).

- ``frames``: a dump of the wheel receiver's serial stream (docs/protocol.md), decoded by `speedcore.FrameDecoder`:
  one line per sample ``{"kind": "sample", "node", "wheel", "t_node_s", "t_rx_s", "seq", "gyro_rad_s": [x, y, z],
  "accel_m_s2": [x, y, z] | null}`` in stream order, and one per decoder event (``node_status``,
  ``receiver_status``, ``gap``, ``reset``, in their order) after the samples of the chunk read that completed it.
- ``nmea`` / ``vectornav``: a GPS/INS log (raw serial capture or a gpsd-style log with ``#`` comment lines; lines
  may carry a ``t,`` host-time prefix as in the interchange ``gps.nmea``), parsed by `gnss.GnssParser`: one line per
  fix ``{"kind": "fix", "utc", "t_utc_s", "lat_deg", "lon_deg", "alt_m", "fix_quality", "num_sv", "hdop",
  "speed_m_s", "course_deg", "source"}`` (null where the sentence does not give the value) and per heading.

The last line is ``{"kind": "summary", ...}``: bytes read, what was decoded, and ``skipped``: every non-zero reject
counter (why bytes or sentences were skipped), plus the full decoder / parser counters. Files are read in chunks,
so size does not matter; ``-`` reads standard input.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Iterator
from typing import IO, Any

from .messages import json_default

# decoder counters that mean "something was skipped" (docs/protocol.md section 3)
FRAME_SKIP_KEYS = (
    "crc_errors",
    "cobs_errors",
    "bytes_skipped",
    "bad_packets",
    "unknown_frames",
    "packets_lost",
    "gap_events",
    "duplicates",
    "node_resets",
)
CHUNK = 1 << 20


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return _dt.datetime.fromtimestamp(t, tz=_dt.UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def _chunks(fh: IO[bytes], size: int) -> Iterator[bytes]:
    while True:
        data = fh.read(size)
        if not data:
            return
        yield data


def decode_frames(
    fh: IO[bytes], out: IO[str], node_wheel: dict[int, str] | None = None, chunk_size: int = CHUNK, events: bool = True
) -> dict[str, Any]:
    """Decode a receiver dump; writes JSON lines to ``out`` and returns the summary."""
    import numpy as np

    from . import speedcore

    node_wheel = node_wheel if node_wheel is not None else {0: "left", 1: "right"}
    dec = speedcore.FrameDecoder()
    total = samples = n_events = 0
    per_node: dict[str, int] = {}
    for data in _chunks(fh, chunk_size):
        total += len(data)
        cols = dec.feed(data)
        node = np.asarray(cols["node"])
        lines = []
        if node.size:
            t_node = np.asarray(cols["t_node_s"], dtype=np.float64)
            t_rx = np.asarray(cols["t_rx_s"], dtype=np.float64)
            seq = np.asarray(cols["seq"])
            gyro = np.asarray(cols["gyro_rad_s"], dtype=np.float64).reshape(-1, 3)
            accel = np.asarray(cols["accel_m_s2"], dtype=np.float64).reshape(-1, 3)
            has_acc = np.asarray(np.isfinite(accel).all(axis=1), dtype=bool)
            for i in range(node.size):
                n = int(node[i])
                per_node[str(n)] = per_node.get(str(n), 0) + 1
                rec = {
                    "kind": "sample",
                    "node": n,
                    "wheel": node_wheel.get(n),
                    "t_node_s": float(t_node[i]),
                    "t_rx_s": float(t_rx[i]),
                    "seq": int(seq[i]),
                    "gyro_rad_s": [float(v) for v in gyro[i]],
                    "accel_m_s2": [float(v) for v in accel[i]] if has_acc[i] else None,
                }
                lines.append(json.dumps(rec))
            samples += int(node.size)
        if events:
            for ev in dec.events():
                lines.append(json.dumps(ev, default=json_default))
                n_events += 1
        if lines:
            out.write("\n".join(lines) + "\n")
    if events:
        tail = [json.dumps(ev, default=json_default) for ev in dec.events()]
        n_events += len(tail)
        if tail:
            out.write("\n".join(tail) + "\n")
    stats = {k: int(v) for k, v in dict(dec.stats).items()}
    return {
        "kind": "summary",
        "format": "frames",
        "bytes": total,
        "samples": samples,
        "samples_per_node": per_node,
        "events": n_events,
        "skipped": {k: stats[k] for k in FRAME_SKIP_KEYS if stats.get(k)},
        "stats": stats,
    }


def decode_gnss(
    fh: IO[bytes], out: IO[str], format: str = "nmea", date: _dt.date | None = None, chunk_size: int = CHUNK
) -> dict[str, Any]:
    """Parse a GPS/INS log; writes JSON lines to ``out`` and returns the summary."""
    from .gnss import MAX_LINE, GnssFix, GnssParser, enu_to_compass

    parser = GnssParser(format, date=date)
    total = 0
    counts = {"fixes": 0, "valid_fixes": 0, "headings": 0}

    def records(raw: bytes) -> Iterator[str]:
        t_prefix, items = parser.parse_line(raw)
        for item in items:
            body = {k: v for k, v in item.to_dict().items() if k != "kind"}
            if isinstance(item, GnssFix):
                counts["fixes"] += 1
                counts["valid_fixes"] += item.valid
                rec: dict[str, Any] = {"kind": "fix", "utc": _iso(item.t_utc_s), **body}
            else:
                counts["headings"] += 1
                rec = {"kind": "heading", **body, "heading_deg": enu_to_compass(item.yaw_enu)}
            if t_prefix is not None:
                rec["t"] = t_prefix
            yield json.dumps(rec)

    pending = b""
    for data in _chunks(fh, chunk_size):
        total += len(data)
        data = pending + data
        cut = max(data.rfind(b"\n"), data.rfind(b"\r"))
        pending, data = (data[cut + 1 :], data[: cut + 1]) if cut >= 0 else (data, b"")
        if len(pending) > MAX_LINE:  # a run without line ends: garbage, the parser counts it as too long
            data, pending = data + pending + b"\n", b""
        lines = [line for raw in data.splitlines() if raw.strip() for line in records(raw)]
        if lines:
            out.write("\n".join(lines) + "\n")
    if pending.strip():
        lines = list(records(pending))
        if lines:
            out.write("\n".join(lines) + "\n")
    stats = parser.stats
    return {
        "kind": "summary",
        "format": format,
        "bytes": total,
        "lines": stats["lines"],
        **counts,
        "skipped": {k: stats[k] for k in GnssParser.SKIP_KEYS if stats.get(k)},
        "stats": stats,
    }
