"""Play a simulated drive in real time into pseudo-terminals, as the real wheel receiver and GPS would.

Two pty pairs (``os.openpty``, raw mode): the wheel port carries the receiver's serial frames in the wire protocol
of docs/protocol.md, made by the Rust encoder (`speedcore.FrameEncoder`, one per wheel node, and
`speedcore.encode_receiver_status`); the GPS port carries NMEA 0183 (RMC + GGA per fix and HDT per heading, built
with pynmeagps) or VectorNav ASCII (``$VNINS``). A reader (the daemon, with real pyserial) opens the slave paths.

What the wheel stream carries, from the `model.SimulatedDrive`:

- GYRO_ACCEL packets per node (what the wheel-node firmware sends by default, docs/protocol.md): 3 gyro samples and
  the drive's accelerometer sample at the first, so the accelerometer comes at a third of the gyro rate (553 Hz at
  1660 Hz); or, with ``packets="gyro"``, GYRO packets of 4 gyro samples as firmware 1 sent. In send order; the
  node's ``t_us`` is its own ``micros()`` (random offset, drift of tens of ppm, wrapping u32) at the first sample;
  ``rx_t_us`` the receiver's ``micros()`` at arrival. The simulated drive's radio schedule is made for 4-sample
  packets; `serial_packets` cuts the samples into the packets sent and takes each one's radio delay and loss from
  the simulated packet its last (delay) or first (loss) sample was in, so loss bursts stay bursts.
- A node STATUS packet about once a second (battery, cumulative ``tx_failures``), sharing the node's sequence
  counter; a RECEIVER_STATUS frame once a second (uptime, packets received, serial drops).
- Radio losses: a lost packet is still encoded (so the node's ``seq`` advances) but never written: the host sees
  a sequence gap, exactly as when a node gives up after its retries.

Pacing: drive time runs with the wall clock (optionally faster, ``speed``); every ``batch_s`` (10 ms) the player
writes everything that has "arrived" by then. Writes are non-blocking; when the reader does not keep up, frames
queue up to ``queue_limit`` bytes and then whole frames are dropped and counted as the receiver's
``serial_drops``, as a real receiver's full UART buffer would.

Before playing, the player waits (up to ``wait_reader_s``) until both slaves are opened (a pty master reports
POLLHUP while no one holds the slave open). The ports file (JSON) holds ``{"wheels": path, "gps": path}`` at once
and, from the start of playback, ``t0_host``: the host ``time.time()`` at drive time 0, so that a subscriber can
compare what the daemon publishes (host time) with the drive's truth.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import select
import signal
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import speedcore
from ..gnss import KNOT_M_S, utc_to_gps
from .model import ACCEL_SENSITIVITY_MG, GYRO_SENSITIVITY_MDPS, ODR_TABLE_HZ, SimulatedDrive


class PtyPort:
    """One pseudo-terminal pair: we write the master, a reader opens ``path`` (the slave)."""

    def __init__(self, name: str, queue_limit: int = 256 * 1024) -> None:
        self.name = name
        self.master_fd, slave_fd = os.openpty()
        tty.setraw(slave_fd)  # no line discipline on binary frames (no CR/NL translation, no echo)
        self.path = os.ttyname(slave_fd)
        os.close(slave_fd)  # keep only the master: POLLHUP then tells whether a reader holds the slave
        os.set_blocking(self.master_fd, False)
        self._poll = select.poll()
        self._poll.register(self.master_fd, select.POLLOUT)
        self.queue = bytearray()
        self.queue_limit = queue_limit
        self.bytes_written = 0
        self.frames_dropped = 0

    def reader_present(self) -> bool:
        """Whether some process holds the slave open."""
        events = self._poll.poll(0)
        return not any(ev & select.POLLHUP for _, ev in events)

    def send(self, data: bytes) -> bool:
        """Queue one frame or sentence; False (and counted) if the queue is full."""
        if len(self.queue) + len(data) > self.queue_limit:
            self.frames_dropped += 1
            return False
        self.queue += data
        return True

    def flush(self) -> None:
        """Write as much of the queue as the pty takes now (non-blocking)."""
        while self.queue:
            try:
                n = os.write(self.master_fd, self.queue)
            except BlockingIOError:
                return
            except OSError:  # EIO: no reader ever opened the slave; the data is lost as on a dead line
                self.queue.clear()
                return
            if n <= 0:
                return
            self.bytes_written += n
            del self.queue[:n]

    def close(self) -> None:
        """Close the master end (errors ignored); a reader of the slave then sees a disconnect."""
        try:
            os.close(self.master_fd)
        except OSError:
            pass


# ============================================================================================== schedule

PACKET_KINDS = ("gyro_accel", "gyro")
GYRO_ACCEL_SAMPLES = int(speedcore.PROTOCOL_TABLES["MAX_GYRO_ACCEL_SAMPLES"])
GYRO_SAMPLES = int(speedcore.PROTOCOL_TABLES["MAX_GYRO_SAMPLES"])
_ASSEMBLY_S = 150e-6  # FIFO read and packet assembly after the packet's last sample (as the drive's model)


@dataclass
class SerialPackets:
    """One wheel node's data packets as the player sends them (parallel arrays), and where its STATUS packets go."""

    kind: str  # "gyro_accel" or "gyro"
    first: np.ndarray  # first sample index of each packet
    n: np.ndarray  # gyro samples in each packet
    t_arrival: np.ndarray  # arrival at the receiver (drive clock)
    lost: np.ndarray  # lost on the radio (encoded, so seq advances, but never written)
    status_after: np.ndarray  # each STATUS packet is sent right after this data packet


