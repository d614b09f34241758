//! VIO in, aiding out: receives the VIO's ODOMETRY on its own MAVLink connection, rotates it into
//! PX4's frames (through `crate::frames`), attaches covariances and reset counters, stamps it with
//! our clock at arrival (PX4 maps it through its own timesync), and forwards it to PX4 as ODOMETRY
//! (estimator_type VIO) or VISION_POSITION_ESTIMATE. It also watches the VIO's rate and age
//! (EKF2 silently stops fusing at ≤ 5 Hz) and feeds the delay estimator.
//!
//! The ODOMETRY's frame fields are honoured, and what cannot be honoured is refused (counted in
//! `VioStatus::rejected` and logged with the field and its value), never guessed:
//! - `frame_id` (the pose) must be one of MAVLink's four local frames, in the axis convention
//!   `vio.input_frame` names: `enu_flu` takes LOCAL_ENU (north-aligned) or LOCAL_FLU (the VIO's
//!   own heading, as VINS-mono starts), `ned_frd` takes LOCAL_NED or LOCAL_FRD. The attitude's
//!   body frame follows the convention (FLU with z-up worlds, FRD with z-down ones), as in
//!   ROS and in PX4's own ODOMETRY handler. Any other value (the deprecated MOCAP/VISION/ESTIM
//!   frames included) leaves PX4's position NaN, so it is refused here with its name.
//! - `child_frame_id` (the twist: velocity and rates) may be the body (BODY_FRD, and what the
//!   spec says equals it for velocities: BODY_NED, BODY_OFFSET_NED; the retired BODY_FLU,
//!   value 13, is still understood) or a world frame of the pose's own world (north-aligned
//!   LOCAL_ENU/LOCAL_NED with a north-aligned pose, LOCAL_FLU/LOCAL_FRD with a heading-aligned
//!   one): a world twist is rotated into the body with the attitude. A twist in the other
//!   world has no known rotation to the pose's and is refused.
//!
//! [`VioConverter`] is the sans-IO core; [`spawn`] is the async shell. The input port uses the
//! link's own transports (`connection::Conn::input`), so its garbage, bad CRCs and unknown ids are
//! counted too (`VioStatus::input`) and a TCP or serial VIO is reconnected. The reader stamps each
//! ODOMETRY at arrival and hands it to the forward task through a short queue: the VIO-in →
//! aiding-out path is one decode, one hand-over, one conversion, one send.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavEstimatorType, MavFrame, MavMessage, ODOMETRY_DATA, VISION_POSITION_ESTIMATE_DATA,
};
use mavlink::MavHeader;
use nalgebra::{UnitQuaternion, Vector3};
use tokio::sync::{mpsc, watch};

use super::connection::{open_link, run_reader, Conn, Dispatch};
use super::{timesync, Link, LinkError};
use crate::config::{VioConfig, VioInputFrame, VioOutput};
use crate::estimation::{DelayEstimate, DelayEstimator, DelayEstimatorConfig};
use crate::frames;

/// What the VIO forwarder reports (for status and the mission's preflight).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct VioStatus {
    /// Arrival rate over the last 2 s.
    pub rate_hz: f64,
    /// Time since the last pose arrived; `None` before the first.
    pub last_age_s: Option<f64>,
    /// Samples sent to the autopilot.
    pub forwarded: u64,
    /// Resets signalled to PX4 (input reset_counter changes and position jumps).
    pub resets: u32,
    pub stale: bool,
    pub delay: Option<DelayEstimate>,
    pub delay_problem: Option<String>,
    /// Samples dropped as unusable: non-finite position or attitude, or a `frame_id` /
    /// `child_frame_id` the converter does not support (each kind logged when it first comes).
    pub rejected: u64,
    /// Samples dropped because the forward task was behind (the queue holds a few).
    pub dropped_busy: u64,
    /// What the input port's reader saw (frames, bad CRCs, garbage bytes, ...).
    pub input: super::LinkStats,
}

pub struct VioHandle {
    status: watch::Receiver<VioStatus>,
    local_addr: Option<SocketAddr>,
}

impl VioHandle {
    pub fn status(&self) -> watch::Receiver<VioStatus> {
        self.status.clone()
    }
    /// The bound local address when listening on UDP (for `udpin:...:0`).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local_addr
    }
}

/// Why an input sample was not forwarded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VioInputError {
    #[error("vio: position is not finite ({0:?})")]
    Position([f32; 3]),
    #[error("vio: attitude quaternion is zero or not finite ({0:?})")]
    Attitude([f32; 4]),
    #[error(
        "vio: frame_id {} is not supported with vio.input_frame = {input_frame} (expected {expected})",
        frame_name(.value)
    )]
    FrameId {
        value: MavFrame,
        input_frame: &'static str,
        expected: &'static str,
    },
    #[error(
        "vio: child_frame_id {} is not supported with frame_id {}: {why}",
        frame_name(.value),
        frame_name(.frame_id)
    )]
    ChildFrameId {
        value: MavFrame,
        frame_id: MavFrame,
        why: &'static str,
    },
    /// The same sample again (or an older one) without a reset: a VIO whose output froze, or a
    /// link that replays. Forwarded with our fresh arrival stamp it would tell EKF2 the vehicle
    /// stands still where it stood (measured in the fault matrix's vio_frozen cell: 30 cm of
    /// drift in 3 s, and a mission that reported success).
    #[error("vio: sample time {time_usec} µs is not after the last one's ({last_usec} µs) and reset_counter did not change: a frozen or replayed VIO, not forwarded")]
    NotNewer { time_usec: u64, last_usec: u64 },
}

