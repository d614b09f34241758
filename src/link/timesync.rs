//! TIMESYNC: answer PX4's requests, estimate the offset to the autopilot's clock.
//!
//! Sans-IO: [`answer`] builds the reply to a request, [`OffsetEstimator`] turns replies to our own
//! requests into an offset. Our clock is [`mono_ns`] (monotonic, from the first call in this
//! process). The async shell in `connection.rs` does the sending.
//!
//! Convergence after [`CONVERGENCE_SAMPLES`] = 20 good samples (2 s at 10 Hz). PX4 waits 500
//! because its filter gains shrink slowly for long-run drift tracking; we only need the offset to
//! stamp aiding to well under EKF2's own timing jitter. Each sample passing the RTT < 10 ms gate
//! is off by at most RTT/2 (< 5 ms, ~0.1 ms on localhost); 20 samples are a running mean of the
//! first 10 then two time constants of the α = 0.1 exponential filter, so the estimate averages
//! ≥ 10 samples (noise /√10) before anyone uses it.

use std::sync::OnceLock;
use std::time::Instant;

use mavlink::dialects::common::TIMESYNC_DATA;

/// Good samples needed before the offset is used.
pub const CONVERGENCE_SAMPLES: u32 = 20;
/// PX4's MAX_RTT_SAMPLE: slower round trips say nothing reliable about the offset.
pub const MAX_RTT_NS: i64 = 10_000_000;
/// Steady-state gain of the exponential filter.
pub const FILTER_ALPHA: f64 = 0.1;
/// As PX4: once converged, this many consecutive samples off by more than [`JUMP_NS`] reset.
pub const JUMP_SAMPLES: u32 = 5;
pub const JUMP_NS: f64 = 100_000_000.0;

/// What the offset estimator knows.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TimesyncState {
    /// autopilot_time_ns − our_time_ns, once estimated.
    pub offset_ns: Option<i64>,
    pub rtt_ns: Option<i64>,
    pub converged: bool,
    pub samples: u32,
}

impl TimesyncState {
    /// Our monotonic time (ns, [`mono_ns`]) in the autopilot's clock in µs; 0 until converged.
    /// For reading the autopilot's own stamps against ours — not for stamping outgoing aiding:
    /// PX4 maps companion stamps into its clock itself (see `link::vision`).
    pub fn to_autopilot_us(&self, our_ns: i64) -> u64 {
        match (self.converged, self.offset_ns) {
            (true, Some(off)) => {
                let t = our_ns.saturating_add(off);
                if t > 0 {
                    (t / 1000) as u64
                } else {
                    0
                }
            }
            _ => 0,
        }
    }
}

/// Our monotonic clock in ns since the first call in this process.
pub fn mono_ns() -> i64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    let epoch = EPOCH.get_or_init(Instant::now);
    epoch.elapsed().as_nanos() as i64
}

/// The reply to a TIMESYNC request (tc1 == 0): tc1 = our clock, ts1 echoed. `None` for a reply
/// (tc1 != 0), which must never be answered or the two sides ping-pong forever.
pub fn answer(msg: &TIMESYNC_DATA, our_now_ns: i64, from: (u8, u8)) -> Option<TIMESYNC_DATA> {
    if msg.tc1 != 0 {
        return None;
    }
    Some(TIMESYNC_DATA {
        tc1: our_now_ns.max(1),
        ts1: msg.ts1,
        target_system: from.0,
        target_component: from.1,
    })
}

/// Our own request, stamped with our clock.
pub fn request(our_now_ns: i64, to: (u8, u8)) -> TIMESYNC_DATA {
    TIMESYNC_DATA {
        tc1: 0,
        ts1: our_now_ns,
        target_system: to.0,
        target_component: to.1,
    }
}

/// The offset filter fed with replies to our requests.
#[derive(Debug, Clone, Default)]
pub struct OffsetEstimator {
    offset_ns: Option<f64>,
    rtt_ns: Option<i64>,
    good: u32,
    jumps: u32,
    rejected_rtt: u64,
}

impl OffsetEstimator {
    pub fn new() -> Self {
        Self::default()
    }

