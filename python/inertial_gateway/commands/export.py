"""``inertial-gateway export REC.mcap --out DRIVE``: a recording written as a drive (`recording.export_drive`);
``--format ros2 --out BAG.mcap``: its outputs as a ROS 2 bag (`recording.export_ros2_bag` with `ros2.Ros2Mapper`)."""

from __future__ import annotations

import argparse
import json
import sys

from ..config import ConfigError, load_gateway, load_vehicle
from ..recording import export_drive, export_ros2_bag, not_a_recording


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway export``: the recording, ``--out``, a vehicle override, ``--gps-format``."""
    parser.add_argument("recording", help="MCAP recording (a kill -9 truncated one is fine)")
    parser.add_argument("--out", "-o", required=True,
                        help="output drive folder (interchange layout); with --format ros2 the bag (BAG.mcap: one "
                        "MCAP file, else a rosbag2 folder)")
    parser.add_argument("--format", choices=("drive", "ros2"), default="drive",
                        help="drive: the raw input as a drive; ros2: the outputs as ROS 2 messages (the [ros2] "
                        "topics and frames of the recorded configuration, or of --config)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--vehicle", help="vehicle.toml to use instead of the recorded configuration's vehicle")
    group.add_argument("--config", "-c", help="gateway.toml whose vehicle to use instead of the recorded one")
    parser.add_argument("--gps-format", choices=("nmea", "vectornav"), help="override the recorded GPS format")


def main(args: argparse.Namespace) -> int:
    """``inertial-gateway export``: write the recording as a drive folder (`export_drive`) and print its summary.

    Returns 0, or 2 on a bad configuration or a missing recording.
    """
    try:
        vehicle = None
        if args.vehicle:
            vehicle = load_vehicle(args.vehicle)
        elif args.config:
            vehicle = load_gateway(args.config).vehicle
    except ConfigError as exc:
        print(f"inertial-gateway export: {exc}", file=sys.stderr)
        return 2
    problem = not_a_recording(args.recording)
    if problem:
        print(f"inertial-gateway export: {args.recording}: {problem}", file=sys.stderr)
        return 2
    if args.format == "ros2":
        return _ros2(args)
    summary = export_drive(args.recording, args.out, vehicle=vehicle, gps_format=args.gps_format)
    print(json.dumps(summary, indent=2, default=str))
    return 0


def _ros2(args: argparse.Namespace) -> int:
    """``--format ros2``: the recorded configuration's [ros2] settings (or --config's), vehicle override applied."""
    import dataclasses

    from ..config import GatewayConfig
    from ..recording import RecordingReader
    from ..ros2 import Ros2Mapper

    try:
        cfg = load_gateway(args.config) if args.config else (RecordingReader(args.recording).config() or GatewayConfig())
        if args.vehicle:
            cfg = dataclasses.replace(cfg, vehicle=load_vehicle(args.vehicle))
    except ConfigError as exc:
        print(f"inertial-gateway export: {exc}", file=sys.stderr)
        return 2
    summary = export_ros2_bag(args.recording, args.out, Ros2Mapper(cfg))
    print(json.dumps(summary, indent=2, default=str))
    return 0
