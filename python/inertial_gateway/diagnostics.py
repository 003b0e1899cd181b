"""Diagnostics helpers of the daemon: rate meters on the host clock, process metrics, structured logging.

`RateMeter` is pure (it is given the host times), so the core's diagnostics replay bit for bit. `ProcessMetrics`
reads the operating system (CPU, memory) and is only used by the daemon's plumbing, never inside `GatewayCore`.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from typing import Any

import psutil

from .messages import json_safe


class RateMeter:
    """Counts events and reports their rate over the interval between two `rate` calls (host seconds)."""

    def __init__(self) -> None:
        self.total = 0
        self._count = 0
        self._t_last: float | None = None

    def add(self, n: int = 1) -> None:
        """Count n events."""
        self.total += n
        self._count += n

    def rate(self, t_host: float) -> float | None:
        """Events per second since the previous call (None on the first call), then restart the interval."""
        t_last, self._t_last = self._t_last, t_host
        count, self._count = self._count, 0
        if t_last is None or t_host <= t_last:
            return None
        return count / (t_host - t_last)


def name_os_thread(name: str) -> None:
    """Give the calling thread ``name`` at the OS level (Linux: at most 15 bytes), so that ``top -H``, ``ps -L``
    and /proc/<pid>/task/*/comm tell the daemon's threads apart (Python 3.11 names only its own objects)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


class ProcessMetrics:
    """CPU (percent of one core, averaged since the previous call), resident memory and thread count."""

    def __init__(self) -> None:
        self._proc = psutil.Process(os.getpid())
        self._t0 = time.monotonic()
        self._cpu0 = self._cpu_s()

    def _cpu_s(self) -> float:
        t = self._proc.cpu_times()
        return float(t.user + t.system)

    def sample(self) -> dict[str, Any]:
        """Metrics since the previous call."""
        now, cpu = time.monotonic(), self._cpu_s()
        dt = now - self._t0
        pct = 100.0 * (cpu - self._cpu0) / dt if dt > 0 else None
        self._t0, self._cpu0 = now, cpu
        mem = self._proc.memory_info()
        return {
            "cpu_percent": pct,
            "cpu_total_s": cpu,
            "rss_mb": mem.rss / 1e6,
            "threads": self._proc.num_threads(),
            "pid": self._proc.pid,
        }


# --------------------------------------------------------------------------------------------- logging

_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ``t`` (UTC POSIX s), ``level``, ``logger``, ``msg`` and every ``extra`` field."""

    def format(self, record: logging.LogRecord) -> str:
        """The record as one JSON line (an exception's traceback under ``exc``)."""
        out: dict[str, Any] = {
            "t": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _RESERVED and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(json_safe(out), default=str)


class TextFormatter(logging.Formatter):
    """Human-readable lines with the ``extra`` fields appended as key=value."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        """The standard line followed by the record's ``extra`` fields as ``key=value``."""
        base = super().format(record)
        extra = [f"{k}={v}" for k, v in vars(record).items() if k not in _RESERVED and not k.startswith("_")]
        return base + (" " + " ".join(extra) if extra else "")


def setup_logging(level: str = "info", fmt: str = "auto") -> None:
    """Configure the root logger on stderr: ``fmt`` is "json", "text" or "auto" (JSON unless stderr is a TTY,
    which is what journald wants under systemd)."""
    if fmt == "auto":
        fmt = "text" if sys.stderr.isatty() else "json"
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper()))
