//! GY-53 output frames and their decoder. Per \[GYPDF\] (`devices.md` §3) every frame is 8 bytes,
//! `5A 5A 15 03 DH DL MODE SUM`: data type 0x15 (distance), 3 data bytes, distance big-endian in
//! mm, the ranging mode, and SUM = low byte of the plain sum of bytes 0..=6.
//!
//! The decoder is fed arbitrary chunks, returns "need more" as a normal result and resyncs from
//! the next byte when a frame's type, count or sum is wrong. Call order as in `lx::Decoder`:
//! push, then decode until `NeedMore`.

use crate::bytequeue::FrameSync;

pub const HEADER: [u8; 2] = [0x5A, 0x5A];
/// The data-type byte of a distance frame.
pub const TYPE_DISTANCE: u8 = 0x15;
/// Data bytes in a distance frame (DH, DL, MODE).
pub const DISTANCE_DATA_LEN: u8 = 3;
pub const FRAME_LEN: usize = 8;

/// Ranging modes (\[GYPDF\]; T measured at 115200 baud).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum RangeMode {
    /// 0–2 m, T ≈ 35 ms, ±4 cm.
    LongRange = 0,
    /// 0–1.2 m, T ≈ 22 ms, ±3 cm.
    Fast = 1,
    /// 0–1.2 m, T ≈ 200 ms, ±1 cm. The power-on default.
    HighPrecision = 2,
    /// 0–1.2 m, T ≈ 35 ms, ±2 cm.
    General = 3,
}

impl RangeMode {
    pub fn from_u8(v: u8) -> Option<RangeMode> {
        match v {
            0 => Some(RangeMode::LongRange),
            1 => Some(RangeMode::Fast),
            2 => Some(RangeMode::HighPrecision),
            3 => Some(RangeMode::General),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            RangeMode::LongRange => "long range",
            RangeMode::Fast => "fast",
            RangeMode::HighPrecision => "high precision",
            RangeMode::General => "general",
        }
    }

    /// The vendor's update period for this mode.
    pub fn period_ms(self) -> u32 {
        match self {
            RangeMode::LongRange | RangeMode::General => 35,
            RangeMode::Fast => 22,
            RangeMode::HighPrecision => 200,
        }
    }
}

/// One distance frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Measurement {
    pub distance_mm: u16,
    /// The MODE byte as sent. Its low nibble is the mode; whether the L0X module puts a range
    /// status in the high nibble (as the L1X one does) is unconfirmed, so it is kept, not judged.
    pub mode_byte: u8,
}

impl Measurement {
    pub fn new(distance_mm: u16, mode: RangeMode) -> Measurement {
        Measurement {
            distance_mm,
            mode_byte: mode as u8,
        }
    }

    /// The ranging mode from the low nibble; `None` if it is not 0..=3.
    pub fn mode(&self) -> Option<RangeMode> {
        RangeMode::from_u8(self.mode_byte & 0x0F)
    }

    /// The high nibble of MODE (unconfirmed meaning; see `mode_byte`).
    pub fn status_nibble(&self) -> u8 {
        self.mode_byte >> 4
    }

    pub fn distance_m(&self) -> f64 {
        f64::from(self.distance_mm) / 1000.0
    }

    pub fn encode(&self) -> [u8; FRAME_LEN] {
        let [dh, dl] = self.distance_mm.to_be_bytes();
        let mut f = [
            HEADER[0],
            HEADER[1],
            TYPE_DISTANCE,
            DISTANCE_DATA_LEN,
            dh,
            dl,
            self.mode_byte,
            0,
        ];
        f[7] = sum(&f[..7]);
        f
    }
}

/// Low byte of the plain (not inverted) sum.
pub fn sum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |acc, &b| acc.wrapping_add(b))
}

/// What one call to [`Decoder::decode`] produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoded {
    Measurement(Measurement),
    NeedMore,
}

/// A frame that started with `5A 5A` but is not a distance frame; the decoder has moved one
/// byte past `offset` (counted from the first byte ever pushed).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error(
        "gy53: frame at stream byte {offset} has data type 0x{got:02X}, expected 0x15 (distance); resyncing"
    )]
    BadType { offset: u64, got: u8 },
    #[error("gy53: frame at stream byte {offset} has data count {got}, expected 3; resyncing")]
    BadCount { offset: u64, got: u8 },
    #[error(
        "gy53: frame at stream byte {offset} has checksum 0x{got:02X}, expected 0x{expected:02X}; resyncing"
    )]
    BadChecksum { offset: u64, got: u8, expected: u8 },
}

pub use crate::bytequeue::DecoderStats;

/// Chunk-fed GY-53 frame decoder.
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    sync: FrameSync,
}

impl Decoder {
    pub fn new() -> Decoder {
        Decoder::default()
    }

    pub fn push(&mut self, bytes: &[u8]) {
        self.sync.push(bytes);
    }

    pub fn buffered(&self) -> usize {
        self.sync.buffered()
    }

    pub fn stats(&self) -> DecoderStats {
        self.sync.stats()
    }

    /// Stream offset of the first byte of the last frame returned.
    pub fn last_frame_offset(&self) -> u64 {
        self.sync.last_frame_offset()
    }

