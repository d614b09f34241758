//! Property-style test: random byte soup (a small deterministic PRNG, so failures replay) never
//! panics either decoder, every frame found re-encodes to exactly the bytes it came from, and
//! every frame the typed layer accepts re-encodes to the same frame.

use firmware_bridge::{gy53, lx};

/// xorshift64*: tiny, deterministic, good enough to stir bytes.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// Noise seeded with header bytes and whole valid frames, so the decoders meet near-misses.
fn soup(rng: &mut Rng, len: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(len + 16);
    while out.len() < len {
        match rng.below(8) {
            0 => out.extend_from_slice(&[0x55, 0x55]),
            1 => out.extend_from_slice(&[0x5A, 0x5A, 0x15, 0x03]),
            2 => {
                let id = rng.below(256) as u8 % 0xFF;
                let n = rng.below(5) as usize;
                let params: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                let f = lx::Frame::new(id, rng.below(40) as u8, &params).unwrap();
                out.extend_from_slice(&f.encode());
            }
            3 => {
                let m = gy53::Measurement {
                    distance_mm: rng.next() as u16,
                    mode_byte: rng.next() as u8,
                };
                out.extend_from_slice(&m.encode());
            }
            _ => out.push(rng.next() as u8),
        }
    }
    out
}

fn check_lx(stream: &[u8], rng: &mut Rng) -> u64 {
    let mut d = lx::Decoder::new();
    let mut frames = 0;
    let mut i = 0;
    while i < stream.len() {
        let n = 1 + rng.below(24) as usize;
        let chunk = &stream[i..(i + n).min(stream.len())];
        i += chunk.len();
        d.push(chunk);
        loop {
            match d.decode() {
                Ok(lx::Decoded::Frame(f)) => {
                    frames += 1;
                    let at = d.last_frame_offset() as usize;
                    let bytes = f.encode();
                    assert_eq!(&stream[at..at + bytes.len()], &bytes[..]);
                    if let Ok(r) = lx::Reply::parse(&f) {
                        assert_eq!(r.encode(f.id()), Some(f));
                    }
                    if let Ok(q) = lx::Request::parse(&f) {
                        assert_eq!(q.encode(f.id()), Ok(f));
                    }
                }
                Ok(lx::Decoded::NeedMore) => break,
                Err(e) => assert!(e.to_string().starts_with("lx: frame")),
            }
        }
        assert!(d.buffered() < lx::MAX_FRAME_LEN + 24);
    }
    frames
}

fn check_gy53(stream: &[u8], rng: &mut Rng) -> u64 {
    let mut d = gy53::Decoder::new();
    let mut frames = 0;
    let mut i = 0;
    while i < stream.len() {
        let n = 1 + rng.below(24) as usize;
        let chunk = &stream[i..(i + n).min(stream.len())];
        i += chunk.len();
        d.push(chunk);
        loop {
            match d.decode() {
                Ok(gy53::Decoded::Measurement(m)) => {
                    frames += 1;
                    let at = d.last_frame_offset() as usize;
                    assert_eq!(&stream[at..at + gy53::FRAME_LEN], &m.encode()[..]);
                }
                Ok(gy53::Decoded::NeedMore) => break,
                Err(e) => assert!(e.to_string().starts_with("gy53: frame")),
            }
        }
        assert!(d.buffered() < gy53::FRAME_LEN + 24);
    }
    frames
}

#[test]
fn byte_soup_never_panics_and_frames_round_trip() {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let (mut lx_frames, mut gy_frames) = (0, 0);
    for round in 0..300 {
        let len = 1 + rng.below(600) as usize;
        let stream = soup(&mut rng, len);
        lx_frames += check_lx(&stream, &mut rng);
        gy_frames += check_gy53(&stream, &mut rng);
        // Pure noise too: no planted frames at all.
        let noise: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
        check_lx(&noise, &mut rng);
        check_gy53(&noise, &mut rng);
        let _ = round;
    }
    // The planted frames were found, so the soup really exercised the decoding paths.
    assert!(lx_frames > 1000, "lx frames {lx_frames}");
    assert!(gy_frames > 1000, "gy53 frames {gy_frames}");
}

#[test]
fn command_parsers_never_panic_on_any_short_input() {
    for a in 0..=255u8 {
        for b in [0x15u8, 0x45, 0x50, 0x53, 0xAE, a] {
            let _ = gy53::Command::parse(&[0xA5, b, a]);
            let _ = gy53::Command::parse(&[a, b]);
        }
        let f = lx::Frame::new(1, a, &[a, a, a, a]).unwrap();
        let _ = lx::Request::parse(&f);
        let _ = lx::Reply::parse(&f);
    }
}
