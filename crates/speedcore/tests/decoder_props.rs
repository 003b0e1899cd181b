//! Properties of the streaming decoder (proptest):
//! - arbitrary bytes never panic and the counters stay consistent;
//! - a valid stream split into arbitrary chunks decodes exactly as in one feed;
//! - with bit flips, dropped bytes and inserted garbage, no corrupted frame is accepted (every decoded packet is
//!   one that was encoded, in order) and every frame after the damage whose preceding delimiter survived is
//!   decoded (resynchronisation within one frame).
//!
//! The damage properties run with a fixed RNG seed: CRC-16 detects every 1-, 2- and 3-bit error and every odd
//! number of bit errors in these short frames, but other damage (a broken COBS code byte, dropped or inserted
//! bytes) escapes it with probability about 2^-16, so a random seed could in rare runs find a collision
//! that is a property of CRC-16, not a decoder bug. `damage_statistics` (ignored; run with --ignored) measures
//! that rate over a million damaged frames; `make bench` runs it.

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use speedcore::decoder::{Event, FrameDecoder, Samples, Stats};
use speedcore::encoder::{encode_receiver_status, FrameEncoder};
use speedcore::protocol::{Cfg, NodeStatus, PacketType, ReceiverStatus};

fn decode_chunks(chunks: &[&[u8]]) -> (Samples, Vec<Event>, Stats, usize) {
    let mut dec = FrameDecoder::new();
    let mut out = Samples::new();
    let mut events = Vec::new();
    for c in chunks {
        let before = out.len();
        let n = dec.feed(c, &mut out);
        assert_eq!(n, out.len() - before);
        events.extend(dec.drain_events());
    }
    (out, events, *dec.stats(), dec.pending_len())
}

fn check_counters(st: &Stats, out: &Samples, pending: usize, fed: usize) {
    assert_eq!(st.bytes_in, fed as u64);
    assert_eq!(
        st.bytes_in,
        st.bytes_ok + st.bytes_skipped + pending as u64,
        "{st:?}"
    );
    assert!(pending <= 64);
    assert_eq!(st.samples, out.len() as u64);
    assert!(st.frames_ok >= st.bad_packets + st.unknown_frames);
    assert!(st.packets_lost >= st.gap_events);
    // every frame is at least 1 byte plus its delimiter
    assert!(st.bytes_ok >= 2 * st.frames_ok);
    assert!(st.bytes_skipped >= st.crc_errors + st.cobs_errors);
    assert_eq!(out.t_node_s.len(), out.len());
    assert_eq!(out.gyro_rad_s.len(), out.len());
    assert_eq!(out.accel_m_s2.len(), out.len());
    assert!(out
        .gyro_rad_s
        .iter()
        .flatten()
        .all(|v| v.is_finite() && v.abs() < 40.1));
}

/// Splits `data` at the given cut points (taken modulo the length).
fn split<'a>(data: &'a [u8], cuts: &[usize]) -> Vec<&'a [u8]> {
    let mut cuts: Vec<usize> = cuts
        .iter()
        .map(|c| {
            if data.is_empty() {
                0
            } else {
                c % (data.len() + 1)
            }
        })
        .collect();
    cuts.push(0);
    cuts.push(data.len());
    cuts.sort_unstable();
    cuts.windows(2).map(|w| &data[w[0]..w[1]]).collect()
}

/// One packet of the generated streams.
#[derive(Debug, Clone)]
enum Op {
    /// GYRO (rows of 3), IMU (rows of 6) or GYRO_ACCEL (a row of 6, then rows of 3) counts.
    Data {
        node: u8,
        ptype: PacketType,
        rows: Vec<Vec<i16>>,
    },
    Status {
        node: u8,
        reset_count: u16,
    },
    Receiver {
        uptime_ms: u32,
    },
    /// The node's seq jumps forward by 1..=n extra (lost packets) or back (reset-like).
    SeqJump {
        node: u8,
        by: i32,
    },
    /// Repeat the previous frame byte for byte.
    Repeat,
}

