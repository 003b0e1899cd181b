"""`process` gives, bit for bit, the outputs written by the code before the package was laid out in layers (issue 13).

The files under tests/golden/ were written by tests/golden/make_golden.py; see there for when to write them again.
"""

from __future__ import annotations

import gzip
import importlib.util
import json
import sys
from pathlib import Path

import pytest

GOLDEN = Path(__file__).resolve().parents[1] / "golden"
_spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
assert _spec is not None and _spec.loader is not None
make_golden = importlib.util.module_from_spec(_spec)
sys.modules["make_golden"] = make_golden
_spec.loader.exec_module(make_golden)


@pytest.mark.parametrize("name", list(make_golden.CASES))
def test_process_outputs_identical_to_golden(name: str, tmp_path: Path) -> None:
    want = GOLDEN / name
    drive = make_golden.drive_dir(name, tmp_path)
    if make_golden.CASES[name] is not None:
        assert make_golden.sha256_files(drive) == json.loads((want / "drive.sha256.json").read_text()), (
            "simulate wrote another drive than the golden one"
        )
    out = tmp_path / "out"
    make_golden.process(drive, out)
    for f in make_golden.OUTPUTS:
        got = (out / f).read_bytes()
        expected = gzip.decompress((want / f"{f}.gz").read_bytes())
        assert got == expected, f"{name}/{f} differs from the golden output"
    assert make_golden.stable_report(out / "report.json", drive) == json.loads((want / "report.json").read_text())


def test_replay_check_of_a_recording_made_by_earlier_code() -> None:
    """tests/golden/recording.mcap: 3 s of synthetic wheel frames and NMEA through the daemon's core, recorded
    (inputs and outputs) by earlier code (make_golden.py); replaying it must reproduce every output."""
    from inertial_gateway.cli import main

    assert main(["replay", str(make_golden.RECORDING), "--check"]) == 0
