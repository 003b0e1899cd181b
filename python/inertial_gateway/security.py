"""Certificates for Zenoh's TLS links, and the checks the config loader makes of them (issue 14).

Pure: files and the ``cryptography`` package, no Zenoh and no sockets (layer 0, beside `config`).

    make_pki(DIR, vehicles=["car"], clients=["viewer"])   # DIR/ca.pem ca.key car.pem car.key viewer.pem viewer.key
    describe_certificate("DIR/car.pem")                   # subject, issuer, validity, names
    check_tls_files(ca, cert, key)                        # None, or (which of the three, what is wrong)

Every party (vehicle gateway, viewer, logger, fleet router) gets one EC P-256 key and a certificate signed by one
CA; the certificate's common name is the party's name, and it is what Zenoh's access control matches
(``cert_common_names``). Vehicle and router certificates are for both TLS roles (a gateway listens for viewers and
connects to a router); their subject alternative names are the name, ``<name>.local``, ``localhost``, 127.0.0.1 and
``::1`` plus any ``hosts`` given, so that a client verifying the server name can connect to them. Keys are written
with mode 0600 and nothing is ever overwritten unless asked.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "CertificateError",
    "TlsFiles",
    "check_tls_files",
    "describe_certificate",
    "endpoint_is_loopback",
    "insecure_endpoints",
    "make_certificate",
    "make_pki",
    "pki_files",
]

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
DEFAULT_DAYS = 825  # about 27 months (the CA/Browser forum's old maximum for server certificates)
CA_DAYS = 3650
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")

# plain (unencrypted, unauthenticated) Zenoh link protocols that carry IP
PLAIN_IP_PROTOCOLS = ("tcp", "udp", "ws")
TLS_PROTOCOLS = ("tls", "quic")


class CertificateError(ValueError):
    """A certificate or key file is missing, unreadable, malformed, expired, or does not fit its partner."""


@dataclass(frozen=True)
class TlsFiles:
    """The three PEM files of one party: the CA that signs every party, and its own certificate and key."""

    ca: str
    cert: str = ""  # empty (with key): verify the other side only, present no certificate
    key: str = ""

    @classmethod
    def in_dir(cls, directory: str | Path, name: str) -> TlsFiles:
        """The files `make_pki` wrote for ``name`` in ``directory``."""
        d = Path(directory)
        return cls(str(d / CA_CERT), str(d / f"{name}.pem"), str(d / f"{name}.key"))


# ---------------------------------------------------------------------------------------------- making


def _check_name(name: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{name!r}: a name must be 1-63 letters, digits, '.', '_' or '-' (it is also a file name)")
    return name


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _new_key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _san(name: str, hosts: Iterable[str]) -> Any:
    from cryptography import x509

    entries: list[Any] = []
    seen: set[str] = set()
    for h in (name, f"{name}.local", "localhost", "127.0.0.1", "::1", *hosts):
        if h in seen:
            continue
        seen.add(h)
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            entries.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(entries)


def make_certificate(
    name: str,
    *,
    ca: tuple[Any, Any] | None = None,
    server: bool = False,
    days: float = DEFAULT_DAYS,
    not_before: dt.datetime | None = None,
    hosts: Sequence[str] = (),
    key: Any = None,
) -> tuple[Any, Any]:
    """``(key, certificate)`` with common name ``name``: a self-signed CA when ``ca`` is None, else a leaf signed by
    ``ca = (ca_key, ca_cert)`` for TLS client authentication (and server authentication with ``server``, which
    also adds the subject alternative names). Valid from ``not_before`` (default: one hour ago, for clock skew)
    for ``days``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = key if key is not None else _new_key()
    start = not_before if not_before is not None else _now() - dt.timedelta(hours=1)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "inertial-gateway")])
    issuer_key, issuer = (key, subject) if ca is None else (ca[0], ca[1].subject)
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    if ca is None:
        builder = builder.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True).add_extension(
            x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                          encipher_only=False, decipher_only=False), critical=True)
    else:
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
        builder = (
            builder.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca[0].public_key()), critical=False)
        )
        if server:
            builder = builder.add_extension(_san(name, hosts), critical=False)
    return key, builder.sign(issuer_key, hashes.SHA256())


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(cert.public_bytes(serialization.Encoding.PEM))


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    """Write ``data`` with permissions ``mode`` from the first byte on (never a moment readable by others)."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(path, flags, mode)
    try:
        os.fchmod(fd, mode)  # an existing file keeps its mode through O_TRUNC; the umask may narrow a new one
        os.write(fd, data)
    finally:
        os.close(fd)


def pki_files(directory: str | Path, names: Iterable[str]) -> list[Path]:
    """The files `make_pki` writes for these party names (CA first)."""
    d = Path(directory)
    out = [d / CA_CERT, d / CA_KEY]
    for n in names:
        out += [d / f"{n}.pem", d / f"{n}.key"]
    return out


def make_pki(
    directory: str | Path,
    vehicles: Sequence[str],
    clients: Sequence[str] = (),
    routers: Sequence[str] = (),
    *,
    hosts: Sequence[str] = (),
    days: float = DEFAULT_DAYS,
    ca_name: str = "inertial-gateway CA",
    force: bool = False,
) -> list[Path]:
    """A CA and one key and certificate per vehicle, client and router in ``directory`` (created, mode 0700 when
    new); returns the files written. Raises FileExistsError naming the files that exist, before writing anything,
    unless ``force``; ValueError for a bad or repeated name."""
    names = [*vehicles, *clients, *routers]
    for n in names:
        _check_name(n)
    if not vehicles and not clients and not routers:
        raise ValueError("nothing to make: give at least one vehicle, client or router")
    dupes = sorted({n for n in names if names.count(n) > 1} | ({"ca"} & set(names)))
    if dupes:
        raise ValueError(f"each name must be unique and not 'ca': {', '.join(dupes)}")
    d = Path(directory)
    files = pki_files(d, names)
    existing = [str(p) for p in files if p.exists()]
    if existing and not force:
        raise FileExistsError(f"would overwrite {', '.join(existing)} (use --force to replace them)")
    if not d.exists():
        d.mkdir(parents=True, mode=0o700)
    ca = make_certificate(ca_name, days=CA_DAYS)
    _write(d / CA_CERT, _pem_cert(ca[1]), 0o644, force)
    _write(d / CA_KEY, _pem_key(ca[0]), 0o600, force)
    for n in names:
        key, cert = make_certificate(n, ca=ca, server=n not in clients, days=days, hosts=hosts)
        _write(d / f"{n}.pem", _pem_cert(cert), 0o644, force)
        _write(d / f"{n}.key", _pem_key(key), 0o600, force)
    return files


# ---------------------------------------------------------------------------------------------- reading, checking


def _read_bytes(path: str | Path) -> bytes:
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise CertificateError("file not found") from None
    except IsADirectoryError:
        raise CertificateError("is a directory") from None
    except PermissionError:
        raise CertificateError("cannot read it (permission denied)") from None
    except OSError as exc:
        raise CertificateError(f"cannot read it: {exc.strerror or exc}") from None


def load_certificate(path: str | Path) -> Any:
    """The first certificate of a PEM file (CertificateError: missing, unreadable, not a PEM certificate)."""
    from cryptography import x509

    data = _read_bytes(path)
    try:
        certs = x509.load_pem_x509_certificates(data)
    except ValueError:
        raise CertificateError("not a PEM certificate") from None
    return certs[0]


def load_private_key(path: str | Path) -> Any:
    """The private key of a PEM file (unencrypted: Zenoh reads it without a passphrase)."""
    from cryptography.exceptions import UnsupportedAlgorithm
    from cryptography.hazmat.primitives import serialization

    data = _read_bytes(path)
    try:
        return serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise CertificateError("the key is encrypted (Zenoh needs it without a passphrase)") from None
    except (ValueError, UnsupportedAlgorithm):
        raise CertificateError("not a PEM private key") from None


def _validity(cert: Any, now: dt.datetime) -> str | None:
    if cert.not_valid_after_utc <= now:
        return f"the certificate expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC"
    if cert.not_valid_before_utc > now:
        return f"the certificate is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC"
    return None


def _public_der(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo))


def check_tls_files(ca: str | Path, cert: str | Path, key: str | Path,
                    now: dt.datetime | None = None) -> tuple[str, str] | None:
    """None when the three files are usable together, else ``(which, problem)`` with ``which`` one of ``"ca"``,
    ``"cert"``, ``"key"``: a file missing or unreadable or not PEM, a CA or certificate expired or not yet valid,
    a certificate not signed by the CA, a key that is not the certificate's."""
    now = now or _now()
    loaded: dict[str, Any] = {}
    for which, path, loader in (("ca", ca, load_certificate), ("cert", cert, load_certificate),
                                ("key", key, load_private_key)):
        try:
            loaded[which] = loader(path)
        except CertificateError as exc:
            return which, str(exc)
    for which in ("ca", "cert"):
        problem = _validity(loaded[which], now)
        if problem:
            return which, problem
    try:
        loaded["cert"].verify_directly_issued_by(loaded["ca"])
    except Exception:  # noqa: BLE001 - ValueError, TypeError or InvalidSignature: all mean "not issued by it"
        return "cert", f"not signed by the CA in {ca} (issuer {loaded['cert'].issuer.rfc4514_string()})"
    if _public_der(loaded["key"].public_key()) != _public_der(loaded["cert"].public_key()):
        return "key", f"does not match the certificate {cert}"
    return None


