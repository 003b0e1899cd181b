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

The mapped times keep the *minimal* latency of each source (a few ms for the wheels); two wheels through the same
receiver see the same fixed latency, so they line up with each other to the jitter of their lower envelopes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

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
    node time of the newest sample it carried. ``map(t_node_s)`` converts node times (scalars or arrays) with the
    current fit. Parameters: ``bin_s`` the node-time span of one envelope bin, ``window_s`` how much history the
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
        if not (bin_s > 0 and window_s >= 2 * bin_s and reset_threshold_s > 0 and max_drift > 0):
            raise ValueError("ClockSync: need bin_s > 0, window_s >= 2 * bin_s, reset_threshold_s > 0, max_drift > 0")
        self.bin_s = float(bin_s)
        self.window_s = float(window_s)
        self.reset_threshold_s = float(reset_threshold_s)
        self.max_drift = float(max_drift)
        self.resets = 0
        self.pairs = 0
        self._clear()

    def _clear(self) -> None:
        # completed bins: (node time of the minimum, minimum of t_host - t_node)
        self._bins: deque[tuple[float, float]] = deque()
        self._bin_start: float | None = None
        self._bin_min: tuple[float, float] | None = None
        self._fit: ClockFit | None = None
        self._last_node: float | None = None
        self._residual_max = 0.0  # largest t_host - mapped over the current window: the latency jitter seen

    # ---------------------------------------------------------------------------------------------- estimate

    @property
    def ready(self) -> bool:
        """True once at least one pair has been seen."""
        return self._fit is not None

    @property
    def fit(self) -> ClockFit | None:
        """The current line, or None before the first pair."""
        return self._fit

    def update(self, t_host: float, t_node_s: float) -> None:
        """Add one (arrival host time, newest node sample time) pair."""
        self.pairs += 1
        offset = t_host - t_node_s
        fit = self._fit
        if fit is not None:
            assert self._last_node is not None
            predicted = fit.map(t_node_s) - t_node_s
            if t_node_s < self._last_node - self.reset_threshold_s or abs(offset - predicted) > self.reset_threshold_s:
                # node reset (clock back near zero) or a host clock step: the old line says nothing any more
                self.resets += 1
                self._clear()
                fit = None
        if fit is None:
            self._fit = ClockFit(offset, 0.0, t_node_s)
            self._bin_start = t_node_s
            self._bin_min = (t_node_s, offset)
            self._last_node = t_node_s
            return
        self._last_node = max(self._last_node, t_node_s) if self._last_node is not None else t_node_s
        assert self._bin_start is not None and self._bin_min is not None
        if t_node_s - self._bin_start >= self.bin_s:
            self._bins.append(self._bin_min)
            while self._bins and t_node_s - self._bins[0][0] > self.window_s:
                self._bins.popleft()
            self._bin_start = t_node_s
            self._bin_min = (t_node_s, offset)
            self._refit()
        elif offset < self._bin_min[1]:
            self._bin_min = (t_node_s, offset)
        # keep the line a lower envelope at all times: a pair below it lowers the offset at once
        fit = self._fit
        assert fit is not None
        below = (fit.map(t_node_s) - t_node_s) - offset
        if below > 0:
            self._fit = ClockFit(fit.offset_s - below, fit.drift, fit.t_ref_s)
        else:
            self._residual_max = max(self._residual_max, -below)

    def _refit(self) -> None:
        """Least-squares line through the bin minima (paper-independent: standard envelope clock sync)."""
        pts = list(self._bins)
        assert self._bin_min is not None
        if len(pts) < 2:
            # one completed bin: a pure offset at its minimum, lowered by the running one if that is lower
            node, off = min(pts + [self._bin_min], key=lambda p: p[1])
            self._fit = ClockFit(off, 0.0, node)
            return
        x = np.array([p[0] for p in pts])
        y = np.array([p[1] for p in pts])
        keep = np.ones(len(x), dtype=bool)
        for _ in range(2):
            x_ref = float(x[keep].mean())
            slope, intercept = self._line(x[keep] - x_ref, y[keep])
            resid = y - (intercept + slope * (x - x_ref))
            mad = float(np.median(np.abs(resid[keep])))
            new_keep = resid <= max(3.0 * 1.4826 * mad, 50e-6)
            if new_keep.sum() < 2 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        if abs(slope) > self.max_drift:
            slope = 0.0
            intercept = float(y[keep].min())
        # refer the line to the newest node time so that map() stays well conditioned
        t_ref = float(x[-1])
        offset = intercept + slope * (t_ref - x_ref)
        # the fit is a lower envelope: never above any kept minimum nor above the running bin's minimum
        node, off = self._bin_min
        below = (offset + slope * (node - t_ref)) - off
        if below > 0:
            offset -= below
        self._fit = ClockFit(float(offset), float(slope), t_ref)
        self._residual_max = 0.0

    @staticmethod
    def _line(x: F64, y: F64) -> tuple[float, float]:
        """Slope and intercept of the least-squares line through (x, y), x already centred."""
        sxx = float(np.dot(x, x))
        if sxx <= 0.0:
            return 0.0, float(y.mean())
        return float(np.dot(x, y - y.mean()) / sxx), float(y.mean())

    # ---------------------------------------------------------------------------------------------- mapping

    def map(self, t_node_s: float) -> float:
        """Host time of one node time (raises before the first pair)."""
        if self._fit is None:
            raise RuntimeError("ClockSync.map before any update")
        return self._fit.map(t_node_s)

    def map_array(self, t_node_s: F64) -> F64:
        """Host times of an array of node times, with the current line."""
        fit = self._fit
        if fit is None:
            raise RuntimeError("ClockSync.map_array before any update")
        return t_node_s + fit.offset_s + fit.drift * (t_node_s - fit.t_ref_s)

    def state(self) -> dict[str, float | int | None]:
        """Diagnostics: offset, drift (ppm), bins in the fit, latency jitter above the envelope, resets."""
        fit = self._fit
        return {
            "offset_s": None if fit is None else fit.offset_s + fit.drift * ((self._last_node or 0.0) - fit.t_ref_s),
            "drift_ppm": None if fit is None else fit.drift * 1e6,
            "bins": len(self._bins),
            "jitter_s": self._residual_max,
            "pairs": self.pairs,
            "resets": self.resets,
        }


