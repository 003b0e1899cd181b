"""ROS 2 and Foxglove (issue 15): what the ROS 2 output sends, decoded as a ROS 2 subscriber over rmw_zenoh would
(a separate process with plain eclipse-zenoh, real sessions on 127.0.0.1, payloads deserialised with rosbags);
the ROS 2 bag export read back with rosbags; the recording's Foxglove channels; the live Foxglove server seen by a
WebSocket client speaking the ws-protocol."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_daemon_core import make_inputs, run_core

from inertial_gateway.config import ConfigError, GatewayConfig, parse_gateway
from inertial_gateway.core import GatewayCore

ODOMETRY_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"  # Jazzy (the issue)
EXPECTED_TOPICS = {
    "/odom": "nav_msgs/msg/Odometry",
    "/odometry/filtered": "nav_msgs/msg/Odometry",
    "/gps/fix": "sensor_msgs/msg/NavSatFix",
    "/wheels/left/twist": "geometry_msgs/msg/TwistStamped",
    "/wheels/right/twist": "geometry_msgs/msg/TwistStamped",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
}


def _cfg(**ros2: Any) -> GatewayConfig:
    return parse_gateway({"filter": {"bias_init_min_s": 1.0}, "record": {"enabled": False},
                          "ros2": {"enabled": True, **ros2}})


@pytest.fixture(scope="module")
def core_outputs() -> tuple[GatewayConfig, list[tuple[str, dict[str, Any]]], list[float]]:
    """Outputs of a GatewayCore on 8 s of synthetic wheel frames and NMEA (the daemon-core tests' inputs), with the
    host time of the input that produced each."""
    cfg = _cfg()
    core = GatewayCore(cfg)
    inputs = make_inputs(8.0)
    outputs: list[tuple[str, dict[str, Any]]] = []
    times: list[float] = []
    for ch, t, data in inputs:
        outs = core.on_wheel_bytes(t, data) if ch == "wheels" else core.on_gps_bytes(t, data)
        outputs += outs
        times += [t] * len(outs)
    keys = {k for k, _ in outputs}
    assert {"odometry", "pose", "gps", "wheels/left/speed", "wheels/right/speed"} <= keys
    assert run_core  # (the same helper module)
    return cfg, outputs, times


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------------------- rmw_zenoh grammar
# written here from rmw_zenoh_cpp's liveliness_utils.cpp (Entity::make, keyexpr_to_qos), independently of ros2.py


def _rmw_parse_token(key: str) -> dict[str, Any]:
    parts = key.split("/")
    assert parts[0] == "@ros2_lv" and len(parts) >= 9 and all(parts), key
    entity = parts[5]
    assert entity in ("NN", "MP", "MS", "SS", "SC"), key
    out: dict[str, Any] = {"domain": int(parts[1]), "zid": parts[2], "nid": parts[3], "id": parts[4],
                           "entity": entity, "enclave": parts[6].replace("%", "/"),
                           "namespace": parts[7].replace("%", "/"), "node": parts[8].replace("%", "/")}
    if entity == "NN":
        assert len(parts) == 9, key
        return out
    assert len(parts) == 13, key
    qos = parts[12].split(":")
    assert len(qos) == 6, parts[12]
    history = qos[2].split(",")
    assert len(history) == 2 and len(qos[3].split(",")) == 2 and len(qos[4].split(",")) == 2
    assert len(qos[5].split(",")) == 3
    # empty = rmw_zenoh's default (reliable, volatile, keep last, depth 42)
    out.update(topic=parts[9].replace("%", "/"), type=parts[10].replace("%", "/"), hash=parts[11],
               reliability=int(qos[0] or 1), durability=int(qos[1] or 2), history=int(history[0] or 1),
               depth=int(history[1] or 42))
    return out


def _ros_type(dds: str) -> str:
    pkg, kind, dds_, name = dds.split("::")
    assert dds_ == "dds_" and name.endswith("_")
    return f"{pkg}/{kind}/{name[:-1]}"


SUBSCRIBER = textwrap.dedent(r"""
    import json, sys, time
    import zenoh, zenoh.ext as zext
    port, out = sys.argv[1], sys.argv[2]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    samples, static = [], []

    def record(into):
        def cb(s):
            att = s.attachment
            seq = ts = gid = None
            if att is not None:  # the attachment by Zenoh's own (de)serialiser: i64, i64, bytes
                seq, ts, gid = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], att)
                gid = gid.hex()
            into.append({"key": str(s.key_expr), "payload": s.payload.to_bytes().hex(),
                         "attachment": None if att is None else att.to_bytes().hex(),
                         "seq": None if seq is None else int(seq), "ts": None if ts is None else int(ts), "gid": gid})
        return cb

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber("0/**", record(samples))
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=3.0) if r.ok]
        # a transient-local subscription, as rmw_zenoh makes it: history from the publisher's cache
        static_key = [t for t in tokens if "/%tf_static/" in t]
        if static_key:
            parts = static_key[0].split("/")
            key = "0/tf_static/" + parts[10] + "/" + parts[11]
            adv = zext.declare_advanced_subscriber(session, key, record(static),
                                                   history=zext.HistoryConfig(detect_late_publishers=True))
        print("ready", flush=True)
        sys.stdin.readline()
        time.sleep(1.0)
        with open(out, "w") as fh:
            json.dump({"tokens": tokens, "samples": samples, "static": static}, fh)