fn op() -> impl Strategy<Value = Op> {
    let row3 = prop::collection::vec(any::<i16>(), 3);
    let row6 = prop::collection::vec(any::<i16>(), 6);
    prop_oneof![
        8 => (0..3u8, prop::collection::vec(row3.clone(), 1..=4))
            .prop_map(|(node, rows)| Op::Data { node, ptype: PacketType::Gyro, rows }),
        3 => (0..3u8, prop::collection::vec(row6.clone(), 1..=2))
            .prop_map(|(node, rows)| Op::Data { node, ptype: PacketType::Imu, rows }),
        6 => (0..3u8, row6, prop::collection::vec(row3, 0..=2)).prop_map(|(node, first, rest)| Op::Data {
            node,
            ptype: PacketType::GyroAccel,
            rows: std::iter::once(first).chain(rest).collect(),
        }),
        1 => (0..3u8, 0..4u16).prop_map(|(node, reset_count)| Op::Status { node, reset_count }),
        1 => any::<u32>().prop_map(|uptime_ms| Op::Receiver { uptime_ms }),
        1 => (0..3u8, -70..40i32).prop_map(|(node, by)| Op::SeqJump { node, by }),
        1 => Just(Op::Repeat),
    ]
}

/// Encodes the ops into frames (one Vec per frame) with plausible clocks.
fn encode_ops(ops: &[Op], t0: u32) -> Vec<Vec<u8>> {
    let cfgs = [
        Cfg::from_physical(2000, 16, 1660).unwrap(),
        Cfg::from_physical(500, 4, 833).unwrap(),
    ];
    let mut encs: Vec<FrameEncoder> = (0..3u8)
        .map(|n| FrameEncoder::with_cfg(n, cfgs[usize::from(n % 2)]).unwrap())
        .collect();
    let mut t_us = [t0, t0.wrapping_add(777), t0.wrapping_add(31_000)];
    let mut rx_us = t0.wrapping_add(5000);
    let mut frames: Vec<Vec<u8>> = Vec::new();
    for op in ops {
        rx_us = rx_us.wrapping_add(1200);
        let f = match op {
            Op::Data { node, ptype, rows } => {
                let n = usize::from(*node);
                let rows: Vec<&[i16]> = rows.iter().map(|r| &r[..]).collect();
                let f = encs[n]
                    .encode_counts(t_us[n], rx_us, *ptype, &rows)
                    .unwrap();
                t_us[n] = t_us[n].wrapping_add(602 * rows.len() as u32);
                f.as_bytes().to_vec()
            }
            Op::Status { node, reset_count } => {
                let n = usize::from(*node);
                let st = NodeStatus {
                    battery_mv: 3700,
                    reset_count: *reset_count,
                    ..Default::default()
                };
                encs[n]
                    .encode_status(t_us[n], rx_us, &st)
                    .unwrap()
                    .as_bytes()
                    .to_vec()
            }
            Op::Receiver { uptime_ms } => {
                let st = ReceiverStatus {
                    uptime_ms: *uptime_ms,
                    channel: 76,
                    ..Default::default()
                };
                encode_receiver_status(&st).unwrap().as_bytes().to_vec()
            }
            Op::SeqJump { node, by } => {
                let e = &mut encs[usize::from(*node)];
                e.set_seq(e.seq().wrapping_add(*by as u16));
                if *by < 0 {
                    t_us[usize::from(*node)] = 100_000; // a reset: the node clock restarts
                }
                continue;
            }
            Op::Repeat => match frames.last() {
                Some(f) => f.clone(),
                None => continue,
            },
        };
        frames.push(f);
    }
    frames
}

