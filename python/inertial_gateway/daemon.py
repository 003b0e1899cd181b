"""The gateway daemon: serial ports in, per-wheel estimation, dead reckoning and fusion, Zenoh out.

Two layers, kept apart so that a recording replays bit for bit:

- `GatewayCore` is the whole computation and a pure function of its inputs: ``(t_host, bytes)`` chunks from the
  wheel receiver and the GPS/INS port, and ``tick(t_host)`` calls. It never reads a clock. It returns the
  ``(key suffix, payload)`` pairs to publish. The live daemon calls it with ``time.time()`` at chunk arrival;
  ``inertial-gateway replay`` (`recording.replay`) calls it with the recorded host times.
- `Daemon` is the plumbing: one reader thread per serial port (short timeouts, reconnect with backoff when a
  device disappears), one lock around the core, the Zenoh output (`zenoh_io.ZenohOutput`), the MCAP recorder in
  its own writer thread, diagnostics, signals (SIGINT/SIGTERM: flush, close, exit 0) and systemd notification
  (``READY=1``, ``WATCHDOG=1`` only while the reader threads and the core are alive).

Outputs per chunk are published one message per output sample (each 100 Hz speed row is one message); see
docs/zenoh.md for the key space and the payload schemas.
"""

from __future__ import annotations

import argparse
import gc
import logging
import math
import os
import select
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .config import ConfigError, GatewayConfig, SerialPortConfig, load_gateway
from .diagnostics import ProcessMetrics, RateMeter, json_safe, setup_logging
from .timesync import ClockSync, MonotonicMapper

log = logging.getLogger("inertial_gateway.daemon")

Output = tuple[str, dict[str, Any]]

WHEEL_CHANNEL = "wheels"  # recording channels raw/wheels, raw/gps (docs/zenoh-payloads.md)
GPS_CHANNEL = "gps"
TICK_CHANNEL = "tick"  # recorded as raw/tick (empty) at every tick(), so that replay reproduces diagnostics too
STALE_AFTER_S = 0.25  # a wheel without samples for this long is reported stale (radio silence)
ANCHOR_HEADING_WAIT_S = 2.0  # after the first fix, wait this long for a heading before anchoring with yaw 0
MAX_GAPS_REPORTED = 10
MAX_PENDING_SAMPLES = 4096  # samples held for the pipeline at most (see on_wheel_bytes)
WAKE_MARGIN_S = 0.0005  # the wheel reader wakes this long before the next output can be due (`hold_until`)
HOLD_LAG_S = 0.05  # a wheel this far behind the other does not set the reader's wake-up time
MAX_HOLD_S = 0.01  # the wheel reader never sleeps longer than this between reads
FUSION_TIMING_KEYS = ("update_ms", "init_update_ms")  # wall-clock parts of fusion.diagnostics()


def _percentiles_ms(values: Iterable[float]) -> dict[str, float] | None:
    """Median, 99th percentile and maximum of durations in seconds, in ms (None when empty)."""
    a = np.fromiter(values, dtype=np.float64)
    if a.size == 0:
        return None
    p50, p99, mx = np.percentile(a, (50, 99, 100)) * 1e3
    return {"p50": float(p50), "p99": float(p99), "max": float(mx), "n": int(a.size)}


