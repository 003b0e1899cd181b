"""The `inertial-gateway` command line (also ``python -m inertial_gateway``): one entry point, each subcommand a
module of `commands`.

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
from types import ModuleType

from . import __version__
from .commands import COMMANDS


def _load(command: str) -> ModuleType:
    return importlib.import_module(f"inertial_gateway.commands.{COMMANDS[command][0]}")


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The full parser; only the chosen subcommand's options are loaded from its module."""
    parser = argparse.ArgumentParser(
        prog="inertial-gateway",
        description="Wheel odometry from rim-mounted inertial speed sensors (Shah et al.): gateway daemon and tools.",
    )
    parser.add_argument("--version", action="version", version=f"inertial-gateway {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, summary) in COMMANDS.items():
        if name == command:
            module = _load(name)
            parents = [make() for make in getattr(module, "PARENTS", ())]
            sp = sub.add_parser(name, help=summary, description=summary, parents=parents)
            module.add_arguments(sp)
        else:
            sub.add_parser(name, help=summary, description=summary)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``inertial-gateway``: parse ``argv`` (default ``sys.argv[1:]``), run the subcommand's
    ``main``; returns its exit status (2 without a subcommand, 130 on Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(_load(args.command).main(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # stdout closed early (`... | head`): not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush does not fail again
        return 0


if __name__ == "__main__":
    sys.exit(main())
