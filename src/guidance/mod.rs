//! Guidance: the control laws between the mission's targets and the link's setpoints.
//!
//! The mission says where the vehicle should be; the link carries setpoints to PX4 and holds no
//! law of its own. The companion position loop (the paper's split: position here, velocity in
//! PX4) lives here and is handed to the link's streamer at start through
//! [`crate::link::PositionLaw`], so the streamer can step it on every tick, on a position whose
//! age it has just checked, and data flows one way: mission → guidance → link.

mod position_pid;

pub use position_pid::{AxisGains, PositionPid};

use crate::config::OffboardConfig;
use crate::link::OffboardSetup;

/// The streamer the daemon runs: `[offboard]`'s rate and its companion position loop.
pub fn offboard_setup(cfg: &OffboardConfig) -> OffboardSetup {
    OffboardSetup {
        rate_hz: cfg.rate_hz,
        law: Some(Box::new(PositionPid::from_config(cfg))),
    }
}
