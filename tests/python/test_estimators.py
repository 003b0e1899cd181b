"""speedcore estimators against independent references on identical models.

- KalmanRate: the steady-state gain against scipy's DARE (on the observable subsystem) and filterpy's time-varying
  KF after convergence; the discretisation of eqs. 10-11 against scipy.linalg.expm; the batch loop against a numpy
  recursion and scipy.signal.lfilter.
- RlsRate: against a plain numpy implementation of eqs. 13-14 and padasip's FilterRLS (same regressor).
- BiasInit: within 0.01 deg/s after 10 s still (seeded synthetic data at LSM6DS33 noise).
- DeadReckoning against a numpy eq. 16; axle_rate; ParameterError for invalid parameters; the GIL is released.
- The real WID drive: bias initialisation at its standstill, wheel speeds against its RTK truth.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from filterpy.kalman import KalmanFilter
from padasip.filters import FilterRLS

from inertial_gateway import speedcore as sc

FS = 1660.0


def wheel_rate(n: int, seed: int, bias: float = 0.02, fs: float = FS) -> tuple[np.ndarray, np.ndarray, float]:
    """A synthetic axle rate (accelerate, cruise with a wobble, brake), plus LSM6DS33 noise and a bias."""
    t = np.arange(n) / fs
    wobble = 0.8 * np.sin(2 * np.pi * 0.7 * t) * ((t > 4) & (t < 8))
    omega = np.interp(t, [0, 1, 4, 8, 11, 1e9], [0, 0, 25, 25, 0, 0]) + wobble
    sigma = math.sqrt(sc.GyroNoise.lsm6ds33().white_variance_rad2_s2(fs))
    z = omega + bias + sigma * np.random.default_rng(seed).standard_normal(n)
    return omega, z, sigma


# ------------------------------------------------------------------------------------------------ GyroNoise


def test_gyro_noise_presets_and_variances() -> None:
    lsm, l3g = sc.GyroNoise.lsm6ds33(), sc.GyroNoise.l3gd20h()
    assert lsm.noise_density_dps_rthz == pytest.approx(0.007)
    assert l3g.noise_density_dps_rthz == pytest.approx(0.011)
    for n in (lsm, l3g):
        nd = math.radians(n.noise_density_dps_rthz)
        assert n.white_variance_rad2_s2(FS) == pytest.approx(nd**2 * FS, rel=1e-12)
        k, b = math.radians(n.rate_random_walk_dps_per_s_rthz), math.radians(n.bias_instability_dps)
        assert n.bias_walk_variance_rad2_s2(FS) == pytest.approx((k * k + 2 * b * b / 100.0) / FS, rel=1e-12)
    custom = sc.GyroNoise(0.02, 0.0, 0.0)
    assert custom.bias_walk_variance_rad2_s2(100.0) == 0.0
    assert "0.02" in repr(custom)


# ------------------------------------------------------------------------------------------------ KalmanRate


def test_steady_state_gain_against_scipy_dare_and_filterpy() -> None:
    noise = sc.GyroNoise.lsm6ds33()
    kf = sc.KalmanRate(FS, noise)
    q_w, q_b, r = kf.variances
    k1, k2 = sc.KalmanRate.steady_state_gain(q_w, q_b, r)
    assert (k1, k2) == pytest.approx(kf.gain, rel=1e-12)

    # scipy: the unobservable pair (rank 1) has no stabilising DARE solution, so solve it on the observable
    # subsystem s = omega + b (a random walk of variance q_w + q_b seen in noise r); the gain splits q_w : q_b.
    p_prior = scipy.linalg.solve_discrete_are(np.eye(1), np.eye(1), np.array([[q_w + q_b]]), np.array([[r]]))[0, 0]
    k_s = p_prior / (p_prior + r)
    assert k1 + k2 == pytest.approx(k_s, rel=1e-9)
    assert k1 == pytest.approx(k_s * q_w / (q_w + q_b), rel=1e-9)
    assert k2 == pytest.approx(k_s * q_b / (q_w + q_b), rel=1e-6)

    # filterpy's time-varying KF on the same model, from P = 0, converges to the same gain
    f = KalmanFilter(dim_x=2, dim_z=1)
    f.F = np.eye(2)
    f.H = np.array([[1.0, 1.0]])
    f.Q = np.diag([q_w, q_b])
    f.R = np.array([[r]])
    f.P = np.zeros((2, 2))
    f.x = np.zeros((2, 1))
    for z in np.random.default_rng(0).standard_normal(400):
        f.predict()
        f.update(z)
    assert f.K[:, 0] == pytest.approx([k1, k2], rel=1e-9)


def test_discrete_steady_state_recursion_against_filterpy() -> None:
    """After convergence filterpy's estimates follow X+ = X + K_s (z - H X) with our K_s, to rounding."""
    noise = sc.GyroNoise.lsm6ds33()
    q_w, q_b, r = sc.KalmanRate(FS, noise).variances
    k = np.array(sc.KalmanRate.steady_state_gain(q_w, q_b, r))
    _, z, _ = wheel_rate(6000, seed=1)
    f = KalmanFilter(dim_x=2, dim_z=1)
    f.F, f.H, f.Q, f.R = np.eye(2), np.array([[1.0, 1.0]]), np.diag([q_w, q_b]), np.array([[r]])
    f.P = np.zeros((2, 2))
    f.x = np.array([[0.0], [0.02]])
    x = np.array([0.0, 0.02])
    fp, ours = np.empty((len(z), 2)), np.empty((len(z), 2))
    for i, zi in enumerate(z):
        f.predict()
        f.update(zi)
        fp[i] = f.x[:, 0]
        x = x + k * (zi - x.sum())
        ours[i] = x
    assert np.max(np.abs(fp[2000:] - ours[2000:])) < 1e-9
    assert np.max(np.abs(fp[:20] - ours[:20])) > 1e-6  # the transient really differed: the comparison can fail


