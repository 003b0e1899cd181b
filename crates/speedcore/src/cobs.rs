//! Consistent Overhead Byte Stuffing (Cheshire & Baker), the framing of docs/protocol.md section 2.
//!
//! Both directions write into caller buffers and never allocate. The encoder is the canonical one (a block of
//! 254 non-zero bytes is closed with code 0xFF and no implied zero; the encoding always ends with a final code
//! byte), identical to `tests/vectors/make_vectors.py` and the firmware.

/// Why a COBS-encoded run could not be decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CobsError {
    /// A zero byte inside the encoded data (zeros only delimit frames).
    ZeroByte,
    /// A code byte points past the end of the encoded data.
    Truncated,
    /// The decoded data does not fit into the output buffer.
    Overflow,
}

/// The largest encoded size of `raw_len` bytes (without the delimiter).
pub const fn max_encoded_len(raw_len: usize) -> usize {
    raw_len + raw_len / 254 + 1
}

/// Encodes `raw` into `out` (without the trailing 0x00 delimiter) and returns the number of bytes written.
///
/// Returns `None` when `out` is shorter than needed ([`max_encoded_len`] is always enough).
pub fn encode(raw: &[u8], out: &mut [u8]) -> Option<usize> {
    let mut code_at = 0usize; // index of the current block's code byte
    let mut o = 1usize; // next output index
    let mut code = 1u8;
    if out.is_empty() {
        return None;
    }
    for &byte in raw {
        if byte == 0 {
            *out.get_mut(code_at)? = code;
            code_at = o;
            o += 1;
            code = 1;
        } else {
            *out.get_mut(o)? = byte;
            o += 1;
            code += 1;
            if code == 0xFF {
                *out.get_mut(code_at)? = code;
                code_at = o;
                o += 1;
                code = 1;
            }
        }
    }
    *out.get_mut(code_at)? = code;
    Some(o)
}

/// Decodes one encoded frame `enc` (the bytes between two delimiters, without them) into `out` and returns the
/// decoded length.
pub fn decode(enc: &[u8], out: &mut [u8]) -> Result<usize, CobsError> {
    let n = enc.len();
    let mut i = 0usize;
    let mut o = 0usize;
    while i < n {
        let code = usize::from(enc[i]);
        if code == 0 {
            return Err(CobsError::ZeroByte);
        }
        let end = i + code;
        if end > n {
            return Err(CobsError::Truncated);
        }
        let block = &enc[i + 1..end];
        if block.contains(&0) {
            return Err(CobsError::ZeroByte);
        }
        let dst = out.get_mut(o..o + block.len()).ok_or(CobsError::Overflow)?;
        dst.copy_from_slice(block);
        o += block.len();
        i = end;
        if code != 0xFF && i < n {
            *out.get_mut(o).ok_or(CobsError::Overflow)? = 0;
            o += 1;
        }
    }
    Ok(o)
}