def serial_packets(drive: SimulatedDrive, kind: str = "gyro_accel") -> list[SerialPackets]:
    """Every wheel's data packets for the serial stream: 3 samples each (GYRO_ACCEL) or 4 (GYRO, the drive's own
    radio schedule). A GYRO_ACCEL packet takes the radio delay of the simulated packet its last sample was in and
    the loss of the one its first sample was in; it cannot arrive before it is assembled nor before the node's
    previous packet."""
    if kind not in PACKET_KINDS:
        raise ValueError(f"packets must be one of {PACKET_KINDS}, got {kind!r}")
    out = []
    for ws in drive.wheels:
        if kind == "gyro":
            out.append(SerialPackets(kind, ws.pkt_first, ws.pkt_n, ws.pkt_t_arrival, ws.pkt_lost, ws.status_after_pkt))
            continue
        m = len(ws.t_true)
        first = np.arange(0, m, GYRO_ACCEL_SAMPLES, dtype=np.int64)
        n = np.minimum(GYRO_ACCEL_SAMPLES, m - first)
        last = first + n - 1
        # the simulated (4-sample) packet of a sample: the last one whose first sample is at or before it
        sim_of = np.searchsorted(ws.pkt_first, np.arange(m), side="right") - 1
        sim_ready = ws.t_true[ws.pkt_first + ws.pkt_n - 1] + _ASSEMBLY_S
        delay = (ws.pkt_t_arrival - sim_ready)[sim_of[last]]
        t_ready = ws.t_true[last] + _ASSEMBLY_S
        t_arr = np.maximum.accumulate(t_ready + np.maximum(delay, 0.0))
        after = np.clip(np.searchsorted(t_ready, ws.status_t, side="right") - 1, 0, len(first) - 1)
        out.append(SerialPackets(kind, first, n, t_arr, ws.pkt_lost[sim_of[first]], after))
    return out


@dataclass
class WheelEvent:
    """The wheel port's emissions in arrival order (parallel arrays)."""

    t_arrival: np.ndarray  # drive time the bytes leave the receiver
    kind: np.ndarray  # 0 data packet (GYRO_ACCEL or GYRO), 1 node STATUS, 2 RECEIVER_STATUS
    node: np.ndarray
    index: np.ndarray  # packet / status / receiver-status index


