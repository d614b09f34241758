//! Our HEARTBEAT and the autopilot's: [`our_heartbeat`] is what we send (an onboard controller,
//! not an autopilot), [`HeartbeatMonitor`] is the sans-IO link-state machine that turns what the
//! autopilot sends, and its absence, into [`LinkEvent`]s.
//!
//! Two clocks, because one missed 1 Hz heartbeat is not a lost link: the link is up while
//! *anything* from the autopilot arrived within `link_timeout` (PX4 streams attitude and position
//! at tens of Hz, so a short silence means the link is gone) and its HEARTBEAT within
//! `heartbeat_timeout` (a few periods, as MAVLink suggests for RF links: the heartbeat carries the
//! armed state and mode, and an autopilot that streams but stopped beating is faulted). A lockstep
//! simulator running at half speed halves PX4's rates in wall time; both bounds must survive that.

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

/// Connected / Lost / Regained from the times of the autopilot's messages and heartbeats.
#[derive(Debug, Clone)]
pub struct HeartbeatMonitor {
    link_timeout: Duration,
    heartbeat_timeout: Duration,
    last_heartbeat: Option<Instant>,
    last_message: Option<Instant>,
    state: State,
}

impl HeartbeatMonitor {
    pub fn new(link_timeout: Duration, heartbeat_timeout: Duration) -> Self {
        Self {
            link_timeout,
            heartbeat_timeout,
            last_heartbeat: None,
            last_message: None,
            state: State::Never,
        }
    }

    /// Any message from the autopilot other than HEARTBEAT: proof the link carries, but it
    /// neither connects nor regains (only a heartbeat says who is there and in what state).
    pub fn on_message(&mut self, now: Instant) {
        self.last_message = Some(now);
    }

    pub fn on_heartbeat(&mut self, now: Instant) -> Option<LinkEvent> {
        self.last_heartbeat = Some(now);
        self.last_message = Some(now);
        let event = match self.state {
            State::Never => Some(LinkEvent::Connected),
            State::Lost => Some(LinkEvent::Regained),
            State::Up => None,
        };
        self.state = State::Up;
        event
    }

    /// Call periodically; reports [`LinkEvent::Lost`] once when the autopilot has been silent
    /// for `link_timeout` or its heartbeat is `heartbeat_timeout` overdue.
    pub fn poll(&mut self, now: Instant) -> Option<LinkEvent> {
        if self.state != State::Up {
            return None;
        }
        let overdue = |last: Option<Instant>, limit: Duration| {
            last.is_none_or(|t| now.saturating_duration_since(t) > limit)
        };
        if overdue(self.last_message, self.link_timeout)
            || overdue(self.last_heartbeat, self.heartbeat_timeout)
        {
            self.state = State::Lost;
            return Some(LinkEvent::Lost);
        }
        None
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

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn connected_lost_regained() {
        let t0 = Instant::now();
        let mut m = HeartbeatMonitor::new(ms(1500), ms(3500));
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

    /// Telemetry flowing, heartbeats missed: the link stays up until the heartbeat bound. With
    /// heartbeats alone and 1.5 s, one lost 1 Hz heartbeat (or PX4 in lockstep at 0.6× real time,
    /// which is how CI failed) declared the link lost mid-flight.
    #[test]
    fn a_missed_heartbeat_is_not_a_lost_link_while_telemetry_flows() {
        let t0 = Instant::now();
        let mut m = HeartbeatMonitor::new(ms(1500), ms(3500));
        assert_eq!(m.on_heartbeat(t0), Some(LinkEvent::Connected));
        for i in 1..=34 {
            m.on_message(t0 + ms(100 * i));
            assert_eq!(
                m.poll(t0 + ms(100 * i + 50)),
                None,
                "at {} ms",
                100 * i + 50
            );
        }
        assert_eq!(
            m.poll(t0 + ms(3600)),
            Some(LinkEvent::Lost),
            "heartbeat 3.6 s overdue"
        );
    }

    #[test]
    fn silence_loses_the_link_before_the_heartbeat_bound() {
        let t0 = Instant::now();
        let mut m = HeartbeatMonitor::new(ms(1500), ms(3500));
        m.on_heartbeat(t0);
        m.on_message(t0 + ms(500));
        assert_eq!(m.poll(t0 + ms(1900)), None);
        assert_eq!(m.poll(t0 + ms(2100)), Some(LinkEvent::Lost));
        m.on_message(t0 + ms(2200));
        assert!(!m.is_up(), "telemetry alone does not regain the link");
        assert_eq!(m.on_heartbeat(t0 + ms(2300)), Some(LinkEvent::Regained));
    }

    #[test]
    fn telemetry_before_the_first_heartbeat_does_not_connect() {
        let t0 = Instant::now();
        let mut m = HeartbeatMonitor::new(ms(1500), ms(3500));
        m.on_message(t0);
        assert_eq!(m.poll(t0 + ms(100)), None);
        assert!(!m.ever_connected());
    }
}
