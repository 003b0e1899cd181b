"""Test and bench feeders of the daemon: a writer process on real pseudo-terminals, a Zenoh subscriber process.

It holds no tests; tests/python/test_daemon_e2e.py and bench/bench_daemon.py run it as separate processes:
``python tests/python/test_daemon_feed.py writer|subscriber ...``.

writer: creates a pty pair per port (raw mode), points a symlink at the slave, and writes in real time the
receiver frames of two wheel nodes (speedcore.FrameEncoder, 1660 Hz, 4 samples per packet, with node-clock drift)
and NMEA GGA/RMC/HDT at 5 Hz of a car that stands still for ``--still`` seconds, then drives east. Commands on
stdin (one per line): ``garbage``, ``truncate``, ``badnmea``, ``unplug wheels|gps SECONDS`` (close the master, keep
the radio running so that packets are lost, then open a new pty pair and re-point the symlink), ``stop``. With
``--log`` it writes one JSON line per wheel frame: the host time before and after its os.write (the bench's
latency reference).

router: a Zenoh router on ``--listen`` (as zenohd would be), for the multi-machine set-up.

subscriber: a Zenoh client session on ``--connect`` that writes every sample under ``<prefix>/**`` as a JSON line
(key suffix, receive time, payload) to ``--out``, plus liveliness events of ``<prefix>/alive``; the stdin command
``get`` queries ``<prefix>/state``. ``--stall`` declares a subscriber whose channel is never read.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import socket
import subprocess
import sys
import time
import tty
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

ODR_HZ = 1660
SAMPLES_PER_PACKET = 4
RADIUS_M = 0.1651
LAT0, LON0 = 48.137, 11.575  # UTM zone 32N
ACCEL_M_S2 = 1.0
V_MAX_M_S = 5.0


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (never Zenoh's 7447, which a daemon on the machine may hold)."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port != 7447:
            return port


def wait_listening(port: int, proc: subprocess.Popen[Any], timeout: float = 30.0) -> None:
    """Wait until ``proc`` accepts TCP connections on 127.0.0.1:``port`` (raises if it exits or times out)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited at start (code {proc.returncode})")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on port {port} after {timeout} s")


def nmea(body: str) -> bytes:
    """A sentence with its checksum and CRLF."""
    cs = 0
    for b in body.encode("ascii"):
        cs ^= b
    return f"${body}*{cs:02X}\r\n".encode("ascii")


def _dm(value: float, deg_digits: int) -> str:
    a = abs(value)
    deg = int(a)
    return f"{deg:0{deg_digits}d}{(a - deg) * 60.0:09.6f}"


def distance_m(t_motion: float) -> float:
    """Distance driven ``t_motion`` seconds after the car starts (accelerate at 1 m/s^2 to 5 m/s, then cruise)."""
    if t_motion <= 0:
        return 0.0
    t_acc = V_MAX_M_S / ACCEL_M_S2
    if t_motion <= t_acc:
        return 0.5 * ACCEL_M_S2 * t_motion**2
    return 0.5 * ACCEL_M_S2 * t_acc**2 + V_MAX_M_S * (t_motion - t_acc)


def speed_m_s(t_motion: np.ndarray) -> np.ndarray:
    return np.clip(t_motion * ACCEL_M_S2, 0.0, V_MAX_M_S)


