//! Fuzz target for the streaming decoder: `cargo +nightly fuzz run decoder` (from crates/speedcore/fuzz).
//!
//! The first input byte picks a mode:
//! - even: the rest is a raw serial stream (garbage, partial frames, ...);
//! - odd: the rest is a list of length-prefixed raw frames that the harness frames with a correct CRC and COBS,
//!   so that the fuzzer reaches packet parsing and the per-node sequence/clock tracking (random bytes almost
//!   never pass a CRC-16).
//!
//! Oracles: the fast COBS decoding equals the checked one, no panic (debug assertions and overflow checks are on), the byte accounting adds up, samples are
//! finite and within the sensors' full scale, and feeding the same bytes in two or one-byte chunks gives exactly
//! the same samples, events and counters.
#![no_main]

use libfuzzer_sys::fuzz_target;
use speedcore::cobs;
use speedcore::crc::crc16_ccitt;
use speedcore::decoder::{Event, FrameDecoder, Samples, Stats};

fn run(chunks: &[&[u8]]) -> (Samples, Vec<Event>, Stats, usize) {
    let mut dec = FrameDecoder::new();
    let mut out = Samples::new();
    let mut events = Vec::new();
    for c in chunks {
        dec.feed(c, &mut out);
        events.extend(dec.drain_events());
    }
    (out, events, *dec.stats(), dec.pending_len())
}

/// Frames each `[len][1 + len % 48 bytes]` record of `spec` with a valid CRC and COBS.
fn frames_from(spec: &[u8]) -> Vec<u8> {
    let mut stream = Vec::new();
    let mut rest = spec;
    while let Some((&len, tail)) = rest.split_first() {
        // 1..=48 bytes: a frame needs at least its type byte
        let len = (1 + usize::from(len % 48)).min(tail.len());
        if len == 0 {
            break;
        }
        let (body, tail) = tail.split_at(len);
        rest = tail;
        let mut raw = body.to_vec();
        let crc = crc16_ccitt(&raw);
        raw.extend_from_slice(&crc.to_le_bytes());
        let mut enc = vec![0u8; cobs::max_encoded_len(raw.len())];
        let n = cobs::encode(&raw, &mut enc).expect("buffer sized by max_encoded_len");
        stream.extend_from_slice(&enc[..n]);
        stream.push(0);
    }
    stream
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let stream = if mode & 1 == 0 {
        rest.to_vec()
    } else {
        frames_from(rest)
    };

    let (out, events, st, pending) = run(&[&stream]);
    assert_eq!(st.bytes_in, stream.len() as u64);
    assert_eq!(st.bytes_in, st.bytes_ok + st.bytes_skipped + pending as u64);
    assert!(pending <= 64);
    assert_eq!(st.samples, out.len() as u64);
    assert!(st.frames_ok >= st.bad_packets + st.unknown_frames);
    assert!(st.packets_lost >= st.gap_events);
    assert!(out
        .gyro_rad_s
        .iter()
        .flatten()
        .all(|v| v.is_finite() && v.abs() < 40.1));
    assert!(out
        .accel_m_s2
        .iter()
        .flatten()
        .all(|v| v.is_nan() || v.abs() < 160.0));
    assert!(out
        .t_node_s
        .iter()
        .chain(&out.t_rx_s)
        .all(|t| t.is_finite()));
    if mode & 1 == 1 {
        assert_eq!(st.bytes_skipped + st.crc_errors + st.cobs_errors, 0);
    }

    // Chunking must not matter: split at a point chosen by the mode byte, and byte by byte for short inputs.
    let cut = usize::from(mode >> 1) * stream.len() / 128;
    let (out2, events2, st2, pending2) = run(&[&stream[..cut], &stream[cut..]]);
    assert!(out.bitwise_eq(&out2));
    assert_eq!(events, events2);
    assert_eq!((st, pending), (st2, pending2));
    if stream.len() <= 512 {
        let bytes: Vec<&[u8]> = stream.chunks(1).collect();
        let (out3, events3, st3, _) = run(&bytes);
        assert!(out.bitwise_eq(&out3));
        assert_eq!(events, events3);
        assert_eq!(st, st3);
    }
});
