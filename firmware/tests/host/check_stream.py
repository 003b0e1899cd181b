"""Host test (b), checker: the Rust decoder accepts the bytes the C code produced.

Decodes the stream written by ``gen_stream`` with ``inertial_gateway.speedcore.FrameDecoder`` (fed in random
chunk sizes) and compares every sample, event and counter with the generator's inputs (the ``.txt`` written
alongside). Usage: ``python check_stream.py STREAM.bin INPUTS.txt``.
"""

from __future__ import annotations

import math
import random
import sys
from dataclasses import dataclass, field

import numpy as np

# docs/protocol.md section 1: sensitivities per LSB.
GYRO_MDPS_PER_LSB = {0: 4.375, 1: 8.75, 2: 17.5, 3: 35.0, 4: 70.0}
ACCEL_MG_PER_LSB = {0: 0.061, 1: 0.122, 2: 0.244, 3: 0.488}
ODR_HZ = {0: 104.0, 1: 208.0, 2: 416.0, 3: 833.0, 4: 1660.0, 5: 800.0, 6: 400.0, 7: 200.0}
G_M_S2 = 9.80665
WRAP_US = 1 << 32


@dataclass
class Expected:
    """Everything the decoder should report, built from the generator's inputs."""

    node: list[int] = field(default_factory=list)
    seq: list[int] = field(default_factory=list)
    t_first_us: list[int] = field(default_factory=list)  # raw u32 of the packet, for sample 0
    sample_index: list[int] = field(default_factory=list)  # i within the packet
    odr: list[int] = field(default_factory=list)
    rx_t_us: list[int] = field(default_factory=list)
    gyro_counts: list[tuple[int, int, int]] = field(default_factory=list)
    gyro_fs: list[int] = field(default_factory=list)
    accel_counts: list[tuple[int, int, int] | None] = field(default_factory=list)
    accel_fs: list[int] = field(default_factory=list)
    node_status: list[dict[str, int]] = field(default_factory=list)
    receiver_status: list[dict[str, int]] = field(default_factory=list)
    lost: dict[int, list[int]] = field(default_factory=dict)
    frames: int = 0


def parse_inputs(path: str) -> Expected:
    """Reads the generator's text description of the stream."""
    exp = Expected()
    with open(path, encoding="ascii") as fh:
        for line in fh:
            p = line.split()
            if not p:
                continue
            if p[0] == "radio":
                rx_t, ptype, node, seq, t_us, cfg, n = (int(v) for v in p[1:8])
                vals = [int(v) for v in p[8:]]
                # GYRO: 3 values a sample; IMU: 6; GYRO_ACCEL: 6 for the first sample (with its accelerometer), 3 after
                widths = [3] * n if ptype == 0 else [6] * n if ptype == 1 else [6] + [3] * (n - 1)
                assert len(vals) == sum(widths), line
                starts = [sum(widths[:i]) for i in range(n)]
                for i, (start, width) in enumerate(zip(starts, widths)):
                    s = vals[start : start + width]
                    exp.node.append(node)
                    exp.seq.append(seq)
                    exp.t_first_us.append(t_us)
                    exp.sample_index.append(i)
                    exp.odr.append(cfg >> 5)
                    exp.rx_t_us.append(rx_t)
                    exp.gyro_counts.append((s[0], s[1], s[2]))
                    exp.gyro_fs.append(cfg & 7)
                    exp.accel_counts.append((s[3], s[4], s[5]) if width == 6 else None)
                    exp.accel_fs.append((cfg >> 3) & 3)
                exp.frames += 1
            elif p[0] == "status":
                status_keys = (
                    "rx_t_us",
                    "node",
                    "seq",
                    "t_us",
                    "cfg",
                    "battery_mv",
                    "reset_count",
                    "reset_cause",
                    "sensor_id",
                    "tx_failures",
                    "fifo_overflows",
                    "fw_version",
                )
                exp.node_status.append(dict(zip(status_keys, (int(v) for v in p[1:]))))
                exp.frames += 1
            elif p[0] == "rxstatus":
                rx_keys = (
                    "uptime_ms",
                    "packets_rx",
                    "rx_overflows",
                    "serial_drops",
                    "bad_packets",
                    "fw_version",
                    "channel",
                )
                exp.receiver_status.append(dict(zip(rx_keys, (int(v) for v in p[1:]))))
                exp.frames += 1
            elif p[0] == "lost":
                exp.lost.setdefault(int(p[1]), []).append(int(p[2]))
            else:
                raise ValueError(f"unknown input line: {line!r}")
    return exp


