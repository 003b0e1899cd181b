"""Mapping of a sensor's clock onto host UTC time: an online offset-and-drift estimate per clock.

Every wheel node stamps its samples with its own ``micros()`` clock; the host only knows when the bytes that carry
them arrived (``t_host``, from ``time.time()`` in the serial reader thread). Arrival is always *after* the sample,
by a latency made of a fixed part (packet filling, radio, UART, USB) and a jittery part (USB polling, OS
scheduling) that is never negative. So the pairs ``(t_node, t_host)`` lie on or above the line

    t_host = a + (1 + d) * t_node          (offset a, drift d: crystal error, tens of ppm)

and the best estimate of that line is the *lower envelope* of ``t_host - t_node``, not a mean through the cloud.
`ClockSync` keeps, over a sliding window, the minimum of ``t_host - t_node`` in each bin of ``bin_s`` of node
time, fits the drift by least squares through those minima (dropping bins whose minimum sits far above the line,
e.g. a bin with only a few late chunks), and between refits lowers the offset at once whenever a new pair falls
below the line (a sample can never be mapped to after it arrived).

Everything is a pure function of the pairs fed, in order: no clock is read here, so replaying a recording
reproduces every mapped time bit for bit. A pair far off the line (node reset, host clock step) restarts the
estimate; the restart is counted.

The implementation is speedcore's (crates/speedcore/src/clock.rs, the one used by the daemon's wheel path,
`speedcore.WheelStream`); the classes here are thin wrappers with the Python API.

The mapped times keep the *minimal* latency of each source (a few ms for the wheels); two wheels through the same
receiver see the same fixed latency, so they line up with each other to the jitter of their lower envelopes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from . import speedcore

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ClockFit:
    """The current line ``t_host = t_node + offset_s + drift * (t_node - t_ref_s)``."""

    offset_s: float  # t_host - t_node at t_ref_s
    drift: float  # d: host seconds per node second minus one (1e-6 = 1 ppm)
    t_ref_s: float  # node time the offset refers to

    def map(self, t_node_s: float) -> float:
        """Host time of one node time."""
        return t_node_s + self.offset_s + self.drift * (t_node_s - self.t_ref_s)


class ClockSync:
    """Online estimate of ``t_host = a + (1 + d) * t_node`` for one clock, from (arrival, latest sample) pairs.

    ``update(t_host, t_node_s)`` takes one pair per received chunk: the host time the chunk arrived and the
    node time of the newest sample it carried. ``map(t_node_s)`` converts one node time, ``map_array`` a 1-D
    array of them, with the current fit. Parameters: ``bin_s`` the node-time span of one envelope bin, ``window_s`` how much history the
    drift fit uses, ``reset_threshold_s`` how far a pair may fall from the line before the estimate restarts,
    ``max_drift`` the largest believable |d| (a fit beyond it falls back to a pure offset).
    """

    def __init__(
        self,
        bin_s: float = 1.0,
        window_s: float = 30.0,
        reset_threshold_s: float = 0.5,
        max_drift: float = 500e-6,
    ) -> None:
        try:
            self._core = speedcore.ClockSync(float(bin_s), float(window_s), float(reset_threshold_s), float(max_drift))
        except speedcore.ParameterError as e:
            raise ValueError(str(e)) from e
        self.bin_s, self.window_s, self.reset_threshold_s, self.max_drift = self._core.settings

    @property
    def resets(self) -> int:
        """Restarts of the estimate (pairs far off the line)."""
        return self._core.resets

    @property
    def pairs(self) -> int:
        """Pairs fed."""
        return self._core.pairs

    @property
    def ready(self) -> bool:
        """True once at least one pair has been seen."""
        return self._core.ready

    @property
    def fit(self) -> ClockFit | None:
        """The current line, or None before the first pair."""
        f = self._core.fit
        return None if f is None else ClockFit(*f)

    def update(self, t_host: float, t_node_s: float) -> None:
        """Add one (arrival host time, newest node sample time) pair."""
        self._core.update(t_host, t_node_s)

    def map(self, t_node_s: float) -> float:
        """Host time of one node time (raises RuntimeError before the first pair)."""
        return self._core.map(t_node_s)

    def map_array(self, t_node_s: F64) -> F64:
        """Host times of an array of node times, with the current line."""
        return self._core.map_array(t_node_s)

    def state(self) -> dict[str, float | int | None]:
        """Diagnostics: offset, drift (ppm), bins in the fit, latency jitter above the envelope, resets."""
        return self._core.state()  # type: ignore[no-any-return]


class MonotonicMapper:
    """`ClockSync` plus a guarantee that mapped times of one source never go backwards.

    A refit can move the line by a few microseconds; a sample mapped just before and one just after could then
    swap order. Times that would go back are held at the last one plus ``min_step_s`` (counted in ``clamped``).
    """

    def __init__(self, sync: ClockSync | None = None, min_step_s: float = 1e-6) -> None:
        self.sync = sync if sync is not None else ClockSync()
        try:
            self._core = speedcore.MonotonicMapper(self.sync._core, float(min_step_s))
        except speedcore.ParameterError as e:
            raise ValueError(str(e)) from e
        self.min_step_s = float(min_step_s)

    @property
    def clamped(self) -> int:
        """Times held back so far."""
        return self._core.clamped

    def update(self, t_host: float, t_node_s: float) -> None:
        """See `ClockSync.update`."""
        self._core.update(t_host, t_node_s)

    def map_array(self, t_node_s: F64) -> F64:
        """Host times of node times given in stream order; monotonic across calls."""
        return self._core.map_array(t_node_s)