proptest! {
    #![proptest_config(Config { cases: 512, failure_persistence: None, ..Config::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..2048),
                                   cuts in prop::collection::vec(any::<usize>(), 0..8)) {
        let (out, events, st, pending) = decode_chunks(&[&data]);
        check_counters(&st, &out, pending, data.len());
        // and chunking does not matter even for garbage
        let (out2, events2, st2, pending2) = decode_chunks(&split(&data, &cuts));
        prop_assert!(out.bitwise_eq(&out2));
        prop_assert_eq!(events, events2);
        prop_assert_eq!(st, st2);
        prop_assert_eq!(pending, pending2);
    }

    /// Bytes that look like frames: mostly small non-zero values and delimiters, so COBS and lengths often work
    /// out and the CRC and packet checks are reached.
    #[test]
    fn frame_like_bytes_never_panic(data in prop::collection::vec(prop_oneof![4 => 1..48u8, 1 => Just(0u8), 1 => any::<u8>()], 0..4096)) {
        let (out, _, st, pending) = decode_chunks(&[&data]);
        check_counters(&st, &out, pending, data.len());
    }

    #[test]
    fn valid_stream_any_chunking(ops in prop::collection::vec(op(), 1..120),
                                 t0 in any::<u32>(),
                                 cuts in prop::collection::vec(any::<usize>(), 0..40)) {
        let frames = encode_ops(&ops, t0);
        let stream: Vec<u8> = frames.concat();
        let (out, events, st, pending) = decode_chunks(&[&stream]);
        check_counters(&st, &out, pending, stream.len());
        prop_assert_eq!(pending, 0);
        prop_assert_eq!(st.frames_ok, frames.len() as u64);
        prop_assert_eq!(st.bytes_skipped + st.crc_errors + st.cobs_errors + st.bad_packets + st.unknown_frames, 0);
        let (out2, events2, st2, _) = decode_chunks(&split(&stream, &cuts));
        prop_assert!(out.bitwise_eq(&out2));
        prop_assert_eq!(&events, &events2);
        prop_assert_eq!(st, st2);
        // one byte at a time
        let bytes: Vec<&[u8]> = stream.chunks(1).collect();
        let (out3, events3, st3, _) = decode_chunks(&bytes);
        prop_assert!(out.bitwise_eq(&out3));
        prop_assert_eq!(&events, &events3);
        prop_assert_eq!(st, st3);
        // every data sample is accounted for: decoded, or dropped as a duplicate
        let encoded_samples: usize = ops.iter().map(|o| match o { Op::Data { rows, .. } => rows.len(), _ => 0 }).sum();
        prop_assert!(out.len() <= encoded_samples + frames.len() * 4);
    }
}

/// A RADIO frame around any body (no length check: the decoder's packet checks are the subject).
fn radio_frame_raw(rx_t_us: u32, packet: &[u8]) -> Vec<u8> {
    let mut raw = vec![0x01u8];
    raw.extend_from_slice(&rx_t_us.to_le_bytes());
    raw.extend_from_slice(packet);
    let crc = speedcore::crc::crc16_ccitt(&raw);
    raw.extend_from_slice(&crc.to_le_bytes());
    let mut enc = vec![0u8; raw.len() + raw.len() / 254 + 2];
    let n = speedcore::cobs::encode(&raw, &mut enc).unwrap();
    enc.truncate(n);
    enc.push(0);
    enc
}

