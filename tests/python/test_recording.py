"""MCAP recording: round trip, time-based chunks, a writer killed with SIGKILL, truncation, export and replay."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from inertial_gateway.config import GatewayConfig, VehicleConfig, WheelConfig
from inertial_gateway.recording import (
    Recorder,
    RecordingReader,
    canonical,
    ns_to_t,
    read_metadata,
    read_recording,
    replay,
    t_to_ns,
)

T0 = 1_718_000_000.123456  # a real host clock reading (June 2024)
ROOT = Path(__file__).resolve().parents[2]

WRITER = r"""
import sys, time
from inertial_gateway.recording import Recorder
path, chunk_s, write_s = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
r = Recorder(path, chunk_s=chunk_s)
t_end = time.time() + write_s
i = 0
while time.time() < t_end:
    t = time.time()
    r.raw("raw/wheels", t, i.to_bytes(4, "little") * 8)
    if i % 10 == 0:
        r.output("odometry", t, {"t": t, "x_m": float(i)})
    i += 1
    if i % 25 == 0:
        print(f"{t!r} {i}", flush=True)
    time.sleep(0.002)
print(f"idle {i}", flush=True)
time.sleep(120)
"""


def _payloads(t: float) -> dict[str, dict]:
    return {
        "wheels/left/speed": {
            "t": t,
            "t_host": t,
            "seq": 0,
            "wheel": "left",
            "omega_rad_s": 12.5,
            "bias_rad_s": -0.002,
            "speed_m_s": 2.06,
            "lost_packets": 0,
        },
        "odometry": {"t": t, "x_m": 691000.5, "y_m": 5334000.25, "yaw_enu": 0.5, "v_m_s": 2.0, "frame": "utm"},
        "pose": {
            "t": t,
            "x_m": 1.0,
            "y_m": 2.0,
            "yaw_enu": -3.0,
            "sigma_x_m": 0.5,
            "sigma_y_m": 0.5,
            "sigma_yaw_rad": 0.01,
            "source": "gps",
            "zone": 32,
            "north": True,
        },
        "gps": {"t": t, "lat_deg": 48.1, "lon_deg": 11.5, "fix_quality": 1, "hdop": None, "zone": 32, "north": True},
        "heading": {"t": t, "yaw_enu": 1.0, "source": "HDT", "t_utc_s": None},
        "diagnostics": {"t": t, "wheels": {"left": {"samples": 10}}, "decoder": {"frames_ok": 3}},
    }


def test_host_time_round_trip_is_exact() -> None:
    rng = np.random.default_rng(0)
    for t in rng.uniform(2.0**23, 4e9, 20000):
        assert ns_to_t(t_to_ns(float(t))) == float(t)
    # the exact nearest ns, ties to even, as exact rational arithmetic gives it (sub-ns values and halves too)
    for t in [*rng.uniform(-10.0, 10.0, 2000), 0.5e-9, 1.5e-9, 2.5e-9, -0.5e-9, 1e-12, 1797115022.6572]:
        assert t_to_ns(float(t)) == round(Fraction(float(t)) * 1_000_000_000)


def test_round_trip_metadata_and_foxglove_layout(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    cfg = GatewayConfig(vehicle=VehicleConfig(name="rover", track_width_m=1.45, left=WheelConfig(radius_m=0.3)))
    written = []
    with Recorder(path, chunk_s=0.05, config=cfg) as rec:
        for k in range(60):
            t = T0 + k * 0.01 + k * 1e-7
            data = bytes([k]) * (k % 7) + b"\x00"
            rec.raw("wheels", t, data)
            written.append(("raw", "raw/wheels", t, data))
            rec.raw("raw/gps", t, b"$GPGGA,...\r\n")
            written.append(("raw", "raw/gps", t, b"$GPGGA,...\r\n"))
            rec.tick(t)
            written.append(("raw", "raw/tick", t, b""))
            for key, payload in _payloads(t).items():
                rec.output(key, t, payload)
                written.append(("output", key, t, payload))
            if k == 30:
                time.sleep(0.08)  # let a chunk close on time
        nan_payload = {"t": T0, "x_m": float("nan"), "y_m": np.float64(2.5), "v": np.array([1.0, 2.0])}
        rec.output("odometry", T0, nan_payload)
        written.append(("output", "odometry", T0, {"t": T0, "x_m": None, "y_m": 2.5, "v": [1.0, 2.0]}))
    reader = RecordingReader(path)
    got = [tuple(r) for r in reader]
    assert got == written  # bytes, payloads and host times (bit for bit) in write order
    assert reader.complete and reader.error is None
    assert reader.channels["raw/wheels"] == {"format": "frames"} and reader.channels["raw/gps"] == {"format": "nmea"}
    meta = read_metadata(path)["inertial-gateway"]
    assert json.loads(meta["config_json"])["vehicle"]["name"] == "rover"
    restored = reader.config()
    assert restored is not None and restored.vehicle == cfg.vehicle and restored.filter == cfg.filter
    # the standard MCAP reader sees what Foxglove needs: JSON-schema'd json channels, schema-less raw channels
    with open(path, "rb") as fh:
        mr = make_reader(fh)
        summary = mr.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"raw/wheels", "raw/gps", "raw/tick", *_payloads(0.0)}
        for key in _payloads(0.0):
            ch = channels[key]
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            doc = json.loads(schema.data)
            assert doc["type"] == "object" and "t" in doc["properties"]
        assert channels["raw/wheels"].schema_id == 0
        assert len(summary.chunk_indexes) >= 2
        n = sum(1 for _ in mr.iter_messages(topics=["gps"]))
        assert n == 60


def test_chunks_close_on_host_time(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    with Recorder(path, chunk_s=0.1) as rec:
        t_end = time.monotonic() + 0.65
        while time.monotonic() < t_end:
            rec.raw("raw/wheels", time.time(), b"x" * 20)
            time.sleep(0.005)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    spans = [(c.message_end_time - c.message_start_time) / 1e9 for c in summary.chunk_indexes]
    assert len(spans) >= 5
    assert max(spans) < 0.1 + 0.05  # no chunk holds much more than chunk_s of host time


def _start_writer(path: Path, chunk_s: float, write_s: float) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"))
    return subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), str(chunk_s), str(write_s)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )


def _check_contiguous(path: Path) -> list[float]:
    reader = RecordingReader(path)
    ts, idx = [], []
    for rec in reader:
        if rec.channel == "raw/wheels":
            ts.append(rec.t_host)
            idx.append(int.from_bytes(rec.data[:4], "little"))
    assert not reader.complete and reader.error is not None  # no footer after kill -9, and no exception
    assert idx == list(range(len(idx)))  # whole chunks only: nothing missing in between
    return ts


def test_sigkill_while_writing_loses_at_most_about_one_second(tmp_path: Path) -> None:
    path = tmp_path / "k.mcap"
    chunk_s = 0.5
    proc = _start_writer(path, chunk_s, write_s=30.0)
    assert proc.stdout is not None
    last_t = None
    t_start = time.monotonic()
    for line in proc.stdout:
        last_t = float(line.split()[0])
        if time.monotonic() - t_start > 2.5:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    assert last_t is not None
    ts = _check_contiguous(path)
    assert len(ts) > 100
    # everything up to about chunk_s (plus the flusher's period and scheduling) before the kill is there
    assert ts[-1] >= last_t - (chunk_s + 0.5)


def test_sigkill_while_idle_loses_nothing(tmp_path: Path) -> None:
    path = tmp_path / "i.mcap"
    chunk_s = 0.3
    proc = _start_writer(path, chunk_s, write_s=0.6)
    assert proc.stdout is not None
    total = None
    for line in proc.stdout:
        if line.startswith("idle"):
            total = int(line.split()[1])
            break
    time.sleep(chunk_s + 0.4)  # no new message: the background flusher must close the open chunk
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    assert total is not None and total > 50
    ts = _check_contiguous(path)
    assert len(ts) == total


def test_truncated_at_every_offset_reads_a_prefix(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    with Recorder(path, chunk_s=10.0) as rec:
        for k in range(40):
            rec.raw("raw/wheels", T0 + k, bytes(range(k % 50)))
            rec.output("gps", T0 + k, {"t": T0 + k, "lat_deg": 1.0 * k})
            if k % 5 == 4:
                rec.flush()  # a chunk per 5 epochs
    full = list(read_recording(path))
    data = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    seen_lengths = set()
    for cut in range(0, len(data), 7):
        cut_path.write_bytes(data[:cut])
        got = list(read_recording(cut_path))  # must never raise
        assert got == full[: len(got)]
        seen_lengths.add(len(got))
    assert len(seen_lengths) >= 8  # 8 chunks: each complete chunk adds its records
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    reader = RecordingReader(garbage)
    assert list(reader) == [] and reader.error is not None


# ------------------------------------------------------------------------------------------- export and replay


def _synthetic_streams(seconds: float = 4.0, omega: float = 10.0,
                       speed_knots: float = 0.5) -> tuple[list[tuple[float, str, bytes]], dict]:
    """Wheel receiver frames (speedcore.FrameEncoder, two nodes at 1660 Hz with clock offsets and drift, both
    wheels rolling at ``omega`` rad/s) and NMEA at 5 Hz (RMC speed ``speed_knots``), cut into reads every 10 ms as a
    serial port delivers them; returns (t_host, channel, bytes) reads."""
    from inertial_gateway import speedcore

    rng = np.random.default_rng(1)
    odr, per_packet = 1660.0, 4
    truth = {"offset": {0: 1000.0, 1: 2500.0}, "drift": {0: 20e-6, 1: -35e-6}}
    reads: list[tuple[float, str, bytes]] = []
    encoders = {n: speedcore.FrameEncoder(n) for n in (0, 1)}
    pending: list[tuple[float, str, bytes]] = []
    n_packets = int(seconds * odr / per_packet)
    last_arrival = {0: 0.0, 1: 0.0}
    for k in range(n_packets):
        for node in (0, 1):
            t_host_first = T0 + k * per_packet / odr
            t_node = (t_host_first - T0) * (1 + truth["drift"][node]) + truth["offset"][node]
            gyro = np.zeros((per_packet, 3))
            gyro[:, 2] = omega if node == 0 else -omega
            gyro += rng.normal(0, 0.01, gyro.shape)
            frame = encoders[node].encode(int(t_node * 1e6) & 0xFFFFFFFF, int((t_host_first - T0) * 1e6), gyro)
            arrival = t_host_first + (per_packet - 1) / odr + 0.002 + rng.exponential(0.0005)
            arrival = max(arrival, last_arrival[node] + 1e-5)  # one radio: a node's packets never overtake
            last_arrival[node] = arrival
            pending.append((arrival, "raw/wheels", frame))
    for k in range(int(seconds * 5)):
        t_fix = T0 + 0.2 * k
        utc = time.gmtime(int(t_fix))
        hms = time.strftime("%H%M%S", utc) + f".{round((t_fix % 1) * 100) % 100:02d}"
        body_rmc = f"GPRMC,{hms},A,4808.2200,N,01134.5000,E,{speed_knots:g},90.0,{time.strftime('%d%m%y', utc)},,,A"
        body_gga = f"GPGGA,{hms},4808.2200,N,01134.5000,E,1,09,0.9,520.0,M,47.0,M,,"
        body_hdt = "GPHDT,90.0,T"
        text = b""
        for body in (body_rmc, body_gga, body_hdt):
            cs = 0
            for b in body.encode():
                cs ^= b
            text += f"${body}*{cs:02X}\r\n".encode()
        pending.append((t_fix + 0.05 + rng.exponential(0.003), "raw/gps", text))
    pending.sort(key=lambda r: r[0])
    # group into 10 ms reads per port
    buckets: dict[tuple[str, int], list[bytes]] = {}
    for t, ch, data in pending:
        buckets.setdefault((ch, int((t - T0) / 0.01)), []).append(data)
    for (ch, b), datas in sorted(buckets.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        reads.append((T0 + (b + 1) * 0.01, ch, b"".join(datas)))
    reads.sort(key=lambda r: r[0])
    return reads, truth


def test_export_writes_a_drive_the_reader_accepts(tmp_path: Path) -> None:
    from inertial_gateway.interchange import read_drive
    from inertial_gateway.recording import export_drive

    reads, _ = _synthetic_streams(4.0)
    rec_path = tmp_path / "e.mcap"
    cfg = GatewayConfig()
    with Recorder(rec_path, config=cfg) as rec:
        for t, ch, data in reads:
            rec.raw(ch, t, data)
    out = tmp_path / "drive"
    summary = export_drive(rec_path, out)
    n_expected = int(4.0 * 1660 / 4) * 4
    assert summary["counts"]["samples_left"] == n_expected == summary["counts"]["samples_right"]
    assert summary["counts"]["fixes"] == 20 and summary["counts"]["headings"] == 20
    drive = read_drive(out)  # the process helper's reader: increasing times per wheel, columns, vehicle.toml
    assert len(drive.imu) == 2 * n_expected
    assert len(drive.gps) == 20 and drive.heading is not None and len(drive.heading) == 20
    assert drive.vehicle.track_width_m == cfg.vehicle.track_width_m
    for w in (0, 1):
        t = drive.imu.t[drive.imu.wheel == w]
        # node clocks mapped onto host time: sample k at T0 + k / 1660 plus a few ms of minimal latency
        k = np.arange(t.size)
        err = t - (T0 + k / 1660.0)
        assert np.all(np.abs(err[200:]) < 0.01)
        assert np.ptp(err[200:]) < 0.003
    # the gyro survived: left +z, right -z around 10 rad/s
    gz = drive.imu.gyro_rad_s[:, 2]
    assert np.mean(gz[drive.imu.wheel == 0]) == pytest.approx(10.0, abs=0.05)
    assert np.mean(gz[drive.imu.wheel == 1]) == pytest.approx(-10.0, abs=0.05)
    # GPS times: UTC mapped onto the host clock, never after arrival
    assert np.all(np.diff(drive.gps.t) > 0.19)
    assert drive.heading.yaw_enu == pytest.approx(np.zeros(20), abs=1e-6)


def _record_like_the_daemon(path: Path, reads: list[tuple[float, str, bytes]], cfg: GatewayConfig) -> int:
    """Run the real GatewayCore on the reads and record inputs and outputs as the daemon's _handle does."""
    from inertial_gateway.core import GatewayCore

    core = GatewayCore(cfg)
    n_out = 0
    next_tick = reads[0][0] + 1.0
    with Recorder(path, config=cfg) as rec:
        for t, ch, data in reads:
            while t >= next_tick:
                rec.flush()  # a chunk per second, as the recorder's clock would make them live
                rec.tick(next_tick)
                for key, payload in core.tick(next_tick):
                    rec.output(key, next_tick, payload)
                    n_out += 1
                next_tick += 1.0
            rec.raw(ch, t, data)
            fn = core.on_wheel_bytes if ch == "raw/wheels" else core.on_gps_bytes
            for key, payload in fn(t, data):
                rec.output(key, t, payload)
                n_out += 1
    return n_out


