"""``inertial-gateway replay REC.mcap [--check] [--publish]``: a recording fed back through the core
(`recording.replay`), its report printed.

With ``--publish`` the outputs go out over Zenoh as the daemon's would, under the same rules: a plain listen
endpoint off loopback is refused (exit 2) unless the configuration allows it; ``--ca/--cert/--key`` publish over
mutual TLS with access control (``--reader CN``: who may read; default the configuration's readers), e.g.

    inertial-gateway replay rec.mcap --publish --realtime --listen tls/127.0.0.1:7448 \
        --ca pki/ca.pem --cert pki/car.pem --key pki/car.key --reader viewer
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

from ..config import ConfigError, GatewayConfig, ZenohAccessConfig, ZenohTlsConfig, load_gateway, zenoh_exposure_problem
from ..diagnostics import setup_logging
from ..recording import DEFAULT_IGNORE, RecordingReader, canonical, not_a_recording, replay
from .common import tls_from_args, tls_options, zenoh_endpoint_options

PARENTS = (zenoh_endpoint_options, tls_options)  # --connect / --listen / --ca --cert --key: with --publish

def add_arguments(parser: argparse.ArgumentParser) -> None:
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
    parser.add_argument("--reader", action="append", default=[], metavar="CN",
                        help="with --publish over TLS: a certificate common name that may read (repeatable)")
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


def main(args: argparse.Namespace) -> int:
    """``inertial-gateway replay``: run the recording through `replay` and print the report (``--json``: as JSON).

    Returns 0; 1 if ``--check`` found a difference or nothing to compare; 2 on a bad configuration, a missing
    recording or a file that is not one.
    """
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
    setup_logging(cfg.log_level, "text")  # the core's warnings (a stale wheel, a bad GPS line) with their fields
    publisher = None
    publish = None
    if args.publish:
        from ..zenoh_io import ZenohOutput

        zc = cfg.zenoh
        if args.connect:
            zc = dataclasses.replace(zc, connect=tuple(args.connect))
        if args.listen:
            zc = dataclasses.replace(zc, listen=tuple(args.listen))
        tls = tls_from_args(args, "inertial-gateway replay")
        if isinstance(tls, int):
            return tls
        if tls is not None:
            if not tls.cert:
                print("inertial-gateway replay: --publish over TLS needs --cert and --key (the gateway's)",
                      file=sys.stderr)
                return 2
            zc = dataclasses.replace(zc, tls=ZenohTlsConfig(ca=tls.ca, cert=tls.cert, key=tls.key))
        if args.reader:
            zc = dataclasses.replace(zc, access=ZenohAccessConfig(readers=tuple(args.reader)))
        problem = zenoh_exposure_problem(zc)
        if problem:
            print(f"inertial-gateway replay: --publish: {problem} (or --listen tcp/127.0.0.1:PORT)", file=sys.stderr)
            return 2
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
                + (f"; new keys (not in the recording, not compared) {report.new_keys}" if report.new_keys else "")
            )
            for m in report.mismatches:
                print(f"  {m['key']}[{m['index']}]: recorded {canonical(m['recorded'])}")
                print(f"  {' ' * len(m['key'])}  produced {canonical(m['produced'])}")
            if report.compared == 0:
                print("check: FAILED (the recording holds no outputs to compare)")
            else:
                print("check: OK" if report.ok else "check: FAILED")
    return 0 if not args.check or (report.ok and report.compared > 0) else 1