proptest! {
    #![proptest_config(Config { cases: 512, failure_persistence: None, ..Config::default() })]

    /// Valid frames around radio packets of every type code and any length 0..=36 with arbitrary contents: never
    /// a panic; a packet is decoded exactly when its length fits its type (GYRO_ACCEL: 20, 26, 32 bytes); its
    /// samples carry the accelerometer where the type has one (GYRO_ACCEL: the first sample) and NaN elsewhere.
    #[test]
    fn radio_packets_of_any_type_and_length(packets in prop::collection::vec(
            (0..4u8, 0..2u8, 0..=36usize, prop::collection::vec(any::<u8>(), 36)), 1..60)) {
        let mut stream = Vec::new();
        let mut want_samples = 0usize;
        let mut want_bad = 0u64;
        let mut kinds = Vec::new();
        for (k, (ptype, node, len, body)) in packets.iter().enumerate() {
            let mut p = body[..*len].to_vec();
            if p.len() >= 8 {
                p[0] = (1 << 6) | (ptype << 4) | node;
                p[1..3].copy_from_slice(&(k as u16).to_le_bytes()); // unique, increasing seq: no duplicates
                p[3..7].copy_from_slice(&(1000 + 2000 * k as u32).to_le_bytes());
                p[7] = (p[7] & !7) | 4;
            }
            stream.extend(radio_frame_raw(5000 + 2000 * k as u32, &p));
            let ty = PacketType::from_code(*ptype).unwrap();
            match (p.len() >= 8).then(|| ty.samples_in(p.len())).flatten() {
                Some(n) => {
                    want_samples += n;
                    kinds.extend((0..n).map(|i| ty.has_accel(i)));
                }
                None => want_bad += 1,
            }
        }
        let (out, _, st, pending) = decode_chunks(&[&stream]);
        check_counters(&st, &out, pending, stream.len());
        prop_assert_eq!(st.frames_ok, packets.len() as u64);
        prop_assert_eq!(st.bad_packets, want_bad);
        prop_assert_eq!(out.len(), want_samples);
        for (a, has) in out.accel_m_s2.iter().zip(&kinds) {
            prop_assert_eq!(a.iter().all(|v| v.is_finite()), *has);
            prop_assert_eq!(a.iter().all(|v| v.is_nan()), !*has);
        }
    }
}

// ------------------------------------------------------------------------------------------ damage

/// A data packet as encoded: what a decoder must reproduce exactly.
#[derive(Debug, Clone, PartialEq)]
struct Packet {
    node: u8,
    seq: u16,
    gyro: Vec<[u64; 3]>,
    accel: Vec<[u64; 3]>,
}

/// Groups decoded samples into packets by consecutive (node, seq); values as bit patterns.
fn packets_of(out: &Samples) -> Vec<Packet> {
    let mut v: Vec<Packet> = Vec::new();
    for i in 0..out.len() {
        let (node, seq) = (out.node[i], out.seq[i]);
        let g = out.gyro_rad_s[i].map(f64::to_bits);
        let a = out.accel_m_s2[i].map(f64::to_bits);
        match v.last_mut() {
            Some(p) if p.node == node && p.seq == seq => {
                p.gyro.push(g);
                p.accel.push(a);
            }
            _ => v.push(Packet {
                node,
                seq,
                gyro: vec![g],
                accel: vec![a],
            }),
        }
    }
    v
}

/// A stream of data packets from two nodes with unique (node, seq); returns the frames and the packets.
fn data_stream(rows: &[(u8, PacketType, Vec<Vec<i16>>)]) -> (Vec<Vec<u8>>, Vec<Packet>) {
    let mut frames = Vec::new();
    let mut packets = Vec::new();
    let mut encs: Vec<FrameEncoder> = (0..2u8)
        .map(|n| FrameEncoder::new(n, 2000, 16, 1660).unwrap())
        .collect();
    let mut t = [1_000u32, 2_000];
    for (k, (node, ptype, r)) in rows.iter().enumerate() {
        let n = usize::from(*node);
        let refs: Vec<&[i16]> = r.iter().map(|x| &x[..]).collect();
        let seq = encs[n].seq();
        let f = encs[n]
            .encode_counts(t[n], 10_000 + 1200 * k as u32, *ptype, &refs)
            .unwrap();
        t[n] += 602 * r.len() as u32;
        frames.push(f.as_bytes().to_vec());
        // what the decoder must produce for this packet, decoded independently
        let mut dec = FrameDecoder::new();
        let mut out = Samples::new();
        dec.feed(f.as_bytes(), &mut out);
        let p = packets_of(&out).pop().unwrap();
        assert_eq!((p.node, p.seq, p.gyro.len()), (*node, seq, r.len()));
        // the accelerometer exactly on the samples whose row has one (NaN elsewhere)
        for (i, row) in r.iter().enumerate() {
            let finite = p.accel[i].iter().all(|&b| f64::from_bits(b).is_finite());
            assert_eq!(finite, row.len() == 6, "{ptype:?} sample {i}");
        }
        packets.push(p);
    }
    (frames, packets)
}

