"""timesync: node clocks onto host time from (arrival, newest sample) pairs under USB/OS latency jitter."""

from __future__ import annotations

import numpy as np
import pytest

from inertial_gateway.timesync import ClockSync, MonotonicMapper

HOST0 = 1.7e9  # a POSIX time of today's order: float64 resolution there is 0.24 us


def _stream(
    seconds: float,
    drift: float,
    offset_s: float,
    latency_s: float = 3e-3,
    jitter_mean_s: float = 1e-3,
    period_s: float = 4e-3,
    seed: int = 1,
    spikes: float = 0.02,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chunks every period_s: node time of the newest sample, true host time of that sample, arrival time."""
    rng = np.random.default_rng(seed)
    n = int(seconds / period_s)
    node = 12.5 + np.arange(n) * period_s + rng.uniform(0, 1e-4, n)
    true_host = HOST0 + offset_s + (1.0 + drift) * node
    lat = latency_s + rng.exponential(jitter_mean_s, n)
    lat[rng.random(n) < spikes] += rng.uniform(5e-3, 50e-3, int((rng.random(n) < spikes).sum()) or 1)[0]
    return node, true_host, true_host + lat


def _run(node: np.ndarray, arrival: np.ndarray, sync: ClockSync) -> np.ndarray:
    mapped = np.empty(node.size)
    for i in range(node.size):
        sync.update(float(arrival[i]), float(node[i]))
        mapped[i] = sync.map(float(node[i]))
    return mapped


@pytest.mark.parametrize("drift", [-80e-6, 0.0, 45e-6])
def test_lower_envelope_recovers_offset_and_drift(drift: float) -> None:
    node, true_host, arrival = _stream(60.0, drift, offset_s=-3.25)
    sync = ClockSync()
    mapped = _run(node, arrival, sync)
    fit = sync.fit
    assert fit is not None
    assert abs(fit.drift - drift) < 3e-6, (fit.drift, drift)
    # after the first window the mapped time is the true time plus the fixed (minimal) latency, within 150 us,
    # although the per-chunk latency jitters by milliseconds
    err = mapped - true_host - 3e-3
    settled = node > node[0] + 10.0
    assert np.max(np.abs(err[settled])) < 150e-6, np.max(np.abs(err[settled]))
    raw_err = arrival - true_host - 3e-3
    assert np.std(raw_err[settled]) > 1e-3 > 20 * np.std(err[settled])
    # never after arrival (a lower envelope)
    assert np.all(mapped <= arrival + 1e-9)
    state = sync.state()
    assert state["bins"] >= 20 and state["resets"] == 0
    assert state["drift_ppm"] == pytest.approx(drift * 1e6, abs=3.0)


def test_pure_function_of_inputs_bit_for_bit() -> None:
    node, _, arrival = _stream(20.0, 30e-6, offset_s=10.0, seed=7)
    a = _run(node, arrival, ClockSync())
    b = _run(node, arrival, ClockSync())
    assert a.tobytes() == b.tobytes()
    c = _run(node, arrival + 1e-6, ClockSync())
    assert a.tobytes() != c.tobytes()


def test_node_reset_restarts_the_estimate() -> None:
    node, true_host, arrival = _stream(20.0, 20e-6, offset_s=0.0, seed=3)
    sync = ClockSync()
    _run(node, arrival, sync)
    assert sync.resets == 0
    # the node reboots: its clock starts again near zero while host time goes on
    node2 = node[:2500] - node[0] + 0.001
    host2 = true_host[-1] + 0.5 + (node2 - node2[0]) * (1 + 20e-6)
    mapped = _run(node2, host2 + 3e-3, sync)
    assert sync.resets == 1
    assert np.max(np.abs(mapped[100:] - host2[100:] - 3e-3)) < 100e-6


def test_first_pair_gives_a_usable_offset_and_map_before_update_raises() -> None:
    sync = ClockSync()
    with pytest.raises(RuntimeError):
        sync.map(1.0)
    sync.update(HOST0 + 5.0, 2.0)
    assert sync.ready
    assert sync.map(2.5) == pytest.approx(HOST0 + 5.5)
    # a later pair below the line lowers the offset at once
    sync.update(HOST0 + 5.6, 2.7)
    assert sync.map(2.7) == pytest.approx(HOST0 + 5.6)


def test_monotonic_mapper_never_goes_back() -> None:
    node, _, arrival = _stream(10.0, 90e-6, offset_s=1.0, seed=5, spikes=0.1)
    m = MonotonicMapper()
    last = -np.inf
    for i in range(0, node.size - 4, 4):
        chunk = node[i : i + 4]
        m.update(float(arrival[i + 3]), float(chunk[-1]))
        t = m.map_array(chunk)
        assert t[0] > last and np.all(np.diff(t) > 0)
        last = t[-1]
    clamp_probe = MonotonicMapper()
    clamp_probe.update(HOST0 + 1.0, 1.0)
    first = clamp_probe.map_array(np.array([1.0, 1.0000001]))
    assert first[1] - first[0] >= 0.9e-6 and clamp_probe.clamped == 1  # 1 us step, to float64 resolution


def test_bad_parameters_are_rejected() -> None:
    with pytest.raises(ValueError):
        ClockSync(bin_s=1.0, window_s=1.5)
