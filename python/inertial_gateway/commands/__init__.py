"""The subcommands of ``inertial-gateway``, one module each.

Every module has ``add_arguments(parser)`` and ``main(args) -> int`` (its exit status), and may list parent parsers
of `common` in ``PARENTS``. A command parses arguments and calls the library; the library never imports a command.
`COMMANDS` maps each name to its module and one-line summary, so that the CLI loads only the chosen module.
"""

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run", "run the gateway daemon: serial in, estimation and fusion, Zenoh out"),
    "check-config": ("check_config", "validate a gateway.toml and exit"),
    "simulate": ("simulate", "simulate a drive (interchange layout) or play it into pseudo-terminals"),
    "process": ("process", "process a recorded drive offline (interchange layout)"),
    "record": ("record", "run the daemon and record every raw byte and output into MCAP"),
    "replay": ("replay", "feed an MCAP recording back through the pipeline"),
    "export": ("export", "write an MCAP recording as a drive in the interchange layout"),
    "decode": ("decode", "decode a raw capture (wheel frames, NMEA, VectorNav) to JSON lines"),
    "echo": ("echo", "print what the gateway publishes over Zenoh"),
    "demo": ("demo", "the gateway on a simulated car through virtual serial ports, publishing over Zenoh"),
    "certs": ("certs", "make and show the certificates of Zenoh's mutual TLS (CA, vehicles, clients, routers)"),
}