#[derive(Debug, Clone)]
enum Damage {
    FlipBits { at: usize, mask: u8 },
    Drop { at: usize, len: usize },
    Insert { at: usize, bytes: Vec<u8> },
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (any::<usize>(), 1..=255u8).prop_map(|(at, mask)| Damage::FlipBits { at, mask }),
        (any::<usize>(), 1..4usize).prop_map(|(at, len)| Damage::Drop { at, len }),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..12))
            .prop_map(|(at, bytes)| Damage::Insert { at, bytes }),
    ]
}

/// Applies the damages; each output byte remembers the index of the original byte it is, unchanged (`Some`),
/// or that it is damaged or inserted (`None`).
fn apply(stream: &[u8], damages: &[Damage]) -> Vec<(u8, Option<usize>)> {
    let mut s: Vec<(u8, Option<usize>)> = stream
        .iter()
        .enumerate()
        .map(|(i, &b)| (b, Some(i)))
        .collect();
    for d in damages {
        if s.is_empty() {
            break;
        }
        match d {
            Damage::FlipBits { at, mask } => {
                let i = at % s.len();
                s[i] = (s[i].0 ^ mask, None);
            }
            Damage::Drop { at, len } => {
                let i = at % s.len();
                let end = (i + len).min(s.len());
                s.drain(i..end);
            }
            Damage::Insert { at, bytes } => {
                let i = at % (s.len() + 1);
                s.splice(i..i, bytes.iter().map(|&b| (b, None)));
            }
        }
    }
    s
}

/// Indices of the frames that survived intact and start right after a 0x00 (or at the start): the decoder
/// must decode all of them.
fn intact_frames(frames: &[Vec<u8>], damaged: &[(u8, Option<usize>)]) -> Vec<usize> {
    let mut starts = Vec::new();
    let mut pos = 0;
    for f in frames {
        starts.push(pos);
        pos += f.len();
    }
    let mut where_is = vec![None; pos];
    for (i, &(_, o)) in damaged.iter().enumerate() {
        if let Some(o) = o {
            where_is[o] = Some(i);
        }
    }
    (0..frames.len())
        .filter(|&j| {
            let Some(p) = where_is[starts[j]] else {
                return false;
            };
            let contiguous = (0..frames[j].len()).all(|k| {
                damaged
                    .get(p + k)
                    .is_some_and(|&(_, o)| o == Some(starts[j] + k))
            });
            contiguous && (p == 0 || damaged[p - 1].0 == 0)
        })
        .collect()
}

/// Decodes the damaged stream and checks both damage properties; returns (accepted corrupted packets,
/// intact frames, damaged frames).
fn check_damage(
    frames: &[Vec<u8>],
    packets: &[Packet],
    damaged: &[(u8, Option<usize>)],
    cuts: &[usize],
) -> (usize, usize) {
    let bytes: Vec<u8> = damaged.iter().map(|&(b, _)| b).collect();
    let (out, _, st, pending) = decode_chunks(&split(&bytes, cuts));
    check_counters(&st, &out, pending, bytes.len());
    let decoded = packets_of(&out);
    // No corrupted frame accepted: every decoded packet is an encoded one, in stream order.
    let mut next = 0usize;
    let mut decoded_idx = Vec::new();
    for p in &decoded {
        let Some(k) = packets[next..].iter().position(|q| q == p) else {
            panic!("decoded a packet that was never encoded (or out of order): {p:?}");
        };
        decoded_idx.push(next + k);
        next += k + 1;
    }
    // Resync: every intact frame after an intact delimiter is decoded.
    let intact = intact_frames(frames, damaged);
    for j in &intact {
        assert!(
            decoded_idx.contains(j),
            "intact frame {j} not decoded; decoded {decoded_idx:?}, stats {st:?}"
        );
    }
    (frames.len() - intact.len(), intact.len())
}

