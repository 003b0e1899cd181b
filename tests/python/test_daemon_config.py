"""Start-up validation of gateway.toml: `run` and `check-config` fail with exit code 2 and a message naming the key
and the file; a good file passes `check-config`; the Zenoh config built from [zenoh] is what Zenoh gets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from inertial_gateway.config import parse_gateway
from inertial_gateway.zenoh_io import build_zenoh_config

GOOD = """
[vehicle]
name = "testcar"
[serial.wheels]
port = "/dev/null-wheels"
[serial.gps]
port = "/dev/null-gps"
format = "nmea"
[zenoh]
listen = ["tcp/127.0.0.1:0"]
multicast_scouting = false
[record]
enabled = false
"""


def _run(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], check=False, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    ("snippet", "needles"),
    [
        ('[filter]\nkind = "ekf"\n', ["[filter] kind", "'kf', 'rls'", "'ekf'"]),
        ('[zenoh]\nlisten_on = ["tcp/0.0.0.0:7447"]\n', ["[zenoh] listen_on", "unknown key"]),
        ('[serial.wheels]\nbaud = "fast"\n', ["[serial.wheels] baud", "'fast'"]),
        ("[zenoh]\ndrop_wait_us = -5\n", ["[zenoh] drop_wait_us", "-5"]),
        ("[wheels.left]\nradius_m = 0.0\n", ["[wheels.left] radius_m", "must be in [0.01, 3.0]"]),
        ("[gateway]\nx = 1\n", ["[gateway]", "unknown section"]),
        ("[vehicle\nname = 1\n", ["not valid TOML"]),
    ],
)
def test_bad_config_fails_at_start_naming_key_and_file(tmp_path: Path, snippet: str, needles: list[str]) -> None:
    bad = tmp_path / "gateway.toml"
    bad.write_text(snippet)
    for argv in (
        ["-m", "inertial_gateway", "run", "--config", str(bad)],
        ["-m", "inertial_gateway.cli", "run", "--config", str(bad)],
        ["-m", "inertial_gateway.cli", "check-config", "--config", str(bad)],
    ):
        proc = _run(*argv)
        assert proc.returncode == 2, (argv, proc.returncode, proc.stderr)
        assert str(bad) in proc.stderr, proc.stderr
        for needle in needles:
            assert needle in proc.stderr, (needle, proc.stderr)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    proc = _run("-m", "inertial_gateway.cli", "check-config", "--config", str(tmp_path / "nope.toml"))
    assert proc.returncode == 2 and "nope.toml: file not found" in proc.stderr


def test_good_config_passes_check_config(tmp_path: Path) -> None:
    good = tmp_path / "gateway.toml"
    good.write_text(GOOD)
    proc = _run("-m", "inertial_gateway.cli", "check-config", "--config", str(good))
    assert proc.returncode == 0, proc.stderr
    assert "ok" in proc.stdout and "vehicle/testcar" in proc.stdout and "/dev/null-wheels" in proc.stdout


def test_record_into_an_unwritable_path_stops_at_start(tmp_path: Path) -> None:
    """`record --out` asks for a recording: when it cannot be opened the daemon stops (exit 1) instead of running
    on without one; with [record] enabled it runs on and says recording is disabled."""
    good = tmp_path / "gateway.toml"
    good.write_text(GOOD)
    (tmp_path / "a_file").write_text("")
    proc = _run("-m", "inertial_gateway.cli", "record", "--config", str(good), "--out",
                str(tmp_path / "a_file" / "x.mcap"))
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    assert "cannot open the recorder" in proc.stderr and "x.mcap" in proc.stderr


def test_zenoh_config_from_gateway_keys() -> None:
    cfg = parse_gateway(
        {
            "zenoh": {
                "mode": "client",
                "connect": ["tcp/10.0.0.2:7447"],
                "multicast_scouting": False,
                "drop_wait_us": 50,
            }
        }
    )
    conf = build_zenoh_config(cfg.zenoh)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop")) == 50
    # a client does not get the default listen endpoint
    assert "0.0.0.0:7447" not in conf.get_json("listen/endpoints")
    # the default is a peer listening on TCP 7447 on loopback only (issue 14: other interfaces need TLS)
    default = build_zenoh_config(parse_gateway({}).zenoh)
    assert json.loads(default.get_json("mode")) == "peer"
    assert json.loads(default.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_zenoh_config_file_is_the_base_and_gateway_keys_override(tmp_path: Path) -> None:
    f = tmp_path / "zenoh.json5"
    f.write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:17999"] }, scouting: { multicast: { enabled: false } } }'
    )
    cfg = parse_gateway({"zenoh": {"config_file": str(f), "connect": ["tcp/127.0.0.1:18000"]}})
    conf = build_zenoh_config(cfg.zenoh)
    # the file's own listen endpoint stays (the gateway key was left at its default)
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17999"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:18000"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(zenoh.ZError):
        build_zenoh_config(parse_gateway({"zenoh": {"config_file": str(bad)}}).zenoh)
