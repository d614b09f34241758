//! Intel RealSense D435 frame source (cargo feature `realsense`): NOT IMPLEMENTED, by necessity.
//!
//! librealsense2 is not packaged in Debian (reference devices.md §4: `apt-cache search
//! realsense` is empty on bookworm), so nothing linking it can be built or tested here, and a
//! binding that was never compiled against the library would be a fake. This module states what
//! the real source binds, so the feature has a place to grow; [`RealSenseSource::open`] returns an
//! error saying so instead of pretending.
//!
//! What it would bind (crate `realsense-rust` 1.3.0 over `realsense-sys` 2.56.5, which
//! `pkg-config`s `realsense2`; on the drone Intel's apt repo or a source build with
//! `-DFORCE_RSUSB_BACKEND=true`):
//! - a pipeline with colour RGB8 and depth Z16 at 424×240 (the detector's input size), 30 fps;
//! - the `align` processing block, depth aligned to colour; holes stay 0;
//! - the colour stream's intrinsics (fx, fy, ppx, ppy) for the aligned depth, never the aligned
//!   frame's own profile, which carries the depth intrinsics (librealsense #8268, #3735);
//! - `depth_scale` from the depth sensor's `RS2_OPTION_DEPTH_UNITS` (0.001 by default on D400);
//! - the frame timestamp in the host clock domain as `stamp_us`, and the frame number as `seq`;
//! - each frame handed out as a [`super::frame::Frame`], exactly what the TCP and replay sources give.

use super::frame::{Frame, FrameError};

/// Placeholder for the D435 source; cannot be opened in this build.
#[derive(Debug)]
pub struct RealSenseSource {
    _private: (),
}

impl RealSenseSource {
    pub fn open() -> Result<Self, FrameError> {
        Err(FrameError::Io(
            "realsense: this build has no librealsense2 binding (Debian does not package librealsense2); \
             use the TCP frame stream or a replay folder"
                .into(),
        ))
    }

    pub fn next_frame(&mut self) -> Result<Frame, FrameError> {
        Err(FrameError::Io(
            "realsense: not available in this build".into(),
        ))
    }
}
