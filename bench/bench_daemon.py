"""Daemon end to end: latency from a frame's last byte written to the pty to the Zenoh sample received by a
subscriber process, and the daemon's CPU use at full rates (2 wheels x 1660 Hz, 4 samples per packet, GPS 5 Hz).

Set-up (all real, all on this machine): a writer process (tests/python/test_daemon_feed.py) writes the receiver
frames of two wheel nodes (speedcore.FrameEncoder) and NMEA into pseudo-terminals in real time, logging the host
time just before each frame's os.write; the daemon (``inertial-gateway run``, the real pipeline,
fusion and recording) reads them with pyserial and publishes over Zenoh on 127.0.0.1; a subscriber process (Zenoh
client) stamps every sample with time.time() on arrival. Both clocks are the same host CLOCK_REALTIME.

Latency of a speed message ("frame"): its payload's ``t_host`` is the arrival time of the serial chunk that
produced it; the last frame of that wheel's node whose write started before that arrival is the frame that
completed the output, and the latency is the subscriber's receive time minus the start of that frame's write (the bytes are in the pty a few us
later; the end of the write is no reference: a woken reader often preempts the writer inside os.write, so the
writer's clock after the write can be later than the whole daemon path). "age": receive time minus the end of the
output's averaging interval (the data's age, including the filling of a 4-sample radio packet).

Beside it, the daemon with ``[zenoh] publish_batch_s = 0.01`` (outputs published in 10 ms batches: fewer pipeline
calls, up to 10 ms more latency), and the alternative floor: a bare relay process (pyserial read -> Zenoh put of
the raw chunk, no decoding or estimation) measured the same way, showing what the pty, pyserial, Python and Zenoh
cost by themselves, and "pty read only": pyserial opens the port, a select and a read per chunk, nothing else
(the issue's yardstick, "reading 3,200 small frames/s from a pty in Python alone"). The first row has the two wheel nodes sampling in step (the receiver forwards their packets
back to back: the most serial reads); "nodes out of step" shifts node 1 by 0.43 of a packet period, as two
free-running nodes usually are.

"daemon, accelerometer" runs the same writer with the wheel nodes' default firmware-2 stream (docs/protocol.md):
GYRO_ACCEL packets of 3 gyro samples and the accelerometer sample of the first (1107 frames/s instead of 830, the
accelerometer at 553 Hz per wheel: gravity turning in the wheel plane at the gyro's axle rate), so the daemon also
runs the in-plane yaw estimator ([odometry] yaw_source = "auto"). Its CPU beside the gyro-only daemon's, round by
round, is the issue's "+1 point of a core at most".

"daemon, mTLS" (issue 14) is the daemon as docs/security.md deploys it: listening on ``tls/127.0.0.1:PORT`` with
``[zenoh.tls]`` certificates made by ``inertial-gateway certs init DIR --vehicle car --client bench`` (once per
run, in a temporary folder) and ``[zenoh.access] readers = ["bench"]`` (access control on); the latency subscriber
is the same feeder subscriber with the ``bench`` client certificate (`client.make_zenoh_config` with `TlsFiles`,
as `GatewayClient` builds it). Its latency and CPU are reported beside the plain-TCP daemon's, round by round.

"daemon, ROS 2 + Foxglove" (issue 15): ``[ros2] enabled = true`` and ``[foxglove] listen = "127.0.0.1:PORT"``
(docs/ros2.md), with a viewer process attached as they would be used: a Zenoh client subscribed to every ROS 2
key (``<domain>/**``, so the CDR samples really leave the daemon) and a Foxglove WebSocket client
(ws-protocol) subscribed to every channel the server advertises (without a subscriber the Foxglove server only
pays a ``has_sinks()`` check). Its CPU beside the plain daemon's, round by round, is the issue's "+2 points of a
core at most"; the viewer's message rates show that the outputs flowed.

CPU: user + system time of the daemon process (all its threads) over the measurement window, in percent of one
core, and by thread (named at the OS level). The machine's speed drifts by tens of percent over minutes (a shared
VM), so the set-ups take turns in rounds and the median per set-up is reported, with the ratio of the daemon to
each floor round by round. Targets: p99 latency under 2 ms, CPU under 10 %.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
FEED = ROOT / "tests" / "python" / "test_daemon_feed.py"
sys.path.insert(0, str(FEED.parent))  # the feeder's port helpers, shared with the tests
from test_daemon_feed import free_port, wait_listening

OUTPUT_RATE_HZ = 100.0  # [filter] output_rate_hz (default)

# both floor programs open the writer's pty as soon as it exists (argv[1])
OPEN_PORT = r"""
import sys, time, serial
port = sys.argv[1]
while True:
    try:
        ser = serial.Serial(port, 1000000, timeout=0.01)
        break
    except serial.SerialException:
        time.sleep(0.05)