/// A frame as MAVLink names it, with its number (what a VIO bridge's source would show).
fn frame_name(f: &MavFrame) -> String {
    // The Debug form of the generated enum is the MAVLink identifier itself.
    format!("{f:?} ({})", *f as u32)
}

/// Which world a local frame is fixed to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum World {
    /// North-aligned (LOCAL_ENU, LOCAL_NED).
    North,
    /// Aligned with the vehicle's heading when the VIO started (LOCAL_FLU, LOCAL_FRD).
    Heading,
}

/// A local frame's vertical axis convention.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Axes {
    /// ENU / FLU.
    ZUp,
    /// NED / FRD.
    ZDown,
}

fn local_frame(f: MavFrame) -> Option<(World, Axes)> {
    match f {
        MavFrame::MAV_FRAME_LOCAL_ENU => Some((World::North, Axes::ZUp)),
        MavFrame::MAV_FRAME_LOCAL_NED => Some((World::North, Axes::ZDown)),
        MavFrame::MAV_FRAME_LOCAL_FLU => Some((World::Heading, Axes::ZUp)),
        MavFrame::MAV_FRAME_LOCAL_FRD => Some((World::Heading, Axes::ZDown)),
        _ => None,
    }
}

/// A pose world's vector in PX4's z-down axes. A z-up world goes through the ENU→NED swap
/// whether it is north-aligned or not: the attitude takes the same swap
/// (`frames::q_flu_to_enu_to_q_frd_to_ned`), so position, attitude and twist stay in one
/// z-down world, which is all a heading-aligned (LOCAL_FRD) frame promises PX4.
fn pose_axes_to_z_down(v: &Vector3<f64>, pose_axes: Axes) -> Vector3<f64> {
    match pose_axes {
        Axes::ZUp => frames::enu_to_ned(v),
        Axes::ZDown => *v,
    }
}

/// The twist's frame, as the converter reads `child_frame_id`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Twist {
    BodyFrd,
    BodyFlu,
    /// A world frame of the pose's world, in these axes.
    World(Axes),
}

/// Reads `child_frame_id` against the pose's world; `Err` says why it cannot be used.
// The deprecated values are still on the wire from older VIO bridges, and the spec says what
// they mean for a velocity.
#[allow(deprecated)]
fn twist_frame(child: MavFrame, pose: (World, Axes)) -> Result<Twist, &'static str> {
    match child {
        MavFrame::MAV_FRAME_BODY_FRD
        | MavFrame::MAV_FRAME_BODY_NED
        | MavFrame::MAV_FRAME_BODY_OFFSET_NED => Ok(Twist::BodyFrd),
        MavFrame::MAV_FRAME_RESERVED_13 => Ok(Twist::BodyFlu),
        other => match local_frame(other) {
            Some((world, axes)) if world == pose.0 => Ok(Twist::World(axes)),
            Some(_) => Err("the twist is in the other world (north-aligned vs the VIO's heading)"),
            None => Err("expected a body frame or a local frame of the pose's world"),
        },
    }
}

/// A VIO sample in PX4's frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedSample {
    pub p_ned_m: Vector3<f64>,
    pub q_frd_to_ned: UnitQuaternion<f64>,
    /// Body FRD velocity (NaN = none).
    pub v_frd_mps: Vector3<f64>,
    pub omega_frd_rad_s: Vector3<f64>,
}

const POS_DIAG: [usize; 3] = [0, 6, 11];
const ROT_DIAG: [usize; 3] = [15, 18, 20];

fn no_covariance(c: &[f32; 21]) -> bool {
    c[0].is_nan() || c.iter().all(|&x| x == 0.0)
}

/// The sans-IO converter: frames, covariance, reset counter, output message.
#[derive(Debug, Clone)]
pub struct VioConverter {
    cfg: VioConfig,
    last_input_reset: Option<u8>,
    last_p_ned: Option<Vector3<f64>>,
    reset_counter: u8,
    resets: u32,
    /// The VIO's own `time_usec` and `reset_counter` of the last sample converted.
    last_input_time: Option<(u64, u8)>,
}

