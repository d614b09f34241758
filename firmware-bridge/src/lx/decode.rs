//! The LX frame decoder: fed arbitrary chunks, it hands out whole frames, says "need more" as a
//! normal result, and on a frame that cannot be right (id 0xFF, a Length outside 3..=7, a bad
//! checksum) reports it and resyncs from the next byte, as rust-mavlink's decoder does.
//!
//! Call order: [`Decoder::push`] the bytes a read gave, then call [`Decoder::decode`] until it
//! returns [`Decoded::NeedMore`]. An `Err` is not fatal: the bad byte is already skipped and the
//! next call carries on.

use super::frame::{checksum, Frame, BROADCAST_ID, HEADER, MAX_LENGTH, MIN_LENGTH};
use super::Cmd;
use crate::bytequeue::FrameSync;

/// What one call to [`Decoder::decode`] produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoded {
    Frame(Frame),
    /// Everything buffered is consumed or is the start of a frame; push more bytes.
    NeedMore,
}

/// A frame that started with the header but cannot be a frame. Offsets count from the first
/// byte ever pushed; the decoder has already moved one byte past `offset`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("lx: frame at stream byte {offset} has id 0xFF, which no servo has; resyncing")]
    BadId { offset: u64 },
    #[error(
        "lx: frame from servo {id} at stream byte {offset} has length byte {length}, expected 3..=7; resyncing"
    )]
    BadLength { offset: u64, id: u8, length: u8 },
    #[error(
        "lx: frame from servo {id} ({label}) at stream byte {offset} has checksum 0x{got:02X}, expected 0x{expected:02X}; resyncing",
        label = cmd_label(*.cmd)
    )]
    BadChecksum {
        offset: u64,
        id: u8,
        cmd: u8,
        got: u8,
        expected: u8,
    },
}

fn cmd_label(cmd: u8) -> String {
    match Cmd::from_u8(cmd) {
        Some(c) => c.name().to_string(),
        None => format!("command {cmd}"),
    }
}

pub use crate::bytequeue::DecoderStats;

