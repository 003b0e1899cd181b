//! Wire protocol v1 (docs/protocol.md): constants, packet and frame types, the `cfg` code tables with their
//! sensitivities in SI units, header parse/pack and u32 clock unwrapping. Pure data, no state.

use std::f64::consts::PI;

/// Protocol version carried in `hdr` bits 7..6 of every radio packet.
pub const PROTOCOL_VERSION: u8 = 1;

/// Serial frame type: a radio packet with the receiver's arrival time.
pub const FRAME_RADIO: u8 = 0x01;
/// Serial frame type: the receiver's once-a-second status.
pub const FRAME_RECEIVER_STATUS: u8 = 0x02;

/// Radio packet header length (hdr, seq, t_us, cfg).
pub const RADIO_HEADER_LEN: usize = 8;
/// The nRF24L01 payload limit.
pub const MAX_RADIO_PACKET_LEN: usize = 32;
/// Length of the STATUS payload.
pub const NODE_STATUS_PAYLOAD_LEN: usize = 11;
/// Length of a RECEIVER_STATUS body: the fields of docs/protocol.md, 16 bytes (`tests/vectors/` and the firmware
/// send 16).
pub const RECEIVER_STATUS_BODY_LEN: usize = 16;
/// Longest RECEIVER_STATUS body a decoder accepts: fields may only ever be appended, so extra trailing bytes
/// are ignored.
pub const MAX_RECEIVER_STATUS_BODY_LEN: usize = 32;
/// Length of the `rx_t_us` prefix of a RADIO body.
pub const RX_TIME_LEN: usize = 4;
/// Largest raw frame: type + rx_t_us + radio packet + crc = 39 bytes.
pub const MAX_RAW_FRAME_LEN: usize = 1 + RX_TIME_LEN + MAX_RADIO_PACKET_LEN + 2;
/// Largest COBS-encoded frame including its 0x00 delimiter (41 bytes).
pub const MAX_ENCODED_FRAME_LEN: usize = crate::cobs::max_encoded_len(MAX_RAW_FRAME_LEN) + 1;
/// Decoders treat a run of more bytes than this between delimiters as garbage.
pub const MAX_FRAME_RUN: usize = 64;
/// Gyro samples per GYRO packet, at most.
pub const MAX_GYRO_SAMPLES: usize = 4;
/// Samples per IMU packet, at most.
pub const MAX_IMU_SAMPLES: usize = 2;
/// Gyro samples per GYRO_ACCEL packet, at most (the accelerometer sample goes with the first).
pub const MAX_GYRO_ACCEL_SAMPLES: usize = 3;
/// Highest node id (4 bits).
pub const MAX_NODE_ID: u8 = 15;
/// Number of distinct node ids.
pub const NODE_COUNT: usize = 16;

/// Standard gravity, m/s^2 (accelerometer full scales are in g).
pub const STANDARD_GRAVITY_M_S2: f64 = 9.806_65;

/// Radio packet type (`hdr` bits 5..4). All four codes are defined (GYRO_ACCEL, code 3, since firmware 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PacketType {
    /// n x (gx, gy, gz), n = 1..4.
    Gyro = 0,
    /// n x (gx, gy, gz, ax, ay, az), n = 1..2.
    Imu = 1,
    /// Node status (battery, resets, ...).
    Status = 2,
    /// (gx, gy, gz, ax, ay, az) of sample 0, then (n - 1) x (gx, gy, gz), n = 1..3: the accelerometer on the
    /// first sample only (the LSM6DS33 FIFO with the accelerometer decimated by 3).
    GyroAccel = 3,
}