"""

RELAY = OPEN_PORT + r"""
import json, zenoh
ep = sys.argv[2]
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("listen/endpoints", json.dumps([ep]))
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
pub = s.declare_publisher("vehicle/bench/wheels/left/speed", encoding=zenoh.Encoding.APPLICATION_JSON,
                          congestion_control=zenoh.CongestionControl.DROP)
while True:
    try:
        d = ser.read(1)
        n = ser.in_waiting
        if n:
            d += ser.read(n)
    except serial.SerialException:  # the writer closed the pty at the end
        break
    if d:
        pub.put(json.dumps({"t_host": time.time(), "n": len(d)}))
"""


# the issue's yardstick ("reading 3,200 small frames/s from a pty in Python alone costs about 5 %"): pyserial
# opens the port, each chunk is taken with one select and one read, nothing else
READ_ONLY = OPEN_PORT + r"""
import os, select
fd = ser.fileno()
while True:
    if select.select([fd], [], [], 0.05)[0]:
        try:
            if not os.read(fd, 65536):
                break
        except BlockingIOError:
            pass
        except OSError:  # the writer closed the pty at the end
            break
"""


# issue 15's consumer: a Zenoh client subscribed to every ROS 2 key of the daemon (argv[1]: its endpoint, or "-";
# CDR samples counted by topic) and a Foxglove WebSocket client (argv[2]: ws://..., or "-") subscribed to every
# advertised channel (MessageData counted by topic). Each line on stdin prints the counts so far (JSON); "stop" or
# EOF ends it.
VIEWER = r"""
import asyncio, json, os, struct, sys, threading, time
import zenoh
from websockets.asyncio.client import connect

counts = {}
lock = threading.Lock()
def bump(k):
    with lock:
        counts[k] = counts.get(k, 0) + 1

def on_ros(s):
    parts = str(s.key_expr).split("/")  # <domain>/<topic...>/<pkg>::msg::dds_::<Type>_/RIHS01_<hash>
    bump("ros2 /" + "/".join(parts[1:-2]))
if sys.argv[1] != "-":
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    ros_sub = session.declare_subscriber("0/**", on_ros)
ready = threading.Event()

async def fox():
    async with connect(sys.argv[2], subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                       max_size=None) as ws:
        topics, next_id = {}, 1
        while True:
            m = await ws.recv()
            if isinstance(m, str):
                j = json.loads(m)
                if j.get("op") == "advertise" and j["channels"]:
                    subs = []
                    for c in j["channels"]:
                        topics[next_id] = c["topic"]
                        subs.append({"id": next_id, "channelId": c["id"]})
                        next_id += 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    ready.set()
            elif m and m[0] == 0x01:  # MessageData: op, subscription id, log time, payload
                bump("foxglove " + topics.get(struct.unpack_from("<I", m, 1)[0], "?"))

def fox_thread():
    try:
        asyncio.run(fox())
    except Exception as exc:
        print(json.dumps({"error": repr(exc)}), flush=True)
        os._exit(1)

if sys.argv[2] != "-":
    threading.Thread(target=fox_thread, daemon=True).start()
else:
    ready.set()
if not ready.wait(20):
    print(json.dumps({"error": "no Foxglove channels advertised in 20 s"}), flush=True)
    os._exit(1)