    /// A reply: `tc1` = the autopilot's time when it answered, `ts1` = our request's stamp.
    /// PX4's formula seen from our side: offset = tc1 − (ts1 + now)/2 (autopilot − ours).
    /// Returns whether the sample was used.
    pub fn on_reply(&mut self, our_now_ns: i64, tc1: i64, ts1: i64) -> bool {
        if tc1 <= 0 || ts1 <= 0 || ts1 > our_now_ns {
            return false;
        }
        let rtt = our_now_ns - ts1;
        self.rtt_ns = Some(rtt);
        if rtt >= MAX_RTT_NS {
            self.rejected_rtt += 1;
            return false;
        }
        let sample = tc1 as f64 - (ts1 as f64 + our_now_ns as f64) / 2.0;
        match self.offset_ns {
            None => {
                self.offset_ns = Some(sample);
                self.good = 1;
            }
            Some(est) => {
                if self.good >= CONVERGENCE_SAMPLES && (sample - est).abs() > JUMP_NS {
                    self.jumps += 1;
                    if self.jumps > JUMP_SAMPLES {
                        tracing::warn!("timesync: time jump detected, resetting the offset filter");
                        *self = OffsetEstimator::default();
                        self.offset_ns = Some(sample);
                        self.good = 1;
                    }
                    return false;
                }
                self.jumps = 0;
                // A running mean first (no start-up bias), then a fixed-gain filter that tracks drift.
                let alpha = (1.0 / (self.good as f64 + 1.0)).max(FILTER_ALPHA);
                self.offset_ns = Some(est + alpha * (sample - est));
                self.good = self.good.saturating_add(1);
            }
        }
        true
    }

    pub fn rejected_rtt(&self) -> u64 {
        self.rejected_rtt
    }

    pub fn state(&self) -> TimesyncState {
        TimesyncState {
            offset_ns: self.offset_ns.map(|o| o.round() as i64),
            rtt_ns: self.rtt_ns,
            converged: self.good >= CONVERGENCE_SAMPLES,
            samples: self.good,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_requests_only() {
        let req = TIMESYNC_DATA {
            tc1: 0,
            ts1: 123_456,
            ..Default::default()
        };
        let a = answer(&req, 999, (1, 1)).unwrap();
        assert_eq!(a.tc1, 999);
        assert_eq!(a.ts1, 123_456);
        let reply = TIMESYNC_DATA {
            tc1: 5,
            ts1: 6,
            ..Default::default()
        };
        assert!(answer(&reply, 999, (1, 1)).is_none());
        // tc1 must be > 0 even at our clock's origin, or it reads as a request.
        assert!(answer(&req, 0, (1, 1)).unwrap().tc1 > 0);
    }

    #[test]
    fn recovers_offset_and_converges() {
        let offset: i64 = 5_000_000_000; // autopilot 5 s ahead
        let mut est = OffsetEstimator::new();
        let mut now = 1_000_000_000i64;
        for i in 0..CONVERGENCE_SAMPLES {
            assert!(!est.state().converged);
            let ts1 = now;
            let one_way = 200_000 + (i as i64 % 3) * 50_000; // 0.2–0.3 ms, symmetric
            let tc1 = ts1 + one_way + offset;
            now = ts1 + 2 * one_way;
            assert!(est.on_reply(now, tc1, ts1));
            now += 100_000_000;
        }
        let s = est.state();
        assert!(s.converged);
        assert_eq!(s.samples, CONVERGENCE_SAMPLES);
        assert!(
            (s.offset_ns.unwrap() - offset).abs() < 1_000,
            "{:?}",
            s.offset_ns
        );
        assert_eq!(
            s.to_autopilot_us(1_000_000),
            ((1_000_000 + offset) / 1000) as u64
        );
    }

    #[test]
    fn slow_round_trips_are_rejected() {
        let mut est = OffsetEstimator::new();
        assert!(!est.on_reply(20_000_000, 15_000_000, 5_000_000)); // 15 ms RTT
        assert_eq!(est.state().samples, 0);
        assert_eq!(est.rejected_rtt(), 1);
        assert_eq!(est.state().offset_ns, None);
    }

    #[test]
    fn unconverged_stamps_are_zero() {
        let mut est = OffsetEstimator::new();
        assert!(est.on_reply(2_000_000, 1_000_000, 1_000_000));
        assert_eq!(est.state().to_autopilot_us(1_000_000_000), 0);
        assert_eq!(TimesyncState::default().to_autopilot_us(5), 0);
    }

    #[test]
    fn time_jump_resets_after_five() {
        let mut est = OffsetEstimator::new();
        let mut now = 1_000_000i64;
        for _ in 0..CONVERGENCE_SAMPLES {
            let ts1 = now;
            now += 200_000;
            est.on_reply(now, ts1 + 100_000, ts1);
            now += 1_000_000;
        }
        assert!(est.state().converged);
        let jump = 10_000_000_000i64;
        for k in 0..=JUMP_SAMPLES {
            let ts1 = now;
            now += 200_000;
            est.on_reply(now, ts1 + 100_000 + jump, ts1);
            now += 1_000_000;
            if k < JUMP_SAMPLES {
                assert!(est.state().converged);
            }
        }
        let s = est.state();
        assert!(!s.converged);
        assert!((s.offset_ns.unwrap() - jump).abs() < 1_000);
    }
}
