"""Speed and memory of speedcore's hot path beside the alternatives, on the same data.

- Rate filters on one synthetic axle-gyro stream (a drive profile at 1660 Hz with LSM6DS33 noise and a bias):
  our batch KalmanRate (eqs. 9-12) and RlsRate (eqs. 13-14), filterpy's KalmanFilter on the same 2-state model,
  scipy.signal.lfilter of the same steady-state filter (exact: the observable sum is a first-order low-pass),
  a plain Python loop of the same 2x2 recurrence, padasip's FilterRLS and a plain numpy loop of eqs. 13-14
  (same regressor as ours).
- Decoder: FrameDecoder on a serial stream built with FrameEncoder (two wheel nodes, 4 samples per packet).

Timings: time.perf_counter, best of a few repeats; the slow pure-Python alternatives run on a prefix of the data
and are reported per sample. Ours twice: one call on the whole stream (it then returns two fresh 16 MB arrays,
and on a loaded VM the page faults of touching them can cost more than the loop), and in 16384-sample chunks as the
pipeline feeds it (buffers reused by the allocator). Memory: each method again in a fresh process, the peak RSS
(VmHWM, reset through /proc/self/clear_refs once the data is loaded) above the RSS at that point; this counts
Rust allocations too, which tracemalloc would not.
Run: .venv/bin/python bench/bench_speedcore.py
"""

from __future__ import annotations

import ctypes
import functools
import math
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from inertial_gateway import speedcore as sc

FS = 1660.0
N = 2_000_000  # samples of the fast methods (20 minutes at 1660 Hz)
N_SLOW = 20_000  # samples of the pure-Python alternatives
N_DECODE = 400_000  # samples in the decoder stream
BIAS = 0.02


def make_data(n: int = N) -> np.ndarray:
    t = np.arange(n) / FS
    period = 60.0
    phase = t % period
    omega = np.interp(phase, [0, 5, 15, 35, 45, 60], [0, 0, 30, 30, 0, 0]) + 0.8 * np.sin(2 * np.pi * 0.7 * t)
    sigma = math.sqrt(sc.GyroNoise.lsm6ds33().white_variance_rad2_s2(FS))
    return omega + BIAS + sigma * np.random.default_rng(0).standard_normal(n)


def kf_model() -> tuple[sc.KalmanRate, float, float, float, tuple[float, float]]:
    kf = sc.KalmanRate(FS, sc.GyroNoise.lsm6ds33(), initial_bias_rad_s=BIAS)
    q_w, q_b, r = kf.variances
    return kf, q_w, q_b, r, kf.gain


# ----------------------------------------------------------------------------------------------- methods


