"""Wire protocol through the Python binding: shared vectors, chunking, garbage, stats, events, error classes."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from inertial_gateway import speedcore as sc

VECTORS = Path(__file__).resolve().parents[1] / "vectors" / "vectors.txt"

# docs/protocol.md section 1, written out independently of the Rust tables.
GYRO_FS = {0: (125, 4.375), 1: (245, 8.75), 2: (500, 17.50), 3: (1000, 35.0), 4: (2000, 70.0)}  # dps, mdps/LSB
ACCEL_FS = {0: (2, 0.061), 1: (4, 0.122), 2: (8, 0.244), 3: (16, 0.488)}  # g, mg/LSB
ODR_HZ = {0: 104, 1: 208, 2: 416, 3: 833, 4: 1660, 5: 800, 6: 400, 7: 200}
G = 9.80665


def gyro_lsb_rad_s(cfg: int) -> float:
    return GYRO_FS[cfg & 7][1] * 1e-3 * math.pi / 180.0


def accel_lsb_m_s2(cfg: int) -> float:
    return ACCEL_FS[(cfg >> 3) & 3][1] * 1e-3 * G


def parse_vectors() -> list[dict]:
    vectors: list[dict] = []
    cur: dict = {}
    for line in VECTORS.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        kind, *fields = line.split()
        if kind == "vector":
            cur = {"name": fields[0], "samples": []}
        elif kind == "radio":
            cur["radio"] = [int(f) for f in fields]
        elif kind in ("g", "i"):
            cur["samples"].append([int(f) for f in fields])
        elif kind in ("status", "rxstatus"):
            cur[kind] = [int(f) for f in fields]
        elif kind == "frame":
            cur["frame"] = bytes.fromhex(fields[0])
        elif kind == "end":
            vectors.append(cur)
    return vectors


def encoder_for(node: int, cfg: int, seq: int) -> sc.FrameEncoder:
    enc = sc.FrameEncoder(node, GYRO_FS[cfg & 7][0], ACCEL_FS[(cfg >> 3) & 3][0], ODR_HZ[cfg >> 5])
    enc.seq = seq
    return enc


def stream_of(n_packets: int, seed: int = 1, imu_every: int = 5, ga_every: int = 3) -> tuple[bytes, list[bytes]]:
    """Two nodes at 1660 Hz, 4-sample GYRO packets with an IMU packet and 3-sample GYRO_ACCEL packets now and then,
    plus status frames."""
    rng = np.random.default_rng(seed)
    encs = [sc.FrameEncoder(0), sc.FrameEncoder(1)]
    t = [1000, 1300]
    frames = []
    for k in range(n_packets):
        node = k % 2
        enc = encs[node]
        if k % 97 == 0:
            frames.append(enc.encode_status(t[node], t[node] + 700, battery_mv=3700 + k % 50))
            continue
        if k % imu_every == 0:
            frames.append(enc.encode(t[node], t[node] + 900, rng.normal(0, 3, (2, 3)), rng.normal(0, 9, (2, 3))))
            t[node] += 2 * 602
        elif k % ga_every == 0:
            frames.append(enc.encode_gyro_accel(t[node], t[node] + 900, rng.normal(0, 3, (3, 3)), rng.normal(0, 9, 3)))
            t[node] += 3 * 602
        else:
            frames.append(enc.encode(t[node], t[node] + 900, rng.normal(0, 3, (4, 3))))
            t[node] += 4 * 602
        if k % 211 == 0:
            frames.append(sc.encode_receiver_status(uptime_ms=k, packets_rx=k))
    return b"".join(frames), frames


def decode_in_chunks(data: bytes, sizes: list[int]) -> tuple[dict[str, np.ndarray], list[dict], dict[str, int]]:
    dec = sc.FrameDecoder()
    parts = []
    events = []
    pos = 0
    i = 0
    while pos < len(data):
        n = sizes[i % len(sizes)]
        parts.append(dec.feed(data[pos : pos + n]))
        events.extend(dec.events())
        pos += n
        i += 1
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return cols, events, dec.stats


def test_vectors_encode_byte_for_byte() -> None:
    vectors = parse_vectors()
    assert len(vectors) == 11
    assert {v["radio"][0] for v in vectors if "radio" in v} == {0, 1, 2, 3}
    for v in vectors:
        if "rxstatus" in v:
            up, rx, ovf, drops, bad, fw, ch = v["rxstatus"]
            got = sc.encode_receiver_status(up, rx, ovf, drops, bad, fw, ch)
        else:
            ptype, node, seq, t_us, cfg, rx_t = v["radio"]
            enc = encoder_for(node, cfg, seq)
            if ptype == 2:
                got = enc.encode_status(t_us, rx_t, *v["status"])
            elif ptype == 3:  # GYRO_ACCEL: the first row has the accelerometer
                rows = v["samples"]
                gyro = np.array([r[:3] for r in rows], dtype=float) * gyro_lsb_rad_s(cfg)
                accel = np.array(rows[0][3:], dtype=float) * accel_lsb_m_s2(cfg)
                got = enc.encode_gyro_accel(t_us, rx_t, gyro, accel)
            else:
                counts = np.array(v["samples"], dtype=float)
                gyro = counts[:, :3] * gyro_lsb_rad_s(cfg)
                accel = counts[:, 3:] * accel_lsb_m_s2(cfg) if ptype == 1 else None
                got = enc.encode(t_us, rx_t, gyro, accel)
            assert enc.seq == (seq + 1) % 65536
        assert got == v["frame"], v["name"]


def test_vectors_decode_to_counts_times_sensitivity() -> None:
    for v in parse_vectors():
        dec = sc.FrameDecoder()
        out = dec.feed(v["frame"])
        events = dec.events()
        assert dec.stats["frames_ok"] == 1 and dec.stats["bytes_skipped"] == 0, v["name"]
        if "rxstatus" in v:
            keys = ["uptime_ms", "packets_rx", "rx_overflows", "serial_drops", "bad_packets", "fw_version", "channel"]
            assert events == [{"kind": "receiver_status", **dict(zip(keys, v["rxstatus"], strict=True))}]
            continue
        ptype, node, seq, t_us, cfg, rx_t = v["radio"]
        if ptype == 2:
            keys = [
                "battery_mv",
                "reset_count",
                "reset_cause",
                "sensor_id",
                "tx_failures",
                "fifo_overflows",
                "fw_version",
            ]
            assert len(out["node"]) == 0
            assert events == [
                {
                    "kind": "node_status",
                    "node": node,
                    "seq": seq,
                    "t_node_s": t_us / 1e6,
                    "t_rx_s": rx_t / 1e6,
                    **dict(zip(keys, v["status"], strict=True)),
                }
            ]
            continue
        rows = v["samples"]
        n = len(rows)
        counts = np.array([r[:3] for r in rows], dtype=float)
        assert out["gyro_rad_s"].shape == (n, 3) and out["accel_m_s2"].shape == (n, 3)
        assert out["node"].dtype == np.uint8 and out["seq"].dtype == np.uint16
        np.testing.assert_array_equal(out["node"], node)
        np.testing.assert_array_equal(out["seq"], seq)
        np.testing.assert_allclose(out["gyro_rad_s"], counts * gyro_lsb_rad_s(cfg), rtol=1e-14, atol=0)
        # the accelerometer where the row has one (IMU: every row; GYRO_ACCEL: the first), NaN elsewhere
        for i, r in enumerate(rows):
            assert len(r) == 3 or ptype == 1 or (ptype == 3 and i == 0), v["name"]
            if len(r) == 6:
                want = np.array(r[3:], dtype=float) * accel_lsb_m_s2(cfg)
                np.testing.assert_allclose(out["accel_m_s2"][i], want, rtol=1e-14, atol=0)
            else:
                assert np.isnan(out["accel_m_s2"][i]).all()
        # one packet only: the sample interval is the fallback 1 / ODR
        expected_t = (t_us + np.arange(n) * 1e6 / ODR_HZ[cfg >> 5]) / 1e6
        np.testing.assert_allclose(out["t_node_s"], expected_t, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(out["t_rx_s"], rx_t / 1e6)


def test_chunking_does_not_change_the_output() -> None:
    data, frames = stream_of(600)
    whole, ev_whole, st_whole = decode_in_chunks(data, [len(data)])
    assert st_whole["frames_ok"] == len(frames)
    assert st_whole["bytes_skipped"] == 0 and st_whole["bytes_ok"] == len(data)
    rnd = random.Random(5)
    for sizes in ([1], [7, 1, 64, 3], [rnd.randint(1, 300) for _ in range(50)], [4096]):
        cols, events, stats = decode_in_chunks(data, sizes)
        for k, col in whole.items():
            np.testing.assert_array_equal(cols[k], col, err_msg=k)  # NaN compares equal here
        assert events == ev_whole
        assert stats == st_whole


def test_samples_roundtrip_within_half_an_lsb_and_saturate() -> None:
    enc = sc.FrameEncoder(0, gyro_fs_dps=500, accel_fs_g=4, odr_hz=833)
    rng = np.random.default_rng(3)
    gyro = rng.uniform(-8, 8, (2, 3))
    accel = rng.uniform(-30, 30, (2, 3))
    gyro[0, 0] = 100.0  # beyond +-500 dps: saturates
    accel[1, 2] = -1e6
    out = sc.FrameDecoder().feed(enc.encode(0, 0, gyro, accel))
    g_lsb = 17.5e-3 * math.pi / 180
    a_lsb = 0.122e-3 * G
    assert out["gyro_rad_s"][0, 0] == pytest.approx(32767 * g_lsb)
    assert out["accel_m_s2"][1, 2] == pytest.approx(-32768 * a_lsb)
    mask = np.ones((2, 3), bool)
    mask[0, 0] = False
    assert np.all(np.abs(out["gyro_rad_s"][mask] - gyro[mask]) <= g_lsb / 2 + 1e-12)
    mask = np.ones((2, 3), bool)
    mask[1, 2] = False
    assert np.all(np.abs(out["accel_m_s2"][mask] - accel[mask]) <= a_lsb / 2 + 1e-12)
    # a single (3,) sample and plain lists are accepted
    one = sc.FrameDecoder().feed(enc.encode(10, 20, [0.1, 0.2, 0.3]))
    assert one["gyro_rad_s"].shape == (1, 3)


def test_gyro_accel_packets_roundtrip_with_the_accelerometer_on_their_first_sample() -> None:
    enc = sc.FrameEncoder(1, gyro_fs_dps=1000, accel_fs_g=8, odr_hz=1660)
    rng = np.random.default_rng(8)
    dec = sc.FrameDecoder()
    g_lsb, a_lsb = 35.0e-3 * math.pi / 180, 0.244e-3 * G
    t = 10_000
    gyro_all, accel_first = [], []
    for k in range(60):
        n = 1 + k % 3
        gyro, accel = rng.uniform(-8, 8, (n, 3)), rng.uniform(-60, 60, 3)
        frame = enc.encode_gyro_accel(t, t + 1500, gyro, accel)
        assert len(frame) <= 41 and frame[-1] == 0 and frame.count(0) == 1
        out = dec.feed(frame)
        assert out["gyro_rad_s"].shape == (n, 3)
        assert np.all(np.abs(out["gyro_rad_s"] - gyro) <= g_lsb / 2 + 1e-12)
        assert np.all(np.abs(out["accel_m_s2"][0] - accel) <= a_lsb / 2 + 1e-12)
        assert np.isnan(out["accel_m_s2"][1:]).all()
        gyro_all.append(gyro)
        accel_first.append(accel)
        t += n * 602
    assert dec.stats["samples"] == sum(len(g) for g in gyro_all) and dec.stats["bad_packets"] == 0
    assert enc.seq == 60
    # a (1, 3) accelerometer and plain lists work; saturation at the full scale as for the other packets
    one = sc.FrameDecoder().feed(enc.encode_gyro_accel(0, 0, [0.1, 0.2, 0.3], [[1e6, -1e6, 0.0]]))
    np.testing.assert_allclose(one["accel_m_s2"][0], [32767 * a_lsb, -32768 * a_lsb, 0.0])
    assert sc.PROTOCOL_TABLES["MAX_GYRO_ACCEL_SAMPLES"] == 3


def test_garbage_between_frames_costs_only_itself() -> None:
    data, frames = stream_of(300, seed=2)
    rnd = random.Random(9)
    noisy = bytearray()
    garbage_bytes = 0
    for f in frames:
        if rnd.random() < 0.3:
            junk = bytes(rnd.randint(1, 255) for _ in range(rnd.randint(1, 100))) + b"\x00"
            noisy += junk
            garbage_bytes += len(junk)
        noisy += f
    dec = sc.FrameDecoder()
    out = dec.feed(noisy)
    clean = sc.FrameDecoder().feed(data)
    st = dec.stats
    assert st["frames_ok"] == len(frames)
    assert st["bytes_skipped"] == garbage_bytes
    assert st["crc_errors"] + st["cobs_errors"] >= 1
    for k in clean:
        np.testing.assert_array_equal(out[k], clean[k])


def test_bit_errors_and_dropped_bytes_lose_only_the_damaged_frames() -> None:
    _, frames = stream_of(400, seed=4, imu_every=1000)
    rnd = random.Random(11)
    damaged_idx = set(rnd.sample(range(1, len(frames) - 1), 40))
    damaged = bytearray()
    for i, f in enumerate(frames):
        b = bytearray(f)
        if i in damaged_idx:
            pos = rnd.randrange(len(b) - 1)  # not the delimiter
            if i % 2:
                b[pos] ^= 1 << rnd.randrange(8)
                if b[pos] == 0:  # the flip made a delimiter: still damage, but keep the count simple
                    b[pos] = 0x5A
            else:
                del b[pos]
        damaged += b
    dec = sc.FrameDecoder()
    out = dec.feed(damaged)
    st = dec.stats
    # every damaged frame rejected (or, for a dropped byte, its packet ruled bad), every other frame decoded
    good = sc.FrameDecoder()
    for i, f in enumerate(frames):
        if i not in damaged_idx:
            good.feed(f)
    expected_ok = len(frames) - len(damaged_idx)
    assert st["frames_ok"] - st["bad_packets"] == expected_ok
    assert st["crc_errors"] + st["cobs_errors"] + st["bad_packets"] == len(damaged_idx)
    assert st["samples"] == good.stats["samples"]
    # no corrupted sample: every decoded (node, seq) row equals the clean decode of that packet
    ref = sc.FrameDecoder().feed(b"".join(frames))

    def rows(cols: dict[str, np.ndarray]) -> list[tuple[int, int, int, bytes]]:
        """(node, seq, sample index within its packet, gyro and accel bytes) of every decoded sample."""
        out_rows, prev, i = [], None, 0
        for n, s, g, a in zip(cols["node"], cols["seq"], cols["gyro_rad_s"], cols["accel_m_s2"], strict=True):
            i = i + 1 if (int(n), int(s)) == prev else 0
            prev = (int(n), int(s))
            out_rows.append((int(n), int(s), i, g.tobytes() + a.tobytes()))
        return out_rows

    ref_rows = {r[:3]: r[3] for r in rows(ref)}
    for r in rows(out):
        assert ref_rows[r[:3]] == r[3]


def test_input_types_and_partial_frames() -> None:
    data, frames = stream_of(50, seed=6)
    ref = sc.FrameDecoder().feed(data)
    for chunk in (data, bytearray(data), memoryview(data), np.frombuffer(data, dtype=np.uint8).data):
        out = sc.FrameDecoder().feed(chunk)
        np.testing.assert_array_equal(out["gyro_rad_s"], ref["gyro_rad_s"])
    with pytest.raises(TypeError):
        sc.FrameDecoder().feed("not bytes")  # type: ignore[arg-type]
    dec = sc.FrameDecoder()
    assert len(frames[1]) == 41
    assert len(dec.feed(frames[1][:30])["node"]) == 0
    assert dec.stats["bytes_in"] == 30 and dec.stats["bytes_ok"] == 0
    dec.reset()  # forgets the partial frame: it counts as skipped
    assert dec.stats["bytes_skipped"] == 30
    assert sc.crc16_ccitt(b"123456789") == 0x29B1
    assert sc.crc16_ccitt(bytearray(b"123456789")) == 0x29B1
    assert sc.PROTOCOL_VERSION == 1


def test_large_feed_with_small_buffer_cap() -> None:
    data, _ = stream_of(3000, seed=7)
    ref = sc.FrameDecoder().feed(data)
    dec = sc.FrameDecoder(max_samples_per_feed=16)
    out = dec.feed(data)  # larger than the kept capacity and past the GIL-release threshold
    assert len(data) > 64 * 1024
    np.testing.assert_array_equal(out["t_node_s"], ref["t_node_s"])
    again = dec.feed(b"")
    assert all(len(c) == 0 for c in again.values()) and again["gyro_rad_s"].shape == (0, 3)


def test_stats_and_events() -> None:
    enc = sc.FrameEncoder(1)
    g = np.zeros((4, 3))
    t = 5_000_000
    parts = [enc.encode(t, t + 400, g), enc.encode_status(t + 100, t + 500, 3650, reset_count=2)]
    t += 2408
    enc.seq = enc.seq + 3  # 3 packets lost
    parts.append(enc.encode(t + 3 * 2408, t + 3 * 2408 + 400, g))
    parts.append(parts[-1])  # a duplicate
    enc.seq = 0  # the node resets: seq and clock restart, the receiver clock goes on
    parts.append(enc.encode(200_000, t + 3 * 2408 + 900_000, g))
    parts.append(enc.encode_status(210_000, t + 3 * 2408 + 910_000, 3650, reset_count=3))
    parts.append(sc.encode_receiver_status(61000, 5000, channel=90))
    parts.append(b"\x07\x07\x07\x00")  # garbage: a cobs error
    dec = sc.FrameDecoder()
    out = dec.feed(b"".join(parts))
    st = dec.stats
    expected_keys = {
        "frames_ok",
        "crc_errors",
        "cobs_errors",
        "bytes_skipped",
        "bad_packets",
        "unknown_frames",
        "packets_lost",
        "gap_events",
        "duplicates",
        "node_resets",
        "samples",
        "bytes_in",
        "bytes_ok",
        "events_dropped",
    }
    assert set(st) == expected_keys
    assert (st["packets_lost"], st["gap_events"], st["duplicates"], st["node_resets"]) == (3, 1, 1, 1)
    assert (st["frames_ok"], st["cobs_errors"], st["bytes_skipped"], st["samples"]) == (7, 1, 4, 12)
    assert st["bytes_in"] == st["bytes_ok"] + st["bytes_skipped"]
    events = dec.events()
    assert [e["kind"] for e in events] == ["node_status", "gap", "reset", "node_status", "receiver_status"]
    assert events[0]["battery_mv"] == 3650 and events[0]["reset_count"] == 2 and events[0]["node"] == 1
    assert events[1]["lost"] == 3 and events[1]["t_node_s"] == pytest.approx((t + 3 * 2408) / 1e6)
    assert events[4]["channel"] == 90 and events[4]["uptime_ms"] == 61000
    # the node clock is carried on across the reset with the receiver clock, not restarted at 0.2 s
    assert events[2]["t_node_s"] == pytest.approx((t + 3 * 2408) / 1e6 + 0.8996, abs=1e-9)
    assert np.all(np.diff(out["t_node_s"]) > 0)
    assert dec.events() == []  # drained


def test_error_classes() -> None:
    assert issubclass(sc.FrameError, sc.SpeedcoreError)
    assert issubclass(sc.ParameterError, sc.SpeedcoreError)
    assert issubclass(sc.SpeedcoreError, Exception)
    with pytest.raises(sc.FrameError, match="node"):
        sc.FrameEncoder(16)
    with pytest.raises(sc.FrameError):
        sc.FrameEncoder(0, gyro_fs_dps=300)
    with pytest.raises(sc.FrameError):
        sc.FrameEncoder(0, odr_hz=1000)
    enc = sc.FrameEncoder(0)
    with pytest.raises(sc.FrameError):
        enc.encode(0, 0, np.zeros((5, 3)))
    with pytest.raises(sc.FrameError):
        enc.encode(0, 0, np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(sc.FrameError):
        enc.encode(0, 0, np.zeros((2, 4)))
    with pytest.raises(sc.FrameError):
        enc.encode(0, 0, np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(sc.FrameError):
        enc.encode_gyro_accel(0, 0, np.zeros((4, 3)), np.zeros(3))  # at most 3 gyro samples
    with pytest.raises(sc.FrameError):
        enc.encode_gyro_accel(0, 0, np.zeros((3, 3)), np.zeros((2, 3)))  # one accelerometer sample
    with pytest.raises(sc.FrameError):
        enc.encode_gyro_accel(0, 0, np.zeros((1, 3)), [np.nan, 0.0, 0.0])
    with pytest.raises(sc.SpeedcoreError):
        enc.encode_status(0, 0, battery_mv=70_000)
    with pytest.raises(sc.FrameError):
        sc.encode_receiver_status(-1, 0)
    with pytest.raises(sc.FrameError):
        enc.seq = 65536
    assert enc.seq == 0, "failed encodes must not advance seq"
    enc.seq = 65535
    enc.encode(2**40, -5, np.zeros((1, 3)))  # times wrap like micros()
    assert enc.seq == 0