print(json.dumps({"ready": True}), flush=True)
while True:
    cmd = sys.stdin.readline()
    with lock:
        snap = dict(counts)
    print(json.dumps({"t": time.monotonic(), "counts": snap}), flush=True)
    if not cmd or cmd.strip() == "stop":
        break
os._exit(0)
"""


def make_pki(base: Path) -> Path:
    """``inertial-gateway certs init`` of the bench's parties: the vehicle ``car`` (the daemon's listening and
    connecting certificate; 127.0.0.1 is among its names) and the client ``bench`` (the latency subscriber)."""
    pki = base / "pki"
    subprocess.run([sys.executable, "-m", "inertial_gateway", "certs", "init", str(pki), "--vehicle", "car",
                    "--client", "bench"], check=True, stdout=subprocess.DEVNULL)
    return pki


def tls_subscriber_main(pki: str, argv: list[str]) -> int:
    """The feeder's subscriber over mTLS: its `zenoh.Config()` is the client configuration `GatewayClient` builds
    with the ``bench`` certificate (`client.make_zenoh_config`, `TlsFiles`); the subscriber is otherwise unchanged
    (its own inserts of mode, endpoint and scouting go over it)."""
    import test_daemon_feed as feed
    import zenoh

    from inertial_gateway.client import TlsFiles, make_zenoh_config

    connect = argv[argv.index("--connect") + 1]
    conf = make_zenoh_config(connect, mode="client", multicast_scouting=False, tls=TlsFiles.in_dir(pki, "bench"))
    zenoh.Config = lambda: conf  # type: ignore[assignment,misc]  # the subscriber makes one
    return feed.subscriber_main(argv)


def accel_writer_main(argv: list[str]) -> int:
    """The feeder's writer with GYRO_ACCEL packets: 3 gyro samples a packet and, on the first, the accelerometer
    of a rim sensor whose wheel turns at the gyro's axle (z) rate (gravity turning in the x-y plane, 9.81 m/s^2,
    plus 0.05 m/s^2 of noise). The feeder itself is unchanged: its encoder and packet size are swapped here."""
    import test_daemon_feed as feed

    from inertial_gateway import speedcore

    real_encoder = speedcore.FrameEncoder
    rng = np.random.default_rng(7)

    class GyroAccelEncoder:
        def __init__(self, node: int, **kw: Any) -> None:
            self._enc = real_encoder(node, **kw)
            self._phase = float(rng.uniform(0.0, 2.0 * np.pi))

        @property
        def seq(self) -> int:
            return int(self._enc.seq)

        def encode(self, t_node_us: int, rx_t_us: int, gyro: np.ndarray, accel: Any = None) -> bytes:
            g = np.asarray(gyro, dtype=float)
            a = 9.80665 * np.array([np.cos(self._phase), np.sin(self._phase), 0.0]) + rng.normal(0.0, 0.05, 3)
            self._phase -= float(g[:, 2].sum()) / feed.ODR_HZ  # gravity turns against the wheel in its frame
            return self._enc.encode_gyro_accel(t_node_us, rx_t_us, g, a)

        def encode_status(self, *args: Any, **kw: Any) -> bytes:
            return self._enc.encode_status(*args, **kw)

    feed.SAMPLES_PER_PACKET = int(speedcore.PROTOCOL_TABLES["MAX_GYRO_ACCEL_SAMPLES"])
    speedcore.FrameEncoder = GyroAccelEncoder  # type: ignore[misc,assignment]
    return feed.writer_main(argv)


def _config(tmp: Path, port: int, wheels: Path, gps: Path, record: bool, express: bool, batch_s: float,
            pki: Path | None = None, ros2: bool = False, fox_port: int = 0) -> Path:
    """The daemon's gateway.toml; ``pki``: over mTLS with access control (the ``bench`` client a reader);
    ``ros2``: with the ROS 2 output; ``fox_port``: with the Foxglove server on that port."""
    scheme = "tls" if pki is not None else "tcp"
    extra = ""
    if pki is not None:
        extra += f"""
[zenoh.tls]
ca = "{pki / "ca.pem"}"
cert = "{pki / "car.pem"}"
key = "{pki / "car.key"}"
client_auth = true
[zenoh.access]
readers = ["bench"]
"""
    if ros2:
        extra += """