/// [`decode`] for a run known to contain no zero byte, such as the bytes between two delimiters: the decoder's
/// hot path. For runs shorter than 255 bytes no code can be 0xFF validly, so every code byte after the first
/// stands for a zero at its own position and decoding is one copy plus a walk along the code chain. (If `enc`
/// does contain a zero the result is an error or garbage, never a panic.)
#[inline]
pub fn decode_zero_free(enc: &[u8], out: &mut [u8]) -> Result<usize, CobsError> {
    let n = enc.len();
    if n >= 255 {
        return decode(enc, out);
    }
    let Some((_, data)) = enc.split_first() else {
        return Ok(0);
    };
    out.get_mut(..n - 1)
        .ok_or(CobsError::Overflow)?
        .copy_from_slice(data);
    let mut i = 0usize;
    loop {
        let code = usize::from(enc[i]);
        if code == 0 {
            return Err(CobsError::ZeroByte);
        }
        let next = i + code;
        if next >= n {
            return if next == n {
                Ok(n - 1)
            } else {
                Err(CobsError::Truncated)
            };
        }
        out[next - 1] = 0;
        i = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn enc(raw: &[u8]) -> Vec<u8> {
        let mut out = vec![0u8; max_encoded_len(raw.len())];
        let n = encode(raw, &mut out).unwrap();
        out.truncate(n);
        out
    }

    fn dec(e: &[u8]) -> Result<Vec<u8>, CobsError> {
        let mut out = vec![0u8; e.len()];
        decode(e, &mut out).map(|n| out[..n].to_vec())
    }

    #[test]
    fn known_encodings() {
        // Examples from the COBS paper / Wikipedia.
        assert_eq!(enc(&[]), [0x01]);
        assert_eq!(enc(&[0x00]), [0x01, 0x01]);
        assert_eq!(enc(&[0x00, 0x00]), [0x01, 0x01, 0x01]);
        assert_eq!(
            enc(&[0x11, 0x22, 0x00, 0x33]),
            [0x03, 0x11, 0x22, 0x02, 0x33]
        );
        assert_eq!(
            enc(&[0x11, 0x22, 0x33, 0x44]),
            [0x05, 0x11, 0x22, 0x33, 0x44]
        );
        assert_eq!(
            enc(&[0x11, 0x00, 0x00, 0x00]),
            [0x02, 0x11, 0x01, 0x01, 0x01]
        );
    }

    #[test]
    fn long_blocks() {
        let raw: Vec<u8> = (1..=254u8).collect();
        let e = enc(&raw);
        assert_eq!(e.len(), 256);
        assert_eq!(e[0], 0xFF);
        assert_eq!(e[255], 0x01);
        assert_eq!(dec(&e).unwrap(), raw);
        let mut raw2 = vec![0u8];
        raw2.extend(1..=255u8);
        assert_eq!(dec(&enc(&raw2)).unwrap(), raw2);
    }

    #[test]
    fn roundtrip_many() {
        let mut state = 12345u32;
        for len in 0..600 {
            let raw: Vec<u8> = (0..len)
                .map(|_| {
                    state = state.wrapping_mul(1_103_515_245).wrapping_add(12345);
                    let b = (state >> 16) as u8;
                    if b < 40 {
                        0
                    } else {
                        b
                    }
                })
                .collect();
            let e = enc(&raw);
            assert!(e.len() <= max_encoded_len(len));
            assert!(!e.contains(&0));
            assert_eq!(dec(&e).unwrap(), raw, "len {len}");
        }
    }

    #[test]
    fn zero_free_decode_matches_decode() {
        let mut state = 99u32;
        let mut next = || {
            state = state.wrapping_mul(1_103_515_245).wrapping_add(12345);
            (state >> 16) as u8
        };
        for len in 0..300usize {
            for trial in 0..40 {
                // valid encodings of random data, and random zero-free runs (mostly invalid)
                let e: Vec<u8> = if trial % 2 == 0 {
                    let raw: Vec<u8> = (0..len.min(250))
                        .map(|_| if next() < 50 { 0 } else { next() })
                        .collect();
                    enc(&raw)
                } else {
                    (0..len).map(|_| next().max(1) % 70 + 1).collect()
                };
                let mut a = vec![0u8; 300];
                let mut b = vec![0u8; 300];
                let ra = decode(&e, &mut a);
                let rb = decode_zero_free(&e, &mut b);
                assert_eq!(ra.is_ok(), rb.is_ok(), "{e:?}");
                if let (Ok(na), Ok(nb)) = (ra, rb) {
                    assert_eq!(a[..na], b[..nb]);
                }
            }
        }
        let mut small = [0u8; 2];
        assert_eq!(
            decode_zero_free(&[0x04, 1, 2, 3], &mut small),
            Err(CobsError::Overflow)
        );
        assert_eq!(decode_zero_free(&[0x03, 1, 2], &mut small), Ok(2));
        assert_eq!(
            decode_zero_free(&[0x01, 0, 1], &mut small),
            Err(CobsError::ZeroByte)
        );
        assert_eq!(decode_zero_free(&[], &mut small), Ok(0));
    }

    #[test]
    fn errors() {
        assert_eq!(dec(&[0x03, 0x11]), Err(CobsError::Truncated));
        assert_eq!(dec(&[0x03, 0x11, 0x00]), Err(CobsError::ZeroByte));
        assert_eq!(dec(&[0x00]), Err(CobsError::ZeroByte));
        let mut small = [0u8; 2];
        assert_eq!(
            decode(&[0x04, 1, 2, 3], &mut small),
            Err(CobsError::Overflow)
        );
        assert_eq!(
            decode(&[0x03, 1, 2, 0x01], &mut small),
            Err(CobsError::Overflow)
        );
        assert_eq!(encode(&[1, 2, 3], &mut small), None);
        assert_eq!(encode(&[], &mut []), None);
    }
}
