"""Speed and memory of speedcore's hot path beside the alternatives, on the same data.

- Rate filters on one synthetic axle-gyro stream (a drive profile at 1660 Hz with LSM6DS33 noise and a bias):
  our batch KalmanRate (eqs. 9-12) and RlsRate (eqs. 13-14), filterpy's KalmanFilter on the same 2-state model,
  scipy.signal.lfilter of the same steady-state filter (exact: the observable sum is a first-order low-pass),
  a plain Python loop of the same 2x2 recurrence, padasip's FilterRLS and a plain numpy loop of eqs. 13-14
  (same regressor as ours).
- Decoder: FrameDecoder on a serial stream built with FrameEncoder (two wheel nodes, 4 samples per packet).

Each method is timed twice. Fresh: one call in a new interpreter (the data made and the modules imported
first), as a user meets it: the output arrays are new memory, so the call pays its page faults; the median of
FRESH_RUNS processes. Warm: the best of a few repeated calls in this process, after the allocator has memory to
reuse. Ours as one call on the whole stream (new arrays; and into arrays the caller passes with ``out=``, reused
when warm) and in 16384-sample chunks as the pipeline feeds it. The physical limit, measured in the same run:
numpy moving the bytes the rate filters move (read z, write two float64 columns: 24 B per sample) into a new and
into a reused (2, N) array. The slow pure-Python alternatives run on a prefix of the data and are reported per
sample. Memory: in the same fresh processes, the peak RSS (VmHWM, reset through /proc/self/clear_refs once the
data is loaded) above the RSS at that point; this counts Rust allocations too, which tracemalloc would not.
The issue-16 target, printed as target vs measured: fresh KalmanRate.process >= 2 x fresh lfilter on 2 M samples.
Run: .venv/bin/python bench/bench_speedcore.py
"""

from __future__ import annotations

import ctypes
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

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


Call = Callable[[], object]
CHUNK = 16384


def setup_ours_kf(z: np.ndarray) -> Call:
    kf, *_ = kf_model()
    return lambda: kf.process(z)


def setup_ours_kf_out(z: np.ndarray) -> Call:
    kf, *_ = kf_model()
    out = np.empty((2, len(z)))  # the caller's arrays (untouched until the first call)
    return lambda: kf.process(z, out=(out[0], out[1]))


def setup_ours_kf_chunked(z: np.ndarray) -> Call:
    kf, *_ = kf_model()
    return lambda: [kf.process(z[i : i + CHUNK]) for i in range(0, len(z), CHUNK)]


def setup_ours_rls(z: np.ndarray) -> Call:
    rls = sc.RlsRate(0.99, BIAS)
    return lambda: rls.process(z)


def setup_ours_rls_out(z: np.ndarray) -> Call:
    rls = sc.RlsRate(0.99, BIAS)
    out = np.empty((2, len(z)))
    return lambda: rls.process(z, out=(out[0], out[1]))


def setup_ours_rls_chunked(z: np.ndarray) -> Call:
    rls = sc.RlsRate(0.99, BIAS)
    return lambda: [rls.process(z[i : i + CHUNK]) for i in range(0, len(z), CHUNK)]


def lfilter_kf_coefficients() -> tuple[list[float], list[float], list[float], float, float, float]:
    """The same steady-state filter: s = omega + b is a first-order low-pass; omega, b follow from s."""
    _, _, _, _, (k1, k2) = kf_model()
    lam = k1 + k2
    pole = math.exp(-lam)
    y2 = (k2 * 0.0 - k1 * BIAS) / lam  # the unobservable coordinate, constant
    return [1 - pole], [1, -pole], [pole * BIAS], k1 / lam, k2 / lam, y2


def setup_lfilter_kf(z: np.ndarray) -> Call:
    import scipy.signal  # noqa: F401  (imported outside the timed call)

    b, a, zi, c1, c2, y2 = lfilter_kf_coefficients()

    return lambda: lfilter_kf(z, b, a, zi, c1, c2, y2)


def lfilter_kf(
    z: np.ndarray, b: list[float], a: list[float], zi: list[float], c1: float, c2: float, y2: float
) -> tuple[np.ndarray, np.ndarray]:
    import scipy.signal

    s, _ = scipy.signal.lfilter(b, a, z, zi=zi)
    return c1 * s + y2, c2 * s - y2