[ros2]
enabled = true
"""
    if fox_port:
        extra += f"""
[foxglove]
listen = "127.0.0.1:{fox_port}"
"""
    cfg = tmp / "gateway.toml"
    cfg.write_text(
        f"""
[vehicle]
name = "bench"
[serial.wheels]
port = "{wheels}"
[serial.gps]
port = "{gps}"
baud = 115200
[zenoh]
listen = ["{scheme}/127.0.0.1:{port}"]
multicast_scouting = false
express = {"true" if express else "false"}
publish_batch_s = {batch_s}
{extra}
[record]
enabled = {"true" if record else "false"}
dir = "{tmp / "rec"}"
[logging]
level = "warning"
"""
    )
    return cfg


def _latencies(
    frames_log: Path, sub_out: Path, keys: tuple[str, ...], t_from: float, t_to: float, per_node: bool
) -> tuple[np.ndarray, ...]:
    """Per speed message received in [t_from, t_to): (frame -> subscriber, interval end -> subscriber) in s.

    ``per_node``: a wheel's speed is completed by a frame of its own node (left 0, right 1), so its reference is
    the last frame of that node written before the chunk arrived (not a later frame of the other node read in
    the same chunk); otherwise (the relay) the last frame of any node."""
    frames = [json.loads(line) for line in frames_log.read_text().splitlines() if line.startswith("[")]
    frames.sort()
    starts = {None: np.array([f[0] for f in frames])}
    if per_node:
        starts.update({node: np.array([f[0] for f in frames if f[2] == node]) for node in (0, 1)})
    node_of_key = {"wheels/left/speed": 0, "wheels/right/speed": 1}
    lat, age = [], []
    for line in sub_out.read_text().splitlines():
        try:
            s = json.loads(line)
        except json.JSONDecodeError:
            continue
        if s.get("k") not in keys or not t_from <= s["tr"] < t_to:
            continue
        p = json.loads(s["p"])
        t_start = starts[node_of_key.get(s["k"]) if per_node else None]
        i = bisect.bisect_right(t_start, p["t_host"]) - 1
        if i >= 0:
            lat.append(s["tr"] - t_start[i])
        if "t" in p and "speed_m_s" in p:
            age.append(s["tr"] - (p["t"] + 0.5 / OUTPUT_RATE_HZ))
    return np.array(lat), np.array(age)


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of each thread of ``pid``, summed by thread name (/proc/<pid>/task)."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def run_once(
    args: argparse.Namespace,
    relay: bool,
    batch_s: float = 0.0,
    node_phase: float = 0.0,
    read_only: bool = False,
    accel: bool = False,
    tls: bool = False,
    viewers: str = "",
) -> dict[str, Any]:
    env = {**os.environ, "RUST_LOG": "error"}
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as tmp_s:
        tmp = Path(tmp_s)
        port = free_port()
        wheels, gps = tmp / "ttyWHEELS", tmp / "ttyGPS"
        frames_log, sub_out = tmp / "frames.jsonl", tmp / "sub.jsonl"
        started: list[subprocess.Popen[Any]] = []
        try:
            writer = [str(Path(__file__).resolve()), "--accel-writer"] if accel else [str(FEED)]
            feeder = subprocess.Popen(
                [
                    sys.executable,
                    *writer,
                    "writer",
                    "--wheels-link",
                    str(wheels),
                    "--gps-link",
                    str(gps),
                    "--still",
                    "2.0",
                    "--duration",
                    str(args.warmup + args.duration + 30),
                    "--log",
                    str(frames_log),
                    "--node-phase",
                    str(node_phase),
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
            started.append(feeder)
            assert feeder.stdout is not None
            json.loads(feeder.stdout.readline())
            if read_only:
                target = subprocess.Popen([sys.executable, "-c", READ_ONLY, str(wheels)], env=env)
                prefix, keys = "", ()
            elif relay:
                target = subprocess.Popen([sys.executable, "-c", RELAY, str(wheels), f"tcp/127.0.0.1:{port}"], env=env)
                prefix, keys = "vehicle/bench", ("wheels/left/speed",)
            else:
                fox_port = free_port() if viewers in ("both", "foxglove") else 0
                cfg = _config(tmp, port, wheels, gps, args.record, args.express, batch_s,
                              pki=args.pki if tls else None, ros2=viewers in ("both", "ros2"), fox_port=fox_port)
                target = subprocess.Popen(
                    [sys.executable, "-m", "inertial_gateway", "run", "--config", str(cfg)],
                    env=env,
                    stderr=open(tmp / "daemon.err", "w"),  # noqa: SIM115
                )
                prefix, keys = "vehicle/bench", ("wheels/left/speed", "wheels/right/speed")
            started.append(target)
            if read_only:
                time.sleep(args.warmup)
                ps = psutil.Process(target.pid)
                c0, w0 = ps.cpu_times(), time.monotonic()
                time.sleep(args.duration)
                c1, w1 = ps.cpu_times(), time.monotonic()
                cpu = 100.0 * ((c1.user + c1.system) - (c0.user + c0.system)) / (w1 - w0)
                none = np.array([])
                return {"lat": none, "age": none, "cpu": cpu, "rss_mb": ps.memory_info().rss / 1e6, "rate_left": 0.0,
                        "threads": {}, "viewer_hz": {}}
            wait_listening(port, target)
            viewer = None
            if viewers:
                if fox_port:
                    wait_listening(fox_port, target)
                viewer = subprocess.Popen(
                    [sys.executable, "-c", VIEWER, f"tcp/127.0.0.1:{port}" if viewers != "foxglove" else "-",
                     f"ws://127.0.0.1:{fox_port}" if fox_port else "-"],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
                started.append(viewer)
                assert viewer.stdout is not None
                ready = json.loads(viewer.stdout.readline() or '{"error": "the viewer exited"}')
                if "error" in ready:
                    raise RuntimeError(f"ROS 2 + Foxglove viewer: {ready['error']}")
            sub_prog = [str(Path(__file__).resolve()), "--tls-subscriber", str(args.pki)] if tls else [str(FEED)]
            sub = subprocess.Popen(
                [
                    sys.executable,
                    *sub_prog,
                    "subscriber",
                    "--connect",
                    f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}",
                    "--prefix",
                    prefix,
                    "--out",
                    str(sub_out),
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                env=env,
            )
            started.append(sub)
            assert sub.stdout is not None
            json.loads(sub.stdout.readline())
            time.sleep(args.warmup)
            ps = psutil.Process(target.pid)
            th0 = _thread_cpu_s(target.pid)
            v0 = _viewer_counts(viewer)
            c0, w0 = ps.cpu_times(), time.monotonic()
            t_window = time.time()
            time.sleep(args.duration)
            c1, w1 = ps.cpu_times(), time.monotonic()
            th1 = _thread_cpu_s(target.pid)
            v1 = _viewer_counts(viewer)
            viewer_hz = {k: (n - v0["counts"].get(k, 0)) / (v1["t"] - v0["t"]) for k, n in v1["counts"].items()} \
                if viewer is not None else {}
            cpu = 100.0 * ((c1.user + c1.system) - (c0.user + c0.system)) / (w1 - w0)
            threads = {k: 100.0 * (v - th0.get(k, 0.0)) / (w1 - w0) for k, v in th1.items()}
            rss = ps.memory_info().rss / 1e6
            assert sub.stdin is not None
            sub.stdin.write("stop\n")
            sub.stdin.flush()
            sub.wait(timeout=10)
            assert feeder.stdin is not None
            feeder.stdin.write("stop\n")  # the writer closes (flushes) its frame log on exit
            feeder.stdin.flush()
            feeder.wait(timeout=10)
            t_stop = time.time()
            lat, age = _latencies(frames_log, sub_out, keys, t_window, t_stop, per_node=not relay)
            n_window = 0
            for line in sub_out.read_text().splitlines():
                if '"k": "wheels/left/speed"' in line:
                    try:
                        n_window += json.loads(line)["tr"] >= t_window
                    except json.JSONDecodeError:
                        pass
            return {"lat": lat, "age": age, "cpu": cpu, "rss_mb": rss, "rate_left": n_window / args.duration,
                    "threads": threads, "viewer_hz": viewer_hz}
        finally:
            for p in reversed(started):
                if p.poll() is None:
                    p.kill()
                p.wait(timeout=10)


def _viewer_counts(viewer: subprocess.Popen[Any] | None) -> dict[str, Any]:
    """The viewer's message counts so far by topic (and its monotonic time); {} without a viewer."""
    if viewer is None:
        return {}
    assert viewer.stdin is not None and viewer.stdout is not None
    viewer.stdin.write("count\n")
    viewer.stdin.flush()
    return json.loads(viewer.stdout.readline())  # type: ignore[no-any-return]


