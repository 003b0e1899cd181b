//! CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor), the frame check of
//! docs/protocol.md section 2. Table-driven (slicing-by-8) with tables built at compile time; the check value of `"123456789"`
//! is 0x29B1.

/// Initial value of the register.
pub const CRC16_INIT: u16 = 0xFFFF;
/// The generator polynomial x^16 + x^12 + x^5 + 1 (MSB first).
pub const CRC16_POLY: u16 = 0x1021;

const fn make_table() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ CRC16_POLY
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// Slicing-by-8 tables: `TABLES[k][b]` is the register after the byte `b` followed by `k` zero bytes went through
/// a zero register (`TABLES[0]` is the classic byte table).
const fn make_tables() -> [[u16; 256]; 8] {
    let mut t = [[0u16; 256]; 8];
    t[0] = make_table();
    let mut k = 1;
    while k < 8 {
        let mut b = 0;
        while b < 256 {
            let prev = t[k - 1][b];
            t[k][b] = (prev << 8) ^ t[0][(prev >> 8) as usize];
            b += 1;
        }
        k += 1;
    }
    t
}

static TABLES: [[u16; 256]; 8] = make_tables();

#[inline(always)]
fn byte_step(crc: u16, byte: u8) -> u16 {
    (crc << 8) ^ TABLES[0][usize::from((crc >> 8) as u8 ^ byte)]
}

/// Continues a CRC over `data` from the register value `crc` (start with [`CRC16_INIT`]). Eight bytes per step
/// (slicing-by-8), so the serial dependency is one step per eight bytes rather than per byte.
#[inline]
pub fn crc16_update(mut crc: u16, data: &[u8]) -> u16 {
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        let [hi, lo] = crc.to_be_bytes();
        crc = TABLES[7][usize::from(c[0] ^ hi)]
            ^ TABLES[6][usize::from(c[1] ^ lo)]
            ^ TABLES[5][usize::from(c[2])]
            ^ TABLES[4][usize::from(c[3])]
            ^ TABLES[3][usize::from(c[4])]
            ^ TABLES[2][usize::from(c[5])]
            ^ TABLES[1][usize::from(c[6])]
            ^ TABLES[0][usize::from(c[7])];
    }
    for &byte in chunks.remainder() {
        crc = byte_step(crc, byte);
    }
    crc
}

/// CRC-16/CCITT-FALSE of `data`.
#[inline]
pub fn crc16_ccitt(data: &[u8]) -> u16 {
    crc16_update(CRC16_INIT, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit-at-a-time reference (the definition) to check the table against.
    fn bitwise(data: &[u8]) -> u16 {
        let mut crc = CRC16_INIT;
        for &byte in data {
            crc ^= u16::from(byte) << 8;
            for _ in 0..8 {
                crc = if crc & 0x8000 != 0 {
                    (crc << 1) ^ CRC16_POLY
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn check_value() {
        assert_eq!(crc16_ccitt(b"123456789"), 0x29B1);
    }

    #[test]
    fn empty_is_init() {
        assert_eq!(crc16_ccitt(&[]), 0xFFFF);
    }

    #[test]
    fn table_matches_bitwise() {
        let data: Vec<u8> = (0..1000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        for len in (0..70).chain([1000]) {
            assert_eq!(
                crc16_ccitt(&data[..len]),
                bitwise(&data[..len]),
                "len {len}"
            );
        }
    }

    #[test]
    fn update_is_incremental() {
        let data = b"the quick brown fox";
        let split = crc16_update(crc16_update(CRC16_INIT, &data[..5]), &data[5..]);
        assert_eq!(split, crc16_ccitt(data));
    }

    #[test]
    fn appending_the_crc_big_endian_gives_zero_residue() {
        // A property of non-reflected CRCs without final xor: the CRC of message || crc(BE) is 0.
        let msg = b"\x01\x02\x03wheel";
        let crc = crc16_ccitt(msg);
        let mut framed = msg.to_vec();
        framed.extend_from_slice(&crc.to_be_bytes());
        assert_eq!(crc16_ccitt(&framed), 0);
    }
}
