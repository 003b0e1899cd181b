"""The CLI tools: `decode` on a generated frames dump and on NMEA / VectorNav logs, and `echo` / `client` against a
real Zenoh publisher (the daemon's own `zenoh_io.ZenohOutput`) in another process on 127.0.0.1."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pynmeagps.nmeahelpers import calc_checksum
from test_daemon_feed import free_port

from inertial_gateway.client import GatewayClient, GpsFix, HeadingMsg, Odometry, Pose, WheelSpeed, parse_payload

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(ROOT / "python"))


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "inertial_gateway.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        check=False,
    )


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def sentence(content: str) -> str:
    return f"${content}*{calc_checksum(content)}"


# ------------------------------------------------------------------------------------------------ decode


def test_decode_frames_dump(tmp_path: Path) -> None:
    from inertial_gateway import speedcore

    rng = np.random.default_rng(3)
    enc = {0: speedcore.FrameEncoder(0), 1: speedcore.FrameEncoder(1, accel_fs_g=16)}
    dump = bytearray()
    sent: list[tuple[int, np.ndarray]] = []
    for k in range(300):
        for node in (0, 1):
            gyro = rng.uniform(-20, 20, (4 if node == 0 else 2, 3))
            accel = rng.uniform(-50, 50, (2, 3)) if node == 1 else None
            t_us = 1_000_000 + k * 2410
            frame = enc[node].encode(t_us, t_us + 1500, gyro, accel)
            if k == 100 and node == 0:
                bad = bytearray(frame)
                bad[len(bad) // 2] ^= 0x40  # a corrupted frame (CRC or stuffing error): its samples are skipped
                dump += bad
                continue
            dump += frame
            sent.append((node, gyro))
        if k == 200:
            dump += b"\x13\x37garbage without delimiter"  # garbage, resynchronised at the next 0x00
    path = tmp_path / "receiver.bin"
    path.write_bytes(bytes(dump))
    res = run_cli("decode", str(path), "--format", "frames")
    assert res.returncode == 0, res.stderr
    lines = json_lines(res.stdout)
    samples = [r for r in lines if r["kind"] == "sample"]
    summary = lines[-1]
    assert summary["kind"] == "summary" and summary["format"] == "frames"
    expected = [(node, g) for node, gyro in sent for g in gyro]
    assert summary["samples"] == len(samples)
    # the frame after the garbage is lost with it (it sits between the garbage and the next delimiter)
    assert len(expected) - 6 <= len(samples) <= len(expected)
    skipped = summary["skipped"]
    assert skipped.get("crc_errors", 0) + skipped.get("cobs_errors", 0) >= 2 and skipped["bytes_skipped"] > 41
    assert {s["wheel"] for s in samples} == {"left", "right"}
    left = [s for s in samples if s["node"] == 0]
    assert left[0]["gyro_rad_s"] == pytest.approx(list(expected[0][1]), abs=70e-3 * np.pi / 180 / 2 + 1e-9)
    assert left[0]["accel_m_s2"] is None
    right = [s for s in samples if s["node"] == 1]
    assert right[0]["accel_m_s2"] is not None and len(right[0]["accel_m_s2"]) == 3
    assert all(b["t_node_s"] > a["t_node_s"] for a, b in itertools.pairwise(left))
    # chunked reading of a large file gives the same lines
    small = json_lines(run_cli("decode", str(path), "--format", "frames", "--chunk-size", "37").stdout)
    assert [r for r in small if r["kind"] == "sample"] == samples
    assert [r for r in small if r["kind"] not in ("sample", "summary")] == [
        r for r in lines if r["kind"] not in ("sample", "summary")
    ]
    assert small[-1]["stats"] == summary["stats"]
    gaps = [r for r in lines if r["kind"] == "gap"]
    assert len(gaps) >= 1 and gaps[0]["node"] == 0  # the corrupted frame shows as a sequence gap


NMEA_LOG = "\n".join(
    [
        "# Name: test drive",
        "# Comment: gpsd-style log",
        sentence("GPRMC,123519.00,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"),
        sentence("GPGGA,123519.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
        sentence("GPGSV,2,1,08,01,40,083,46,02,17,308,41,12,07,344,39,14,22,228,45"),
        sentence("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K"),
        sentence("GPGGA,123520.00,4807.040,N,01131.002,E,2,09,1.1,546.0,M,46.9,M,,"),
        sentence("GPHDT,123.456,T"),
        sentence("GPGGA,123521.00,4807.042,N,01131.004,E,1,09,1.1,546.0,M,46.9,M,,")[:-2] + "00",  # bad checksum
        "garbage line",
        sentence("GPGGA,123522.00,,,,,0,00,99.9,,,,,,"),
        "",
    ]
)


def test_decode_nmea_log_with_comments(tmp_path: Path) -> None:
    path = tmp_path / "drive.nmea"
    path.write_text(NMEA_LOG)
    res = run_cli("decode", str(path), "--format", "nmea")
    assert res.returncode == 0, res.stderr
    lines = json_lines(res.stdout)
    fixes = [r for r in lines if r["kind"] == "fix"]
    heads = [r for r in lines if r["kind"] == "heading"]
    summary = lines[-1]
    assert [f["utc"] for f in fixes] == [
        "1994-03-23T12:35:19.000000Z",
        "1994-03-23T12:35:20.000000Z",
        "1994-03-23T12:35:22.000000Z",
    ]
    assert fixes[0]["speed_m_s"] == pytest.approx(22.4 * 1852 / 3600) and fixes[0]["source"] == "RMC"
    f1 = fixes[1]
    assert (f1["fix_quality"], f1["num_sv"], f1["hdop"], f1["alt_m"]) == (2, 9, 1.1, 546.0)
    assert f1["speed_m_s"] == pytest.approx(10.2 / 3.6) and f1["course_deg"] == pytest.approx(54.7)
    assert fixes[2]["fix_quality"] == 0 and fixes[2]["lat_deg"] is None
    assert len(heads) == 1 and heads[0]["heading_deg"] == pytest.approx(123.456)
    assert summary["kind"] == "summary" and summary["fixes"] == 3 and summary["valid_fixes"] == 2
    assert summary["skipped"] == {
        "checksum_errors": 1,
        "comments": 2,
        "garbage": 1,
        "bytes_skipped": len("garbage line"),
        "unsupported": 1,
        "duplicate_epochs": 1,
    }
    # small chunks: the same result
    small = run_cli("decode", str(path), "--format", "nmea", "--chunk-size", "13")
    assert json_lines(small.stdout)[:-1] == lines[:-1]


def test_decode_vectornav_log_from_stdin() -> None:
    vn = (
        "$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,"
        "-00.000018,+00.001122,-00.000551*69\r\n"
        "$VNINS,125176.941097,2332,8206,+082.014,+000.014,+001.063,+51.51992529,-000.11006359,+00089.216,"
        "-000.001,-000.008,-000.125,03.9,01.2,0.10*65\r\n"
        "$VNINS,125177.941097,2332,8206,+082.014*00\r\n"
    )
    res = subprocess.run(
        [sys.executable, "-m", "inertial_gateway.cli", "decode", "-", "--format", "vectornav"],
        input=vn,
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    lines = json_lines(res.stdout)
    kinds = [r["kind"] for r in lines]
    assert kinds == ["heading", "fix", "heading", "summary"]
    assert lines[1]["utc"] == "2024-09-16T10:45:58.941097Z" and lines[1]["lat_deg"] == 51.51992529
    assert lines[0]["heading_deg"] == pytest.approx(100.949)
    assert lines[-1]["skipped"] == {"checksum_errors": 1}


def test_decode_bad_usage() -> None:
    res = run_cli("decode", "/nonexistent/file.bin")
    assert res.returncode == 2 and "file.bin" in res.stderr
    res = run_cli("decode", "-", "--format", "nmea", "--date", "yesterday")
    assert res.returncode == 2 and "--date" in res.stderr


def test_output_cut_short_and_bad_arguments_are_not_tracebacks(tmp_path: Path) -> None:
    """`decode ... | head -1`: the closed pipe ends the command quietly; out-of-range simulator settings and a
    malformed Zenoh endpoint are usage errors (exit 2) naming the option."""
    from inertial_gateway import speedcore

    enc = speedcore.FrameEncoder(0)
    path = tmp_path / "receiver.bin"
    path.write_bytes(b"".join(enc.encode(1_000_000 + k * 2410, 1_001_500 + k * 2410, np.zeros((4, 3)), None)
                              for k in range(20000)))
    proc = subprocess.run(f"{sys.executable} -m inertial_gateway.cli decode {path} --format frames | head -1",
                          check=False, shell=True, capture_output=True, text=True, timeout=60, env=ENV)
    assert proc.stdout.startswith("{"), proc.stdout[:200]
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    for args, needle in ((["simulate", "--rate-hz", "0"], "--rate-hz: must be in"),
                         (["simulate", "--duration-scale", "-1"], "--duration-scale: must be in"),
                         (["echo", "--connect", "garbage", "--duration", "1"], "--connect: 'garbage' is not a Zenoh")):
        res = run_cli(*args)
        assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)


# ------------------------------------------------------------------------------------------------ echo / client

PUBLISHER = r"""
import sys, threading, time
from inertial_gateway.config import ZenohConfig
from inertial_gateway.zenoh_io import ZenohOutput

