//! Frames for the vision tests that run the STAND-IN detector (tests/fixtures/vision): a 424×240
//! grey image with one bright bar, which the stub model scores, and depth 0.9 m everywhere.
//! Included by path from each test file that needs it.

#![allow(dead_code)]

use aerograsp::vision::frame::{Frame, FrameHeader};

/// Depth of every pixel of [`bar_frame`], metres.
pub const BAR_DEPTH_M: f64 = 0.9;

pub fn bar_frame(seq: u64) -> Frame {
    let (w, h) = (424usize, 240usize);
    let mut rgb = vec![90u8; w * h * 3];
    for y in 60..90 {
        for x in 100..180 {
            rgb[(y * w + x) * 3..][..3].copy_from_slice(&[230, 240, 250]);
        }
    }
    Frame {
        header: FrameHeader {
            seq,
            stamp_us: seq * 33_000,
            width: w as u32,
            height: h as u32,
            fx: 308.0,
            fy: 308.0,
            cx: 211.5,
            cy: 119.5,
            depth_scale: 0.001,
        },
        rgb,
        depth: vec![(BAR_DEPTH_M * 1000.0) as u16; w * h],
    }
}