def _f(x: Any) -> float | None:
    """A JSON-safe float (None for NaN/inf/None)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


class _WheelState:
    """Per-wheel bookkeeping of the core (counts, last values, gaps); plain data."""

    def __init__(self, name: str, node: int) -> None:
        self.name = name
        self.node = node
        self.samples = RateMeter()
        self.outputs = RateMeter()
        self.lost_packets = 0
        self.lost_unreported = 0  # packets lost since the previous speed message (goes into that message)
        self.gap_events = 0
        self.resets = 0
        self.gaps: deque[dict[str, Any]] = deque(maxlen=MAX_GAPS_REPORTED)
        self.last_arrival: float | None = None
        self.last_sample_t: float | None = None
        self.last_bias: float | None = None
        self.last_speed: float | None = None
        self.stale = False
        self.stale_events = 0
        self.status: dict[str, Any] | None = None


class GatewayCore:
    """The daemon's computation as a pure function of (t_host, bytes) inputs (see the module docstring).

    Wheel bytes go through `speedcore.FrameDecoder`; each node's clock is mapped onto host time by a
    `timesync.ClockSync` fed with (chunk arrival, newest sample) pairs; samples go to
    `pipeline.OdometryPipeline` (bias initialisation, KF or RLS per wheel, wheel speed, dead reckoning eq. 16)
    and the dead-reckoning batches to `fusion.OnlineFusion`. GPS bytes go through `gnss.GnssParser`; fixes are
    projected to UTM (zone chosen at the first fix) and fused. Each method returns the outputs to publish.
    ``defer_pipeline=False`` feeds the pipeline every chunk (for tests: the outputs must be the same).
    """

    def __init__(self, cfg: GatewayConfig, defer_pipeline: bool = True) -> None:
        # imported here so that `check-config` does not load GTSAM
        from . import fusion, gnss, pipeline, speedcore

        self.cfg = cfg
        self._gnss = gnss
        self.decoder = speedcore.FrameDecoder()
        self.gps_parser = gnss.GnssParser(cfg.gps_serial.format if cfg.gps_serial.format != "frames" else "nmea")
        self.utm = gnss.UtmProjector()
        self.odometry = pipeline.OdometryPipeline(cfg.vehicle, cfg.filter)
        self.fusion = fusion.OnlineFusion(cfg.fusion, cfg.vehicle.track_width_m)
        self.wheels = {
            "left": _WheelState("left", cfg.vehicle.left.node),
            "right": _WheelState("right", cfg.vehicle.right.node),
        }
        self._node_wheel = {cfg.vehicle.left.node: ("left", 0), cfg.vehicle.right.node: ("right", 1)}
        self.clocks: dict[int, MonotonicMapper] = {}
        self.gps_clock = ClockSync(bin_s=2.0, window_s=60.0, reset_threshold_s=1.0)
        self.seq: dict[str, int] = {}
        self.unknown_node_samples = 0
        self.core_errors = 0
        self.receiver_status: dict[str, Any] | None = None
        self.odom_rate = RateMeter()
        self.gps_rate = RateMeter()
        self.heading_rate = RateMeter()
        self.pose_rate = RateMeter()
        self.last_fix: dict[str, Any] | None = None
        self.last_fix_t: float | None = None
        self.first_fix_t: float | None = None
        self.last_heading: tuple[float, float, str] | None = None  # (t, yaw_enu, source)
        self.anchored = False
        self.anchor: dict[str, Any] | None = None
        self.fixes_fused = 0
        self._pose_period_s = 1.0 / cfg.zenoh.pose_rate_hz
        self._last_pose_t: float | None = None
        self._t_first: float | None = None
        self._pend: list[tuple[Any, Any, Any]] = []  # samples held for the pipeline (t_s, wheel_index, gyro)
        self._pend_n = 0
        self._defer = defer_pipeline
        self._output_rate_hz = float(cfg.filter.output_rate_hz)
        self._newest: list[float | None] = [None, None]  # newest mapped sample time per wheel
        self._packet_s: list[float | None] = [None, None]  # a wheel node's packet period (last packet), s
        self._edge_k: list[int | None] = [None, None]  # speed interval (ending at (k + 1/2) / rate) per wheel
        self._grid_k: int | None = None  # odometry grid point of the lagging wheel
        self._batch_s = float(cfg.zenoh.publish_batch_s)
        self._t_fed: float | None = None
        self._odom_for_fusion: Any = None  # odometry of stage 1 waiting for stage 2
        self._odom_pending: list[Any] = []  # odometry batches not yet handed to the fusion (`_flush_odometry`)
        self._pipeline = pipeline
        self.pipeline_feeds = 0

    # ------------------------------------------------------------------------------------------------ helpers

    def _out(self, key: str, payload: dict[str, Any]) -> Output:
        n = self.seq.get(key, 0)
        self.seq[key] = n + 1
        payload["seq"] = n
        return key, payload

    def _clock(self, node: int) -> MonotonicMapper:
        c = self.clocks.get(node)
        if c is None:
            c = self.clocks[node] = MonotonicMapper(ClockSync())
        return c

    def _wheel_of_node(self, node: int) -> _WheelState | None:
        hit = self._node_wheel.get(node)
        return self.wheels[hit[0]] if hit else None

    # ------------------------------------------------------------------------------------------------ wheels

    def on_wheel_bytes(self, t_host: float, data: bytes) -> list[Output]:
        """A chunk from the wheel receiver arrived at host time ``t_host``; returns the outputs it completes."""
        return self.wheel_stage1(t_host, data) + self.wheel_stage2(t_host)

    def wheel_stage1(self, t_host: float, data: bytes) -> list[Output]:
        """`on_wheel_bytes` in two stages, so that the daemon publishes the speeds and the odometry before the
        fusion works on them: stage 1 decodes, maps the clocks, runs the pipeline (speed and odometry outputs)."""
        return self._guard(self._on_wheel_bytes, t_host, data)

    def wheel_stage2(self, t_host: float) -> list[Output]:
        """Stage 2 (call right after stage 1 with the same ``t_host``): fusion of the new odometry, pose output."""
        return self._guard(self._fuse_odometry, t_host, b"")

    def on_gps_bytes(self, t_host: float, data: bytes) -> list[Output]:
        """A chunk from the GPS/INS port arrived at ``t_host``; returns the gps/heading/pose outputs."""
        return self._guard(self._on_gps_bytes, t_host, data)

    def _guard(self, fn: Callable[[float, bytes], list[Output]], t_host: float, data: bytes) -> list[Output]:
        """A bug must not stop the data path: an exception is counted (``core_errors``), logged and the chunk's
        outputs dropped. Replay reproduces it exactly (same inputs, same exception)."""
        try:
            return fn(t_host, data)
        except Exception:
            self.core_errors += 1
            if self.core_errors <= 10 or self.core_errors % 1000 == 0:
                log.exception("core failed on a chunk", extra={"count": self.core_errors})
            return []

    def _on_wheel_bytes(self, t_host: float, data: bytes) -> list[Output]:
        if self._t_first is None:
            self._t_first = t_host
        cols = self.decoder.feed(data)
        events = self.decoder.events()
        nodes = cols["node"]
        n = len(nodes)
        # last sample times before this chunk, for gaps that start before it
        before = {name: w.last_sample_t for name, w in self.wheels.items()} if events else {}
        if not n:
            self._events(t_host, events, nodes, cols["t_node_s"], np.empty(0), before)
            return []
        t_node = cols["t_node_s"]
        first = int(nodes[0])
        # usually one node per chunk: skip the grouping then
        groups: list[tuple[int, Any]] = (
            [(first, None)]
            if n == 1 or bool((nodes == first).all())
            else [(int(k), nodes == k) for k in np.unique(nodes)]
        )
        t_s = np.empty(n, dtype=np.float64)
        wheel_index = np.empty(n, dtype=np.uint8)
        newest: list[float | None] = [None, None]
        for node, idx in groups:
            tn = t_node if idx is None else t_node[idx]
            clock = self._clock(node)
            clock.update(t_host, float(tn[-1]))  # the decoder's node times increase per node
            mapped = clock.map_array(tn)
            hit = self._node_wheel.get(node)
            if idx is None:
                t_s = mapped
                wheel_index[:] = 255 if hit is None else hit[1]
            else:
                t_s[idx] = mapped
                wheel_index[idx] = 255 if hit is None else hit[1]
            if hit is None:
                continue
            w = self.wheels[hit[0]]
            w.samples.add(len(tn))
            w.last_arrival = t_host
            w.last_sample_t = newest[hit[1]] = float(mapped[-1])  # mapped times increase per node
            if len(tn) > 1:
                # the node's packet period (samples in its last packet x sample interval), for `hold_until`
                sq = cols["seq"] if idx is None else cols["seq"][idx]
                k = 1
                while k < len(sq) and sq[-1 - k] == sq[-1]:
                    k += 1
                dt = float(mapped[-1] - mapped[-2])
                if k < len(sq) or dt > 0.0:
                    self._packet_s[hit[1]] = k * dt if 0.0 < dt < 0.01 else None
            if w.stale:
                w.stale = False
                log.info("wheel samples again", extra={"wheel": w.name})
        if events:
            self._events(t_host, events, nodes, t_node, t_s, before)
        gyro = cols["gyro_rad_s"]
        if newest[0] is None and newest[1] is None:
            self.unknown_node_samples += n
            return []
        if len(groups) > 1 or first not in self._node_wheel:
            known = wheel_index != 255
            if not known.all():
                self.unknown_node_samples += int((~known).sum())
                t_s, wheel_index, gyro = t_s[known], wheel_index[known], gyro[known]
        # The pipeline's outputs do not depend on how its input is chunked, so samples are held here until one
        # can complete an output: a wheel's newest sample crosses the end of a speed interval (t_j + T/2), or the
        # lagging wheel's crosses an odometry grid point t_j (T = 1 / output rate). Same outputs, in the same
        # chunk, for a fraction of the calls.
        self._pend.append((t_s, wheel_index, gyro))
        self._pend_n += len(t_s)
        crossed = self._pend_n >= MAX_PENDING_SAMPLES or not self._defer
        rate = self._output_rate_hz
        for i, t_new in enumerate(newest):
            if t_new is not None:
                self._newest[i] = t_new
                k = math.floor(t_new * rate + 0.5)
                if k != self._edge_k[i]:
                    self._edge_k[i] = k
                    crossed = True
        lag_0, lag_1 = self._newest
        if lag_0 is not None and lag_1 is not None:
            k = math.floor(min(lag_0, lag_1) * rate)
            if k != self._grid_k:
                self._grid_k = k
                crossed = True
        if crossed and self._batch_s > 0.0 and self._pend_n < MAX_PENDING_SAMPLES:
            # [zenoh] publish_batch_s: outputs wait until this much sample time has passed since the last feed
            t_new = max(t for t in self._newest if t is not None)
            if self._t_fed is not None and t_new - self._t_fed < self._batch_s:
                crossed = False
            else:
                self._t_fed = t_new
        if not crossed:
            return []
        if len(self._pend) == 1:
            t_s, wheel_index, gyro = self._pend[0]
        else:
            t_s = np.concatenate([p[0] for p in self._pend])
            wheel_index = np.concatenate([p[1] for p in self._pend])
            gyro = np.concatenate([p[2] for p in self._pend])
        self._pend.clear()
        self._pend_n = 0
        self.pipeline_feeds += 1
        result = self.odometry.feed(t_s, wheel_index, gyro)
        outputs: list[Output] = []
        for name, batch in result.speeds.items():
            outputs.extend(self._speed_outputs(t_host, name, batch))
        odom = result.odom
        if len(odom.t):
            outputs.extend(self._odometry_outputs(t_host, odom))
            self._odom_for_fusion = odom
        return outputs

    def _fuse_odometry(self, t_host: float, _data: bytes = b"") -> list[Output]:
        """Stage 2 of a wheel chunk: the propagated pose when one is due ([zenoh] pose_rate_hz).

        The fusion needs the dead reckoning only for that pose and at GPS fixes, so the batches wait in
        ``_odom_pending`` until one of them (`_flush_odometry`): one fusion call per pose instead of one per
        10 ms. The fusion's result does not depend on how its odometry is chunked."""
        odom, self._odom_for_fusion = self._odom_for_fusion, None
        if odom is None:
            return []
        self._odom_pending.append(odom)
        t_last = float(odom.t[-1])
        if self._last_pose_t is None or t_last - self._last_pose_t >= self._pose_period_s:
            self._flush_odometry()
            pose = self.fusion.pose_at(t_last)
            if pose is not None:
                self._last_pose_t = t_last
                return [self._pose_output(t_host, pose, "odometry")]
        return []

    def hold_until(self) -> float | None:
        """Host time before which no wheel bytes can complete an output, less `WAKE_MARGIN_S`; None: unknown.

        Mapped sample times are a lower envelope of arrival times (`timesync`), so the packet that carries the
        first sample past the next speed-interval edge (t_j + T/2) of a wheel, or past the next odometry grid
        point t_j of the lagging wheel, cannot arrive before that edge. The serial reader may sleep until then
        and take the frames that came meanwhile in one read: the output is as early as before, for fewer reads
        (each read of a pty or USB port costs a wake-up). A wheel more than `HOLD_LAG_S` behind the other
        (silent, or resynchronising) does not count; no wheel known: None (read at once)."""
        rate = self._output_rate_hz
        n0, n1 = self._newest
        if n0 is None and n1 is None:
            return None
        lead = max(t for t in (n0, n1) if t is not None)
        due = math.inf
        edges = [None if k is None else (k + 0.5) / rate for k in self._edge_k]
        if n0 is not None and n1 is not None and self._grid_k is not None and abs(n0 - n1) <= HOLD_LAG_S:
            i_lag = 0 if n0 <= n1 else 1
            t_grid = (self._grid_k + 1) / rate
            e = edges[i_lag]
            edges[i_lag] = t_grid if e is None else min(e, t_grid)
        for t_new, edge, packet_s in zip((n0, n1), edges, self._packet_s, strict=True):
            if t_new is None or edge is None or lead - t_new > HOLD_LAG_S:
                continue
            if packet_s is not None and edge > t_new:
                # the first sample past the edge comes in the first packet whose last sample is past it
                edge = t_new + math.ceil((edge - t_new) / packet_s - 1e-6) * packet_s
            due = min(due, edge)
        return due - WAKE_MARGIN_S if math.isfinite(due) else None

    def _flush_odometry(self) -> None:
        """Hand the dead reckoning held for the fusion over to it (before a pose, a fix or diagnostics)."""
        pend = self._odom_pending
        if pend:
            batch = pend[0] if len(pend) == 1 else self._pipeline.OdometryBatch.concat(pend)
            pend.clear()
            self.fusion.add_odometry(batch)

    def _events(
        self,
        t_host: float,
        events: list[dict[str, Any]],
        nodes: Any,
        t_node: Any,
        t_s: Any,
        before: dict[str, float | None],
    ) -> None:
        """Decoder events of this chunk: radio gaps (reported with host times), node resets, status packets."""
        for ev in events:
            kind = ev.get("kind")
            if kind == "receiver_status":
                self.receiver_status = {k: v for k, v in ev.items() if k != "kind"}
                continue
            node = ev.get("node")
            w = self._wheel_of_node(int(node)) if node is not None else None
            if w is None:
                continue
            if kind == "gap":
                lost = int(ev.get("lost", 0))
                w.lost_packets += lost
                w.lost_unreported += lost
                w.gap_events += 1
                # the gap runs from this node's last sample before it to its first packet after it
                clock = self.clocks.get(int(node))  # type: ignore[arg-type]
                t_after = ev.get("t_node_s")
                t_end = (
                    clock.sync.map(float(t_after))
                    if clock is not None and clock.sync.ready and t_after is not None
                    else None
                )
                t_start = before[w.name]
                if t_after is not None:
                    earlier = (nodes == node) & (t_node < float(t_after))
                    if earlier.any():
                        t_start = float(t_s[earlier].max())
                w.gaps.append({"t_start": _f(t_start), "t_end": _f(t_end), "lost": lost, "t_host": t_host})
                log.debug("radio gap", extra={"wheel": w.name, "lost": lost})
            elif kind == "reset":
                w.resets += 1
                log.warning("wheel node reset", extra={"wheel": w.name, "node": node})
            elif kind == "node_status":
                w.status = {k: v for k, v in ev.items() if k not in ("kind", "node")}

    def _speed_outputs(self, t_host: float, name: str, batch: Any) -> list[Output]:
        w = self.wheels[name]
        if len(batch.t) == 0:
            return []
        key = f"wheels/{name}/speed"
        out: list[Output] = []
        # .tolist(): plain Python floats for JSON in one pass (NaN becomes None in _f)
        for t, omega, bias, speed in zip(
            *(
                np.asarray(a, dtype=np.float64).tolist()
                for a in (batch.t, batch.omega_rad_s, batch.bias_rad_s, batch.speed_m_s)
            ),
            strict=True,
        ):
            lost, w.lost_unreported = w.lost_unreported, 0
            out.append(
                self._out(
                    key,
                    {
                        "t": _f(t),
                        "t_host": t_host,
                        "wheel": name,
                        "omega_rad_s": _f(omega),
                        "bias_rad_s": _f(bias),
                        "speed_m_s": _f(speed),
                        "lost_packets": lost,
                    },
                )
            )
        w.outputs.add(len(out))
        last = out[-1][1]
        w.last_bias, w.last_speed = last["bias_rad_s"], last["speed_m_s"]
        return out

    def _odometry_outputs(self, t_host: float, odom: Any) -> list[Output]:
        cols = (
            odom.t,
            odom.x_m,
            odom.y_m,
            odom.yaw_enu,
            odom.v_m_s,
            odom.yaw_rate_rad_s,
            odom.s_left_m,
            odom.s_right_m,
        )
        frame = "utm" if self.anchored else "local"
        out: list[Output] = []
        for t, x, y, yaw, v, r, sl, sr in zip(*(np.asarray(c, dtype=np.float64).tolist() for c in cols), strict=True):
            out.append(
                self._out(
                    "odometry",
                    {
                        "t": _f(t),
                        "t_host": t_host,
                        "x_m": _f(x),
                        "y_m": _f(y),
                        "yaw_enu": _f(yaw),
                        "v_m_s": _f(v),
                        "yaw_rate_rad_s": _f(r),
                        "s_left_m": _f(sl),
                        "s_right_m": _f(sr),
                        "frame": frame,
                    },
                )
            )
        self.odom_rate.add(len(out))
        return out

    def _pose_output(self, t_host: float, pose: Any, source: str) -> Output:
        self.pose_rate.add()
        return self._out(
            "pose",
            {
                "t": _f(pose.t),
                "t_host": t_host,
                "x_m": _f(pose.x_m),
                "y_m": _f(pose.y_m),
                "yaw_enu": _f(pose.yaw_enu),
                "sigma_x_m": _f(pose.sigma_x_m),
                "sigma_y_m": _f(pose.sigma_y_m),
                "sigma_yaw_rad": _f(pose.sigma_yaw_rad),
                "source": source,
                "zone": self.utm.zone,
                "north": self.utm.north if self.utm.zone is not None else None,
            },
        )

    # ------------------------------------------------------------------------------------------------ GPS

    def _on_gps_bytes(self, t_host: float, data: bytes) -> list[Output]:
        if self._t_first is None:
            self._t_first = t_host
        outputs: list[Output] = []
        for item in self.gps_parser.feed(data, t_host=t_host):
            if isinstance(item, self._gnss.Heading):
                outputs.extend(self._heading(t_host, item))
            else:
                outputs.extend(self._fix(t_host, item))
        return outputs

    def _gps_time(self, t_host: float, t_utc_s: float | None) -> float:
        """Host time of a GPS epoch: its UTC time mapped through the lower envelope of arrival - UTC (removes the
        serial and OS jitter), or the arrival time when the sentence carries no usable time."""
        if t_utc_s is None or not math.isfinite(t_utc_s):
            return t_host
        self.gps_clock.update(t_host, t_utc_s)
        return min(self.gps_clock.map(t_utc_s), t_host)

    def _heading(self, t_host: float, h: Any) -> list[Output]:
        t = self._gps_time(t_host, h.t_utc_s) if h.t_utc_s is not None else t_host
        self.last_heading = (t, float(h.yaw_enu), h.source)
        self.heading_rate.add()
        if self.cfg.fusion.use_heading:
            self.fusion.add_heading(t, float(h.yaw_enu))
        out = [
            self._out(
                "heading",
                {"t": t, "t_host": t_host, "t_utc_s": _f(h.t_utc_s), "yaw_enu": _f(h.yaw_enu), "source": h.source},
            )
        ]
        self._maybe_anchor(t_host)
        return out

    def _fix(self, t_host: float, fix: Any) -> list[Output]:
        t = self._gps_time(t_host, fix.t_utc_s)
        east = north = None
        if fix.valid:
            east, north = self.utm.to_utm(fix.lat_deg, fix.lon_deg)
        payload = {
            "t": t,
            "t_host": t_host,
            "t_utc_s": _f(fix.t_utc_s),
            "lat_deg": _f(fix.lat_deg),
            "lon_deg": _f(fix.lon_deg),
            "alt_m": _f(fix.alt_m),
            "fix_quality": int(fix.fix_quality),
            "num_sv": fix.num_sv,
            "hdop": _f(fix.hdop),
            "speed_m_s": _f(fix.speed_m_s),
            "course_deg": _f(fix.course_deg),
            "east_m": _f(east),
            "north_m": _f(north),
            "zone": self.utm.zone,
            "north": self.utm.north if self.utm.zone is not None else None,
            "source": fix.source,
        }
        self.last_fix = payload
        self.gps_rate.add()
        outputs = [self._out("gps", payload)]
        if east is None or north is None:
            return outputs
        self.last_fix_t = t
        if self.first_fix_t is None:
            self.first_fix_t = t_host
        if fix.hdop is not None and fix.hdop > self.cfg.fusion.max_hdop:
            return outputs  # published, but not fused (fusion would reject it too; saves the update)
        self._flush_odometry()
        fused = self.fusion.add_gps(t, east, north, fix.hdop, int(fix.fix_quality))
        if fused is not None:
            self.fixes_fused += 1
            outputs.append(self._pose_output(t_host, fused, "gps"))
        self._maybe_anchor(t_host)
        return outputs

    def _maybe_anchor(self, t_host: float) -> None:
        """Anchor dead reckoning in UTM once: at the first fix and the first heading (or yaw 0 when no heading
        came within `ANCHOR_HEADING_WAIT_S` of the first fix)."""
        if self.anchored or self.last_fix is None or self.last_fix.get("east_m") is None:
            return
        if self.last_heading is not None:
            yaw, src = self.last_heading[1], self.last_heading[2]
        elif self.first_fix_t is not None and t_host - self.first_fix_t >= ANCHOR_HEADING_WAIT_S:
            yaw, src = 0.0, "none"
        else:
            return
        x, y = float(self.last_fix["east_m"]), float(self.last_fix["north_m"])
        self.odometry.set_origin(x, y, yaw)
        self.anchored = True
        self.anchor = {"x_m": x, "y_m": y, "yaw_enu": yaw, "heading_source": src, "t_host": t_host}
        log.info("dead reckoning anchored", extra=self.anchor)

    # ------------------------------------------------------------------------------------------------ tick

    def tick(self, t_host: float) -> list[Output]:
        """Periodic work at ``t_host``: staleness of the wheels and the diagnostics payload."""
        return self._guard(lambda t, _data: self._tick(t), t_host, b"")

    def _tick(self, t_host: float) -> list[Output]:
        for w in self.wheels.values():
            ref = w.last_arrival if w.last_arrival is not None else self._t_first
            if ref is not None and t_host - ref > STALE_AFTER_S and not w.stale:
                w.stale = True
                w.stale_events += 1
                log.warning("wheel stale: no samples", extra={"wheel": w.name, "age_s": t_host - ref})
        return [self._out("diagnostics", self.diagnostics(t_host))]

    def _fusion_diagnostics(self) -> dict[str, Any]:
        """Fusion counters without its wall-clock update timings (not a function of the inputs: the daemon
        publishes them in the non-recorded part of diagnostics, see `timing_diagnostics`)."""
        self._flush_odometry()
        d = dict(self.fusion.diagnostics())
        for key in FUSION_TIMING_KEYS:
            d.pop(key, None)
        return d

    def timing_diagnostics(self) -> dict[str, Any]:
        """Wall-clock timings of the core's parts (differ from run to run; never recorded)."""
        d = self.fusion.diagnostics()
        return {"fusion": {key: d.get(key) for key in FUSION_TIMING_KEYS}}

    def diagnostics(self, t_host: float) -> dict[str, Any]:
        """The core's diagnostics (pure): rates, decoder counters, lost packets, gaps, biases, clocks, GPS."""
        wheels: dict[str, Any] = {}
        for w in self.wheels.values():
            clock = self.clocks.get(w.node)
            wheels[w.name] = {
                "node": w.node,
                "samples": w.samples.total,
                "sample_rate_hz": w.samples.rate(t_host),
                "speed_rate_hz": w.outputs.rate(t_host),
                "lost_packets": w.lost_packets,
                "gap_events": w.gap_events,
                "gaps": list(w.gaps),
                "node_resets": w.resets,
                "bias_rad_s": w.last_bias,
                "speed_m_s": w.last_speed,
                "last_sample_age_s": None if w.last_arrival is None else t_host - w.last_arrival,
                "stale": w.stale,
                "stale_events": w.stale_events,
                "clock": None if clock is None else {**clock.sync.state(), "clamped": clock.clamped},
                "status": w.status,
            }
        fix = self.last_fix or {}
        head = self.last_heading
        out = {
            "t": t_host,
            "t_host": t_host,
            "uptime_s": None if self._t_first is None else t_host - self._t_first,
            "wheels": wheels,
            "decoder": dict(self.decoder.stats),
            "receiver": self.receiver_status,
            "unknown_node_samples": self.unknown_node_samples,
            "pipeline_feeds": self.pipeline_feeds,
            "odometry": {
                "rate_hz": self.odom_rate.rate(t_host),
                "anchored": self.anchored,
                "anchor": self.anchor,
                "pipeline": self.odometry.diagnostics(),
            },
            "gps": {
                "fix_quality": fix.get("fix_quality"),
                "num_sv": fix.get("num_sv"),
                "hdop": fix.get("hdop"),
                "fix_age_s": None if self.last_fix_t is None else t_host - self.last_fix_t,
                "rate_hz": self.gps_rate.rate(t_host),
                "messages": self.gps_rate.total,
                "fixes_fused": self.fixes_fused,
                "utm_zone": self.utm.zone,
                "utm_hemisphere": ("N" if self.utm.north else "S") if self.utm.zone is not None else None,
                "parser": self.gps_parser.stats,
                "clock": self.gps_clock.state(),
            },
            "heading": {
                "source": None if head is None else head[2],
                "yaw_enu": None if head is None else head[1],
                "age_s": None if head is None else t_host - head[0],
                "rate_hz": self.heading_rate.rate(t_host),
            },
            "pose": {"rate_hz": self.pose_rate.rate(t_host), "fusion": self._fusion_diagnostics()},
            "core_errors": self.core_errors,
        }
        return json_safe(out)  # type: ignore[no-any-return]


