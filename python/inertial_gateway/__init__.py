"""inertial-gateway: wheel odometry from rim-mounted inertial speed sensors (Shah et al.).

The package in layers; imports go down this list, never up (tests/python/test_layout.py checks it):

Core and estimation (pure: no threads, sockets or files)
    `speedcore`     Rust: wire protocol, frame decoder, bias KF (eqs. 1-3), 2-state KF (eqs. 4-12), RLS (eqs. 13-14),
                    the per-wheel pipeline and dead reckoning (eq. 16); `speedcore.pyi` documents it
    `config`        the one config loader (gateway.toml, vehicle.toml) and its dataclasses
    `pipeline`      per-wheel estimation and dead reckoning over speedcore, shared by daemon and offline processing
    `timesync`      node clocks onto host time
    `gnss`          NMEA / VectorNav parsing, GPS time, UTM projection
    `messages`      the key space, payload dataclasses and schemas, the one JSON encoder
    `security`      certificates (make, check) and the Zenoh TLS / access-control settings they feed
    `fusion`        GTSAM: the online fixed-lag smoother, the paper's batch graph, calibration
    `calibration`   the vehicle's self-calibration from GPS (radius, relative scale, track, compass), kept in a file
    `core`          `GatewayCore`: the daemon's whole computation as a pure function of its inputs
Formats and offline work
    `interchange`   the drive CSV layout (read and write)
    `capture`       raw captures decoded to JSON lines
    `recording`     MCAP recordings: writer, reader, replay, export
    `processing`    a drive processed offline, scored against truth; `report` its plots and HTML
    `sim`           the simulated car (`sim.model`) and its real-time player into pseudo-terminals (`sim.player`)
Runtime
    `diagnostics`   rate meters, process metrics, structured logging
    `zenoh_io`      the daemon's Zenoh session and publishers; the one Zenoh config builder
    `client`        a typed client of the gateway's Zenoh outputs
    `ros2`          rmw_zenoh-compatible ROS 2 topics on the daemon's Zenoh session (CDR by rosbags)
    `foxglove`      the live Foxglove WebSocket server and the Foxglove channels of recordings
    `daemon`        threads, serial ports, Zenoh, recorder around `core`
Commands
    `commands`      one module per subcommand; `cli` the entry point (``inertial-gateway``, ``python -m inertial_gateway``)
"""

__version__ = "0.1.0"
