"""``inertial-gateway echo [KEY]``: print what the gateway publishes over Zenoh.

    inertial-gateway echo                                   # everything under vehicle/car, one line per message
    inertial-gateway echo wheels/left/speed --connect tcp/car:7447 --count 100
    inertial-gateway echo --json --duration 10 > capture.jsonl
    inertial-gateway echo --table                           # latest value per key, redrawn in place
    inertial-gateway echo --state                           # the state queryable's reply, once
    inertial-gateway echo --connect tls/car.local:7447 --ca pki/ca.pem --cert pki/viewer.pem --key pki/viewer.key

Lines are ``<key> t=<time> field=value ...``; ``--json`` prints one JSON object per message
(``{"key", "rx_t", "payload"}``, the payload exactly as published). ``--count N`` / ``--duration S`` stop; exit
status is 1 when ``--count`` messages did not arrive within ``--duration``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from ..client import GatewayClient
from ..messages import Diagnostics, Message, to_payload
from .common import tls_from_args, tls_options, zenoh_endpoint_options

PARENTS = (zenoh_endpoint_options, tls_options)

_SKIP = {"t", "key", "seq"}


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, dict):
        return "{" + ",".join(sorted(v)) + "}"
    return str(v)


def format_line(key: str, payload: dict[str, Any]) -> str:
    """One human-readable line: key, time, then the non-null fields."""
    t = payload.get("t")
    head = f"{key:<20} t={t:.3f}" if isinstance(t, int | float) else f"{key:<20} t=?"
    fields = " ".join(f"{k}={_fmt_value(v)}" for k, v in payload.items() if k not in _SKIP and v is not None)
    return f"{head}  {fields}"


def _table(latest: dict[str, tuple[float, dict[str, Any]]], counts: dict[str, int], width: int = 160) -> str:
    now = time.time()
    rows = [f"{'key':<20} {'n':>7} {'age_s':>6}  latest", "-" * min(width, 100)]
    for key in sorted(latest):
        rx, payload = latest[key]
        line = format_line(key, payload)[21:]
        rows.append(f"{key:<20} {counts[key]:>7} {now - rx:>6.2f}  {line}"[:width])
    return "\n".join(rows)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway echo``: the key, the Zenoh session, the output style, ``--state``, when to stop."""
    parser.add_argument("key", nargs="?", default="**", help="key under the prefix, wildcards allowed (default **)")
    parser.add_argument("--prefix", "-p", default="vehicle/car", help="key prefix of the gateway (default vehicle/car)")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh mode (default peer)")
    parser.add_argument(
        "--no-scouting", action="store_true", help="no multicast scouting (default: on without --connect)"
    )
    parser.add_argument("--zenoh-config", help="Zenoh JSON5 configuration file")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="JSON lines: {key, rx_t, payload}")
    out.add_argument("--table", action="store_true", help="latest message per key, redrawn in place")
    parser.add_argument("--state", action="store_true", help="query <prefix>/state once, print it (--json: as JSON)")
    parser.add_argument("--count", "-n", type=int, help="stop after N messages")
    parser.add_argument("--duration", "-d", type=float, help="stop after S seconds")


def main(args: argparse.Namespace) -> int:
    """``inertial-gateway echo``: print the messages under ``<prefix>/<key>``, or with ``--state`` the state reply.

    Returns 1 when ``--count`` messages did not arrive within ``--duration`` or no state reply came, else 0.
    """
    import zenoh

    from ..config import endpoints_problem

    for flag, endpoints in (("--connect", args.connect), ("--listen", args.listen)):
        problem = endpoints_problem(endpoints or ())
        if problem:
            print(f"inertial-gateway echo: {flag}: {problem}", file=sys.stderr)
            return 2
    tls = tls_from_args(args, "inertial-gateway echo")
    if isinstance(tls, int):
        return tls
    try:
        client = GatewayClient(
            connect=args.connect,
            prefix=args.prefix,
            mode=args.mode,
            listen=args.listen,
            multicast_scouting=False if args.no_scouting else None,
            config_file=args.zenoh_config,
            tls=tls,
        )
    except zenoh.ZError as exc:
        print(f"inertial-gateway echo: cannot open the Zenoh session (check --connect / --listen / --mode): {exc}",
              file=sys.stderr)
        return 2
    try:
        if args.state:
            return _print_state(client, args)
        return _echo(client, args)
    finally:
        client.close()


def _print_state(client: GatewayClient, args: argparse.Namespace) -> int:
    deadline = time.monotonic() + (args.duration if args.duration is not None else 3.0)
    while True:
        state = client.state(timeout=max(0.2, min(1.0, deadline - time.monotonic())))
        if state is not None or time.monotonic() >= deadline:
            break
        time.sleep(0.1)  # the route to a peer may not exist yet right after opening the session
    if state is None:
        print(f"inertial-gateway echo: no reply from {client.key('state')}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({k: to_payload(v) for k, v in state.items()}))
    else:
        for key in sorted(state):
            print(format_line(key, to_payload(state[key])))
    return 0


def _echo(client: GatewayClient, args: argparse.Namespace) -> int:
    n = 0
    latest: dict[str, tuple[float, dict[str, Any]]] = {}
    counts: dict[str, int] = {}
    redraw_at = 0.0
    tty = sys.stdout.isatty()
    for item in client.subscribe(args.key, count=args.count, duration=args.duration, raw=True):
        key, payload = item
        rx = time.time()
        n += 1
        if args.json:
            sys.stdout.write(json.dumps({"key": key, "rx_t": rx, "payload": payload}) + "\n")
        elif args.table:
            latest[key] = (rx, payload if isinstance(payload, dict) else {"value": payload})
            counts[key] = counts.get(key, 0) + 1
            if rx >= redraw_at:
                redraw_at = rx + 0.2
                text = _table(latest, counts)
                sys.stdout.write(("\x1b[H\x1b[J" if tty else "") + text + "\n")
        else:
            sys.stdout.write(
                (format_line(key, payload) if isinstance(payload, dict) else f"{key:<20} {payload!r}") + "\n"
            )
        sys.stdout.flush()
    if args.table and latest:
        sys.stdout.write(("\x1b[H\x1b[J" if tty else "") + _table(latest, counts) + "\n")
    return 1 if args.count is not None and n < args.count else 0


def describe(msg: Message) -> str:
    """A line for a parsed message (used by examples)."""
    if isinstance(msg, Diagnostics):
        return format_line(msg.key, msg.data)
    return format_line(msg.key, to_payload(msg))
