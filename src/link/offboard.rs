//! The offboard setpoint streamer.
//!
//! PX4 only stays in (and only enters) OFFBOARD while a setpoint stream is alive, so the stream
//! is a task of its own that repeats the latest [`Setpoint`] at `rate_hz` whatever the mission is
//! doing. The sans-IO parts — type masks, the message builder, what goes on the wire for a
//! setpoint ([`wire_setpoint`]) — are plain functions. The link holds no control law: a
//! [`Setpoint::CompanionPosition`] is closed by the [`PositionLaw`] it is given at start
//! (`guidance::PositionPid` in the daemon), on a position whose age the streamer checks.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavFrame, MavMessage, PositionTargetTypemask as Tm, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use nalgebra::Vector3;
use tokio::sync::watch;

use super::connection::Conn;
use super::telemetry::Telemetry;

/// What the streamer sends; it repeats the latest at `rate_hz`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// PX4 closes the position loop (type mask position + yaw, 2552).
    Position { p_ned_m: Vector3<f64>, yaw_rad: f64 },
    /// Velocity + yaw (type mask 2503).
    Velocity {
        v_ned_mps: Vector3<f64>,
        yaw_rad: f64,
    },
    /// The paper's split: the companion runs the position PID and sends velocity setpoints
    /// (limited by `[offboard]`), PX4 runs the velocity loop.
    CompanionPosition { p_ned_m: Vector3<f64>, yaw_rad: f64 },
}

/// Position + yaw: ignore velocity, acceleration and yaw rate (MAVSDK's `set_position_ned`).
pub fn mask_position_yaw() -> Tm {
    Tm::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_VZ_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
}

/// Velocity + yaw: ignore position, acceleration and yaw rate.
pub fn mask_velocity_yaw() -> Tm {
    Tm::POSITION_TARGET_TYPEMASK_X_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_Y_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_Z_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | Tm::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
}

/// The control law behind [`Setpoint::CompanionPosition`], stepped once per streamer tick with a
/// fresh position only (a stale one resets it and the stream stands still).
pub trait PositionLaw: Send + 'static {
    /// The velocity setpoint (NED, m/s) for target `p_sp_ned_m` and measured `p_meas_ned_m`,
    /// `dt_s` after the previous step (0 on the first after a reset).
    fn step(
        &mut self,
        dt_s: f64,
        p_sp_ned_m: Vector3<f64>,
        p_meas_ned_m: Vector3<f64>,
    ) -> Vector3<f64>;
    /// Forgets integrator and derivative history (a new setpoint kind, a restart, a stale position).
    fn reset(&mut self);
}

/// How the streamer runs: its rate and the law for companion positions. Without a law a
/// [`Setpoint::CompanionPosition`] is sent as "stand still" (and warned about), never guessed.
pub struct OffboardSetup {
    pub rate_hz: f64,
    pub law: Option<Box<dyn PositionLaw>>,
}

impl OffboardSetup {
    /// A streamer for position and velocity setpoints only (benches, wire tests).
    pub fn without_law(rate_hz: f64) -> Self {
        Self { rate_hz, law: None }
    }
}

/// What goes on the wire after the companion loop has run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WireSetpoint {
    Position {
        p_ned_m: Vector3<f64>,
        yaw_rad: f64,
    },
    Velocity {
        v_ned_mps: Vector3<f64>,
        yaw_rad: f64,
    },
}

/// SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED for PX4 at `target` (sysid, compid).
pub fn setpoint_message(
    sp: &WireSetpoint,
    target: (u8, u8),
    time_boot_ms: u32,
) -> SET_POSITION_TARGET_LOCAL_NED_DATA {
    let mut m = SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        target_system: target.0,
        target_component: target.1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    };
    let yaw_rad = match *sp {
        WireSetpoint::Position { p_ned_m, yaw_rad } => {
            m.type_mask = mask_position_yaw();
            m.x = p_ned_m.x as f32;
            m.y = p_ned_m.y as f32;
            m.z = p_ned_m.z as f32;
            yaw_rad
        }
        WireSetpoint::Velocity { v_ned_mps, yaw_rad } => {
            m.type_mask = mask_velocity_yaw();
            m.vx = v_ned_mps.x as f32;
            m.vy = v_ned_mps.y as f32;
            m.vz = v_ned_mps.z as f32;
            yaw_rad
        }
    };
    if yaw_rad.is_finite() {
        m.yaw = yaw_rad as f32;
    } else {
        // No heading known: PX4 keeps the one it has (yaw 0 would turn the vehicle north).
        m.type_mask |= Tm::POSITION_TARGET_TYPEMASK_YAW_IGNORE;
    }
    m
}

