"""inertial_gateway.speedcore: the Rust hot path (wire protocol, streaming decoder, estimators).

Everything here is implemented in `crates/speedcore` (pure Rust) and bound by `crates/speedcore-py`.
Units are SI: rad/s, m/s^2, m, s. Batch calls take and return numpy float64 arrays and release the GIL.
"""

from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

__version__: str
PROTOCOL_VERSION: int

class SpeedcoreError(Exception):
    """Base of every error raised by speedcore."""

class FrameError(SpeedcoreError):
    """An encoder was given something the wire protocol cannot carry (too many samples, bad node id, ...)."""

class ParameterError(SpeedcoreError):
    """An estimator was given an invalid parameter (non-finite, negative variance, forgetting factor not in (0, 1], ...)."""

# --------------------------------------------------------------------------------------------- wire protocol

class FrameDecoder:
    """Streaming decoder of the receiver's serial stream (docs/protocol.md).

    Feed it arbitrary chunks; it never raises on input bytes, resynchronises at the next frame delimiter after
    garbage, and counts everything it rejects.
    """

    def __init__(self, max_samples_per_feed: int = 1 << 20) -> None: ...
    def feed(self, data: bytes | bytearray | memoryview) -> dict[str, npt.NDArray[Any]]:
        """Decode a chunk. Returns numpy columns of the samples completed by this chunk:

        - ``node`` uint8 (0 = left, 1 = right, ...)
        - ``t_node_s`` float64: the node's clock (unwrapped micros, in seconds) at the sample
        - ``t_rx_s`` float64: the receiver's clock (unwrapped) when the packet arrived
        - ``seq`` uint16: the packet's sequence number
        - ``gyro_rad_s`` float64 (N, 3)
        - ``accel_m_s2`` float64 (N, 3), NaN where the packet carried no accelerometer
        """
    def events(self) -> list[dict[str, Any]]:
        """Drain events seen since the last call, in stream order: ``{"kind": "node_status", "node", ...fields}``,
        ``{"kind": "receiver_status", ...fields}``, ``{"kind": "gap", "node", "lost", "t_node_s"}``,
        ``{"kind": "reset", "node", "t_node_s"}``."""
    @property
    def stats(self) -> dict[str, int]:
        """Counters of docs/protocol.md section 3 (frames_ok, crc_errors, cobs_errors, bytes_skipped, ...)."""
    def reset(self) -> None:
        """Forget partial frames and per-node state (counters are kept)."""

class FrameEncoder:
    """Encodes one wheel node's packets into receiver serial frames (for the simulator and tests)."""

    def __init__(self, node: int, gyro_fs_dps: int = 2000, accel_fs_g: int = 16, odr_hz: int = 1660) -> None: ...
    @property
    def seq(self) -> int: ...
    def encode(
        self, t_node_us: int, rx_t_us: int, gyro_rad_s: F64, accel_m_s2: F64 | None = None
    ) -> bytes:
        """One packet (GYRO with 1..4 samples, or IMU with 1..2 when accel given), framed. Values are quantised
        to the full scale (saturating). Advances ``seq``."""
    def encode_status(
        self,
        t_node_us: int,
        rx_t_us: int,
        battery_mv: int,
        reset_count: int = 0,
        reset_cause: int = 0,
        sensor_id: int = 0x69,
        tx_failures: int = 0,
        fifo_overflows: int = 0,
        fw_version: int = 1,
    ) -> bytes: ...

def encode_receiver_status(
    uptime_ms: int,
    packets_rx: int,
    rx_overflows: int = 0,
    serial_drops: int = 0,
    bad_packets: int = 0,
    fw_version: int = 1,
    channel: int = 76,
) -> bytes: ...
def crc16_ccitt(data: bytes) -> int: ...

# --------------------------------------------------------------------------------------------- estimators

class GyroNoise:
    """Physical gyro noise model. Presets from datasheets: ``GyroNoise.lsm6ds33()``, ``GyroNoise.l3gd20h()``."""

    def __init__(
        self, noise_density_dps_rthz: float, bias_instability_dps: float, rate_random_walk_dps_per_s_rthz: float
    ) -> None: ...
    @staticmethod
    def lsm6ds33() -> GyroNoise: ...
    @staticmethod
    def l3gd20h() -> GyroNoise: ...
    noise_density_dps_rthz: float
    bias_instability_dps: float
    rate_random_walk_dps_per_s_rthz: float
    def white_variance_rad2_s2(self, sample_rate_hz: float) -> float:
        """Per-sample variance of the white (ARW) noise at this rate, (rad/s)^2."""

class BiasInit:
    """Static bias initialisation, paper eqs. 1-3 (Lakshminarayan & Rao): run on 3-axis samples while still."""

    def __init__(self, noise: GyroNoise, sample_rate_hz: float, initial_bias_rad_s: F64 | None = None) -> None: ...
    def update(self, gyro_rad_s: F64) -> None: ...
    def process(self, gyro_rad_s: F64) -> F64:
        """Batch of (N, 3) samples; returns the bias estimate after each sample, (N, 3)."""
    @property
    def bias_rad_s(self) -> F64: ...
    @property
    def covariance(self) -> F64: ...
    @property
    def count(self) -> int: ...
    def reset(self) -> None: ...

class KalmanRate:
    """2-state Kalman filter on [omega, b] (paper eqs. 4-12): steady-state gain from the Riccati iteration of
    eqs. 6-8, then the discretised continuous-time filter of eqs. 9-12."""

    def __init__(
        self,
        sample_rate_hz: float,
        noise: GyroNoise,
        q_omega: float | None = None,
        initial_bias_rad_s: float = 0.0,
    ) -> None: ...
    @staticmethod
    def steady_state_gain(q_omega: float, q_bias: float, r: float, iterations: int = 100000) -> tuple[float, float]:
        """Eqs. 6-8 iterated offline (F = I): returns K_s = (k1, k2)."""
    @property
    def gain(self) -> tuple[float, float]: ...
    def update(self, z_rad_s: float) -> tuple[float, float]:
        """One sample of the axle gyro; returns (omega_rad_s, bias_rad_s)."""
    def process(self, z_rad_s: F64) -> tuple[F64, F64]: ...
    def set_bias(self, bias_rad_s: float) -> None: ...

class RlsRate:
    """Recursive least squares with forgetting factor (paper eqs. 13-14), regressor x_n = [n, yhat_{n-1} - y_n]."""

    def __init__(self, forgetting: float = 0.999, initial_bias_rad_s: float = 0.0, p0: float = 1.0) -> None: ...
    def update(self, z_rad_s: float) -> tuple[float, float]: ...
    def process(self, z_rad_s: F64) -> tuple[F64, F64]: ...
    def set_bias(self, bias_rad_s: float) -> None: ...

def axle_rate(gyro_rad_s: F64, axle_axis: str) -> F64:
    """The signed axle-axis component of (N, 3) samples; ``axle_axis`` is one of +x -x +y -y +z -z."""

class DeadReckoning:
    """Differential dead reckoning, paper eq. 16."""

    def __init__(self, track_width_m: float, x_m: float = 0.0, y_m: float = 0.0, yaw_rad: float = 0.0) -> None: ...
    def update(self, ds_left_m: float, ds_right_m: float) -> tuple[float, float, float]: ...
    def process(self, ds_left_m: F64, ds_right_m: F64) -> tuple[F64, F64, F64]:
        """Integrates increments; returns x, y, yaw after each step."""
    def reset(self, x_m: float, y_m: float, yaw_rad: float) -> None: ...
    @property
    def pose(self) -> tuple[float, float, float]: ...
