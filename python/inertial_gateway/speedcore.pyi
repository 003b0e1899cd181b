"""inertial_gateway.speedcore: the Rust hot path (wire protocol, streaming decoder, estimators).

Everything here is implemented in `crates/speedcore` (pure Rust) and bound by `crates/speedcore-py`.
Units are SI: rad/s, m/s^2, m, s. Batch calls take and return numpy float64 arrays. The estimator batch calls
release the GIL from 4096 samples up and the decoder from 16 KiB; `axle_rate`, `preintegrate`, `step_noise` and
`DrContinuity.process` keep it.
"""

from typing import Any, Self, TypeAlias, final

import numpy as np
import numpy.typing as npt

_F64: TypeAlias = npt.NDArray[np.float64]

__all__ = [
    "PIPELINE_CONSTANTS",
    "PROTOCOL_TABLES",
    "PROTOCOL_VERSION",
    "STREAM_CONSTANTS",
    "BiasInit",
    "ClockSync",
    "DeadReckoning",
    "DrContinuity",
    "FrameDecoder",
    "FrameEncoder",
    "FrameError",
    "GyroNoise",
    "InPlaneYaw",
    "KalmanRate",
    "MonotonicMapper",
    "OdometryPipeline",
    "ParameterError",
    "RlsRate",
    "SpeedcoreError",
    "WheelPipeline",
    "WheelStream",
    "__version__",
    "axle_rate",
    "crc16_ccitt",
    "encode_receiver_status",
    "inplane_yaw_offline",
    "preintegrate",
    "step_noise",
]

__version__: str
PROTOCOL_VERSION: int
PROTOCOL_TABLES: dict[str, Any]
"""The sensor tables of the radio packet's ``cfg`` byte (docs/protocol.md): ``GYRO_FULL_SCALES`` and
``ACCEL_FULL_SCALES`` as lists of (code, range in dps or g, sensitivity in mdps or mg per LSB), ``OUTPUT_DATA_RATES``
as (code, Hz), ``MAX_GYRO_SAMPLES`` (gyro samples per GYRO packet), ``MAX_GYRO_ACCEL_SAMPLES`` (gyro samples per
GYRO_ACCEL packet, whose first also carries the accelerometer)."""

class SpeedcoreError(Exception):
    """Base of every error raised by speedcore."""

class FrameError(SpeedcoreError):
    """An encoder was given something the wire protocol cannot carry (too many samples, bad node id, ...)."""

class ParameterError(SpeedcoreError):
    """An estimator was given an invalid parameter (non-finite, negative variance, forgetting factor not in (0, 1], ...)."""

# --------------------------------------------------------------------------------------------- wire protocol

@final
class FrameDecoder:
    """Streaming decoder of the receiver's serial stream (docs/protocol.md).

    Feed it arbitrary chunks; it never raises on input bytes, resynchronises at the next frame delimiter after
    garbage, and counts everything it rejects. The output depends only on the bytes, not on how they were chunked.

    ``max_samples_per_feed`` is the capacity (in samples) of the reused column buffers kept between calls; a
    larger chunk still decodes completely (the buffers grow for that call, then shrink back).
    """

    def __new__(cls, max_samples_per_feed: int = 1 << 20) -> Self: ...
    def feed(self, data: bytes | bytearray | memoryview) -> dict[str, npt.NDArray[Any]]:
        """Decode a chunk (the GIL is released for chunks of 16 KiB or more). Returns numpy columns of the
        samples completed by this chunk:

        - ``node`` uint8 (0 = left, 1 = right, ...)
        - ``t_node_s`` float64: the node's clock (unwrapped micros, in seconds) at the sample; sample ``i`` of a
          packet is at ``t_us + i * dt_us`` with ``dt_us`` estimated per node. Continuous per node: across a
          node reset (or a clock jump the receiver clock does not explain) it carries on from its last value plus
          the receiver-clock time elapsed
        - ``t_rx_s`` float64: the receiver's clock (unwrapped) when the packet arrived
        - ``seq`` uint16: the packet's sequence number
        - ``gyro_rad_s`` float64 (N, 3)
        - ``accel_m_s2`` float64 (N, 3), NaN where the packet carried no accelerometer
        """
    def events(self) -> list[dict[str, Any]]:
        """Drain events seen since the last call, in stream order:

        - ``{"kind": "node_status", "node", "seq", "t_node_s", "t_rx_s", "battery_mv", "reset_count",
          "reset_cause", "sensor_id", "tx_failures", "fifo_overflows", "fw_version"}``
        - ``{"kind": "receiver_status", "uptime_ms", "packets_rx", "rx_overflows", "serial_drops", "bad_packets",
          "fw_version", "channel"}``
        - ``{"kind": "gap", "node", "lost", "t_node_s"}`` (``t_node_s`` of the first packet after the gap)
        - ``{"kind": "reset", "node", "t_node_s"}``

        At most 65536 undrained events are kept (later ones are counted in ``stats["events_dropped"]``)."""
    @property
    def stats(self) -> dict[str, int]:
        """Counters of docs/protocol.md section 3: frames_ok, crc_errors, cobs_errors, bytes_skipped, bad_packets,
        unknown_frames, packets_lost, gap_events, duplicates, node_resets, samples; plus bytes_in (fed),
        bytes_ok (in accepted frames) and events_dropped. bytes_in = bytes_ok + bytes_skipped + the bytes of a
        partial frame still waiting for its delimiter."""
    def reset(self) -> None:
        """Forget partial frames and per-node state (counters are kept)."""