def scipy_lfilter_kf(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return lfilter_kf(z, *lfilter_kf_coefficients())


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


_WHEEL: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def rolling_wheel(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rim sensor's 3-axis gyro and accelerometer for the axle rate ``z`` (+z axle): a 0.05 rad/s yaw rate and
    gravity turning in the in-plane axes with the wheel angle, 2 m/s^2 of noise (built once per length)."""
    if len(z) not in _WHEEL:
        t = np.arange(len(z)) / FS
        phi = np.cumsum(z) / FS
        rng = np.random.default_rng(2)
        gyro = np.column_stack([0.05 * np.cos(phi), -0.05 * np.sin(phi), z])
        accel = np.column_stack([9.81 * np.sin(phi), 9.81 * np.cos(phi), np.zeros_like(z)])
        _WHEEL[len(z)] = (t, gyro, accel + 2.0 * rng.standard_normal(accel.shape))
    return _WHEEL[len(z)]


def setup_ours_inplane(z: np.ndarray) -> Call:
    t, gyro, accel = rolling_wheel(z)  # the inputs are data, not the method's time or memory
    return lambda: sc.InPlaneYaw("+z").process(t, gyro, accel)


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


def setup_limit(fresh_output: bool) -> Callable[[np.ndarray], Call]:
    """numpy moving the bytes a rate filter moves: z read, two float64 columns written (into a new (2, N) array,
    or into one already written)."""

    def setup(z: np.ndarray) -> Call:
        def run() -> np.ndarray:
            out = np.empty((2, len(z))) if fresh_output else reused
            np.copyto(out[0], z)
            np.copyto(out[1], z)
            return out

        if not fresh_output:
            reused = np.zeros((2, len(z)))
            run()  # written once before the timing
        return run

    return setup


def prefix(f: Callable[[np.ndarray], object]) -> Callable[[np.ndarray], Call]:
    return lambda z: lambda: f(z)


# key: (label, setup(z) -> the timed call, samples, reference key of the "x ours" column)
FILTERS: dict[str, tuple[str, Callable[[np.ndarray], Call], int, str | None]] = {
    "ours_kf": ("speedcore KalmanRate.process (eqs. 9-12), one call", setup_ours_kf, N, None),
    "ours_kf_out": ("  the same, out= the caller's arrays (reused when warm)", setup_ours_kf_out, N, "ours_kf"),
    "ours_kf_chunks": ("  the same, 16384-sample chunks", setup_ours_kf_chunked, N, "ours_kf"),
    "lfilter_kf": ("scipy.signal.lfilter, same steady-state KF", setup_lfilter_kf, N, "ours_kf"),
    "python_kf": ("plain Python loop, same 2x2 recurrence", prefix(python_loop_kf), N_SLOW * 10, "ours_kf"),
    "filterpy_kf": ("filterpy KalmanFilter, same model", prefix(filterpy_kf), N_SLOW, "ours_kf"),
    "ours_rls": ("speedcore RlsRate.process (eqs. 13-14), one call", setup_ours_rls, N, None),
    "ours_rls_out": ("  the same, out= the caller's arrays (reused when warm)", setup_ours_rls_out, N, "ours_rls"),
    "ours_rls_chunks": ("  the same, 16384-sample chunks", setup_ours_rls_chunked, N, "ours_rls"),
    "numpy_rls": ("plain numpy loop of eqs. 13-14", prefix(numpy_loop_rls), N_SLOW, "ours_rls"),
    "padasip_rls": ("padasip FilterRLS, same regressor", prefix(padasip_rls), N_SLOW, "ours_rls"),
    "ours_inplane": ("speedcore InPlaneYaw.process (docs/inplane.md), one call", setup_ours_inplane, N, None),
    "limit_new": ("limit: numpy writes z into a new (2, N) array", setup_limit(True), N, None),
    "limit_reused": ("limit: numpy writes z into a reused (2, N) array", setup_limit(False), N, None),
}
FRESH_RUNS = 5
BYTES_PER_SAMPLE = 24  # what a rate filter moves: z read, omega and bias written (float64)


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


def trim_heap() -> None:
    """Returns freed heap memory to the system, so a method cannot look free, or fast, by reusing the pages of
    the data's temporaries."""
    ctypes.CDLL("libc.so.6").malloc_trim(0)


def reset_peak() -> float:
    """trim_heap, then resets the peak RSS to the current RSS (Linux clear_refs 5) and returns the current RSS,
    MB."""
    trim_heap()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return _status_mb("VmRSS")


def peak_mb() -> float:
    return _status_mb("VmHWM")


def fresh_child(method: str) -> None:
    """One call of one method in this fresh process: prints its seconds and its peak RSS above the RSS with the
    data loaded (MB)."""
    if method == "decoder":
        stream = make_stream()
        run: Call = lambda: ours_decoder(stream)
    else:
        _, setup, n, _ = FILTERS[method]
        z = make_data(n)
        kf_model()  # warm the imports of our module
        if method == "filterpy_kf":
            import filterpy.kalman  # noqa: F401
        if method == "padasip_rls":
            import padasip  # noqa: F401
        trim_heap()  # the arrays a setup allocates (out=) are new memory, as in a user's first call
        run = setup(z)  # imports scipy for lfilter, builds the in-plane inputs
    base = reset_peak()
    t0 = time.perf_counter()
    run()
    dt = time.perf_counter() - t0
    print(f"{dt:.9f} {peak_mb() - base:.1f}")


def fresh(method: str) -> tuple[float, float]:
    """The median seconds and peak MB of one call in FRESH_RUNS fresh processes."""
    runs = []
    for _ in range(FRESH_RUNS):
        out = subprocess.run(
            [sys.executable, __file__, "--fresh", method], capture_output=True, text=True, check=True
        ).stdout.split()
        runs.append((float(out[-2]), float(out[-1])))
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


@dataclass(frozen=True)
class Row:
    label: str
    n: int  # samples per call
    warm_s: float
    fresh_s: float
    peak_mb: float
    nbytes: int | None = None  # input bytes per call (the decoder)
    ref: str | None = None  # the row of "x fresh" / "x warm"

    @property
    def warm(self) -> float:
        return self.n / self.warm_s  # samples/s

    @property
    def fresh(self) -> float:
        return self.n / self.fresh_s


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "--fresh":
        fresh_child(sys.argv[2])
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

    rows: dict[str, Row] = {}
    for key, (label, setup, n, ref) in FILTERS.items():
        rows[key] = Row(label, n, best_of(setup(z[:n]), 5 if n >= N else 2), *fresh(key), ref=ref)
    stream = make_stream()
    n_dec = ours_decoder(stream)
    warm = best_of(lambda: ours_decoder(stream), 5)
    label = f"speedcore FrameDecoder.feed, 64 KiB chunks ({n_dec} samples)"
    rows["decoder"] = Row(label, n_dec, warm, *fresh("decoder"), nbytes=len(stream))

    print()
    head = f"{'method':<58} {'fresh M/s':>10} {'warm M/s':>9} {'x fresh':>8} {'x warm':>7} {'MB/s':>7} {'peak MB':>8}"
    print(head)
    print("-" * len(head))
    for row in rows.values():
        base = rows[row.ref] if row.ref else None
        x_fresh = f"{base.fresh / row.fresh:8.1f}" if base else f"{'':>8}"
        x_warm = f"{base.warm / row.warm:7.1f}" if base else f"{'':>7}"
        mbps = f"{row.nbytes / row.fresh_s / 1e6:7.0f}" if row.nbytes else f"{'':>7}"
        print(
            f"{row.label:<58} {row.fresh / 1e6:10.1f} {row.warm / 1e6:9.1f} {x_fresh} {x_warm} {mbps} {row.peak_mb:8.1f}"
        )
    print("-" * len(head))
    print(
        f"fresh: one call in a new interpreter, median of {FRESH_RUNS}; warm: best of repeated calls in one process. "
        "x fresh / x warm: how many times faster ours is (the row's own speedcore one-call batch). MB/s: the "
        "decoder's input bytes (fresh). peak MB: peak RSS of the fresh call above the loaded data (2 M samples: "
        "two float64 output columns are 32 MB)."
    )
    new, reused, kf, lf = rows["limit_new"], rows["limit_reused"], rows["ours_kf"], rows["lfilter_kf"]
    print(
        f"physical limit ({BYTES_PER_SAMPLE} B per sample moved by numpy): into new memory "
        f"{BYTES_PER_SAMPLE * new.fresh / 1e9:.1f} GB/s = {new.fresh / 1e6:.0f} M samples/s (fresh), into reused "
        f"memory {BYTES_PER_SAMPLE * reused.warm / 1e9:.1f} GB/s = {reused.warm / 1e6:.0f} M samples/s (warm); "
        f"KalmanRate.process fresh at {kf.fresh / new.fresh:.0%} of the first, warm out= at "
        f"{rows['ours_kf_out'].warm / reused.warm:.0%} of the second"
    )
    verdict = "met" if kf.fresh >= 2 * lf.fresh else "NOT met"
    print(
        f"target (issue 16): fresh KalmanRate.process >= 2 x fresh lfilter on {N} samples: target >= "
        f"{2 * lf.fresh / 1e6:.0f} M samples/s, measured {kf.fresh / 1e6:.0f} M samples/s "
        f"({kf.fresh / lf.fresh:.2f} x lfilter): {verdict}"
    )
    print(f"total bench time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