port, prefix = sys.argv[1], sys.argv[2]
out = ZenohOutput(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False), prefix)
stop = threading.Event()

def watch_stdin():
    for line in sys.stdin:
        if line.strip() == "stop":
            break
    stop.set()

threading.Thread(target=watch_stdin, daemon=True).start()
print("ready", flush=True)
i = 0
while not stop.is_set():
    t = 1718000000.0 + i * 0.01
    out.put("wheels/left/speed", {"t": t, "t_host": t + 0.004, "seq": i, "wheel": "left", "omega_rad_s": 0.1 * i,
                                  "bias_rad_s": -0.001, "speed_m_s": 0.1 * i * 0.1651, "lost_packets": 0})
    out.put("wheels/right/speed", {"t": t, "t_host": t + 0.004, "seq": i, "wheel": "right", "omega_rad_s": 0.2 * i,
                                   "bias_rad_s": 0.002, "speed_m_s": 0.2 * i * 0.1651, "lost_packets": i % 3})
    out.put("odometry", {"t": t, "t_host": t + 0.004, "seq": i, "x_m": 691000.0 + i, "y_m": 5334000.0, "yaw_enu": 0.1,
                         "v_m_s": 1.5, "yaw_rate_rad_s": 0.0, "s_left_m": 0.01 * i, "s_right_m": 0.01 * i,
                         "frame": "utm", "future_field": [1, 2]})
    if i % 5 == 0:
        out.put("gps", {"t": t, "t_host": t + 0.05, "seq": i // 5, "t_utc_s": t, "lat_deg": 48.137, "lon_deg": 11.575,
                        "alt_m": 520.0, "east_m": 691000.0, "north_m": 5334000.0, "zone": 32, "north": True,
                        "fix_quality": 1, "num_sv": 9, "hdop": 0.9, "speed_m_s": None, "course_deg": None,
                        "source": "GGA"})
        out.put("heading", {"t": t, "t_host": t + 0.05, "seq": i // 5, "t_utc_s": None, "yaw_enu": 0.25,
                            "source": "HDT"})
        out.put("pose", {"t": t, "t_host": t + 0.05, "seq": i // 5, "x_m": 691000.0, "y_m": 5334000.0,
                         "yaw_enu": 0.1, "sigma_x_m": 1.0, "sigma_y_m": 1.2, "sigma_yaw_rad": 0.05, "source": "gps",
                         "zone": 32, "north": True})
    if i % 50 == 0:
        out.put("diagnostics", {"t": t, "t_host": t, "seq": i // 50, "wheels": {"left": {"samples": i}}})
    i += 1
    time.sleep(0.01)
out.close()
"""


class Publisher:
    def __init__(self, port: int, prefix: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, str(port), prefix],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "ready"

    def stop(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            try:
                self.proc.stdin.write("stop\n")
                self.proc.stdin.flush()
            except BrokenPipeError:
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()


@pytest.fixture()
def publisher() -> Iterator[tuple[str, str, Publisher]]:
    port = free_port()
    prefix = f"vehicle/test{port}"
    pub = Publisher(port, prefix)
    try:
        yield f"tcp/127.0.0.1:{port}", prefix, pub
    finally:
        pub.stop()


def _wait_alive(client: GatewayClient, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if client.alive(timeout=0.5):
            return True
        time.sleep(0.1)
    return False


def test_client_typed_subscribe_state_and_liveliness(publisher: tuple[str, str, Publisher]) -> None:
    endpoint, prefix, pub = publisher
    with GatewayClient(connect=endpoint, prefix=prefix) as c:
        assert _wait_alive(c)
        left = list(c.subscribe("wheels/left/speed", count=20, duration=10.0))
        assert len(left) == 20 and all(isinstance(m, WheelSpeed) for m in left)
        for m in left:
            assert m.key == "wheels/left/speed" and m.wheel == "left"
            assert m.omega_rad_s == pytest.approx(0.1 * m.seq) and m.speed_m_s == pytest.approx(0.1 * m.seq * 0.1651)
            assert m.t_host == pytest.approx(m.t + 0.004)
        seqs = [m.seq for m in left]
        assert seqs == sorted(seqs)
        everything = list(c.subscribe("**", duration=1.5))
        kinds = {type(m) for m in everything}
        assert {WheelSpeed, Odometry, GpsFix, HeadingMsg, Pose} <= kinds
        odo = next(m for m in everything if isinstance(m, Odometry))
        assert odo.frame == "utm" and odo.extra == {"future_field": [1, 2]}
        gps = next(m for m in everything if isinstance(m, GpsFix))
        assert (gps.zone, gps.north, gps.fix_quality, gps.num_sv, gps.speed_m_s) == (32, True, 1, 9, None)
        state = c.state(timeout=3.0)
        assert state is not None
        assert {"wheels/left/speed", "odometry", "gps", "heading", "pose"} <= set(state)
        assert isinstance(state["pose"], Pose) and state["pose"].sigma_y_m == 1.2
        only = c.state(keys=["gps"], timeout=3.0)
        assert only is not None and set(only) == {"gps"}
        events: list[bool] = []
        watcher = c.watch_alive(events.append)
        time.sleep(0.5)
        pub.stop()
        end = time.monotonic() + 10
        while time.monotonic() < end and False not in events:
            time.sleep(0.05)
        watcher.undeclare()
        assert events[0] is True and False in events
        assert not c.alive(timeout=0.5)


def test_echo_cli_json_lines_state_and_count(publisher: tuple[str, str, Publisher]) -> None:
    endpoint, prefix, _ = publisher
    res = run_cli("echo", "--connect", endpoint, "--prefix", prefix, "--json", "--count", "30", "--duration", "20")
    assert res.returncode == 0, res.stderr
    lines = json_lines(res.stdout)
    assert len(lines) == 30
    for rec in lines:
        parse_payload(rec["key"], rec["payload"])  # every payload parses to its type
        assert rec["rx_t"] > 0
    res = run_cli("echo", "wheels/right/speed", "--connect", endpoint, "--prefix", prefix, "--count", "5")
    assert res.returncode == 0, res.stderr
    text = res.stdout.splitlines()
    assert len(text) == 5 and all(t.startswith("wheels/right/speed") and "omega_rad_s=" in t for t in text)
    res = run_cli("echo", "--connect", endpoint, "--prefix", prefix, "--state", "--json")
    assert res.returncode == 0, res.stderr
    state = json.loads(res.stdout)
    assert state["gps"]["zone"] == 32 and "odometry" in state
    res = run_cli("echo", "--connect", endpoint, "--prefix", prefix, "--table", "--duration", "1.0")
    assert res.returncode == 0 and "odometry" in res.stdout and "wheels/left/speed" in res.stdout


def test_echo_without_a_gateway_times_out() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    res = run_cli("echo", "--connect", endpoint, "--prefix", "vehicle/none", "--count", "1", "--duration", "1.0")
    assert res.returncode == 1 and res.stdout == ""
    assert time.monotonic() - t0 < 30
    res = run_cli("echo", "--connect", endpoint, "--prefix", "vehicle/none", "--state", "--duration", "1.0")
    assert res.returncode == 1 and "no reply" in res.stderr


# ------------------------------------------------------------------------------------------------ record -> kill -9

FEED = Path(__file__).resolve().parent / "test_daemon_feed.py"


def test_record_killed_then_replay_check_and_export(tmp_path: Path) -> None:
    """`record` runs the real daemon on ptys fed by a writer process; after SIGKILL the truncated recording replays
    bit for bit (`replay --check`) and exports to a drive the drive reader accepts."""
    from inertial_gateway.interchange import read_drive

    port = free_port()
    wheels, gps = tmp_path / "ttyW", tmp_path / "ttyG"
    feeder = subprocess.Popen(
        [
            sys.executable,
            str(FEED),
            "writer",
            "--wheels-link",
            str(wheels),
            "--gps-link",
            str(gps),
            "--still",
            "1.5",
            "--duration",
            "60",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    daemon = None
    try:
        assert feeder.stdout is not None and json.loads(feeder.stdout.readline())["ready"]
        cfg = tmp_path / "gateway.toml"
        cfg.write_text(
            f"""
[vehicle]
name = "rec"
[filter]
bias_init_min_s = 1.0
[serial.wheels]
port = "{wheels}"
[serial.gps]
port = "{gps}"
format = "nmea"
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false
diagnostics_period_s = 0.5
[record]
enabled = false
"""
        )
        rec = tmp_path / "out" / "drive.mcap"
        daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "inertial_gateway.cli",
                "record",
                "--config",
                str(cfg),
                "--out",
                str(rec),
                "--chunk-s",
                "0.5",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=ENV,
        )
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and not (rec.exists() and rec.stat().st_size > 60_000):
            assert daemon.poll() is None, "record exited early"
            time.sleep(0.1)
        time.sleep(1.0)
        daemon.kill()  # SIGKILL: no footer, the open chunk is lost
        daemon.wait(timeout=10)
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        if feeder.poll() is None:
            feeder.kill()
        feeder.wait(timeout=10)
        for f in (feeder.stdin, feeder.stdout):
            if f is not None:
                f.close()
    res = run_cli("replay", str(rec), "--check", "--json")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    report = json.loads(res.stdout)
    assert report["ok"] and not report["complete"]
    assert report["compared"] == report["equal"] > 200 and report["mismatch_count"] == 0
    assert report["recorded"]["wheels/left/speed"] > 100 and report["recorded"]["gps"] > 5
    assert report["inputs"]["raw/tick"] >= 2
    res = run_cli("export", str(rec), "--out", str(tmp_path / "drive"))
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    drive = read_drive(tmp_path / "drive")
    assert len(drive.imu) == summary["counts"]["samples_left"] + summary["counts"]["samples_right"] > 1000
    assert len(drive.gps) == summary["counts"]["fixes"] > 5
    assert drive.vehicle.track_width_m == 0.555
    # ----------------------------------------------------------------- replay in real time (x4) onto Zenoh
    cport = free_port()
    received: list[tuple[float, object]] = []
    with GatewayClient(listen=f"tcp/127.0.0.1:{cport}", prefix="vehicle/replayed") as c:
        sub = c.open_subscription("**")
        t0 = time.monotonic()
        replay = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "inertial_gateway.cli",
                "replay",
                str(rec),
                "--realtime",
                "--speed",
                "4",
                "--publish",
                "--connect",
                f"tcp/127.0.0.1:{cport}",
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
                "--prefix",
                "vehicle/replayed",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        # stamp each message when it arrives, while the replay runs (not when the queue is drained afterwards)
        while replay.poll() is None:
            m = sub.get(timeout=0.01)
            if m is not None:
                received.append((time.monotonic(), m))
        wall = time.monotonic() - t0
        _, err = replay.communicate(timeout=30)
        assert replay.returncode == 0, err
        while (m := sub.get(timeout=1.0)) is not None:
            received.append((time.monotonic(), m))
    speeds = [m for _, m in received if isinstance(m, WheelSpeed)]
    assert len(speeds) > 0.8 * (report["produced"]["wheels/left/speed"] + report["produced"]["wheels/right/speed"])
    assert wall >= 0.8 * report["span_s"] / 4  # paced, not as fast as possible
    assert received[-1][0] - received[0][0] >= 0.5 * report["span_s"] / 4
