"""Replay: a recording fed back through `core.GatewayCore` at its recorded host times, its outputs compared with
the recorded ones (canonical JSON equality) and optionally published."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

from ..config import GatewayConfig
from ..messages import RAW_GPS, RAW_TICK, RAW_WHEELS
from .mcap import RecordingReader, canonical, read_metadata

DEFAULT_IGNORE = ("diagnostics:pose.fusion.update_ms", "diagnostics:pose.fusion.init_update_ms")


def _without(payload: Any, paths: list[list[str]]) -> Any:
    """A copy of ``payload`` without the dotted ``paths`` (each a list of keys)."""
    if not paths or not isinstance(payload, dict):
        return payload
    out = dict(payload)
    for path in paths:
        node: Any = out
        for name in path[:-1]:
            child = node.get(name) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                node = None
                break
            child = dict(child)
            node[name] = child
            node = child
        if isinstance(node, dict):
            node.pop(path[-1], None)
    return out


def _parse_ignore(specs: tuple[str, ...] | list[str]) -> dict[str, list[list[str]]]:
    out: dict[str, list[list[str]]] = defaultdict(list)
    for spec in specs:
        key, _, path = spec.partition(":")
        if path:
            out[key].append(path.split("."))
    return out



@dataclasses.dataclass
class ReplayReport:
    """What a replay did; ``mismatches`` lists the first differing outputs (key, index, recorded, produced)."""

    inputs: dict[str, int] = dataclasses.field(default_factory=dict)
    produced: dict[str, int] = dataclasses.field(default_factory=dict)
    recorded: dict[str, int] = dataclasses.field(default_factory=dict)
    compared: int = 0
    equal: int = 0
    mismatch_count: int = 0
    mismatches: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    missing: dict[str, int] = dataclasses.field(default_factory=dict)  # recorded but not produced
    extra: dict[str, int] = dataclasses.field(default_factory=dict)  # produced but not recorded
    new_keys: list[str] = dataclasses.field(default_factory=list)  # produced, never recorded: a newer gateway's
    complete: bool = True
    read_error: str | None = None
    wall_s: float = 0.0
    span_s: float = 0.0
    ignored: list[str] = dataclasses.field(default_factory=list)  # paths left out of the comparison

    @property
    def ok(self) -> bool:
        """No mismatch and nothing recorded missing; extras are tolerated only for a truncated recording, and for
        keys the recording never had (`new_keys`: outputs this version adds, e.g. ``calibration``)."""
        return (
            self.mismatch_count == 0
            and not any(self.missing.values())
            and (not self.complete or not any(v for k, v in self.extra.items() if k not in self.new_keys))
        )


def replay(
    rec_path: str | os.PathLike[str],
    cfg: GatewayConfig | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    check: bool = False,
    publish: Callable[[str, dict[str, Any]], None] | None = None,
    max_mismatches: int = 20,
    core_factory: Callable[[GatewayConfig], Any] | None = None,
    ignore: tuple[str, ...] | list[str] = DEFAULT_IGNORE,
) -> ReplayReport:
    """Feed a recording through ``GatewayCore`` (raw/wheels -> on_wheel_bytes, raw/gps -> on_gps_bytes, raw/tick ->
    tick, all at their recorded host times and in file order).

    With ``check`` the produced outputs are compared key by key, in order, with the recorded ones (canonical JSON
    equality), leaving out the ``ignore`` paths (``"key:dotted.path"``; by default the wall-clock timings of
    `DEFAULT_IGNORE`). ``publish(key, payload)`` is called for every produced output. ``realtime`` paces the inputs by
    their recorded host times (divided by ``speed``).
    """
    reader = RecordingReader(rec_path)
    read_metadata(rec_path, into=reader)
    if cfg is None:
        cfg = reader.config() or GatewayConfig()
    if core_factory is None:
        from ..core import GatewayCore

        prior = reader.calibration()

        def core_factory(c: GatewayConfig) -> Any:
            return GatewayCore(c, prior)

    core = core_factory(cfg)
    report = ReplayReport(ignored=list(ignore))
    skip = _parse_ignore(ignore)
    produced: dict[str, list[str]] = defaultdict(list)
    recorded: dict[str, list[str]] = defaultdict(list)
    inputs: dict[str, int] = defaultdict(int)
    wall0 = time.monotonic()
    t0: float | None = None
    t_end: float | None = None

    def take(outs: list[tuple[str, dict[str, Any]]]) -> None:
        for key, payload in outs:
            if check:
                produced[key].append(canonical(_without(payload, skip.get(key, []))))
            else:
                report.produced[key] = report.produced.get(key, 0) + 1
            if publish is not None:
                publish(key, payload)

    for rec in reader:
        if t0 is None:
            t0 = rec.t_host
        t_end = rec.t_host
        if rec.kind == "output":
            if check:
                recorded[rec.channel].append(canonical(_without(rec.data, skip.get(rec.channel, []))))
            continue
        if realtime:
            wait = (rec.t_host - t0) / speed - (time.monotonic() - wall0)
            if wait > 0:
                time.sleep(wait)
        inputs[rec.channel] += 1
        if rec.channel == RAW_WHEELS:
            take(core.on_wheel_bytes(rec.t_host, rec.data))
        elif rec.channel == RAW_GPS:
            take(core.on_gps_bytes(rec.t_host, rec.data))
        elif rec.channel == RAW_TICK:
            take(core.tick(rec.t_host))
    report.inputs = dict(inputs)
    report.complete = reader.complete
    report.read_error = reader.error
    report.wall_s = time.monotonic() - wall0
    report.span_s = (t_end - t0) if t0 is not None and t_end is not None else 0.0
    if check:
        for key in sorted(set(produced) | set(recorded)):
            p, r = produced.get(key, []), recorded.get(key, [])
            report.produced[key], report.recorded[key] = len(p), len(r)
            n = min(len(p), len(r))
            for i in range(n):
                report.compared += 1
                if p[i] == r[i]:
                    report.equal += 1
                    continue
                report.mismatch_count += 1
                if len(report.mismatches) < max_mismatches:
                    report.mismatches.append(
                        {"key": key, "index": i, "recorded": json.loads(r[i]), "produced": json.loads(p[i])}
                    )
            report.missing[key] = len(r) - n
            report.extra[key] = len(p) - n
            if not r and p:
                report.new_keys.append(key)
    return report
