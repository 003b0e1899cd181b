"""The gateway's computation, `GatewayCore`: a pure function of its inputs, shared by the daemon and replay.

Inputs are ``(t_host, bytes)`` chunks from the wheel receiver and the GPS/INS port, and ``tick(t_host)`` calls; the
core never reads a clock. Each call returns the ``(key suffix, payload)`` pairs to publish (`messages`). The live
daemon (`daemon.Daemon`) calls it with ``time.time()`` at chunk arrival; ``inertial-gateway replay``
(`recording.replay`) calls it with the recorded host times, so a recording replays bit for bit.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from . import calibration as calib
from .config import WHEEL_NAMES, GatewayConfig
from .diagnostics import RateMeter
from .messages import finite_float, json_safe
from .timesync import ClockSync

log = logging.getLogger("inertial_gateway.core")

Output = tuple[str, dict[str, Any]]

STALE_AFTER_S = 0.25  # a wheel without samples for this long is reported stale (radio silence)
ANCHOR_HEADING_WAIT_S = 2.0  # after the first fix, wait this long for a heading before anchoring with yaw 0
FUSION_TIMING_KEYS = ("update_ms", "init_update_ms")  # wall-clock parts of fusion.diagnostics()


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
    and status bookkeeping, and `pipeline.OdometryEstimator` (bias initialisation, KF or RLS per wheel, wheel
    speed, dead reckoning eq. 16) fed on every chunk; the dead-reckoning batches go to `fusion.OnlineFusion`.
    GPS bytes go through `gnss.GnssParser`; fixes are projected to UTM (zone chosen at the first fix) and fused.
    Each method returns the outputs to publish.
    """

    def __init__(self, cfg: GatewayConfig, calibration: calib.Calibration | None = None) -> None:
        """``calibration``: what the calibration file held at start (`calibration.load`; the daemon reads the file,
        replay takes it from the recording); its estimates below the thresholds of ``cfg.calibration`` are applied
        to the vehicle, the rest of this run's estimation starts from it (`calibration_now`)."""
        # imported here so that `check-config` does not load GTSAM
        from . import fusion, gnss, pipeline, speedcore

        self.cfg = cfg
        self.calibration_prior = calibration or calib.Calibration.for_vehicle(cfg.vehicle)
        self.vehicle, self.calibration_applied = calib.apply(cfg.vehicle, self.calibration_prior, cfg.calibration)
        self.compass_offset_rad = calib.compass_offset_applied(self.calibration_prior, cfg.calibration)
        self.speed_scale = calib.SpeedScale()  # eq. C1 over this run, relative to the radii in use
        self._radius_scale_start = (self.calibration_prior.estimates["radius_scale"].value
                                    if "radius_scale" in self.calibration_applied else 1.0)
        self._radius_scale_in_use = self._radius_scale_start  # times the configured radii (file, then this run)
        self._radius_applied: calib.Estimate | None = None
        self.compass_cal = calib.CompassOffset()  # eq. C4 over this run
        self._course_from: tuple[float, float, float | None] | None = None  # the fix (and DR yaw) of the next course
        self._dr_yaw: float | None = None  # the latest odometry yaw, unwrapped
        self._distance_m = 0.0  # driven this run (the odometry's wheel distances)
        self._recent_speeds: deque[tuple[float, float | None, float | None]] = deque(maxlen=400)  # t, v_l, v_r
        self._speed_fixes: deque[tuple[float, float]] = deque(maxlen=50)  # Doppler speeds waiting for the wheels
        self._gnss = gnss
        self.gps_parser = gnss.GnssParser(cfg.gps_serial.format if cfg.gps_serial.format != "frames" else "nmea")
        self.utm = gnss.UtmProjector()
        # the in-plane yaw-rate offset (calibration eq. C7) is fitted offline over whole drives; the file brings it
        self.odometry = pipeline.OdometryEstimator(
            self.vehicle, cfg.filter, yaw_source=cfg.odometry.yaw_source,
            inplane_offset_rad_s=calib.yaw_rate_offset_applied(self.calibration_prior),
        )
        # the whole wheel path per chunk; it feeds the pipeline's core, which self.odometry keeps anchoring
        # (set_origin) and reporting (diagnostics)
        self.stream = speedcore.WheelStream(
            self.odometry.core, cfg.vehicle.left.node, cfg.vehicle.right.node, cfg.zenoh.publish_batch_s
        )
        self.fusion = fusion.OnlineFusion(cfg.fusion, self.vehicle.track_width_m)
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
        recent = self._recent_speeds
        for t, _omega, _bias, speed, _lost in rows:  # (t, v_left, v_right): both wheels share the output grid
            if recent and recent[-1][0] == t:
                prev = recent[-1]
                recent[-1] = (t, speed, prev[2]) if w.index == 0 else (t, prev[1], speed)
            else:
                recent.append((t, speed, None) if w.index == 0 else (t, None, speed))
        if self._speed_fixes:
            self._drain_speed_fixes()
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
        last = rows[-1]
        if last[6] is not None and last[7] is not None:
            self._distance_m = 0.5 * (abs(last[6]) + abs(last[7]))
        if last[3] is not None:
            prev = self._dr_yaw
            self._dr_yaw = last[3] if prev is None else prev + float(self._gnss.wrap_angle(last[3] - prev))
        return out

    def _pose_output(self, t_host: float, pose: Any, source: str) -> Output:
        self.pose_rate.add()
        return self._out(
            "pose",
            {
                "t": finite_float(pose.t),
                "t_host": t_host,
                "x_m": finite_float(pose.x_m),
                "y_m": finite_float(pose.y_m),
                "yaw_enu": finite_float(pose.yaw_enu),
                "sigma_x_m": finite_float(pose.sigma_x_m),
                "sigma_y_m": finite_float(pose.sigma_y_m),
                "sigma_yaw_rad": finite_float(pose.sigma_yaw_rad),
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
                {"t": t, "t_host": t_host, "t_utc_s": finite_float(h.t_utc_s), "yaw_enu": finite_float(h.yaw_enu), "source": h.source},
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
            "t_utc_s": finite_float(fix.t_utc_s),
            "lat_deg": finite_float(fix.lat_deg),
            "lon_deg": finite_float(fix.lon_deg),
            "alt_m": finite_float(fix.alt_m),
            "fix_quality": int(fix.fix_quality),
            "num_sv": fix.num_sv,
            "hdop": finite_float(fix.hdop),
            "speed_m_s": finite_float(fix.speed_m_s),
            "course_deg": finite_float(fix.course_deg),
            "east_m": finite_float(east),
            "north_m": finite_float(north),
            "zone": self.utm.zone,
            "north": self.utm.north if self.utm.zone is not None else None,
            "source": fix.source,
        }
        self.last_fix = payload
        self.gps_rate.add()
        outputs = [self._out("gps", payload)]
        if east is None or north is None or not fix.usable:  # quality 6/7/8, RMC E/M/S: published, not fused
            return outputs
        self.last_fix_t = t
        if self.first_fix_t is None:
            self.first_fix_t = t_host
        if fix.hdop is not None and fix.hdop > self.cfg.fusion.max_hdop:
            return outputs  # published, but not fused (fusion would reject it too; saves the update)
        self._calibrate(t, east, north, fix.speed_m_s)
        self._flush_odometry()
        fused = self.fusion.add_gps(t, east, north, fix.hdop, int(fix.fix_quality))
        if fused is not None:
            self.fixes_fused += 1
            outputs.append(self._pose_output(t_host, fused, "gps"))
        self._maybe_anchor(t_host)
        return outputs

    def _calibrate(self, t: float, east: float, north: float, speed_m_s: float | None) -> None:
        """Feed this run's calibration with a fix: Doppler speed against the wheels (eq. C1), and the course over
        ground from the previous fix `calibration.COURSE_STEP_M` or more away against the compass (eq. C4)."""
        if speed_m_s is not None:  # the wheels' speed at t usually completes a few ms later
            self._speed_fixes.append((t, float(speed_m_s)))
            self._drain_speed_fixes()
        yaw_dr = self._dr_yaw  # the latest dead-reckoning yaw (unwrapped): the chord of a turn lags the heading
        if self._course_from is None:
            self._course_from = (east, north, yaw_dr)
            return
        e0, n0, yaw0 = self._course_from
        if math.hypot(east - e0, north - n0) >= calib.COURSE_STEP_M:
            straight = yaw_dr is None or yaw0 is None or abs(yaw_dr - yaw0) < math.radians(3.0)
            if self.last_heading is not None and straight:
                self.compass_cal.add(t, self.last_heading[1], math.atan2(north - n0, east - e0))
            self._course_from = (east, north, yaw_dr)

    def _drain_speed_fixes(self) -> None:
        """Eq. C1 for each waiting Doppler speed that the wheels' published speeds now cover (older ones than
        the kept speeds are dropped)."""
        pending = self._speed_fixes
        rows = [(ti, vl, vr) for ti, vl, vr in self._recent_speeds if vl is not None and vr is not None]
        while pending:
            t, v_gps = pending[0]
            if len(rows) < 2 or t > rows[-1][0]:
                return
            pending.popleft()
            if t >= rows[0][0]:
                a = np.asarray(rows, dtype=np.float64)
                v = float(0.5 * (np.interp(t, a[:, 0], a[:, 1]) + np.interp(t, a[:, 0], a[:, 2])))
                if self.speed_scale.add(v, v_gps, t):
                    self._maybe_apply_radius()

    def _maybe_apply_radius(self) -> None:
        """Eq. C6 online: once this run's radius scale is known to the configured sigma and differs from 1 by more
        than 3 sigma, both wheels' radii take it from their next samples on (the distance so far is kept), and the
        estimation starts again for what is left; the estimate behind it is kept (`calibration_now`)."""
        e = self.speed_scale.estimate()
        if e is None or e.sigma > self.cfg.calibration.radius_sigma_max or abs(e.value - 1.0) <= 3.0 * e.sigma:
            return
        self._radius_scale_in_use *= e.value
        self._radius_applied = calib.Estimate(self._radius_scale_in_use, e.sigma * self._radius_scale_in_use, e.n,
                                              e.source)
        v = self.vehicle
        self.odometry.core.set_radii(v.left.effective_radius_m * self._radius_scale_in_use / self._radius_scale_start,
                                     v.right.effective_radius_m * self._radius_scale_in_use / self._radius_scale_start)
        self.speed_scale = calib.SpeedScale()
        if "radius_scale" not in self.calibration_applied:
            self.calibration_applied.append("radius_scale")
        log.info("radius scale applied", extra={"radius_scale": self._radius_scale_in_use, "sigma": e.sigma})

    def calibration_now(self) -> calib.Calibration:
        """The calibration file's estimates with this run's merged in (eq. C5): what the daemon saves."""
        found: dict[str, calib.Estimate] = {}
        s = self.speed_scale.estimate()  # relative to the radius in use now
        applied = self._radius_applied  # what this run applied, if it did
        if s is not None:
            sigma = s.sigma if applied is None else min(s.sigma, applied.sigma / applied.value)
            found["radius_scale"] = calib.Estimate(s.value * self._radius_scale_in_use, sigma * self._radius_scale_in_use,
                                                   s.n + (0 if applied is None else applied.n), s.source)
        elif applied is not None:
            found["radius_scale"] = applied
        c = self.compass_cal.estimate()
        if c is not None:
            found["compass_offset_deg"] = c
        return calib.merged(self.calibration_prior, found, self._distance_m) if found else self.calibration_prior

    def _calibration_output(self, t_host: float) -> Output:
        cal = self.calibration_now()
        payload: dict[str, Any] = {"t": t_host, "t_host": t_host}
        for name in calib.ESTIMATES:
            e = cal.estimates.get(name)
            payload[name] = None if e is None else finite_float(e.value)
            payload[f"{name}_sigma"] = None if e is None else finite_float(e.sigma)
        payload["applied"] = ",".join(self.calibration_applied)
        payload["distance_m"] = cal.distance_m
        return self._out("calibration", payload)

    def _maybe_anchor(self, t_host: float) -> None:
        """Anchor dead reckoning in UTM once: at the first fix and the first heading (or yaw 0 when no heading
        came within `ANCHOR_HEADING_WAIT_S` of the first fix)."""
        fix = self.last_fix
        if self.anchored or fix is None or fix.get("east_m") is None:
            return
        if fix["fix_quality"] in self._gnss.NOT_MEASURED_QUALITIES:  # an estimated, manual or simulated position
            return
        if self.last_heading is not None:
            yaw, src = self.last_heading[1], self.last_heading[2]
            if self.compass_offset_rad is not None:  # the calibrated compass offset (eq. C6)
                yaw, src = float(self._gnss.wrap_angle(yaw - self.compass_offset_rad)), f"{src} less the compass offset"
        elif self.first_fix_t is not None and t_host - self.first_fix_t >= ANCHOR_HEADING_WAIT_S:
            yaw, src = 0.0, "none"
        else:
            return
        x, y = float(fix["east_m"]), float(fix["north_m"])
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
        return [self._calibration_output(t_host), self._out("diagnostics", self.diagnostics(t_host))]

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
            "calibration": {  # the full estimates are on the calibration key
                "applied": list(self.calibration_applied),
                "speed_epochs": self.speed_scale.n,
                "speed_outliers": self.speed_scale.outliers,
                "compass_pairs": self.compass_cal.n,
            },
            "core_errors": self.core_errors,
        }
        return json_safe(out)  # type: ignore[no-any-return]