# ---------------------------------------------------------------------------------------------------- plumbing


class SerialReader(threading.Thread):
    """Reads one serial port in its own thread and hands each chunk, with its arrival time, to ``on_bytes``.

    The port is opened by path (a udev symlink or a test's symlink to a pty); when the device disappears (USB
    unplug: read raises) the port is closed and reopened with exponential backoff up to ``reconnect_max_s``.
    """

    def __init__(
        self,
        name: str,
        port: SerialPortConfig,
        on_bytes: Callable[[float, bytes], None],
        stop: threading.Event,
        min_read_interval_s: float = 0.0,
        hold_until: Callable[[], float | None] | None = None,
    ) -> None:
        super().__init__(name=f"serial-{name}", daemon=True)
        self.min_read_interval_s = min_read_interval_s  # >0: let bytes gather between reads (fewer, larger chunks)
        self.hold_until = hold_until  # host time before which reading again is of no use (None: read at once)
        self.holds = 0
        self.held_s = 0.0
        self.channel = name
        self.port = port
        self.on_bytes = on_bytes
        self.stop_event = stop
        self.connected = False
        self.opens = 0
        self.disconnects = 0
        self.open_failures = 0
        self.bytes = 0
        self.chunks = 0
        self.last_error: str | None = None
        self.heartbeat = time.monotonic()

    def state(self) -> dict[str, Any]:
        """Port diagnostics: connected, opens, disconnects, open failures, bytes, chunks, last error."""
        return {
            "port": self.port.port,
            "connected": self.connected,
            "opens": self.opens,
            "disconnects": self.disconnects,
            "open_failures": self.open_failures,
            "bytes": self.bytes,
            "chunks": self.chunks,
            "holds": self.holds,
            "held_s": round(self.held_s, 3),
            "last_error": self.last_error,
            "alive": self.is_alive(),
        }

    def run(self) -> None:
        import serial

        backoff = 0.05
        while not self.stop_event.is_set():
            self.heartbeat = time.monotonic()
            try:
                ser = serial.Serial(self.port.port, self.port.baud, timeout=self.port.timeout_s, exclusive=True)
            except (serial.SerialException, OSError, ValueError) as exc:
                self.open_failures += 1
                if self.last_error != str(exc):
                    log.warning(
                        "serial port unavailable",
                        extra={"channel": self.channel, "port": self.port.port, "error": str(exc)},
                    )
                self.last_error = str(exc)
                self.stop_event.wait(backoff)
                backoff = min(backoff * 2.0, self.port.reconnect_max_s)
                continue
            self.opens += 1
            self.connected = True
            backoff = 0.05
            log.info("serial port open", extra={"channel": self.channel, "port": self.port.port, "opens": self.opens})
            try:
                self._read_loop(ser)
            except (serial.SerialException, OSError) as exc:
                self.disconnects += 1
                self.last_error = str(exc)
                log.warning(
                    "serial port lost", extra={"channel": self.channel, "port": self.port.port, "error": str(exc)}
                )
            finally:
                self.connected = False
                try:
                    ser.close()
                except (serial.SerialException, OSError):
                    pass
        log.info("serial reader stopped", extra={"channel": self.channel})

    def _read_loop(self, ser: Any) -> None:
        """Wait (up to timeout_s) for the port to be readable, then take everything it has in one read.

        pyserial opened and configured the port (baud, raw mode, non-blocking fd, exclusive lock); reading its
        fd directly costs one select and one read per chunk instead of pyserial's two of each plus an ioctl.
        A readable port that returns no bytes has gone away (USB unplug, pty master closed), as in pyserial.
        """
        import serial

        stop = self.stop_event
        on_bytes = self.on_bytes
        fd = ser.fileno()
        timeout = self.port.timeout_s
        while not stop.is_set():
            self.heartbeat = time.monotonic()
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                continue
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                continue
            t_host = time.time()
            if not data:
                raise serial.SerialException("device reports readiness to read but returned no data (disconnected?)")
            self.bytes += len(data)
            self.chunks += 1
            on_bytes(t_host, data)
            # let bytes gather in the port's buffer while they cannot complete an output (at most MAX_HOLD_S)
            now = time.time()
            pause = self.min_read_interval_s - (now - t_host)
            if self.hold_until is not None:
                until = self.hold_until()
                if until is not None:
                    pause = max(pause, min(until - now, MAX_HOLD_S))
            if pause > 0.0:
                self.holds += 1
                self.held_s += pause
                time.sleep(pause)