def test_replay_reproduces_the_core_bit_for_bit(tmp_path: Path) -> None:
    reads, _ = _synthetic_streams(4.0)
    cfg = GatewayConfig()
    path = tmp_path / "live.mcap"
    n_out = _record_like_the_daemon(path, reads, cfg)
    assert n_out > 500
    report = replay(path, check=True)  # config from the recording
    assert report.ok, report.mismatches[:3]
    assert report.compared == n_out == report.equal
    assert report.recorded["wheels/left/speed"] > 200 and report.recorded["gps"] == 20
    assert report.inputs["raw/tick"] == sum(r.channel == "raw/tick" for r in read_recording(path)) >= 3
    assert report.recorded["diagnostics"] == report.inputs["raw/tick"]
    # compared strictly, only the fusion's wall-clock timings in the diagnostics may differ
    strict = replay(path, check=True, ignore=())
    assert strict.compared == n_out and all(m["key"] == "diagnostics" for m in strict.mismatches)
    # a tampered output is found
    tampered = tmp_path / "tampered.mcap"
    with Recorder(tampered, config=cfg) as rec:
        done = False
        for r in read_recording(path):
            if r.kind == "raw":
                if r.channel == "raw/tick":
                    rec.tick(r.t_host)
                else:
                    rec.raw(r.channel, r.t_host, r.data)
            else:
                payload = r.data
                if r.channel == "odometry" and not done:
                    payload = dict(payload, x_m=(payload["x_m"] or 0.0) + 1e-9)
                    done = True
                rec.output(r.channel, r.t_host, payload)
    bad = replay(tampered, check=True)
    assert not bad.ok and bad.mismatch_count == 1 and bad.mismatches[0]["key"] == "odometry"
    assert canonical(bad.mismatches[0]["recorded"]) != canonical(bad.mismatches[0]["produced"])


