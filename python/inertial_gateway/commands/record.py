"""``inertial-gateway record --config gateway.toml --out FILE.mcap``: the daemon with recording forced on."""

from __future__ import annotations

import argparse

from .common import log_options
from .run import run_daemon

PARENTS = (log_options,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway record``: ``--config``, ``--out``, ``--chunk-s`` (beside run's log options)."""
    parser.add_argument("--config", "-c", required=True, help="gateway.toml")
    parser.add_argument("--out", "-o", required=True, help="MCAP file to record into")
    parser.add_argument("--chunk-s", type=float, help="close a chunk at least this often (default: [record] chunk_s)")


def main(args: argparse.Namespace) -> int:
    """Run the daemon (`run.run_daemon`) recording into ``--out``; its exit code."""
    return run_daemon(args.config, args.log_level, args.log_format, str(args.out), args.chunk_s)
