"""``inertial-gateway simulate``: a simulated drive (`sim.model.simulate`) written in the interchange layout, or
played in real time into pseudo-terminals (`sim.player.play_drive`)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from ..sim.model import ODR_TABLE_HZ, SCENARIOS, simulate, write_drive


def _float_in(lo: float, hi: float) -> Callable[[str], float]:
    """An argparse type: a float in [lo, hi] (argparse then reports a bad value and exits 2)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo:g} .. {hi:g}, got {text}")
        return v

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway simulate``."""
    parser.add_argument("--scenario", default="husky-loop", choices=sorted(SCENARIOS), help="built-in scenario (default husky-loop)")
    parser.add_argument("--out", help="write the drive (interchange layout with truth) into this folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random source (default 0)")
    parser.add_argument("--rate-hz", type=_float_in(10.0, 20_000.0), default=1660.0,
                        help="gyro rate per wheel, 10 .. 20000 (default 1660)")
    parser.add_argument("--duration-scale", type=_float_in(0.01, 100.0), default=1.0,
                        help="scale straights and standstills, 0.01 .. 100 (default 1)")
    parser.add_argument("--no-gps-speed", action="store_true",
                        help="gps.csv without the Doppler speed_m_s, course_deg columns (a positions-only receiver)")
    parser.add_argument("--serial", action="store_true", help="play the drive in real time into pseudo-terminals")
    parser.add_argument("--ports-file", help="--serial: write the pty paths (JSON) here")
    parser.add_argument("--gps-format", choices=("nmea", "vectornav"), default="nmea", help="--serial: GPS port format")
    parser.add_argument("--duration", type=float, default=None, help="--serial: stop after this many seconds")
    parser.add_argument(
        "--wait-reader-s",
        type=float,
        default=10.0,
        help="--serial: wait up to this long for both ports to be opened before playing (0: no wait)",
    )
    parser.add_argument("--start-s", type=float, default=0.0, help="--serial: start playing at this drive time")


def main(args: argparse.Namespace) -> int:
    """``inertial-gateway simulate``: write a drive, or play it into pseudo-terminals (``--serial``)."""
    if not args.serial and not args.out:
        print("simulate: give --out DRIVE (or --serial)")
        return 2
    if args.serial and round(args.rate_hz) not in ODR_TABLE_HZ:
        print(f"simulate: --serial needs a gyro rate of the protocol's ODR table {ODR_TABLE_HZ}, got {args.rate_hz}")
        return 2
    t0 = time.perf_counter()
    drive = simulate(
        args.scenario, seed=args.seed, rate_hz=args.rate_hz, duration_scale=args.duration_scale, keep_components=False
    )
    t1 = time.perf_counter()
    print(
        f"simulated {drive.scenario} (seed {drive.seed}): {drive.duration_s:.1f} s, "
        f"{drive.meta['path_length_m']:.0f} m, {len(drive.imu.t)} IMU samples, {len(drive.gps_t)} GPS epochs "
        f"in {t1 - t0:.1f} s",
        flush=True,
    )
    if args.out:
        write_drive(drive, args.out, gps_speed=not args.no_gps_speed)
        print(f"wrote {args.out} in {time.perf_counter() - t1:.1f} s", flush=True)
    if args.serial:
        from ..sim.player import play_drive

        return play_drive(
            drive,
            ports_file=args.ports_file,
            gps_format=args.gps_format,
            duration_s=args.duration,
            wait_reader_s=args.wait_reader_s,
            start_s=args.start_s,
        )
    return 0