def test_discretisation_against_expm_and_process_against_numpy_and_lfilter() -> None:
    noise = sc.GyroNoise.lsm6ds33()
    kf = sc.KalmanRate(FS, noise, initial_bias_rad_s=0.02)
    k = np.array(kf.gain)
    m = np.outer(k, [1.0, 1.0])  # K_s H, the paper's "matrix m" (times T)
    a_ref = scipy.linalg.expm(-m)
    # Van Loan: expm([[-M, K], [0, 0]]) holds int_0^1 e^{-M u} du K in its top-right block
    big = np.zeros((3, 3))
    big[:2, :2], big[:2, 2] = -m, k
    b_ref = scipy.linalg.expm(big)[:2, 2]
    a, b = kf.discrete_system
    assert a == pytest.approx(a_ref, abs=1e-14)
    assert b == pytest.approx(b_ref, abs=1e-14)
    assert np.sort(np.linalg.eigvals(a)) == pytest.approx(sorted([math.exp(-k.sum()), 1.0]), abs=1e-12)

    omega, z, sigma = wheel_rate(30_000, seed=2)
    w, bias = kf.process(z)
    x = np.array([0.0, 0.02])
    ref = np.empty((len(z), 2))
    for i, zi in enumerate(z):
        x = a_ref @ x + b_ref * zi
        ref[i] = x
    assert np.max(np.abs(w - ref[:, 0])) < 1e-9
    assert np.max(np.abs(bias - ref[:, 1])) < 1e-12
    # the observable sum is a first-order low-pass of z
    pole = math.exp(-k.sum())
    s, _ = scipy.signal.lfilter([1 - pole], [1, -pole], z, zi=[pole * 0.02])
    assert np.max(np.abs(w + bias - s)) < 1e-9
    # and it tracks the wheel: lag of 5 ms at <= 8 rad/s^2 plus reduced noise
    err = w[2000:] - omega[2000:]
    assert np.sqrt(np.mean(err**2)) < 0.05
    assert np.std(np.diff(w[: int(FS)])) < 0.5 * sigma  # standstill: smoother than the raw gyro