def unwrap_us(raw: np.ndarray) -> np.ndarray:
    """Unwraps a u32 microsecond series (consecutive steps shorter than 2^31), starting at its first value."""
    steps = np.diff(raw.astype(np.int64))
    steps = np.mod(steps + (1 << 31), WRAP_US) - (1 << 31)
    return np.concatenate(([raw[0]], raw[0] + np.cumsum(steps))).astype(np.int64)


def main() -> int:
    """Runs the check; returns the process exit code."""
    from inertial_gateway.speedcore import FrameDecoder  # the built extension, helper "decoder"

    stream_path, inputs_path = sys.argv[1], sys.argv[2]
    exp = parse_inputs(inputs_path)
    with open(stream_path, "rb") as fb:
        data = fb.read()
    dec = FrameDecoder()
    rng = random.Random(4242)
    cols: dict[str, list[np.ndarray]] = {}
    events: list[dict] = []
    pos = 0
    while pos < len(data):
        step = rng.choice((1, 2, 7, 41, 64, 500, 4096, 65536))
        out = dec.feed(data[pos : pos + step])
        for key, arr in out.items():
            cols.setdefault(key, []).append(np.asarray(arr))
        events.extend(dec.events())
        pos += step
    got = {key: np.concatenate(parts) for key, parts in cols.items()}
    stats = dec.stats
    n = len(exp.node)
    failures: list[str] = []

    def check(cond: bool, what: str) -> None:
        if not cond:
            failures.append(what)

    # Counters (docs/protocol.md section 3): not a single error.
    for key in (
        "crc_errors",
        "cobs_errors",
        "bytes_skipped",
        "bad_packets",
        "unknown_frames",
        "duplicates",
        "node_resets",
    ):
        check(stats[key] == 0, f"stats[{key}] = {stats[key]}, want 0")
    check(stats["frames_ok"] == exp.frames, f"frames_ok {stats['frames_ok']} != {exp.frames}")
    check(stats["samples"] == n, f"samples {stats['samples']} != {n}")
    total_lost = sum(sum(v) for v in exp.lost.values())
    gap_count = sum(len(v) for v in exp.lost.values())
    check(stats["packets_lost"] == total_lost, f"packets_lost {stats['packets_lost']} != {total_lost}")
    check(stats["gap_events"] == gap_count, f"gap_events {stats['gap_events']} != {gap_count}")

    # Samples, value by value.
    check(len(got["node"]) == n, f"{len(got['node'])} samples decoded, want {n}")
    if len(got["node"]) == n:
        node = np.array(exp.node)
        check(np.array_equal(got["node"], node), "node column differs")
        check(np.array_equal(got["seq"].astype(np.int64), np.array(exp.seq)), "seq column differs")
        gyro_counts = np.array(exp.gyro_counts, dtype=np.float64)
        gyro_scale = np.array([GYRO_MDPS_PER_LSB[c] for c in exp.gyro_fs]) * 1e-3 * math.pi / 180.0
        want_gyro = gyro_counts * gyro_scale[:, None]
        gyro = got["gyro_rad_s"]
        check(np.array_equal(np.rint(gyro / gyro_scale[:, None]), gyro_counts), "gyro counts differ")
        check(bool(np.all(np.abs(gyro - want_gyro) <= 1e-12 * np.abs(want_gyro) + 1e-15)), "gyro values differ")
        has_accel = np.array([a is not None for a in exp.accel_counts])
        accel = got["accel_m_s2"]
        check(bool(np.all(np.isnan(accel[~has_accel]))), "accel not NaN on the samples without one")
        acc_counts = np.array([a for a in exp.accel_counts if a is not None], dtype=np.float64)
        acc_scale = np.array([ACCEL_MG_PER_LSB[c] for c, a in zip(exp.accel_fs, exp.accel_counts) if a is not None])
        acc_scale = acc_scale * 1e-3 * G_M_S2
        check(np.array_equal(np.rint(accel[has_accel] / acc_scale[:, None]), acc_counts), "accel counts differ")
        want_acc = acc_counts * acc_scale[:, None]
        check(
            bool(np.all(np.abs(accel[has_accel] - want_acc) <= 1e-12 * np.abs(want_acc) + 1e-15)), "accel values differ"
        )
        # Receiver clock: the u32 arrival times, unwrapped.
        rx = unwrap_us(np.array(exp.rx_t_us, dtype=np.int64))
        check(bool(np.all(np.abs(got["t_rx_s"] * 1e6 - rx) < 1e-3)), "t_rx_s differs from the unwrapped rx_t_us")
        # Node clock: sample 0 of each packet is exactly its t_us (unwrapped per node); sample i is
        # t_us + i * dt with dt close to 1e6 / ODR (the generator's clocks run at the nominal rate).
        t_node_us = got["t_node_s"] * 1e6
        first = np.array(exp.sample_index) == 0
        idx = np.array(exp.sample_index)
        t_first = np.array(exp.t_first_us, dtype=np.int64)
        odr = np.array([ODR_HZ[c] for c in exp.odr])
        for nd in sorted(set(exp.node)):
            sel = node == nd
            want_first = unwrap_us(t_first[sel & first])
            check(
                bool(np.all(np.abs(t_node_us[sel & first] - want_first) < 1e-3)),
                f"node {nd}: t_node_s of first samples differ from the unwrapped t_us",
            )
            base = np.repeat(want_first, np.bincount(np.cumsum(first[sel]) - 1))
            dt_nominal = 1e6 / odr[sel]
            err = t_node_us[sel] - (base + idx[sel] * dt_nominal)
            check(
                bool(np.all(np.abs(err) <= 2.0 + 0.01 * dt_nominal * idx[sel])),
                f"node {nd}: intra-packet sample times off by up to {np.max(np.abs(err)):.2f} us",
            )

    # Events: node and receiver status exactly, gaps per node, no resets.
    node_status = [e for e in events if e["kind"] == "node_status"]
    check(
        len(node_status) == len(exp.node_status), f"{len(node_status)} node_status events, want {len(exp.node_status)}"
    )
    for e, w in zip(node_status, exp.node_status):
        for key in (
            "node",
            "seq",
            "battery_mv",
            "reset_count",
            "reset_cause",
            "sensor_id",
            "tx_failures",
            "fifo_overflows",
            "fw_version",
        ):
            check(e[key] == w[key], f"node_status {key}: {e[key]} != {w[key]}")
    rx_status = [e for e in events if e["kind"] == "receiver_status"]
    check(len(rx_status) == len(exp.receiver_status), "receiver_status event count differs")
    for e, w in zip(rx_status, exp.receiver_status):
        for key, value in w.items():
            check(e[key] == value, f"receiver_status {key}: {e[key]} != {value}")
    for nd in sorted(set(exp.node)):
        gaps = [e["lost"] for e in events if e["kind"] == "gap" and e["node"] == nd]
        check(gaps == exp.lost.get(nd, []), f"node {nd}: gap events {gaps[:5]}... != {exp.lost.get(nd, [])[:5]}...")
    check(not [e for e in events if e["kind"] == "reset"], "unexpected reset events")

    if failures:
        for msg in failures[:40]:
            print("FAIL:", msg)
        return 1
    print(
        f"check_stream: {stats['frames_ok']} frames, {n} samples, {total_lost} lost packets in {gap_count} gaps, "
        f"{len(node_status)} node and {len(rx_status)} receiver status events: all match, zero decoder errors"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
