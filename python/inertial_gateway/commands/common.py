"""Options shared by several commands, each a parent parser (``parents=[...]``) so that they read the same
everywhere; and the one way a command reports a bad configuration."""

from __future__ import annotations

import argparse
import sys

from ..config import ConfigError, GatewayConfig, load_gateway
from ..security import CertificateError, TlsFiles, check_tls_files, load_certificate

LOG_FORMATS = ("auto", "json", "text")
LOG_LEVELS = ("debug", "info", "warning", "error")


def log_options() -> argparse.ArgumentParser:
    """``--log-format`` and ``--log-level`` of the commands that run the daemon (run, record)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default="auto",
        help="log lines on stderr: JSON (default when not a terminal, e.g. under systemd) or text",
    )
    p.add_argument("--log-level", choices=LOG_LEVELS, default=None, help="override [logging] level")
    return p


def zenoh_endpoint_options() -> argparse.ArgumentParser:
    """``--connect`` / ``--listen`` Zenoh endpoints (repeatable) of the commands that open a session of their own."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--connect", "-e", action="append", help="Zenoh endpoint to connect to, e.g. tcp/car:7447 (repeatable)")
    p.add_argument("--listen", "-l", action="append", help="Zenoh endpoint to listen on (repeatable)")
    return p


def tls_options() -> argparse.ArgumentParser:
    """``--ca`` / ``--cert`` / ``--key``: the PEM files of a client of a gateway over TLS (`certs init` makes them)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("TLS (for tls/ endpoints; see docs/security.md)")
    g.add_argument("--ca", dest="tls_ca", metavar="CA.pem", help="CA certificate that signed the gateway's (PEM)")
    g.add_argument("--cert", dest="tls_cert", metavar="CERT.pem", help="this side's certificate (PEM), for mutual TLS")
    g.add_argument("--key", dest="tls_key", metavar="KEY.pem", help="this side's private key (PEM)")
    return p


def tls_from_args(args: argparse.Namespace, prog: str) -> TlsFiles | None | int:
    """`TlsFiles` from ``--ca/--cert/--key`` (None when none is given), or 2 after printing what is wrong: a file
    missing or unreadable, ``--cert`` without ``--key``, a key that is not the certificate's, an expired one."""
    ca, cert, key = args.tls_ca, args.tls_cert, args.tls_key
    if not (ca or cert or key):
        return None
    if not ca:
        print(f"{prog}: --cert/--key need --ca (the CA that signed the gateway's certificate)", file=sys.stderr)
        return 2
    if bool(cert) != bool(key):
        print(f"{prog}: --cert and --key go together", file=sys.stderr)
        return 2
    if cert:
        problem = check_tls_files(ca, cert, key)
        if problem:
            which, text = problem
            path = {"ca": ca, "cert": cert, "key": key}[which]
            print(f"{prog}: --{which} {path}: {text}", file=sys.stderr)
            return 2
    else:
        try:
            load_certificate(ca)
        except CertificateError as exc:
            print(f"{prog}: --ca {ca}: {exc}", file=sys.stderr)
            return 2
    return TlsFiles(ca=ca, cert=cert or "", key=key or "")


def load_config(path: str) -> GatewayConfig | None:
    """The gateway.toml at ``path``, or None after printing the configuration error (it names file and key)."""
    try:
        return load_gateway(path)
    except ConfigError as exc:
        print(f"inertial-gateway: configuration error: {exc}", file=sys.stderr)
        return None
