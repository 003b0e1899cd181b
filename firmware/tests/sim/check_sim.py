"""simavr test, checker: the gateway's decoder reads the receiver firmware's serial output without an error.

Decodes ``uart.bin`` (captured by ``sim_receiver`` from the receiver image running in simavr) with
``inertial_gateway.speedcore.FrameDecoder`` and compares it with ``injected.txt`` (what the simulated wheel nodes
put on the air and when it reached the receiver's radio): no CRC, COBS or skipped bytes, every injected packet
present with its exact samples, lost-packet counts equal to the injected gaps, receiver timestamps within a few
hundred microseconds of the simulated arrival, the accelerometer sample of every GYRO_ACCEL packet on its first
sample (NaN on the others), RECEIVER_STATUS once a second with clean counters.
Usage: ``python check_sim.py UART.bin INJECTED.txt [CHANNEL]``.
"""

from __future__ import annotations

import math
import random
import struct
import sys

import numpy as np

GYRO_2000_RAD_S_PER_LSB = 70.0e-3 * math.pi / 180.0
ACCEL_16G_M_S2_PER_LSB = 0.488e-3 * 9.80665
GYRO, GYRO_ACCEL = 0, 3


def data_samples(raw: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """(gyro counts (n, 3), accelerometer counts (3,) of sample 0 or None) of a GYRO or GYRO_ACCEL packet."""
    words = np.array(struct.unpack(f"<{(len(raw) - 8) // 2}h", raw[8:]), dtype=np.float64)
    if (raw[0] >> 4) & 3 == GYRO:
        return words.reshape(-1, 3), None
    return np.concatenate([words[:3], words[6:]]).reshape(-1, 3), words[3:6]


def main() -> int:
    """Runs the check; returns the process exit code."""
    from inertial_gateway.speedcore import FrameDecoder

    uart_path, injected_path = sys.argv[1], sys.argv[2]
    channel = int(sys.argv[3]) if len(sys.argv) > 3 else 76
    packets: dict[tuple[int, int], tuple[int, bytes]] = {}
    gaps: dict[int, list[int]] = {}
    summary: dict[str, float] = {}
    with open(injected_path, encoding="ascii") as fh:
        for line in fh:
            p = line.split()
            if p[0] == "packet":
                pkey = (int(p[1]), int(p[2]))
                assert pkey not in packets, f"packet {pkey} injected twice"
                packets[pkey] = (int(p[3]), bytes.fromhex(p[4]))
            elif p[0] == "gap":
                gaps.setdefault(int(p[1]), []).append(int(p[2]))
            elif p[0] == "summary":
                summary[p[1]] = float(p[2])
            elif p[0] == "failed":
                raise AssertionError(f"a simulated node gave up on a packet: {line.strip()}")
    with open(uart_path, "rb") as fb:
        data = fb.read()
    dec = FrameDecoder()
    rng = random.Random(7)
    parts: dict[str, list[np.ndarray]] = {}
    events: list[dict] = []
    pos = 0
    while pos < len(data):
        step = rng.randint(1, 300)
        for col, arr in dec.feed(data[pos : pos + step]).items():
            parts.setdefault(col, []).append(np.asarray(arr))
        events.extend(dec.events())
        pos += step
    got = {k: np.concatenate(v) for k, v in parts.items()}
    stats = dec.stats
    failures: list[str] = []

    def check(cond: bool, what: str) -> None:
        if not cond:
            failures.append(what)

    for name in (
        "crc_errors",
        "cobs_errors",
        "bytes_skipped",
        "bad_packets",
        "unknown_frames",
        "duplicates",
        "node_resets",
    ):
        check(stats[name] == 0, f"stats[{name}] = {stats[name]}, want 0")
    rx_status = [e for e in events if e["kind"] == "receiver_status"]
    node_status = [e for e in events if e["kind"] == "node_status"]
    check(
        stats["frames_ok"] == len(packets) + len(rx_status),
        f"frames_ok {stats['frames_ok']} != {len(packets)} packets + {len(rx_status)} status",
    )
    lost = sum(sum(v) for v in gaps.values())
    check(stats["packets_lost"] == lost, f"packets_lost {stats['packets_lost']} != injected gaps {lost}")
    check(stats["gap_events"] == sum(len(v) for v in gaps.values()), "gap_events differ from the injected gaps")
    for node, want in gaps.items():
        have = [e["lost"] for e in events if e["kind"] == "gap" and e["node"] == node]
        check(have == want, f"node {node}: gap events {have} != injected {want}")

    # Every injected packet, exactly once, with its samples; receiver time close to the simulated arrival.
    types = {k: (raw[0] >> 4) & 3 for k, (_, raw) in packets.items()}
    data_keys = {k for k, t in types.items() if t in (GYRO, GYRO_ACCEL)}
    status_keys = {k for k, t in types.items() if t == 2}
    n_samples = {k: len(data_samples(packets[k][1])[0]) for k in data_keys}
    want_rows = sum(n_samples.values())
    rows = list(zip(got["node"].tolist(), got["seq"].tolist()))
    check(len(rows) == want_rows, f"{len(rows)} samples, want {want_rows}")
    check(set(rows) == data_keys, "the decoded data packets are not exactly the injected ones")
    check({(e["node"], e["seq"]) for e in node_status} == status_keys, "node_status events differ from injected")
    latency_us = []
    accel_packets = {0: 0, 1: 0}
    i = 0
    while i < len(rows):
        key = rows[i]
        if key not in packets:
            i += 1
            continue
        delivered_ns, raw = packets[key]
        counts, accel = data_samples(raw)
        n = len(counts)
        decoded = got["gyro_rad_s"][i : i + n]
        check(np.array_equal(np.rint(decoded / GYRO_2000_RAD_S_PER_LSB), counts), f"samples of {key} differ")
        check(all(r == key for r in rows[i : i + n]), f"packet {key}: its {n} samples are not together")
        acc = got["accel_m_s2"][i : i + n]
        if accel is None:
            check(bool(np.isnan(acc).all()), f"GYRO packet {key}: accelerometer not NaN")
        else:
            accel_packets[key[0]] += 1
            check(np.array_equal(np.rint(acc[0] / ACCEL_16G_M_S2_PER_LSB), accel), f"accelerometer of {key} differs")
            check(bool(np.isnan(acc[1:]).all()), f"GYRO_ACCEL packet {key}: accelerometer on a later sample")
        latency_us.append(got["t_rx_s"][i] * 1e6 - delivered_ns / 1e3)
        i += n
    lat = np.array(latency_us)
    if len(lat):
        # The firmware's micros() starts when main() runs, a few hundred microseconds after reset (the C start-up
        # clears .bss first): a constant offset. On top of it a packet is stamped by the next radio poll (every
        # 50 us), later only when it waited in the FIFO behind others.
        spread = lat.max() - lat.min()
        check(-1000.0 < lat.min() < 50.0, f"receiver clock offset {lat.min():.1f} us")
        check(spread < 250.0, f"receiver timestamps vs arrival spread over {spread:.1f} us")
    for e in node_status:
        for field_name, value in (
            ("battery_mv", 3800),
            ("reset_count", 5),
            ("reset_cause", 1),
            ("sensor_id", 0x69),
            ("tx_failures", 0),
            ("fifo_overflows", 0),
            ("fw_version", 2),
        ):
            check(e[field_name] == value, f"node_status {field_name} = {e[field_name]}, want {value}")

    seconds = summary["seconds"]
    for node, count in accel_packets.items():
        # the accelerometer rate each node's stream carries through the receiver (at least 200 Hz is the target)
        check(count / (seconds - 0.25) > 350.0, f"node {node}: only {count} accelerometer samples in {seconds} s")
    check(len(rx_status) == int(seconds), f"{len(rx_status)} RECEIVER_STATUS frames in {seconds} s")
    last_rx = 0
    for k, e in enumerate(rx_status, start=1):
        check(abs(e["uptime_ms"] - 1000 * k) <= 5, f"receiver status {k}: uptime_ms {e['uptime_ms']}")
        check(e["serial_drops"] == 0 and e["bad_packets"] == 0, f"receiver status {k}: drops/bad packets {e}")
        check(e["channel"] == channel and e["fw_version"] == 2, f"receiver status {k}: channel/fw {e}")
        check(e["packets_rx"] >= last_rx, "packets_rx went backwards")
        last_rx = e["packets_rx"]
    check(last_rx <= len(packets), "packets_rx larger than what was sent")

    if failures:
        for msg in failures[:40]:
            print("FAIL:", msg)
        return 1
    print(
        f"check_sim: {len(data)} bytes, {stats['frames_ok']} frames, "
        f"{sum(t == GYRO_ACCEL for t in types.values())} GYRO_ACCEL + {sum(t == GYRO for t in types.values())} GYRO + "
        f"{len(status_keys)} STATUS packets all present ({len(data_keys) / (seconds - 0.25):.0f} data packets/s, "
        f"accelerometer {accel_packets[0] / (seconds - 0.25):.0f} / {accel_packets[1] / (seconds - 0.25):.0f} Hz), "
        f"{lost} lost = injected gaps, {len(rx_status)} RECEIVER_STATUS, zero decoder "
        f"errors; receiver timestamp - arrival {lat.min():.1f} .. {lat.max():.1f} us "
        f"(median {np.median(lat):.1f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