class RecordingWriter(threading.Thread):
    """Writes raw chunks and outputs to a `recording.Recorder` from its own thread, in the order they were handed
    over (the core's order), so MCAP compression and fsync never delay the serial path.

    Hand-over is a plain list appended to by the data path (no wake-up per item: waking a thread per item costs
    both threads a GIL hand-off); the writer takes the whole list every `POLL_S`.
    """

    POLL_S = 0.05

    def __init__(self, path: Path, chunk_s: float, cfg: GatewayConfig) -> None:
        super().__init__(name="recorder", daemon=True)
        from .recording import Recorder

        self.path = path
        self.recorder = Recorder(str(path), chunk_s=chunk_s, config=cfg)
        self._items: list[tuple[str, str, float, Any]] = []
        self._done = threading.Event()
        self.records = 0
        self.errors = 0
        self.max_batch = 0

    def raw(self, channel: str, t_host: float, data: bytes) -> None:
        self._items.append(("raw", channel, t_host, data))

    def output(self, key: str, t_host: float, payload: dict[str, Any]) -> None:
        self._items.append(("output", key, t_host, payload))

    def _drain(self) -> None:
        items, self._items = self._items, []  # one atomic swap under the GIL; appends go to the new list
        self.max_batch = max(self.max_batch, len(items))
        rec = self.recorder
        for kind, name, t_host, data in items:
            try:
                if kind == "output":
                    rec.output(name, t_host, data)
                elif name == TICK_CHANNEL:
                    rec.tick(t_host)
                else:
                    rec.raw(name, t_host, data)
                self.records += 1
            except Exception as exc:  # noqa: BLE001 (a full disk must not stop the daemon)
                self.errors += 1
                if self.errors <= 5:
                    log.error("recording write failed", extra={"path": str(self.path), "error": repr(exc)})

    def run(self) -> None:
        while not self._done.wait(self.POLL_S):
            self._drain()
        self._drain()
        self.recorder.close()

    def close(self) -> None:
        """Write everything handed over and close the file."""
        self._done.set()
        self.join(timeout=30.0)

    def state(self) -> dict[str, Any]:
        return {
            **self.recorder.stats(),
            "records": self.records,
            "errors": self.errors,
            "pending": len(self._items),
            "max_batch": self.max_batch,
        }