@final
class FrameEncoder:
    """Encodes one wheel node's packets into receiver serial frames (for the simulator and tests).

    Raises FrameError for a node id outside 0..15 or a full scale / rate not in the protocol's tables.
    """

    def __new__(cls, node: int, gyro_fs_dps: int = 2000, accel_fs_g: int = 16, odr_hz: int = 1660) -> Self: ...
    @property
    def seq(self) -> int:
        """The sequence number the next packet carries (settable, to simulate resets or the 16-bit wrap)."""
    @seq.setter
    def seq(self, value: int) -> None: ...
    def encode(
        self, t_node_us: int, rx_t_us: int, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike | None = None
    ) -> bytes:
        """One packet (GYRO with 1..4 samples, or IMU with 1..2 when accel given: one accelerometer row per sample;
        GYRO_ACCEL is ``encode_gyro_accel``), framed. Values are quantised
        to the full scale (saturating). Arrays of shape (N, 3) or (3,). Times are taken modulo 2^32 like
        ``micros()``. Advances ``seq``. FrameError for a wrong number of samples or NaN."""
    def encode_gyro_accel(
        self, t_node_us: int, rx_t_us: int, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike
    ) -> bytes:
        """One GYRO_ACCEL packet (docs/protocol.md): 1..3 gyro samples (shape (N, 3) or (3,)) and the accelerometer
        sample taken with the first (shape (3,) or (1, 3)), framed; decoded, the later samples' accelerometer is NaN.
        Quantised and saturated like ``encode``. Advances ``seq``. FrameError for a wrong number of samples or NaN."""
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
    ) -> bytes:
        """A STATUS packet, framed. Advances ``seq``. FrameError if a field does not fit its width."""

def encode_receiver_status(
    uptime_ms: int,
    packets_rx: int,
    rx_overflows: int = 0,
    serial_drops: int = 0,
    bad_packets: int = 0,
    fw_version: int = 1,
    channel: int = 76,
) -> bytes:
    """The receiver's RECEIVER_STATUS frame. FrameError if a field does not fit its width."""

