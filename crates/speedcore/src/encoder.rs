//! Encoder of wheel-node packets and receiver frames (docs/protocol.md), for the simulator, tests and test
//! vectors. Quantises SI values to int16 counts of the configured full scale (saturating) and frames them
//! exactly like the receiver firmware: `COBS(type | body | crc16 LE) 0x00`.

use crate::cobs;
use crate::crc::crc16_ccitt;
use crate::error::{Error, Result};
use crate::protocol::{
    Cfg, NodeStatus, PacketType, RadioHeader, ReceiverStatus, FRAME_RADIO, FRAME_RECEIVER_STATUS,
    MAX_ENCODED_FRAME_LEN, MAX_GYRO_ACCEL_SAMPLES, MAX_GYRO_SAMPLES, MAX_IMU_SAMPLES, MAX_NODE_ID,
    MAX_RADIO_PACKET_LEN, MAX_RAW_FRAME_LEN, PROTOCOL_VERSION, RADIO_HEADER_LEN, RX_TIME_LEN,
};

/// One encoded serial frame (COBS plus the 0x00 delimiter), held inline: encoding never allocates.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct EncodedFrame {
    buf: [u8; MAX_ENCODED_FRAME_LEN],
    len: usize,
}

impl EncodedFrame {
    /// The frame bytes, ending with the 0x00 delimiter.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
}

impl std::fmt::Debug for EncodedFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "EncodedFrame(")?;
        for b in self.as_bytes() {
            write!(f, "{b:02x}")?;
        }
        write!(f, ")")
    }
}

impl AsRef<[u8]> for EncodedFrame {
    fn as_ref(&self) -> &[u8] {
        self.as_bytes()
    }
}

/// Frames `type | body` with its CRC and COBS. `body` must be at most `MAX_RAW_FRAME_LEN - 3` bytes.
fn frame(ftype: u8, body: &[u8]) -> Result<EncodedFrame> {
    let mut raw = [0u8; MAX_RAW_FRAME_LEN];
    let n = 1 + body.len();
    if n + 2 > MAX_RAW_FRAME_LEN {
        return Err(Error::Frame(format!(
            "frame body of {} bytes is too long",
            body.len()
        )));
    }
    raw[0] = ftype;
    raw[1..n].copy_from_slice(body);
    let crc = crc16_ccitt(&raw[..n]);
    raw[n..n + 2].copy_from_slice(&crc.to_le_bytes());
    let mut out = EncodedFrame {
        buf: [0u8; MAX_ENCODED_FRAME_LEN],
        len: 0,
    };
    // Cannot fail: the buffer holds max_encoded_len(MAX_RAW_FRAME_LEN) + 1 bytes.
    let len = cobs::encode(&raw[..n + 2], &mut out.buf[..MAX_ENCODED_FRAME_LEN - 1])
        .ok_or_else(|| Error::Frame("COBS buffer too small".into()))?;
    out.buf[len] = 0;
    out.len = len + 1;
    Ok(out)
}

/// Wraps a radio packet into a RADIO serial frame with the receiver's arrival time `rx_t_us`.
pub fn encode_radio_frame(rx_t_us: u32, packet: &[u8]) -> Result<EncodedFrame> {
    if !(RADIO_HEADER_LEN..=MAX_RADIO_PACKET_LEN).contains(&packet.len()) {
        return Err(Error::Frame(format!(
            "radio packet of {} bytes (must be 8..32)",
            packet.len()
        )));
    }
    let mut body = [0u8; RX_TIME_LEN + MAX_RADIO_PACKET_LEN];
    body[..RX_TIME_LEN].copy_from_slice(&rx_t_us.to_le_bytes());
    body[RX_TIME_LEN..RX_TIME_LEN + packet.len()].copy_from_slice(packet);
    frame(FRAME_RADIO, &body[..RX_TIME_LEN + packet.len()])
}

/// The receiver's once-a-second RECEIVER_STATUS frame.
pub fn encode_receiver_status(status: &ReceiverStatus) -> Result<EncodedFrame> {
    frame(FRAME_RECEIVER_STATUS, &status.pack())
}