class Daemon:
    """Runs `GatewayCore` on live serial ports and publishes over Zenoh until SIGINT/SIGTERM (see the module
    docstring). ``record_path`` overrides the ``[record]`` file name (used by ``inertial-gateway record``)."""

    def __init__(
        self, cfg: GatewayConfig, record_path: str | Path | None = None, record_chunk_s: float | None = None
    ) -> None:
        self.cfg = cfg
        self.prefix = cfg.zenoh.key_prefix(cfg.vehicle.name)
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.record_path = Path(record_path) if record_path is not None else None
        self.record_chunk_s = record_chunk_s
        self.data_path_s: deque[float] = deque(maxlen=2000)
        self._t_last = -math.inf
        self.core: GatewayCore | None = None
        self.readers: list[SerialReader] = []
        self.recorder: RecordingWriter | None = None
        self.zout: Any = None
        self.metrics = ProcessMetrics()
        self._t_start = time.time()

    # -------------------------------------------------------------------------------------------- data path

    def _handle(
        self, channel: str, stages: tuple[Callable[[float, bytes], list[Output]], ...], t_host: float, data: bytes
    ) -> None:
        """Record the chunk, run the core's stages on it and publish each stage's outputs as soon as it is done
        (recorded in the same order as ``GatewayCore.on_*`` returns them, so replay compares equal)."""
        rec = self.recorder
        with self.lock:
            # two reader threads: keep the host times handed to the core (and recorded) non-decreasing; a chunk
            # that waited for the lock while the other port's was processed takes that one's time (< 2 ms later)
            t_host = max(t_host, self._t_last)
            self._t_last = t_host
            if rec is not None:
                rec.raw(channel, t_host, data)
            produced = False
            for stage in stages:
                outputs = stage(t_host, data)  # never raises: GatewayCore counts and logs its own failures
                for key, payload in outputs:
                    if rec is not None:
                        rec.output(key, t_host, payload)
                    if key == "diagnostics":
                        payload = {**payload, **self._process_diagnostics()}
                    self.zout.put(key, payload)
                if outputs and not produced:
                    produced = True
                    # serial arrival -> first outputs published: the daemon's share of the end-to-end latency
                    self.data_path_s.append(time.time() - t_host)

    def _process_diagnostics(self) -> dict[str, Any]:
        """The non-pure part of diagnostics (never recorded): process, serial ports, Zenoh, recording."""
        return json_safe(  # type: ignore[no-any-return]
            {
                "process": {**self.metrics.sample(), "uptime_s": time.time() - self._t_start},
                "serial": {r.channel: r.state() for r in self.readers},
                "zenoh": self.zout.stats(),
                "recording": None if self.recorder is None else self.recorder.state(),
                "timing": {
                    **({} if self.core is None else self.core.timing_diagnostics()),
                    "data_path_ms": _percentiles_ms(self.data_path_s),
                },
            }
        )

    # -------------------------------------------------------------------------------------------- lifecycle

    def _open_recorder(self) -> None:
        rc = self.cfg.record
        if self.record_path is None and not rc.enabled:
            return
        path = self.record_path
        if path is None:
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            path = Path(rc.dir) / f"{self.cfg.vehicle.name}-{stamp}.mcap"
        try:
            self.recorder = RecordingWriter(path, self.record_chunk_s or rc.chunk_s, self.cfg)
        except (ImportError, OSError) as exc:
            log.error("recording disabled: cannot open the recorder", extra={"path": str(path), "error": repr(exc)})
            self.recorder = None
            return
        self.recorder.start()
        log.info("recording", extra={"path": str(path)})

    def run(self) -> int:
        """Run until stopped; returns the exit code (0 after SIGINT/SIGTERM, 1 if start-up failed)."""
        import sdnotify
        import zenoh

        from .zenoh_io import ZenohOutput

        notifier = sdnotify.SystemdNotifier()
        try:
            self.core = GatewayCore(self.cfg)
        except Exception:
            log.exception("cannot build the pipeline")
            return 1
        try:
            self.zout = ZenohOutput(self.cfg.zenoh, self.prefix)
        except zenoh.ZError as exc:
            log.error("cannot open the Zenoh session", extra={"error": str(exc)})
            return 1
        self._open_recorder()
        core = self.core
        ports: list[tuple[str, SerialPortConfig, tuple[Callable[[float, bytes], list[Output]], ...]]] = [
            (WHEEL_CHANNEL, self.cfg.wheels_serial, (core.wheel_stage1, lambda t, _d: core.wheel_stage2(t))),
            (GPS_CHANNEL, self.cfg.gps_serial, (core.on_gps_bytes,)),
        ]
        for channel, port, stages in ports:
            if not port.port:
                continue

            def on_bytes(t_host: float, data: bytes, channel: str = channel, stages: Any = stages) -> None:
                self._handle(channel, stages, t_host, data)

            # with [zenoh] publish_batch_s, outputs wait anyway: reading at half that period costs nothing more
            pause = 0.5 * self.cfg.zenoh.publish_batch_s if channel == WHEEL_CHANNEL else 0.0
            self.readers.append(
                SerialReader(
                    channel,
                    port,
                    on_bytes,
                    self.stop,
                    min_read_interval_s=pause,
                    hold_until=core.hold_until if channel == WHEEL_CHANNEL else None,
                )
            )
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        for r in self.readers:
            r.start()
        log.info(
            "gateway running",
            extra={
                "prefix": self.prefix,
                "config": self.cfg.source,
                "ports": {r.channel: r.port.port for r in self.readers},
                "zenoh_mode": self.cfg.zenoh.mode,
                "listen": list(self.cfg.zenoh.listen),
                "connect": list(self.cfg.zenoh.connect),
            },
        )
        gc.freeze()  # start-up objects (GTSAM, pyproj, zenoh) out of the collector's way: shorter pauses
        notifier.notify("READY=1")
        period = self.cfg.zenoh.diagnostics_period_s
        watchdog_usec = int(os.environ.get("WATCHDOG_USEC", "0") or 0)
        period = min(period, watchdog_usec / 2e6) if watchdog_usec else period
        next_tick = time.monotonic() + period
        try:
            while not self.stop.wait(max(0.0, next_tick - time.monotonic())):
                next_tick += period
                if time.monotonic() > next_tick:  # we fell behind (suspend): do not burst
                    next_tick = time.monotonic() + period
                self._handle(TICK_CHANNEL, (lambda t, _d: core.tick(t),), time.time(), b"")
                if all(r.is_alive() and time.monotonic() - r.heartbeat < 5.0 for r in self.readers):
                    notifier.notify("WATCHDOG=1")
                notifier.notify(f"STATUS={self._status_line()}")
        finally:
            notifier.notify("STOPPING=1")
            self._shutdown()
            for s, h in previous.items():
                signal.signal(s, h)
        return 0

    def _status_line(self) -> str:
        parts = [f"{r.channel}={'up' if r.connected else 'down'}" for r in self.readers]
        return " ".join(parts) + f" puts={self.zout.puts}"

    def _on_signal(self, signum: int, _frame: Any) -> None:
        log.info("stopping", extra={"signal": signal.Signals(signum).name})
        self.stop.set()

    def _shutdown(self) -> None:
        self.stop.set()
        for r in self.readers:
            r.join(timeout=2.0 + r.port.timeout_s)
        with self.lock:  # no chunk in flight any more
            if self.recorder is not None:
                self.recorder.close()
                log.info("recording closed", extra=self.recorder.state())
            if self.zout is not None:
                self.zout.close()
        log.info("gateway stopped")


