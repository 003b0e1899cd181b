"""The `inertial-gateway` command line: one entry point, each subcommand implemented in its own module.

Only the module of the chosen subcommand is imported, so `inertial-gateway echo` does not load GTSAM.
Exit codes: 0 success, 1 runtime failure, 2 bad usage, configuration or input (with a message naming the file
and the key or line).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

# subcommand -> (module, summary, name of its add_*_arguments / main_* functions)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "run": ("daemon", "run the gateway daemon: serial in, estimation and fusion, Zenoh out", "run"),
    "check-config": ("daemon", "validate a gateway.toml and exit", "check_config"),
    "simulate": ("sim", "simulate a drive (interchange layout) or play it into pseudo-terminals", "simulate"),
    "process": ("process", "process a recorded drive offline (interchange layout)", "process"),
    "record": ("recording", "run the daemon and record every raw byte and output into MCAP", "record"),
    "replay": ("recording", "feed an MCAP recording back through the pipeline", "replay"),
    "export": ("recording", "write an MCAP recording as a drive in the interchange layout", "export"),
    "decode": ("decode", "decode a raw capture (wheel frames, NMEA, VectorNav) to JSON lines", "decode"),
    "echo": ("echo", "print what the gateway publishes over Zenoh", "echo"),
}


def _load(command: str) -> tuple[object, str]:
    module_name, _, func = COMMANDS[command]
    return importlib.import_module(f"inertial_gateway.{module_name}"), func


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The full parser; only the chosen subcommand's options are loaded from its module."""
    parser = argparse.ArgumentParser(
        prog="inertial-gateway",
        description="Wheel odometry from rim-mounted inertial speed sensors (Shah et al.): gateway daemon and tools.",
    )
    from inertial_gateway import __version__

    parser.add_argument("--version", action="version", version=f"inertial-gateway {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, summary, _) in COMMANDS.items():
        sp = sub.add_parser(name, help=summary, description=summary)
        if name == command:
            module, func = _load(name)
            add = getattr(module, f"add_{func}_arguments", None)
            if add is not None:
                add(sp)
            elif name == "check-config":
                sp.add_argument("--config", "-c", required=True, help="gateway.toml to validate")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``inertial-gateway``: parse ``argv`` (default ``sys.argv[1:]``), run the subcommand's
    ``main_<name>``; returns its exit status (2 without a subcommand, 130 on Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module, func = _load(args.command)
    run = getattr(module, f"main_{func}")
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # stdout closed early (`... | head`): not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush does not fail again
        return 0


if __name__ == "__main__":
    sys.exit(main())