def common_name(cert: Any) -> str:
    """The certificate's subject common name ('' without one)."""
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def describe_certificate(path: str | Path, now: dt.datetime | None = None) -> dict[str, Any]:
    """What `certs show` prints: common name, subject, issuer, validity (ISO UTC), whether it has expired,
    days left, whether it is a CA, alternative names and extended key usages."""
    from cryptography import x509

    cert = load_certificate(path)
    now = now or _now()
    try:
        san = [str(v) for v in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
               .get_values_for_type(x509.DNSName)]
        san += [str(v) for v in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
                .get_values_for_type(x509.IPAddress)]
    except x509.ExtensionNotFound:
        san = []
    try:
        is_ca = bool(cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca)
    except x509.ExtensionNotFound:
        is_ca = False
    try:
        eku = [u._name for u in cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value]
    except x509.ExtensionNotFound:
        eku = []
    after = cert.not_valid_after_utc
    return {
        "file": str(path),
        "common_name": common_name(cert),
        "subject": cert.subject.rfc4514_string(),
        "issuer": cert.issuer.rfc4514_string(),
        "not_before": cert.not_valid_before_utc.isoformat(),
        "not_after": after.isoformat(),
        "expired": after <= now,
        "days_left": round((after - now).total_seconds() / 86400.0, 1),
        "ca": is_ca,
        "alt_names": san,
        "extended_key_usage": eku,
        "serial": format(cert.serial_number, "x"),
    }