impl PacketType {
    /// The type of a 2-bit code (`None` only for codes above 3).
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(PacketType::Gyro),
            1 => Some(PacketType::Imu),
            2 => Some(PacketType::Status),
            3 => Some(PacketType::GyroAccel),
            _ => None,
        }
    }

    /// Bytes per sample in the payload (0 for status); GYRO_ACCEL: per gyro sample, see [`Self::extra_len`].
    pub const fn sample_len(self) -> usize {
        match self {
            PacketType::Gyro | PacketType::GyroAccel => 6,
            PacketType::Imu => 12,
            PacketType::Status => 0,
        }
    }

    /// Payload bytes besides the samples: the one accelerometer sample of a GYRO_ACCEL packet (after the first
    /// gyro sample), 0 for the other types.
    pub const fn extra_len(self) -> usize {
        match self {
            PacketType::GyroAccel => 6,
            _ => 0,
        }
    }

    /// Most samples a packet of this type carries.
    pub const fn max_samples(self) -> usize {
        match self {
            PacketType::Gyro => MAX_GYRO_SAMPLES,
            PacketType::Imu => MAX_IMU_SAMPLES,
            PacketType::GyroAccel => MAX_GYRO_ACCEL_SAMPLES,
            PacketType::Status => 0,
        }
    }

    /// Whether sample `i` of a packet of this type carries an accelerometer sample.
    pub const fn has_accel(self, i: usize) -> bool {
        match self {
            PacketType::Imu => true,
            PacketType::GyroAccel => i == 0,
            _ => false,
        }
    }

    /// Number of samples of a packet of total length `len`, or `None` if the length is invalid for the type.
    pub fn samples_in(self, len: usize) -> Option<usize> {
        match self {
            PacketType::Status => (len == RADIO_HEADER_LEN + NODE_STATUS_PAYLOAD_LEN).then_some(0),
            _ => {
                let payload = len
                    .checked_sub(RADIO_HEADER_LEN)?
                    .checked_sub(self.extra_len())?;
                let per = self.sample_len();
                let n = payload / per;
                (payload % per == 0 && (1..=self.max_samples()).contains(&n)).then_some(n)
            }
        }
    }

    /// Total packet length for `n` samples (not checked against [`Self::max_samples`]).
    pub const fn packet_len(self, n: usize) -> usize {
        match self {
            PacketType::Status => RADIO_HEADER_LEN + NODE_STATUS_PAYLOAD_LEN,
            _ => RADIO_HEADER_LEN + self.extra_len() + n * self.sample_len(),
        }
    }
}

/// Gyro full scales: (code, range in dps, sensitivity in mdps/LSB), `cfg` bits 2..0.
pub const GYRO_FULL_SCALES: [(u8, u32, f64); 5] = [
    (0, 125, 4.375),
    (1, 245, 8.75),
    (2, 500, 17.50),
    (3, 1000, 35.0),
    (4, 2000, 70.0),
];
/// Accelerometer full scales: (code, range in g, sensitivity in mg/LSB), `cfg` bits 4..3.
pub const ACCEL_FULL_SCALES: [(u8, u32, f64); 4] =
    [(0, 2, 0.061), (1, 4, 0.122), (2, 8, 0.244), (3, 16, 0.488)];
/// Output data rates: (code, Hz), `cfg` bits 7..5 (codes 5..7 are the L3GD20H rates).
pub const OUTPUT_DATA_RATES: [(u8, u32); 8] = [
    (0, 104),
    (1, 208),
    (2, 416),
    (3, 833),
    (4, 1660),
    (5, 800),
    (6, 400),
    (7, 200),
];

/// rad/s per LSB of each gyro full-scale code (index = code); counts x sensitivity x pi / 180.
pub const GYRO_SENSITIVITY_RAD_S: [f64; 5] = [
    4.375e-3 * PI / 180.0,
    8.75e-3 * PI / 180.0,
    17.50e-3 * PI / 180.0,
    35.0e-3 * PI / 180.0,
    70.0e-3 * PI / 180.0,
];
/// m/s^2 per LSB of each accelerometer full-scale code (index = code).
pub const ACCEL_SENSITIVITY_M_S2: [f64; 4] = [
    0.061e-3 * STANDARD_GRAVITY_M_S2,
    0.122e-3 * STANDARD_GRAVITY_M_S2,
    0.244e-3 * STANDARD_GRAVITY_M_S2,
    0.488e-3 * STANDARD_GRAVITY_M_S2,
];

/// The `cfg` byte: sensor configuration carried in every radio packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Cfg {
    /// Gyro full-scale code 0..=4.
    pub gyro_fs: u8,
    /// Accelerometer full-scale code 0..=3.
    pub accel_fs: u8,
    /// Output data rate code 0..=7.
    pub odr: u8,
}

