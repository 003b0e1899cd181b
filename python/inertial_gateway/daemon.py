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
from .diagnostics import ProcessMetrics, RateMeter, dumps_payload, json_safe, name_os_thread, setup_logging
from .timesync import ClockSync

log = logging.getLogger("inertial_gateway.daemon")

# before the fusion's work in a wheel chunk's stage 2 (20 Hz), the reader sleeps this long: the speeds just put
# leave first (measured: their latency +0.6 ms at the median otherwise; the sleep costs 20 wake-ups/s)
STAGE2_YIELD_S = 0.0002
# GPS chunks and the diagnostics tick wait while a wheel output is due from this long before its hold_until() to
# this long after it (the completing frame arrives 0.5-1 ms after hold_until; the GPS work takes 1-3 ms)
WHEEL_WINDOW_BEFORE_S = 0.003
WHEEL_WINDOW_AFTER_S = 0.0015

Output = tuple[str, dict[str, Any]]

WHEEL_CHANNEL = "wheels"  # recording channels raw/wheels, raw/gps (docs/zenoh-payloads.md)
GPS_CHANNEL = "gps"
TICK_CHANNEL = "tick"  # recorded as raw/tick (empty) at every tick(), so that replay reproduces diagnostics too
STALE_AFTER_S = 0.25  # a wheel without samples for this long is reported stale (radio silence)
ANCHOR_HEADING_WAIT_S = 2.0  # after the first fix, wait this long for a heading before anchoring with yaw 0
WHEEL_NAMES = ("left", "right")  # wheel index 0, 1 of speedcore.WheelStream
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
    """Per-wheel bookkeeping of the core beside `speedcore.WheelStream`'s counters: output rates, last values,
    staleness; plain data."""

    def __init__(self, name: str, index: int) -> None:
        self.name = name
        self.index = index
        self.key = f"wheels/{name}/speed"
        self.samples = RateMeter()  # fed from the stream's sample count at each diagnostics
        self.outputs = RateMeter()
        self.last_bias: float | None = None
        self.last_speed: float | None = None
        self.stale = False
        self.stale_events = 0
        self.samples_when_stale = 0


