//! The Rust frame parser against bytes written by the simulator's own encoder
//! (tests/fixtures/vision/sitl_frame_8x6.agf, from `sitl/aerograsp_sitl/camera.py` via
//! tests/py/make_frame_fixture.py): one file as a replay frame, and the same bytes as a stream at
//! every chunk size.

use std::path::Path;

use aerograsp::vision::frame::{read_frame_file, FrameDecoder};

#[test]
fn simulator_bytes_parse_to_the_known_pattern() {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vision/sitl_frame_8x6.agf");
    let f = read_frame_file(&path).unwrap();
    let h = &f.header;
    assert_eq!(
        (h.seq, h.stamp_us, h.width, h.height),
        (42, 1_234_567_890_123, 8, 6)
    );
    assert_eq!(
        (h.fx, h.fy, h.cx, h.cy, h.depth_scale),
        (308.0, 307.5, 4.0, 3.0, 0.001)
    );
    for i in 0..48usize {
        assert_eq!(
            &f.rgb[3 * i..3 * i + 3],
            &[
                (7 * i % 256) as u8,
                ((7 * i + 1) % 256) as u8,
                ((7 * i + 2) % 256) as u8
            ]
        );
        assert_eq!(f.depth[i], (131 * i % 65536) as u16);
    }

    let bytes = std::fs::read(&path).unwrap();
    let stream = [bytes.clone(), bytes].concat();
    for chunk in 1..=stream.len() {
        let mut dec = FrameDecoder::new();
        let mut n = 0;
        for piece in stream.chunks(chunk) {
            dec.push(piece);
            while let Some(g) = dec.next_frame().unwrap() {
                assert_eq!(g, f);
                n += 1;
            }
        }
        assert_eq!(n, 2, "chunk size {chunk}");
    }
}