/// Quantises `value / sensitivity` to int16 counts, rounding half away from zero and saturating at the full
/// scale. NaN is refused.
pub fn quantise(value: f64, sensitivity: f64) -> Result<i16> {
    if value.is_nan() {
        return Err(Error::Frame("cannot encode NaN".into()));
    }
    let counts = (value / sensitivity).round();
    // `as` saturates float-to-int conversions (and infinities) in Rust.
    Ok(counts.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16)
}

/// Writes one 3-axis sample as int16 counts of `lsb` (little endian) at `out[o..o + 6]`; returns the next offset.
fn put_sample(out: &mut [u8], o: usize, v: &[f64; 3], lsb: f64) -> Result<usize> {
    for (k, &x) in v.iter().enumerate() {
        out[o + 2 * k..o + 2 * k + 2].copy_from_slice(&quantise(x, lsb)?.to_le_bytes());
    }
    Ok(o + 6)
}

/// Encodes one wheel node's packets: keeps the node id, the sensor configuration and the sequence counter.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameEncoder {
    node: u8,
    cfg: Cfg,
    seq: u16,
}

impl FrameEncoder {
    /// An encoder for node `node` (0..=15) with full scales in dps and g and the output data rate in Hz, which
    /// must be entries of the protocol's tables.
    pub fn new(node: u8, gyro_fs_dps: u32, accel_fs_g: u32, odr_hz: u32) -> Result<Self> {
        let cfg = Cfg::from_physical(gyro_fs_dps, accel_fs_g, odr_hz).ok_or_else(|| {
            Error::Frame(format!(
                "no cfg code for gyro {gyro_fs_dps} dps, accel {accel_fs_g} g, {odr_hz} Hz \
                 (gyro 125/245/500/1000/2000, accel 2/4/8/16, odr 104/208/416/833/1660/800/400/200)"
            ))
        })?;
        Self::with_cfg(node, cfg)
    }

    /// An encoder from an explicit configuration.
    pub fn with_cfg(node: u8, cfg: Cfg) -> Result<Self> {
        if node > MAX_NODE_ID {
            return Err(Error::Frame(format!(
                "node id {node} does not fit in 4 bits (0..15)"
            )));
        }
        if Cfg::from_byte(cfg.to_byte()) != Some(cfg) {
            return Err(Error::Frame(format!("invalid cfg {cfg:?}")));
        }
        Ok(FrameEncoder { node, cfg, seq: 0 })
    }

    /// The node id.
    pub fn node(&self) -> u8 {
        self.node
    }

    /// The sensor configuration.
    pub fn cfg(&self) -> Cfg {
        self.cfg
    }

    /// The sequence number the next packet will carry.
    pub fn seq(&self) -> u16 {
        self.seq
    }

    /// Sets the sequence number of the next packet (to simulate resets or a counter near its wrap).
    pub fn set_seq(&mut self, seq: u16) {
        self.seq = seq;
    }

    fn header(&self, ptype: PacketType, t_node_us: u32) -> RadioHeader {
        RadioHeader {
            version: PROTOCOL_VERSION,
            ptype: ptype as u8,
            node: self.node,
            seq: self.seq,
            t_us: t_node_us,
            cfg: self.cfg.to_byte(),
        }
    }

