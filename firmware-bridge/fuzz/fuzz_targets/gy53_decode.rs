//! Fuzz target: the GY-53 decoder and command parser on arbitrary bytes, fed in chunks whose
//! sizes come from the input. It must never panic, and every measurement it returns must
//! re-encode to exactly the 8 bytes it was found at.

#![no_main]

use firmware_bridge::gy53::{Command, Decoded, Decoder, FRAME_LEN};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&chunk_seed, stream)) = data.split_first() else {
        return;
    };
    for w in stream.windows(3).take(64) {
        if let Ok(c) = Command::parse(w) {
            assert_eq!(&c.encode()[..], w);
        }
    }
    let chunk = usize::from(chunk_seed % 16) + 1;
    let mut d = Decoder::new();
    for c in stream.chunks(chunk) {
        d.push(c);
        loop {
            match d.decode() {
                Ok(Decoded::Measurement(m)) => {
                    let at = d.last_frame_offset() as usize;
                    assert_eq!(&stream[at..at + FRAME_LEN], &m.encode()[..]);
                }
                Ok(Decoded::NeedMore) => break,
                Err(e) => {
                    let _ = e.to_string();
                }
            }
        }
    }
});