impl Cfg {
    /// Parses a `cfg` byte; `None` if the gyro full-scale code is reserved (5..7), which makes the packet bad.
    pub fn from_byte(byte: u8) -> Option<Self> {
        let gyro_fs = byte & 0x07;
        (usize::from(gyro_fs) < GYRO_SENSITIVITY_RAD_S.len()).then_some(Cfg {
            gyro_fs,
            accel_fs: (byte >> 3) & 0x03,
            odr: byte >> 5,
        })
    }

    /// The configuration for full scales in dps and g and a rate in Hz; `None` if one is not in the tables.
    pub fn from_physical(gyro_fs_dps: u32, accel_fs_g: u32, odr_hz: u32) -> Option<Self> {
        let gyro_fs = GYRO_FULL_SCALES.iter().find(|e| e.1 == gyro_fs_dps)?.0;
        let accel_fs = ACCEL_FULL_SCALES.iter().find(|e| e.1 == accel_fs_g)?.0;
        let odr = OUTPUT_DATA_RATES.iter().find(|e| e.1 == odr_hz)?.0;
        Some(Cfg {
            gyro_fs,
            accel_fs,
            odr,
        })
    }

    /// The `cfg` byte.
    pub const fn to_byte(self) -> u8 {
        (self.gyro_fs & 0x07) | ((self.accel_fs & 0x03) << 3) | ((self.odr & 0x07) << 5)
    }

    /// Gyro sensitivity, rad/s per LSB.
    pub fn gyro_sensitivity_rad_s(self) -> f64 {
        GYRO_SENSITIVITY_RAD_S[usize::from(self.gyro_fs.min(4))]
    }

    /// Accelerometer sensitivity, m/s^2 per LSB.
    pub fn accel_sensitivity_m_s2(self) -> f64 {
        ACCEL_SENSITIVITY_M_S2[usize::from(self.accel_fs & 0x03)]
    }

    /// Gyro full-scale range, dps.
    pub fn gyro_range_dps(self) -> u32 {
        GYRO_FULL_SCALES[usize::from(self.gyro_fs.min(4))].1
    }

    /// Accelerometer full-scale range, g.
    pub fn accel_range_g(self) -> u32 {
        ACCEL_FULL_SCALES[usize::from(self.accel_fs & 0x03)].1
    }

    /// Output data rate, Hz.
    pub fn odr_hz(self) -> u32 {
        OUTPUT_DATA_RATES[usize::from(self.odr & 0x07)].1
    }
}

/// The 8-byte radio packet header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RadioHeader {
    /// Protocol version (`hdr` bits 7..6).
    pub version: u8,
    /// Packet type code (`hdr` bits 5..4): [`PacketType`].
    pub ptype: u8,
    /// Node id (`hdr` bits 3..0): 0 = left, 1 = right.
    pub node: u8,
    /// Per-node packet counter.
    pub seq: u16,
    /// Node `micros()` of the first sample (status: time of sending).
    pub t_us: u32,
    /// Raw `cfg` byte.
    pub cfg: u8,
}

impl RadioHeader {
    /// Parses the first 8 bytes of `packet`; `None` if it is shorter.
    #[inline]
    pub fn parse(packet: &[u8]) -> Option<Self> {
        let h: &[u8; RADIO_HEADER_LEN] = packet.get(..RADIO_HEADER_LEN)?.try_into().ok()?;
        Some(RadioHeader {
            version: h[0] >> 6,
            ptype: (h[0] >> 4) & 0x03,
            node: h[0] & 0x0F,
            seq: u16::from_le_bytes([h[1], h[2]]),
            t_us: u32::from_le_bytes([h[3], h[4], h[5], h[6]]),
            cfg: h[7],
        })
    }

    /// The 8 header bytes.
    pub fn pack(&self) -> [u8; RADIO_HEADER_LEN] {
        let mut h = [0u8; RADIO_HEADER_LEN];
        h[0] = ((self.version & 0x03) << 6) | ((self.ptype & 0x03) << 4) | (self.node & 0x0F);
        h[1..3].copy_from_slice(&self.seq.to_le_bytes());
        h[3..7].copy_from_slice(&self.t_us.to_le_bytes());
        h[7] = self.cfg;
        h
    }
}

