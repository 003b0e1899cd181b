"""``inertial-gateway check-config --config gateway.toml``: validate a configuration and print its summary."""

from __future__ import annotations

import argparse

from .common import load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway check-config``."""
    parser.add_argument("--config", "-c", required=True, help="gateway.toml to validate")


def main(args: argparse.Namespace) -> int:
    """Validate the config and print a summary; 0 if valid, 2 (with a message naming file and key) if not."""
    cfg = load_config(args.config)
    if cfg is None:
        return 2
    z = cfg.zenoh
    print(f"{cfg.source}: ok")
    print(f"  vehicle {cfg.vehicle.name!r}, track {cfg.vehicle.track_width_m} m, filter {cfg.filter.kind}")
    print(f"  wheels serial {cfg.wheels_serial.port or '(none)'} @ {cfg.wheels_serial.baud}")
    print(f"  gps serial {cfg.gps_serial.port or '(none)'} @ {cfg.gps_serial.baud} ({cfg.gps_serial.format})")
    print(
        f"  zenoh {z.mode} prefix {z.key_prefix(cfg.vehicle.name)!r} listen {list(z.listen)} connect {list(z.connect)}"
    )
    print(f"  record {'on: ' + cfg.record.dir if cfg.record.enabled else 'off'}")
    return 0