def wheel_schedule(drive: SimulatedDrive, packets: list[SerialPackets] | None = None) -> WheelEvent:
    """Merge every node's packets (in send order, so each node's ``seq`` is right) and the receiver's status
    frames by arrival time. Lost packets stay in the schedule: the player encodes them (to advance ``seq``) and
    drops the bytes. ``packets``: `serial_packets` (default: GYRO_ACCEL)."""
    packets = serial_packets(drive) if packets is None else packets
    t_parts, k_parts, n_parts, i_parts, o_parts = [], [], [], [], []
    for ws, sp in zip(drive.wheels, packets, strict=True):
        n_pkt = len(sp.first)
        # send order: data packet p, then the STATUS packets sent right after it
        order_pkt = np.arange(n_pkt) * 2.0
        order_st = sp.status_after * 2.0 + 1.0 + np.arange(len(ws.status_t)) * 1e-6
        order = np.concatenate([order_pkt, order_st])
        t = np.concatenate([sp.t_arrival, ws.status_t_arrival])
        kind = np.concatenate([np.zeros(n_pkt, int), np.ones(len(ws.status_t), int)])
        idx = np.concatenate([np.arange(n_pkt), np.arange(len(ws.status_t))])
        srt = np.argsort(order, kind="stable")
        t, kind, idx = t[srt], kind[srt], idx[srt]
        t = np.maximum.accumulate(t)  # a node's packets arrive in the order it sent them
        t_parts.append(t)
        k_parts.append(kind)
        n_parts.append(np.full(len(t), ws.node))
        i_parts.append(idx)
        o_parts.append(np.arange(len(t)))
    n_rs = int(drive.duration_s)
    t_parts.append(np.arange(n_rs) + 0.5)
    k_parts.append(np.full(n_rs, 2))
    n_parts.append(np.full(n_rs, 255))
    i_parts.append(np.arange(n_rs))
    o_parts.append(np.arange(n_rs))
    t = np.concatenate(t_parts)
    kind = np.concatenate(k_parts)
    node = np.concatenate(n_parts)
    idx = np.concatenate(i_parts)
    ordn = np.concatenate(o_parts)
    srt = np.lexsort((ordn, node, t))
    return WheelEvent(t[srt], kind[srt], node[srt], idx[srt])


def _utc(drive: SimulatedDrive, t: float) -> _dt.datetime:
    ms = round(t * 1000.0)
    return drive.epoch_utc + _dt.timedelta(milliseconds=ms)


def nmea_epoch(drive: SimulatedDrive, k: int) -> list[bytes]:
    """RMC then GGA (receivers send RMC first in an epoch) for GPS epoch ``k``, with pynmeagps checksums."""
    from pynmeagps import GET, NMEAMessage

    when = _utc(drive, float(drive.gps_t[k]))
    fix = int(drive.gps_fix[k])
    if fix:
        lat, lon = float(drive.gps_lat[k]), float(drive.gps_lon[k])
        rmc = NMEAMessage(
            "GN",
            "RMC",
            GET,
            hpnmeamode=True,
            time=when.time(),
            status="A",
            lat=lat,
            lon=lon,
            spd=round(float(drive.gps_speed_m_s[k]) / KNOT_M_S, 3),
            cog=round(float(drive.gps_course_deg[k]), 2),
            date=when.date(),
            mv="",
            mvEW="",
            posMode="A",
            navStatus="V",
        )
        gga = NMEAMessage(
            "GN",
            "GGA",
            GET,
            hpnmeamode=True,
            time=when.time(),
            lat=lat,
            lon=lon,
            quality=fix,
            numSV=int(drive.gps_num_sv[k]),
            HDOP=round(float(drive.gps_hdop[k]), 1),
            alt=round(float(drive.gps_alt[k]), 2),
            altUnit="M",
            sep=float(drive.meta["models"]["gps"]["geoid_sep_m"]),
            sepUnit="M",
            diffAge="",
            diffStation="",
        )
    else:
        rmc = NMEAMessage(
            "GN",
            "RMC",
            GET,
            time=when.time(),
            status="V",
            lat="",
            NS="",
            lon="",
            EW="",
            spd="",
            cog="",
            date=when.date(),
            mv="",
            mvEW="",
            posMode="N",
            navStatus="V",
        )
        gga = NMEAMessage(
            "GN",
            "GGA",
            GET,
            time=when.time(),
            lat="",
            NS="",
            lon="",
            EW="",
            quality=0,
            numSV=0,
            HDOP="",
            alt="",
            altUnit="",
            sep="",
            sepUnit="",
            diffAge="",
            diffStation="",
        )
    return [rmc.serialize(), gga.serialize()]


def nmea_heading(yaw_enu: float) -> bytes:
    """HDT (true heading, degrees clockwise from north) for an ENU yaw."""
    from pynmeagps import GET, NMEAMessage

    heading_deg = math.degrees(math.pi / 2.0 - yaw_enu) % 360.0
    return NMEAMessage("HE", "HDT", GET, headingT=round(heading_deg, 2), headingTu="T").serialize()