/// Payload of a STATUS packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NodeStatus {
    /// Battery voltage, mV.
    pub battery_mv: u16,
    /// Number of resets the node has counted (EEPROM).
    pub reset_count: u16,
    /// MCUSR bits of the last reset.
    pub reset_cause: u8,
    /// Sensor WHO_AM_I (0x69 LSM6DS33, 0xD7 L3GD20H).
    pub sensor_id: u8,
    /// Packets dropped after the last radio retry.
    pub tx_failures: u16,
    /// Sensor FIFO overflows.
    pub fifo_overflows: u16,
    /// Firmware version.
    pub fw_version: u8,
}

impl NodeStatus {
    /// Parses the 11-byte payload.
    pub fn parse(p: &[u8]) -> Option<Self> {
        let p: &[u8; NODE_STATUS_PAYLOAD_LEN] =
            p.get(..NODE_STATUS_PAYLOAD_LEN)?.try_into().ok()?;
        Some(NodeStatus {
            battery_mv: u16::from_le_bytes([p[0], p[1]]),
            reset_count: u16::from_le_bytes([p[2], p[3]]),
            reset_cause: p[4],
            sensor_id: p[5],
            tx_failures: u16::from_le_bytes([p[6], p[7]]),
            fifo_overflows: u16::from_le_bytes([p[8], p[9]]),
            fw_version: p[10],
        })
    }

    /// The 11 payload bytes.
    pub fn pack(&self) -> [u8; NODE_STATUS_PAYLOAD_LEN] {
        let mut p = [0u8; NODE_STATUS_PAYLOAD_LEN];
        p[0..2].copy_from_slice(&self.battery_mv.to_le_bytes());
        p[2..4].copy_from_slice(&self.reset_count.to_le_bytes());
        p[4] = self.reset_cause;
        p[5] = self.sensor_id;
        p[6..8].copy_from_slice(&self.tx_failures.to_le_bytes());
        p[8..10].copy_from_slice(&self.fifo_overflows.to_le_bytes());
        p[10] = self.fw_version;
        p
    }
}

/// Body of a RECEIVER_STATUS frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReceiverStatus {
    /// Receiver uptime, ms.
    pub uptime_ms: u32,
    /// Radio packets received.
    pub packets_rx: u32,
    /// Radio FIFO full events.
    pub rx_overflows: u16,
    /// Packets dropped because the UART buffer was full.
    pub serial_drops: u16,
    /// Packets of wrong length or version seen by the receiver.
    pub bad_packets: u16,
    /// Receiver firmware version.
    pub fw_version: u8,
    /// nRF24 channel.
    pub channel: u8,
}

impl ReceiverStatus {
    /// Parses a body of 16 to 32 bytes (bytes after the 16th are later additions and ignored).
    pub fn parse(b: &[u8]) -> Option<Self> {
        if b.len() > MAX_RECEIVER_STATUS_BODY_LEN {
            return None;
        }
        let b: &[u8; RECEIVER_STATUS_BODY_LEN] =
            b.get(..RECEIVER_STATUS_BODY_LEN)?.try_into().ok()?;
        Some(ReceiverStatus {
            uptime_ms: u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            packets_rx: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            rx_overflows: u16::from_le_bytes([b[8], b[9]]),
            serial_drops: u16::from_le_bytes([b[10], b[11]]),
            bad_packets: u16::from_le_bytes([b[12], b[13]]),
            fw_version: b[14],
            channel: b[15],
        })
    }

    /// The 16 body bytes.
    pub fn pack(&self) -> [u8; RECEIVER_STATUS_BODY_LEN] {
        let mut b = [0u8; RECEIVER_STATUS_BODY_LEN];
        b[0..4].copy_from_slice(&self.uptime_ms.to_le_bytes());
        b[4..8].copy_from_slice(&self.packets_rx.to_le_bytes());
        b[8..10].copy_from_slice(&self.rx_overflows.to_le_bytes());
        b[10..12].copy_from_slice(&self.serial_drops.to_le_bytes());
        b[12..14].copy_from_slice(&self.bad_packets.to_le_bytes());
        b[14] = self.fw_version;
        b[15] = self.channel;
        b
    }
}