# ---------------------------------------------------------------------------------------------------- CLI


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway run``."""
    parser.add_argument("--config", "-c", required=True, help="gateway.toml")
    parser.add_argument(
        "--log-format",
        choices=("auto", "json", "text"),
        default="auto",
        help="log lines on stderr: JSON (default when not a terminal, e.g. under systemd) or text",
    )
    parser.add_argument(
        "--log-level", choices=("debug", "info", "warning", "error"), default=None, help="override [logging] level"
    )
    parser.add_argument(
        "--record",
        dest="record_path",
        default=None,
        metavar="PATH",
        help="record into this MCAP file (overrides [record])",
    )


def add_check_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inertial-gateway check-config``."""
    parser.add_argument("--config", "-c", required=True, help="gateway.toml to validate")


def _load(path: str) -> GatewayConfig | None:
    try:
        return load_gateway(path)
    except ConfigError as exc:
        print(f"inertial-gateway: configuration error: {exc}", file=sys.stderr)
        return None


def main_check_config(args: argparse.Namespace) -> int:
    """Validate the config and print a summary; 0 if valid, 2 (with a message naming file and key) if not."""
    cfg = _load(args.config)
    if cfg is None:
        return 2
    z = cfg.zenoh
    print(f"{cfg.source}: ok")
    print(f"  vehicle {cfg.vehicle.name!r}, track {cfg.vehicle.track_width_m} m, filter {cfg.filter.kind}")
    print(f"  wheels serial {cfg.wheels_serial.port or '(none)'} @ {cfg.wheels_serial.baud}")
    print(f"  gps serial {cfg.gps_serial.port or '(none)'} @ {cfg.gps_serial.baud} ({cfg.gps_serial.format})")
    print(
        f"  zenoh {z.mode} prefix {z.key_prefix(cfg.vehicle.name)!r} listen {list(z.listen)} connect {list(z.connect)}"
    )
    print(f"  record {'on: ' + cfg.record.dir if cfg.record.enabled else 'off'}")
    return 0


def main_run(args: argparse.Namespace) -> int:
    """Run the daemon until SIGINT/SIGTERM; exit 0 then, 2 on a bad config, 1 if start-up fails."""
    cfg = _load(args.config)
    if cfg is None:
        return 2
    setup_logging(args.log_level or cfg.log_level, args.log_format)
    return Daemon(
        cfg, record_path=getattr(args, "record_path", None), record_chunk_s=getattr(args, "record_chunk_s", None)
    ).run()


def main(argv: list[str] | None = None) -> int:
    """``python -m inertial_gateway.daemon --config gateway.toml [--check-config]``."""
    parser = argparse.ArgumentParser(prog="python -m inertial_gateway.daemon", description=__doc__.splitlines()[0])
    add_run_arguments(parser)
    parser.add_argument("--check-config", action="store_true", help="only validate the config")
    args = parser.parse_args(argv)
    return main_check_config(args) if args.check_config else main_run(args)


if __name__ == "__main__":
    sys.exit(main())
