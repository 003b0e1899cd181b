"""GatewayCore in process: real frames (speedcore.FrameEncoder) and NMEA sentences in, outputs out; a pure function
of its (t_host, bytes) inputs; faults counted and reported; node clocks mapped onto host time."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from test_daemon_feed import LAT0, LON0, ODR_HZ, RADIUS_M, _dm, distance_m, nmea, speed_m_s

from inertial_gateway.config import parse_gateway
from inertial_gateway.core import GatewayCore
from inertial_gateway.speedcore import FrameEncoder
from inertial_gateway.timesync import ClockFit

HOST0 = 1.75e9
PERIOD = 4 / ODR_HZ


def _cfg(**sections: Any) -> Any:
    doc: dict[str, Any] = {"filter": {"bias_init_min_s": 1.0}, "record": {"enabled": False}}
    doc.update(sections)
    return parse_gateway(doc)


def make_inputs(
    seconds: float,
    still: float = 2.0,
    seed: int = 0,
    drop: set[tuple[int, int]] | None = None,
    gps: bool = True,
) -> list[tuple[str, float, bytes]]:
    """(channel, t_host arrival, bytes) in arrival order: two wheels at 1660 Hz (4 samples/packet, node clocks with
    drift, USB latency 2 ms + exponential jitter, several frames per read), GGA + HDT at 5 Hz."""
    from pyproj import Transformer

    rng = np.random.default_rng(seed)
    enc = {0: FrameEncoder(0, gyro_fs_dps=2000, odr_hz=ODR_HZ), 1: FrameEncoder(1, gyro_fs_dps=2000, odr_hz=ODR_HZ)}
    drift = {0: 40e-6, 1: -25e-6}
    t0_us = {0: 2_000_000, 1: 9_000_000}
    sign = {0: 1.0, 1: -1.0}
    bias = {0: 0.01, 1: -0.006}
    events: list[tuple[str, float, bytes]] = []
    n_packets = int(seconds / PERIOD)
    for node in (0, 1):
        for k in range(n_packets):
            t_first = k * PERIOD
            t_s = t_first + np.arange(4) / ODR_HZ
            gyro = rng.normal(0.0, 0.004, (4, 3))
            gyro[:, 2] += sign[node] * speed_m_s(t_s - still) / RADIUS_M + bias[node]
            frame = enc[node].encode(int(t0_us[node] + t_first * (1 + drift[node]) * 1e6), int(t_s[-1] * 1e6), gyro)
            if drop and (node, k) in drop:
                continue
            events.append(("wheels", HOST0 + t_s[-1] + 0.0003, frame))  # at the receiver
    # one serial stream: frames keep the receiver's order; USB/OS latency (2 ms + exponential jitter) delays them
    # without reordering (a late chunk holds back everything behind it)
    events.sort(key=lambda e: e[1])
    delayed = np.maximum.accumulate(np.array([e[1] for e in events]) + 0.0017 + rng.exponential(0.0008, len(events)))
    events = [(ch, float(t), data) for (ch, _, data), t in zip(events, delayed, strict=True)]
    if gps:
        to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
        to_ll = Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True)
        e0, n0 = to_utm.transform(LON0, LAT0)
        for k in range(int(seconds * 5)):
            t = k * 0.2
            lon, lat = to_ll.transform(e0 + distance_m(t - still), n0)
            epoch = HOST0 + t
            hh = f"{int(epoch % 86400 // 3600):02d}{int(epoch % 3600 // 60):02d}{epoch % 60:05.2f}"
            body = nmea(f"GPGGA,{hh},{_dm(lat, 2)},N,{_dm(lon, 3)},E,1,11,0.9,520.0,M,47.0,M,,") + nmea("GPHDT,90.0,T")
            events.append(("gps", epoch + 0.03 + rng.exponential(0.005), body))
    events.sort(key=lambda e: e[1])
    # coalesce wheel frames arriving within 1 ms into one read, as a USB serial adapter does
    merged: list[tuple[str, float, bytes]] = []
    for ch, t, data in events:
        if merged and ch == "wheels" and merged[-1][0] == "wheels" and t - merged[-1][1] < 0.001:
            merged[-1] = (ch, t, merged[-1][2] + data)
        else:
            merged.append((ch, t, data))
    return merged


def run_core(core: GatewayCore, inputs: list[tuple[str, float, bytes]], tick_s: float = 0.5) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    next_tick = inputs[0][1] + tick_s
    for ch, t, data in inputs:
        while t >= next_tick:
            out.extend(core.tick(next_tick))
            next_tick += tick_s
        out.extend(core.on_wheel_bytes(t, data) if ch == "wheels" else core.on_gps_bytes(t, data))
    return out


@pytest.fixture(scope="module")
def normal_run() -> tuple[GatewayCore, list[tuple[str, Any]], list[tuple[str, float, bytes]]]:
    inputs = make_inputs(8.0)
    core = GatewayCore(_cfg())
    return core, run_core(core, inputs), inputs


def _keyed(outputs: list[tuple[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    d: dict[str, list[dict[str, Any]]] = {}
    for k, p in outputs:
        d.setdefault(k, []).append(p)
    return d


def test_outputs_every_key_at_rate(normal_run: Any) -> None:
    _core, outputs, inputs = normal_run
    keyed = _keyed(outputs)
    span = inputs[-1][1] - inputs[0][1]
    for wheel in ("left", "right"):
        rows = keyed[f"wheels/{wheel}/speed"]
        assert len(rows) >= 0.97 * 100 * span, len(rows)
        t = np.array([r["t"] for r in rows])
        assert np.all(np.diff(t) > 0) and np.median(np.diff(t)) == pytest.approx(0.01, rel=1e-3)
        assert [r["seq"] for r in rows] == list(range(len(rows)))
        moving = [r for r in rows if r["t"] > HOST0 + 5.0]
        # true speed 1 m/s^2 * (t - 2 s) at the wheel; the estimate follows within a few percent
        for r in moving[::50]:
            truth = float(speed_m_s(np.array([r["t"] - HOST0 - 2.0 - 0.002]))[0])
            assert r["speed_m_s"] == pytest.approx(truth, abs=0.15), (r, truth)
        json.dumps(rows[-1], allow_nan=False)
    assert len(keyed["odometry"]) >= 0.97 * 100 * span
    assert len(keyed["gps"]) == 40 and len(keyed["heading"]) == 40
    assert keyed["gps"][-1]["zone"] == 32 and keyed["gps"][-1]["north"] is True
    poses = keyed["pose"]
    assert {p["source"] for p in poses} == {"gps", "odometry"}
    assert keyed["odometry"][-1]["frame"] == "utm"
    diag = keyed["diagnostics"][-1]
    assert diag["wheels"]["left"]["sample_rate_hz"] == pytest.approx(ODR_HZ, rel=0.05)
    assert diag["decoder"]["crc_errors"] == 0 and diag["gps"]["parser"]["checksum_errors"] == 0
    assert diag["gps"]["fix_quality"] == 1 and diag["gps"]["num_sv"] == 11
    assert abs(diag["wheels"]["left"]["bias_rad_s"] - 0.01) < 0.003
    assert abs(diag["wheels"]["right"]["bias_rad_s"] - 0.006) < 0.003  # right axle is -z: bias sign flips


def test_node_clocks_mapped_onto_host_time(normal_run: Any) -> None:
    core, _, _ = normal_run
    # node n's sample at drive time s has node time t0 + s (1 + d); its true host time is HOST0 + s. The map
    # keeps the minimal latency (2 ms); the two wheels line up within 0.2 ms although their clocks differ by
    # seconds and drift by 65 ppm against each other, and the latency jitters by ~1 ms.
    for node, t0_us, drift in ((0, 2_000_000, 40e-6), (1, 9_000_000, -25e-6)):
        s = 7.5
        fit = core.stream.clock_fit(node)  # wheel index = node id in this config
        assert fit is not None
        mapped = ClockFit(*fit).map(t0_us * 1e-6 + s * (1 + drift) + 3 / ODR_HZ)
        assert mapped - (HOST0 + s + 3 / ODR_HZ) == pytest.approx(0.002, abs=2e-4)


def test_pure_function_of_inputs(normal_run: Any) -> None:
    _, outputs, inputs = normal_run
    again = run_core(GatewayCore(_cfg()), inputs)
    a = [json.dumps(o, sort_keys=True) for o in outputs]
    b = [json.dumps(o, sort_keys=True) for o in again]
    assert a == b


def test_faults_are_counted_and_the_stream_recovers() -> None:
    lost = {(0, k) for k in range(1500, 1530)}  # 30 left packets lost on the radio (72 ms)
    inputs = make_inputs(6.0, drop=lost)
    garbage = np.random.default_rng(5).integers(0, 256, 500, dtype=np.uint8).tobytes()
    faulty: list[tuple[str, float, bytes]] = []
    n_gps = n_bad = 0
    for i, (ch, t, data) in enumerate(inputs):
        if ch == "wheels" and i == 800:
            faulty.append((ch, t - 1e-4, garbage))
            data = data[: len(data) // 2] + data  # a truncated frame, then the frames intact
        if ch == "gps":
            n_gps += 1
            if n_gps % 7 == 3:
                data = data.replace(b",N,", b",S,", 1)  # one flipped field: the checksum no longer matches
                n_bad += 1
            elif n_gps % 11 == 5:
                data = data[:20] + b"\xff\x00" + data[22:]  # binary noise inside a sentence
                n_bad += 1
        faulty.append((ch, t, data))
    core = GatewayCore(_cfg())
    keyed = _keyed(run_core(core, faulty))
    diag = core.diagnostics(faulty[-1][1])
    dec = diag["decoder"]
    assert dec["bytes_skipped"] >= 500 and dec["crc_errors"] + dec["cobs_errors"] >= 1
    assert diag["wheels"]["left"]["lost_packets"] == 30 and diag["wheels"]["left"]["gap_events"] == 1
    gap = diag["wheels"]["left"]["gaps"][0]
    # from the last sample before the gap (packet 1499's last) to the first after it (packet 1530's first)
    assert gap["lost"] == 30
    assert gap["t_start"] - HOST0 == pytest.approx(1500 * PERIOD - 1 / ODR_HZ + 0.002, abs=3e-4)
    assert gap["t_end"] - HOST0 == pytest.approx(1530 * PERIOD + 0.002, abs=3e-4)
    assert diag["wheels"]["right"]["lost_packets"] == 0
    reported = [r for r in keyed["wheels/left/speed"] if r["lost_packets"]]
    assert len(reported) == 1 and reported[0]["lost_packets"] == 30
    assert diag["gps"]["parser"]["checksum_errors"] >= 4 + 2
    assert diag["gps"]["fix_quality"] == 1
    # the stream goes on: speed rows to the end
    assert keyed["wheels/left/speed"][-1]["t"] > faulty[-1][1] - 0.1
    assert len(keyed["gps"]) == n_gps - n_bad  # every intact GGA, none of the corrupted ones


def test_stale_wheel_and_unknown_node() -> None:
    inputs = [e for e in make_inputs(3.0, gps=False) if not (e[0] == "wheels" and 1.0 < e[1] - HOST0 < 1.6)]
    stranger = FrameEncoder(7, odr_hz=ODR_HZ).encode(1000, 1000, np.zeros((4, 3)))
    inputs.insert(10, ("wheels", inputs[9][1] + 1e-5, stranger))
    core = GatewayCore(_cfg())
    out = run_core(core, inputs, tick_s=0.1)
    diags = [p for k, p in out if k == "diagnostics"]
    stale = [d["wheels"]["left"]["stale"] for d in diags]
    assert True in stale and stale[-1] is False  # reported while silent, cleared when samples come back
    assert diags[-1]["wheels"]["left"]["stale_events"] == 1
    assert diags[-1]["unknown_node_samples"] == 4
    assert not math.isnan(diags[-1]["wheels"]["left"]["speed_m_s"])


def test_outputs_do_not_depend_on_how_the_reads_split_the_byte_stream() -> None:
    """Each wheel read split in two at the same arrival time, the cut inside its first frame (so that the frame
    completes in the second part, as when a read ends mid-frame): every output identical and published by the part
    that completes it. A cut anywhere else gives the node clocks other (arrival, newest sample) pairs, hence
    sample times moved by microseconds: the same outputs on the same grid, values within a tolerance."""
    inputs = make_inputs(5.0, seed=3)
    rng = np.random.default_rng(11)
    inside: list[tuple[str, float, bytes]] = []
    anywhere: list[tuple[str, float, bytes]] = []
    for ch, t, data in inputs:
        if ch != "wheels":
            inside.append((ch, t, data))
            anywhere.append((ch, t, data))
            continue
        cut = int(rng.integers(1, data.index(0) + 1))
        inside += [(ch, t, data[:cut]), (ch, t, data[cut:])]
        cut = int(rng.integers(0, len(data) + 1))
        anywhere += [(ch, t, data[:cut]), (ch, t, data[cut:])]

    def per_read(feed: list[tuple[str, float, bytes]], merge: bool) -> list[list[str]]:
        core = GatewayCore(_cfg())
        out: list[list[str]] = []
        for i, (ch, t, data) in enumerate(feed):
            outs = core.on_wheel_bytes(t, data) if ch == "wheels" else core.on_gps_bytes(t, data)
            dumped = [json.dumps(o, sort_keys=True) for o in outs]
            if merge and ch == "wheels" and i + 1 < len(feed) and feed[i + 1][:2] == (ch, t):
                out.append(dumped)  # first part of a split read: joined with the second below
            elif merge and ch == "wheels" and i > 0 and feed[i - 1][:2] == (ch, t) and out:
                out[-1] = out[-1] + dumped
            else:
                out.append(dumped)
        return out

    whole = per_read(inputs, merge=False)
    assert sum(len(c) for c in whole) > 1500
    assert per_read(inside, merge=True) == whole
    a = _keyed(run_core(GatewayCore(_cfg()), inputs, tick_s=100.0))
    b = _keyed(run_core(GatewayCore(_cfg()), anywhere, tick_s=100.0))
    t_end = inputs[-1][1] - 0.1
    for key, field in (("wheels/left/speed", "speed_m_s"), ("wheels/right/speed", "speed_m_s"), ("odometry", "v_m_s")):
        # after the first clock fits (the very first pairs differ most), up to the last complete outputs
        ra = {r["t"]: r[field] for r in a[key] if HOST0 + 1.0 < r["t"] < t_end}
        rb = {r["t"]: r[field] for r in b[key] if HOST0 + 1.0 < r["t"] < t_end}
        assert ra.keys() == rb.keys() and len(ra) > 350, (key, len(ra), len(rb))
        va = np.array([ra[t] for t in ra], dtype=float)
        vb = np.array([rb[t] for t in ra], dtype=float)
        assert np.allclose(va, vb, atol=2e-3, equal_nan=True), np.nanmax(np.abs(va - vb))


def test_hold_until_is_a_lower_bound_of_the_next_output() -> None:
    """`hold_until` (the wheel reader sleeps until then): no chunk that completes a speed or odometry output
    arrives before the hold computed after the previous chunk (once the clock envelopes have settled), and most
    chunks that complete nothing do (so the reader merges them into fewer reads)."""
    inputs = [i for i in make_inputs(12.0, seed=3, gps=False) if i[0] == "wheels"]
    core = GatewayCore(_cfg())
    hold: float | None = None
    early_with_output: list[float] = []
    idle = idle_early = 0
    for _, t, data in inputs:
        out = core.on_wheel_bytes(t, data)
        if t - inputs[0][1] > 3.0 and hold is not None:
            completes = any(k in ("wheels/left/speed", "wheels/right/speed", "odometry") for k, _ in out)
            if completes and t < hold:
                early_with_output.append(hold - t)
            if not completes:
                idle += 1
                idle_early += t < hold
        hold = core.hold_until()
    assert not early_with_output, (len(early_with_output), max(early_with_output))
    assert idle > 500 and idle_early > 0.5 * idle, (idle, idle_early)


def test_odometry_frame_label_matches_its_coordinates_with_batched_publishing() -> None:
    """With [zenoh] publish_batch_s, rows computed before the anchoring (first fix and heading) are published
    after it: each row still says the frame its numbers are in."""
    inputs = make_inputs(6.0, still=1.0, seed=4)
    core = GatewayCore(_cfg(zenoh={"publish_batch_s": 0.3}))
    odom = [p for k, p in run_core(core, inputs) if k == "odometry"]
    assert core.anchored
    frames = [p["frame"] for p in odom]
    assert "local" in frames and "utm" in frames
    for p in odom:
        assert (abs(p["x_m"]) > 1e5) == (p["frame"] == "utm"), p  # UTM easting here is about 6.9e5 m


def test_daemon_threads_carry_their_names_at_the_os_level() -> None:
    """`top -H` and /proc show the daemon's threads by name (serial-wheels, recorder, ...), not all as python."""
    import threading
    from pathlib import Path

    from inertial_gateway.diagnostics import name_os_thread

    seen: list[str] = []

    def body() -> None:
        name_os_thread("serial-wheels-and-more")  # longer than Linux's 15 bytes: cut
        seen.append(Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text().strip())

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen == ["serial-wheels-a"]