def _checksum(body: str) -> str:
    c = 0
    for b in body.encode("ascii"):
        c ^= b
    return f"{c:02X}"


def vectornav_ins(drive: SimulatedDrive, k: int, last_lat_lon: tuple[float, float]) -> bytes:
    """``$VNINS`` (INS solution, LLA) for GPS epoch ``k``: GPS time of week, week, status, yaw (degrees from
    north), pitch, roll, lat, lon, altitude (ellipsoid), NED velocity, uncertainties; 8-bit XOR checksum."""
    t = float(drive.gps_t[k])
    week, tow = utc_to_gps(_utc(drive, t).timestamp())
    j = min(int(np.searchsorted(drive.heading_t, t)), len(drive.heading_t) - 1)
    yaw_deg = math.degrees(math.pi / 2.0 - float(drive.heading_yaw_enu[j]))
    yaw_deg = (yaw_deg + 180.0) % 360.0 - 180.0
    fix = int(drive.gps_fix[k])
    lat, lon = (float(drive.gps_lat[k]), float(drive.gps_lon[k])) if fix else last_lat_lon
    alt = float(drive.gps_alt[k]) if fix else float(drive.meta["models"]["gps"]["alt_m"])
    hae = alt + float(drive.meta["models"]["gps"]["geoid_sep_m"])
    status = 0x0002 | (0x0004 if fix else 0)  # mode 2 (tracking), bit 2 GPS fix
    course = math.radians(float(drive.gps_course_deg[k]))
    sp = float(drive.gps_speed_m_s[k])
    body = (
        f"VNINS,{tow:.6f},{week:04d},{status:04X},{yaw_deg:+08.3f},{0.0:+08.3f},{0.0:+08.3f},"
        f"{lat:+012.8f},{lon:+013.8f},{hae:+010.3f},{sp * math.cos(course):+08.3f},{sp * math.sin(course):+08.3f},"
        f"{0.0:+08.3f},{1.5:04.1f},{float(drive.gps_hdop[k]) * 2.5:04.1f},{0.25:.2f}"
    )
    return f"${body}*{_checksum(body)}\r\n".encode("ascii")


def gps_schedule(drive: SimulatedDrive, gps_format: str) -> Iterator[tuple[float, bytes]]:
    """(drive time of sending, bytes) for the GPS port, in time order."""
    latency = float(drive.meta["models"]["gps"]["latency_s"])
    events: list[tuple[float, int, int]] = [(float(t) + latency, 0, k) for k, t in enumerate(drive.gps_t)]
    if gps_format == "nmea":
        events += [(float(t) + 0.02, 1, j) for j, t in enumerate(drive.heading_t)]
    elif gps_format != "vectornav":
        raise ValueError(f"gps_format must be 'nmea' or 'vectornav', got {gps_format!r}")
    events.sort()
    last = (float(drive.origin_lat_lon[0]), float(drive.origin_lat_lon[1]))
    for t, kind, k in events:
        if kind == 1:
            yield t, nmea_heading(float(drive.heading_yaw_enu[k]))
        elif gps_format == "nmea":
            yield t, b"".join(nmea_epoch(drive, k))
        else:
            if drive.gps_fix[k]:
                last = (float(drive.gps_lat[k]), float(drive.gps_lon[k]))
            yield t, vectornav_ins(drive, k, last)


# ============================================================================================== player


@dataclass
class PlayStats:
    """Counters of one real-time playback: frames and GPS messages sent, lost on the simulated radio or dropped at a
    full pty queue, bytes written, drive seconds played and the worst lateness."""

    wheel_frames: int = 0
    wheel_frames_lost_radio: int = 0
    wheel_frames_dropped_serial: int = 0
    gps_sentences: int = 0
    gps_dropped: int = 0
    wheel_bytes: int = 0
    gps_bytes: int = 0
    played_s: float = 0.0
    late_max_s: float = 0.0  # largest delay of a frame behind its scheduled arrival (pacing quality)
    extra: dict[str, Any] = field(default_factory=dict)