/// Chunk-fed LX frame decoder.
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

    /// Bytes held back as a possible frame start.
    pub fn buffered(&self) -> usize {
        self.sync.buffered()
    }

    /// Drops buffered bytes; a driver does this before it transmits, since anything older than
    /// its request cannot be the answer to it.
    pub fn clear(&mut self) {
        self.sync.clear();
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
            if b.len() < 4 {
                return Ok(Decoded::NeedMore);
            }
            let (id, length) = (b[2], b[3]);
            if id > BROADCAST_ID {
                return self.sync.fail(DecodeError::BadId { offset });
            }
            if !(MIN_LENGTH..=MAX_LENGTH).contains(&length) {
                return self
                    .sync
                    .fail(DecodeError::BadLength { offset, id, length });
            }
            let total = usize::from(length) + 3;
            if b.len() < total {
                return Ok(Decoded::NeedMore);
            }
            let cmd = b[4];
            let params = &b[5..total - 1];
            let got = b[total - 1];
            let expected = checksum(id, length, cmd, params);
            if got != expected {
                return self.sync.fail(DecodeError::BadChecksum {
                    offset,
                    id,
                    cmd,
                    got,
                    expected,
                });
            }
            let Some(frame) = Frame::new(id, cmd, params) else {
                // Unreachable given the checks above; skip rather than trust it.
                self.sync.skip_one();
                continue;
            };
            self.sync.accept(total, offset);
            return Ok(Decoded::Frame(frame));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lx::{Reply, Request};

    #[derive(Debug, PartialEq)]
    enum Event {
        Frame(Vec<u8>, u64),
        Error(DecodeError),
    }

    fn decode_in_chunks(stream: &[u8], chunk: usize) -> Vec<Event> {
        let mut d = Decoder::new();
        let mut out = Vec::new();
        for c in stream.chunks(chunk) {
            d.push(c);
            loop {
                match d.decode() {
                    Ok(Decoded::Frame(f)) => {
                        out.push(Event::Frame(f.encode(), d.last_frame_offset()))
                    }
                    Ok(Decoded::NeedMore) => break,
                    Err(e) => out.push(Event::Error(e)),
                }
            }
        }
        out
    }

    const VECTORS: [&[u8]; 10] = [
        &[0x55, 0x55, 0x01, 0x03, 0x1B, 0xE0],
        &[0x55, 0x55, 0x01, 0x03, 0x1C, 0xDF],
        &[0x55, 0x55, 0x01, 0x07, 0x01, 0xF4, 0x01, 0xE8, 0x03, 0x16],
        &[0x55, 0x55, 0xFE, 0x03, 0x0B, 0xF3],
        &[0x55, 0x55, 0xFE, 0x03, 0x0E, 0xF0],
        &[0x55, 0x55, 0x01, 0x05, 0x1C, 0xFB, 0xFF, 0xE3],
        &[0x55, 0x55, 0x01, 0x05, 0x1B, 0xE8, 0x1C, 0xDA],
        &[0x55, 0x55, 0x04, 0x07, 0x1D, 0x01, 0x00, 0x0C, 0xFE, 0xCC],
        &[0x55, 0x55, 0x01, 0x04, 0x1F, 0x01, 0xDA],
        &[0x55, 0x55, 0x01, 0x04, 0x11, 0xF6, 0xF3],
    ];

    #[test]
    fn reference_vectors_decode_at_every_chunk_size() {
        let stream: Vec<u8> = VECTORS.concat();
        for chunk in 1..=stream.len() {
            let events = decode_in_chunks(&stream, chunk);
            let mut offset = 0u64;
            let expected: Vec<Event> = VECTORS
                .iter()
                .map(|v| {
                    let e = Event::Frame(v.to_vec(), offset);
                    offset += v.len() as u64;
                    e
                })
                .collect();
            assert_eq!(events, expected, "chunk size {chunk}");
        }
    }

    #[test]
    fn reference_vectors_parse_as_typed_messages() {
        let f = |bytes: &[u8]| {
            let mut d = Decoder::new();
            d.push(bytes);
            match d.decode() {
                Ok(Decoded::Frame(f)) => f,
                other => panic!("{other:?}"),
            }
        };
        assert_eq!(Request::parse(&f(VECTORS[0])).unwrap(), Request::VinRead);
        assert_eq!(
            Reply::parse(&f(VECTORS[5])).unwrap(),
            Reply::Pos { pos_units: -5 }
        );
        assert_eq!(
            Reply::parse(&f(VECTORS[6])).unwrap(),
            Reply::Vin { vin_mv: 7400 }
        );
    }

    #[test]
    fn corruption_is_reported_and_resynced_at_every_chunk_size() {
        let good_pos = VECTORS[5];
        let mut bad_sum = VECTORS[6].to_vec();
        *bad_sum.last_mut().unwrap() ^= 0x01;
        let mut stream = vec![0x00, 0x55, 0x13, 0xFF]; // line noise, a lone header byte
        stream.extend_from_slice(&bad_sum); // offset 4
        stream.extend_from_slice(&[0x55, 0x55, 0x02, 0x09, 0x1C]); // length 9, offset 12
        stream.extend_from_slice(&[0x55, 0x55, 0xFF, 0x03]); // id 0xFF, offset 17
        stream.extend_from_slice(good_pos); // offset 21
        let expected = vec![
            Event::Error(DecodeError::BadChecksum {
                offset: 4,
                id: 1,
                cmd: 0x1B,
                got: 0xDB,
                expected: 0xDA,
            }),
            Event::Error(DecodeError::BadLength {
                offset: 12,
                id: 2,
                length: 9,
            }),
            Event::Error(DecodeError::BadId { offset: 17 }),
            Event::Frame(good_pos.to_vec(), 21),
        ];
        for chunk in 1..=stream.len() {
            assert_eq!(
                decode_in_chunks(&stream, chunk),
                expected,
                "chunk size {chunk}"
            );
        }
        assert_eq!(
            expected[0].error_text(),
            "lx: frame from servo 1 (VIN_READ) at stream byte 4 has checksum 0xDB, expected 0xDA; resyncing"
        );
        assert_eq!(
            expected[1].error_text(),
            "lx: frame from servo 2 at stream byte 12 has length byte 9, expected 3..=7; resyncing"
        );
    }

    #[test]
    fn a_frame_hidden_behind_a_false_header_is_found() {
        // A stray 0x55 0x55 whose "length" swallows the start of the real frame.
        let mut stream = vec![0x55, 0x55, 0x01, 0x04];
        stream.extend_from_slice(VECTORS[1]);
        for chunk in 1..=stream.len() {
            let events = decode_in_chunks(&stream, chunk);
            assert!(matches!(
                events[0],
                Event::Error(DecodeError::BadChecksum { .. })
            ));
            assert_eq!(
                events.last(),
                Some(&Event::Frame(VECTORS[1].to_vec(), 4)),
                "chunk {chunk}"
            );
        }
    }

    #[test]
    fn stats_and_clear() {
        let mut d = Decoder::new();
        d.push(&[1, 2, 3]);
        d.push(VECTORS[0]);
        assert!(matches!(d.decode(), Ok(Decoded::Frame(_))));
        assert_eq!(d.decode(), Ok(Decoded::NeedMore));
        d.push(&[0x55, 0x55, 0x01]);
        assert_eq!(d.decode(), Ok(Decoded::NeedMore));
        assert_eq!(d.buffered(), 3);
        d.clear();
        let s = d.stats();
        assert_eq!((s.frames, s.errors, s.skipped_bytes), (1, 0, 6));
    }

    impl Event {
        fn error_text(&self) -> String {
            match self {
                Event::Error(e) => e.to_string(),
                Event::Frame(..) => String::new(),
            }
        }
    }
}
