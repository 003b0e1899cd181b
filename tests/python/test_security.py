"""Issue 14: Zenoh over mutual TLS with access control, secure defaults, `certs`, the fleet router's ACL.

Real certificates made by ``inertial-gateway certs init`` in tmp folders, real Zenoh sessions on 127.0.0.1: the
gateway daemon in its own process (no serial ports: it publishes diagnostics, holds its liveliness token and
answers ``state``), clients in this process; the fleet router with the shipped config/zenoh-router.json5.
Every wait is bounded; ports are picked free on 127.0.0.1.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_daemon_feed import free_port, wait_listening

from inertial_gateway.client import GatewayClient, TlsFiles
from inertial_gateway.config import ConfigError, ZenohAccessConfig, ZenohConfig, ZenohTlsConfig, load_gateway
from inertial_gateway.security import (
    describe_certificate,
    fleet_router_acl,
    load_certificate,
    load_private_key,
    make_certificate,
)
from inertial_gateway.zenoh_io import ZenohOutput, build_zenoh_config, security_warnings

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "RUST_LOG": "error"}


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "inertial_gateway", *args], capture_output=True, text=True,
                          timeout=120, env=ENV, cwd=cwd, check=False)


def _pem(obj: Any, key: bool = False) -> bytes:
    from cryptography.hazmat.primitives import serialization

    if key:
        return bytes(obj.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    return bytes(obj.public_bytes(serialization.Encoding.PEM))


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``certs init`` of the car (CA, car, viewer, logger, rogue), a second CA's viewer, and an expired viewer
    certificate signed by the right CA (cryptography directly: `certs init` makes no expired ones)."""
    base = tmp_path_factory.mktemp("pki")
    res = cli("certs", "init", str(base / "pki"), "--vehicle", "car", "--client", "viewer", "--client", "logger",
              "--client", "rogue")
    assert res.returncode == 0, res.stderr
    res = cli("certs", "init", str(base / "other"), "--client", "viewer")
    assert res.returncode == 0, res.stderr
    ca = (load_private_key(base / "pki" / "ca.key"), load_certificate(base / "pki" / "ca.pem"))
    import datetime as dt

    key, cert = make_certificate("viewer", ca=ca, days=1,
                                 not_before=dt.datetime.now(dt.UTC) - dt.timedelta(days=3))
    (base / "expired").mkdir()
    (base / "expired" / "viewer.pem").write_bytes(_pem(cert))
    (base / "expired" / "viewer.key").write_bytes(_pem(key, key=True))
    return {"base": base, "pki": base / "pki", "other": base / "other", "expired": base / "expired"}


def tls_of(pki: dict[str, Path], name: str, where: str = "pki") -> TlsFiles:
    d = pki[where]
    return TlsFiles(ca=str(pki["pki"] / "ca.pem"), cert=str(d / f"{name}.pem"), key=str(d / f"{name}.key"))


GATEWAY_TOML = """
[vehicle]
name = "car"
[zenoh]
listen = ["tls/127.0.0.1:{port}"]
multicast_scouting = false
diagnostics_period_s = 0.2
[zenoh.tls]
ca = "pki/ca.pem"
cert = "pki/car.pem"
key = "pki/car.key"
client_auth = true
[zenoh.access]
readers = ["viewer"]
writers = ["logger"]
[record]
enabled = false
"""


@pytest.fixture(scope="module")
def daemon(pki: dict[str, Path]) -> Iterator[int]:
    """The gateway daemon over mTLS on tls/127.0.0.1:PORT (relative certificate paths, resolved against the
    config file's folder: the daemon runs in another cwd)."""
    port = free_port()
    cfg = pki["base"] / "gateway.toml"
    cfg.write_text(GATEWAY_TOML.format(port=port))
    err = (pki["base"] / "daemon.err").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "inertial_gateway", "run", "--config", str(cfg),
                             "--log-format", "json"], stdout=subprocess.DEVNULL, stderr=err, env=ENV, cwd="/")
    try:
        wait_listening(port, proc)
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        err.close()