def test_replay_and_export_refuse_what_is_not_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A CSV or an empty file used to replay as an empty "truncated recording" and pass --check (exit 0)."""
    from inertial_gateway import cli

    csv = tmp_path / "imu.csv"
    csv.write_text("t,wheel,gx,gy,gz\n0.0,left,0,0,0\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path in (csv, empty, tmp_path):
        for argv in (["replay", str(path), "--check"], ["export", str(path), "--out", str(tmp_path / "out")]):
            capsys.readouterr()
            assert cli.main(argv) == 2, argv
            err = capsys.readouterr().err
            assert str(path) in err and ("not an MCAP recording" in err or "not a file" in err), err
    assert not (tmp_path / "out").exists()
    # a recording with no outputs has nothing to check against
    inputs_only = tmp_path / "inputs.mcap"
    with Recorder(inputs_only, config=GatewayConfig()) as rec:
        rec.tick(1.0)
    capsys.readouterr()
    assert cli.main(["replay", str(inputs_only), "--check"]) == 1
    assert "no outputs to compare" in capsys.readouterr().out
    assert cli.main(["replay", str(inputs_only), "--realtime", "--speed", "0"]) == 2


def test_replay_of_a_sigkilled_recording(tmp_path: Path) -> None:
    """The recorder's own file cut at a chunk boundary (as kill -9 leaves it) still replays and checks."""
    reads, _ = _synthetic_streams(3.0)
    cfg = GatewayConfig()
    path = tmp_path / "full.mcap"
    _record_like_the_daemon(path, reads, cfg)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    report = replay(cut, check=True)
    assert not report.complete and report.compared > 0
    assert report.mismatch_count == 0 and not any(report.missing.values())
    assert math.isfinite(report.span_s) and report.span_s > 0
