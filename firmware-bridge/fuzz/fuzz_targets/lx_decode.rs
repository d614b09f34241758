//! Fuzz target: the LX decoder on arbitrary bytes, fed in chunks whose sizes come from the
//! input itself. It must never panic; every frame it returns must re-encode to exactly the bytes
//! it was found at; every frame the typed layer accepts must re-encode to the same frame.

#![no_main]

use firmware_bridge::lx::{Decoded, Decoder, Reply, Request};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&chunk_seed, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(chunk_seed % 16) + 1;
    let mut d = Decoder::new();
    for c in stream.chunks(chunk) {
        d.push(c);
        loop {
            match d.decode() {
                Ok(Decoded::Frame(f)) => {
                    let at = d.last_frame_offset() as usize;
                    let bytes = f.encode();
                    assert_eq!(&stream[at..at + bytes.len()], &bytes[..]);
                    if let Ok(r) = Reply::parse(&f) {
                        assert_eq!(r.encode(f.id()), Some(f));
                    }
                    if let Ok(q) = Request::parse(&f) {
                        assert_eq!(q.encode(f.id()), Ok(f));
                    }
                }
                Ok(Decoded::NeedMore) => break,
                Err(e) => {
                    let _ = e.to_string();
                }
            }
        }
    }
});
