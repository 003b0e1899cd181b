"""The daemon end to end with real parts: pyserial on pseudo-terminals fed by a writer process (real frames from
speedcore.FrameEncoder, real NMEA), real Zenoh sessions on 127.0.0.1 in separate processes (random free ports,
multicast scouting off), the real pipeline and fusion; the recording replayed bit for bit.

One daemon run covers: every key published at its rate and received by a subscriber in another process; the state
queryable and the liveliness token; garbage, truncated frames, corrupted NMEA, a wheel port that vanishes and comes
back at the same (symlink) path, and a subscriber that never reads, all while the daemon keeps running, reports
them in diagnostics and recovers the stream; SIGTERM exits 0 and removes the token. A second set-up runs the
daemon as a Zenoh client of a router process (multi-machine use) with a real systemd notify socket: READY=1,
WATCHDOG=1, the token through the router, gone after SIGKILL; SIGINT exits 0 after STOPPING=1.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from test_daemon_feed import free_port, wait_listening

HERE = Path(__file__).resolve().parent
FEED = HERE / "test_daemon_feed.py"
PREFIX = "vehicle/e2e"


def write_config(tmp: Path, port: int, wheels: Path, gps: Path | None, record: bool = True) -> Path:
    cfg = tmp / "gateway.toml"
    cfg.write_text(
        f"""
[vehicle]
name = "e2e"
[filter]
bias_init_min_s = 1.0
[serial.wheels]
port = "{wheels}"
reconnect_max_s = 0.4
[serial.gps]
port = "{gps or ""}"
baud = 115200
format = "nmea"
reconnect_max_s = 0.4
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false
diagnostics_period_s = 0.5
[record]
enabled = {"true" if record else "false"}
dir = "{tmp / "rec"}"
chunk_s = 0.5
[calibration]
file = "calibration.json"
save_period_s = 2.0
[logging]
level = "info"
"""
    )
    return cfg


class Proc:
    """A child process with line-based stdin/stdout control; killed (by its own pid) on exit."""

    def __init__(self, argv: list[str], stderr_path: Path | None = None, **kw: Any) -> None:
        self.stderr_fh = open(stderr_path, "w") if stderr_path else subprocess.DEVNULL  # noqa: SIM115
        self.p = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.stderr_fh, text=True, bufsize=1, **kw
        )

    def send(self, line: str, timeout: float = 20.0) -> dict[str, Any]:
        assert self.p.stdin is not None
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        return self.readline(timeout)

    def readline(self, timeout: float = 30.0) -> dict[str, Any]:
        """The child's next JSON line on stdout (fails instead of hanging when it does not come)."""
        assert self.p.stdout is not None
        ready, _, _ = select.select([self.p.stdout], [], [], timeout)
        assert ready, f"no answer from {self.p.args[:3]} within {timeout} s"
        line = self.p.stdout.readline()
        assert line, f"{self.p.args[:3]} closed its output (exit {self.p.poll()})"
        return json.loads(line)

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(timeout=10)
        for pipe in (self.p.stdin, self.p.stdout):
            if pipe is not None:
                try:
                    pipe.close()
                except BrokenPipeError:
                    pass
        if self.stderr_fh is not subprocess.DEVNULL:
            self.stderr_fh.close()


@contextmanager
def procs() -> Iterator[list[Proc]]:
    started: list[Proc] = []
    try:
        yield started
    finally:
        for p in reversed(started):
            p.close()


