"""The one config loader: the shipped example is valid, and every kind of bad value is named with file and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from inertial_gateway import config

ROOT = Path(__file__).resolve().parents[2]


def test_example_config_is_valid_and_complete() -> None:
    cfg = config.load_gateway(ROOT / "config" / "gateway.example.toml")
    assert cfg.vehicle.left.axle_axis == "+z" and cfg.vehicle.right.axle_axis == "-z"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.filter.kind == "kf" and cfg.fusion.mode == "online"


def test_real_drive_vehicle_file_loads(real_drive: Path) -> None:
    v = config.load_vehicle(real_drive / "vehicle.toml")
    assert v.track_width_m == pytest.approx(1.45)
    assert v.left.radius_m == pytest.approx(0.30) and v.right.axle_axis == "-z"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[filter]\nkind = 'ekf'\n", "[filter] kind: must be one of"),
        ("[filter]\nbogus = 1\n", "[filter] bogus: unknown key"),
        ("[wheels.left]\nradius_m = 'big'\n", "[wheels.left] radius_m: expected float"),
        ("[wheels.left]\nradius_m = -0.3\n", "[wheels.left] radius_m: must be in [0.01, 3.0]"),
        ("[vehicle]\ntrack_width_m = 1450\n", "[vehicle] track_width_m: must be in [0.05, 10.0]"),
        ("[wheels.middle]\nradius_m = 0.3\n", "[wheels.middle]: unknown wheel name"),
        ("[wheels.left]\naxle_axis = 'z'\n", "[wheels.left] axle_axis: must be one of"),
        ("[serial.wheels]\nbaud = 'fast'\n", "[serial.wheels] baud: expected int"),
        ("[serial.can]\nport = 'x'\n", "[serial.can]: unknown serial port"),
        ("[zenoh]\nlisten = 'tcp/0.0.0.0:7447'\n", "[zenoh] listen: expected"),
        ("[fusion]\nrobust = 'tukey'\n", "[fusion] robust: must be one of"),
        ("[filter]\nrls_forgetting = 1.5\n", "[filter] rls_forgetting: must be in (0, 1]"),
        ("[telemetry]\nx = 1\n", "[telemetry]: unknown section"),
        ("[wheels.right]\nnode = 0\n", "[wheels.right] node: both wheels"),
        ("[filter\nkind = 'kf'\n", "not valid TOML"),
        ("vehicle = 5\n", "[vehicle]: must be a table"),
        ("[zenoh]\nlisten = ['garbage']\n", "[zenoh] listen: 'garbage' is not a Zenoh endpoint"),
        ("[zenoh]\nconnect = ['tcp/192.0.2.10']\n", "[zenoh] connect: 'tcp/192.0.2.10': the address must be host:port"),
        ("[zenoh]\nmode = 'client'\nmulticast_scouting = false\n", "[zenoh] connect: mode 'client'"),
    ],
)
def test_bad_values_name_file_and_key(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "gateway.toml"
    path.write_text(text)
    with pytest.raises(config.ConfigError) as exc:
        config.load_gateway(path)
    assert str(path) in str(exc.value)
    assert needle in str(exc.value)


def test_unreadable_files_are_config_errors(tmp_path: Path) -> None:
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[vehicle]\nname = 'caf\xe9'\n")
    with pytest.raises(config.ConfigError, match="not UTF-8"):
        config.load_gateway(bad)
    with pytest.raises(config.ConfigError, match="is a directory"):
        config.load_gateway(tmp_path)


@pytest.mark.parametrize("missing", ["track_width_m", "right radius_m", "left axle_axis"])
def test_drive_vehicle_file_must_give_the_geometry(tmp_path: Path, real_drive: Path, missing: str) -> None:
    """interchange.md's vehicle.toml gives the track width and both wheels' radius and axle axis: another
    vehicle's defaults would give wrong speeds without a word (a gateway.toml may leave them to the defaults)."""
    lines = (real_drive / "vehicle.toml").read_text().splitlines()
    section, key = "", missing.split()[-1]
    want = {"track_width_m": "vehicle", "right radius_m": "wheels.right", "left axle_axis": "wheels.left"}[missing]
    kept = []
    for line in lines:
        if line.strip().startswith("["):
            section = line.strip().strip("[]")
        if not (section == want and line.split("=")[0].strip() == key):
            kept.append(line)
    path = tmp_path / "vehicle.toml"
    path.write_text("\n".join(kept) + "\n")
    with pytest.raises(config.ConfigError, match=rf"\[{want}\] {key}: missing"):
        config.load_vehicle(path)


def test_missing_file() -> None:
    with pytest.raises(config.ConfigError, match="file not found"):
        config.load_gateway("/nonexistent/gateway.toml")


def test_example_config_lists_every_key() -> None:
    """config/gateway.example.toml documents every key of the schema (so a new key cannot go undocumented)."""
    import dataclasses
    import tomllib

    doc = tomllib.loads((ROOT / "config" / "gateway.example.toml").read_text())
    sections = {
        "vehicle": (config.VehicleConfig, doc["vehicle"]),
        "wheels.left": (config.WheelConfig, doc["wheels"]["left"]),
        "filter": (config.FilterConfig, doc["filter"]),
        "serial.wheels": (config.SerialPortConfig, doc["serial"]["wheels"]),
        "zenoh": (config.ZenohConfig, doc["zenoh"]),
        "fusion": (config.FusionConfig, doc["fusion"]),
        "record": (config.RecordConfig, doc["record"]),
    }
    text = (ROOT / "config" / "gateway.example.toml").read_text()
    for name, (cls, table) in sections.items():
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(f.default_factory() if callable(f.default_factory) else None):
                continue
            if f.name == "name" and name != "vehicle":
                continue
            assert f.name in table or f"# {f.name} =" in text, f"[{name}] {f.name} is not in the example config"
