"""The gateway daemon: the plumbing around `core.GatewayCore` (threads, serial ports, Zenoh, the recorder).

`Daemon` runs one reader thread per serial port (short timeouts, reconnect with backoff when a device disappears),
one lock around the core, the Zenoh output (`zenoh_io.ZenohOutput`), the MCAP recorder in its own writer thread
(`RecordingWriter`), diagnostics, signals (SIGINT/SIGTERM: flush, close, exit 0) and systemd notification
(``READY=1``, ``WATCHDOG=1`` only while the reader threads and the core are alive). It holds no estimation: every
output comes from the core, so a recording replays bit for bit.

Outputs per chunk are published one message per output sample (each 100 Hz speed row is one message); see
docs/zenoh.md for the key space and the payload schemas. With ``[ros2] enabled`` the same outputs also go out as
ROS 2 topics on the same Zenoh session (`ros2.Ros2Output`, docs/ros2.md), with ``[foxglove] listen`` to a live
Foxglove WebSocket server (`foxglove.FoxgloveServer`); both after the JSON puts of a stage, from the payloads the
core produced.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import select
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from . import calibration
from .calibration import Calibration
from .config import GatewayConfig, SerialPortConfig
from .core import GatewayCore, Output
from .diagnostics import ProcessMetrics, name_os_thread
from .messages import RAW_GPS, RAW_TICK, RAW_WHEELS, dumps_payload, json_safe

log = logging.getLogger("inertial_gateway.daemon")

# before the fusion's work in a wheel chunk's stage 2 (20 Hz), the reader sleeps this long: the speeds just put
# leave first (measured: their latency +0.6 ms at the median otherwise; the sleep costs 20 wake-ups/s)
STAGE2_YIELD_S = 0.0002
# GPS chunks and the diagnostics tick wait while a wheel output is due from this long before its hold_until() to
# this long after it (the completing frame arrives 0.5-1 ms after hold_until; the GPS work takes 1-3 ms)
WHEEL_WINDOW_BEFORE_S = 0.003
WHEEL_WINDOW_AFTER_S = 0.0015

WHEEL_PORT = "wheels"  # the ports by their [serial.*] table: reader thread names, diagnostics' "serial" keys
GPS_PORT = "gps"
MAX_HOLD_S = 0.01  # the wheel reader never sleeps longer than this between reads


def _percentiles_ms(values: Iterable[float]) -> dict[str, float] | None:
    """Median, 99th percentile and maximum of durations in seconds, in ms (None when empty)."""
    a = np.fromiter(values, dtype=np.float64)
    if a.size == 0:
        return None
    p50, p99, mx = np.percentile(a, (50, 99, 100)) * 1e3
    return {"p50": float(p50), "p99": float(p99), "max": float(mx), "n": int(a.size)}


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

    def __init__(self, path: Path, chunk_s: float, cfg: GatewayConfig, calibration: Calibration | None = None) -> None:
        super().__init__(name="recorder", daemon=True)
        from .recording import Recorder

        self.path = path
        views = None
        if cfg.foxglove.record:  # Foxglove-schema channels beside the JSON ones, made in this thread
            from .foxglove import RecordingViews

            views = RecordingViews(cfg)
        meta = None if calibration is None else {"calibration_json": json.dumps(calibration.to_json())}
        self.recorder = Recorder(str(path), chunk_s=chunk_s, config=cfg, views=views, metadata=meta)
        self._items: list[tuple[str, str, float, Any]] = []
        self._done = threading.Event()
        self.records = 0
        self.errors = 0
        self.max_batch = 0

    def raw(self, channel: str, t_host: float, data: bytes) -> None:
        """Queue bytes of ``channel`` read at host time ``t_host`` (s); channel `messages.RAW_TICK` is written as a tick."""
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
                elif name == RAW_TICK:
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
        self.ros2: Any = None  # ros2.Ros2Output with [ros2] enabled
        self.fox: Any = None  # foxglove.FoxgloveServer with [foxglove] listen
        self.metrics = ProcessMetrics()
        self.calibration_prior: Calibration | None = None
        self._calibration_file_usable = True
        self._next_calibration_save = time.monotonic()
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
        ros2, fox = self.ros2, self.fox
        if ros2 is not None or fox is not None:  # after the JSON puts: the same payloads, never delaying those
            for key, text, payload in encoded:
                if ros2 is not None:
                    ros2.put(key, payload)
                if fox is not None:
                    fox.put(key, text, payload)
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
            self.recorder = RecordingWriter(path, self.record_chunk_s or rc.chunk_s, self.cfg,
                                            calibration=self.calibration_prior)
        except (ImportError, OSError) as exc:
            log.error("cannot open the recorder" + ("" if self.record_path is not None else ": recording disabled"),
                      extra={"path": str(path), "error": repr(exc)})
            self.recorder = None
            return False
        self.recorder.start()
        log.info("recording", extra={"path": str(path)})
        return True

    def _open_viewers(self) -> None:
        """The ROS 2 output ([ros2] enabled) on the daemon's Zenoh session and the Foxglove server ([foxglove]
        listen); either failing is logged and the daemon runs on without it."""
        if self.cfg.ros2.enabled:
            try:
                from .ros2 import Ros2Output

                self.ros2 = Ros2Output(self.cfg, self.zout.session)
                log.info("ROS 2 output", extra={"node": self.ros2.node_token_key,
                                                "topics": [ep.key for ep in self.ros2.endpoints.values()]})
            except Exception as exc:  # noqa: BLE001 - ImportError (rosbags), a Zenoh error: run on without it
                log.error("cannot start the ROS 2 output", extra={"error": repr(exc)})
                self.ros2 = None
        if self.cfg.foxglove.listen:
            try:
                from .foxglove import FoxgloveServer

                self.fox = FoxgloveServer(self.cfg)
                log.info("Foxglove server", extra={"address": self.fox.address})
            except Exception as exc:  # noqa: BLE001 - ImportError (foxglove-sdk), the port taken: run on without it
                log.error("cannot start the Foxglove server", extra={"listen": self.cfg.foxglove.listen,
                                                                      "error": repr(exc)})
                self.fox = None

    def _close_outputs(self) -> None:
        """Close the Foxglove server, the ROS 2 output (its tokens leave the graph), then the Zenoh output."""
        for name in ("fox", "ros2"):
            out = getattr(self, name)
            setattr(self, name, None)
            if out is not None:
                try:
                    out.close()
                except Exception as exc:  # noqa: BLE001 - shutting down: log and go on
                    log.warning("closing an output failed", extra={"output": name, "error": repr(exc)})
        if self.zout is not None:
            self.zout.close()

    def run(self) -> int:
        """Run until stopped; returns the exit code (0 after SIGINT/SIGTERM, 1 if start-up failed)."""
        import sdnotify
        import zenoh

        from .zenoh_io import ZenohOutput

        notifier = sdnotify.SystemdNotifier()
        self.calibration_prior = self._load_calibration()
        try:
            self.core = GatewayCore(self.cfg, self.calibration_prior)
        except Exception:
            log.exception("cannot build the pipeline")
            return 1
        try:
            self.zout = ZenohOutput(self.cfg.zenoh, self.prefix)
        except zenoh.ZError as exc:
            log.error("cannot open the Zenoh session", extra={"error": str(exc)})
            return 1
        self._open_viewers()
        if not self._open_recorder() and self.record_path is not None:
            self._close_outputs()
            return 1
        core = self.core
        ports: list[tuple[str, str, SerialPortConfig, tuple[Callable[[float, bytes], list[Output]], ...]]] = [
            (WHEEL_PORT, RAW_WHEELS, self.cfg.wheels_serial, (core.wheel_stage1, self._wheel_stage2)),
            (GPS_PORT, RAW_GPS, self.cfg.gps_serial, (core.on_gps_bytes,)),
        ]
        for name, channel, port, stages in ports:
            if not port.port:
                if name == WHEEL_PORT:
                    log.warning("no wheel receiver configured ([serial.wheels] port is empty): no wheel speeds or "
                                "odometry will be published")
                continue

            def on_bytes(t_host: float, data: bytes, channel: str = channel, stages: Any = stages) -> None:
                if channel != RAW_WHEELS:
                    self._wait_out_wheel_window()
                self._handle(channel, stages, t_host, data)

            # with [zenoh] publish_batch_s, outputs wait anyway: reading at half that period costs nothing more
            pause = 0.5 * self.cfg.zenoh.publish_batch_s if name == WHEEL_PORT else 0.0
            self.readers.append(
                SerialReader(
                    name,
                    port,
                    on_bytes,
                    self.stop,
                    min_read_interval_s=pause,
                    hold_until=core.hold_until if name == WHEEL_PORT else None,
                )
            )
            if name == WHEEL_PORT:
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
                self._handle(RAW_TICK, (lambda t, _d: core.tick(t),), time.time(), b"")
                if all(r.is_alive() and time.monotonic() - r.heartbeat < 5.0 for r in self.readers):
                    notifier.notify("WATCHDOG=1")
                notifier.notify(f"STATUS={self._status_line()}")
                if time.monotonic() >= self._next_calibration_save:
                    self._save_calibration()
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

    def _load_calibration(self) -> Calibration | None:
        """The ``[calibration] file`` for this vehicle, or None (no file configured, none yet, or one that cannot
        be used: logged, and then not overwritten)."""
        path = self.cfg.calibration.file
        if not path:
            return None
        cal, warning = calibration.load(path, self.cfg.vehicle)
        if warning:
            log.warning(warning + " (starting from the configured values; the file is left as it is)")
            self._calibration_file_usable = False
            return None
        if cal.estimates:
            log.info("calibration loaded", extra={"path": path, "estimates": {k: e.to_json() for k, e in
                                                                               cal.estimates.items()}})
        return cal

    def _save_calibration(self) -> None:
        """Save the core's calibration atomically (`calibration.save`); a failure is logged, never fatal."""
        self._next_calibration_save = time.monotonic() + self.cfg.calibration.save_period_s
        path = self.cfg.calibration.file
        if not path or self.core is None or not self._calibration_file_usable:
            return
        with self.lock:
            cal = self.core.calibration_now()
        if not cal.estimates:
            return
        try:
            calibration.save(path, cal)
        except OSError as exc:
            log.error("cannot save the calibration", extra={"path": path, "error": str(exc)})

    def _shutdown(self) -> None:
        self.stop.set()
        for r in self.readers:
            r.join(timeout=2.0 + r.port.timeout_s)
        self._save_calibration()
        with self.lock:  # no chunk in flight any more
            if self.recorder is not None:
                self.recorder.close()
                log.info("recording closed", extra=self.recorder.state())
            self._close_outputs()
        log.info("gateway stopped")