impl VioConverter {
    pub fn new(cfg: &VioConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            last_input_reset: None,
            last_p_ned: None,
            reset_counter: 0,
            resets: 0,
            last_input_time: None,
        }
    }

    pub fn resets(&self) -> u32 {
        self.resets
    }

    /// Rotates one input ODOMETRY into NED/FRD, as its `frame_id` and `child_frame_id` say.
    pub fn to_ned(&self, o: &ODOMETRY_DATA) -> Result<NedSample, VioInputError> {
        let pose = self.pose_frame(o.frame_id)?;
        let p = Vector3::new(o.x as f64, o.y as f64, o.z as f64);
        if !p.iter().all(|x| x.is_finite()) {
            return Err(VioInputError::Position([o.x, o.y, o.z]));
        }
        let twist =
            twist_frame(o.child_frame_id, pose).map_err(|why| VioInputError::ChildFrameId {
                value: o.child_frame_id,
                frame_id: o.frame_id,
                why,
            })?;
        let q_in = frames::quat_from_wxyz(o.q).ok_or(VioInputError::Attitude(o.q))?;
        let q_frd_to_ned = match pose.1 {
            Axes::ZUp => frames::q_flu_to_enu_to_q_frd_to_ned(&q_in),
            Axes::ZDown => q_in,
        };
        let v_in = Vector3::new(o.vx as f64, o.vy as f64, o.vz as f64);
        let w_in = Vector3::new(o.rollspeed as f64, o.pitchspeed as f64, o.yawspeed as f64);
        // Velocity and rates are one twist in one frame; both turn the same way.
        let to_frd = |t: &Vector3<f64>| match twist {
            Twist::BodyFrd => *t,
            Twist::BodyFlu => frames::flu_to_frd(t),
            Twist::World(axes) => {
                // Into the pose's own axes first: ENU↔NED for a north-aligned world, and for a
                // heading-aligned one FLU↔FRD, which is the same flip as the body frames'.
                let in_pose_axes = match (axes == pose.1, pose.0, axes) {
                    (true, _, _) => *t,
                    (false, World::North, Axes::ZUp) => frames::enu_to_ned(t),
                    (false, World::North, Axes::ZDown) => frames::ned_to_enu(t),
                    (false, World::Heading, Axes::ZUp) => frames::flu_to_frd(t),
                    (false, World::Heading, Axes::ZDown) => frames::frd_to_flu(t),
                };
                q_frd_to_ned.inverse() * pose_axes_to_z_down(&in_pose_axes, pose.1)
            }
        };
        Ok(NedSample {
            p_ned_m: pose_axes_to_z_down(&p, pose.1),
            q_frd_to_ned,
            v_frd_mps: to_frd(&v_in),
            omega_frd_rad_s: to_frd(&w_in),
        })
    }

    /// The pose's world and axes, if `frame_id` is a local frame in the configured convention.
    fn pose_frame(&self, frame_id: MavFrame) -> Result<(World, Axes), VioInputError> {
        let (input_frame, axes, expected) = match self.cfg.input_frame {
            VioInputFrame::EnuFlu => (
                "enu_flu",
                Axes::ZUp,
                "MAV_FRAME_LOCAL_ENU or MAV_FRAME_LOCAL_FLU",
            ),
            VioInputFrame::NedFrd => (
                "ned_frd",
                Axes::ZDown,
                "MAV_FRAME_LOCAL_NED or MAV_FRAME_LOCAL_FRD",
            ),
        };
        match local_frame(frame_id) {
            Some(pose) if pose.1 == axes => Ok(pose),
            _ => Err(VioInputError::FrameId {
                value: frame_id,
                input_frame,
                expected,
            }),
        }
    }

    /// Pose covariance (upper triangle of 6×6, PX4's layout) for PX4: the input's, with the
    /// position axes permuted to NED, or the configured variances when the input has none.
    /// Off-diagonal terms are dropped when converting frames (a swap of axes would move them).
    fn pose_covariance(&self, input: &[f32; 21]) -> [f32; 21] {
        let mut out = [0.0f32; 21];
        if no_covariance(input) {
            for i in POS_DIAG {
                out[i] = self.cfg.position_variance_m2 as f32;
            }
            for i in ROT_DIAG {
                out[i] = self.cfg.orientation_variance_rad2 as f32;
            }
            return out;
        }
        let pos = [input[0], input[6], input[11]];
        let pos = match self.cfg.input_frame {
            VioInputFrame::EnuFlu => [pos[1], pos[0], pos[2]],
            VioInputFrame::NedFrd => pos,
        };
        for (k, i) in POS_DIAG.into_iter().enumerate() {
            out[i] = pos[k];
        }
        for i in ROT_DIAG {
            out[i] = input[i];
        }
        out
    }

    /// Bumps our reset counter on an input reset or a jump; returns the counter to send.
    fn track_reset(&mut self, input_reset: u8, p_ned: &Vector3<f64>) -> u8 {
        let input_changed = self.last_input_reset.is_some_and(|r| r != input_reset);
        let jumped = self
            .last_p_ned
            .is_some_and(|last| (p_ned - last).norm() > self.cfg.reset_jump_m);
        if input_changed || jumped {
            self.reset_counter = self.reset_counter.wrapping_add(1);
            self.resets += 1;
            tracing::warn!(
                input_reset_changed = input_changed,
                jumped,
                "vio: reset, signalling reset_counter {}",
                self.reset_counter
            );
        }
        self.last_input_reset = Some(input_reset);
        self.last_p_ned = Some(*p_ned);
        self.reset_counter
    }

    /// One input sample → the message for PX4 and the NED sample. `time_usec` is already in the
    /// autopilot's clock (0 = let PX4 use the arrival time).
    pub fn convert(
        &mut self,
        o: &ODOMETRY_DATA,
        time_usec: u64,
    ) -> Result<(MavMessage, NedSample), VioInputError> {
        // A VIO that sends no time of its own (0) cannot be checked; one that does must move on.
        if let Some((last_usec, last_reset)) = self.last_input_time {
            if o.time_usec != 0 && o.reset_counter == last_reset && o.time_usec <= last_usec {
                return Err(VioInputError::NotNewer {
                    time_usec: o.time_usec,
                    last_usec,
                });
            }
        }
        let s = self.to_ned(o)?;
        let north_aligned = local_frame(o.frame_id).is_some_and(|(w, _)| w == World::North);
        let reset_counter = self.track_reset(o.reset_counter, &s.p_ned_m);
        self.last_input_time = Some((o.time_usec, o.reset_counter));
        let pose_covariance = self.pose_covariance(&o.pose_covariance);
        let (roll, pitch, yaw) = s.q_frd_to_ned.euler_angles();
        let msg = match self.cfg.output {
            VioOutput::Odometry => {
                let mut velocity_covariance = [0.0f32; 21];
                velocity_covariance[0] = f32::NAN; // unknown: PX4 uses EKF2_EVV_NOISE
                MavMessage::ODOMETRY(ODOMETRY_DATA {
                    time_usec,
                    x: s.p_ned_m.x as f32,
                    y: s.p_ned_m.y as f32,
                    z: s.p_ned_m.z as f32,
                    q: frames::quat_to_wxyz(&s.q_frd_to_ned),
                    vx: s.v_frd_mps.x as f32,
                    vy: s.v_frd_mps.y as f32,
                    vz: s.v_frd_mps.z as f32,
                    rollspeed: s.omega_frd_rad_s.x as f32,
                    pitchspeed: s.omega_frd_rad_s.y as f32,
                    yawspeed: s.omega_frd_rad_s.z as f32,
                    pose_covariance,
                    velocity_covariance,
                    frame_id: if north_aligned {
                        MavFrame::MAV_FRAME_LOCAL_NED
                    } else {
                        MavFrame::MAV_FRAME_LOCAL_FRD
                    },
                    child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                    reset_counter,
                    estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
                    quality: o.quality,
                })
            }
            VioOutput::VisionPositionEstimate => {
                MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
                    usec: time_usec,
                    x: s.p_ned_m.x as f32,
                    y: s.p_ned_m.y as f32,
                    z: s.p_ned_m.z as f32,
                    roll: roll as f32,
                    pitch: pitch as f32,
                    yaw: yaw as f32,
                    covariance: pose_covariance,
                    reset_counter,
                })
            }
        };
        Ok((msg, s))
    }
}

