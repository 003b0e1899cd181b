"""Options shared by several commands, each a parent parser (``parents=[...]``) so that they read the same
everywhere; and the one way a command reports a bad configuration."""

from __future__ import annotations

import argparse
import sys

from ..config import ConfigError, GatewayConfig, load_gateway

LOG_FORMATS = ("auto", "json", "text")
LOG_LEVELS = ("debug", "info", "warning", "error")


def log_options() -> argparse.ArgumentParser:
    """``--log-format`` and ``--log-level`` of the commands that run the daemon (run, record)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default="auto",
        help="log lines on stderr: JSON (default when not a terminal, e.g. under systemd) or text",
    )
    p.add_argument("--log-level", choices=LOG_LEVELS, default=None, help="override [logging] level")
    return p


def zenoh_endpoint_options() -> argparse.ArgumentParser:
    """``--connect`` / ``--listen`` Zenoh endpoints (repeatable) of the commands that open a session of their own."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--connect", "-e", action="append", help="Zenoh endpoint to connect to, e.g. tcp/car:7447 (repeatable)")
    p.add_argument("--listen", "-l", action="append", help="Zenoh endpoint to listen on (repeatable)")
    return p


def load_config(path: str) -> GatewayConfig | None:
    """The gateway.toml at ``path``, or None after printing the configuration error (it names file and key)."""
    try:
        return load_gateway(path)
    except ConfigError as exc:
        print(f"inertial-gateway: configuration error: {exc}", file=sys.stderr)
        return None