def test_kalman_update_process_set_bias_and_nan() -> None:
    noise = sc.GyroNoise.l3gd20h()
    _, z, _ = wheel_rate(5000, seed=3, fs=800.0)
    a = sc.KalmanRate(800.0, noise, q_omega=1e-6)
    b = sc.KalmanRate(800.0, noise, q_omega=1e-6)
    w, bias = a.process(z.tolist())  # array-likes accepted
    for chunk in np.split(z, np.arange(97, len(z), 97)):
        b.process(chunk)
    assert b.state == (w[-1], bias[-1])  # chunking does not matter
    om, bi = a.state
    a.set_bias(bi + 0.1)
    assert a.state[0] == pytest.approx(om - 0.1) and a.state[1] == pytest.approx(bi + 0.1)
    assert a.update(float("nan")) == a.state
    strided = np.ascontiguousarray(np.repeat(z, 2))[::2]
    assert np.array_equal(sc.KalmanRate(800.0, noise, q_omega=1e-6).process(strided)[0], w)
    assert sc.KalmanRate(FS, noise, q_omega=sc.KalmanRate.q_omega_for_bandwidth(10.0, FS, noise)).bandwidth_hz == (
        pytest.approx(10.0, rel=1e-9)
    )


# --------------------------------------------------------------------------------------------------- RlsRate


def rls_numpy(z: np.ndarray, lam: float, b0: float, p0: float) -> np.ndarray:
    """Eqs. 13-14 verbatim with x_n = [n / W, 1] (unscaled index, full P, no origin moves); returns yhat_n."""
    w = round(1 / (1 - lam))
    beta = np.array([0.0, b0])
    p = p0 * np.eye(2)
    out = np.empty(len(z))
    for n, y in enumerate(z):
        x = np.array([n / w, 1.0])
        px = p @ x
        p = (p - np.outer(px, px) / (lam + x @ px)) / lam  # eq. 14
        beta = beta + p @ x * (y - x @ beta)  # eq. 13
        out[n] = x @ beta
    return out


def test_rls_against_numpy_and_padasip() -> None:
    _, z, _ = wheel_rate(12_000, seed=4)
    lam, b0 = 0.995, 0.02
    rls = sc.RlsRate(lam, b0, p0=1.0)
    assert rls.window == 200
    w, bias = rls.process(z)
    ref = rls_numpy(z, lam, b0, 1.0)
    assert np.max(np.abs(w + b0 - ref)) < 1e-8
    assert np.all(bias == b0)

    x = np.column_stack([np.arange(len(z)) / 200.0, np.ones(len(z))])
    f = FilterRLS(2, mu=lam, eps=1.0, w=np.array([0.0, b0]))
    _, _, w_hist = f.run(z, x)
    yhat = np.sum(x[:-1] * w_hist[1:], axis=1)  # a-posteriori x_n beta_{n+1}
    assert np.max(np.abs(w[:-1] + b0 - yhat)) < 1e-8
    assert rls.covariance_guards == 0