    /// Packs one data packet (without framing) into `out`, returning its length. GYRO with 1..4 samples when
    /// `accel_m_s2` is `None`, IMU with 1..2 samples otherwise (same number of accelerometer samples). Does
    /// not advance `seq`.
    pub fn pack_data(
        &self,
        t_node_us: u32,
        gyro_rad_s: &[[f64; 3]],
        accel_m_s2: Option<&[[f64; 3]]>,
        out: &mut [u8; MAX_RADIO_PACKET_LEN],
    ) -> Result<usize> {
        let n = gyro_rad_s.len();
        let (ptype, max) = match accel_m_s2 {
            None => (PacketType::Gyro, MAX_GYRO_SAMPLES),
            Some(_) => (PacketType::Imu, MAX_IMU_SAMPLES),
        };
        if !(1..=max).contains(&n) {
            return Err(Error::Frame(format!(
                "{ptype:?} packet carries 1..{max} samples, got {n}"
            )));
        }
        if let Some(a) = accel_m_s2 {
            if a.len() != n {
                return Err(Error::Frame(format!(
                    "{n} gyro samples but {} accelerometer samples",
                    a.len()
                )));
            }
        }
        out[..RADIO_HEADER_LEN].copy_from_slice(&self.header(ptype, t_node_us).pack());
        let gs = self.cfg.gyro_sensitivity_rad_s();
        let as_ = self.cfg.accel_sensitivity_m_s2();
        let mut o = RADIO_HEADER_LEN;
        for (i, g) in gyro_rad_s.iter().enumerate() {
            o = put_sample(out, o, g, gs)?;
            if let Some(a) = accel_m_s2 {
                o = put_sample(out, o, &a[i], as_)?;
            }
        }
        Ok(o)
    }

    /// Packs one GYRO_ACCEL packet (without framing) into `out`, returning its length: 1..3 gyro samples and
    /// the accelerometer sample taken with the first (`g0 a0 g1 g2` on the wire). Does not advance `seq`.
    pub fn pack_gyro_accel(
        &self,
        t_node_us: u32,
        gyro_rad_s: &[[f64; 3]],
        accel_m_s2: &[f64; 3],
        out: &mut [u8; MAX_RADIO_PACKET_LEN],
    ) -> Result<usize> {
        let n = gyro_rad_s.len();
        if !(1..=MAX_GYRO_ACCEL_SAMPLES).contains(&n) {
            return Err(Error::Frame(format!(
                "GyroAccel packet carries 1..{MAX_GYRO_ACCEL_SAMPLES} gyro samples, got {n}"
            )));
        }
        out[..RADIO_HEADER_LEN]
            .copy_from_slice(&self.header(PacketType::GyroAccel, t_node_us).pack());
        let gs = self.cfg.gyro_sensitivity_rad_s();
        let as_ = self.cfg.accel_sensitivity_m_s2();
        let mut o = RADIO_HEADER_LEN;
        for (i, g) in gyro_rad_s.iter().enumerate() {
            o = put_sample(out, o, g, gs)?;
            if i == 0 {
                o = put_sample(out, o, accel_m_s2, as_)?;
            }
        }
        Ok(o)
    }

    /// One GYRO_ACCEL packet framed as the receiver sends it (see [`FrameEncoder::pack_gyro_accel`]). Advances
    /// `seq`.
    pub fn encode_gyro_accel(
        &mut self,
        t_node_us: u32,
        rx_t_us: u32,
        gyro_rad_s: &[[f64; 3]],
        accel_m_s2: &[f64; 3],
    ) -> Result<EncodedFrame> {
        let mut packet = [0u8; MAX_RADIO_PACKET_LEN];
        let len = self.pack_gyro_accel(t_node_us, gyro_rad_s, accel_m_s2, &mut packet)?;
        let frame = encode_radio_frame(rx_t_us, &packet[..len])?;
        self.seq = self.seq.wrapping_add(1);
        Ok(frame)
    }

    /// One data packet framed as the receiver sends it (see [`FrameEncoder::pack_data`]). Advances `seq`.
    pub fn encode(
        &mut self,
        t_node_us: u32,
        rx_t_us: u32,
        gyro_rad_s: &[[f64; 3]],
        accel_m_s2: Option<&[[f64; 3]]>,
    ) -> Result<EncodedFrame> {
        let mut packet = [0u8; MAX_RADIO_PACKET_LEN];
        let len = self.pack_data(t_node_us, gyro_rad_s, accel_m_s2, &mut packet)?;
        let frame = encode_radio_frame(rx_t_us, &packet[..len])?;
        self.seq = self.seq.wrapping_add(1);
        Ok(frame)
    }

