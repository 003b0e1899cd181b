"""inertial-gateway: wheel odometry from rim-mounted inertial speed sensors.

Subpackages: `speedcore` (Rust: wire protocol, decoder, estimators), `config` (the one config loader),
`pipeline` (per-wheel estimation and dead reckoning shared by daemon and offline processing), `fusion` (GTSAM),
`daemon` (serial I/O and Zenoh), `sim` (simulated car), `drive` (interchange CSV layout), `cli`.
"""

__version__ = "0.1.0"