# ---------------------------------------------------------------------------------------------- endpoints


def _host(endpoint: str) -> tuple[str, str]:
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    host = addr.rpartition(":")[0] if ":" in addr else addr
    return proto, host.strip("[]")


def endpoint_is_loopback(endpoint: str) -> bool:
    """True for an IP endpoint on a loopback address (127.0.0.0/8, ::1, ``localhost``); False for 0.0.0.0, [::],
    any other address or host name (it may resolve anywhere)."""
    _proto, host = _host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def insecure_endpoints(endpoints: Iterable[str]) -> list[str]:
    """The endpoints that would accept unauthenticated, unencrypted links from other machines: a plain IP protocol
    (tcp, udp, ws) on anything but a loopback address."""
    return [e for e in endpoints if _host(e)[0] in PLAIN_IP_PROTOCOLS and not endpoint_is_loopback(e)]


# ---------------------------------------------------------------------------------------------- Zenoh ACL blocks

# Zenoh's ACL allows a message when a rule's key expression includes the message's. Interest (subscriber,
# liveliness subscriber, query, liveliness query declarations) is allowed on any key (`**`), so that a reader may
# subscribe to ``**`` or ``vehicle/**``; what flows back (samples, replies, the queryable's and the token's
# declarations) is allowed only under the prefix, so that is all such a reader gets. A writer may also put and
# delete under the prefix and is told of the subscribers (a Zenoh peer only sends where one is declared).
ANY_KEY = "**"
INTEREST = ("declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber")
READER_INGRESS = INTEREST
READER_EGRESS = ("put", "delete", "reply", "declare_queryable", "liveliness_token")
WRITER_INGRESS = ("put", "delete")
WRITER_EGRESS = ("declare_subscriber",)


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(key_exprs)}


