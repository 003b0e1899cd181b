"""simavr test, checker: the gateway's decoder reads the receiver firmware's serial output without an error.

Decodes ``uart.bin`` (captured by ``sim_receiver`` from the receiver image running in simavr) with
``inertial_gateway.speedcore.FrameDecoder`` and compares it with ``injected.txt`` (what the simulated wheel nodes
put on the air and when it reached the receiver's radio): no CRC, COBS or skipped bytes, every injected packet
present with its exact samples, lost-packet counts equal to the injected gaps, receiver timestamps within a few
hundred microseconds of the simulated arrival, RECEIVER_STATUS once a second with clean counters.
Usage: ``python check_sim.py UART.bin INJECTED.txt [CHANNEL]``.
"""

from __future__ import annotations

import math
import random
import struct
import sys

import numpy as np

GYRO_2000_RAD_S_PER_LSB = 70.0e-3 * math.pi / 180.0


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
    gyro_keys = {k for k, (_, raw) in packets.items() if (raw[0] >> 4) & 3 == 0}
    status_keys = {k for k, (_, raw) in packets.items() if (raw[0] >> 4) & 3 == 2}
    rows = list(zip(got["node"].tolist(), got["seq"].tolist()))
    check(len(rows) == 4 * len(gyro_keys), f"{len(rows)} samples, want {4 * len(gyro_keys)}")
    check(set(rows) == gyro_keys, "the decoded GYRO packets are not exactly the injected ones")
    check({(e["node"], e["seq"]) for e in node_status} == status_keys, "node_status events differ from injected")
    latency_us = []
    for i in range(0, min(len(rows), 4 * len(gyro_keys)), 4):
        key = rows[i]
        if key not in packets:
            continue
        delivered_ns, raw = packets[key]
        counts = np.array(struct.unpack("<12h", raw[8:32]), dtype=np.float64).reshape(4, 3)
        decoded = got["gyro_rad_s"][i : i + 4]
        check(np.array_equal(np.rint(decoded / GYRO_2000_RAD_S_PER_LSB), counts), f"samples of {key} differ")
        check(all(r == key for r in rows[i : i + 4]), f"packet {key}: its 4 samples are not together")
        latency_us.append(got["t_rx_s"][i] * 1e6 - delivered_ns / 1e3)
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
            ("fw_version", 1),
        ):
            check(e[field_name] == value, f"node_status {field_name} = {e[field_name]}, want {value}")

    seconds = summary["seconds"]
    check(len(rx_status) == int(seconds), f"{len(rx_status)} RECEIVER_STATUS frames in {seconds} s")
    last_rx = 0
    for k, e in enumerate(rx_status, start=1):
        check(abs(e["uptime_ms"] - 1000 * k) <= 5, f"receiver status {k}: uptime_ms {e['uptime_ms']}")
        check(e["serial_drops"] == 0 and e["bad_packets"] == 0, f"receiver status {k}: drops/bad packets {e}")
        check(e["channel"] == channel and e["fw_version"] == 1, f"receiver status {k}: channel/fw {e}")
        check(e["packets_rx"] >= last_rx, "packets_rx went backwards")
        last_rx = e["packets_rx"]
    check(last_rx <= len(packets), "packets_rx larger than what was sent")

    if failures:
        for msg in failures[:40]:
            print("FAIL:", msg)
        return 1
    print(
        f"check_sim: {len(data)} bytes, {stats['frames_ok']} frames, {len(gyro_keys)} GYRO + {len(status_keys)} "
        f"STATUS packets all present, {lost} lost = injected gaps, {len(rx_status)} RECEIVER_STATUS, zero decoder "
        f"errors; receiver timestamp - arrival {lat.min():.1f} .. {lat.max():.1f} us "
        f"(median {np.median(lat):.1f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