def _merge(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Rounds of one set-up: latencies pooled, CPU per round kept (its median is reported), threads by median."""
    cpus = [r["cpu"] for r in runs]
    names = {k for r in runs for k in r["threads"]}
    return {
        "lat": np.concatenate([r["lat"] for r in runs]),
        "age": np.concatenate([r["age"] for r in runs]),
        "cpu": float(np.median(cpus)),
        "cpus": cpus,
        "rss_mb": max(r["rss_mb"] for r in runs),
        "rate_left": float(np.median([r["rate_left"] for r in runs])),
        "threads": {k: float(np.median([r["threads"].get(k, 0.0) for r in runs])) for k in names},
        "viewer_hz": {k: float(np.median([r["viewer_hz"].get(k, 0.0) for r in runs]))
                      for k in {k for r in runs for k in r["viewer_hz"]}},
    }


def main() -> int:
    if sys.argv[1:2] == ["--accel-writer"]:
        return accel_writer_main(sys.argv[3:])  # argv: --accel-writer writer ARGS...
    if sys.argv[1:2] == ["--tls-subscriber"]:
        return tls_subscriber_main(sys.argv[2], sys.argv[4:])  # argv: --tls-subscriber PKI subscriber ARGS...
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=12.0, help="measurement window per round, s")
    ap.add_argument("--rounds", type=int, default=3, help="rounds; each runs every set-up once, in turn")
    ap.add_argument("--warmup", type=float, default=6.0, help="before measuring (bias initialisation), s")
    ap.add_argument("--no-record", dest="record", action="store_false", help="daemon without MCAP recording")
    ap.add_argument("--express", action="store_true", help="Zenoh express publishers (no batching)")
    ap.add_argument("--skip-relay", action="store_true", help="do not measure the relay and read-only floors")
    ap.add_argument("--skip-batch", action="store_true", help="do not measure [zenoh] publish_batch_s = 0.01")
    ap.add_argument("--skip-phase", action="store_true", help="do not measure the nodes out of step")
    ap.add_argument("--skip-accel", action="store_true", help="do not measure the accelerometer (GYRO_ACCEL) stream")
    ap.add_argument("--skip-tls", action="store_true", help="do not measure the daemon over mTLS")
    ap.add_argument("--skip-viewers", action="store_true", help="do not measure the daemon with ROS 2 + Foxglove on")
    ap.add_argument("--only", default="", help="set-up names to run, separated by ';' (e.g. 'daemon;daemon, mTLS'); "
                    "see --list")
    ap.add_argument("--list", action="store_true", help="print the set-up names and exit")
    args, _ = ap.parse_known_args()
    setups: dict[str, dict[str, Any]] = {"daemon": {"relay": False}}
    if not args.skip_accel:
        # the wheel nodes' default stream since firmware 2: the accelerometer at 553 Hz per wheel beside the gyro
        setups["daemon, accelerometer"] = {"relay": False, "accel": True}
    if not args.skip_phase:
        # two free-running nodes are usually not in step (their clocks drift apart by tens of ppm)
        setups["daemon, nodes out of step"] = {"relay": False, "node_phase": 0.43}
    if not args.skip_batch:
        setups["daemon, batch 10 ms"] = {"relay": False, "batch_s": 0.01}
    if not args.skip_tls:
        # issue 14: as docs/security.md deploys it (mTLS, access control), the subscriber a listed reader
        setups["daemon, mTLS"] = {"relay": False, "tls": True}
    if not args.skip_viewers:
        # issue 15: [ros2] enabled and the live Foxglove server, each with a subscriber to everything
        setups["daemon, ROS 2 + Foxglove"] = {"relay": False, "viewers": "both"}
    if not args.skip_relay:
        setups["bare relay (floor)"] = {"relay": True}
        setups["pty read only (floor)"] = {"relay": False, "read_only": True}
    # only with --only (not in the default run): the two viewers of issue 15 one at a time, to split their cost
    optional = {"daemon, ROS 2 only": {"relay": False, "viewers": "ros2"},
                "daemon, Foxglove only": {"relay": False, "viewers": "foxglove"}}
    if args.list:
        print("\n".join([*setups, *(f"{name}   (only with --only)" for name in optional)]))
        return 0
    if args.only:
        wanted = {w.strip() for w in args.only.split(";") if w.strip()}
        setups.update({name: kw for name, kw in optional.items() if name in wanted})
        unknown = wanted - set(setups)
        if unknown:
            print(f"--only: unknown set-up(s) {sorted(unknown)}; the set-ups are: {'; '.join(setups)}",
                  file=sys.stderr)
            return 2
        setups = {name: kw for name, kw in setups.items() if name in wanted}
    pki_dir = None
    if any(kw.get("tls") for kw in setups.values()):
        pki_dir = tempfile.TemporaryDirectory(prefix="bench-daemon-pki-")
        args.pki = make_pki(Path(pki_dir.name))
    try:
        return _run_and_report(args, setups)
    finally:
        if pki_dir is not None:
            pki_dir.cleanup()


def _run_and_report(args: argparse.Namespace, setups: dict[str, dict[str, Any]]) -> int:
    # the machine's speed drifts by tens of % over minutes (a shared VM): the set-ups take turns, round by round,
    # and the CPU reported is the median over the rounds
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in setups}
    for _ in range(args.rounds):
        for name, kw in setups.items():
            runs[name].append(run_once(args, **kw))
    results = {name: _merge(r) for name, r in runs.items()}
    load = os.getloadavg()
    print(
        f"2 wheels x 1660 Hz (830 frames/s; with the accelerometer 1107) + GPS 5 Hz, {args.rounds} rounds of "
        f"{args.duration:.0f} s, recording "
        f"{'on' if args.record else 'off'}, express {'on' if args.express else 'off'}; load average "
        f"{load[0]:.2f} on {os.cpu_count()} cores (other work on the machine shows in the tails)"
    )
    print("latency: frame = write of the wheel's frame that completed the output -> subscriber (the issue's measure);")
    print("         age = end of the output's averaging interval -> subscriber (includes 4-sample packet filling)")
    print("CPU: median over the rounds (each round's value in brackets)")
    print(
        f"{'set-up':<26} {'msgs':>6} {'frame p50':>9} {'p99':>7} {'max':>7} {'age p50':>8} {'p99':>7}"
        f" {'CPU %':>6} {'RSS MB':>6} {'left Hz':>7}  rounds"
    )

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if a.size else float("nan")

    for name, r in results.items():
        lat, age = r["lat"] * 1e3, r["age"] * 1e3
        print(
            f"{name:<26} {lat.size:>6} {pct(lat, 50):>9.3f} {pct(lat, 99):>7.3f} {pct(lat, 100):>7.2f}"
            f" {pct(age, 50):>8.3f} {pct(age, 99):>7.3f} {r['cpu']:>6.1f} {r['rss_mb']:>6.0f} {r['rate_left']:>7.1f}"
            f"  [{', '.join(f'{c:.1f}' for c in r['cpus'])}]"
        )
    for name, r in results.items():
        if r["threads"]:
            busy = sorted(((v, k) for k, v in r["threads"].items() if v >= 0.05), reverse=True)
            print(f"  {name}: CPU by thread, %: " + ", ".join(f"{k} {v:.1f}" for v, k in busy))
    for name, r in results.items():
        if r["viewer_hz"]:
            hz = sorted(r["viewer_hz"].items())
            print(f"  {name}: the viewer received, msgs/s: " + ", ".join(f"{k} {v:.1f}" for k, v in hz))
    for name in ("daemon, mTLS", "daemon, ROS 2 + Foxglove", "daemon, ROS 2 only", "daemon, Foxglove only"):
        rx = results.get(name)
        if rx is not None:  # the daemon's own targets, in this deployment
            p99_x, cpu_x = pct(rx["lat"] * 1e3, 99), rx["cpu"]
            print(
                f"targets ({name}): p99 < 2 ms: {'met' if p99_x < 2.0 else 'NOT met'} ({p99_x:.3f} ms); "
                f"CPU < 10 % of one core: {'met' if cpu_x < 10.0 else 'NOT met'} ({cpu_x:.1f} %)"
            )
    if "daemon" not in results:
        return 0
    d = results["daemon"]
    # paired by round (the same machine speed): each set-up's CPU minus the plain daemon's of the same round
    tls_r = results.get("daemon, mTLS")
    if tls_r is not None:
        extra = [a - b for a, b in zip(tls_r["cpus"], d["cpus"], strict=True)]
        dp50 = pct(tls_r["lat"] * 1e3, 50) - pct(d["lat"] * 1e3, 50)
        dp99 = pct(tls_r["lat"] * 1e3, 99) - pct(d["lat"] * 1e3, 99)
        print(
            f"mTLS (tls/, access control) - plain TCP: CPU {float(np.median(extra)):+.2f} points of a core (per round: "
            f"{', '.join(f'{x:+.2f}' for x in extra)}); latency p50 {dp50:+.3f} ms, p99 {dp99:+.3f} ms"
        )
    for name, what in (("daemon, ROS 2 + Foxglove", "ROS 2 + Foxglove"), ("daemon, ROS 2 only", "ROS 2 only"),
                       ("daemon, Foxglove only", "Foxglove only")):
        view = results.get(name)
        if view is None:
            continue
        extra = [a - b for a, b in zip(view["cpus"], d["cpus"], strict=True)]
        med = float(np.median(extra))
        dp99 = pct(view["lat"] * 1e3, 99) - pct(d["lat"] * 1e3, 99)
        target = f"target <= +2: {'met' if med <= 2.0 else 'NOT met'}; " if what == "ROS 2 + Foxglove" else ""
        print(
            f"{what} on (with a subscriber) - off: {med:+.2f} points of a core (per round: "
            f"{', '.join(f'{x:+.2f}' for x in extra)}); {target}JSON speeds' latency p99 {dp99:+.3f} ms"
        )
    acc = results.get("daemon, accelerometer")
    if acc is not None:
        # paired by round (the same machine speed): the issue's target is at most +1 point of a core
        extra = [a - b for a, b in zip(acc["cpus"], d["cpus"], strict=True)]
        med = float(np.median(extra))
        print(
            f"accelerometer stream (GYRO_ACCEL, 1107 frames/s, in-plane yaw on) - gyro-only stream (830 frames/s): "
            f"{med:+.2f} points of a core (per round: {', '.join(f'{x:+.2f}' for x in extra)}); target <= +1: "
            f"{'met' if med <= 1.0 else 'NOT met'}"
        )
    p99, cpu = pct(d["lat"] * 1e3, 99), d["cpu"]
    print(
        f"targets (daemon): p99 < 2 ms: {'met' if p99 < 2.0 else 'NOT met'} ({p99:.3f} ms); "
        f"CPU < 10 % of one core: {'met' if cpu < 10.0 else 'NOT met'} ({cpu:.1f} %)"
    )
    for floor_name in ("bare relay (floor)", "pty read only (floor)"):
        floor = results.get(floor_name)
        if floor is not None and floor["cpu"] > 0:
            ratios = [a / b for a, b in zip(d["cpus"], floor["cpus"], strict=True)]
            print(f"daemon / {floor_name}: {np.median(ratios):.2f} x (per round: "
                  + ", ".join(f"{x:.2f}" for x in ratios) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
