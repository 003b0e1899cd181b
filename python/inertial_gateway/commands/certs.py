"""``inertial-gateway certs``: the certificates of Zenoh's mutual TLS (docs/security.md).

    inertial-gateway certs init pki --vehicle car --client viewer --client logger
    inertial-gateway certs init pki --vehicle car-a --vehicle car-b --client viewer --router router --host fleet.example
    inertial-gateway certs show pki/car.pem [--json]

``init`` makes a CA (``ca.pem``, ``ca.key``) and, signed by it, a key and certificate per party (``<name>.pem``,
``<name>.key``; the common name is the name). Keys are written with mode 0600; nothing is overwritten without
``--force`` (exit 2, naming the files). Keep ``ca.key`` off the car: it signs new parties. ``show`` prints a
certificate's subject, issuer, validity and names; exit 1 when it has expired.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``certs init DIR --vehicle NAME [--client NAME] [--router NAME] [--host H] [--days N] [--force]`` and
    ``certs show FILE [--json]``."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="{init,show}")
    init = sub.add_parser("init", help="make a CA and the certificates of the vehicles, clients and routers")
    init.add_argument("dir", help="folder for the PEM files (created, mode 0700)")
    init.add_argument("--vehicle", action="append", default=[], metavar="NAME",
                      help="a gateway (its [vehicle] name; TLS server and client; repeatable)")
    init.add_argument("--client", action="append", default=[], metavar="NAME",
                      help="a viewer, logger, ... (TLS client only; repeatable)")
    init.add_argument("--router", action="append", default=[], metavar="NAME",
                      help="a fleet Zenoh router (TLS server and client; repeatable)")
    init.add_argument("--host", action="append", default=[], metavar="HOST",
                      help="another DNS name or IP address for the vehicle and router certificates (repeatable; "
                           "always: NAME, NAME.local, localhost, 127.0.0.1, ::1)")
    init.add_argument("--days", type=float, default=825.0, help="validity of the party certificates (default 825)")
    init.add_argument("--force", action="store_true", help="replace existing files")
    show = sub.add_parser("show", help="print a certificate's subject, issuer and expiry")
    show.add_argument("file", help="PEM certificate")
    show.add_argument("--json", action="store_true", help="as JSON")


def main(args: argparse.Namespace) -> int:
    """Run ``certs init`` or ``certs show``: 0 on success; 1 for an expired certificate shown; 2 for bad names,
    files that exist (without ``--force``) or a file that is not a certificate."""
    from ..security import CertificateError, describe_certificate, make_pki

    if args.action == "init":
        if not args.vehicle and not args.router and not args.client:
            print("inertial-gateway certs init: give at least one --vehicle, --client or --router", file=sys.stderr)
            return 2
        if not 0 < args.days <= 3650:
            print("inertial-gateway certs init: --days must be in (0, 3650]", file=sys.stderr)
            return 2
        try:
            files = make_pki(args.dir, args.vehicle, args.client, args.router, hosts=args.host, days=args.days,
                             force=args.force)
        except (FileExistsError, ValueError) as exc:
            print(f"inertial-gateway certs init: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"inertial-gateway certs init: {args.dir}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        for f in files:
            print(f)
        return 0
    try:
        info = describe_certificate(args.file)
    except CertificateError as exc:
        print(f"inertial-gateway certs show: {args.file}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        state = "EXPIRED" if info["expired"] else f"{info['days_left']:.0f} days left"
        print(f"file:        {info['file']}")
        print(f"common name: {info['common_name']}")
        print(f"subject:     {info['subject']}")
        print(f"issuer:      {info['issuer']}")
        print(f"valid from:  {info['not_before']}")
        print(f"expires:     {info['not_after']} ({state})")
        print(f"CA:          {'yes' if info['ca'] else 'no'}")
        if info["alt_names"]:
            print(f"alt names:   {', '.join(info['alt_names'])}")
        if info["extended_key_usage"]:
            print(f"usage:       {', '.join(info['extended_key_usage'])}")
    return 1 if info["expired"] else 0