#[derive(Debug, Default)]
struct StreamState {
    setpoint: Option<Setpoint>,
    streaming: bool,
    /// Start of the current gap-free run of sends.
    since: Option<Instant>,
    last_sent: Option<Instant>,
    /// Bumped on start/stop and on a change of setpoint kind, so the PID resets.
    generation: u64,
}

pub(crate) struct OffboardShared {
    state: Mutex<StreamState>,
    telemetry: watch::Receiver<Telemetry>,
    period: Duration,
    sent: AtomicU64,
}

/// Handle to the streamer task (part of [`super::Link`]).
pub struct Offboard {
    shared: Arc<OffboardShared>,
}

/// Hold where the vehicle is, facing where it faces; unknown (or stale) parts are left to PX4:
/// no position means "do not move", no heading is a NaN yaw, sent as "yaw ignored".
fn hold_setpoint(t: &Telemetry, now: Instant) -> Setpoint {
    let yaw_rad = t.fresh_yaw_rad(now).unwrap_or(f64::NAN);
    match t.fresh_p_ned_m(now) {
        Some(p_ned_m) => Setpoint::Position { p_ned_m, yaw_rad },
        // Without a position estimate "hold" can only mean "do not move".
        None => Setpoint::Velocity {
            v_ned_mps: Vector3::zeros(),
            yaw_rad,
        },
    }
}

fn kind(sp: &Setpoint) -> u8 {
    match sp {
        Setpoint::Position { .. } => 0,
        Setpoint::Velocity { .. } => 1,
        Setpoint::CompanionPosition { .. } => 2,
    }
}

impl Offboard {
    pub(crate) fn new(telemetry: watch::Receiver<Telemetry>, rate_hz: f64) -> Self {
        let rate = if rate_hz.is_finite() && rate_hz > 0.0 {
            rate_hz
        } else {
            20.0
        };
        Self {
            shared: Arc::new(OffboardShared {
                state: Mutex::new(StreamState::default()),
                telemetry,
                period: Duration::from_secs_f64(1.0 / rate),
                sent: AtomicU64::new(0),
            }),
        }
    }