class WheelEncoder:
    """Turns the wheel schedule into frames with one `speedcore.FrameEncoder` per node: GYRO_ACCEL packets with the
    drive's accelerometer at each packet's first sample (or GYRO packets, ``packets`` of kind "gyro")."""

    def __init__(self, drive: SimulatedDrive, packets: list[SerialPackets] | None = None) -> None:
        odr = round(drive.rate_hz)
        if odr not in ODR_TABLE_HZ:
            raise ValueError(f"--serial needs a rate from the ODR table {ODR_TABLE_HZ}, got {drive.rate_hz}")
        gyro_fs = int(drive.meta["models"]["gyro"]["full_scale_dps"])
        accel_fs = int(drive.meta["models"]["accel"]["full_scale_g"])
        assert gyro_fs in GYRO_SENSITIVITY_MDPS and accel_fs in ACCEL_SENSITIVITY_MG
        self.drive = drive
        self.speedcore = speedcore
        self.encoders = [speedcore.FrameEncoder(ws.node, gyro_fs, accel_fs, odr) for ws in drive.wheels]
        self.packets = serial_packets(drive) if packets is None else packets
        rng = np.random.default_rng([drive.seed, 0x5E71A1])
        # per packet: the node's micros() at its first sample (4 us resolution of an Arduino's micros())
        self.t_us = []
        for ws, sp in zip(drive.wheels, self.packets, strict=True):
            t_first = ws.t_true[sp.first] + rng.uniform(0, 8e-6, len(sp.first))
            self.t_us.append((ws.node_us(t_first).astype(np.int64) // 4 * 4) & 0xFFFFFFFF)
        self.tx_failures = [0, 0]
        self.packets_rx = 0
        self.serial_drops = 0

    def frame(self, t_arrival: float, kind: int, node: int, index: int) -> tuple[bytes, bool]:
        """(frame bytes, delivered?) for one schedule entry; a lost radio packet is encoded but not delivered."""
        d = self.drive
        rx_us = int(d.receiver_us(np.array([t_arrival]))[0])
        if kind == 2:
            uptime_ms = (
                int((d.receiver_clock_offset_us + t_arrival * (1 + d.receiver_clock_drift_ppm * 1e-6) * 1e6) // 1000)
                & 0xFFFFFFFF
            )
            return (
                self.speedcore.encode_receiver_status(
                    uptime_ms, self.packets_rx & 0xFFFFFFFF, serial_drops=self.serial_drops & 0xFFFF
                ),
                True,
            )
        ws = d.wheels[node]
        enc = self.encoders[node]
        if kind == 0:
            sp = self.packets[node]
            first, n = int(sp.first[index]), int(sp.n[index])
            t_us = int(self.t_us[node][index])
            if sp.kind == "gyro_accel":
                data = enc.encode_gyro_accel(t_us, rx_us, ws.gyro_rad_s[first : first + n], ws.accel_m_s2[first])
            else:
                data = enc.encode(t_us, rx_us, ws.gyro_rad_s[first : first + n])
            lost = bool(sp.lost[index])
        else:
            t_node = int(ws.node_us(np.array([ws.status_t[index]]))[0])
            data = enc.encode_status(
                t_node, rx_us, battery_mv=int(ws.battery_mv[index]), tx_failures=self.tx_failures[node] & 0xFFFF
            )
            lost = bool(ws.status_lost[index])
        if lost:
            self.tx_failures[node] += 1
            return data, False
        self.packets_rx += 1
        return data, True


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


def play_drive(
    drive: SimulatedDrive,
    ports_file: str | Path | None = None,
    gps_format: str = "nmea",
    duration_s: float | None = None,
    wait_reader_s: float = 10.0,
    start_s: float = 0.0,
    speed: float = 1.0,
    batch_s: float = 0.01,
    quiet: bool = False,
    stop_event: threading.Event | None = None,
    packets: str = "gyro_accel",
) -> int:
    """Open the two ptys, announce them, and play the drive from ``start_s`` for ``duration_s`` (default: to the
    end) at ``speed`` x real time. Stops cleanly on SIGINT/SIGTERM (main thread) or when ``stop_event`` is set.
    ``packets``: "gyro_accel" (the firmware's default: the accelerometer in the stream) or "gyro". Returns 0."""
    packet_plan = serial_packets(drive, packets)
    wheels = PtyPort("wheels")
    gps = PtyPort("gps")
    ports: dict[str, Any] = {
        "wheels": wheels.path,
        "gps": gps.path,
        "gps_format": gps_format,
        "scenario": drive.scenario,
        "seed": drive.seed,
        "packets": packets,
        "pid": os.getpid(),
    }
    stop = {"now": False}

    def _stop(_sig: int, _frm: Any) -> None:
        stop["now"] = True

    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    if stop_event is not None:
        threading.Thread(target=lambda: (stop_event.wait(), stop.update(now=True)), daemon=True).start()
    stats = PlayStats()
    try:
        if ports_file:
            _write_json(Path(ports_file), ports)
        if not quiet:
            print(f"wheels port: {wheels.path}\ngps port: {gps.path} ({gps_format})", flush=True)
        deadline = time.monotonic() + wait_reader_s
        while wait_reader_s > 0 and time.monotonic() < deadline and not stop["now"]:
            if wheels.reader_present() and gps.reader_present():
                break
            time.sleep(0.02)
        sched = wheel_schedule(drive, packet_plan)
        enc = WheelEncoder(drive, packet_plan)
        gps_events = list(gps_schedule(drive, gps_format))
        gps_t = np.array([t for t, _ in gps_events])
        end_s = drive.duration_s if duration_s is None else min(drive.duration_s, start_s + duration_s)
        # everything scheduled before start_s is encoded silently so seq and counters continue naturally
        wi = 0
        while wi < len(sched.t_arrival) and sched.t_arrival[wi] < start_s:
            enc.frame(float(sched.t_arrival[wi]), int(sched.kind[wi]), int(sched.node[wi]), int(sched.index[wi]))
            wi += 1
        gi = int(np.searchsorted(gps_t, start_s))
        wall0 = time.monotonic()
        t0_host = time.time() - start_s / speed
        ports["t0_host"] = t0_host
        ports["speed"] = speed
        if ports_file:
            _write_json(Path(ports_file), ports)
        while not stop["now"]:
            now_wall = time.monotonic() - wall0
            now = start_s + now_wall * speed
            until = min(now, end_s)
            if wi < len(sched.t_arrival) and sched.t_arrival[wi] <= until:
                stats.late_max_s = max(stats.late_max_s, until - float(sched.t_arrival[wi]))
            while wi < len(sched.t_arrival) and sched.t_arrival[wi] <= until:
                data, delivered = enc.frame(
                    float(sched.t_arrival[wi]), int(sched.kind[wi]), int(sched.node[wi]), int(sched.index[wi])
                )
                if delivered:
                    if wheels.send(data):
                        stats.wheel_frames += 1
                    else:
                        enc.serial_drops += 1
                        stats.wheel_frames_dropped_serial += 1
                else:
                    stats.wheel_frames_lost_radio += 1
                wi += 1
            while gi < len(gps_events) and gps_events[gi][0] <= until:
                if gps.send(gps_events[gi][1]):
                    stats.gps_sentences += 1
                else:
                    stats.gps_dropped += 1
                gi += 1
            wheels.flush()
            gps.flush()
            if now >= end_s:
                break
            next_wall = (math.floor(now_wall / batch_s) + 1) * batch_s
            time.sleep(max(0.0, next_wall - (time.monotonic() - wall0)))
        # give the reader a moment to drain what is queued
        drain_until = time.monotonic() + 0.5
        while (wheels.queue or gps.queue) and time.monotonic() < drain_until:
            wheels.flush()
            gps.flush()
            time.sleep(0.01)
        stats.played_s = (time.monotonic() - wall0) * speed
        stats.wheel_bytes = wheels.bytes_written
        stats.gps_bytes = gps.bytes_written
        if not quiet:
            print(
                f"played {stats.played_s:.1f} s: {stats.wheel_frames} wheel frames "
                f"({stats.wheel_frames_lost_radio} lost on the radio, {stats.wheel_frames_dropped_serial} dropped at "
                f"the serial port), {stats.gps_sentences} GPS messages; at most {stats.late_max_s * 1e3:.0f} ms late",
                flush=True,
            )
        if ports_file:
            ports["finished"] = True
            ports["stats"] = {k: v for k, v in stats.__dict__.items() if k != "extra"}
            _write_json(Path(ports_file), ports)
    finally:
        wheels.close()
        gps.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0
