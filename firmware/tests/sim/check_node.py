"""simavr test of the wheel-node image, checker.

Reads what ``sim_node`` logged while the wheel-node firmware ran in simavr against the LSM6DS33 fake (samples
at 1.66 kHz x 1.009) and a fake nRF24L01, with an external reset half-way: both boots send STATUS first (reset
counter 0 then 1 from EEPROM, battery from the ADC), then GYRO_ACCEL packets (the default ``WITH_ACCEL=2``: the
accelerometer decimated by 3 in the sensor FIFO) carrying every gyro sample exactly once and in order and the
accelerometer sample of every third, their ``t_us`` tracking the true sample times, contiguous sequence numbers,
STATUS once a second.
Usage: ``python check_node.py NODE_RADIO.txt NODE_DEBUG.txt``.
"""

from __future__ import annotations

import struct
import sys

import numpy as np

CFG_2000DPS_16G_1660HZ = 4 | (3 << 3) | (4 << 5)


def fake_value(k: int, w: int) -> int:
    """tests/host/fake_lsm6ds33.c fake_imu_value: word w of sample k, as int16."""
    k16 = k & 0xFFFF
    v = (k16, k16 * 31 + 7, ~k16, k16 ^ 0x5555, -k16, k16 + 0x1234)[w] & 0xFFFF
    return v - 0x10000 if v >= 0x8000 else v


def main() -> int:
    """Runs the check; returns the process exit code."""
    radio_path, debug_path = sys.argv[1], sys.argv[2]
    boots: list[list[tuple[int, bytes]]] = [[]]
    runs: list[tuple[float, float]] = []
    summary: dict[str, float] = {}
    reset_ns = None
    with open(radio_path, encoding="ascii") as fh:
        for line in fh:
            p = line.split()
            if p[0] == "packet":
                raw = bytes.fromhex(p[3])
                seq, kind = int(p[1]), (raw[0] >> 4) & 3
                if reset_ns is not None and seq == 0 and kind == 2 and len(boots) == 1:
                    boots.append([])
                boots[-1].append((int(p[2]), raw))
            elif p[0] == "imurun":
                runs.append((float(p[1]), float(p[2])))
            elif p[0] == "reset":
                reset_ns = int(p[1])
            elif p[0] == "summary":
                summary[p[1]] = float(p[2])
    failures: list[str] = []

    def check(cond: bool, what: str) -> None:
        if not cond:
            failures.append(what)

    check(len(boots) == 2 and len(runs) == 2, f"{len(boots)} boots and {len(runs)} sensor runs, want 2 and 2")
    report = []
    for b, (packets, (first_ns, period_ns)) in enumerate(zip(boots, runs)):
        seqs = [struct.unpack_from("<H", raw, 1)[0] for _, raw in packets]
        check(seqs == list(range(len(seqs))), f"boot {b}: sequence numbers not contiguous from 0")
        statuses = [raw for _, raw in packets if (raw[0] >> 4) & 3 == 2]
        gyros = [(t, raw) for t, raw in packets if (raw[0] >> 4) & 3 == 3]
        others = [raw for _, raw in packets if (raw[0] >> 4) & 3 in (0, 1)]
        check(not others, f"boot {b}: {len(others)} GYRO/IMU packets from a WITH_ACCEL=2 image")
        check(bool(packets) and (packets[0][1][0] >> 4) & 3 == 2, f"boot {b}: first packet is not STATUS")
        for raw in statuses:
            check(len(raw) == 19, f"boot {b}: STATUS length {len(raw)}")
            batt, resets, cause, sensor, txf, ovf, fw = struct.unpack_from("<HHBBHHB", raw, 8)
            check(resets == b, f"boot {b}: reset_count {resets}, want {b} (EEPROM counter)")
            check(sensor == 0x69 and fw == 2, f"boot {b}: sensor_id {sensor:#x} fw {fw}")
            check(txf == 0 and ovf == 0, f"boot {b}: tx_failures {txf} fifo_overflows {ovf}")
            check(abs(batt - summary["pin_mv"] * summary["batt_ratio"]) < 30, f"boot {b}: battery_mv {batt}")
            if b == 0:
                check(cause & 0x01 == 0x01, f"boot 0: reset_cause {cause:#x} without PORF")
        seconds_up = (packets[-1][0] - packets[0][0]) / 1e9 if packets else 0
        check(len(statuses) >= int(seconds_up), f"boot {b}: {len(statuses)} STATUS in {seconds_up:.2f} s")
        # Every sample once, in order; t_us against the true sample time.
        k_next = 0
        err = []
        for _, raw in gyros:
            check(len(raw) == 32 and raw[7] == CFG_2000DPS_16G_1660HZ, f"boot {b}: GYRO_ACCEL length/cfg")
            words = struct.unpack_from("<12h", raw, 8)
            k = words[0] & 0xFFFF
            check(k == (k_next & 0xFFFF), f"boot {b}: sample {k} after {k_next - 1}")
            # g0 a0 g1 g2: the accelerometer words are those of the packet's first sample
            want = [fake_value(k_next, w) for w in range(6)]
            want += [fake_value(k_next + s, w) for s in (1, 2) for w in range(3)]
            check(list(words) == want, f"boot {b}: samples {k_next}..{k_next + 2} values")
            t_us = struct.unpack_from("<I", raw, 3)[0]
            true_us = (first_ns + k_next * period_ns) / 1e3
            err.append((t_us - true_us + 2**31) % 2**32 - 2**31)
            k_next += 3
        e = np.array(err[100:])  # after the tracker has settled (~0.25 s)
        check(len(e) > 100, f"boot {b}: only {len(err)} GYRO_ACCEL packets")
        check(len(gyros) > 200 * seconds_up, f"boot {b}: accelerometer at {len(gyros) / max(seconds_up, 1e-9):.0f} Hz")
        if len(e):
            offset = float(np.median(e))
            jitter = e - offset
            rms, worst = float(np.sqrt(np.mean(jitter**2))), float(np.max(np.abs(jitter)))
            check(rms < 12.0 and worst < 40.0, f"boot {b}: t_us jitter rms {rms:.1f} us, max {worst:.1f} us")
            report.append(
                f"boot {b}: {len(gyros)} GYRO_ACCEL + {len(statuses)} STATUS, {k_next} samples in order "
                f"({len(gyros)} with the accelerometer: {len(gyros) / seconds_up:.0f} Hz), "
                f"t_us - true {offset:.1f} us (clock offset), jitter rms {rms:.1f} max {worst:.1f} us"
            )
    with open(debug_path, "rb") as fb:
        text = fb.read().decode("ascii", "replace")
    check(
        text.count("wheel node 0 fw 2") == 2 and "resets 0" in text and "resets 1" in text and "who 105" in text,
        f"debug UART text unexpected: {text[:200]!r}",
    )
    check(
        summary.get("imu_config_errors", 1) == 0 and summary.get("radio_spi_errors", 1) == 0,
        "the fakes saw register misuse",
    )
    if failures:
        for msg in failures[:40]:
            print("FAIL:", msg)
        return 1
    print("check_node: " + "; ".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
