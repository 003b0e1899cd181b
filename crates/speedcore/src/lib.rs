//! speedcore: the hot path of inertial-gateway, in pure Rust (no Python).
//!
//! - [`protocol`], [`decoder`], [`encoder`]: the wire protocol of `docs/protocol.md` (radio packets inside
//!   COBS-framed, CRC-16 checked serial frames) and a streaming decoder that never panics on input bytes.
//! - [`clock`], [`stream`]: node clocks onto host time (lower-envelope fit) and the daemon's whole wheel path per
//!   serial chunk (decode, map, pipeline, gap events, next-output bound).
//! - [`pipeline`]: the streaming per-wheel estimation and dead reckoning of the daemon and offline processing.
//! - [`preintegration`], [`continuity`]: the fusion's odometry: dead-reckoning steps into one SE(2) increment and
//!   covariance; the stream re-based across re-anchoring jumps, yaw unwrapped.
//! - [`noise`], [`bias_init`], [`kalman_rate`], [`rls_rate`], [`odometry`]: the estimators of section III of
//!   Shah et al. (static bias KF, eqs. 1-3; 2-state KF, eqs. 4-12; RLS, eqs. 13-14) and dead reckoning (eq. 16).
//! - [`inplane`]: per-wheel vehicle yaw rate from the rim gyro's in-plane axes, the accelerometer giving up
//!   (docs/inplane.md, eqs. I1-I15); [`heading`]: dead reckoning's heading from both wheels' in-plane rates and the
//!   differential corrected by the wheels' relative scale fitted online (eqs. I16-I22).
#![forbid(unsafe_code)]

pub mod error;

pub mod cobs;
pub mod crc;
pub mod decoder;
pub mod encoder;
pub mod protocol;

pub mod bias_init;
pub mod clock;
pub mod continuity;
pub mod heading;
pub mod inplane;
pub mod kalman_rate;
pub mod noise;
pub mod odometry;
pub mod pipeline;
pub mod preintegration;
pub mod rls_rate;
pub mod stream;

pub use error::{Error, Result};
