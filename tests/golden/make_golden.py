"""Writes the outputs of `process` and the recording that tests/python/test_golden.py compares against, bit for bit.

First written by the code before the package was laid out in layers (issue 13), to show that the move changed no
output; written again when issue 12 changed the outputs on purpose (in-plane heading, self-calibration, the
harder simulator, the calibration key). Run it again only when an output is meant to change, and say so in the
commit:

    .venv/bin/python tests/golden/make_golden.py

Each case: a drive (two seeded simulated drives, made here by `simulate`, and the real drive `wid-trial10`), processed
with `--no-plots`; `speeds.csv`, `odometry.csv`, `trajectory.csv` kept gzip-compressed, and `report.json` without the
wall-clock figures (`timings`, the fusion's update times). The simulated drives' own files are kept as SHA-256 sums.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
SHARED_DATA = HERE.parents[2] / "shared" / "data"
# name -> simulate arguments (None: a real drive under ../shared/data)
CASES: dict[str, list[str] | None] = {
    "sim-short-seed3": ["--scenario", "short", "--seed", "3"],
    "sim-husky-seed1": ["--scenario", "husky-loop", "--seed", "1", "--duration-scale", "0.3", "--rate-hz", "400"],
    "wid-trial10": None,
}
OUTPUTS = ("speeds.csv", "odometry.csv", "trajectory.csv")
WALL_CLOCK = (("timings",), ("fusion", "update_ms"), ("fusion", "init_update_ms"))


def cli(*args: str) -> None:
    """Runs ``inertial-gateway ARGS`` in a fresh interpreter (as a user does); fails on a non-zero exit."""
    subprocess.run([sys.executable, "-m", "inertial_gateway", *args], check=True, capture_output=True)


def drive_dir(name: str, work: Path) -> Path:
    """The drive of case ``name``: simulated into ``work`` or the stored real drive."""
    sim_args = CASES[name]
    if sim_args is None:
        return SHARED_DATA / name
    out = work / name
    cli("simulate", *sim_args, "--out", str(out))
    return out


def sha256_files(folder: Path) -> dict[str, str]:
    """SHA-256 of every file in ``folder`` by name."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def stable_report(path: Path, drive: Path) -> dict[str, Any]:
    """report.json without its wall-clock figures, and with the drive folder's name instead of its path."""
    report = json.loads(path.read_text())
    for keys in WALL_CLOCK:
        node = report
        for k in keys[:-1]:
            node = node.get(k, {})
        node.pop(keys[-1], None)
    if report.get("drive") == str(drive):
        report["drive"] = drive.name
    return report


def process(drive: Path, out: Path) -> None:
    """``process DRIVE --out OUT --no-plots`` with the defaults."""
    cli("process", str(drive), "--out", str(out), "--no-plots", "--progress", "off")


RECORDING = HERE / "recording.mcap"


def write_recording(path: Path) -> int:
    """3 s of synthetic wheel frames and NMEA through the daemon's core, recorded like the daemon (inputs and
    outputs: tests/python/test_recording.py's helpers); returns the number of outputs."""
    sys.path.insert(0, str(HERE.parent / "python"))
    import test_recording

    from inertial_gateway.config import GatewayConfig

    reads, _ = test_recording._synthetic_streams(3.0)
    return test_recording._record_like_the_daemon(path, reads, GatewayConfig())


def main() -> int:
    print(f"wrote {RECORDING}: {write_recording(RECORDING)} outputs")
    for name, sim_args in CASES.items():
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            drive = drive_dir(name, work)
            out = work / "out"
            process(drive, out)
            dest = HERE / name
            dest.mkdir(exist_ok=True)
            for f in OUTPUTS:
                (dest / f"{f}.gz").write_bytes(gzip.compress((out / f).read_bytes(), mtime=0))
            (dest / "report.json").write_text(json.dumps(stable_report(out / "report.json", drive), indent=1) + "\n")
            if sim_args is not None:
                (dest / "drive.sha256.json").write_text(json.dumps(sha256_files(drive), indent=1) + "\n")
        print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