def gateway_acl(prefix: str, readers: Sequence[str], writers: Sequence[str] = ()) -> dict[str, Any]:
    """The gateway's ``access_control`` block: default deny; certificate common names in ``readers`` may subscribe,
    query and watch liveliness (on any key) and receive what is under ``<prefix>/**``, those in ``writers`` may
    also put there. No data outside the prefix, nothing for a link without a listed certificate. The gateway's own session is not a transport, so no
    rule applies to its own puts; they reach only the subjects allowed to receive them."""
    keys = [f"{prefix.strip('/')}/**"]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    everyone = sorted(set(readers) | set(writers))
    if everyone:
        rules += [_rule("read-in", "ingress", READER_INGRESS, [ANY_KEY]),
                  _rule("read-out", "egress", READER_EGRESS, keys)]
        subjects.append({"id": "readers", "cert_common_names": everyone})
        policies.append({"id": "readers", "rules": ["read-in", "read-out"], "subjects": ["readers"]})
    if writers:
        rules += [_rule("write-in", "ingress", WRITER_INGRESS, keys),
                  _rule("write-out", "egress", WRITER_EGRESS, [ANY_KEY])]
        subjects.append({"id": "writers", "cert_common_names": sorted(set(writers))})
        policies.append({"id": "writers", "rules": ["write-in", "write-out"], "subjects": ["writers"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# a vehicle, seen from the fleet router: publishes, answers queries and holds its token under its own prefix
# (ingress) and is told of the viewers' interest, whatever its key (egress)
VEHICLE_INGRESS = ("put", "delete", "reply", "declare_queryable", "liveliness_token")
VEHICLE_EGRESS = INTEREST


def fleet_router_acl(vehicles: Sequence[str], viewers: Sequence[str], root: str = "vehicle") -> dict[str, Any]:
    """The fleet router's ``access_control`` block: each vehicle (certificate common name = vehicle name) may
    publish only under ``<root>/<name>/**``; viewers may read ``<root>/**`` and publish nothing; default deny."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name in vehicles:
        _check_name(name)
        keys = [f"{root}/{name}/**"]
        rules += [_rule(f"{name}-in", "ingress", VEHICLE_INGRESS, keys),
                  _rule(f"{name}-out", "egress", VEHICLE_EGRESS, [ANY_KEY])]
        subjects.append({"id": f"vehicle-{name}", "cert_common_names": [name]})
        policies.append({"id": f"vehicle-{name}", "rules": [f"{name}-in", f"{name}-out"],
                         "subjects": [f"vehicle-{name}"]})
    if viewers:
        keys = [f"{root}/**"]
        rules += [_rule("viewers-in", "ingress", READER_INGRESS, [ANY_KEY]),
                  _rule("viewers-out", "egress", READER_EGRESS, keys)]
        subjects.append({"id": "viewers", "cert_common_names": list(viewers)})
        policies.append({"id": "viewers", "rules": ["viewers-in", "viewers-out"], "subjects": ["viewers"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