def read_samples(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass  # a line being written
    return out


def by_key(samples: list[dict[str, Any]]) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    keys: dict[str, list[tuple[float, dict[str, Any]]]] = defaultdict(list)
    for s in samples:
        if "p" in s:
            keys[s["k"]].append((s["tr"], json.loads(s["p"])))
    return keys


def wait_for(pred: Any, timeout: float, what: str) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def latest_diag(path: Path) -> dict[str, Any]:
    return by_key(read_samples(path))["diagnostics"][-1][1]


def test_daemon_end_to_end(tmp_path: Path) -> None:
    port = free_port()
    wheels_link, gps_link = tmp_path / "ttyWHEELS", tmp_path / "ttyGPS"
    cfg = write_config(tmp_path, port, wheels_link, gps_link)
    out = tmp_path / "sub.jsonl"
    env = {**os.environ, "RUST_LOG": "error"}
    with procs() as started:
        feeder = Proc(
            [
                sys.executable,
                str(FEED),
                "writer",
                "--wheels-link",
                str(wheels_link),
                "--gps-link",
                str(gps_link),
                "--still",
                "2.5",
                "--duration",
                "90",
            ],
            tmp_path / "feeder.err",
        )
        started.append(feeder)
        assert feeder.readline()["ready"]
        daemon = Proc(
            [sys.executable, "-m", "inertial_gateway", "run", "--config", str(cfg), "--log-format", "json"],
            tmp_path / "daemon.err",
            env=env,
        )
        started.append(daemon)
        wait_listening(port, daemon.p)
        sub = Proc(
            [
                sys.executable,
                str(FEED),
                "subscriber",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--prefix",
                PREFIX,
                "--out",
                str(out),
            ],
            tmp_path / "sub.err",
            env=env,
        )
        started.append(sub)
        assert sub.readline()["ready"]
        stall = Proc(
            [
                sys.executable,
                str(FEED),
                "subscriber",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--prefix",
                PREFIX,
                "--stall",
            ],
            tmp_path / "stall.err",
            env=env,
        )
        started.append(stall)
        assert stall.readline()["ready"]

        # ---------------------------------------------------------------- every key at its rate
        def fused() -> bool:  # the smoother runs once the car has moved enough for its heading to show
            return any(p["source"] == "gps" and p["sigma_yaw_rad"] < 0.5 for _, p in by_key(read_samples(out))["pose"])

        wait_for(fused, 40.0, "fused poses")
        t_a = time.time() + 0.2
        time.sleep(3.4)
        keys = by_key(read_samples(out))
        window = {k: [(tr, p) for tr, p in v if t_a <= tr < t_a + 3.0] for k, v in keys.items()}
        for wheel in ("left", "right"):
            rows = window[f"wheels/{wheel}/speed"]
            # >= 100 samples/s per wheel, one message per sample (95 % in receive time on a busy shared machine) ...
            assert len(rows) >= 285, (wheel, len(rows))
            # ... and not one sample missing in sample time
            ts = [p["t"] for _, p in keys[f"wheels/{wheel}/speed"]]
            assert all(b > a for a, b in itertools.pairwise(ts))
            in_window = [t for t in ts if rows[0][1]["t"] <= t < rows[0][1]["t"] + 3.0 - 1e-6]
            assert len(in_window) == 300, len(in_window)
            p = rows[-1][1]
            assert p["wheel"] == wheel and p["speed_m_s"] > 1.0 and p["bias_rad_s"] is not None
            assert abs(p["t"] - rows[-1][0]) < 0.5  # host UTC time
        assert len(window["odometry"]) >= 285
        assert 3 * 20 <= len(window["pose"]) <= 3 * 30, len(window["pose"])
        assert {p["source"] for _, p in window["pose"]} == {"gps", "odometry"}
        assert 13 <= len(window["gps"]) <= 17 and 13 <= len(window["heading"]) <= 17
        assert 5 <= len(window["diagnostics"]) <= 7
        fix = window["gps"][-1][1]
        assert fix["zone"] == 32 and fix["north"] is True and fix["fix_quality"] == 1
        assert abs(window["heading"][-1][1]["yaw_enu"]) < 1e-6  # HDT 90 deg (east) is ENU yaw 0
        odo = window["odometry"][-1][1]
        assert abs(odo["x_m"] - fix["east_m"]) < 30 and abs(odo["y_m"] - fix["north_m"]) < 30, (odo, fix)
        pose = window["pose"][-1][1]
        assert abs(pose["y_m"] - fix["north_m"]) < 10, (pose, fix)
        alive = [s for s in read_samples(out) if s["k"] == "@alive"]
        assert alive and alive[0]["kind"] == "SampleKind.PUT"

        # ---------------------------------------------------------------- queryable
        assert sub.send("get")["n"] == 1
        state = json.loads([s for s in read_samples(out) if s["k"] == "@state"][-1]["replies"][0])
        assert state["prefix"] == PREFIX
        assert set(state["keys"]) >= {
            "wheels/left/speed",
            "wheels/right/speed",
            "odometry",
            "pose",
            "gps",
            "heading",
            "diagnostics",
        }
        d0 = latest_diag(out)
        assert d0["serial"]["wheels"]["connected"] and d0["process"]["cpu_percent"] is not None

        # ---------------------------------------------------------------- faults
        for cmd in ("garbage", "truncate", "badnmea", "garbage"):
            assert feeder.send(cmd)["ack"] == cmd
            time.sleep(0.1)
        assert feeder.send("unplug wheels 1.0")["ack"] == "unplug"
        t_unplug = time.time()
        wait_for(lambda: latest_diag(out)["serial"]["wheels"]["opens"] >= 2, 10.0, "wheel port reopened")
        t_back = time.time()
        time.sleep(2.0)
        keys = by_key(read_samples(out))
        after = [p for tr, p in keys["wheels/left/speed"] if tr > t_back + 0.5]
        assert len(after) >= 140, len(after)  # the stream is back at rate
        lost_msgs = [p for tr, p in keys["wheels/left/speed"] if tr > t_unplug and p["lost_packets"] > 0]
        assert lost_msgs, "the radio gap is reported in the speed stream"
        d = latest_diag(out)
        w = d["wheels"]["left"]
        assert w["lost_packets"] >= 300 and w["gap_events"] >= 1 and w["gaps"]  # ~415 packets/s for 1 s
        assert d["serial"]["wheels"]["disconnects"] >= 1 and d["serial"]["wheels"]["connected"]
        dec = d["decoder"]
        assert dec["crc_errors"] + dec["cobs_errors"] >= 2 and dec["bytes_skipped"] >= 600
        assert d["gps"]["parser"]["checksum_errors"] >= 2
        assert d["wheels"]["left"]["speed_rate_hz"] > 90
        assert d["zenoh"]["put_max_ms"] < 50  # the stalled subscriber does not block publishing
        assert stall.p.poll() is None  # and it is still connected, never reading

        # ---------------------------------------------------------------- graceful stop
        daemon.p.send_signal(signal.SIGTERM)
        assert daemon.p.wait(timeout=15) == 0
        wait_for(
            lambda: any(s["k"] == "@alive" and s["kind"] == "SampleKind.DELETE" for s in read_samples(out)),
            5.0,
            "liveliness token removed",
        )
        feeder.send("stop")
        stderr = (tmp_path / "daemon.err").read_text().splitlines()
        logs = [json.loads(line) for line in stderr if line.startswith("{")]
        msgs = {rec["msg"] for rec in logs}
        assert {"gateway running", "serial port lost", "serial port open", "gateway stopped"} <= msgs, msgs

    # -------------------------------------------------------------------- the calibration file, saved atomically
    # (relative to the config file) from the RMC Doppler speeds against the wheels: the feeder's wheels read true
    kept = json.loads((tmp_path / "calibration.json").read_text())
    assert kept["vehicle"]["name"] == "e2e"
    assert abs(kept["estimates"]["radius_scale"]["value"] - 1.0) < 0.01, kept
    assert [p.name for p in tmp_path.glob(".calibration.json.*")] == []

    # -------------------------------------------------------------------- replay reproduces the outputs bit for bit
    from inertial_gateway.recording import replay

    recordings = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(recordings) == 1
    report = replay(recordings[0], check=True)
    assert report.ok, report.mismatches[:3]
    assert report.compared > 2000 and report.equal == report.compared


class NotifySocket:
    """A real sd_notify datagram socket, as systemd gives a Type=notify service in NOTIFY_SOCKET."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.seen: list[str] = []

    def wait(self, message: str, timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while message not in self.seen:
            left = t_end - time.monotonic()
            assert left > 0, f"no {message} from the daemon (got {sorted(set(self.seen))})"
            self.sock.settimeout(left)
            try:
                self.seen.extend(self.sock.recv(4096).decode().split("\n"))
            except TimeoutError:
                pass

    def close(self) -> None:
        self.sock.close()


def test_through_a_router_systemd_notify_and_kill(tmp_path: Path) -> None:
    """Multi-machine set-up: the daemon as a Zenoh client of a router, a subscriber on the router. systemd
    notification (READY, WATCHDOG, STOPPING) on a real notify socket. SIGKILL: the token disappears; SIGINT: exit 0."""
    router_port = free_port()
    cfg = tmp_path / "gateway.toml"
    # a wheel port that does not exist: the reader retries with backoff while the daemon stays up
    cfg.write_text(
        f"""
[vehicle]
name = "e2e"
[serial.wheels]
port = "{tmp_path / "absent-tty"}"
reconnect_max_s = 0.4
[zenoh]
mode = "client"
connect = ["tcp/127.0.0.1:{router_port}"]
multicast_scouting = false
diagnostics_period_s = 5.0
[record]
enabled = false
"""
    )
    out = tmp_path / "sub.jsonl"
    notify = NotifySocket(tmp_path / "notify.sock")
    env = {**os.environ, "RUST_LOG": "error"}
    daemon_env = {**env, "NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "1000000"}
    with procs() as started:
        router = Proc(
            [sys.executable, str(FEED), "router", "--listen", f"tcp/127.0.0.1:{router_port}"],
            tmp_path / "router.err",
            env=env,
        )
        started.append(router)
        assert router.readline()["ready"]
        sub = Proc(
            [
                sys.executable,
                str(FEED),
                "subscriber",
                "--connect",
                f"tcp/127.0.0.1:{router_port}",
                "--prefix",
                PREFIX,
                "--out",
                str(out),
            ],
            tmp_path / "sub.err",
            env=env,
        )
        started.append(sub)
        assert sub.readline()["ready"]
        daemon = Proc(
            [sys.executable, "-m", "inertial_gateway", "run", "--config", str(cfg)], tmp_path / "d.err", env=daemon_env
        )
        started.append(daemon)
        notify.wait("READY=1", 30.0)
        wait_for(
            lambda: any(s["k"] == "@alive" and s["kind"] == "SampleKind.PUT" for s in read_samples(out)),
            10.0,
            "liveliness token through the router",
        )
        # the watchdog period (1 s) overrides the 5 s diagnostics period: ticks (and diagnostics) every 0.5 s
        notify.wait("WATCHDOG=1", 3.0)
        wait_for(lambda: "diagnostics" in by_key(read_samples(out)), 3.0, "diagnostics through the router")
        d = latest_diag(out)
        assert d["serial"]["wheels"]["connected"] is False and d["serial"]["wheels"]["open_failures"] >= 1
        assert "gps" not in d["serial"]  # an empty port is not used
        daemon.p.kill()
        daemon.p.wait(timeout=5)
        wait_for(
            lambda: any(s["k"] == "@alive" and s["kind"] == "SampleKind.DELETE" for s in read_samples(out)),
            8.0,
            "token removed after SIGKILL",
        )

        # SIGINT: flush, close, exit 0, and tell systemd
        notify.seen.clear()
        daemon2 = Proc(
            [sys.executable, "-m", "inertial_gateway", "run", "--config", str(cfg)], tmp_path / "d2.err", env=daemon_env
        )
        started.append(daemon2)
        notify.wait("READY=1", 30.0)
        daemon2.p.send_signal(signal.SIGINT)
        assert daemon2.p.wait(timeout=15) == 0
        notify.wait("STOPPING=1", 1.0)
    notify.close()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