    /// One data packet from raw int16 counts, one row per sample in wire order (GYRO: rows of 3; IMU: rows of
    /// 6; GYRO_ACCEL: a row of 6, gyro then accelerometer, then rows of 3), framed. Advances `seq`.
    pub fn encode_counts(
        &mut self,
        t_node_us: u32,
        rx_t_us: u32,
        ptype: PacketType,
        counts: &[&[i16]],
    ) -> Result<EncodedFrame> {
        let max = ptype.max_samples();
        let width = |i: usize| if ptype.has_accel(i) { 6 } else { 3 };
        if ptype == PacketType::Status
            || !(1..=max).contains(&counts.len())
            || counts
                .iter()
                .enumerate()
                .any(|(i, row)| row.len() != width(i))
        {
            return Err(Error::Frame(format!(
                "{ptype:?} packet needs 1..{max} rows of counts (6 where the sample has an accelerometer, else 3)"
            )));
        }
        let mut packet = [0u8; MAX_RADIO_PACKET_LEN];
        packet[..RADIO_HEADER_LEN].copy_from_slice(&self.header(ptype, t_node_us).pack());
        let mut o = RADIO_HEADER_LEN;
        for &c in counts.iter().flat_map(|row| row.iter()) {
            packet[o..o + 2].copy_from_slice(&c.to_le_bytes());
            o += 2;
        }
        let frame = encode_radio_frame(rx_t_us, &packet[..o])?;
        self.seq = self.seq.wrapping_add(1);
        Ok(frame)
    }

    /// A STATUS packet framed as the receiver sends it. Advances `seq`.
    pub fn encode_status(
        &mut self,
        t_node_us: u32,
        rx_t_us: u32,
        status: &NodeStatus,
    ) -> Result<EncodedFrame> {
        let mut packet = [0u8; RADIO_HEADER_LEN + crate::protocol::NODE_STATUS_PAYLOAD_LEN];
        packet[..RADIO_HEADER_LEN]
            .copy_from_slice(&self.header(PacketType::Status, t_node_us).pack());
        packet[RADIO_HEADER_LEN..].copy_from_slice(&status.pack());
        let frame = encode_radio_frame(rx_t_us, &packet)?;
        self.seq = self.seq.wrapping_add(1);
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantise_rounds_and_saturates() {
        let s = 0.5;
        assert_eq!(quantise(1.26, s).unwrap(), 3);
        assert_eq!(quantise(-1.26, s).unwrap(), -3);
        assert_eq!(quantise(0.25, s).unwrap(), 1); // half away from zero
        assert_eq!(quantise(1e9, s).unwrap(), i16::MAX);
        assert_eq!(quantise(-1e9, s).unwrap(), i16::MIN);
        assert_eq!(quantise(f64::INFINITY, s).unwrap(), i16::MAX);
        assert_eq!(quantise(f64::NEG_INFINITY, s).unwrap(), i16::MIN);
        assert!(quantise(f64::NAN, s).is_err());
    }

    #[test]
    fn argument_errors() {
        assert!(matches!(
            FrameEncoder::new(16, 2000, 16, 1660),
            Err(Error::Frame(_))
        ));
        assert!(matches!(
            FrameEncoder::new(0, 300, 16, 1660),
            Err(Error::Frame(_))
        ));
        assert!(matches!(
            FrameEncoder::new(0, 2000, 16, 1000),
            Err(Error::Frame(_))
        ));
        let mut e = FrameEncoder::new(1, 2000, 16, 1660).unwrap();
        assert!(e.encode(0, 0, &[], None).is_err());
        assert!(e.encode(0, 0, &[[0.0; 3]; 5], None).is_err());
        assert!(e
            .encode(0, 0, &[[0.0; 3]; 3], Some(&[[0.0; 3]; 3]))
            .is_err());
        assert!(e
            .encode(0, 0, &[[0.0; 3]; 2], Some(&[[0.0; 3]; 1]))
            .is_err());
        assert!(e.encode(0, 0, &[[f64::NAN, 0.0, 0.0]], None).is_err());
        assert!(e.encode_counts(0, 0, PacketType::Gyro, &[&[1, 2]]).is_err());
        assert!(e
            .encode_counts(0, 0, PacketType::GyroAccel, &[&[1, 2, 3]])
            .is_err());
        assert!(e
            .encode_counts(
                0,
                0,
                PacketType::GyroAccel,
                &[&[1, 2, 3, 4, 5, 6], &[1, 2, 3, 4, 5, 6]]
            )
            .is_err());
        assert!(e
            .encode_counts(0, 0, PacketType::Status, &[&[1, 2, 3]])
            .is_err());
        assert!(e.encode_gyro_accel(0, 0, &[], &[0.0; 3]).is_err());
        assert!(e
            .encode_gyro_accel(0, 0, &[[0.0; 3]; 4], &[0.0; 3])
            .is_err());
        assert!(e
            .encode_gyro_accel(0, 0, &[[0.0; 3]], &[f64::NAN, 0.0, 0.0])
            .is_err());
        assert_eq!(e.seq(), 0, "failed encodes must not advance seq");
        assert!(encode_radio_frame(0, &[0u8; 7]).is_err());
        assert!(encode_radio_frame(0, &[0u8; 33]).is_err());
    }

    #[test]
    fn gyro_accel_layout_and_counts_path_agree() {
        let e = FrameEncoder::new(2, 2000, 16, 1660).unwrap();
        let gs = e.cfg().gyro_sensitivity_rad_s();
        let acs = e.cfg().accel_sensitivity_m_s2();
        let g = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [-7.0, -8.0, -9.0]].map(|r| r.map(|c| c * gs));
        let a = [100.0, -200.0, 32767.0].map(|c| c * acs);
        let mut out = [0u8; MAX_RADIO_PACKET_LEN];
        for n in 1..=3 {
            let len = e.pack_gyro_accel(77, &g[..n], &a, &mut out).unwrap();
            assert_eq!(len, PacketType::GyroAccel.packet_len(n));
            assert_eq!(out[0], (1 << 6) | (3 << 4) | 2);
            let words: Vec<i16> = out[8..len]
                .chunks_exact(2)
                .map(|b| i16::from_le_bytes([b[0], b[1]]))
                .collect();
            let want = [1, 2, 3, 100, -200, 32767, 4, 5, 6, -7, -8, -9];
            assert_eq!(words, want[..6 + 3 * (n - 1)]);
        }
        let mut e2 = e.clone();
        let si = e2.clone().encode_gyro_accel(77, 99, &g, &a).unwrap();
        let raw = e2
            .encode_counts(
                77,
                99,
                PacketType::GyroAccel,
                &[&[1, 2, 3, 100, -200, 32767], &[4, 5, 6], &[-7, -8, -9]],
            )
            .unwrap();
        assert_eq!(si, raw);
    }

