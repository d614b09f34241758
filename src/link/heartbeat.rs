//! Our HEARTBEAT and the autopilot's: [`our_heartbeat`] is what we send (an onboard controller,
//! not an autopilot), [`HeartbeatMonitor`] is the sans-IO link-state machine that turns the
//! autopilot's heartbeats and their absence into [`LinkEvent`]s.

use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};

use super::LinkEvent;

/// HEARTBEAT as PX4 expects from a companion: MAV_TYPE_ONBOARD_CONTROLLER (18), autopilot
/// INVALID (8), so nobody mistakes us for a second flight controller.
pub fn our_heartbeat() -> HEARTBEAT_DATA {
    HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Never,
    Up,
    Lost,
}

/// Connected / Lost / Regained from the autopilot's heartbeat times.
#[derive(Debug, Clone)]
pub struct HeartbeatMonitor {
    timeout: Duration,
    last: Option<Instant>,
    state: State,
}

impl HeartbeatMonitor {
    pub fn new(timeout: Duration) -> Self {
        Self {
            timeout,
            last: None,
            state: State::Never,
        }
    }

    pub fn on_heartbeat(&mut self, now: Instant) -> Option<LinkEvent> {
        self.last = Some(now);
        let event = match self.state {
            State::Never => Some(LinkEvent::Connected),
            State::Lost => Some(LinkEvent::Regained),
            State::Up => None,
        };
        self.state = State::Up;
        event
    }

    /// Call periodically; reports [`LinkEvent::Lost`] once when the heartbeat is overdue.
    pub fn poll(&mut self, now: Instant) -> Option<LinkEvent> {
        match (self.state, self.last) {
            (State::Up, Some(last)) if now.saturating_duration_since(last) > self.timeout => {
                self.state = State::Lost;
                Some(LinkEvent::Lost)
            }
            _ => None,
        }
    }

    pub fn is_up(&self) -> bool {
        self.state == State::Up
    }

    pub fn ever_connected(&self) -> bool {
        self.state != State::Never
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity() {
        let hb = our_heartbeat();
        assert_eq!(hb.mavtype as u8, 18);
        assert_eq!(hb.autopilot as u8, 8);
    }

    #[test]
    fn connected_lost_regained() {
        let t0 = Instant::now();
        let mut m = HeartbeatMonitor::new(Duration::from_millis(1500));
        assert_eq!(m.poll(t0), None);
        assert!(!m.is_up());
        assert_eq!(m.on_heartbeat(t0), Some(LinkEvent::Connected));
        assert_eq!(m.on_heartbeat(t0 + Duration::from_secs(1)), None);
        assert_eq!(m.poll(t0 + Duration::from_millis(2400)), None);
        assert_eq!(
            m.poll(t0 + Duration::from_millis(2600)),
            Some(LinkEvent::Lost)
        );
        assert_eq!(
            m.poll(t0 + Duration::from_millis(3000)),
            None,
            "lost is reported once"
        );
        assert!(!m.is_up());
        assert_eq!(
            m.on_heartbeat(t0 + Duration::from_secs(4)),
            Some(LinkEvent::Regained)
        );
        assert!(m.is_up());
    }
}