/// Arrival-rate meter over a sliding window.
#[derive(Debug, Clone, Default)]
pub struct RateMeter {
    arrivals: VecDeque<Instant>,
}

impl RateMeter {
    const WINDOW: Duration = Duration::from_secs(2);

    pub fn push(&mut self, t: Instant) {
        self.arrivals.push_back(t);
        self.trim(t);
    }

    fn trim(&mut self, now: Instant) {
        while self
            .arrivals
            .front()
            .is_some_and(|&a| now.saturating_duration_since(a) > Self::WINDOW)
        {
            self.arrivals.pop_front();
        }
    }

    /// Samples per second over the window ending `now` (0 with fewer than 2).
    pub fn rate_hz(&mut self, now: Instant) -> f64 {
        self.trim(now);
        match (self.arrivals.front(), self.arrivals.back()) {
            (Some(&first), Some(_)) if self.arrivals.len() >= 2 => {
                // Span to `now`, so a stream that stopped decays instead of freezing.
                let span = now.saturating_duration_since(first).as_secs_f64().max(1e-3);
                (self.arrivals.len() - 1) as f64 / span
            }
            _ => 0.0,
        }
    }
}

/// The rate meter needs its whole window before a low rate means anything.
const RATE_WARMUP: Duration = Duration::from_secs(2);

struct Shared {
    converter: VioConverter,
    rate: RateMeter,
    first_arrival: Option<Instant>,
    last_arrival: Option<Instant>,
    forwarded: u64,
    rejected: u64,
    delay: DelayEstimator,
}

/// How many received samples may wait for the forward task (at 30 Hz: 0.25 s).
const QUEUE: usize = 8;

/// The input port's reader hands each ODOMETRY on, stamped at arrival; everything else is
/// ignored (a VIO may send its own heartbeat).
struct VioSink {
    tx: mpsc::Sender<(Instant, u64, ODOMETRY_DATA)>,
    dropped_busy: std::sync::atomic::AtomicU64,
}