def crc16_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (check value of ``b"123456789"`` is 0x29B1)."""

# --------------------------------------------------------------------------------------------- estimators
# Non-finite samples are ignored by every estimator (the state is held and the previous output repeated).
# Invalid parameters (non-finite, out of range, wrong shape or length) raise ParameterError naming the parameter.
# Inputs are array-likes (float64 arrays are read without a copy); outputs are new float64 arrays.

@final
class GyroNoise:
    """Physical gyro noise model. Presets from datasheets: ``GyroNoise.lsm6ds33()``, ``GyroNoise.l3gd20h()``.

    The presets' noise densities are the datasheets' typical values (7 mdps/sqrt(Hz), 0.011 dps/sqrt(Hz)); their
    bias instability and rate random walk are typical consumer-MEMS values (not in the datasheets; assumed).
    """

    def __new__(cls, noise_density_dps_rthz: float, bias_instability_dps: float, rate_random_walk_dps_per_s_rthz: float
    ) -> Self: ...
    @staticmethod
    def lsm6ds33() -> GyroNoise: ...
    @staticmethod
    def l3gd20h() -> GyroNoise: ...
    @property
    def noise_density_dps_rthz(self) -> float: ...
    @property
    def bias_instability_dps(self) -> float: ...
    @property
    def rate_random_walk_dps_per_s_rthz(self) -> float: ...
    def white_variance_rad2_s2(self, sample_rate_hz: float) -> float:
        """Per-sample variance of the white (ARW) noise at this rate, (rad/s)^2: ``(N deg->rad)^2 * fs``."""
    def bias_walk_variance_rad2_s2(self, sample_rate_hz: float) -> float:
        """Per-sample variance of the bias increment, (rad/s)^2: ``(K^2 + 2 B^2 / 100 s) / fs`` (rate random walk
        plus a Gauss-Markov surrogate of bias instability with a 100 s correlation time)."""

@final
class BiasInit:
    """Static bias initialisation, paper eqs. 1-3 (Lakshminarayan & Rao): run on 3-axis samples while still.

    Default: per sample the linear standstill update (eq. 1 with omega = 0) followed by the pseudo-measurement
    update of eqs. 2-3; ``pseudo_only=True`` runs eqs. 2-3 alone after a 32-sample warm-up (converges much more
    slowly; see crates/speedcore/src/bias_init.rs for why).
    """

    def __new__(
        cls,
        noise: GyroNoise,
        sample_rate_hz: float,
        initial_bias_rad_s: npt.ArrayLike | None = None,
        pseudo_only: bool = False,
    ) -> Self: ...
    def update(self, gyro_rad_s: npt.ArrayLike) -> None: ...
    def process(self, gyro_rad_s: npt.ArrayLike) -> _F64:
        """Batch of (N, 3) samples; returns the bias estimate after each sample, (N, 3)."""
    @property
    def bias_rad_s(self) -> _F64: ...
    @property
    def covariance(self) -> _F64: ...
    @property
    def count(self) -> int: ...
    @property
    def pseudo_only(self) -> bool: ...
    def reset(self) -> None: ...

@final
class KalmanRate:
    """2-state Kalman filter on [omega, b] (paper eqs. 4-12): steady-state gain from the Riccati iteration of
    eqs. 6-8, then the discretised continuous-time filter of eqs. 9-12.

    ``q_omega=None`` chooses it for a 30 Hz bandwidth (capped at 0.07 * sample rate). The bias moves only with
    the tiny ``q_bias`` share of the innovation: set it at standstill with ``set_bias`` (from ``BiasInit``).
    """

    def __new__(
        cls,
        sample_rate_hz: float,
        noise: GyroNoise,
        q_omega: float | None = None,
        initial_bias_rad_s: float = 0.0,
    ) -> Self: ...
    @staticmethod
    def steady_state_gain(q_omega: float, q_bias: float, r: float, iterations: int = 100000) -> tuple[float, float]:
        """Eqs. 6-8 iterated offline (F = I, from P = 0): returns K_s = (k1, k2). ParameterError if it has not
        converged within ``iterations``."""
    @staticmethod
    def q_omega_for_bandwidth(bandwidth_hz: float, sample_rate_hz: float, noise: GyroNoise) -> float:
        """The q_omega that gives this -3 dB bandwidth (lambda1 = k1 + k2 = 2 pi f / fs)."""
    @property
    def gain(self) -> tuple[float, float]: ...
    @property
    def bandwidth_hz(self) -> float:
        """-3 dB bandwidth of the filter, (k1 + k2) * fs / (2 pi)."""
    @property
    def variances(self) -> tuple[float, float, float]:
        """(q_omega, q_bias, r) of eq. 5."""
    @property
    def discrete_system(self) -> tuple[_F64, _F64]:
        """(A (2, 2), B (2,)) of eqs. 10-11: X_{k+1} = A X_k + B z_k."""
    @property
    def state(self) -> tuple[float, float]:
        """(omega_rad_s, bias_rad_s) now."""
    def update(self, z_rad_s: float) -> tuple[float, float]:
        """One sample of the axle gyro; returns (omega_rad_s, bias_rad_s)."""
    def process(self, z_rad_s: npt.ArrayLike, *, out: tuple[_F64, _F64] | None = None) -> tuple[_F64, _F64]:
        """Batch: (omega_rad_s, bias_rad_s) after each sample. New arrays share one allocation (rows of a (2, N)
        array); ``out=(omega, bias)`` fills the caller's writeable, C-contiguous float64 arrays of shape (N,)
        instead and returns them (numpy's convention: reuse them across calls to avoid page faults), else
        ParameterError."""
    def set_bias(self, bias_rad_s: float) -> None:
        """Sets the bias keeping omega + b, so the rate estimate moves by the opposite amount at once."""

@final
class RlsRate:
    """Recursive least squares with forgetting factor (paper eqs. 13-14), regressor x_n = [n, yhat_{n-1} - y_n].

    Interpretation (crates/speedcore/src/rls_rate.rs): x_n = [tau_n, 1], a local linear model in time of the
    measured rate, with tau_n = n / W scaled (W = 1 / (1 - forgetting)) and its origin moved every W samples;
    yhat_{n-1} - y_n is the innovation of eq. 13. beta starts at [0, initial bias]; omega = yhat - bias, where the
    bias is the static one (``set_bias``). The memory is W samples: 0.999 is 0.6 s at 1660 Hz (slow for vehicle
    dynamics), 0.99 is 60 ms.
    """

    def __new__(cls, forgetting: float = 0.999, initial_bias_rad_s: float = 0.0, p0: float = 1.0) -> Self: ...
    def update(self, z_rad_s: float) -> tuple[float, float]: ...
    def process(self, z_rad_s: npt.ArrayLike, *, out: tuple[_F64, _F64] | None = None) -> tuple[_F64, _F64]:
        """Batch: (omega_rad_s, bias_rad_s) after each sample; ``out=`` as in ``KalmanRate.process``."""
    def set_bias(self, bias_rad_s: float) -> None: ...
    @property
    def state(self) -> tuple[float, float]:
        """(omega_rad_s, bias_rad_s) now."""
    @property
    def forgetting(self) -> float: ...
    @property
    def window(self) -> int: ...
    @property
    def covariance_guards(self) -> int:
        """How often the covariance wind-up / definiteness guard has acted."""

def axle_rate(gyro_rad_s: npt.ArrayLike, axle_axis: str) -> _F64:
    """The signed axle-axis component of (N, 3) samples; ``axle_axis`` is one of +x -x +y -y +z -z."""

def preintegrate(
    t: npt.ArrayLike,
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    yaw: npt.ArrayLike,
    frac: float,
    floor_m: float,
    floor_rad: float,
    yaw_rad_rtm: float,
) -> tuple[tuple[float, float, float], _F64]:
    """Dead-reckoning poses of one interval (yaw continuous) pre-integrated into the relative pose of its end
    points (dx, dy, dtheta wrapped to (-pi, pi]) and its 3x3 covariance (the fusion's odometry noise: ``frac`` of
    each step component, random-walk floors in m/sqrt(s) and rad/sqrt(s), yaw noise in rad/sqrt(m)); fewer than
    two poses: the identity with zero covariance."""

def step_noise(
    t: npt.ArrayLike,
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    yaw: npt.ArrayLike,
    interval: npt.ArrayLike | None,
    frac: float,
    floor_m: float,
    floor_rad: float,
    yaw_rad_rtm: float,
) -> tuple[_F64, _F64]:
    """The body-frame increments (dx, dy, dtheta) between successive dead-reckoning poses, shape (N-1, 3), and
    their variances under the noise model of `preintegrate`, whose fraction is taken of each interval's total
    (``interval``: the interval of each step, non-negative integers; None: one interval)."""

@final
class DrContinuity:
    """The dead-reckoning stream as the fusion takes it: samples not newer than the newest or not finite are
    dropped, a jump of the given poses that the wheel distances do not explain (re-anchoring) is removed by
    re-basing onto the eq. 16 step, yaw is unwrapped; independent of the chunking."""

    def __new__(cls, track_width_m: float) -> Self: ...
    def process(
        self,
        t: npt.ArrayLike,
        x: npt.ArrayLike,
        y: npt.ArrayLike,
        yaw: npt.ArrayLike,
        s_left_m: npt.ArrayLike,
        s_right_m: npt.ArrayLike,
    ) -> tuple[npt.NDArray[np.bool_], tuple[_F64, _F64, _F64]]:
        """(keep mask, x, y, yaw unwrapped of the kept samples)."""
    @property
    def rebases(self) -> int: ...
    @property
    def dropped(self) -> int: ...

@final
class DeadReckoning:
    """Differential dead reckoning, paper eq. 16 (midpoint heading); yaw kept wrapped to (-pi, pi]."""

    def __new__(cls, track_width_m: float, x_m: float = 0.0, y_m: float = 0.0, yaw_rad: float = 0.0) -> Self: ...
    def update(self, ds_left_m: float, ds_right_m: float) -> tuple[float, float, float]: ...
    def process(self, ds_left_m: npt.ArrayLike, ds_right_m: npt.ArrayLike) -> tuple[_F64, _F64, _F64]:
        """Integrates increments; returns x, y, yaw after each step."""
    def reset(self, x_m: float, y_m: float, yaw_rad: float) -> None: ...
    @property
    def pose(self) -> tuple[float, float, float]: ...
    @property
    def track_width_m(self) -> float: ...

# ------------------------------------------------------------------------------------------- pipeline
# The streaming estimation of pipeline.py (crates/speedcore/src/pipeline.rs): per wheel, every sample goes through
# the axle rate, standstill detection (integer sliding sums), BiasInit (eqs. 1-3) during standstills, KalmanRate
# (eqs. 4-12) or RlsRate (eqs. 13-14), running integrals and the output grid; both wheels feed dead reckoning
# (eq. 16). State is carried sample by sample, so any chunking of the input gives bit-identical outputs.
# pipeline.py wraps these classes with the configuration dataclasses; use those (WheelPipeline, OdometryPipeline).

PIPELINE_CONSTANTS: dict[str, float]
"""The rules' constants (GAP_BRIDGE_S, SILENT_WHEEL_S, STANDSTILL_START_S, STILL_END_GUARD_S,
INITIAL_BIAS_MAX_RAD_S, RLS_REFERENCE_RATE_HZ, GAP_FACTOR, WINDOW_SPAN_FACTOR, QUANT_RAD_S, MAX_LISTED,
MAX_HELD_GAP_S, MAX_ABS_TIME_S)."""

@final
class WheelPipeline:
    """One wheel's streaming estimation (see pipeline.py steps 1-5).

    ``radius_m`` is the effective rolling radius; ``noise`` any object with the three GyroNoise properties;
    ``kind`` "kf" (KalmanRate with ``q_omega``, None: the library default) or "rls" (``rls_forgetting`` per sample
    at 1660 Hz, rescaled to ``sample_rate_hz``). With ``inplane``, the wheel runs an InPlaneYaw (defaults, rolling
    radius ``radius_m``, flagged with this pipeline's standstill) from its first accelerometer sample on, and its
    axle scale cos(tilt) corrects the axle rate (docs/inplane.md eq. I15). Raises ParameterError for invalid
    settings.
    """

    def __new__(
        cls,
        axle_axis: str,
        radius_m: float,
        sample_rate_hz: float,
        noise: GyroNoise,
        kind: str = "kf",
        q_omega: float | None = None,
        rls_forgetting: float = 0.99,
        output_rate_hz: float = 100.0,
        standstill_window_s: float = 1.0,
        standstill_threshold_rad_s: float = 0.05,
        bias_init_min_s: float = 2.0,
        inplane: bool = False,
    ) -> Self: ...
    def feed(
        self, t_s: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike | None = None
    ) -> tuple[_F64, _F64, _F64, _F64]:
        """Samples (t (N,) s, gyro (N, 3) rad/s, accelerometer (N, 3) m/s^2 with NaN rows where none, or None);
        samples whose time does not increase or with non-finite time or gyro are dropped. Returns the outputs
        completed: (t, omega_rad_s, bias_rad_s, speed_m_s). ParameterError if the lengths differ."""
    def diagnostics(self) -> dict[str, Any]:
        """Counters: samples, dropped, t_first_s, t_last_s, gaps, gap_lost_s, long_gaps, long_gaps_held_s,
        long_gap_list, standstill_samples, standstill_runs, standstill_run_list, bias_rad_s (None: never re-seeded),
        bias_reseeds, bias_reseed_list, outputs, outputs_skipped_gap, accel_samples (finite accelerometer rows);
        inplane: None (no in-plane estimator yet) or {locked, tilt_rad, axle_scale, mount_radius_m, mount_offset_m,
        gyro_bias_rad_s, accel_bias_m_s2, axle_bias_rad_s, rate_scale_error, noise_rad_s, accel_noise_m_s2, samples,
        saturated, standstill_samples, relocks} (InPlaneYaw's properties); settings: sample_rate_hz,
        rls_forgetting_per_sample (None for "kf"), window_n. Lists hold at most MAX_LISTED [a, b] pairs."""
    @property
    def rls_forgetting_per_sample(self) -> float | None:
        """The RLS forgetting factor per sample at this wheel's rate (None for "kf")."""

@final
class OdometryPipeline:
    """Both wheels (copies of two fresh WheelPipeline objects, same output rate) and dead reckoning (eq. 16) on the
    common grid t_j = j / output rate.

    ``yaw_source`` (docs/inplane.md eqs. I16-I22): "differential" is eq. 16 (the wheels run no in-plane
    estimator); "auto" combines both wheels' in-plane yaw rates and the differential corrected by the wheels'
    relative scale (fitted online against the in-plane rate while rolling) by inverse variances; "inplane" uses the
    in-plane rates alone (the corrected differential in steps without them). For "auto" and "inplane" a wheel built
    without ``inplane`` gets the in-plane estimator; until the first in-plane rate the heading is eq. 16 bit for
    bit. ``speed_noise_m_s_rthz``: white noise density of one wheel's speed (the differential's own variance);
    ``relative_scale_sigma`` and ``yaw_gain_sigma``: prior sigmas of the fit; ``scale_time_s``: its memory in
    seconds of rolling; ``error_correlation_s``: correlation time of the in-plane rate errors (a step weighs
    step / this); ``min_speed_m_s``: the fit runs above this speed; ``inplane_offset_rad_s``: a constant offset taken out of the
    in-plane rates (eq. I23, from the self-calibration). ParameterError for invalid settings."""

    def __new__(
        cls,
        left: WheelPipeline,
        right: WheelPipeline,
        track_width_m: float,
        yaw_source: str = "differential",
        speed_noise_m_s_rthz: float = 0.003,
        relative_scale_sigma: float = 0.01,
        yaw_gain_sigma: float = 0.05,
        scale_time_s: float = 600.0,
        error_correlation_s: float = 1.0,
        min_speed_m_s: float = 1.0,
        inplane_offset_rad_s: float = 0.0,
    ) -> Self: ...
    def feed(
        self,
        t_s: npt.ArrayLike,
        wheel_index: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike | None = None,
    ) -> tuple[
        tuple[_F64, _F64, _F64, _F64],
        tuple[_F64, _F64, _F64, _F64],
        tuple[_F64, _F64, _F64, _F64, _F64, _F64, _F64, _F64, _F64, _F64],
    ]:
        """Interleaved samples of both wheels (``wheel_index`` uint8: 0 left, 1 right; accelerometer (N, 3) m/s^2
        with NaN rows where none, or None). Returns what they completed: left and right speeds as (t, omega_rad_s,
        bias_rad_s, speed_m_s) and odometry as (t, x_m, y_m, yaw_enu, v_m_s, yaw_rate_rad_s, s_left_m, s_right_m,
        yaw_rate_var, yaw_var): the variance of each step's yaw rate ((rad/s)^2, infinite on frozen steps) and the
        heading variance accumulated since the origin (rad^2). ParameterError (nothing processed) if the lengths
        differ or a wheel index is not 0 or 1. The GIL is released for batches of 4096 samples or more."""
    def set_origin(self, x_m: float, y_m: float, yaw_enu: float) -> None:
        """Anchor dead reckoning at this pose (before any output: the start; afterwards: replaces the pose)."""
    def set_radii(self, left_m: float, right_m: float) -> None:
        """Change both wheels' rolling radii (m) from their next samples on; the distance so far is kept (the
        self-calibration applied mid-drive). ParameterError unless positive."""
    def seed_inplane_from(self, other: OdometryPipeline) -> None:
        """Start both wheels' in-plane estimators from what ``other``'s have learnt (tilt leak, mount, biases,
        noise): the second pass of an offline drive then has them from its first sample."""
    def wheel_diagnostics(self, index: int) -> dict[str, Any]:
        """One wheel's counters (0 left, 1 right), as WheelPipeline.diagnostics."""
    def diagnostics(self) -> dict[str, Any]:
        """Odometry counters: outputs, held_outputs [left, right] (grid points beyond a wheel's last sample),
        frozen_steps (both increments dropped: long gap or silent wheel), pose [x, y, yaw], origin [x, y, yaw];
        heading: {yaw_source, inplane_seen, relative_scale (the right wheel's distance over the left's, less 1),
        relative_scale_sigma, yaw_gain_error (the differential reads 1 + this times the yaw rate), inplane_steps,
        corrected_differential_steps, fit_steps}."""
    @property
    def pose(self) -> tuple[float, float, float]:
        """Current dead-reckoned pose (x_m, y_m, yaw_enu)."""

# ------------------------------------------------------------------------------------ clocks and wheel stream

@final
class ClockSync:
    """Online lower-envelope estimate of ``t_host = a + (1 + d) * t_node`` for one clock from (arrival host time,
    newest node sample time) pairs (crates/speedcore/src/clock.rs; timesync.ClockSync wraps it). ParameterError
    unless bin_s > 0, window_s >= 2 bin_s, reset_threshold_s > 0, max_drift > 0."""

    def __new__(cls, bin_s: float = 1.0, window_s: float = 30.0, reset_threshold_s: float = 0.5, max_drift: float = 500e-6
    ) -> Self: ...
    def update(self, t_host: float, t_node_s: float) -> None:
        """Add one pair (a pair far off the line restarts the estimate, counted in ``resets``)."""
    def map(self, t_node_s: float) -> float:
        """Host time of a node time with the current line (RuntimeError before the first pair)."""
    def map_array(self, t_node_s: npt.ArrayLike) -> _F64:
        """Host times of node times with the current line (RuntimeError before the first pair)."""
    @property
    def fit(self) -> tuple[float, float, float] | None:
        """The current line (offset_s, drift, t_ref_s): t_host = t_node + offset_s + drift (t_node - t_ref_s)."""
    @property
    def ready(self) -> bool: ...
    @property
    def resets(self) -> int: ...
    @property
    def pairs(self) -> int: ...
    @property
    def settings(self) -> tuple[float, float, float, float]:
        """(bin_s, window_s, reset_threshold_s, max_drift)."""
    def state(self) -> dict[str, Any]:
        """offset_s (at the newest node time), drift_ppm, bins, jitter_s, pairs, resets."""

@final
class MonotonicMapper:
    """Maps one source's node times through ``sync`` (shared, not copied) so that they never go back: a time that
    would is held at the previous one plus ``min_step_s`` (counted in ``clamped``); a restart of ``sync`` forgets
    the order."""

    def __new__(cls, sync: ClockSync, min_step_s: float = 1e-6) -> Self: ...
    def update(self, t_host: float, t_node_s: float) -> None:
        """``sync.update`` plus the order bookkeeping."""
    def map_array(self, t_node_s: npt.ArrayLike) -> _F64:
        """Host times of node times in stream order (RuntimeError before the first pair)."""
    @property
    def sync(self) -> ClockSync: ...
    @property
    def clamped(self) -> int: ...
    @property
    def min_step_s(self) -> float: ...

_SpeedRow: TypeAlias = tuple[float | None, float | None, float | None, float | None, int]
_OdometryRow: TypeAlias = tuple[
    float | None, float | None, float | None, float | None, float | None, float | None, float | None, float | None
]

@final
class WheelStream:
    """The daemon's wheel path per serial chunk (crates/speedcore/src/stream.rs): frame decoder, one clock mapper
    per wheel node (ClockSync defaults, min step 1 us), gap/reset/status bookkeeping, and ``pipeline`` fed with
    both wheels' samples on every chunk, accelerometer included (IMU packets; NaN rows for GYRO packets), so that an
    "auto" or "inplane" pipeline takes its heading from the in-plane yaw rates. ``pipeline`` is shared, not copied: its owner keeps anchoring it
    (set_origin) and reading its diagnostics. Samples of other nodes are counted (``unknown_node_samples``), not
    fed. ``publish_batch_s`` > 0 holds the outputs until a chunk completes one at least that much sample time
    after the previous release. Outputs are a pure function of the (t_host, bytes) sequence."""

    def __new__(cls, pipeline: OdometryPipeline, left_node: int, right_node: int, publish_batch_s: float = 0.0
    ) -> Self: ...
    def feed(
        self, t_host: float, data: bytes | bytearray
    ) -> tuple[list[_SpeedRow], list[_SpeedRow], list[_OdometryRow], list[dict[str, Any]] | None] | None:
        """One chunk that arrived at ``t_host``. None when it completed nothing and revealed no gap or reset; else
        (left speed rows, right speed rows, odometry rows, events): speed rows (t, omega_rad_s, bias_rad_s,
        speed_m_s, lost_packets: lost since the previous row, on the first row of a chunk), odometry rows (t, x_m,
        y_m, yaw_enu, v_m_s, yaw_rate_rad_s, s_left_m, s_right_m), non-finite values as None; events None or a
        list of {"kind": "gap", "wheel" (0/1), "node", "lost", "t_start", "t_end"} and {"kind": "reset", "wheel",
        "node", "t_node_s"}. The GIL is released for chunks of 16 KiB or more."""
    def hold_until(self) -> float | None:
        """Host time before which no chunk can complete an output, less STREAM_CONSTANTS["WAKE_MARGIN_S"]; None
        before any wheel sample. A wheel more than HOLD_LAG_S behind the other does not count."""
    def wheel(self, index: int) -> dict[str, Any]:
        """Wheel 0 (left) or 1 (right): node, samples, last_arrival, last_sample_t, lost_packets, gap_events, gaps
        (the newest MAX_GAPS_REPORTED as {t_start, t_end, lost, t_host}), node_resets, status (the last node
        STATUS: seq, t_node_s, t_rx_s, battery_mv, reset_count, reset_cause, sensor_id, tx_failures,
        fifo_overflows, fw_version; or None), clock (ClockSync.state plus clamped, or None)."""
    def samples(self, index: int) -> int:
        """Samples of wheel ``index`` so far."""
    def clock_fit(self, index: int) -> tuple[float, float, float] | None:
        """Wheel ``index``'s clock line (offset_s, drift, t_ref_s), None before its first sample."""
    @property
    def decoder_stats(self) -> dict[str, int]:
        """As FrameDecoder.stats."""
    @property
    def receiver_status(self) -> dict[str, int] | None:
        """The last RECEIVER_STATUS (uptime_ms, packets_rx, rx_overflows, serial_drops, bad_packets, fw_version,
        channel), or None."""
    @property
    def unknown_node_samples(self) -> int: ...

STREAM_CONSTANTS: dict[str, float | int]
"""MAX_GAPS_REPORTED, MAX_HELD_SAMPLES, WAKE_MARGIN_S, HOLD_LAG_S (crates/speedcore/src/stream.rs)."""

# ------------------------------------------------------------------------------------------- in-plane yaw rate
# crates/speedcore/src/inplane.rs, docs/inplane.md (eqs. I1-I15): the vehicle yaw rate from one wheel gyro's two
# in-plane axes, the accelerometer telling where up is.

@final
class InPlaneYaw:
    """Streaming per-wheel vehicle yaw rate from the rim (or hub) gyro's in-plane axes (docs/inplane.md).

    Tracks the up direction in the sensor's wheel plane (phase-locked Kalman filter on the integrated axle rate,
    corrected by the accelerometer, eqs. I7-I9), removes an off-centre mount's centripetal and tangential terms
    (mount offset estimated online, eq. I10), the in-plane gyro bias (standstill and rolling) and a tilted
    sensor's axle-rate leak (eq. I12), and projects the in-plane rate on up (eq. I11). State is carried sample by
    sample: any chunking of the input gives bit-identical outputs.

    ``axle_axis`` is one of +x -x +y -y +z -z (forward rolling positive, as in vehicle.toml). ``rolling_radius_m``
    only scales the wheel centre's longitudinal acceleration (eq. I3); a few per cent off does not matter.
    A sample with any gyro axis at or beyond ``gyro_full_scale_rad_s`` is saturated: NaN yaw rate, infinite
    variance, counted. ``gyro_noise_rad_s`` is the white noise of one in-plane axis per sample (the noise
    estimate's floor); ``accel_noise_m_s2`` the initial in-plane accelerometer residual (adapted online);
    ``calibration_time_s`` the memory of the bias, leak and mount least squares; a standstill is a trailing
    ``standstill_window_s`` window with every gyro axis' standard deviation below ``standstill_threshold_rad_s``
    (or flagged by the caller); below ``min_rolling_rate_rad_s`` a rolling sample does not update the gyro least
    squares; a sample interval above ``max_gap_s`` drops the phase lock.
    """

    def __new__(
        cls,
        axle_axis: str,
        rolling_radius_m: float = 0.30,
        gyro_full_scale_rad_s: float = 34.906585039886586,
        gyro_noise_rad_s: float = 0.01,
        accel_noise_m_s2: float = 0.5,
        calibration_time_s: float = 60.0,
        standstill_window_s: float = 0.5,
        standstill_threshold_rad_s: float = 0.04,
        min_rolling_rate_rad_s: float = 0.5,
        max_gap_s: float = 0.5,
    ) -> Self: ...
    def process(
        self,
        t_s: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike,
        standstill: npt.ArrayLike | None = None,
    ) -> tuple[_F64, _F64]:
        """A chunk of one wheel's samples: times (N,) s, gyro (N, 3) rad/s, accelerometer (N, 3) m/s^2 (NaN rows
        allowed: the phase then runs on the axle rate only), optional standstill flags (N,) bool overriding the
        detection. Returns (yaw_rate_rad_s, variance_rad2_s2), (N,) each: the vehicle yaw rate about world up (ENU,
        counter-clockwise positive) and its variance (gyro noise + calibration + up-direction uncertainty, eq. I13;
        large before the first standstill and before the wheel has rolled). NaN / inf for saturated samples and
        for invalid ones (non-finite time or gyro, time not increasing). The GIL is released from 4096 samples."""
    def process_full(
        self,
        t_s: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike,
        standstill: npt.ArrayLike | None = None,
    ) -> tuple[_F64, _F64, _F64]:
        """As ``process``, plus the corrected axle rate (axle_rate - axle_bias_rad_s) / cos(tilt) (eq. I15),
        rad/s."""
    def seed_from(self, other: InPlaneYaw) -> None:
        """Copies the calibration ``other`` has learnt (bias, leak, mount, accelerometer bias, axle bias, rate scale,
        noise levels); phase and time are kept. For a second offline pass or a sensor's next drive."""
    def reset(self) -> None:
        """Forgets everything (as new)."""
    @property
    def axle_axis(self) -> str: ...
    @property
    def gyro_bias_rad_s(self) -> _F64:
        """In-plane gyro bias, sensor frame (3,), axle component 0."""
    @property
    def leak(self) -> _F64:
        """Axle-rate leak into the in-plane axes per rad/s of axle rate, sensor frame (3,): tan(tilt) times the
        in-plane direction of the true axle (eq. I5)."""
    @property
    def tilt_rad(self) -> float:
        """Tilt of the sensor's axle axis from the true axle, rad."""
    @property
    def axle_scale(self) -> float:
        """cos(tilt): the sensor's axle axis reads the wheel rate times this; divide speeds by it (eq. I15)."""
    @property
    def axle_bias_rad_s(self) -> float:
        """Standstill mean of the signed axle component, rad/s."""
    @property
    def mount_offset_m(self) -> _F64:
        """The sensor's offset from the axle, sensor frame (3,), m (eq. I4)."""
    @property
    def mount_radius_m(self) -> float:
        """The sensor's distance from the axle, m."""
    @property
    def accel_bias_m_s2(self) -> _F64:
        """In-plane accelerometer bias, sensor frame (3,), m/s^2."""
    @property
    def phase_rad(self) -> float:
        """Angle of up in the sensor's in-plane basis, rad (eq. I7)."""
    @property
    def phase_variance_rad2(self) -> float: ...
    @property
    def rate_scale_error(self) -> float:
        """kappa of eq. I7: the wheel turns relative to gravity 1 + kappa times what the bias-corrected axle gyro
        says (tilt plus gyro scale error)."""
    @property
    def noise_rad_s(self) -> float:
        """Estimated noise of one in-plane gyro axis while rolling (vibration included), rad/s (eq. I13)."""
    @property
    def accel_noise_m_s2(self) -> float:
        """Estimated in-plane accelerometer residual, m/s^2 (eq. I9)."""
    @property
    def locked(self) -> bool:
        """An accelerometer sample has set the phase since the start or the last lost lock."""
    @property
    def samples(self) -> int:
        """Samples fed (invalid and saturated included)."""
    @property
    def saturated_count(self) -> int: ...
    @property
    def invalid_count(self) -> int: ...
    @property
    def standstill_samples(self) -> int: ...
    @property
    def relocks(self) -> int:
        """Times the phase lock was lost (gap longer than max_gap_s, saturated axle rate)."""

def inplane_yaw_offline(
    t_s: npt.ArrayLike,
    gyro_rad_s: npt.ArrayLike,
    accel_m_s2: npt.ArrayLike,
    axle_axis: str,
    rolling_radius_m: float = 0.30,
    gyro_full_scale_rad_s: float = 34.906585039886586,
    gyro_noise_rad_s: float = 0.01,
    accel_noise_m_s2: float = 0.5,
    calibration_time_s: float = 60.0,
    standstill_window_s: float = 0.5,
    standstill_threshold_rad_s: float = 0.04,
    min_rolling_rate_rad_s: float = 0.5,
    max_gap_s: float = 0.5,
) -> tuple[_F64, _F64, InPlaneYaw]:
    """Offline: two passes of InPlaneYaw over one wheel's drive, the second seeded with the first's calibration
    (so the start, before the wheel has rolled, has the tilt leak and mount offset too). Returns
    (yaw_rate_rad_s, variance_rad2_s2, the second pass' estimator)."""
