//! The shared wire-protocol vectors (tests/vectors/vectors.txt, written by make_vectors.py): the encoder must
//! reproduce every frame byte for byte, and the decoder must decode each frame to the raw counts x sensitivity.

use speedcore::decoder::{Event, FrameDecoder, Samples};
use speedcore::encoder::{encode_receiver_status, FrameEncoder};
use speedcore::protocol::{Cfg, NodeStatus, PacketType, ReceiverStatus};

const VECTORS: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../tests/vectors/vectors.txt"
));

#[derive(Debug, Default)]
struct Vector {
    name: String,
    /// TYPE NODE SEQ T_US CFG RX_T_US
    radio: Option<[u64; 6]>,
    /// rows of 3 (g) or 6 (i: with the accelerometer; IMU every row, GYRO_ACCEL the first) raw counts
    samples: Vec<Vec<i16>>,
    status: Option<Vec<u64>>,
    rxstatus: Option<Vec<u64>>,
    frame: Vec<u8>,
}

fn numbers<T: std::str::FromStr>(fields: &[&str]) -> Vec<T>
where
    T::Err: std::fmt::Debug,
{
    fields.iter().map(|f| f.parse().unwrap()).collect()
}

fn parse() -> Vec<Vector> {
    let mut out = Vec::new();
    let mut cur: Option<Vector> = None;
    for line in VECTORS.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let v = cur.get_or_insert_with(Vector::default);
        match fields[0] {
            "vector" => v.name = fields[1].to_string(),
            "radio" => v.radio = Some(numbers::<u64>(&fields[1..]).try_into().unwrap()),
            "g" | "i" => v.samples.push(numbers(&fields[1..])),
            "status" => v.status = Some(numbers(&fields[1..])),
            "rxstatus" => v.rxstatus = Some(numbers(&fields[1..])),
            "frame" => {
                let hex = fields[1];
                v.frame = (0..hex.len())
                    .step_by(2)
                    .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
                    .collect();
            }
            "end" => out.push(cur.take().unwrap()),
            other => panic!("unknown line kind {other:?}"),
        }
    }
    assert!(cur.is_none(), "unterminated vector");
    out
}

fn node_status(f: &[u64]) -> NodeStatus {
    NodeStatus {
        battery_mv: f[0] as u16,
        reset_count: f[1] as u16,
        reset_cause: f[2] as u8,
        sensor_id: f[3] as u8,
        tx_failures: f[4] as u16,
        fifo_overflows: f[5] as u16,
        fw_version: f[6] as u8,
    }
}

fn receiver_status(f: &[u64]) -> ReceiverStatus {
    ReceiverStatus {
        uptime_ms: f[0] as u32,
        packets_rx: f[1] as u32,
        rx_overflows: f[2] as u16,
        serial_drops: f[3] as u16,
        bad_packets: f[4] as u16,
        fw_version: f[5] as u8,
        channel: f[6] as u8,
    }
}

#[test]
fn file_has_all_kinds() {
    let v = parse();
    assert_eq!(v.len(), 11);
    for t in 0..4 {
        assert!(v.iter().any(|v| v.radio.is_some_and(|r| r[0] == t)));
    }
    assert!(v
        .iter()
        .any(|v| v.radio.is_some_and(|r| r[0] == 3) && v.samples.len() == 3));
    assert!(v.iter().any(|v| v.status.is_some()));
    assert!(v.iter().any(|v| v.rxstatus.is_some()));
    assert!(v
        .iter()
        .all(|v| v.frame.last() == Some(&0) && !v.frame.is_empty()));
}