    pub fn decode(&mut self) -> Result<Decoded, DecodeError> {
        loop {
            let Some(offset) = self.sync.hunt(HEADER) else {
                return Ok(Decoded::NeedMore);
            };
            let b = self.sync.bytes();
            if b.len() < 3 {
                return Ok(Decoded::NeedMore);
            }
            if b[2] == HEADER[1] {
                // `5A 5A 5A`: the first byte was noise before a real header, not a bad frame.
                self.sync.skip_one();
                continue;
            }
            if b[2] != TYPE_DISTANCE {
                let got = b[2];
                return self.sync.fail(DecodeError::BadType { offset, got });
            }
            if b.len() < 4 {
                return Ok(Decoded::NeedMore);
            }
            if b[3] != DISTANCE_DATA_LEN {
                let got = b[3];
                return self.sync.fail(DecodeError::BadCount { offset, got });
            }
            if b.len() < FRAME_LEN {
                return Ok(Decoded::NeedMore);
            }
            let expected = sum(&b[..7]);
            if b[7] != expected {
                let got = b[7];
                return self.sync.fail(DecodeError::BadChecksum {
                    offset,
                    got,
                    expected,
                });
            }
            let m = Measurement {
                distance_mm: u16::from_be_bytes([b[4], b[5]]),
                mode_byte: b[6],
            };
            self.sync.accept(FRAME_LEN, offset);
            return Ok(Decoded::Measurement(m));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VENDOR_EXAMPLE: [u8; 8] = [0x5A, 0x5A, 0x15, 0x03, 0x04, 0x35, 0x02, 0x07];

    #[derive(Debug, PartialEq)]
    enum Event {
        M(Measurement, u64),
        E(DecodeError),
    }

    fn decode_in_chunks(stream: &[u8], chunk: usize) -> Vec<Event> {
        let mut d = Decoder::new();
        let mut out = Vec::new();
        for c in stream.chunks(chunk) {
            d.push(c);
            loop {
                match d.decode() {
                    Ok(Decoded::Measurement(m)) => out.push(Event::M(m, d.last_frame_offset())),
                    Ok(Decoded::NeedMore) => break,
                    Err(e) => out.push(Event::E(e)),
                }
            }
        }
        out
    }

    #[test]
    fn vendor_example_is_1077_mm_high_precision() {
        // The manual's formula says "Byte3<<8|Byte4" (a typo); its example confirms bytes 4 and 5.
        let events = decode_in_chunks(&VENDOR_EXAMPLE, 8);
        let m = Measurement::new(1077, RangeMode::HighPrecision);
        assert_eq!(events, vec![Event::M(m, 0)]);
        assert_eq!(m.encode(), VENDOR_EXAMPLE);
        assert_eq!(m.mode(), Some(RangeMode::HighPrecision));
        assert!((m.distance_m() - 1.077).abs() < 1e-12);
    }

    #[test]
    fn stream_with_corruption_decodes_the_same_at_every_chunk_size() {
        let a = Measurement::new(0x5A5A, RangeMode::Fast); // a distance that looks like a header
        let b = Measurement::new(25, RangeMode::LongRange);
        let mut bad_sum = Measurement::new(300, RangeMode::General).encode();
        bad_sum[5] ^= 0x40;
        let mut stream = vec![0x5A, 0x00, 0x5A]; // noise, then a lone header byte
        stream.extend_from_slice(&VENDOR_EXAMPLE); // offset 3
        stream.extend_from_slice(&[0x5A, 0x5A, 0x16]); // wrong type, offset 11
        stream.extend_from_slice(&a.encode()); // offset 14
        stream.extend_from_slice(&bad_sum); // offset 22
        stream.extend_from_slice(&[0x5A, 0x5A, 0x15, 0x04]); // wrong count, offset 30
        stream.extend_from_slice(&b.encode()); // offset 34
        let expected = vec![
            Event::M(Measurement::new(1077, RangeMode::HighPrecision), 3),
            Event::E(DecodeError::BadType {
                offset: 11,
                got: 0x16,
            }),
            Event::M(a, 14),
            Event::E(DecodeError::BadChecksum {
                offset: 22,
                got: sum(&bad_sum[..7]).wrapping_sub(0x40),
                expected: sum(&bad_sum[..7]),
            }),
            Event::E(DecodeError::BadCount { offset: 30, got: 4 }),
            Event::M(b, 34),
        ];
        for chunk in 1..=stream.len() {
            assert_eq!(
                decode_in_chunks(&stream, chunk),
                expected,
                "chunk size {chunk}"
            );
        }
        assert_eq!(
            expected[1].to_string_lossy(),
            "gy53: frame at stream byte 11 has data type 0x16, expected 0x15 (distance); resyncing"
        );
    }

    #[test]
    fn unknown_mode_nibbles_are_kept_not_rejected() {
        let m = Measurement {
            distance_mm: 8190,
            mode_byte: 0x42,
        };
        let events = decode_in_chunks(&m.encode(), 3);
        assert_eq!(events, vec![Event::M(m, 0)]);
        assert_eq!(m.mode(), Some(RangeMode::HighPrecision));
        assert_eq!(m.status_nibble(), 4);
        let odd = Measurement {
            distance_mm: 1,
            mode_byte: 0x07,
        };
        assert_eq!(odd.mode(), None);
    }

    impl Event {
        fn to_string_lossy(&self) -> String {
            match self {
                Event::E(e) => e.to_string(),
                Event::M(..) => String::new(),
            }
        }
    }
}