class Port:
    """One pty pair with a symlink to its slave; `replace` simulates unplug and replug at the same path."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master = -1
        self.slave = -1
        self.dropped = 0
        self.open()

    def open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no CR/LF translation: binary frames pass unchanged
        os.set_blocking(self.master, False)  # nobody reading: drop, as a receiver's full UART buffer does
        tmp = self.link.with_name(self.link.name + ".tmp")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(os.ttyname(self.slave))
        os.replace(tmp, self.link)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1

    def write(self, data: bytes) -> bool:
        """Write all of ``data``, or nothing when the pty buffer is full (returns False)."""
        if self.master < 0:
            return False
        view = memoryview(data)
        tries = 0
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                tries += 1
                if len(view) == len(data) or tries > 20:
                    self.dropped += 1
                    return False
                time.sleep(0.0002)  # a partial frame went out: give the reader a moment to finish it
                continue
            view = view[n:]
        return True


def writer_main(argv: list[str]) -> int:
    from pyproj import Transformer

    from inertial_gateway.speedcore import FrameEncoder, encode_receiver_status

    ap = argparse.ArgumentParser()
    ap.add_argument("--wheels-link", required=True)
    ap.add_argument("--gps-link", default="")
    ap.add_argument("--still", type=float, default=2.5, help="seconds at standstill before driving")
    ap.add_argument("--duration", type=float, default=120.0, help="safety stop")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--log", default="", help="JSON lines of wheel frame write times")
    ap.add_argument("--node-phase", type=float, default=0.0, help="node 1's sampling phase, in packet periods")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    wheels = Port(Path(args.wheels_link))
    gps = Port(Path(args.gps_link)) if args.gps_link else None
    log_fh = open(args.log, "w") if args.log else None  # noqa: SIM115
    enc = {0: FrameEncoder(0, gyro_fs_dps=2000, odr_hz=ODR_HZ), 1: FrameEncoder(1, gyro_fs_dps=2000, odr_hz=ODR_HZ)}
    drift = {0: 35e-6, 1: -20e-6}
    node_t0_us = {0: 1_000_000, 1: 7_000_000}
    bias = {0: 0.012, 1: -0.008}
    sign = {0: 1.0, 1: -1.0}  # left axle +z, right axle -z (mirror mounting)
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    to_ll = Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True)
    e0, n0 = to_utm.transform(LON0, LAT0)
    print(json.dumps({"ready": True, "wheels": str(wheels.link), "gps": str(gps.link) if gps else None}), flush=True)

    start = time.time()
    period = SAMPLES_PER_PACKET / ODR_HZ
    next_packet = {0: 1, 1: 1}  # packets are written after their last sample
    # sampling phase of each node in packet periods: two free-running nodes are not in step (the default 0
    # puts both in step: the receiver then forwards their packets back to back, the worst case for reads)
    phase = {0: 0.0, 1: args.node_phase % 1.0}
    next_gps = math.ceil(start * 5.0) / 5.0
    next_status = start + 1.0
    unplugged: dict[str, float] = {}
    stats = {"frames": 0, "frames_dropped": 0, "gps_lines": 0, "bytes": 0}
    truncate_next = False
    while True:
        now = time.time()
        el = now - start
        if el > args.duration:
            break
        # ------------------------------------------------------------------ commands
        r, _, _ = select.select([sys.stdin], [], [], 0)
        if r:
            line = sys.stdin.readline()
            if not line:
                break
            cmd = line.split()
            if not cmd:
                pass
            elif cmd[0] == "stop":
                break
            elif cmd[0] == "garbage":
                junk = rng.integers(0, 256, 600, dtype=np.uint8).tobytes()
                wheels.write(junk)
                if gps is not None:
                    gps.write(b"\x07\x00garbage-line-without-dollar\r\n" + junk[:80] + b"\r\n")
            elif cmd[0] == "truncate":
                truncate_next = True
            elif cmd[0] == "badnmea" and gps is not None:
                good = nmea("GPGGA,000000.00,4808.2200,N,01134.5000,E,1,10,0.9,520.0,M,47.0,M,,")
                gps.write(good[:-4] + (b"01" if good[-4:-2] == b"00" else b"00") + b"\r\n")  # wrong checksum
                gps.write(b"$GPGGA,123519,4807.038,N,01131.0")  # truncated, then a new sentence starts
                gps.write(b"$GPXYZ,1,2,3*00\r\n")  # unknown type, bad checksum
            elif cmd[0] == "unplug":
                which, secs = cmd[1], float(cmd[2])
                port = wheels if which == "wheels" else gps
                if port is not None:
                    port.close()
                    unplugged[which] = now + secs
            print(json.dumps({"ack": cmd[0] if cmd else ""}), flush=True)
        for which, until in list(unplugged.items()):
            if now >= until:
                (wheels if which == "wheels" else gps).open()  # type: ignore[union-attr]
                del unplugged[which]
        # ------------------------------------------------------------------ wheels
        for node in (0, 1):
            while (next_packet[node] + phase[node]) * period <= el:
                k = next_packet[node]
                next_packet[node] += 1
                t_first = (k - 1 + phase[node]) * period
                t_s = t_first + np.arange(SAMPLES_PER_PACKET) / ODR_HZ
                omega = speed_m_s(t_s - args.still) / RADIUS_M
                gyro = rng.normal(0.0, 0.004, (SAMPLES_PER_PACKET, 3))
                gyro[:, 2] += sign[node] * omega + bias[node]
                t_node_us = int(node_t0_us[node] + t_first * (1.0 + drift[node]) * 1e6)
                rx_us = int(3_000_000 + (t_s[-1] + 0.0003) * 1e6)
                frame = enc[node].encode(t_node_us, rx_us, gyro)
                if "wheels" in unplugged:
                    stats["frames_dropped"] += 1
                    continue
                if truncate_next:
                    truncate_next = False
                    wheels.write(frame[: len(frame) // 2])  # cut: the next frame's bytes follow directly
                t0 = time.time()
                wheels.write(frame)
                t1 = time.time()
                stats["frames"] += 1
                stats["bytes"] += len(frame)
                if log_fh is not None:
                    log_fh.write(f"[{t0!r},{t1!r},{node},{k}]\n")
        if now >= next_status and "wheels" not in unplugged:
            next_status += 1.0
            for node in (0, 1):
                t_node_us = int(node_t0_us[node] + el * (1.0 + drift[node]) * 1e6)
                wheels.write(enc[node].encode_status(t_node_us, int(3_000_000 + el * 1e6), battery_mv=3900))
            wheels.write(encode_receiver_status(int(el * 1000), stats["frames"]))
        # ------------------------------------------------------------------ GPS at 5 Hz
        if gps is not None and now >= next_gps:
            epoch = next_gps
            next_gps += 0.2
            d = distance_m(epoch - start - args.still)
            lon, lat = to_ll.transform(e0 + d, n0)
            v = float(speed_m_s(np.array([epoch - start - args.still]))[0])
            tm = time.gmtime(epoch)
            hhmmss = time.strftime("%H%M%S", tm) + f".{round((epoch % 1) * 100) % 100:02d}"
            ddmmyy = time.strftime("%d%m%y", tm)
            lat_s, lon_s = _dm(lat, 2), _dm(lon, 3)
            lines = [
                nmea(f"GPRMC,{hhmmss},A,{lat_s},N,{lon_s},E,{v / 0.514444:.3f},90.0,{ddmmyy},,,A"),
                nmea(f"GPGGA,{hhmmss},{lat_s},N,{lon_s},E,1,12,0.8,520.0,M,47.0,M,,"),
                nmea("GPHDT,90.0,T"),
            ]
            if "gps" not in unplugged:
                for ln in lines:
                    gps.write(ln)
                stats["gps_lines"] += len(lines)
        # ------------------------------------------------------------------ sleep to the next packet
        nxt = min(next_packet[n] + phase[n] for n in (0, 1)) * period + start
        time.sleep(max(0.0, min(nxt, next_gps) - time.time()))
    if log_fh is not None:
        log_fh.close()
    print(json.dumps({"done": True, **stats, "dropped_full": wheels.dropped}), flush=True)
    wheels.close()
    if gps is not None:
        gps.close()
    return 0


def subscriber_main(argv: list[str]) -> int:
    import zenoh

    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--prefix", required=True)
    ap.add_argument("--out", default="")
    ap.add_argument("--stall", action="store_true")
    args = ap.parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    prefix = args.prefix
    if args.stall:
        # a subscriber that never reads: its small channel fills, then Zenoh's receive path blocks
        sub = session.declare_subscriber(f"{prefix}/**", zenoh.handlers.FifoChannel(4))
        print(json.dumps({"ready": True}), flush=True)
        sys.stdin.readline()  # until the test closes stdin or says anything
        del sub
        os._exit(0)  # do not drain on the way out
    out = open(args.out, "w", buffering=1)  # noqa: SIM115
    lines: deque[str] = deque()
    n = len(prefix) + 1

    def on_sample(s: Any) -> None:
        t = time.time()
        lines.append(json.dumps({"k": str(s.key_expr)[n:], "tr": t, "p": s.payload.to_string()}))

    def on_alive(s: Any) -> None:
        lines.append(json.dumps({"k": "@alive", "tr": time.time(), "kind": str(s.kind)}))

    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    lsub = session.liveliness().declare_subscriber(f"{prefix}/alive", on_alive, history=True)
    print(json.dumps({"ready": True}), flush=True)
    while True:
        r, _, _ = select.select([sys.stdin], [], [], 0.1)
        while lines:
            out.write(lines.popleft() + "\n")
        if not r:
            continue
        cmd = sys.stdin.readline()
        if not cmd or cmd.strip() == "stop":
            break
        if cmd.strip() == "get":
            replies = []
            for reply in session.get(f"{prefix}/state", timeout=5.0):
                if reply.ok is not None:
                    replies.append(reply.ok.payload.to_string())
            out.write(json.dumps({"k": "@state", "tr": time.time(), "replies": replies}) + "\n")
            print(json.dumps({"ack": "get", "n": len(replies)}), flush=True)
    sub.undeclare()
    lsub.undeclare()
    while lines:
        out.write(lines.popleft() + "\n")
    out.close()
    session.close()
    return 0


def router_main(argv: list[str]) -> int:
    """A Zenoh router (the zenohd role) in its own process, until stdin closes."""
    import zenoh

    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    args = ap.parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    print(json.dumps({"ready": True, "zid": str(session.zid())}), flush=True)
    sys.stdin.readline()
    session.close()
    os._exit(0)


if __name__ == "__main__":
    role, rest = sys.argv[1], sys.argv[2:]
    roles = {"writer": writer_main, "subscriber": subscriber_main, "router": router_main}
    sys.exit(roles[role](rest))