def test_rls_gives_usable_wheel_rates() -> None:
    omega, z, sigma = wheel_rate(int(14 * FS), seed=5, bias=0.03)
    rls = sc.RlsRate(0.99, initial_bias_rad_s=0.03)
    w, _ = rls.process(z)
    err = w - omega
    assert np.sqrt(np.mean(err**2)) < 0.05  # 0.2 % of the 25 rad/s cruise
    assert abs(np.mean(err[-int(FS) :])) < 0.002  # settles unbiased at standstill
    assert np.std(w[: int(FS)]) < 0.3 * sigma  # and is smoother than the raw gyro
    slow = sc.RlsRate(0.999, initial_bias_rad_s=0.03)
    w_slow, _ = slow.process(z)
    assert np.sqrt(np.mean((w_slow - omega) ** 2)) > np.sqrt(np.mean(err**2))  # 0.6 s memory lags more
    chunked = sc.RlsRate(0.99, initial_bias_rad_s=0.03)
    w_chunks = np.concatenate([chunked.process(c)[0] for c in np.split(z, [1, 500, 7777, 10_000])])
    assert np.array_equal(w_chunks, w)  # the result does not depend on the chunking
    before = rls.state
    rls.set_bias(0.05)
    assert rls.state == pytest.approx((before[0] - 0.02, 0.05))
    assert rls.update(float("inf")) == rls.state


# ------------------------------------------------------------------------------------ out= of the rate filters

RATE_FILTERS: dict[str, Callable[[], sc.KalmanRate | sc.RlsRate]] = {
    "kalman": lambda: sc.KalmanRate(FS, sc.GyroNoise.lsm6ds33(), initial_bias_rad_s=0.02),
    "rls": lambda: sc.RlsRate(0.99, initial_bias_rad_s=0.02),
}