    #[test]
    fn frame_lengths_and_seq() {
        let mut e = FrameEncoder::new(0, 2000, 16, 1660).unwrap();
        e.set_seq(65535);
        let f = e.encode(123, 456, &[[0.1, -0.2, 0.3]; 4], None).unwrap();
        assert!(f.as_bytes().len() <= MAX_ENCODED_FRAME_LEN);
        assert_eq!(*f.as_bytes().last().unwrap(), 0);
        assert_eq!(f.as_bytes().iter().filter(|&&b| b == 0).count(), 1);
        assert_eq!(e.seq(), 0, "seq wraps");
        let f = e
            .encode(
                123,
                456,
                &[[0.1, -0.2, 0.3]; 2],
                Some(&[[9.8, 0.0, -1.0]; 2]),
            )
            .unwrap();
        assert!(f.as_bytes().len() <= MAX_ENCODED_FRAME_LEN);
        assert_eq!(e.seq(), 1);
        let f = e
            .encode_gyro_accel(123, 456, &[[0.1, -0.2, 0.3]; 3], &[9.8, 0.0, -1.0])
            .unwrap();
        assert!(f.as_bytes().len() <= MAX_ENCODED_FRAME_LEN);
        assert_eq!(e.seq(), 2);
        let f = e.encode_status(1, 2, &NodeStatus::default()).unwrap();
        assert_eq!(f.as_bytes().len(), 28);
        assert_eq!(e.seq(), 3);
        let r = encode_receiver_status(&ReceiverStatus::default()).unwrap();
        assert_eq!(r.as_bytes().len(), 21);
    }
}