/// The signed difference `b - a` of two u32 clock readings, taking the shorter way round the wrap
/// (valid while the true difference is within +-35.8 min for a micros() clock).
#[inline]
pub const fn wrapping_delta_u32(a: u32, b: u32) -> i64 {
    b.wrapping_sub(a) as i32 as i64
}

/// The difference `b - a` of two u32 clock readings, choosing the multiple of 2^32 that brings it closest to
/// `expected` (an estimate of the true elapsed time from another clock). With `expected = 0` this is
/// [`wrapping_delta_u32`].
#[inline]
pub fn delta_near_u32(a: u32, b: u32, expected: i64) -> i64 {
    const SPAN: i64 = 1 << 32;
    let raw = i64::from(b.wrapping_sub(a)); // 0 .. 2^32
    let k = (expected - raw + SPAN / 2).div_euclid(SPAN);
    raw + k * SPAN
}

/// Unwraps a u32 counter that wraps (micros()) into a monotone-ish i64, assuming successive readings are less
/// than half a wrap apart.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Unwrapper {
    last: Option<(u32, i64)>,
}

impl Unwrapper {
    /// A fresh unwrapper: the first reading is taken as is.
    pub const fn new() -> Self {
        Unwrapper { last: None }
    }

    /// The unwrapped value of `raw`.
    #[inline]
    pub fn unwrap(&mut self, raw: u32) -> i64 {
        let value = match self.last {
            None => i64::from(raw),
            Some((last_raw, last_value)) => last_value + wrapping_delta_u32(last_raw, raw),
        };
        self.last = Some((raw, value));
        value
    }

    /// The last unwrapped value, if any.
    pub fn last(&self) -> Option<i64> {
        self.last.map(|(_, v)| v)
    }