    pub(crate) fn shared(&self) -> Arc<OffboardShared> {
        self.shared.clone()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, StreamState> {
        self.shared.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Replaces the setpoint the streamer repeats.
    pub fn set(&self, setpoint: Setpoint) {
        let mut s = self.lock();
        if s.setpoint.map(|old| kind(&old)) != Some(kind(&setpoint)) {
            s.generation += 1;
        }
        s.setpoint = Some(setpoint);
    }
    /// Starts streaming (the latest setpoint, or hold-current-position if none).
    pub fn start(&self) {
        let hold = hold_setpoint(&self.shared.telemetry.borrow(), Instant::now());
        let mut s = self.lock();
        if s.streaming {
            return;
        }
        if s.setpoint.is_none() {
            s.setpoint = Some(hold);
        }
        s.streaming = true;
        s.since = None;
        s.generation += 1;
    }
    /// Stops streaming (PX4 then holds for COM_FAIL_ACT_T and applies COM_OBL_RC_ACT if in offboard).
    /// The setpoint is forgotten too, so a later `start()` holds where the vehicle is then
    /// instead of resuming an old target.
    pub fn stop(&self) {
        let mut s = self.lock();
        s.streaming = false;
        s.setpoint = None;
        s.since = None;
        s.generation += 1;
    }
    pub fn is_streaming(&self) -> bool {
        self.lock().streaming
    }
    /// How long the stream has been running without a gap; the mission waits for `prestream_s`.
    pub fn streaming_for(&self) -> std::time::Duration {
        let s = self.lock();
        match (s.streaming, s.since, s.last_sent) {
            (true, Some(since), Some(last)) if last.elapsed() <= self.shared.period * 3 => {
                since.elapsed()
            }
            _ => Duration::ZERO,
        }
    }
    /// The setpoint the streamer repeats now.
    pub fn setpoint(&self) -> Option<Setpoint> {
        self.lock().setpoint
    }
    /// SET_POSITION_TARGET_LOCAL_NED messages sent so far.
    pub fn sent(&self) -> u64 {
        self.shared.sent.load(Ordering::Relaxed)
    }
}

/// What goes on the wire for `setpoint` at `now`, `dt_s` after the previous tick (0 on the first).
/// The companion loop closes on a fresh position only: on a stale one it would keep commanding
/// the velocity that the last known error asked for (a climb, say) for as long as the stream
/// lives, so it sends "stand still" and forgets its state instead; so it does without a law.
/// The bool says it stood still.
pub fn wire_setpoint(
    setpoint: Setpoint,
    t: &Telemetry,
    now: Instant,
    dt_s: f64,
    law: Option<&mut (dyn PositionLaw + '_)>,
) -> (WireSetpoint, bool) {
    match setpoint {
        // the mission frame into PX4's: the one place they meet (reference: telemetry)
        Setpoint::Position { p_ned_m, yaw_rad } => (
            WireSetpoint::Position {
                p_ned_m: p_ned_m + t.frame_offset_ned_m,
                yaw_rad,
            },
            false,
        ),
        Setpoint::Velocity { v_ned_mps, yaw_rad } => {
            (WireSetpoint::Velocity { v_ned_mps, yaw_rad }, false)
        }
        Setpoint::CompanionPosition { p_ned_m, yaw_rad } => match (t.fresh_p_ned_m(now), law) {
            (Some(p_meas), Some(law)) => (
                WireSetpoint::Velocity {
                    v_ned_mps: law.step(dt_s, p_ned_m, p_meas),
                    yaw_rad,
                },
                false,
            ),
            (_, law) => {
                if let Some(law) = law {
                    law.reset();
                }
                let still = WireSetpoint::Velocity {
                    v_ned_mps: Vector3::zeros(),
                    yaw_rad,
                };
                (still, true)
            }
        },
    }
}

/// After the first, one failed setpoint send in this many is logged.
const SEND_FAILURE_LOG_EVERY: u64 = 100;

/// The streamer task: one tick per period (missed ticks skipped, never bunched), sending the
/// latest setpoint while streaming.
pub(crate) async fn run_streamer(
    shared: Arc<OffboardShared>,
    conn: Arc<Conn>,
    mut law: Option<Box<dyn PositionLaw>>,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut generation = u64::MAX;
    let mut last_tick: Option<Instant> = None;
    // Consecutive failed sends: a stream that is reconnecting fails every tick, so only the
    // first failure of a run and one in SEND_FAILURE_LOG_EVERY are warned about.
    let mut failures: u64 = 0;
    // Whether the companion loop is standing still for want of a fresh position (logged on change).
    let mut standing_blind = false;
    let mut ticker = tokio::time::interval(shared.period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            r = shutdown.changed() => {
                if r.is_err() || *shutdown.borrow() { break; }
                continue;
            }
        }
        let now = Instant::now();
        let (setpoint, gen) = {
            let s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
            if !s.streaming {
                (None, s.generation)
            } else {
                (s.setpoint, s.generation)
            }
        };
        if gen != generation {
            if let Some(law) = law.as_mut() {
                law.reset();
            }
            generation = gen;
            last_tick = None;
        }
        let Some(setpoint) = setpoint else { continue };
        let dt_s = last_tick.map(|t| (now - t).as_secs_f64()).unwrap_or(0.0);
        let (wire, blind) = wire_setpoint(
            setpoint,
            &shared.telemetry.borrow(),
            now,
            dt_s,
            law.as_deref_mut(),
        );
        if blind != standing_blind {
            standing_blind = blind;
            if blind {
                if law.is_none() {
                    tracing::warn!(
                        "offboard: a companion position without a position law; standing still"
                    );
                } else {
                    tracing::warn!(
                        "offboard: no fresh position (none for {:?}); the companion loop stands still",
                        super::telemetry::POSITION_STALE
                    );
                }
            } else {
                tracing::info!("offboard: position fresh again; the companion loop resumes");
            }
        }
        last_tick = Some(now);
        let msg = setpoint_message(&wire, conn.target(), super::time_boot_ms());
        match conn
            .send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(msg))
            .await
        {
            Ok(()) => {
                if failures > 0 {
                    tracing::info!("offboard: setpoints flow again after {failures} failed sends");
                    failures = 0;
                }
                shared.sent.fetch_add(1, Ordering::Relaxed);
                let mut s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
                let gap = s.last_sent.is_none_or(|l| now - l > shared.period * 3);
                if s.since.is_none() || gap {
                    s.since = Some(now);
                }
                s.last_sent = Some(now);
            }
            Err(e) => {
                failures += 1;
                if failures == 1 || failures % SEND_FAILURE_LOG_EVERY == 0 {
                    tracing::warn!("offboard: setpoint not sent ({failures} in a row): {e}");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::telemetry::POSITION_STALE;
    use super::*;

    /// A stand-in law for these tests (the real one is `guidance::PositionPid`): proportional,
    /// counting its resets.
    #[derive(Default)]
    struct Proportional {
        resets: usize,
    }
    impl PositionLaw for Proportional {
        fn step(&mut self, _dt_s: f64, p_sp: Vector3<f64>, p_meas: Vector3<f64>) -> Vector3<f64> {
            p_sp - p_meas
        }
        fn reset(&mut self) {
            self.resets += 1;
        }
    }

    #[test]
    fn masks_match_px4_numbers() {
        assert_eq!(mask_position_yaw().bits(), 2552);
        assert_eq!(mask_position_yaw().bits(), 0x09F8);
        assert_eq!(mask_velocity_yaw().bits(), 2503);
    }

    #[test]
    fn message_fields() {
        let m = setpoint_message(
            &WireSetpoint::Position {
                p_ned_m: Vector3::new(1.0, 2.0, -1.5),
                yaw_rad: 0.5,
            },
            (1, 1),
            42,
        );
        assert_eq!(m.type_mask.bits(), 2552);
        assert_eq!(m.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((m.target_system, m.target_component), (1, 1));
        assert_eq!((m.x, m.y, m.z, m.yaw), (1.0, 2.0, -1.5, 0.5));
        let m = setpoint_message(
            &WireSetpoint::Velocity {
                v_ned_mps: Vector3::new(0.1, 0.0, -0.3),
                yaw_rad: 0.0,
            },
            (1, 1),
            0,
        );
        assert_eq!(m.type_mask.bits(), 2503);
        assert_eq!((m.vx, m.vz), (0.1, -0.3));
    }

    #[test]
    fn hold_uses_position_or_stands_still() {
        let now = Instant::now();
        let mut t = Telemetry::default();
        match hold_setpoint(&t, now) {
            Setpoint::Velocity { v_ned_mps, yaw_rad } => {
                assert_eq!(v_ned_mps, Vector3::zeros());
                assert!(yaw_rad.is_nan(), "no heading known: none commanded");
            }
            other => panic!("{other:?}"),
        }
        t.p_ned_m = Some(Vector3::new(1.0, 2.0, -1.0));
        t.position_received_at = Some(now);
        t.attitude_rpy_rad = Some(Vector3::new(0.0, 0.0, 0.7));
        t.attitude_received_at = Some(now);
        assert_eq!(
            hold_setpoint(&t, now),
            Setpoint::Position {
                p_ned_m: Vector3::new(1.0, 2.0, -1.0),
                yaw_rad: 0.7
            }
        );
        // A second later neither is fresh: hold still, keep PX4's heading.
        let later = now + Duration::from_secs(1);
        assert!(matches!(
            hold_setpoint(&t, later),
            Setpoint::Velocity { yaw_rad, .. } if yaw_rad.is_nan()
        ));
    }

    /// Before: yaw 0 went on the wire with the yaw bit clear, and PX4 turned the vehicle north.
    #[test]
    fn an_unknown_yaw_is_sent_as_yaw_ignored() {
        let sp = WireSetpoint::Velocity {
            v_ned_mps: Vector3::zeros(),
            yaw_rad: f64::NAN,
        };
        let m = setpoint_message(&sp, (1, 1), 0);
        assert!(m
            .type_mask
            .contains(Tm::POSITION_TARGET_TYPEMASK_YAW_IGNORE));
        assert_eq!(m.yaw, 0.0);
        let sp = WireSetpoint::Position {
            p_ned_m: Vector3::zeros(),
            yaw_rad: 0.5,
        };
        let m = setpoint_message(&sp, (1, 1), 0);
        assert_eq!(m.type_mask.bits(), 2552);
        assert_eq!(m.yaw, 0.5);
    }

    /// The companion loop on a position that stopped arriving: before, it kept commanding the
    /// climb the last error asked for (a full-speed climb until the phase timeout).
    #[test]
    fn the_companion_loop_stands_still_on_a_stale_position() {
        let mut law = Proportional::default();
        let t0 = Instant::now();
        let t = Telemetry {
            p_ned_m: Some(Vector3::new(0.0, 0.0, -0.2)),
            position_received_at: Some(t0),
            ..Default::default()
        };
        let sp = Setpoint::CompanionPosition {
            p_ned_m: Vector3::new(0.0, 0.0, -1.5),
            yaw_rad: 0.0,
        };
        let (wire, blind) = wire_setpoint(sp, &t, t0, 0.0, Some(&mut law));
        assert!(!blind);
        let WireSetpoint::Velocity { v_ned_mps, .. } = wire else {
            panic!("{wire:?}")
        };
        assert!(
            v_ned_mps.z < -0.5,
            "climbing while the position is fresh: {v_ned_mps}"
        );
        let late = t0 + POSITION_STALE + Duration::from_millis(20);
        let (wire, blind) = wire_setpoint(sp, &t, late, 0.02, Some(&mut law));
        assert!(blind);
        assert_eq!(
            wire,
            WireSetpoint::Velocity {
                v_ned_mps: Vector3::zeros(),
                yaw_rad: 0.0
            }
        );
        assert_eq!(law.resets, 1, "the law forgets the error it had");
    }

    /// A streamer given no law (a bench, a wire test) never invents one for a companion position.
    #[test]
    fn a_companion_position_without_a_law_stands_still() {
        let now = Instant::now();
        let t = Telemetry {
            p_ned_m: Some(Vector3::new(0.0, 0.0, -0.2)),
            position_received_at: Some(now),
            ..Default::default()
        };
        let sp = Setpoint::CompanionPosition {
            p_ned_m: Vector3::new(0.0, 0.0, -1.5),
            yaw_rad: 0.3,
        };
        let (wire, blind) = wire_setpoint(sp, &t, now, 0.0, None);
        assert!(blind);
        assert_eq!(
            wire,
            WireSetpoint::Velocity {
                v_ned_mps: Vector3::zeros(),
                yaw_rad: 0.3
            }
        );
    }

    /// After PX4's estimate was reset 1 m north, a position held in the mission frame goes on
    /// the wire 1 m further north in PX4's frame: the same place in the world.
    #[test]
    fn a_position_setpoint_goes_out_in_px4s_frame_after_a_reset() {
        let now = Instant::now();
        let t = Telemetry {
            p_ned_m: Some(Vector3::new(0.0, 0.0, -1.5)),
            position_received_at: Some(now),
            frame_offset_ned_m: Vector3::new(1.0, 0.0, 0.0),
            ..Default::default()
        };
        let sp = Setpoint::Position {
            p_ned_m: Vector3::new(0.5, 0.0, -1.5),
            yaw_rad: 0.0,
        };
        let (wire, _) = wire_setpoint(sp, &t, now, 0.0, None);
        assert_eq!(
            wire,
            WireSetpoint::Position {
                p_ned_m: Vector3::new(1.5, 0.0, -1.5),
                yaw_rad: 0.0
            }
        );
    }

    #[test]
    fn stop_forgets_the_setpoint() {
        let now = Instant::now();
        let t = Telemetry {
            p_ned_m: Some(Vector3::new(0.0, 0.0, -0.2)),
            // stamped ahead, so the test's own run time never makes them stale
            position_received_at: Some(now + Duration::from_secs(5)),
            attitude_rpy_rad: Some(Vector3::zeros()),
            attitude_received_at: Some(now + Duration::from_secs(5)),
            ..Default::default()
        };
        let (_tx, rx) = watch::channel(t);
        let off = Offboard::new(rx, 50.0);
        off.set(Setpoint::Position {
            p_ned_m: Vector3::new(0.0, 0.0, -1.5),
            yaw_rad: 0.0,
        });
        off.start();
        assert!(off.is_streaming());
        assert_eq!(off.streaming_for(), Duration::ZERO, "nothing sent yet");
        off.stop();
        assert_eq!(off.setpoint(), None);
        off.start();
        assert_eq!(
            off.setpoint(),
            Some(Setpoint::Position {
                p_ned_m: Vector3::new(0.0, 0.0, -0.2),
                yaw_rad: 0.0
            })
        );
    }
}