@pytest.mark.parametrize("make", RATE_FILTERS.values(), ids=RATE_FILTERS.keys())
# below and above the lengths that release the GIL (4096) and touch the pages ahead on a second thread (2^18)
@pytest.mark.parametrize("n", [0, 1, 1000, 20_000, 300_000])
def test_out_gives_the_allocating_result_in_the_callers_arrays(
    make: Callable[[], sc.KalmanRate | sc.RlsRate], n: int
) -> None:
    _, z, _ = wheel_rate(n, seed=8)
    z[n // 3 : n // 3 + 5] = np.nan  # held samples too
    ref = make()
    w_new, b_new = ref.process(z)
    assert w_new.dtype == np.float64 and w_new.shape == b_new.shape == (n,)
    assert w_new.base is not None and w_new.base is b_new.base  # one allocation for both columns
    assert not np.shares_memory(w_new, b_new)

    f = make()
    w, b = np.full(n, -1.0), np.full(n, -1.0)
    got = f.process(z, out=(w, b))
    assert got[0] is w and got[1] is b  # the caller's arrays, filled in place, no copy
    assert np.array_equal(w, w_new) and np.array_equal(b, b_new)  # bit-identical to the allocating call
    assert f.state == ref.state

    # reused across chunks (each below 2^18: one call on one thread): views into one (2, N) buffer
    f = make()
    buf = np.empty((2, n))
    for lo, hi in zip([0, n // 4, n // 2], [n // 4, n // 2, n]):
        f.process(z[lo:hi], out=(buf[0, lo:hi], buf[1, lo:hi]))
    assert np.array_equal(buf[0], w_new) and np.array_equal(buf[1], b_new)


@pytest.mark.parametrize("make", RATE_FILTERS.values(), ids=RATE_FILTERS.keys())
def test_out_rejects_arrays_it_cannot_fill(make: Callable[[], sc.KalmanRate | sc.RlsRate]) -> None:
    n = 5000
    _, z, _ = wheel_rate(n, seed=9)
    ok = np.empty(n)
    read_only = np.empty(n)
    read_only.flags.writeable = False
    bad: list[tuple[object, str]] = [
        ((np.empty(n - 1), ok), r"out\[0\] \(omega_rad_s\): must have shape \(5000,\) like the input, got \(4999,\)"),
        ((ok, np.empty((n, 1))), r"out\[1\] \(bias_rad_s\): must have shape .* got \(5000, 1\)"),
        ((np.empty(n, np.float32), ok), r"out\[0\].*dtype float64, got float32"),
        ((ok, np.empty(n, np.int64)), r"out\[1\].*dtype float64, got int64"),
        ((np.empty(2 * n)[::2], ok), r"out\[0\].*C-contiguous"),
        ((read_only, np.empty(n)), r"out\[0\].*writeable"),
        ((ok, ok), r"out\[1\].*must not share memory"),
        ((z, ok), r"out\[0\].*must not share memory"),
        ((ok.tolist(), np.empty(n)), r"out\[0\].*must be a numpy array, got list"),
        ([ok, np.empty(n)], r"out: must be a tuple of 2 float64 arrays \(omega_rad_s, bias_rad_s\), got list"),
        ((ok,), r"out: must be a tuple of 2"),
    ]
    f = make()
    f.process(z[:100])
    state = f.state
    z_before = z.copy()
    for out, message in bad:
        with pytest.raises(sc.ParameterError, match=message):
            f.process(z, out=out)  # type: ignore[arg-type]
    assert f.state == state and np.array_equal(z, z_before)  # a rejected call changes nothing
    with pytest.raises(TypeError):
        f.process(z, (ok, np.empty(n)))  # type: ignore[misc]  # out is keyword-only


# -------------------------------------------------------------------------------------------------- BiasInit


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_bias_init_within_0_01_dps_after_10_s_still(seed: int) -> None:
    noise = sc.GyroNoise.lsm6ds33()
    rng = np.random.default_rng(seed)
    truth = np.radians(rng.uniform(-5, 5, 3))
    sigma = math.sqrt(noise.white_variance_rad2_s2(FS))
    g = truth + sigma * rng.standard_normal((int(10 * FS), 3))
    bi = sc.BiasInit(noise, FS)
    history = bi.process(g)
    assert history.shape == g.shape and bi.count == len(g)
    assert np.array_equal(history[-1], bi.bias_rad_s)
    assert np.max(np.abs(np.degrees(bi.bias_rad_s - truth))) < 0.01
    # the covariance is consistent with the error (not more than ~20 % optimistic)
    assert np.all(np.diag(bi.covariance) > 0.6 * sigma**2 / len(g))
    # the pseudo-measurement filter alone is slower (documented); it still improves on its 32-sample warm-up
    po = sc.BiasInit(noise, FS, pseudo_only=True)
    assert po.pseudo_only
    po.process(g)
    assert np.max(np.abs(np.degrees(po.bias_rad_s - truth))) < 0.08
    bi.reset()
    assert bi.count == 0 and np.all(bi.bias_rad_s == 0.0)


def test_bias_init_initial_bias_update_and_nan() -> None:
    noise = sc.GyroNoise.lsm6ds33()
    bi = sc.BiasInit(noise, FS, initial_bias_rad_s=np.array([0.01, 0.02, 0.03]))
    assert bi.bias_rad_s.tolist() == [0.01, 0.02, 0.03]
    bi.update([np.nan, 0.0, 0.0])
    assert bi.count == 0
    bi.update(np.array([0.01, 0.02, 0.03]))
    assert bi.count == 1
    with pytest.raises(sc.ParameterError, match="gyro_rad_s"):
        bi.process(np.zeros((4, 2)))
    with pytest.raises(sc.ParameterError, match="initial_bias_rad_s"):
        sc.BiasInit(noise, FS, initial_bias_rad_s=[0.0, 0.0])


# ------------------------------------------------------------------------------------------------- odometry


def dead_reckoning_numpy(dl: np.ndarray, dr: np.ndarray, b: float, x: float, y: float, th: float) -> np.ndarray:
    out = np.empty((len(dl), 3))
    for i, (l_, r_) in enumerate(zip(dl, dr)):
        ds, dth = (l_ + r_) / 2, (r_ - l_) / b  # eq. 16
        x += ds * math.cos(th + dth / 2)
        y += ds * math.sin(th + dth / 2)
        th += dth
        out[i] = x, y, th
    return out


def test_dead_reckoning_against_numpy_eq16() -> None:
    rng = np.random.default_rng(6)
    n = 20_000
    dl = 0.02 + 0.005 * rng.standard_normal(n)
    dr = 0.0205 + 0.005 * rng.standard_normal(n) + 0.002 * np.sin(np.arange(n) / 500)  # turning left
    d = sc.DeadReckoning(0.555, 10.0, -5.0, 1.0)
    x, y, yaw = d.process(dl, dr)
    ref = dead_reckoning_numpy(dl, dr, 0.555, 10.0, -5.0, 1.0)
    assert np.max(np.abs(x - ref[:, 0])) < 1e-8 and np.max(np.abs(y - ref[:, 1])) < 1e-8
    dyaw = np.angle(np.exp(1j * (yaw - ref[:, 2])))
    assert np.max(np.abs(dyaw)) < 1e-9
    assert np.all((yaw > -math.pi) & (yaw <= math.pi)) and np.ptp(ref[:, 2]) > 2 * math.pi  # it wrapped
    assert d.pose == (x[-1], y[-1], yaw[-1])
    d2 = sc.DeadReckoning(0.555, 10.0, -5.0, 1.0)
    parts = [d2.process(a, b)[2] for a, b in zip(np.split(dl, [3, 5000]), np.split(dr, [3, 5000]))]
    assert np.array_equal(np.concatenate(parts), yaw)
    assert d.update(0.0, 0.0) == d.pose
    d.reset(1.0, 2.0, 3.0)
    assert d.pose == (1.0, 2.0, 3.0) and d.track_width_m == 0.555
    with pytest.raises(sc.ParameterError, match="ds_left_m, ds_right_m"):
        d.process(dl, dr[:-1])


def test_axle_rate_all_axes() -> None:
    g = np.random.default_rng(7).standard_normal((100, 3))
    for i, ax in enumerate("xyz"):
        assert np.array_equal(sc.axle_rate(g, "+" + ax), g[:, i])
        assert np.array_equal(sc.axle_rate(g, "-" + ax), -g[:, i])
    assert np.array_equal(sc.axle_rate(np.asfortranarray(g), "-y"), -g[:, 1])
    for bad in ("x", "+X", "z-", ""):
        with pytest.raises(sc.ParameterError, match="axle_axis"):
            sc.axle_rate(g, bad)


# ------------------------------------------------------------------------------------------ errors and GIL


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: sc.GyroNoise(0.0, 0.0, 0.0), "noise_density_dps_rthz"),
        (lambda: sc.GyroNoise(0.01, -1.0, 0.0), "bias_instability_dps"),
        (lambda: sc.GyroNoise(0.01, 0.0, math.nan), "rate_random_walk_dps_per_s_rthz"),
        (lambda: sc.GyroNoise.lsm6ds33().white_variance_rad2_s2(-1.0), "sample_rate_hz"),
        (lambda: sc.BiasInit(sc.GyroNoise.lsm6ds33(), math.inf), "sample_rate_hz"),
        (lambda: sc.KalmanRate(0.0, sc.GyroNoise.lsm6ds33()), "sample_rate_hz"),
        (lambda: sc.KalmanRate(FS, sc.GyroNoise.lsm6ds33(), q_omega=-1.0), "q_omega"),
        (lambda: sc.KalmanRate(FS, sc.GyroNoise.lsm6ds33(), initial_bias_rad_s=math.nan), "initial_bias_rad_s"),
        (lambda: sc.KalmanRate.steady_state_gain(1e-12, 0.0, 1.0, iterations=5), "iterations"),
        (lambda: sc.KalmanRate.steady_state_gain(1.0, 0.0, 0.0), "r"),
        (lambda: sc.KalmanRate.q_omega_for_bandwidth(900.0, FS, sc.GyroNoise.lsm6ds33()), "bandwidth_hz"),
        (lambda: sc.KalmanRate(FS, sc.GyroNoise.lsm6ds33()).set_bias(math.inf), "bias_rad_s"),
        (lambda: sc.RlsRate(0.0), "forgetting"),
        (lambda: sc.RlsRate(1.01), "forgetting"),
        (lambda: sc.RlsRate(0.99, p0=-1.0), "p0"),
        (lambda: sc.RlsRate(0.99, initial_bias_rad_s=math.inf), "initial_bias_rad_s"),
        (lambda: sc.DeadReckoning(0.0), "track_width_m"),
        (lambda: sc.DeadReckoning(1.0, yaw_rad=math.nan), "yaw_rad"),
        (lambda: sc.DeadReckoning(1.0).reset(0.0, math.inf, 0.0), "y_m"),
    ],
)
def test_parameter_errors(call: Callable[[], object], name: str) -> None:
    with pytest.raises(sc.ParameterError, match=name) as info:
        call()
    assert isinstance(info.value, sc.SpeedcoreError)