#[test]
fn encoder_reproduces_every_frame() {
    for v in parse() {
        let encoded: Vec<u8> = if let Some(r) = &v.rxstatus {
            encode_receiver_status(&receiver_status(r))
                .unwrap()
                .as_bytes()
                .to_vec()
        } else {
            let [ptype, node, seq, t_us, cfg, rx] = v.radio.unwrap();
            let cfg = Cfg::from_byte(cfg as u8).unwrap();
            let mut enc = FrameEncoder::with_cfg(node as u8, cfg).unwrap();
            enc.set_seq(seq as u16);
            match ptype {
                2 => enc.encode_status(
                    t_us as u32,
                    rx as u32,
                    &node_status(v.status.as_ref().unwrap()),
                ),
                _ => {
                    // Through the SI path: counts x sensitivity must quantise back to the same counts.
                    let gs = cfg.gyro_sensitivity_rad_s();
                    let acs = cfg.accel_sensitivity_m_s2();
                    let gyro: Vec<[f64; 3]> = v
                        .samples
                        .iter()
                        .map(|s| [0, 1, 2].map(|k| f64::from(s[k]) * gs))
                        .collect();
                    let accel: Vec<[f64; 3]> = v
                        .samples
                        .iter()
                        .filter(|s| s.len() == 6)
                        .map(|s| [3, 4, 5].map(|k| f64::from(s[k]) * acs))
                        .collect();
                    let ptype = PacketType::from_code(ptype as u8).unwrap();
                    let si = if ptype == PacketType::GyroAccel {
                        assert_eq!(accel.len(), 1, "{}", v.name);
                        enc.encode_gyro_accel(t_us as u32, rx as u32, &gyro, &accel[0])
                    } else {
                        enc.encode(
                            t_us as u32,
                            rx as u32,
                            &gyro,
                            (ptype == PacketType::Imu).then_some(&accel[..]),
                        )
                    }
                    .unwrap();
                    // And from raw counts.
                    enc.set_seq(seq as u16);
                    let rows: Vec<&[i16]> = v.samples.iter().map(|s| &s[..]).collect();
                    let raw = enc
                        .encode_counts(t_us as u32, rx as u32, ptype, &rows)
                        .unwrap();
                    assert_eq!(si.as_bytes(), raw.as_bytes(), "{}", v.name);
                    Ok(si)
                }
            }
            .unwrap()
            .as_bytes()
            .to_vec()
        };
        assert_eq!(encoded, v.frame, "vector {}", v.name);
    }
}

#[test]
fn decoder_decodes_every_frame() {
    for v in parse() {
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        dec.feed(&v.frame, &mut out);
        let events: Vec<Event> = dec.drain_events().collect();
        let st = dec.stats();
        assert_eq!(
            (st.frames_ok, st.bytes_skipped, st.bad_packets),
            (1, 0, 0),
            "{}",
            v.name
        );
        if let Some(r) = &v.rxstatus {
            assert_eq!(
                events,
                [Event::ReceiverStatus(receiver_status(r))],
                "{}",
                v.name
            );
            assert!(out.is_empty());
            continue;
        }
        let [ptype, node, seq, t_us, cfg, rx] = v.radio.unwrap();
        let cfg = Cfg::from_byte(cfg as u8).unwrap();
        if ptype == 2 {
            assert!(out.is_empty());
            assert_eq!(
                events,
                [Event::NodeStatus {
                    node: node as u8,
                    seq: seq as u16,
                    t_node_s: t_us as f64 / 1e6,
                    t_rx_s: rx as f64 / 1e6,
                    status: node_status(v.status.as_ref().unwrap()),
                }],
                "{}",
                v.name
            );
            continue;
        }
        assert!(events.is_empty());
        assert_eq!(out.len(), v.samples.len(), "{}", v.name);
        let gs = cfg.gyro_sensitivity_rad_s();
        let acs = cfg.accel_sensitivity_m_s2();
        let dt_us = 1e6 / f64::from(cfg.odr_hz()); // the fallback interval: one packet only
        for (i, s) in v.samples.iter().enumerate() {
            assert_eq!(out.node[i], node as u8);
            assert_eq!(out.seq[i], seq as u16);
            assert_eq!(out.t_rx_s[i], rx as f64 / 1e6);
            assert_eq!(out.t_node_s[i], (t_us as f64 + i as f64 * dt_us) / 1e6);
            for k in 0..3 {
                assert_eq!(
                    out.gyro_rad_s[i][k],
                    f64::from(s[k]) * gs,
                    "{} sample {i}",
                    v.name
                );
                if s.len() == 6 {
                    // IMU: every sample; GYRO_ACCEL: the first
                    assert!(ptype == 1 || (ptype == 3 && i == 0), "{}", v.name);
                    assert_eq!(
                        out.accel_m_s2[i][k],
                        f64::from(s[3 + k]) * acs,
                        "{} sample {i}",
                        v.name
                    );
                } else {
                    assert!(out.accel_m_s2[i][k].is_nan());
                }
            }
        }
    }
}

#[test]
fn all_vectors_in_one_stream_byte_by_byte() {
    let vectors = parse();
    let stream: Vec<u8> = vectors
        .iter()
        .flat_map(|v| v.frame.iter().copied())
        .collect();
    let mut dec = FrameDecoder::new();
    let mut out = Samples::new();
    for b in &stream {
        dec.feed(std::slice::from_ref(b), &mut out);
    }
    let st = dec.stats();
    assert_eq!(st.frames_ok, vectors.len() as u64);
    assert_eq!(
        st.crc_errors + st.cobs_errors + st.bad_packets + st.unknown_frames + st.bytes_skipped,
        0
    );
    assert_eq!(
        out.len(),
        vectors.iter().map(|v| v.samples.len()).sum::<usize>()
    );
    assert_eq!(st.bytes_ok, stream.len() as u64);
}
