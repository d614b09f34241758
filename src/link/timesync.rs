//! TIMESYNC: answer PX4's requests, estimate the offset to the autopilot's clock.

/// What the offset estimator knows.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TimesyncState {
    /// autopilot_time_ns − our_time_ns, once estimated.
    pub offset_ns: Option<i64>,
    pub rtt_ns: Option<i64>,
    pub converged: bool,
    pub samples: u32,
}