    /// Forgets the history.
    pub fn reset(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cfg_roundtrip_and_tables() {
        for byte in 0..=255u8 {
            match Cfg::from_byte(byte) {
                Some(cfg) => {
                    assert!(byte & 7 <= 4);
                    assert_eq!(cfg.to_byte(), byte);
                }
                None => assert!(byte & 7 >= 5),
            }
        }
        let cfg = Cfg::from_physical(2000, 16, 1660).unwrap();
        assert_eq!(cfg.to_byte(), (4 << 5) | (3 << 3) | 4);
        assert_eq!(
            (cfg.gyro_range_dps(), cfg.accel_range_g(), cfg.odr_hz()),
            (2000, 16, 1660)
        );
        assert!(Cfg::from_physical(250, 16, 1660).is_none());
        assert!(Cfg::from_physical(2000, 3, 1660).is_none());
        assert!(Cfg::from_physical(2000, 16, 1000).is_none());
        // 70 mdps/LSB at 2000 dps: 32767 counts is about 2293.7 dps.
        let full = 32767.0 * cfg.gyro_sensitivity_rad_s();
        assert!((full.to_degrees() - 2293.69).abs() < 0.01);
        let g = 32767.0 * cfg.accel_sensitivity_m_s2() / STANDARD_GRAVITY_M_S2;
        assert!((g - 15.99).abs() < 0.01);
    }

    #[test]
    fn packet_lengths() {
        assert_eq!(PacketType::Gyro.samples_in(14), Some(1));
        assert_eq!(PacketType::Gyro.samples_in(32), Some(4));
        assert_eq!(PacketType::Gyro.samples_in(8), None);
        assert_eq!(PacketType::Gyro.samples_in(15), None);
        assert_eq!(PacketType::Gyro.samples_in(38), None);
        assert_eq!(PacketType::Imu.samples_in(20), Some(1));
        assert_eq!(PacketType::Imu.samples_in(32), Some(2));
        assert_eq!(PacketType::Imu.samples_in(26), None);
        assert_eq!(PacketType::Status.samples_in(19), Some(0));
        assert_eq!(PacketType::Status.samples_in(20), None);
        assert_eq!(PacketType::from_code(3), Some(PacketType::GyroAccel));
        assert_eq!(PacketType::from_code(4), None);
        // GYRO_ACCEL: 8 + 6 (accelerometer) + 6 n
        assert_eq!(PacketType::GyroAccel.samples_in(20), Some(1));
        assert_eq!(PacketType::GyroAccel.samples_in(26), Some(2));
        assert_eq!(PacketType::GyroAccel.samples_in(32), Some(3));
        for bad in [8, 13, 14, 15, 21, 31, 38] {
            assert_eq!(PacketType::GyroAccel.samples_in(bad), None, "{bad}");
        }
        for ptype in [PacketType::Gyro, PacketType::Imu, PacketType::GyroAccel] {
            for n in 1..=ptype.max_samples() {
                assert_eq!(ptype.samples_in(ptype.packet_len(n)), Some(n));
                assert!(ptype.packet_len(n) <= MAX_RADIO_PACKET_LEN);
            }
        }
        assert!(PacketType::GyroAccel.has_accel(0) && !PacketType::GyroAccel.has_accel(1));
        assert!(PacketType::Imu.has_accel(1) && !PacketType::Gyro.has_accel(0));
        assert_eq!(MAX_RAW_FRAME_LEN, 39);
        assert_eq!(MAX_ENCODED_FRAME_LEN, 41);
    }

    #[test]
    fn header_roundtrip() {
        let h = RadioHeader {
            version: 1,
            ptype: 2,
            node: 13,
            seq: 0xBEEF,
            t_us: 0xDEAD_BEEF,
            cfg: 0x9C,
        };
        let bytes = h.pack();
        assert_eq!(bytes[0], 0x40 | 0x20 | 13);
        assert_eq!(RadioHeader::parse(&bytes), Some(h));
        assert_eq!(RadioHeader::parse(&bytes[..7]), None);
    }

    #[test]
    fn status_roundtrip() {
        let s = NodeStatus {
            battery_mv: 3712,
            reset_count: 3,
            reset_cause: 2,
            sensor_id: 0x69,
            tx_failures: 12,
            fifo_overflows: 7,
            fw_version: 1,
        };
        assert_eq!(NodeStatus::parse(&s.pack()), Some(s));
        let r = ReceiverStatus {
            uptime_ms: 61000,
            packets_rx: 50123,
            rx_overflows: 1,
            serial_drops: 2,
            bad_packets: 3,
            fw_version: 1,
            channel: 76,
        };
        assert_eq!(ReceiverStatus::parse(&r.pack()), Some(r));
        assert_eq!(ReceiverStatus::parse(&r.pack()[..15]), None);
        let mut longer = r.pack().to_vec();
        longer.extend_from_slice(&[9, 9]);
        assert_eq!(ReceiverStatus::parse(&longer), Some(r));
        assert_eq!(ReceiverStatus::parse(&[0u8; 33]), None);
    }

    #[test]
    fn wrap_deltas() {
        assert_eq!(wrapping_delta_u32(0xFFFF_FFF0, 0x10), 0x20);
        assert_eq!(wrapping_delta_u32(0x10, 0xFFFF_FFF0), -0x20);
        assert_eq!(delta_near_u32(0xFFFF_FFF0, 0x10, 0), 0x20);
        assert_eq!(delta_near_u32(0x10, 0xFFFF_FFF0, 0), -0x20);
        // A 3-hour gap: the receiver clock says about 10.8e9 us elapsed.
        let elapsed: i64 = 10_800_000_000;
        let a = 123u32;
        let b = (123 + elapsed as u64 % (1 << 32)) as u32;
        assert_eq!(delta_near_u32(a, b, elapsed + 5_000), elapsed);
        let mut u = Unwrapper::new();
        assert_eq!(u.unwrap(0xFFFF_FF00), 0xFFFF_FF00);
        assert_eq!(u.unwrap(0x100), 0x1_0000_0100);
        assert_eq!(u.unwrap(0xF0), 0x1_0000_00F0);
        assert_eq!(u.last(), Some(0x1_0000_00F0));
        u.reset();
        assert_eq!(u.last(), None);
    }
}