def ours_kf(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kf, *_ = kf_model()
    return kf.process(z)


def ours_rls(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return sc.RlsRate(0.99, BIAS).process(z)


CHUNK = 16384


def ours_kf_chunked(z: np.ndarray) -> object:
    kf, *_ = kf_model()
    return [kf.process(z[i : i + CHUNK]) for i in range(0, len(z), CHUNK)]


def ours_rls_chunked(z: np.ndarray) -> object:
    rls = sc.RlsRate(0.99, BIAS)
    return [rls.process(z[i : i + CHUNK]) for i in range(0, len(z), CHUNK)]


def scipy_lfilter_kf(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same steady-state filter: s = omega + b is a first-order low-pass; omega, b follow from s."""
    import scipy.signal

    _, _, _, _, (k1, k2) = kf_model()
    lam = k1 + k2
    pole = math.exp(-lam)
    s, _ = scipy.signal.lfilter([1 - pole], [1, -pole], z, zi=[pole * BIAS])
    y2 = (k2 * 0.0 - k1 * BIAS) / lam  # the unobservable coordinate, constant
    return k1 / lam * s + y2, k2 / lam * s - y2


def filterpy_kf(z: np.ndarray) -> np.ndarray:
    from filterpy.kalman import KalmanFilter

    _, q_w, q_b, r, _ = kf_model()
    f = KalmanFilter(dim_x=2, dim_z=1)
    f.F, f.H, f.Q, f.R = np.eye(2), np.array([[1.0, 1.0]]), np.diag([q_w, q_b]), np.array([[r]])
    f.P = np.zeros((2, 2))
    f.x = np.array([[0.0], [BIAS]])
    out = np.empty(len(z))
    for i, zi in enumerate(z):
        f.predict()
        f.update(zi)
        out[i] = f.x[0, 0]
    return out


def python_loop_kf(z: np.ndarray) -> list[float]:
    kf, *_ = kf_model()
    (a11, a12), (a21, a22) = kf.discrete_system[0].tolist()
    b1, b2 = kf.discrete_system[1].tolist()
    w, b = 0.0, BIAS
    out = []
    for zi in z.tolist():
        w, b = a11 * w + a12 * b + b1 * zi, a21 * w + a22 * b + b2 * zi
        out.append(w)
    return out


def padasip_rls(z: np.ndarray) -> np.ndarray:
    from padasip.filters import FilterRLS

    lam = 0.99
    x = np.column_stack([np.arange(len(z)) / round(1 / (1 - lam)), np.ones(len(z))])
    f = FilterRLS(2, mu=lam, eps=1.0, w=np.array([0.0, BIAS]))
    y, _, _ = f.run(z, x)
    return y


def numpy_loop_rls(z: np.ndarray) -> np.ndarray:
    lam = 0.99
    w = round(1 / (1 - lam))
    beta, p = np.array([0.0, BIAS]), np.eye(2)
    out = np.empty(len(z))
    for n, y in enumerate(z):
        x = np.array([n / w, 1.0])
        px = p @ x
        p = (p - np.outer(px, px) / (lam + x @ px)) / lam
        beta = beta + p @ x * (y - x @ beta)
        out[n] = x @ beta
    return out


def make_stream(n: int = N_DECODE) -> bytes:
    rng = np.random.default_rng(1)
    encs = [sc.FrameEncoder(0), sc.FrameEncoder(1)]
    parts = []
    dt_us = 1e6 / FS
    for k in range(0, n // 2, 4):
        for node, enc in enumerate(encs):
            t_us = int(k * dt_us) + node * 7
            parts.append(enc.encode(t_us, t_us + 900, 2.0 * rng.standard_normal((4, 3))))
    return b"".join(parts)


def ours_decoder(stream: bytes) -> int:
    d = sc.FrameDecoder()
    n = 0
    chunk = 64 * 1024  # as the serial reader would hand it over
    for i in range(0, len(stream), chunk):
        n += len(d.feed(stream[i : i + chunk])["node"])
    return n


FILTERS: dict[str, tuple[str, Callable[[np.ndarray], object], int]] = {
    "ours_kf": ("speedcore KalmanRate.process (eqs. 9-12), one call", ours_kf, N),
    "ours_kf_chunks": ("speedcore KalmanRate.process, 16384-sample chunks", ours_kf_chunked, N),
    "lfilter_kf": ("scipy.signal.lfilter, same steady-state KF", scipy_lfilter_kf, N),
    "python_kf": ("plain Python loop, same 2x2 recurrence", python_loop_kf, N_SLOW * 10),
    "filterpy_kf": ("filterpy KalmanFilter, same model", filterpy_kf, N_SLOW),
    "ours_rls": ("speedcore RlsRate.process (eqs. 13-14), one call", ours_rls, N),
    "ours_rls_chunks": ("speedcore RlsRate.process, 16384-sample chunks", ours_rls_chunked, N),
    "numpy_rls": ("plain numpy loop of eqs. 13-14", numpy_loop_rls, N_SLOW),
    "padasip_rls": ("padasip FilterRLS, same regressor", padasip_rls, N_SLOW),
}


def best_of(f: Callable[[], object], repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0  # kB
    raise RuntimeError(f"{field} not in /proc/self/status")


def reset_peak() -> float:
    """Returns freed heap memory to the system (so a method cannot look free by reusing the data's temporaries),
    resets the peak RSS to the current RSS (Linux clear_refs 5) and returns the current RSS, MB."""
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return _status_mb("VmRSS")


def peak_mb() -> float:
    return _status_mb("VmHWM")


def memory_child(method: str) -> None:
    """Run one method once in this fresh process; print its peak RSS above the RSS with the data loaded."""
    if method == "decoder":
        stream = make_stream()
        base = reset_peak()
        ours_decoder(stream)
    else:
        _, f, n = FILTERS[method]
        z = make_data(n)
        kf_model()  # warm the imports of our module
        if method in ("lfilter_kf",):
            import scipy.signal  # noqa: F401
        if method == "filterpy_kf":
            import filterpy.kalman  # noqa: F401
        if method == "padasip_rls":
            import padasip  # noqa: F401
        base = reset_peak()
        f(z)
    print(f"{peak_mb() - base:.1f}")


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "--memory":
        memory_child(sys.argv[2])
        return 0
    t_start = time.perf_counter()
    z = make_data()
    print(f"data: {N} axle-gyro samples at {FS:.0f} Hz (slow alternatives on the first {N_SLOW}..{10 * N_SLOW})")

    # agreement first, so the table compares equal things
    w_ours, _ = ours_kf(z)
    w_lf, _ = scipy_lfilter_kf(z)
    w_fp = filterpy_kf(z[:N_SLOW])
    w_py = np.asarray(python_loop_kf(z[:N_SLOW]))
    w_rls, _ = ours_rls(z)
    y_np = numpy_loop_rls(z[:N_SLOW])
    agreement = [
        f"|ours - lfilter| max {np.max(np.abs(w_ours - w_lf)):.1e} rad/s",
        f"|ours - python loop| max {np.max(np.abs(w_ours[:N_SLOW] - w_py)):.1e}",
        (
            f"|ours - filterpy| rms {np.sqrt(np.mean((w_ours[2000:N_SLOW] - w_fp[2000:]) ** 2)):.1e} "
            "(filterpy is the discrete KF with gain K_s, ours the discretised eq. 9)"
        ),
        f"|ours RLS - numpy eqs. 13-14| max {np.max(np.abs(w_rls[:N_SLOW] + BIAS - y_np)):.1e}",
    ]
    print("agreement: " + "; ".join(agreement))

    rows: list[tuple[str, str, float, float | None]] = []
    for key, (label, f, n) in FILTERS.items():
        data = z[:n]
        repeats = 5 if n >= N else 2
        dt = best_of(functools.partial(f, data), repeats)
        rows.append((key, label, n / dt, None))

    stream = make_stream()
    dt = best_of(lambda: ours_decoder(stream), 5)
    n_dec = ours_decoder(stream)
    rows.append(
        ("decoder", f"speedcore FrameDecoder.feed, 64 KiB chunks ({n_dec} samples)", n_dec / dt, len(stream) / dt)
    )

    mem = {}
    for key, *_ in rows:
        out = subprocess.run(
            [sys.executable, __file__, "--memory", key], capture_output=True, text=True, check=True
        ).stdout.strip()
        mem[key] = float(out.splitlines()[-1])

    ours_kf_rate = rows[0][2]
    ours_rls_rate = next(r[2] for r in rows if r[0] == "ours_rls")
    print()
    print(f"{'method':<58} {'Msamples/s':>11} {'MB/s':>8} {'x ours':>8} {'peak MB':>8}")
    print("-" * 97)
    for key, label, rate, mbps in rows:
        ref = ours_kf_rate if "kf" in key else ours_rls_rate if "rls" in key else rate
        ratio = f"{ref / rate:8.1f}" if ref != rate else f"{'1.0':>8}"
        mb = f"{mbps / 1e6:8.1f}" if mbps else f"{'':>8}"
        print(f"{label:<58} {rate / 1e6:11.3f} {mb} {ratio} {mem[key]:8.1f}")
    print("-" * 97)
    print(
        "x ours: how many times faster our one-call batch is (KF rows vs ours_kf, RLS rows vs ours_rls). "
        "peak MB: peak RSS above the loaded data, one fresh process per method (2M samples for the fast ones: "
        "two float64 output arrays are 32 MB)."
    )
    print(f"total bench time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
