//! The MAVLink link to PX4: one connection, the tasks that keep it alive (heartbeat, timesync,
//! telemetry, offboard streamer) and a cloneable [`Link`] handle the rest of the daemon uses.
//!
//! CONTRACT (shared by the link and daemon authors): the public items in this file are the API the
//! daemon, the mission and the control socket build on. Their signatures stay; bodies and private
//! items are free. Add items as needed.

pub mod command;
pub mod connection;
pub mod heartbeat;
pub mod offboard;
pub mod params;
pub mod px4_mode;
pub mod telemetry;
pub mod timesync;
pub mod vision;
pub mod bench;

use std::time::Duration;

use tokio::sync::{broadcast, watch};

use crate::config::{LinkConfig, OffboardConfig};

pub use command::CommandError;
pub use offboard::{Offboard, Setpoint};
pub use params::{ParamError, ParamValue};
pub use px4_mode::Px4Mode;
pub use telemetry::{LandedState, Telemetry};
pub use timesync::TimesyncState;

/// Something every part of the daemon may react to.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkEvent {
    /// The first autopilot HEARTBEAT arrived.
    Connected,
    /// No autopilot HEARTBEAT for `link_timeout_s`.
    Lost,
    /// A HEARTBEAT arrived again after [`LinkEvent::Lost`].
    Regained,
    /// A STATUSTEXT from the autopilot (also logged).
    StatusText { severity: u8, text: String },
}

/// Counters of what the reader saw; for status and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkStats {
    pub frames_received: u64,
    /// Frames that failed to parse (bad CRC, unknown id, truncated): skipped, never fatal.
    pub malformed: u64,
    /// Well-formed messages from a system/component we do not talk to: ignored.
    pub foreign: u64,
    pub frames_sent: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link: cannot open '{address}': {source}")]
    Open { address: String, source: std::io::Error },
    #[error("link: signing key '{path}': {reason}")]
    SigningKey { path: String, reason: String },
    #[error("link: no heartbeat from the autopilot within {0:?}")]
    NoHeartbeat(Duration),
    #[error("link: stopped")]
    Stopped,
}

/// Cloneable handle to the running link tasks.
#[derive(Clone)]
pub struct Link {
    _private: (),
}

impl Link {
    /// Opens `cfg.address`, spawns the link tasks and returns at once (it does not wait for the
    /// autopilot). Every task stops when `shutdown` turns true; the offboard streamer stops
    /// sending, so PX4 holds and then applies COM_OBL_RC_ACT.
    pub async fn start(
        cfg: &LinkConfig,
        offboard: &OffboardConfig,
        shutdown: watch::Receiver<bool>,
    ) -> Result<Link, LinkError> {
        let _ = (cfg, offboard, shutdown);
        todo!("link::Link::start")
    }

    /// Waits until the autopilot's heartbeat has been seen.
    pub async fn wait_connected(&self, timeout: Duration) -> Result<(), LinkError> {
        let _ = timeout;
        todo!()
    }

    /// Latest-value telemetry.
    pub fn telemetry(&self) -> watch::Receiver<Telemetry> {
        todo!()
    }

    pub fn events(&self) -> broadcast::Receiver<LinkEvent> {
        todo!()
    }

    pub fn stats(&self) -> LinkStats {
        todo!()
    }

    pub fn timesync(&self) -> watch::Receiver<TimesyncState> {
        todo!()
    }

    /// COMMAND_LONG to the autopilot with ACK wait and retries (confirmation counter bumped on
    /// each retry). A denial carries PX4's STATUSTEXT reason when one came.
    pub async fn command_long(
        &self,
        command: mavlink::dialects::common::MavCmd,
        params: [f32; 7],
    ) -> Result<(), CommandError> {
        let _ = (command, params);
        todo!()
    }

    pub async fn arm(&self, force: bool) -> Result<(), CommandError> {
        let _ = force;
        todo!()
    }

    pub async fn disarm(&self, force: bool) -> Result<(), CommandError> {
        let _ = force;
        todo!()
    }

    /// DO_SET_MODE in PX4's form (param1 base_mode with CUSTOM_MODE_ENABLED, param2 main, param3 sub).
    pub async fn set_mode(&self, mode: Px4Mode) -> Result<(), CommandError> {
        let _ = mode;
        todo!()
    }

    /// NAV_LAND (AUTO.LAND).
    pub async fn land(&self) -> Result<(), CommandError> {
        todo!()
    }

    /// AUTO.LOITER.
    pub async fn hold(&self) -> Result<(), CommandError> {
        todo!()
    }

    pub async fn param_get(&self, name: &str) -> Result<ParamValue, ParamError> {
        let _ = name;
        todo!()
    }

    /// Sets and waits for the PARAM_VALUE echo; returns the echoed value.
    pub async fn param_set(&self, name: &str, value: ParamValue) -> Result<ParamValue, ParamError> {
        let _ = (name, value);
        todo!()
    }

    /// The offboard setpoint streamer.
    pub fn offboard(&self) -> &Offboard {
        todo!()
    }
}