fn rows_strategy() -> impl Strategy<Value = Vec<(u8, PacketType, Vec<Vec<i16>>)>> {
    let row = |w: usize| prop::collection::vec(any::<i16>(), w);
    prop::collection::vec(
        prop_oneof![
            3 => (0..2u8, prop::collection::vec(row(3), 1..=4)).prop_map(|(n, r)| (n, PacketType::Gyro, r)),
            1 => (0..2u8, prop::collection::vec(row(6), 1..=2)).prop_map(|(n, r)| (n, PacketType::Imu, r)),
            2 => (0..2u8, row(6), prop::collection::vec(row(3), 0..=2)).prop_map(|(n, first, rest)| {
                (n, PacketType::GyroAccel, std::iter::once(first).chain(rest).collect())
            }),
        ],
        2..40,
    )
}

proptest! {
    #![proptest_config(Config { cases: 2000, rng_seed: RngSeed::Fixed(0x5EED_CAFE), failure_persistence: None, ..Config::default() })]

    #[test]
    fn damaged_stream_no_false_accept_and_resync(rows in rows_strategy(),
                                                 damages in prop::collection::vec(damage(), 1..6),
                                                 cuts in prop::collection::vec(any::<usize>(), 0..6)) {
        let (frames, packets) = data_stream(&rows);
        let stream = frames.concat();
        let damaged = apply(&stream, &damages);
        let (lost, intact) = check_damage(&frames, &packets, &damaged, &cuts);
        // each damage costs at most the frame it hits plus the next one (a destroyed delimiter merges two)
        prop_assert!(lost <= 2 * damages.len() + 1, "lost {} of {} frames to {} damages", lost, intact + lost, damages.len());
    }

    /// Only bit flips, at most 3 bits in one frame: CRC-16 guarantees detection, so this holds for any seed.
    #[test]
    fn few_bit_errors_are_always_caught(rows in rows_strategy(), frame_pick in any::<usize>(),
                                        flips in prop::collection::vec((any::<usize>(), 0..8u32), 1..=3)) {
        let (frames, packets) = data_stream(&rows);
        let j = frame_pick % frames.len();
        let start: usize = frames[..j].iter().map(Vec::len).sum();
        let stream = frames.concat();
        let mut damaged: Vec<(u8, Option<usize>)> = stream.iter().enumerate().map(|(i, &b)| (b, Some(i))).collect();
        for (at, bit) in &flips {
            // flips inside the frame's data, not its delimiter
            let i = start + at % (frames[j].len() - 1);
            damaged[i] = (damaged[i].0 ^ (1 << bit), None);
        }
        check_damage(&frames, &packets, &damaged, &[]);
    }
}

/// How often does damage get past COBS + CRC-16 + packet checks? Prints the rate; a measurement, run by
/// `make bench` (`--ignored`).
#[test]
#[ignore]
fn damage_statistics() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::TestRunner;
    let mut runner = TestRunner::new(Config {
        rng_seed: RngSeed::Fixed(7),
        ..Config::default()
    });
    let (mut frames_damaged, mut false_accepts) = (0u64, 0u64);
    let start = std::time::Instant::now();
    while frames_damaged < 1_000_000 {
        let rows = rows_strategy().new_tree(&mut runner).unwrap().current();
        let damages = prop::collection::vec(damage(), 1..6)
            .new_tree(&mut runner)
            .unwrap()
            .current();
        let (frames, packets) = data_stream(&rows);
        let damaged = apply(&frames.concat(), &damages);
        let bytes: Vec<u8> = damaged.iter().map(|&(b, _)| b).collect();
        let (out, _, _, _) = decode_chunks(&[&bytes]);
        let intact = intact_frames(&frames, &damaged);
        frames_damaged += (frames.len() - intact.len()) as u64;
        for p in packets_of(&out) {
            if !packets.contains(&p) {
                false_accepts += 1;
            }
        }
    }
    println!(
        "damage_statistics: {frames_damaged} frames damaged, {false_accepts} corrupted packets accepted, {:.1} s",
        start.elapsed().as_secs_f64()
    );
}