def test_pose_due_says_when_stage_2_runs_the_fusion() -> None:
    """`GatewayCore.pose_due` (the daemon yields the CPU before such a stage 2) is True exactly when the stage
    then hands the odometry to the fusion: a pose at [zenoh] pose_rate_hz once the fusion has a fix."""
    core = GatewayCore(_cfg())
    due_and_pose = []
    for ch, t, data in make_inputs(6.0):
        if ch == "gps":
            core.on_gps_bytes(t, data)
            continue
        core.wheel_stage1(t, data)
        due = core.pose_due()
        out = core.wheel_stage2(t)
        due_and_pose.append((due, any(k == "pose" for k, _ in out)))
    assert any(d for d, _ in due_and_pose) and not all(d for d, _ in due_and_pose)
    assert all(d for d, pose in due_and_pose if pose)  # every propagated pose came from a due stage 2
    n_due = sum(d for d, _ in due_and_pose)
    n_pose = sum(p for _, p in due_and_pose)
    assert n_pose >= 0.8 * n_due, (n_pose, n_due)  # due but no pose: only before the fusion's first fix


def test_gps_work_waits_out_the_wheel_window() -> None:
    """A GPS chunk (or the tick) arriving just before a wheel output is due waits until just after it; outside
    that window it is handled at once."""
    import time
    from types import SimpleNamespace

    from inertial_gateway import daemon as dm

    d = dm.Daemon(_cfg())
    d._wheel_reader = SimpleNamespace(next_due=None)  # type: ignore[assignment]
    for due_in, expect_wait in ((None, 0.0), (0.02, 0.0), (-0.01, 0.0), (0.001, 0.001 + dm.WHEEL_WINDOW_AFTER_S)):
        d._wheel_reader.next_due = None if due_in is None else time.time() + due_in
        t0 = time.perf_counter()
        d._wait_out_wheel_window()
        waited = time.perf_counter() - t0
        assert expect_wait - 2e-4 <= waited <= expect_wait + 3e-3, (due_in, waited)
