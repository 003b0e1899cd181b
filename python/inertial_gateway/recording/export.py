"""Export: a recording written as a drive in the interchange layout (imu.csv, gps.csv, heading.csv, vehicle.toml),
with the daemon's decoder (`speedcore.FrameDecoder`), clock mapping (`timesync`) and GNSS parser (`gnss.GnssParser`);
or its outputs as a ROS 2 bag (`export_ros2_bag`)."""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

from ..config import VehicleConfig
from ..messages import RAW_GPS, RAW_WHEELS
from .mcap import RecordingReader, read_metadata


def _fmt(v: float | None, spec: str) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def export_drive(
    rec_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    vehicle: VehicleConfig | None = None,
    gps_format: str | None = None,
) -> dict[str, Any]:
    """Write a recording as a drive (interchange layout): imu.csv, gps.csv, heading.csv, vehicle.toml.

    Wheel bytes go through `speedcore.FrameDecoder`; each node's clock is mapped onto the host clock with a
    `timesync.MonotonicMapper` fed one (arrival t_host, newest sample time) pair per read, as the daemon does. GPS
    bytes go through `gnss.GnssParser`; fixes and headings that carry UTC time are mapped onto the host clock the
    same way (a `ClockSync` of UTC against arrival), others get their arrival time. ``vehicle`` defaults to the
    recorded configuration's. Returns a summary (counts, decoder and parser stats).
    """
    import numpy as np

    from .. import speedcore
    from ..gnss import GnssFix, GnssParser
    from ..interchange import write_vehicle
    from ..timesync import ClockSync, MonotonicMapper

    reader = RecordingReader(rec_path)
    read_metadata(rec_path, into=reader)
    cfg = reader.config()
    if vehicle is None:
        vehicle = cfg.vehicle if cfg is not None else VehicleConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    node_wheel = {vehicle.left.node: "left", vehicle.right.node: "right"}
    decoder = speedcore.FrameDecoder()
    mappers: dict[int, MonotonicMapper] = {}
    last_us: dict[int, int] = {}
    parser: GnssParser | None = None
    # the daemon's GPS clock (GatewayCore.gps_clock and _gps_time): UTC mapped through the lower envelope of
    # arrival - UTC, never later than the arrival
    gps_sync = ClockSync(bin_s=2.0, window_s=60.0, reset_threshold_s=1.0)
    counts: dict[str, int] = defaultdict(int)
    last_t = {"gps": -math.inf, "heading": -math.inf}
    t_first: float | None = None
    t_last: float | None = None
    with (
        open(out / "imu.csv", "w", encoding="ascii", newline="\n") as imu,
        open(out / "gps.csv", "w", encoding="ascii", newline="\n") as gps,
        open(out / "heading.csv", "w", encoding="ascii", newline="\n") as hdg,
    ):
        imu.write("t,wheel,gx,gy,gz,ax,ay,az\n")
        gps.write("t,lat,lon,alt,fix,hdop\n")
        hdg.write("t,yaw\n")
        for rec in reader:
            if rec.kind != "raw":
                continue
            t_host = rec.t_host
            t_first = t_host if t_first is None else t_first
            t_last = t_host
            if rec.channel == RAW_WHEELS:
                cols = decoder.feed(rec.data)
                node = np.asarray(cols["node"])
                if node.size == 0:
                    continue
                t_node = np.asarray(cols["t_node_s"], dtype=np.float64)
                gyro = np.asarray(cols["gyro_rad_s"], dtype=np.float64).reshape(-1, 3)
                accel = np.asarray(cols["accel_m_s2"], dtype=np.float64).reshape(-1, 3)
                t_us = np.zeros(node.size, dtype=np.int64)  # integer microseconds, as written
                for n in np.unique(node):
                    mask = node == n
                    mapper = mappers.setdefault(int(n), MonotonicMapper(ClockSync()))
                    mapper.update(t_host, float(t_node[mask].max()))
                    us = np.rint(mapper.map_array(t_node[mask]) * 1e6).astype(np.int64)
                    # the mapper keeps times increasing by >= 1 us, but rounding to the 6 decimals written could
                    # still merge two: keep the written times strictly increasing per wheel (moves <= 1 us)
                    steps = np.arange(us.size, dtype=np.int64)
                    floor = last_us.get(int(n), np.iinfo(np.int64).min // 2) + 1
                    us = np.maximum(us, np.maximum.accumulate(np.maximum(us - steps, floor)) + steps)
                    last_us[int(n)] = int(us[-1])
                    t_us[mask] = us
                rows = []
                for i in range(node.size):
                    wheel = node_wheel.get(int(node[i]))
                    if wheel is None:
                        counts["samples_other_nodes"] += 1
                        continue
                    g, a = gyro[i], accel[i]
                    acc = f"{a[0]:.4f},{a[1]:.4f},{a[2]:.4f}" if np.isfinite(a).all() else ",,"
                    sec, frac = divmod(int(t_us[i]), 1_000_000)
                    rows.append(f"{sec}.{frac:06d},{wheel},{g[0]:.6f},{g[1]:.6f},{g[2]:.6f},{acc}\n")
                    counts[f"samples_{wheel}"] += 1
                imu.writelines(rows)
            elif rec.channel == RAW_GPS:
                if parser is None:
                    fmt = gps_format or reader.channels.get(RAW_GPS, {}).get("format")
                    fmt = fmt or (cfg.gps_serial.format if cfg is not None else "nmea")
                    parser = GnssParser(fmt if fmt in ("nmea", "vectornav") else "nmea")
                for item in parser.feed(rec.data, t_host=t_host):
                    t_utc = item.t_utc_s
                    if t_utc is not None and math.isfinite(t_utc):
                        gps_sync.update(t_host, t_utc)
                        t = min(gps_sync.map(t_utc), t_host)
                    else:
                        t = t_host
                    if isinstance(item, GnssFix):
                        if item.lat_deg is None or item.lon_deg is None:
                            counts["fixes_without_position"] += 1
                            continue
                        if round(t, 3) <= last_t["gps"]:  # the drive layout wants increasing times
                            counts["fixes_not_increasing"] += 1
                            continue
                        last_t["gps"] = round(t, 3)
                        gps.write(
                            f"{t:.3f},{item.lat_deg:.9f},{item.lon_deg:.9f},{_fmt(item.alt_m, '.2f')},"
                            f"{item.fix_quality},{_fmt(item.hdop, '.1f')}\n"
                        )
                        counts["fixes"] += 1
                    else:
                        if round(t, 6) <= last_t["heading"]:
                            counts["headings_not_increasing"] += 1
                            continue
                        last_t["heading"] = round(t, 6)
                        hdg.write(f"{t:.6f},{item.yaw_enu:.6f}\n")
                        counts["headings"] += 1
    write_vehicle(out / "vehicle.toml", vehicle)
    return {
        "recording": str(rec_path),
        "out": str(out),
        "complete": reader.complete,
        "read_error": reader.error,
        "t_first": t_first,
        "t_last": t_last,
        "counts": dict(counts),
        "decoder": dict(decoder.stats),
        "gnss": parser.stats if parser is not None else {},
        "clock_resets": {str(n): m.sync.resets for n, m in mappers.items()},
    }


def export_ros2_bag(rec_path: str | os.PathLike[str], out_path: str | os.PathLike[str], mapper: Any) -> dict[str, Any]:
    """Write a recording's outputs as a ROS 2 bag (rosbag2, MCAP storage: profile ``ros2``, schemas ``ros2msg``,
    CDR messages) that ``ros2 bag play`` and Foxglove read.

    ``mapper`` turns outputs into ROS messages: ``ros2.Ros2Mapper`` (the live ROS 2 output's, so the bag holds
    what the daemon publishes: /odom, /odometry/filtered, /gps/fix, the wheel twists, /tf and /tf_static);
    it is passed in by the command (the recording layer does not import the runtime). Each message is logged at
    the host time of its output in the recording; its header stamp is the sample time. ``out_path`` ending in
    ``.mcap`` is one MCAP file (what `ros2 bag play BAG.mcap` and Foxglove open), else a bag folder with
    ``metadata.yaml`` and the MCAP file. Returns a summary (messages per topic)."""
    import shutil
    import tempfile

    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2 import StoragePlugin, Writer

    from .mcap import t_to_ns

    out = Path(out_path)
    single = out.suffix == ".mcap"
    if out.exists():
        if out.is_dir():
            shutil.rmtree(out)
        else:
            out.unlink()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".ros2-bag-", dir=out.parent))
    bag_dir = tmp / (out.stem if single else out.name)
    reader = RecordingReader(rec_path)
    counts: dict[str, int] = defaultdict(int)
    never = QosTime(0, 0)
    try:
        with Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            conns = {}
            for spec in mapper.topics():
                qos = Qos(QosHistory.KEEP_LAST, spec.depth, QosReliability(spec.reliability),
                          QosDurability(spec.durability), never, never, QosLiveliness.AUTOMATIC, never, False)
                conns[spec.name] = writer.add_connection(spec.name, spec.typename, typestore=mapper.typestore,
                                                         offered_qos_profiles=[qos])
            first = True
            for rec in reader:
                if rec.kind != "output":
                    continue
                ns = t_to_ns(rec.t_host)
                msgs = list(mapper.convert(rec.channel, rec.data))
                if first:
                    msgs = list(mapper.static_messages(rec.t_host)) + msgs
                    first = False
                for spec, msg, _stamp in msgs:
                    writer.write(conns[spec.name], ns, mapper.serialize(spec, msg))
                    counts[spec.name] += 1
        if single:
            (mcap_file,) = bag_dir.glob("*.mcap")
            mcap_file.replace(out)
        else:
            bag_dir.replace(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"recording": str(rec_path), "out": str(out), "complete": reader.complete, "read_error": reader.error,
            "messages": dict(counts)}