impl Dispatch for VioSink {
    fn dispatch(&self, _header: MavHeader, msg: MavMessage) -> Option<MavMessage> {
        if let MavMessage::ODOMETRY(odo) = msg {
            // Stamped with our own clock, as PX4 expects: its mavlink receiver maps a companion
            // stamp into its clock with its own timesync offset (`sync_stamp`) once that has
            // converged, and uses the arrival time before. A stamp already in the autopilot's
            // clock would be shifted twice. Arrival time, so EKF2_EV_DELAY covers
            // capture→arrival, which is the lag the delay estimator measures.
            let stamp_us = (timesync::mono_ns().max(0) / 1000) as u64;
            if self.tx.try_send((Instant::now(), stamp_us, odo)).is_err() {
                self.dropped_busy
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
        None
    }
}

/// Opens the VIO address and starts forwarding. Returns once the port is bound (or connected).
pub async fn spawn(
    cfg: &VioConfig,
    link: Link,
    shutdown: watch::Receiver<bool>,
) -> Result<VioHandle, LinkError> {
    let (transport, local_addr) = open_link(&cfg.address, None).await?;
    // Nothing is ever sent on the input port; the identity is only what a reply would carry.
    let conn = Arc::new(Conn::input(transport, (0, 0), cfg.source_sysid));
    // The config check refuses a bind beyond loopback without vio.allow_remote; allowed, it is
    // still worth a line when any system may feed EKF2.
    let beyond_loopback = local_addr.is_some_and(|a| !a.ip().is_loopback());
    if beyond_loopback && cfg.source_sysid == 0 {
        tracing::warn!(
            address = %cfg.address,
            "vio: listening beyond loopback and taking poses from every system id; set \
             vio.source_sysid"
        );
    }
    let (tx, rx) = mpsc::channel(QUEUE);
    let sink = Arc::new(VioSink {
        tx,
        dropped_busy: Default::default(),
    });
    let shared = Arc::new(Mutex::new(Shared {
        converter: VioConverter::new(cfg),
        rate: RateMeter::default(),
        first_arrival: None,
        last_arrival: None,
        forwarded: 0,
        rejected: 0,
        delay: {
            let mut d = DelayEstimator::new(DelayEstimatorConfig::default());
            d.set_recording(false);
            d
        },
    }));
    let (status_tx, status_rx) = watch::channel(VioStatus::default());
    tokio::spawn(run_reader(conn.clone(), sink.clone(), shutdown.clone()));
    tokio::spawn(forward(rx, link.clone(), shared.clone()));
    tokio::spawn(monitor(
        cfg.clone(),
        link,
        Input { conn, sink },
        shared,
        status_tx,
        shutdown,
    ));
    tracing::info!(address = %cfg.address, "vio: listening");
    Ok(VioHandle {
        status: status_rx,
        local_addr,
    })
}

/// The input port as the monitor reads its counters.
struct Input {
    conn: Arc<Conn>,
    sink: Arc<VioSink>,
}

fn lock(m: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Converts and forwards each received sample; ends when the reader (and its sink) is gone.
async fn forward(
    mut rx: mpsc::Receiver<(Instant, u64, ODOMETRY_DATA)>,
    link: Link,
    shared: Arc<Mutex<Shared>>,
) {
    let mut last_logged = None;
    while let Some((arrival, stamp, odo)) = rx.recv().await {
        let converted = {
            let mut s = lock(&shared);
            match s.converter.convert(&odo, stamp) {
                Ok((msg, sample)) => {
                    // only a sample that is forwarded keeps the VIO fresh: a stream of refused
                    // ones (frozen, bad frames) goes stale like silence
                    s.rate.push(arrival);
                    s.last_arrival = Some(arrival);
                    s.first_arrival.get_or_insert(arrival);
                    // our monotonic clock (`timesync::mono_ns`), the one PX4's stamps map into
                    let t_s = stamp as f64 / 1e6;
                    s.delay.push_vio_position(t_s, sample.p_ned_m);
                    let v_ned = sample.q_frd_to_ned * sample.v_frd_mps;
                    if v_ned.iter().all(|x| x.is_finite()) {
                        s.delay.push_vio_velocity(t_s, v_ned);
                    }
                    Some(msg)
                }
                Err(e) => {
                    s.rejected += 1;
                    // A new kind of refusal is logged at once: it is the one to fix.
                    let kind = std::mem::discriminant(&e);
                    if last_logged != Some(kind) || s.rejected % 100 == 0 {
                        tracing::warn!("{e} ({} rejected so far)", s.rejected);
                        last_logged = Some(kind);
                    }
                    None
                }
            }
        };
        let Some(msg) = converted else { continue };
        match link.send_message(&msg).await {
            Ok(()) => lock(&shared).forwarded += 1,
            Err(e) => tracing::debug!("vio: not forwarded: {e}"),
        }
    }
}

/// When PX4 estimated the velocity, on our monotonic clock (s): its own stamp mapped through
/// the timesync offset once that has converged, else the arrival time. PX4 streams
/// LOCAL_POSITION_NED at 30 Hz with the newest estimate, so an arrival stamp is on average half
/// a period (17 ms) late, and the VIO lag came out that much short (measured against real PX4
/// SITL: 64 ms for an injected 80 ms).
pub fn reference_time_s(
    arrival: Instant,
    time_boot_ms: Option<u32>,
    ts: &timesync::TimesyncState,
) -> f64 {
    match (time_boot_ms, ts.converged, ts.offset_ns) {
        (Some(ms), true, Some(offset_ns)) => (ms as i64 * 1_000_000 - offset_ns) as f64 / 1e9,
        _ => arrival_s(arrival),
    }
}

/// An arrival instant on our monotonic clock (`timesync::mono_ns`), s.
fn arrival_s(arrival: Instant) -> f64 {
    let age_ns = arrival.elapsed().as_nanos().min(i64::MAX as u128) as i64;
    (timesync::mono_ns() - age_ns) as f64 / 1e9
}

async fn monitor(
    cfg: VioConfig,
    link: Link,
    input: Input,
    shared: Arc<Mutex<Shared>>,
    status_tx: watch::Sender<VioStatus>,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut telemetry = link.telemetry();
    let timesync = link.timesync();
    let mut ticker = tokio::time::interval(Duration::from_millis(100));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_ref: Option<Instant> = None;
    let mut last_estimate = Instant::now();
    let mut delay: Option<DelayEstimate> = None;
    let mut delay_problem: Option<String> = None;
    let mut warned_rate = false;
    let mut was_stale = false;
    let mut last_resets = 0u32;
    // the estimator's recording flag, mirrored so the shared lock is taken only on a change
    let mut recording = false;
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            c = telemetry.changed() => {
                if c.is_err() { return; }
                let (at, boot_ms, v, armed) = {
                    let t = telemetry.borrow_and_update();
                    (t.position_received_at, t.position_time_boot_ms, t.v_ned_mps, t.armed)
                };
                // Flights only: a new arming starts a fresh history (see set_recording).
                if armed != recording {
                    recording = armed;
                    lock(&shared).delay.set_recording(armed);
                }
                if let (Some(at), Some(v)) = (at, v) {
                    if last_ref != Some(at) {
                        last_ref = Some(at);
                        let t_s = reference_time_s(at, boot_ms, &timesync.borrow());
                        let mut s = lock(&shared);
                        s.delay.push_reference_velocity(t_s, v);
                        if let Some(ms) = boot_ms {
                            s.delay.push_autopilot_clock(arrival_s(at), ms as f64 / 1000.0);
                        }
                    }
                }
                continue;
            }
            c = shutdown.changed() => {
                if c.is_err() || *shutdown.borrow() { return; }
                continue;
            }
        }
        let now = Instant::now();
        let run_estimate = now.duration_since(last_estimate) >= Duration::from_secs(2);
        let (rate_hz, first_arrival, last_arrival, forwarded, rejected, resets, estimate) = {
            let mut s = lock(&shared);
            let resets = s.converter.resets();
            if resets != last_resets {
                // The positions jumped: the old history would correlate a step, not the delay.
                s.delay.clear();
            }
            // the correlation runs outside the lock the forward path takes for every sample
            let history = run_estimate.then(|| s.delay.clone());
            (
                s.rate.rate_hz(now),
                s.first_arrival,
                s.last_arrival,
                s.forwarded,
                s.rejected,
                resets,
                history,
            )
        };
        let estimate = estimate.map(|h| h.estimate());
        last_resets = resets;
        if let Some(e) = estimate {
            last_estimate = now;
            match e {
                Ok(d) => {
                    tracing::debug!(
                        lag_ms = d.lag_ms,
                        confidence = d.confidence,
                        samples = d.samples,
                        autopilot_clock_rate = d.autopilot_clock_rate,
                        timesync_offset_ns = timesync.borrow().offset_ns,
                        "vio: delay estimate"
                    );
                    delay = Some(d);
                    delay_problem = None;
                }
                Err(e) => delay_problem = Some(e.to_string()),
            }
        }
        let last_age_s = last_arrival.map(|a| now.duration_since(a).as_secs_f64());
        let stale = last_age_s.is_some_and(|a| a > cfg.stale_after_s);
        if stale && !was_stale {
            tracing::warn!("vio: stale, no pose for {:.2} s", last_age_s.unwrap_or(0.0));
        }
        was_stale = stale;
        // Judge the rate only once the meter's window has filled.
        let warmed_up = first_arrival.is_some_and(|f| now.duration_since(f) >= RATE_WARMUP);
        let low = warmed_up && rate_hz < cfg.min_rate_hz;
        if low && !warned_rate {
            tracing::warn!(
                "vio: rate {rate_hz:.1} Hz is below {:.1} Hz; EKF2 stops fusing vision at 5 Hz or less",
                cfg.min_rate_hz
            );
        }
        warned_rate = low;
        let status = VioStatus {
            rate_hz,
            last_age_s,
            forwarded,
            resets,
            stale,
            delay,
            delay_problem: delay_problem.clone(),
            rejected,
            dropped_busy: input
                .sink
                .dropped_busy
                .load(std::sync::atomic::Ordering::Relaxed),
            input: input.conn.stats.snapshot(),
        };
        status_tx.send_if_modified(|s| {
            let changed = *s != status;
            *s = status;
            changed
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(input_frame: VioInputFrame, output: VioOutput) -> VioConfig {
        VioConfig {
            address: "udpin:127.0.0.1:0".into(),
            input_frame,
            output,
            position_variance_m2: 0.0025,
            orientation_variance_rad2: 0.0036,
            min_rate_hz: 5.0,
            stale_after_s: 0.5,
            reset_jump_m: 0.5,
            source_sysid: 0,
            allow_remote: false,
        }
    }

    fn odo(p: [f32; 3], q: [f32; 4]) -> ODOMETRY_DATA {
        let mut nan_cov = [0.0f32; 21];
        nan_cov[0] = f32::NAN;
        ODOMETRY_DATA {
            x: p[0],
            y: p[1],
            z: p[2],
            q,
            vx: 0.5,
            vy: 0.0,
            vz: 0.0,
            pose_covariance: nan_cov,
            velocity_covariance: nan_cov,
            frame_id: MavFrame::MAV_FRAME_LOCAL_ENU,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            ..Default::default()
        }
    }

    #[test]
    fn enu_position_rotated_and_tagged() {
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let (msg, s) = c
            .convert(&odo([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]), 1234)
            .unwrap();
        assert_eq!(s.p_ned_m, Vector3::new(2.0, 1.0, -3.0));
        let MavMessage::ODOMETRY(o) = msg else {
            panic!()
        };
        assert_eq!((o.x, o.y, o.z), (2.0, 1.0, -3.0));
        assert_eq!(o.time_usec, 1234);
        assert_eq!(o.estimator_type, MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO);
        assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(o.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
        // Identity ENU attitude = facing east = NED yaw +90°.
        let q = frames::quat_from_wxyz(o.q).unwrap();
        assert!((frames::yaw_ned_rad(&q) - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        // Body FLU forward velocity stays forward in FRD.
        assert!((o.vx - 0.5).abs() < 1e-6 && o.vy.abs() < 1e-6);
        // Config covariance attached on the diagonal.
        assert_eq!(o.pose_covariance[0], 0.0025);
        assert_eq!(o.pose_covariance[11], 0.0025);
        assert_eq!(o.pose_covariance[20], 0.0036);
        assert_eq!(o.pose_covariance[1], 0.0);
    }

    /// A VIO repeating its last sample (same time_usec, same reset_counter) is refused; a newer
    /// one, a reset (time may start over), and a VIO without a clock (0) are not. Before, the
    /// repeats went to PX4 with fresh arrival stamps.
    #[test]
    fn a_repeated_or_older_sample_is_refused_unless_the_vio_reset() {
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let at = |t: u64, reset: u8| ODOMETRY_DATA {
            time_usec: t,
            reset_counter: reset,
            ..odo([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0])
        };
        assert!(c.convert(&at(1_000_000, 0), 5).is_ok());
        for stale in [1_000_000, 999_000] {
            match c.convert(&at(stale, 0), 6) {
                Err(VioInputError::NotNewer {
                    time_usec,
                    last_usec,
                }) => assert_eq!((time_usec, last_usec), (stale, 1_000_000)),
                other => panic!("{other:?}"),
            }
        }
        assert!(c.convert(&at(1_100_000, 0), 7).is_ok());
        assert!(
            c.convert(&at(20_000, 1), 8).is_ok(),
            "a reset may restart the clock"
        );
        let mut clockless = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        assert!(clockless.convert(&at(0, 0), 1).is_ok());
        assert!(clockless.convert(&at(0, 0), 2).is_ok());
    }

    #[test]
    fn input_covariance_is_permuted() {
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let mut o = odo([0.0; 3], [1.0, 0.0, 0.0, 0.0]);
        o.pose_covariance = [0.0; 21];
        o.pose_covariance[0] = 0.01; // east
        o.pose_covariance[6] = 0.04; // north
        o.pose_covariance[11] = 0.09;
        let (MavMessage::ODOMETRY(out), _) = c.convert(&o, 0).unwrap() else {
            panic!()
        };
        assert_eq!(
            [
                out.pose_covariance[0],
                out.pose_covariance[6],
                out.pose_covariance[11]
            ],
            [0.04, 0.01, 0.09]
        );
    }

    #[test]
    fn world_velocity_goes_to_body() {
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let mut o = odo([0.0; 3], [1.0, 0.0, 0.0, 0.0]);
        // Moving north (ENU y) while facing east: in body FRD that is to the left = −y.
        o.child_frame_id = MavFrame::MAV_FRAME_LOCAL_ENU;
        o.vx = 0.0;
        o.vy = 1.0;
        let (_, s) = c.convert(&o, 0).unwrap();
        assert!(
            (s.v_frd_mps - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-6,
            "{}",
            s.v_frd_mps
        );
    }

    /// yaw 30° then pitch 10° (nose down: +y is left in FLU) in ENU/FLU, as ROS writes it:
    /// qz(30°)·qy(10°) = (cos15°cos5°, −sin15°sin5°, cos15°sin5°, sin15°cos5°).
    const Q_ENU_YAW30_PITCH10: [f32; 4] = [0.962_250_2, -0.022_557_6, 0.084_186_0, 0.257_834_2];
    /// The same attitude in NED/FRD: yaw 90° − 30° = 60°, pitch −10° (FRD's +y is right):
    /// qz(60°)·qy(−10°) = (cos30°cos5°, sin30°sin5°, −cos30°sin5°, sin30°cos5°).
    const Q_NED_YAW60_PITCH_M10: [f32; 4] = [0.862_729_9, 0.043_577_9, -0.075_479_1, 0.498_097_4];
    /// The twist as the VIO sends it, in its child frame; every component non-zero so that no
    /// sign flip or axis swap can pass.
    const V_CHILD_MPS: [f32; 3] = [0.3, -0.2, 0.1];
    const W_CHILD_RAD_S: [f32; 3] = [0.01, -0.02, 0.03];

    fn rotated(frame_id: MavFrame, child_frame_id: MavFrame) -> ODOMETRY_DATA {
        ODOMETRY_DATA {
            time_usec: 777,
            frame_id,
            child_frame_id,
            vx: V_CHILD_MPS[0],
            vy: V_CHILD_MPS[1],
            vz: V_CHILD_MPS[2],
            rollspeed: W_CHILD_RAD_S[0],
            pitchspeed: W_CHILD_RAD_S[1],
            yawspeed: W_CHILD_RAD_S[2],
            ..odo([1.0, 2.0, 3.0], Q_ENU_YAW30_PITCH10)
        }
    }

    fn wire(c: &mut VioConverter, o: &ODOMETRY_DATA, time_usec: u64) -> ODOMETRY_DATA {
        match c.convert(o, time_usec) {
            Ok((MavMessage::ODOMETRY(out), _)) => out,
            other => panic!("not forwarded as ODOMETRY: {other:?}"),
        }
    }

    fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
        let off = got
            .iter()
            .zip(want)
            .map(|(g, w)| (g - w).abs())
            .fold(0.0, f32::max);
        assert!(off <= tol, "{what}: got {got:?}, want {want:?}");
    }

    /// The quaternion up to its sign (q and −q are one attitude).
    fn assert_attitude(got: [f32; 4], want: [f32; 4]) {
        let flipped = got.map(|x| -x);
        let g = if (got[0] - want[0]).abs() <= (flipped[0] - want[0]).abs() {
            got
        } else {
            flipped
        };
        assert_close("q (w, x, y, z)", &g, &want, 2e-6);
    }

    #[test]
    fn rotated_pose_with_body_frd_twist_on_the_wire() {
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let o = rotated(MavFrame::MAV_FRAME_LOCAL_ENU, MavFrame::MAV_FRAME_BODY_FRD);
        let out = wire(&mut c, &o, 1_234_567);
        assert_eq!(
            out.time_usec, 1_234_567,
            "our arrival stamp, not the VIO's 777"
        );
        assert_eq!((out.x, out.y, out.z), (2.0, 1.0, -3.0));
        assert_attitude(out.q, Q_NED_YAW60_PITCH_M10);
        // child_frame_id BODY_FRD: already PX4's body frame, nothing to flip.
        assert_close("v_frd", &[out.vx, out.vy, out.vz], &V_CHILD_MPS, 1e-6);
        assert_close(
            "omega_frd",
            &[out.rollspeed, out.pitchspeed, out.yawspeed],
            &W_CHILD_RAD_S,
            1e-7,
        );
        assert_eq!(out.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(out.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
    }

    #[test]
    fn rotated_pose_with_world_flu_twist_on_the_wire() {
        // The SITL VIO's frames: pose and twist in its own z-up world of arbitrary heading.
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let o = rotated(MavFrame::MAV_FRAME_LOCAL_FLU, MavFrame::MAV_FRAME_LOCAL_FLU);
        let out = wire(&mut c, &o, 55);
        assert_eq!(out.time_usec, 55);
        assert_attitude(out.q, Q_NED_YAW60_PITCH_M10);
        // World (0.3, −0.2, 0.1) z-up → (−0.2, 0.3, −0.1) z-down, then into the body:
        // Ry(10°)·Rz(−60°)·v = (0.1598076·cos10° − 0.1·sin10°, 0.3232051,
        // −0.1598076·sin10° − 0.1·cos10°).
        assert_close(
            "v_frd",
            &[out.vx, out.vy, out.vz],
            &[0.140_015, 0.323_205_1, -0.126_231_1],
            1e-6,
        );
        assert_eq!(
            out.frame_id,
            MavFrame::MAV_FRAME_LOCAL_FRD,
            "not north-aligned"
        );
    }

    #[test]
    fn ned_twist_with_an_enu_pose_is_not_swapped_again() {
        let mut c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let o = rotated(MavFrame::MAV_FRAME_LOCAL_ENU, MavFrame::MAV_FRAME_LOCAL_NED);
        let out = wire(&mut c, &o, 0);
        // Ry(10°)·Rz(−60°)·(0.3, −0.2, 0.1): Rz gives (−0.0232051, −0.3598076, 0.1).
        assert_close(
            "v_frd",
            &[out.vx, out.vy, out.vz],
            &[-0.005_487_7, -0.359_807_6, 0.102_510_3],
            1e-6,
        );
        assert_eq!(out.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
    }

    #[test]
    #[allow(deprecated)] // MAV_FRAME_RESERVED_16 is the retired VISION_NED a VIO may still send
    fn frames_that_are_not_supported_are_refused_by_name() {
        let enu = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        let ned = VioConverter::new(&cfg(VioInputFrame::NedFrd, VioOutput::Odometry));
        for (c, frame_id, child_frame_id, field, value) in [
            (
                &enu,
                MavFrame::MAV_FRAME_LOCAL_NED,
                MavFrame::MAV_FRAME_BODY_FRD,
                "frame_id",
                "MAV_FRAME_LOCAL_NED",
            ),
            (
                &ned,
                MavFrame::MAV_FRAME_LOCAL_ENU,
                MavFrame::MAV_FRAME_BODY_FRD,
                "frame_id",
                "MAV_FRAME_LOCAL_ENU",
            ),
            // MAV_FRAME_VISION_NED, deprecated: PX4 leaves the position NaN for it.
            (
                &ned,
                MavFrame::MAV_FRAME_RESERVED_16,
                MavFrame::MAV_FRAME_BODY_FRD,
                "frame_id",
                "MAV_FRAME_RESERVED_16",
            ),
            // A heading-aligned twist with a north-aligned pose: two different worlds.
            (
                &enu,
                MavFrame::MAV_FRAME_LOCAL_ENU,
                MavFrame::MAV_FRAME_LOCAL_FRD,
                "child_frame_id",
                "MAV_FRAME_LOCAL_FRD",
            ),
            (
                &enu,
                MavFrame::MAV_FRAME_LOCAL_FLU,
                MavFrame::MAV_FRAME_GLOBAL,
                "child_frame_id",
                "MAV_FRAME_GLOBAL",
            ),
        ] {
            let o = rotated(frame_id, child_frame_id);
            let e = match c.to_ned(&o) {
                Err(e) => e.to_string(),
                Ok(s) => panic!("{field} {value} accepted: {s:?}"),
            };
            assert!(e.contains(field) && e.contains(value), "{e}");
        }
    }

    #[test]
    fn resets_on_counter_change_or_jump() {
        let mut c = VioConverter::new(&cfg(
            VioInputFrame::NedFrd,
            VioOutput::VisionPositionEstimate,
        ));
        let q = [1.0, 0.0, 0.0, 0.0];
        let odo = |p, q| ODOMETRY_DATA {
            frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
            ..odo(p, q)
        };
        let rc = |m: MavMessage| match m {
            MavMessage::VISION_POSITION_ESTIMATE(v) => v.reset_counter,
            _ => panic!(),
        };
        assert_eq!(rc(c.convert(&odo([0.0, 0.0, 0.0], q), 0).unwrap().0), 0);
        assert_eq!(rc(c.convert(&odo([0.1, 0.0, 0.0], q), 0).unwrap().0), 0);
        assert_eq!(
            rc(c.convert(&odo([1.0, 0.0, 0.0], q), 0).unwrap().0),
            1,
            "0.9 m jump"
        );
        let mut o = odo([1.0, 0.0, 0.0], q);
        o.reset_counter = 7;
        assert_eq!(rc(c.convert(&o, 0).unwrap().0), 2, "input counter changed");
        assert_eq!(rc(c.convert(&o, 0).unwrap().0), 2);
        assert_eq!(c.resets(), 2);
    }

    #[test]
    fn vision_position_estimate_has_ned_euler() {
        let mut c = VioConverter::new(&cfg(
            VioInputFrame::EnuFlu,
            VioOutput::VisionPositionEstimate,
        ));
        let (msg, _) = c
            .convert(&odo([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]), 5)
            .unwrap();
        let MavMessage::VISION_POSITION_ESTIMATE(v) = msg else {
            panic!()
        };
        assert_eq!((v.x, v.y, v.z, v.usec), (2.0, 1.0, -3.0, 5));
        assert!((v.yaw as f64 - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        assert_eq!(v.covariance[0], 0.0025);
    }

    #[test]
    fn bad_input_is_rejected() {
        let c = VioConverter::new(&cfg(VioInputFrame::EnuFlu, VioOutput::Odometry));
        assert!(matches!(
            c.to_ned(&odo([f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])),
            Err(VioInputError::Position(_))
        ));
        assert!(matches!(
            c.to_ned(&odo([0.0; 3], [0.0; 4])),
            Err(VioInputError::Attitude(_))
        ));
    }

    #[test]
    fn rate_meter() {
        let mut m = RateMeter::default();
        let t0 = Instant::now();
        assert_eq!(m.rate_hz(t0), 0.0);
        for k in 0..=20 {
            m.push(t0 + Duration::from_millis(50 * k));
        }
        let r = m.rate_hz(t0 + Duration::from_millis(1000));
        assert!((r - 20.0).abs() < 0.5, "{r}");
        // Stopped: decays, then empty.
        assert!(m.rate_hz(t0 + Duration::from_millis(1900)) < 12.0);
        assert_eq!(m.rate_hz(t0 + Duration::from_secs(10)), 0.0);
    }
}