def test_batch_process_releases_the_gil() -> None:
    """A Python thread keeps ticking while a long batch runs in Rust (it could not if the GIL were held)."""
    ticks = 0
    stop = threading.Event()

    def tick() -> None:
        nonlocal ticks
        while not stop.is_set():
            time.sleep(0.0005)  # needs the GIL back after each sleep
            ticks += 1

    z = np.random.default_rng(8).standard_normal(3_000_000)
    rls = sc.RlsRate(0.99)
    th = threading.Thread(target=tick)
    th.start()
    try:
        time.sleep(0.02)
        c0 = ticks
        t0 = time.perf_counter()
        rls.process(z)
        dt = time.perf_counter() - t0
        c1 = ticks
        time.sleep(dt)
        c2 = ticks
    finally:
        stop.set()
        th.join()
    # during the call the ticker progressed about as during a sleep of the same length
    assert c2 - c1 > 10, (c2 - c1, dt)
    assert c1 - c0 > 0.3 * (c2 - c1), (c1 - c0, c2 - c1, dt)


# -------------------------------------------------------------------------------------------------- real drive


def test_real_drive_bias_init_and_wheel_speeds(real_drive: Path) -> None:
    """WID trial 10 (Xsens DOT at 120 Hz on the rear wheels, RTK truth): the car stands for the first ~3 s."""
    with open(real_drive / "imu.csv") as f:
        rows = list(csv.DictReader(f))
    truth = np.genfromtxt(real_drive / "truth.csv", delimiter=",", names=True)
    radius_m = 0.292  # effective rolling radius from RTK (data README); nominal 0.30
    for wheel, axis in (("left", "+z"), ("right", "-z")):
        t = np.array([float(r["t"]) for r in rows if r["wheel"] == wheel])
        g = np.array([[float(r[k]) for k in ("gx", "gy", "gz")] for r in rows if r["wheel"] == wheel])
        fs = 1.0 / float(np.median(np.diff(t)))
        z = sc.axle_rate(g, axis)
        v_true = np.interp(t, truth["t"], truth["v_" + wheel])

        still = t < t[0] + 2.5
        bi = sc.BiasInit(sc.GyroNoise.lsm6ds33(), fs)
        bi.process(g[still])
        bias = float(sc.axle_rate(bi.bias_rad_s[None, :], axis)[0])
        assert bias == pytest.approx(float(np.mean(z[still])), abs=2e-4)

        kf = sc.KalmanRate(fs, sc.GyroNoise.lsm6ds33(), initial_bias_rad_s=bias)
        assert kf.bandwidth_hz == pytest.approx(0.07 * fs, rel=1e-6)  # 30 Hz capped at 120 Hz sampling
        omega, bias_rad_s = kf.process(z)
        assert np.max(np.abs(bias_rad_s - bias)) < 1e-4  # the bias hardly moves while driving (q_b share)
        v = omega * radius_m
        assert np.sqrt(np.mean((v - v_true) ** 2)) < 0.05  # m/s, against RTK-derived wheel speeds
        dist, dist_true = np.sum(v[1:] * np.diff(t)), np.sum(v_true[1:] * np.diff(t))
        assert abs(dist / dist_true - 1) < 0.02
        # a later standstill (t0 + 5 .. 8 s): the bias-corrected rate is closer to zero than the raw axle gyro
        later = (t > t[0] + 5) & (t < t[0] + 8)
        assert abs(np.mean(omega[later])) < 0.5 * abs(np.mean(z[later]))

        rls = sc.RlsRate(1 - 1 / (0.1 * fs), bias)  # 0.1 s memory
        w_rls, _ = rls.process(z)
        assert np.sqrt(np.mean((w_rls * radius_m - v_true) ** 2)) < 0.08