""")


def test_ros2_output_decodes_as_a_ros2_subscriber_sees_it(core_outputs: Any, tmp_path: Path) -> None:
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    from inertial_gateway.ros2 import Ros2Output

    cfg, outputs, _times = core_outputs
    port = _free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        ros2 = Ros2Output(cfg, session)
        script = tmp_path / "sub.py"
        script.write_text(SUBSCRIBER)
        out = tmp_path / "received.json"
        with subprocess.Popen([sys.executable, str(script), str(port), str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True) as proc:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            time.sleep(0.5)  # the subscriber's declarations reach this session
            for i, (key, payload) in enumerate(outputs):
                ros2.put(key, payload)
                if i % 8 == 7:
                    time.sleep(0.001)  # about the daemon's pace (a few ms of data per chunk)
            assert proc.stdin is not None
            proc.stdin.write("done\n")
            proc.stdin.flush()
            assert proc.wait(timeout=30) == 0
        sent = ros2.stats()
        ros2.close()
    finally:
        session.close()
    got = json.loads(out.read_text())
    ts = get_typestore(Stores.ROS2_JAZZY)
    assert ts.hash_rihs01("nav_msgs/msg/Odometry") == ODOMETRY_HASH

    # liveliness: one node, one publisher per topic, by rmw_zenoh's grammar
    tokens = [_rmw_parse_token(k) for k in got["tokens"]]
    nodes = [t for t in tokens if t["entity"] == "NN"]
    assert len(nodes) == 1 and nodes[0]["node"] == "inertial_gateway" and nodes[0]["namespace"] == "/"
    assert nodes[0]["domain"] == 0 and nodes[0]["enclave"] == "/"
    pubs = {t["topic"]: t for t in tokens if t["entity"] == "MP"}
    assert set(pubs) == set(EXPECTED_TOPICS)
    for topic, typename in EXPECTED_TOPICS.items():
        p = pubs[topic]
        assert _ros_type(p["type"]) == typename and p["hash"] == ts.hash_rihs01(typename)
        assert p["zid"] == nodes[0]["zid"] and p["nid"] == nodes[0]["nid"] and p["node"] == "inertial_gateway"
        assert p["reliability"] == 1 and p["history"] == 1
        assert p["durability"] == (1 if topic == "/tf_static" else 2)  # transient local / volatile
    assert len({t["id"] for t in tokens}) == len(tokens)

    # samples: key <domain>/<topic>/<type>/<hash>, 33-byte attachment, sequence numbers +1, CDR payload
    by_topic: dict[str, list[dict[str, Any]]] = {}
    for s in got["samples"]:
        domain, rest = s["key"].split("/", 1)
        topic, dds_type, type_hash = rest.rsplit("/", 2)
        assert domain == "0"
        typename = _ros_type(dds_type)
        assert EXPECTED_TOPICS["/" + topic] == typename and type_hash == ts.hash_rihs01(typename)
        att = bytes.fromhex(s["attachment"])
        assert len(att) == 33 and att[16] == 16  # i64 seq, i64 timestamp, LEB128 16, 16-byte GID
        seq, stamp = struct.unpack_from("<qq", att)
        assert (seq, stamp, att[17:].hex()) == (s["seq"], s["ts"], s["gid"])
        assert abs(stamp / 1e9 - time.time()) < 120
        by_topic.setdefault("/" + topic, []).append(s)
    assert set(by_topic) >= set(EXPECTED_TOPICS) - {"/tf_static"}
    for topic, samples in by_topic.items():
        seqs = [s["seq"] for s in samples]
        assert np.all(np.diff(seqs) == 1), f"{topic}: sequence numbers {seqs[:10]}..."
        assert len({s["gid"] for s in samples}) == 1
        assert seqs[-1] == sent["topics"][topic]
    assert len({samples[0]["gid"] for samples in by_topic.values()}) == len(by_topic)  # one GID per publisher

    frames = {"map", "odom", "base_link", "left_wheel", "right_wheel"}
    for topic, samples in by_topic.items():
        typename = EXPECTED_TOPICS[topic]
        for s in samples:
            data = bytes.fromhex(s["payload"])
            assert data[:4] == b"\x00\x01\x00\x00"  # CDR little endian encapsulation
            msg = ts.deserialize_cdr(data, typename)
            assert msg.header.stamp.sec > 1.7e9 if hasattr(msg, "header") else True
            if typename == "nav_msgs/msg/Odometry":
                assert msg.header.frame_id == ("odom" if topic == "/odom" else "map")
                assert msg.child_frame_id == "base_link"
                for cov in (msg.pose.covariance, msg.twist.covariance):
                    assert cov.shape == (36,) and np.all(np.diag(cov.reshape(6, 6)) > 0)
                    assert np.all(cov.reshape(6, 6) == np.diag(np.diag(cov.reshape(6, 6))))
                q = msg.pose.pose.orientation
                assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0, rel_tol=1e-9)
                assert math.isfinite(msg.pose.pose.position.x) and math.isfinite(msg.twist.twist.linear.x)
            elif typename == "sensor_msgs/msg/NavSatFix":
                assert msg.status.status == 0 and msg.status.service == 1  # STATUS_FIX, SERVICE_GPS
                assert 45 < msg.latitude < 50 and 5 < msg.longitude < 15
                assert msg.position_covariance.shape == (9,) and msg.position_covariance_type == 1
                assert msg.position_covariance[0] == pytest.approx((0.9 * 3.0) ** 2)  # HDOP 0.9 x 3 m
            elif typename == "geometry_msgs/msg/TwistStamped":
                assert msg.header.frame_id == topic.split("/")[2] + "_wheel"
                assert math.isfinite(msg.twist.linear.x) and math.isfinite(msg.twist.angular.y)
            else:
                assert msg.transforms and all(
                    tf.header.frame_id in frames and tf.child_frame_id in frames for tf in msg.transforms)
    speeds = [ts.deserialize_cdr(bytes.fromhex(s["payload"]), EXPECTED_TOPICS["/wheels/left/twist"]).twist.linear.x
              for s in by_topic["/wheels/left/twist"]]
    assert max(speeds) > 1.0  # the synthetic drive moves
    tf_pairs = {(tf.header.frame_id, tf.child_frame_id) for s in by_topic["/tf"]
                for tf in ts.deserialize_cdr(bytes.fromhex(s["payload"]), "tf2_msgs/msg/TFMessage").transforms}
    assert tf_pairs == {("odom", "base_link"), ("map", "odom")}
    # transient local: the late subscriber got /tf_static from the publisher's cache
    assert len(got["static"]) == 1
    static = ts.deserialize_cdr(bytes.fromhex(got["static"][0]["payload"]), "tf2_msgs/msg/TFMessage")
    assert {(tf.header.frame_id, tf.child_frame_id) for tf in static.transforms} == {
        ("base_link", "left_wheel"), ("base_link", "right_wheel")}
    assert got["static"][0]["seq"] == 1


def test_names_namespace_and_config_checks() -> None:
    from inertial_gateway.ros2 import Ros2Mapper, liveliness_token, parse_liveliness, qos_keyexpr, topic_key

    cfg = _cfg(namespace="/car1", odom_topic="/odom", domain_id=7)
    m = Ros2Mapper(cfg)
    names = {s.name for s in m.topics()}
    assert "/odom" in names and "/car1/odometry/filtered" in names and "/tf" in names
    assert topic_key(7, "/car1/gps/fix", "sensor_msgs/msg/NavSatFix", "RIHS01_x") == \
        "7/car1/gps/fix/sensor_msgs::msg::dds_::NavSatFix_/RIHS01_x"
    assert qos_keyexpr() == ":" * 2 + ",:,:,:,,"  # all defaults: every field empty
    assert qos_keyexpr(depth=10) == "::,10:,:,:,,"
    tok = liveliness_token(7, "ab12", 0, 3, "MP", "/car1", "gw", "/car1/odom", "nav_msgs/msg/Odometry",
                           ODOMETRY_HASH, qos_keyexpr(durability=1, depth=1))
    assert tok == f"@ros2_lv/7/ab12/0/3/MP/%/%car1/gw/%car1%odom/nav_msgs::msg::dds_::Odometry_/{ODOMETRY_HASH}/:1:,1:,:,:,,"
    assert _rmw_parse_token(tok)["durability"] == 1 and parse_liveliness(tok)["namespace"] == "/car1"
    assert not GatewayConfig().ros2.enabled and GatewayConfig().foxglove.listen == ""
    for bad in ({"namespace": "car"}, {"odom_topic": "1odom"}, {"base_frame": "/base_link"}, {"domain_id": 300}):
        with pytest.raises(ConfigError, match=r"\[ros2\]"):
            parse_gateway({"ros2": bad})
    with pytest.raises(ConfigError, match=r"\[foxglove\] listen"):
        parse_gateway({"foxglove": {"listen": "8765"}})
    assert parse_gateway({"foxglove": {"listen": "127.0.0.1:8765"}}).foxglove.listen == "127.0.0.1:8765"


# ------------------------------------------------------------------------------------------- recording, bag


@pytest.fixture(scope="module")
def recording(core_outputs: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recording of the core's outputs with the Foxglove views, as the daemon's recorder writes it."""
    from inertial_gateway.foxglove import RecordingViews
    from inertial_gateway.recording import Recorder

    cfg, outputs, times = core_outputs
    path = tmp_path_factory.mktemp("rec") / "r.mcap"
    with Recorder(path, chunk_s=0.5, config=cfg, views=RecordingViews(cfg)) as rec:
        for (key, payload), t in zip(outputs, times, strict=True):
            rec.output(key, t, payload)
    return path