class MonotonicMapper:
    """`ClockSync` plus a guarantee that mapped times of one source never go backwards.

    A refit can move the line by a few microseconds; a sample mapped just before and one just after could then
    swap order. Times that would go back are held at the last one plus ``min_step_s`` (counted in ``clamped``).
    """

    def __init__(self, sync: ClockSync | None = None, min_step_s: float = 1e-6) -> None:
        self.sync = sync if sync is not None else ClockSync()
        self.min_step_s = float(min_step_s)
        self.clamped = 0
        self._last: float | None = None
        self._resets_seen = 0

    def update(self, t_host: float, t_node_s: float) -> None:
        """See `ClockSync.update`."""
        self.sync.update(t_host, t_node_s)
        if self.sync.resets != self._resets_seen:
            # after a restart the old times say nothing about order
            self._resets_seen = self.sync.resets
            self._last = None

    def map_array(self, t_node_s: F64) -> F64:
        """Host times of node times given in stream order; monotonic across calls."""
        t = self.sync.map_array(np.asarray(t_node_s, dtype=np.float64))
        if t.size == 0:
            return t
        step = self.min_step_s
        if (self._last is None or t[0] >= self._last + step) and (t.size == 1 or float(np.diff(t).min()) >= step):
            self._last = float(t[-1])  # the usual case: already increasing, nothing to hold
            return t
        floor = -np.inf if self._last is None else self._last + self.min_step_s
        # running floor: each time at least the previous one plus min_step_s
        steps = np.arange(t.size, dtype=np.float64) * self.min_step_s
        floors = np.maximum.accumulate(np.maximum(t - steps, floor)) + steps
        out = np.maximum(t, floors)
        self.clamped += int(np.count_nonzero(out != t))
        self._last = float(out[-1])
        return out