def test_preintegrate_is_the_composition_of_the_steps_with_their_noise() -> None:
    """speedcore.preintegrate / step_noise (the fusion's odometry between-factor): the increment is the relative
    pose of the end points (GTSAM's Pose2.between) and the covariance sum_i Ad_i S_i Ad_i^T of the per-step
    variances (numpy reference written from the noise model in preintegration.rs)."""
    import gtsam

    rng = np.random.default_rng(7)
    n = 40
    t = np.cumsum(rng.uniform(0.005, 0.015, n))
    yaw = np.cumsum(rng.normal(0.0, 0.05, n)) + 3.0  # continuous, through the +-pi wrap
    ds = rng.uniform(-0.02, 0.2, n)
    x, y = 500_000.0 + np.cumsum(ds * np.cos(yaw)), np.cumsum(ds * np.sin(yaw))
    frac, floor_m, floor_rad, q = 0.1, 0.01, 0.001, 0.01
    (dx, dy, dth), cov = sc.preintegrate(t, x, y, yaw, frac, floor_m, floor_rad, q)
    ref = gtsam.Pose2(x[0], y[0], yaw[0]).between(gtsam.Pose2(x[-1], y[-1], yaw[-1]))
    assert abs(dx - ref.x()) < 1e-9 and abs(dy - ref.y()) < 1e-9 and abs(dth - ref.theta()) < 1e-12
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    inc = np.stack((c * np.diff(x) + s * np.diff(y), -s * np.diff(x) + c * np.diff(y), np.diff(yaw)), 1)
    var = frac**2 * np.abs(inc) * np.abs(inc).sum(0) + np.diff(t)[:, None] * np.array([floor_m**2] * 2 + [floor_rad**2])
    var += 1e-12
    var[:, 2] += q * q * np.hypot(inc[:, 0], inc[:, 1])
    inc2, var2 = sc.step_noise(t, x, y, yaw, None, frac, floor_m, floor_rad, q)
    np.testing.assert_allclose(inc2, inc, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var2, var, rtol=1e-12)
    ce, se = math.cos(yaw[-1]), math.sin(yaw[-1])
    ref_cov = np.zeros((3, 3))
    for i in range(n - 1):
        ddx, ddy, rth = x[i + 1] - x[-1], y[i + 1] - y[-1], yaw[i + 1] - yaw[-1]
        rx, ry = ce * ddx + se * ddy, -se * ddx + ce * ddy
        adj = np.array([[math.cos(rth), -math.sin(rth), ry], [math.sin(rth), math.cos(rth), -rx], [0.0, 0.0, 1.0]])
        ref_cov += adj @ np.diag(var[i]) @ adj.T
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-10)
    # per-interval fraction: the second half's steps as their own interval
    group = (np.arange(n - 1) >= 20).astype(np.int64)
    _, var3 = sc.step_noise(t, x, y, yaw, group, frac, 0.0, 0.0, 0.0)
    tot = np.stack([np.abs(inc[group == g]).sum(0) for g in (0, 1)])[group]
    np.testing.assert_allclose(var3, frac**2 * np.abs(inc) * tot + 1e-12, rtol=1e-12)
    with pytest.raises(sc.ParameterError):
        sc.step_noise(t, x, y, yaw, -group, frac, 0.0, 0.0, 0.0)