def test_recording_foxglove_channels(recording: Path, core_outputs: Any) -> None:
    import jsonschema
    from foxglove.messages import Color, LocationFix, LocationFixPositionCovarianceType, Timestamp
    from mcap.reader import make_reader

    from inertial_gateway.recording import RecordingReader

    outputs = core_outputs[1]
    T = LocationFixPositionCovarianceType
    cov_types = {t.value: t for t in (T.Unknown, T.Approximated, T.DiagonalKnown, T.Known)}
    with open(recording, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        want = {"foxglove/gps": "foxglove.LocationFix", "foxglove/pose/fix": "foxglove.LocationFix",
                "foxglove/pose": "foxglove.PoseInFrame", "foxglove/odometry": "foxglove.PoseInFrame",
                "foxglove/tf": "foxglove.FrameTransforms"}
        for topic, name in want.items():
            assert schemas[topic].name == name and schemas[topic].encoding == "jsonschema"
            assert channels[topic].message_encoding == "json" and "derived_from" in channels[topic].metadata
        n: dict[str, int] = {}
        tf_pairs = set()
        for _schema, channel, message in reader.iter_messages(topics=list(want)):
            msg = json.loads(message.data)
            jsonschema.validate(msg, json.loads(schemas[channel.topic].data))
            n[channel.topic] = n.get(channel.topic, 0) + 1
            if want[channel.topic] == "foxglove.LocationFix":
                assert 45 < msg["latitude"] < 50 and 5 < msg["longitude"] < 15
                # and it is what foxglove-sdk's own LocationFix type takes
                LocationFix(timestamp=Timestamp(**msg["timestamp"]), frame_id=msg["frame_id"],
                            latitude=msg["latitude"], longitude=msg["longitude"], altitude=msg["altitude"],
                            position_covariance=msg["position_covariance"],
                            position_covariance_type=cov_types[msg["position_covariance_type"]],
                            color=Color(**msg["color"]))
            if channel.topic == "foxglove/tf":
                tf_pairs |= {(t["parent_frame_id"], t["child_frame_id"]) for t in msg["transforms"]}
    count = {k: sum(1 for key, _ in outputs if key == k) for k in ("gps", "pose", "odometry")}
    assert n["foxglove/gps"] == count["gps"] and n["foxglove/pose"] == count["pose"]
    assert n["foxglove/pose/fix"] == count["pose"] and n["foxglove/odometry"] == count["odometry"]
    assert tf_pairs == {("odom", "base_link"), ("map", "odom")}
    # replay and export read the file as before: the derived channels are left out
    kinds = {r.kind for r in RecordingReader(recording)}
    assert kinds == {"output"} and not any(t.startswith("foxglove/") for t in RecordingReader(recording).channels)
    assert sum(1 for r in RecordingReader(recording)) == len(outputs)


@pytest.mark.parametrize("name", ["bag.mcap", "bagdir"])
def test_export_ros2_bag_reads_back(recording: Path, core_outputs: Any, tmp_path: Path, name: str) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    outputs = core_outputs[1]
    out = tmp_path / name
    res = subprocess.run([sys.executable, "-m", "inertial_gateway", "export", str(recording), "--format", "ros2",
                          "--out", str(out)], check=False, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    count = {k: sum(1 for key, _ in outputs if key == k) for k in ("gps", "pose", "odometry", "wheels/left/speed")}
    assert summary["messages"]["/odom"] == count["odometry"]
    assert summary["messages"]["/gps/fix"] == count["gps"]
    assert summary["messages"]["/odometry/filtered"] == count["pose"]
    assert summary["messages"]["/wheels/left/twist"] == count["wheels/left/speed"]
    assert summary["messages"]["/tf_static"] == 1
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == EXPECTED_TOPICS
        if out.is_dir():
            assert (out / "metadata.yaml").exists()
        static = next(c for c in reader.connections if c.topic == "/tf_static")
        assert static.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        n: dict[str, int] = {}
        for conn, stamp, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            n[conn.topic] = n.get(conn.topic, 0) + 1
            assert stamp > 1.7e18
            if conn.topic == "/odom":
                assert msg.header.frame_id == "odom" and msg.pose.covariance.shape == (36,)
        assert n == summary["messages"]
    # the message definitions in the file (ros2msg) are enough to decode: no type store given
    with AnyReader([out]) as reader:
        decoded = sum(1 for conn, _t, raw in reader.messages() if reader.deserialize(raw, conn.msgtype) is not None)
    assert decoded == sum(summary["messages"].values())
    if out.suffix == ".mcap":
        from mcap.reader import make_reader

        with open(out, "rb") as fh:
            mr = make_reader(fh)
            header = mr.get_header()
            assert header.profile == "ros2"
            s = mr.get_summary()
            assert s is not None and {sc.encoding for sc in s.schemas.values()} == {"ros2msg"}
            assert {c.message_encoding for c in s.channels.values()} == {"cdr"}
        # and mcap-ros2-support (the MCAP project's own ROS 2 decoder) decodes every message from the file alone
        from mcap_ros2.decoder import DecoderFactory

        with open(out, "rb") as fh:
            seen = sum(1 for _s, _c, _m, ros_msg in make_reader(fh, decoder_factories=[DecoderFactory()])
                       .iter_decoded_messages() if ros_msg is not None)
        assert seen == sum(summary["messages"].values())


# ------------------------------------------------------------------------------------------- live Foxglove


def test_foxglove_server_advertises_and_sends(core_outputs: Any) -> None:
    import websockets
    from websockets.asyncio.client import connect

    from inertial_gateway.foxglove import FoxgloveServer
    from inertial_gateway.messages import TELEMETRY_KEYS, dumps_payload

    cfg, outputs, _ = core_outputs
    server = FoxgloveServer(cfg, listen="127.0.0.1:0")
    try:
        assert server.address == f"ws://127.0.0.1:{server.port}" and server.port > 0
        gps = next(p for k, p in outputs if k == "gps")

        async def client() -> tuple[dict[str, Any], dict[str, bytes]]:
            async with connect(server.address, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
                assert ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
                channels: dict[str, Any] = {}
                while not {"gps", "foxglove/gps"} <= set(channels):
                    m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    if m.get("op") == "advertise":
                        channels.update({c["topic"]: c for c in m["channels"]})
                subs = {1: "gps", 2: "foxglove/gps"}
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))
                got: dict[str, bytes] = {}

                def feed() -> None:
                    for _ in range(100):
                        if len(got) == 2:
                            return
                        server.put("gps", dumps_payload(gps), gps)
                        time.sleep(0.05)

                feeder = threading.Thread(target=feed)
                feeder.start()
                try:
                    while len(got) < 2:
                        m = await asyncio.wait_for(ws.recv(), 10)
                        if isinstance(m, bytes) and m[0] == 0x01:  # MessageData: op, subscription, log time
                            sub_id, _log_time = struct.unpack_from("<IQ", m, 1)
                            got[subs[sub_id]] = m[13:]
                finally:
                    feeder.join()
                return channels, got

        try:
            channels, got = asyncio.run(client())
        except websockets.exceptions.InvalidStatus as exc:  # pragma: no cover - diagnostics
            pytest.fail(f"handshake refused: {exc}")
    finally:
        server.close()
    assert set(TELEMETRY_KEYS) <= set(channels)
    assert channels["foxglove/gps"]["schemaName"] == "foxglove.LocationFix"
    assert channels["foxglove/pose/fix"]["schemaName"] == "foxglove.LocationFix"
    assert channels["foxglove/pose"]["schemaName"] == "foxglove.PoseInFrame"
    assert channels["foxglove/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert channels["gps"]["encoding"] == "json" and channels["gps"]["schemaEncoding"] == "jsonschema"
    assert json.loads(got["gps"]) == gps
    fix = json.loads(got["foxglove/gps"])
    assert fix["latitude"] == gps["lat_deg"] and fix["longitude"] == gps["lon_deg"]