def client(port: int, tls: TlsFiles | None, scheme: str = "tls", mode: str = "client",
           prefix: str = "vehicle/car") -> GatewayClient:
    """A client-mode session: it fails at once when the link is refused (a peer would keep retrying)."""
    return GatewayClient(connect=f"{scheme}/127.0.0.1:{port}", prefix=prefix, mode=mode, tls=tls,
                         multicast_scouting=False)


def wait_for(pred: Any, timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


# ============================================================================================== the daemon over mTLS


def test_reader_receives_data_state_and_liveliness(daemon: int, pki: dict[str, Path]) -> None:
    for mode in ("client", "peer"):
        with client(daemon, tls_of(pki, "viewer"), mode=mode) as c:
            msgs = list(c.subscribe("diagnostics", count=2, timeout=10.0))
            assert len(msgs) == 2, mode
            state: dict[str, Any] | None = None
            for _ in range(20):  # bounded: the route to the queryable may need a moment
                state = c.state(timeout=1.0)
                if state:
                    break
            assert state is not None and "diagnostics" in state, mode
            assert c.alive(timeout=2.0), mode


def test_reader_puts_are_dropped_and_a_writer_puts_arrive(daemon: int, pki: dict[str, Path]) -> None:
    """A third session subscribed to the prefix sees the writer's puts (the path through the gateway works) and
    never the reader's or the unlisted certificate's, whether they send as Zenoh clients or peers."""
    with client(daemon, tls_of(pki, "viewer")) as watch:
        sub = watch.open_subscription("pose", raw=True)
        senders = {
            "reader-client": client(daemon, tls_of(pki, "viewer")),
            "reader-peer": client(daemon, tls_of(pki, "viewer"), mode="peer"),
            "rogue-client": client(daemon, tls_of(pki, "rogue")),
            "writer": client(daemon, tls_of(pki, "logger")),
        }
        seen: set[str] = set()
        try:
            end = time.monotonic() + 10.0
            while time.monotonic() < end and "writer" not in seen:
                for name, c in senders.items():
                    c.session.put("vehicle/car/pose", json.dumps({"t": 1.0, "from": name}))
                for _ in range(10):
                    msg = sub.get(timeout=0.02)
                    if msg is not None and isinstance(msg[1], dict) and "from" in msg[1]:
                        seen.add(msg[1]["from"])
            # keep listening a while after the writer's came through: late reader puts would show here
            for _ in range(3):
                for name, c in senders.items():
                    c.session.put("vehicle/car/pose", json.dumps({"t": 1.0, "from": name}))
                time.sleep(0.1)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                msg = sub.get(timeout=0.1)
                if msg is not None and isinstance(msg[1], dict) and "from" in msg[1]:
                    seen.add(msg[1]["from"])
        finally:
            for c in senders.values():
                c.close()
    assert seen == {"writer"}


def test_refused_clients(daemon: int, pki: dict[str, Path]) -> None:
    """Plain tcp on the TLS port, TLS without a client certificate, a certificate of another CA, an expired
    certificate of the right CA: the link is refused (a client-mode session cannot open)."""
    cases = {
        "plain tcp": (None, "tcp"),
        "no certificate": (TlsFiles(ca=str(pki["pki"] / "ca.pem")), "tls"),
        "other CA": (tls_of(pki, "viewer", "other"), "tls"),
        "expired": (tls_of(pki, "viewer", "expired"), "tls"),
    }
    for name, (tls, scheme) in cases.items():
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            client(daemon, tls, scheme).close()
            pytest.fail(f"{name}: connected")
        assert time.monotonic() - t0 < 30, name
    # and the listed reader still gets in (the refusals above are not a broken listener)
    with client(daemon, tls_of(pki, "viewer")) as c:
        assert c.alive(timeout=2.0)


def test_unlisted_common_name_gets_nothing(daemon: int, pki: dict[str, Path]) -> None:
    with client(daemon, tls_of(pki, "rogue")) as c:  # a valid certificate of the CA, not in readers
        assert list(c.subscribe("**", count=1, timeout=2.0)) == []
        assert c.state(timeout=1.0) is None
        assert not c.alive(timeout=1.0)


def test_reader_rights_stop_at_the_prefix(daemon: int, pki: dict[str, Path]) -> None:
    """A reader may subscribe and query on any key (Zenoh's ACL matches a declaration by inclusion in a rule's key:
    interest is allowed on ``**``), but what reaches it is only under ``vehicle/car/**``: a subscriber on ``**``
    gets the car's keys and nothing else; queries of ``**`` and ``@/**`` get nothing from elsewhere (the gateway,
    a peer, answers no remote admin-space query even without access control: this is a guard, not ACL evidence)."""
    with client(daemon, tls_of(pki, "viewer")) as c:
        got: list[str] = []
        sub_all = c.session.declare_subscriber("**", lambda s: got.append(str(s.key_expr)))
        assert wait_for(lambda: len(got) >= 2, 10.0)
        sub_all.undeclare()
        assert got and all(k.startswith("vehicle/car/") for k in got), got
        own = str(c.session.zid())  # a session answers for its own admin space itself

        def foreign(selector: str) -> list[str]:
            return [str(r.ok.key_expr) for r in c.session.get(selector, timeout=1.0)
                    if r.ok is not None and not str(r.ok.key_expr).startswith((f"@/{own}/", "vehicle/car/"))]

        assert foreign("@/**") == [] and foreign("**") == []


# ============================================================================================== the configuration


def _write_cfg(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "gateway.toml"
    p.write_text(text)
    return p


def test_secure_defaults(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cfg = load_gateway(_write_cfg(tmp_path, "[vehicle]\nname = 'car'\n"))
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",) and not cfg.zenoh.tls.enabled
    conf = build_zenoh_config(cfg.zenoh, "vehicle/car")
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    # a secure peer never connects by itself to the peers it discovers
    assert json.loads(conf.get_json("scouting/multicast/autoconnect")) == {"router": [], "peer": []}
    for listen in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/192.0.2.10:7447", "tcp/car.local:7447"):
        with pytest.raises(ConfigError, match=r"\[zenoh\] listen: .*allow_insecure"):
            load_gateway(_write_cfg(tmp_path, f"[zenoh]\nlisten = [{json.dumps(listen)}]\n"))
    res = cli("check-config", "--config", str(_write_cfg(tmp_path, '[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\n')))
    assert res.returncode == 2 and "[zenoh] listen" in res.stderr and "gateway.toml" in res.stderr
    ok = load_gateway(_write_cfg(tmp_path, '[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\nallow_insecure = true\n'))
    warnings = security_warnings(ok.zenoh)
    assert len(warnings) == 1 and "tcp/0.0.0.0:7447" in warnings[0]
    # the warning is logged at each start (ZenohOutput opens the daemon's session)
    port = free_port()
    zc = ZenohConfig(listen=(f"tcp/0.0.0.0:{port}",), allow_insecure=True, multicast_scouting=False)
    with caplog.at_level(logging.WARNING, logger="inertial_gateway.zenoh"):
        ZenohOutput(zc, "vehicle/car").close()
    assert any("listening without TLS" in r.getMessage() for r in caplog.records)
    # loopback endpoints stay allowed without TLS (the existing tests' daemons)
    load_gateway(_write_cfg(tmp_path, '[zenoh]\nlisten = ["tcp/127.0.0.1:17447", "tcp/localhost:17448"]\n'))
    # a tls/ endpoint needs [zenoh.tls]; access control needs TLS
    with pytest.raises(ConfigError, match=r"\[zenoh\] listen: 'tls/0.0.0.0:7447' needs \[zenoh.tls\]"):
        load_gateway(_write_cfg(tmp_path, '[zenoh]\nlisten = ["tls/0.0.0.0:7447"]\n'))
    with pytest.raises(ConfigError, match=r"\[zenoh.access\]: needs \[zenoh.tls\]"):
        load_gateway(_write_cfg(tmp_path, '[zenoh.access]\nreaders = ["viewer"]\n'))


def _non_loopback_address() -> str | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
            addr = str(s.getsockname()[0])
        except OSError:
            return None
    return None if addr.startswith("127.") or addr == "0.0.0.0" else addr


@pytest.fixture
def own_address() -> Iterator[str]:
    """The machine's own non-loopback IPv4 address; on a machine without one, a test address (TEST-NET-1) put on
    the loopback device for the test (as root, with iproute2), so the check always runs."""
    addr = _non_loopback_address()
    if addr is not None:
        yield addr
        return
    added = "192.0.2.123"
    res = subprocess.run(["ip", "addr", "add", f"{added}/32", "dev", "lo"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, f"no non-loopback IPv4 address and none could be added: {res.stderr}"
    try:
        yield added
    finally:
        subprocess.run(["ip", "addr", "del", f"{added}/32", "dev", "lo"], capture_output=True, check=False)


def test_default_daemon_is_not_reachable_from_a_non_loopback_address(own_address: str) -> None:
    addr = own_address
    port = free_port()
    out = ZenohOutput(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False), "vehicle/car")
    try:
        with socket.socket() as s:
            s.settimeout(2.0)
            assert s.connect_ex(("127.0.0.1", port)) == 0  # it listens ...
        with socket.socket() as s:
            s.settimeout(2.0)
            assert s.connect_ex((addr, port)) != 0  # ... but not on the machine's own network address
    finally:
        out.close()


TLS_TOML = """
[zenoh]
listen = ["tls/0.0.0.0:7447"]
[zenoh.tls]
ca = "{ca}"
cert = "{cert}"
key = "{key}"
[zenoh.access]
readers = ["viewer"]
"""


def test_each_bad_tls_file_is_a_config_error_naming_key_and_file(tmp_path: Path, pki: dict[str, Path]) -> None:
    p = pki["pki"]
    good = {"ca": str(p / "ca.pem"), "cert": str(p / "car.pem"), "key": str(p / "car.key")}
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    cases = [
        ("ca", str(tmp_path / "missing-ca.pem"), "file not found"),
        ("cert", str(tmp_path / "missing.pem"), "file not found"),
        ("key", str(tmp_path / "missing.key"), "file not found"),
        ("cert", str(tmp_path), "is a directory"),  # unreadable as a file (root reads mode-000 files)
        ("ca", str(garbage), "not a PEM certificate"),
        ("key", str(garbage), "not a PEM private key"),
        ("key", str(p / "viewer.key"), "does not match the certificate"),
        ("cert", str(pki["expired"] / "viewer.pem"), "expired"),
        ("cert", str(pki["other"] / "viewer.pem"), "not signed by the CA"),
        ("ca", str(pki["other"] / "ca.pem"), "not signed by the CA"),  # the cert is then not the CA's
    ]
    for key, path, needle in cases:
        files = dict(good, **{key: path})
        cfg = _write_cfg(tmp_path, TLS_TOML.format(**files))
        with pytest.raises(ConfigError) as info:
            load_gateway(cfg)
        text = str(info.value)
        which = "cert" if needle == "not signed by the CA" else key
        assert f"[zenoh.tls] {which}:" in text and needle in text and str(cfg) in text, text
        assert (path if which == key else files[which]) in text, text
    # missing keys, and exit 2 from the command line
    cfg = _write_cfg(tmp_path, '[zenoh]\nlisten = ["tls/0.0.0.0:7447"]\n[zenoh.tls]\nca = "x.pem"\ncert = "y.pem"\n')
    with pytest.raises(ConfigError, match=r"\[zenoh.tls\] key: missing"):
        load_gateway(cfg)
    res = cli("check-config", "--config", str(_write_cfg(tmp_path, TLS_TOML.format(**dict(good, key=str(p / "rogue.key"))))))
    assert res.returncode == 2 and "[zenoh.tls] key" in res.stderr and "rogue.key" in res.stderr


def test_tls_config_builds_zenohs_tls_link_and_acl(tmp_path: Path, pki: dict[str, Path]) -> None:
    """Relative paths are relative to the config file; the Zenoh config has the TLS link, tls only, and the ACL."""
    (tmp_path / "etc").mkdir()
    cfg = tmp_path / "etc" / "gateway.toml"
    rel = os.path.relpath(pki["pki"], cfg.parent)
    cfg.write_text(TLS_TOML.format(ca=f"{rel}/ca.pem", cert=f"{rel}/car.pem", key=f"{rel}/car.key"))
    z = load_gateway(cfg).zenoh
    assert z.tls.enabled and Path(z.tls.cert).resolve() == (pki["pki"] / "car.pem").resolve()
    conf = build_zenoh_config(z, "vehicle/car")
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"].endswith("ca.pem") and tls["listen_certificate"].endswith("car.pem")
    assert tls["connect_private_key"].endswith("car.key") and tls["enable_mtls"] is True
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {r["id"]: r["key_exprs"] for r in acl["rules"]} == {"read-in": ["**"],
                                                               "read-out": ["vehicle/car/**"]}
    assert acl["subjects"][0]["cert_common_names"] == ["viewer"]


# ============================================================================================== certs


def test_certs_init_keys_are_0600_and_never_overwritten(tmp_path: Path) -> None:
    d = tmp_path / "pki"
    res = cli("certs", "init", str(d), "--vehicle", "car", "--client", "viewer", "--client", "logger")
    assert res.returncode == 0, res.stderr
    names = sorted(p.name for p in d.iterdir())
    assert names == sorted(["ca.pem", "ca.key", "car.pem", "car.key", "viewer.pem", "viewer.key",
                            "logger.pem", "logger.key"])
    for p in d.iterdir():
        mode = p.stat().st_mode & 0o777
        assert mode == (0o600 if p.suffix == ".key" else 0o644), (p.name, oct(mode))
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    res = cli("certs", "init", str(d), "--vehicle", "car", "--client", "viewer")
    assert res.returncode == 2 and "would overwrite" in res.stderr and "--force" in res.stderr
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    # one existing file is enough to refuse, and nothing new is written either
    res = cli("certs", "init", str(d), "--vehicle", "car2", "--client", "viewer")
    assert res.returncode == 2 and not (d / "car2.pem").exists()
    res = cli("certs", "init", str(d), "--vehicle", "car", "--client", "viewer", "--force")
    assert res.returncode == 0, res.stderr
    assert (d / "car.pem").read_bytes() != before["car.pem"] and (d / "car.key").stat().st_mode & 0o777 == 0o600
    assert cli("certs", "init", str(tmp_path / "bad"), "--vehicle", "a/b").returncode == 2


def test_certs_show_prints_subject_issuer_expiry(pki: dict[str, Path]) -> None:
    res = cli("certs", "show", str(pki["pki"] / "car.pem"))
    assert res.returncode == 0, res.stderr
    assert "common name: car" in res.stdout and "CN=inertial-gateway CA" in res.stdout
    assert "expires:" in res.stdout and "days left" in res.stdout and "127.0.0.1" in res.stdout
    info = json.loads(cli("certs", "show", str(pki["pki"] / "viewer.pem"), "--json").stdout)
    assert info["common_name"] == "viewer" and not info["expired"] and info["extended_key_usage"] == ["clientAuth"]
    res = cli("certs", "show", str(pki["expired"] / "viewer.pem"))
    assert res.returncode == 1 and "EXPIRED" in res.stdout
    assert describe_certificate(pki["pki"] / "ca.pem")["ca"] is True
    res = cli("certs", "show", str(pki["pki"] / "car.key"))
    assert res.returncode == 2 and "not a PEM certificate" in res.stderr


# ============================================================================================== fleet


def test_shipped_router_acl_is_the_generators() -> None:
    conf = zenoh.Config.from_file(str(ROOT / "config" / "zenoh-router.json5"))
    acl = json.loads(conf.get_json("access_control"))
    for subject in acl["subjects"]:  # Zenoh fills in the subject properties not given
        for k in [k for k, v in subject.items() if v is None]:
            del subject[k]
    assert acl == fleet_router_acl(["car-a", "car-b"], ["viewer"])
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A router in router mode with the shipped config (only its certificate paths and listen endpoint changed)
    and two vehicle gateways as its Zenoh clients over mTLS."""
    d = tmp_path_factory.mktemp("fleet") / "pki"
    res = cli("certs", "init", str(d), "--vehicle", "car-a", "--vehicle", "car-b", "--client", "viewer",
              "--router", "router")
    assert res.returncode == 0, res.stderr
    port = free_port()
    conf = zenoh.Config.from_file(str(ROOT / "config" / "zenoh-router.json5"))
    for key, value in (("listen/endpoints", [f"tls/127.0.0.1:{port}"]),
                       ("transport/link/tls/root_ca_certificate", str(d / "ca.pem")),
                       ("transport/link/tls/listen_certificate", str(d / "router.pem")),
                       ("transport/link/tls/listen_private_key", str(d / "router.key"))):
        conf.insert_json5(key, json.dumps(value))
    router = zenoh.open(conf)
    outs = {}
    try:
        for name in ("car-a", "car-b"):
            zc = ZenohConfig(mode="client", connect=(f"tls/127.0.0.1:{port}",), listen=(), multicast_scouting=False,
                             tls=ZenohTlsConfig(ca=str(d / "ca.pem"), cert=str(d / f"{name}.pem"),
                                                key=str(d / f"{name}.key")),
                             access=ZenohAccessConfig(readers=("router",)))
            outs[name] = ZenohOutput(zc, f"vehicle/{name}")
        yield {"port": port, "dir": d, "outs": outs}
    finally:
        for out in outs.values():
            out.close()
        router.close()


def test_fleet_vehicle_cannot_put_under_another_vehicle(fleet: dict[str, Any]) -> None:
    d, port = fleet["dir"], fleet["port"]
    viewer_tls = TlsFiles(ca=str(d / "ca.pem"), cert=str(d / "viewer.pem"), key=str(d / "viewer.key"))
    # an attacker holding car-a's key and no ACL of its own: only the router's ACL stands in the way
    raw = zenoh.Config()
    for key, value in (("mode", "client"), ("connect/endpoints", [f"tls/127.0.0.1:{port}"]),
                       ("scouting/multicast/enabled", False),
                       ("transport/link/tls/root_ca_certificate", str(d / "ca.pem")),
                       ("transport/link/tls/connect_certificate", str(d / "car-a.pem")),
                       ("transport/link/tls/connect_private_key", str(d / "car-a.key")),
                       ("transport/link/tls/enable_mtls", True)):
        raw.insert_json5(key, json.dumps(value))
    rogue_a = zenoh.open(raw)
    with GatewayClient(connect=f"tls/127.0.0.1:{port}", prefix="vehicle", mode="client", tls=viewer_tls,
                       multicast_scouting=False) as viewer, \
         GatewayClient(connect=f"tls/127.0.0.1:{port}", prefix="vehicle", mode="client", tls=viewer_tls,
                       multicast_scouting=False) as viewer2:
        sub = viewer.open_subscription("**", raw=True)
        seen: set[tuple[str, str]] = set()

        def pump(rounds: int) -> None:
            for _ in range(rounds):
                for name, out in fleet["outs"].items():
                    out.put("pose", {"t": 1.0, "from": name})  # each gateway under its own prefix
                    out.session.put("vehicle/car-b/pose" if name == "car-a" else "vehicle/car-a/pose",
                                    json.dumps({"t": 1.0, "from": f"{name}-gateway-cross"}))
                rogue_a.put("vehicle/car-b/pose", json.dumps({"t": 1.0, "from": "car-a-raw-cross"}))
                rogue_a.put("vehicle/car-a/pose", json.dumps({"t": 1.0, "from": "car-a-raw-own"}))
                viewer2.session.put("vehicle/car-a/pose", json.dumps({"t": 1.0, "from": "viewer-put"}))
                for _ in range(5):
                    msg = sub.get(timeout=0.02)
                    if msg is not None and isinstance(msg[1], dict) and "from" in msg[1]:
                        seen.add((msg[0], msg[1]["from"]))

        end = time.monotonic() + 15.0
        want = {("car-a/pose", "car-a"), ("car-b/pose", "car-b"), ("car-a/pose", "car-a-raw-own")}
        while time.monotonic() < end and not want <= seen:
            pump(1)
        pump(5)
        time.sleep(0.3)
        pump(1)
        assert seen == want, seen
        # viewers read vehicle/**: the state queryable and liveliness of a vehicle, through the router
        state = None
        for _ in range(10):
            reply = list(viewer.session.get("vehicle/car-a/state", timeout=1.0))
            state = next((r.ok for r in reply if r.ok is not None), None)
            if state is not None:
                break
        assert state is not None
        assert json.loads(bytes(state.payload.to_bytes()))["keys"]["pose"]["from"] == "car-a"
        tokens = [str(r.ok.key_expr) for r in viewer.session.liveliness().get("vehicle/**", timeout=2.0)
                  if r.ok is not None]
        assert sorted(tokens) == ["vehicle/car-a/alive", "vehicle/car-b/alive"]
    rogue_a.close()


# ============================================================================================== command-line clients


def test_echo_over_mtls_and_its_bad_files(daemon: int, pki: dict[str, Path]) -> None:
    t = tls_of(pki, "viewer")
    res = cli("echo", "diagnostics", "--connect", f"tls/127.0.0.1:{daemon}", "--mode", "client", "--ca", t.ca,
              "--cert", t.cert, "--key", t.key, "--json", "--count", "2", "--duration", "15")
    assert res.returncode == 0, res.stderr
    assert [json.loads(ln)["key"] for ln in res.stdout.splitlines()] == ["diagnostics", "diagnostics"]
    res = cli("echo", "--connect", f"tls/127.0.0.1:{daemon}", "--ca", t.ca, "--cert", t.cert,
              "--key", str(pki["pki"] / "logger.key"), "--count", "1", "--duration", "1")
    assert res.returncode == 2 and "--key" in res.stderr and "does not match" in res.stderr


def test_replay_publish_keeps_the_daemons_rules(pki: dict[str, Path], tmp_path: Path) -> None:
    """A recording made before issue 14 has a config listening on tcp/0.0.0.0:7447 (the old default): it still loads
    for --check, but --publish refuses to open that listener; a loopback --listen is fine."""
    import dataclasses

    from test_recording import _record_like_the_daemon, _synthetic_streams

    from inertial_gateway.config import GatewayConfig

    old = GatewayConfig()
    old = dataclasses.replace(old, zenoh=dataclasses.replace(old.zenoh, listen=("tcp/0.0.0.0:7447",)))
    rec = tmp_path / "old.mcap"
    _record_like_the_daemon(rec, _synthetic_streams(2.0)[0], old)
    assert cli("replay", str(rec), "--check").returncode == 0
    res = cli("replay", str(rec), "--publish")
    assert res.returncode == 2 and "allow_insecure" in res.stderr, res.stderr
    t = tls_of(pki, "car")
    res = cli("replay", str(rec), "--publish", "--listen", f"tls/127.0.0.1:{free_port()}", "--ca", t.ca,
              "--cert", t.cert, "--key", t.key, "--reader", "viewer")
    assert res.returncode == 0, res.stderr