class GatewayCore:
    """The daemon's computation as a pure function of (t_host, bytes) inputs (see the module docstring).

    Wheel bytes go through `speedcore.WheelStream` in one call per chunk: the frame decoder, each wheel node's
    clock mapped onto host time (lower envelope of (chunk arrival, newest sample) pairs, `timesync`), gap, reset
    and status bookkeeping, and `pipeline.OdometryPipeline` (bias initialisation, KF or RLS per wheel, wheel
    speed, dead reckoning eq. 16) fed on every chunk; the dead-reckoning batches go to `fusion.OnlineFusion`.
    GPS bytes go through `gnss.GnssParser`; fixes are projected to UTM (zone chosen at the first fix) and fused.
    Each method returns the outputs to publish.
    """

    def __init__(self, cfg: GatewayConfig) -> None:
        # imported here so that `check-config` does not load GTSAM
        from . import fusion, gnss, pipeline, speedcore

        self.cfg = cfg
        self._gnss = gnss
        self.gps_parser = gnss.GnssParser(cfg.gps_serial.format if cfg.gps_serial.format != "frames" else "nmea")
        self.utm = gnss.UtmProjector()
        self.odometry = pipeline.OdometryPipeline(cfg.vehicle, cfg.filter)
        # the whole wheel path per chunk; it feeds the pipeline's core, which self.odometry keeps anchoring
        # (set_origin) and reporting (diagnostics)
        self.stream = speedcore.WheelStream(
            self.odometry.core, cfg.vehicle.left.node, cfg.vehicle.right.node, cfg.zenoh.publish_batch_s
        )
        self.fusion = fusion.OnlineFusion(cfg.fusion, cfg.vehicle.track_width_m)
        self.wheels = {name: _WheelState(name, i) for i, name in enumerate(WHEEL_NAMES)}
        self._wheel_list = tuple(self.wheels.values())
        self._stale_wheels = 0
        self.gps_clock = ClockSync(bin_s=2.0, window_s=60.0, reset_threshold_s=1.0)
        self.seq: dict[str, int] = {}
        self.core_errors = 0
        self.odom_rate = RateMeter()
        self.gps_rate = RateMeter()
        self.heading_rate = RateMeter()
        self.pose_rate = RateMeter()
        self.last_fix: dict[str, Any] | None = None
        self.last_fix_t: float | None = None
        self.first_fix_t: float | None = None
        self.last_heading: tuple[float, float, str] | None = None  # (t, yaw_enu, source)
        self.anchored = False
        self._anchor_row: int | None = None
        self.anchor: dict[str, Any] | None = None
        self.fixes_fused = 0
        self._pose_period_s = 1.0 / cfg.zenoh.pose_rate_hz
        self._last_pose_t: float | None = None
        self._t_first: float | None = None
        self._odom_for_fusion: list[Any] | None = None  # odometry rows of stage 1 for stage 2
        self._odom_pending: list[list[Any]] = []  # odometry rows not yet handed to the fusion
        self._pipeline = pipeline

    # ------------------------------------------------------------------------------------------------ helpers

    def _out(self, key: str, payload: dict[str, Any]) -> Output:
        n = self.seq.get(key, 0)
        self.seq[key] = n + 1
        payload["seq"] = n
        return key, payload

    # ------------------------------------------------------------------------------------------------ wheels

    def on_wheel_bytes(self, t_host: float, data: bytes) -> list[Output]:
        """A chunk from the wheel receiver arrived at host time ``t_host``; returns the outputs it completes."""
        return self.wheel_stage1(t_host, data) + self.wheel_stage2(t_host)

    def wheel_stage1(self, t_host: float, data: bytes) -> list[Output]:
        """`on_wheel_bytes` in two stages, so that the daemon publishes the speeds and the odometry before the
        fusion works on them: stage 1 decodes, maps the clocks, runs the pipeline (speed and odometry outputs),
        all in one `speedcore.WheelStream.feed` call."""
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
        # decode, map the node clocks, book gaps/resets/status, run the pipeline: one call (speedcore/stream.rs)
        done = self.stream.feed(t_host, data)
        if self._stale_wheels:
            self._clear_stale()
        if done is None:
            return []
        left, right, odom, events = done
        if events is not None:
            self._log_events(events)
        outputs: list[Output] = []
        if left:
            outputs.extend(self._speed_outputs(t_host, self._wheel_list[0], left))
        if right:
            outputs.extend(self._speed_outputs(t_host, self._wheel_list[1], right))
        if odom:
            outputs.extend(self._odometry_outputs(t_host, odom))
            self._odom_for_fusion = odom
        return outputs

    def _clear_stale(self) -> None:
        """A stale wheel whose samples came back is no longer stale."""
        for w in self._wheel_list:
            if w.stale and self.stream.samples(w.index) != w.samples_when_stale:
                w.stale = False
                self._stale_wheels -= 1
                log.info("wheel samples again", extra={"wheel": w.name})

    @staticmethod
    def _log_events(events: list[dict[str, Any]]) -> None:
        """Radio gaps and node resets of a chunk (counted and kept by the stream) into the log."""
        for ev in events:
            wheel = WHEEL_NAMES[ev["wheel"]]
            if ev["kind"] == "gap":
                log.debug("radio gap", extra={"wheel": wheel, "lost": ev["lost"]})
            else:
                log.warning("wheel node reset", extra={"wheel": wheel, "node": ev["node"]})

    def _fuse_odometry(self, t_host: float, _data: bytes = b"") -> list[Output]:
        """Stage 2 of a wheel chunk: the propagated pose when one is due ([zenoh] pose_rate_hz).

        The fusion needs the dead reckoning only for that pose and at GPS fixes, so the batches wait in
        ``_odom_pending`` until one of them (`_flush_odometry`): one fusion call per pose instead of one per
        10 ms. The fusion's result does not depend on how its odometry is chunked."""
        due = self.pose_due()
        odom, self._odom_for_fusion = self._odom_for_fusion, None
        if odom is None:
            return []
        self._odom_pending.append(odom)
        t_last = float(odom[-1][0])
        if due:
            self._flush_odometry()
            pose = self.fusion.pose_at(t_last)
            if pose is not None:
                self._last_pose_t = t_last
                return [self._pose_output(t_host, pose, "odometry")]
        return []

    def pose_due(self) -> bool:
        """Whether stage 2 (`wheel_stage2`) will hand the odometry to the fusion and propagate a pose now
        ([zenoh] pose_rate_hz; a few hundred us of work)."""
        odom = self._odom_for_fusion
        if odom is None:
            return False
        return self._last_pose_t is None or float(odom[-1][0]) - self._last_pose_t >= self._pose_period_s

    def hold_until(self) -> float | None:
        """Host time before which no wheel bytes can complete an output, less a wake-up margin; None: unknown.

        Mapped sample times are a lower envelope of arrival times (`timesync`), so the packet that carries the
        first sample past a wheel's next grid point t_j (where its speed interval ends and, for the lagging wheel,
        the next odometry row is due) cannot arrive before that point. The serial reader may sleep until then
        and take the frames that came meanwhile in one read: the output is as early as before, for fewer reads
        (each read of a pty or USB port costs a wake-up). A wheel well behind the other (silent, or
        resynchronising) does not count; no wheel known: None (read at once). Computed by
        `speedcore.WheelStream.hold_until` (constants in ``speedcore.STREAM_CONSTANTS``)."""
        return self.stream.hold_until()  # type: ignore[no-any-return]

    def _flush_odometry(self) -> None:
        """Hand the dead reckoning held for the fusion over to it (before a pose, a fix or diagnostics)."""
        pend = self._odom_pending
        if pend:
            rows = pend[0] if len(pend) == 1 else [r for rows in pend for r in rows]
            pend.clear()
            # rows of (t, x_m, y_m, yaw_enu, v_m_s, yaw_rate_rad_s, s_left_m, s_right_m); None (non-finite) -> NaN
            cols = np.array(rows, dtype=np.float64).T.copy()
            self.fusion.add_odometry(self._pipeline.OdometryBatch(*cols))

    def _speed_outputs(self, t_host: float, w: _WheelState, rows: list[tuple[Any, ...]]) -> list[Output]:
        """One message per speed row (t, omega_rad_s, bias_rad_s, speed_m_s, lost_packets) of the stream; the
        stream already made the values JSON-safe (None for NaN) and put the packets lost since the previous
        message into the first row."""
        key, name, out_ = w.key, w.name, self._out
        out = [
            out_(
                key,
                {
                    "t": t,
                    "t_host": t_host,
                    "wheel": name,
                    "omega_rad_s": omega,
                    "bias_rad_s": bias,
                    "speed_m_s": speed,
                    "lost_packets": lost,
                },
            )
            for t, omega, bias, speed, lost in rows
        ]
        w.outputs.add(len(out))
        last = rows[-1]
        w.last_bias, w.last_speed = last[2], last[3]
        return out

    def _odometry_outputs(self, t_host: float, rows: list[tuple[Any, ...]]) -> list[Output]:
        """One message per odometry row (t, x_m, y_m, yaw_enu, v_m_s, yaw_rate_rad_s, s_left_m, s_right_m)."""
        # rows computed before the anchoring are local even when published after it ([zenoh] publish_batch_s)
        first_utm = self._anchor_row if self._anchor_row is not None else math.inf
        n0 = self.odom_rate.total
        out_ = self._out
        out = [
            out_(
                "odometry",
                {
                    "t": t,
                    "t_host": t_host,
                    "x_m": x,
                    "y_m": y,
                    "yaw_enu": yaw,
                    "v_m_s": v,
                    "yaw_rate_rad_s": r,
                    "s_left_m": sl,
                    "s_right_m": sr,
                    "frame": "utm" if n0 + i >= first_utm else "local",
                },
            )
            for i, (t, x, y, yaw, v, r, sl, sr) in enumerate(rows)
        ]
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
        self._anchor_row = int(self.odometry.core.diagnostics()["outputs"])  # the first odometry row in UTM
        self.anchored = True
        self.anchor = {"x_m": x, "y_m": y, "yaw_enu": yaw, "heading_source": src, "t_host": t_host}
        log.info("dead reckoning anchored", extra=self.anchor)

    # ------------------------------------------------------------------------------------------------ tick

    def tick(self, t_host: float) -> list[Output]:
        """Periodic work at ``t_host``: staleness of the wheels and the diagnostics payload."""
        return self._guard(lambda t, _data: self._tick(t), t_host, b"")

    def _tick(self, t_host: float) -> list[Output]:
        for w in self._wheel_list:
            if w.stale:
                continue
            last_arrival = self.stream.wheel(w.index)["last_arrival"]
            ref = last_arrival if last_arrival is not None else self._t_first
            if ref is not None and t_host - ref > STALE_AFTER_S:
                w.stale = True
                w.stale_events += 1
                w.samples_when_stale = self.stream.samples(w.index)
                self._stale_wheels += 1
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
        for w in self._wheel_list:
            s = self.stream.wheel(w.index)
            w.samples.add(s["samples"] - w.samples.total)
            wheels[w.name] = {
                "node": s["node"],
                "samples": s["samples"],
                "sample_rate_hz": w.samples.rate(t_host),
                "speed_rate_hz": w.outputs.rate(t_host),
                "lost_packets": s["lost_packets"],
                "gap_events": s["gap_events"],
                "gaps": s["gaps"],
                "node_resets": s["node_resets"],
                "bias_rad_s": w.last_bias,
                "speed_m_s": w.last_speed,
                "last_sample_age_s": None if s["last_arrival"] is None else t_host - s["last_arrival"],
                "stale": w.stale,
                "stale_events": w.stale_events,
                "clock": s["clock"],
                "status": s["status"],
            }
        fix = self.last_fix or {}
        head = self.last_heading
        out = {
            "t": t_host,
            "t_host": t_host,
            "uptime_s": None if self._t_first is None else t_host - self._t_first,
            "wheels": wheels,
            "decoder": self.stream.decoder_stats,
            "receiver": self.stream.receiver_status,
            "unknown_node_samples": self.stream.unknown_node_samples,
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
        self.next_due: float | None = None  # the last hold_until() (read by the other threads, lock-free)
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
        """Thread body: open the port, read until it fails, reopen with backoff; returns once ``stop`` is set."""
        import serial

        name_os_thread(self.name)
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
                until = self.next_due = self.hold_until()
                if until is not None:
                    pause = max(pause, min(until - now, MAX_HOLD_S))
            if pause > MAX_HOLD_S:
                stop.wait(pause)  # [zenoh] publish_batch_s: up to 0.5 s, so that a stop interrupts it
            elif pause > 0.0:
                self.holds += 1
                self.held_s += pause
                time.sleep(pause)


class RecordingWriter(threading.Thread):
    """Writes raw chunks and outputs to a `recording.Recorder` from its own thread, in the order they were handed
    over (the core's order), so MCAP compression and fsync never delay the serial path.

    Hand-over is a plain list appended to by the data path (no wake-up per item: waking a thread per item costs
    both threads a GIL hand-off); the writer takes the whole list every `POLL_S`.
    """

    POLL_S = 0.25  # 4 wake-ups/s; ~130 items a batch (~1 ms of GIL): a wake-up costs more than an item here
    YIELD_EVERY = 16  # items between GIL releases in a batch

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
        """Queue bytes of ``channel`` read at host time ``t_host`` (s); channel `TICK_CHANNEL` is written as a tick."""
        self._items.append(("raw", channel, t_host, data))

    def output_json(self, key: str, t_host: float, data: bytes) -> None:
        """Queue a payload of ``key`` at host time ``t_host`` (s), already serialised by `dumps_payload`."""
        self._items.append(("output", key, t_host, data))

    def _drain(self) -> None:
        items, self._items = self._items, []  # one atomic swap under the GIL; appends go to the new list
        self.max_batch = max(self.max_batch, len(items))
        rec = self.recorder
        for i, (kind, name, t_host, data) in enumerate(items):
            if i % self.YIELD_EVERY == self.YIELD_EVERY - 1:
                time.sleep(0)  # let a serial thread that waits for the GIL in (a batch holds it for ~1 ms)
            try:
                if kind == "output":
                    rec.output_json(name, t_host, data)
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
        """Thread body: write the queue every `POLL_S` until `close`, then the rest, then close the file."""
        name_os_thread(self.name)
        while not self._done.wait(self.POLL_S):
            self._drain()
        self._drain()
        self.recorder.close()

    def close(self) -> None:
        """Write everything handed over and close the file."""
        self._done.set()
        self.join(timeout=30.0)

    def state(self) -> dict[str, Any]:
        """The recorder's counters plus records written, write errors, items pending and the largest batch."""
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
        self._wheel_reader: SerialReader | None = None
        self.recorder: RecordingWriter | None = None
        self.zout: Any = None
        self.metrics = ProcessMetrics()
        self._t_start = time.time()

    # -------------------------------------------------------------------------------------------- data path

    def _handle(
        self, channel: str, stages: tuple[Callable[[float, bytes], list[Output]], ...], t_host: float, data: bytes
    ) -> None:
        """Record the chunk, run the core's stages on it and publish each stage's outputs as soon as it is done
        (recorded in the same order as ``GatewayCore.on_*`` returns them, so replay compares equal). The last
        stage's outputs are published after the lock is released: the other port's chunk need not wait for
        those puts (the speeds, stage 1 of a wheel chunk, still go out before the fusion's stage 2)."""
        rec = self.recorder
        last = len(stages) - 1
        with self.lock:
            # two reader threads: keep the host times handed to the core (and recorded) non-decreasing; a chunk
            # that waited for the lock, or waited out the wheel window, while the other port's was processed takes
            # that one's time (< 5 ms later: within the GPS receiver's own latency, which the fix times carry)
            t_host = max(t_host, self._t_last)
            self._t_last = t_host
            if rec is not None:
                rec.raw(channel, t_host, data)
            produced = False
            encoded: list[tuple[str, bytes, dict[str, Any]]] = []
            for i, stage in enumerate(stages):
                outputs = stage(t_host, data)  # never raises: GatewayCore counts and logs its own failures
                encoded = []
                for key, payload in outputs:
                    text = dumps_payload(payload)  # one encoding for the recording and Zenoh
                    if rec is not None:
                        rec.output_json(key, t_host, text)
                    if key == "diagnostics":  # Zenoh's has the process part too (not recorded: not replayable)
                        payload = {**payload, **self._process_diagnostics()}  # (read under the lock)
                        text = dumps_payload(payload)
                    encoded.append((key, text, payload))
                if i < last:
                    produced = self._publish(t_host, encoded, produced)
        self._publish(t_host, encoded, produced)

    def _publish(self, t_host: float, encoded: list[tuple[str, bytes, dict[str, Any]]], produced: bool) -> bool:
        """Put a stage's encoded outputs; the chunk's first outputs time the data path. True once produced."""
        for key, text, payload in encoded:
            self.zout.put_json(key, text, payload)
        if encoded and not produced:
            # serial arrival -> first outputs of the chunk published: the daemon's share of the end-to-end latency
            self.data_path_s.append(time.time() - t_host)
        return produced or bool(encoded)

    def _wait_out_wheel_window(self) -> None:
        """Before a GPS chunk or the diagnostics tick (1-3 ms under the core lock), wait until the wheel reader's
        next output has gone out if it is due within `WHEEL_WINDOW_BEFORE_S`: the speeds then do not wait for
        the fusion (measured: 2 ms at the median for the 5 % of speeds that came with a GPS fix). The chunk keeps
        its arrival time; a fix is at most a few ms later."""
        reader = self._wheel_reader
        due = None if reader is None else reader.next_due
        if due is None:
            return
        now = time.time()
        if due - WHEEL_WINDOW_BEFORE_S <= now < due + WHEEL_WINDOW_AFTER_S:
            time.sleep(due + WHEEL_WINDOW_AFTER_S - now)

    def _wheel_stage2(self, t_host: float, _data: bytes) -> list[Output]:
        """`GatewayCore.wheel_stage2`; when it will run the fusion, the CPU is first given up for a moment so that
        Zenoh's transmit thread sends the speeds just put (else they wait for the fusion's work: +0.6 ms)."""
        core = self.core
        assert core is not None
        if core.pose_due():
            time.sleep(STAGE2_YIELD_S)  # (os.sched_yield measured half as good)
        return core.wheel_stage2(t_host)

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

    def _open_recorder(self) -> bool:
        """Start the recorder if asked for; False if it cannot be opened (the daemon runs on without it when
        [record] enabled asked, and stops when a path was given: ``run --record``, ``record --out``)."""
        rc = self.cfg.record
        if self.record_path is None and not rc.enabled:
            return True
        path = self.record_path
        if path is None:
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            path = Path(rc.dir) / f"{self.cfg.vehicle.name}-{stamp}.mcap"
        try:
            self.recorder = RecordingWriter(path, self.record_chunk_s or rc.chunk_s, self.cfg)
        except (ImportError, OSError) as exc:
            log.error("cannot open the recorder" + ("" if self.record_path is not None else ": recording disabled"),
                      extra={"path": str(path), "error": repr(exc)})
            self.recorder = None
            return False
        self.recorder.start()
        log.info("recording", extra={"path": str(path)})
        return True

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
        if not self._open_recorder() and self.record_path is not None:
            self.zout.close()
            return 1
        core = self.core
        ports: list[tuple[str, SerialPortConfig, tuple[Callable[[float, bytes], list[Output]], ...]]] = [
            (WHEEL_CHANNEL, self.cfg.wheels_serial, (core.wheel_stage1, self._wheel_stage2)),
            (GPS_CHANNEL, self.cfg.gps_serial, (core.on_gps_bytes,)),
        ]
        for channel, port, stages in ports:
            if not port.port:
                if channel == WHEEL_CHANNEL:
                    log.warning("no wheel receiver configured ([serial.wheels] port is empty): no wheel speeds or "
                                "odometry will be published")
                continue

            def on_bytes(t_host: float, data: bytes, channel: str = channel, stages: Any = stages) -> None:
                if channel != WHEEL_CHANNEL:
                    self._wait_out_wheel_window()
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
            if channel == WHEEL_CHANNEL:
                self._wheel_reader = self.readers[-1]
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
                self._wait_out_wheel_window()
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
