"""``inertial-gateway run --config gateway.toml``: the gateway daemon (`daemon.Daemon`) until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse

from .common import load_config, log_options

PARENTS = (log_options,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway run`` (beside the log options)."""
    parser.add_argument("--config", "-c", required=True, help="gateway.toml")
    parser.add_argument(
        "--record",
        dest="record_path",
        default=None,
        metavar="PATH",
        help="record into this MCAP file (overrides [record])",
    )


def main(args: argparse.Namespace) -> int:
    """Run the daemon until SIGINT/SIGTERM; exit 0 then, 2 on a bad config, 1 if start-up fails."""
    return run_daemon(args.config, args.log_level, args.log_format, args.record_path)


def run_daemon(config: str, log_level: str | None, log_format: str, record_path: str | None = None,
               record_chunk_s: float | None = None) -> int:
    """The daemon of ``config`` with logging set up; ``record_path`` forces recording into that file (``record``)."""
    cfg = load_config(config)
    if cfg is None:
        return 2
    from ..daemon import Daemon
    from ..diagnostics import setup_logging

    setup_logging(log_level or cfg.log_level, log_format)
    return Daemon(cfg, record_path=record_path, record_chunk_s=record_chunk_s).run()
