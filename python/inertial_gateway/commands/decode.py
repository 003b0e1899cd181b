"""``inertial-gateway decode FILE``: a raw capture (wheel receiver frames, NMEA, VectorNav) as JSON lines
(`capture.decode_frames`, `capture.decode_gnss`), then a summary line."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
from typing import IO, Any

from ..capture import CHUNK, decode_frames, decode_gnss
from ..config import ConfigError, load_vehicle
from ..messages import json_default


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway decode``: the file, ``--format``, ``--vehicle``, ``--date``, output filters."""
    parser.add_argument("file", help="raw capture or log file ('-' for standard input)")
    parser.add_argument("--format", "-f", choices=("frames", "nmea", "vectornav"), default="frames",
                        help="receiver frames (default), NMEA 0183 or VectorNav ASCII")
    parser.add_argument("--vehicle", help="vehicle.toml for the node -> wheel names (default: node 0 left, 1 right)")
    parser.add_argument("--date", help="UTC date (YYYY-MM-DD) for a GGA-only NMEA log (default: from RMC, else today)")
    parser.add_argument("--no-events", action="store_true", help="frames: print samples only, no decoder events")
    parser.add_argument("--summary-only", action="store_true", help="print only the summary line")
    parser.add_argument("--chunk-size", type=int, default=CHUNK, help=argparse.SUPPRESS)


class _Null:
    def write(self, _s: str) -> int:
        return 0


def main(args: argparse.Namespace) -> int:
    """``inertial-gateway decode``: the file as JSON lines, then the summary line (see the module docstring).

    Returns 0 (also when the reader of the output goes away), 2 on a bad argument or an unreadable file.
    """
    date = None
    if args.date:
        try:
            date = _dt.date.fromisoformat(args.date)
        except ValueError:
            print(f"inertial-gateway decode: --date {args.date!r}: expected YYYY-MM-DD", file=sys.stderr)
            return 2
    node_wheel = None
    if args.vehicle:
        try:
            v = load_vehicle(args.vehicle)
        except ConfigError as exc:
            print(f"inertial-gateway decode: {exc}", file=sys.stderr)
            return 2
        node_wheel = {v.left.node: "left", v.right.node: "right"}
    out: Any = _Null() if args.summary_only else sys.stdout
    try:
        fh: IO[bytes] = sys.stdin.buffer if args.file == "-" else open(args.file, "rb")  # noqa: SIM115
    except OSError as exc:
        print(f"inertial-gateway decode: {args.file}: {exc.strerror}", file=sys.stderr)
        return 2
    try:
        if args.format == "frames":
            summary = decode_frames(fh, out, node_wheel, args.chunk_size, events=not args.no_events)
        else:
            summary = decode_gnss(fh, out, args.format, date, args.chunk_size)
    except BrokenPipeError:  # `decode ... | head`
        return 0
    finally:
        if fh is not sys.stdin.buffer:
            fh.close()
    summary["file"] = args.file
    print(json.dumps(summary, default=json_default))
    return 0
