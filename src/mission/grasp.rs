//! The grasp task (seed: Autonomous Grasping): what the vehicle and the arm do between the
//! take-off and the landing of a grasp mission. A sans-IO state machine like
//! [`super::hover::HoverMission`], which flies the take-off and the landing around it: the
//! runner feeds [`GraspTask::update`] the time, a fresh vehicle state (or `None` when it is
//! stale) and the target track's estimate (or `None`), answers the arm and gripper actions it
//! drains with [`GraspTask::poll_action`], and lands once [`GraspAction::Finished`] comes.
//!
//! search (a constant-speed carrot along the configured path) → align (faster, to the grasp
//! setpoint of `grasp_geometry`) → settle (position error and speed small for `settle_s`; the
//! target must then sit at the arm's grasp point, in weak downwash, or it realigns) → reach
//! (the wrist to the box's θ at the hold pose, then the pre-grasp point behind the grasp point,
//! then the grasp point) →
//! close (confirmed by the gripper) → lift (a squeeze, the vehicle up at creep speed with the
//! arm kept at the grasp pose, then the gripper asked again: still on the bottle, or it slipped
//! out → search) → to-drop (the grasp point over the drop point) → release (then the arm to
//! hold) → return → finished. Every phase has a timeout. Target lost while aligning → back to
//! search.
//! From the grasp position on, the task flies on the estimate it had when it arrived (updated
//! while the camera still sees the target): at the grasp pose the bottle is 0.38 m ahead and
//! 0.26 m below the body, at the edge of the view or under the arm, and the first real-PX4 grasp
//! flight lost it in every settle and looped search → settle for its whole budget. A grasp not
//! confirmed → back-off (open, out to the pre-grasp point, the vehicle held) → arm to hold,
//! realign, up to `max_attempts` closes in all. Any failure or abort → stow (the arm to hold),
//! then finished with the reason, and the mission lands. Every transition is an action
//! carrying its reason, for the journal.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use super::grasp_geometry::{
    grasp_point_body, grasp_setpoint_ned, level_at, seat_point, target_in_arm, wrist_for_axis,
};
use crate::arm::workspace::{check_point, NamedPoint};
use crate::arm::{ArmModel, ArmPoint};
use crate::config::{GraspConfig, GraspTimeoutsConfig};
use crate::estimation::{TargetEstimate, TrackConfig};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GraspPhase {
    Search,
    Align,
    Settle,
    Reach,
    Close,
    BackOff,
    Lift,
    ToDrop,
    Release,
    Return,
    Stow,
    Finished,
}

impl GraspPhase {
    pub fn name(self) -> &'static str {
        match self {
            GraspPhase::Search => "search",
            GraspPhase::Align => "align",
            GraspPhase::Settle => "settle",
            GraspPhase::Reach => "reach",
            GraspPhase::Close => "close",
            GraspPhase::BackOff => "back_off",
            GraspPhase::Lift => "lift",
            GraspPhase::ToDrop => "to_drop",
            GraspPhase::Release => "release",
            GraspPhase::Return => "return",
            GraspPhase::Stow => "stow",
            GraspPhase::Finished => "finished",
        }
    }
}

/// Seconds each phase may take before the task gives up: `[grasp.timeouts]` as it is.
pub type PhaseTimeouts = GraspTimeoutsConfig;

impl PhaseTimeouts {
    /// Every phase at its timeout: the most a grasp may take.
    pub fn total_s(&self) -> f64 {
        self.search_s
            + self.align_s
            + self.settle_s
            + self.reach_s
            + self.close_s
            + self.close_s
            + self.lift_s
            + self.to_drop_s
            + self.release_s
            + self.return_s
            + self.stow_s
    }

    fn of(&self, p: GraspPhase) -> f64 {
        match p {
            GraspPhase::Search => self.search_s,
            GraspPhase::Align => self.align_s,
            GraspPhase::Settle => self.settle_s,
            GraspPhase::Reach => self.reach_s,
            GraspPhase::Close => self.close_s,
            // the open and the move back out: as long as a close may take
            GraspPhase::BackOff => self.close_s,
            GraspPhase::Lift => self.lift_s,
            GraspPhase::ToDrop => self.to_drop_s,
            GraspPhase::Release => self.release_s,
            GraspPhase::Return => self.return_s,
            GraspPhase::Stow => self.stow_s,
            GraspPhase::Finished => f64::INFINITY,
        }
    }
}

/// What the grasp task flies by: `[grasp]` as it is (speeds, tolerances, retries, timeouts),
/// and the places it names made absolute in PX4's local NED frame.
#[derive(Debug, Clone)]
pub struct GraspParams {
    pub arm: ArmModel,
    pub cfg: GraspConfig,
    /// Heading held through the task (NED, rad).
    pub yaw_rad: f64,
    /// The search path (NED, m), flown at `search_speed_mps`, then again from its start.
    pub search_path_ned_m: Vec<Vector3<f64>>,
    pub drop_ned_m: Vector3<f64>,
    pub return_ned_m: Vector3<f64>,
}

impl GraspParams {
    /// From `[grasp]`, with the places made absolute: the search and drop points are offsets
    /// from `home_ned_m` at their heights above it (NED: up is −z).
    pub fn from_config(
        g: &GraspConfig,
        arm: ArmModel,
        home_ned_m: Vector3<f64>,
        yaw_rad: f64,
    ) -> Self {
        let at = |xy: [f64; 2], alt_m: f64| home_ned_m + Vector3::new(xy[0], xy[1], -alt_m);
        GraspParams {
            arm,
            cfg: g.clone(),
            yaw_rad,
            search_path_ned_m: g
                .search_path_m
                .iter()
                .map(|p| at(*p, g.search_alt_m))
                .collect(),
            drop_ned_m: at(g.drop_m, g.drop_alt_m),
            return_ned_m: at([0.0, 0.0], g.search_alt_m),
        }
    }
}

/// The target track's settings from `[grasp]`.
/// How far (m per m of the vehicle's distance from the lock) an estimate may move off the lock
/// and still be followed, beyond `track_gate_m` ([`GraspTask::plausible`]): the D435's depth
/// error at 2 m is about 2 cm, and the box centre wanders a few pixels, so 10 % keeps the far
/// approach following the estimate as it firms up while a jump near the target is not.
pub const LOCK_GATE_PER_M: f64 = 0.1;

/// How long the closed gripper squeezes before the lift climbs (s): the LX servos' move time
/// ends when the fingers stop, the force builds after it.
pub const GRIP_SQUEEZE_S: f64 = 0.4;

/// With the arm at the pre-grasp point, and again with it in, the body must be back within
/// `reach_tol_m` of the grasp position and slower than `settle_speed_mps` for this long (s)
/// before the next step: the arm's swing forward pushes the body back (its reaction pitches the
/// body, PX4 takes a second to undo it). A close the moment the arm arrived shut on air 3.4-6.7
/// cm short of an upright bottle (batch seed 7, trial 2, three closes in a row); a move in while
/// the body was 4 cm back dragged a tilted bottle round 18° before the close (batch seed 7, trial
/// 15).
pub const AT_GRASP_DWELL_S: f64 = 0.3;

/// Seen and lost this many times in a row (align → search, never at the standoff) ends the task.
pub const MAX_LOSSES_IN_A_ROW: u32 = 4;

pub fn track_config(g: &GraspConfig) -> TrackConfig {
    TrackConfig {
        window_s: g.track_window_s,
        min_observations: g.track_min_observations,
        gate_m: g.track_gate_m,
        max_age_s: g.track_max_age_s,
        axis_gate_deg: g.track_axis_gate_deg,
    }
}

/// The vehicle as the task needs it, fresh (the runner passes `None` when it is not).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vehicle {
    pub p_ned_m: Vector3<f64>,
    pub v_ned_mps: Vector3<f64>,
    pub q_frd_to_ned: UnitQuaternion<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum GraspAction {
    /// Hold this position setpoint (NED) and heading.
    Hold { p_ned_m: Vector3<f64>, yaw_rad: f64 },
    /// Move the arm; answer with [`GraspTask::arm_done`].
    ArmMove { point: ArmPoint, wrist_rad: f64 },
    /// Open or close the gripper; answer with [`GraspTask::gripper_done`].
    Gripper { open: bool },
    /// The mass in the gripper for the CoG compensation (0 once released).
    Payload { kg: f64 },
    /// For the journal: a phase change and why.
    Transition {
        from: GraspPhase,
        to: GraspPhase,
        reason: String,
    },
    /// The task is over: `Ok` after the return, `Err(reason)` after a stow.
    Finished(Result<(), String>),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pending {
    Arm,
    Gripper,
}

/// Where in a phase with several arm steps the task is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    First,
    /// Reach only: the swing out from the hold pose to the far end of the approach line.
    Swing,
    Second,
    Third,
    /// The arm is at the pre-grasp point; the move in waits for the body to be back at the
    /// grasp position, so the fingers go round the bottle from where they were planned.
    WaitPre,
    /// The arm is in; the close waits for the body to be back at the grasp position.
    Wait,
}

pub struct GraspTask {
    p: GraspParams,
    phase: GraspPhase,
    phase_started_s: f64,
    step: Step,
    actions: VecDeque<GraspAction>,
    pending: Option<Pending>,
    last_now_s: f64,
    /// The setpoint now held, and the goal the carrot runs to.
    carrot_ned_m: Option<Vector3<f64>>,
    goal_ned_m: Option<Vector3<f64>>,
    /// Search progress along the path (m of arc length).
    search_s_m: f64,
    target_seen_s: Option<f64>,
    /// Estimates left unfollowed since the target was last seen ([`GraspTask::plausible`]).
    implausible: usize,
    /// The last estimate seen from the grasp position on (see the module doc).
    locked: Option<TargetEstimate>,
    /// The target's axis at the time the wrist was set.
    wrist_rad: f64,
    settled_since_s: Option<f64>,
    attempts: u32,
    vehicle_seen_s: f64,
    /// Why the stow was entered (reported once it is done).
    failure: Option<String>,
    arm_out: bool,
    /// Align → search since the standoff was last reached.
    losses_in_a_row: u32,
}

/// Where the carrot may be after `dt_s` at `speed_mps` towards `goal`.
fn step_towards(from: Vector3<f64>, goal: Vector3<f64>, speed_mps: f64, dt_s: f64) -> Vector3<f64> {
    let d = goal - from;
    let max = speed_mps * dt_s.max(0.0);
    if d.norm() <= max {
        goal
    } else {
        from + d * (max / d.norm())
    }
}

/// The point at arc length `s_m` along a closed loop over `path` (back to its start).
fn along_loop(path: &[Vector3<f64>], s_m: f64) -> Vector3<f64> {
    if path.len() < 2 {
        return path.first().copied().unwrap_or_else(Vector3::zeros);
    }
    let legs: Vec<(Vector3<f64>, Vector3<f64>)> = path
        .iter()
        .zip(path.iter().cycle().skip(1))
        .map(|(a, b)| (*a, *b))
        .collect();
    let total: f64 = legs.iter().map(|(a, b)| (b - a).norm()).sum();
    if total <= 0.0 {
        return path[0];
    }
    let mut s = s_m.rem_euclid(total);
    for (a, b) in legs {
        let len = (b - a).norm();
        if s <= len {
            return if len > 0.0 {
                a + (b - a) * (s / len)
            } else {
                a
            };
        }
        s -= len;
    }
    path[0]
}

impl GraspTask {
    pub fn new(params: GraspParams, now_s: f64) -> Self {
        let mut t = GraspTask {
            p: params,
            phase: GraspPhase::Search,
            phase_started_s: now_s,
            step: Step::First,
            actions: VecDeque::new(),
            pending: None,
            last_now_s: now_s,
            carrot_ned_m: None,
            goal_ned_m: None,
            search_s_m: 0.0,
            target_seen_s: None,
            implausible: 0,
            locked: None,
            wrist_rad: 0.0,
            settled_since_s: None,
            attempts: 0,
            vehicle_seen_s: now_s,
            failure: None,
            arm_out: false,
            losses_in_a_row: 0,
        };
        t.actions.push_back(GraspAction::Gripper { open: true });
        t.pending = Some(Pending::Gripper);
        t
    }

    pub fn phase(&self) -> GraspPhase {
        self.phase
    }

    pub fn attempts(&self) -> u32 {
        self.attempts
    }

    /// The estimate the task flies on now (the live one while aligning, then the lock).
    pub fn target(&self) -> Option<TargetEstimate> {
        self.locked
    }

    /// The goal the carrot runs to (NED), for status and the log.
    pub fn goal_ned_m(&self) -> Option<Vector3<f64>> {
        self.goal_ned_m
    }

    pub fn poll_action(&mut self) -> Option<GraspAction> {
        self.actions.pop_front()
    }

    fn enter(&mut self, now_s: f64, to: GraspPhase, reason: impl Into<String>) {
        self.actions.push_back(GraspAction::Transition {
            from: self.phase,
            to,
            reason: reason.into(),
        });
        self.phase = to;
        self.phase_started_s = now_s;
        self.step = Step::First;
        self.settled_since_s = None;
    }

    fn arm(&mut self, point: ArmPoint, wrist_rad: f64) {
        self.actions
            .push_back(GraspAction::ArmMove { point, wrist_rad });
        self.pending = Some(Pending::Arm);
        self.arm_out = point != self.p.arm.hold;
    }

    fn gripper(&mut self, open: bool) {
        self.actions.push_back(GraspAction::Gripper { open });
        self.pending = Some(Pending::Gripper);
    }

    /// Ends the task with a failure: the arm to hold first (unless it is there), then finished.
    fn fail(&mut self, now_s: f64, reason: String) {
        if matches!(self.phase, GraspPhase::Stow | GraspPhase::Finished) {
            return;
        }
        self.enter(now_s, GraspPhase::Stow, reason.clone());
        self.failure = Some(reason);
        self.pending = None;
        self.arm(self.p.arm.hold, 0.0);
    }

    fn finish(&mut self, now_s: f64, result: Result<(), String>) {
        let reason = match &result {
            Ok(()) => "back at the return point".to_string(),
            Err(e) => e.clone(),
        };
        self.enter(now_s, GraspPhase::Finished, reason);
        self.pending = None;
        self.actions.push_back(GraspAction::Finished(result));
    }

    /// The operator or a fault: stow and finish with `reason`.
    pub fn abort(&mut self, now_s: f64, reason: &str) {
        self.fail(now_s, format!("aborted: {reason}"));
    }

    /// The answer to an [`GraspAction::ArmMove`].
    pub fn arm_done(&mut self, now_s: f64, result: Result<(), String>) {
        if self.pending != Some(Pending::Arm) {
            return;
        }
        self.pending = None;
        if let Err(e) = result {
            if self.phase == GraspPhase::Stow {
                let why = self.failure.take().unwrap_or_default();
                self.finish(now_s, Err(format!("{why}; the arm did not stow: {e}")));
            } else {
                self.fail(now_s, format!("arm: {e}"));
            }
            return;
        }
        match (self.phase, self.step) {
            (GraspPhase::Stow, _) => {
                let why = self.failure.take().unwrap_or_default();
                self.finish(now_s, Err(why));
            }
            (GraspPhase::Reach, Step::First) => {
                self.step = Step::Swing;
                self.arm(self.swing_out_point(), self.wrist_rad);
            }
            (GraspPhase::Reach, Step::Swing) => {
                self.step = Step::Second;
                self.arm(self.pre_grasp(), self.wrist_rad);
            }
            (GraspPhase::Reach, Step::Second) => {
                self.step = Step::WaitPre;
                self.settled_since_s = None;
            }
            (GraspPhase::Reach, Step::Third) => {
                self.step = Step::Wait;
                self.settled_since_s = None;
            }
            (GraspPhase::BackOff, Step::Second) => {
                // on out along the approach before the fold: the swing back sweeps the same arc
                self.step = Step::Swing;
                self.arm(self.swing_out_point(), self.wrist_rad);
            }
            (GraspPhase::BackOff, Step::Swing) => {
                self.enter(
                    now_s,
                    GraspPhase::Align,
                    format!("backed off (attempt {}); realigning", self.attempts),
                );
                // out of view at the grasp pose: the camera gets `lost_target_s` from the
                // standoff to find it again before the target counts as lost
                self.target_seen_s = Some(now_s);
                self.arm(self.p.arm.hold, 0.0);
            }
            // the arm back at hold after a lost target or an unconfirmed grasp: nothing waits on it
            _ => {}
        }
    }

    /// The answer to a [`GraspAction::Gripper`]: `Ok(holding)` says whether the gripper stopped
    /// on an object (its position or load), `Err` a gripper fault.
    pub fn gripper_done(&mut self, now_s: f64, result: Result<bool, String>) {
        if self.pending != Some(Pending::Gripper) {
            return;
        }
        self.pending = None;
        let holding = match result {
            Ok(h) => h,
            Err(e) => return self.fail(now_s, format!("gripper: {e}")),
        };
        match self.phase {
            GraspPhase::Close if holding => {
                self.actions.push_back(GraspAction::Payload {
                    kg: self.p.arm.object_kg,
                });
                // The arm stays at the grasp pose with the wrist turned until the release:
                // folding it (or unwinding the wrist) with the bottle in the fingers shears it
                // sideways out of a friction grip (batch seed 1001: it slid out during the fold).
                self.enter(
                    now_s,
                    GraspPhase::Lift,
                    "the grasp is confirmed; squeezing, then climbing at creep speed",
                );
                let up = self.carrot_ned_m.unwrap_or_else(Vector3::zeros)
                    - Vector3::z() * self.p.cfg.lift_m;
                self.goal_ned_m = Some(up);
            }
            GraspPhase::Lift if holding => {
                self.enter(
                    now_s,
                    GraspPhase::ToDrop,
                    "lifted with the target (the gripper still holds it)",
                );
                self.goal_ned_m = Some(self.drop_goal_ned_m());
            }
            GraspPhase::Lift => {
                // Off its support and out of the fingers: it is somewhere below; look again.
                self.actions.push_back(GraspAction::Payload { kg: 0.0 });
                self.attempts += 1;
                if self.attempts >= self.p.cfg.max_attempts {
                    return self.fail(
                        now_s,
                        format!(
                            "the target slipped out on the lift ({} attempts in all)",
                            self.attempts
                        ),
                    );
                }
                self.locked = None;
                self.target_seen_s = None;
                self.enter(
                    now_s,
                    GraspPhase::Search,
                    format!(
                        "the target slipped out on the lift (attempt {}); searching again",
                        self.attempts
                    ),
                );
                self.actions.push_back(GraspAction::Gripper { open: true });
                self.arm(self.p.arm.hold, 0.0);
            }
            GraspPhase::Close => {
                self.attempts += 1;
                if self.attempts >= self.p.cfg.max_attempts {
                    return self.fail(
                        now_s,
                        format!("the grasp was not confirmed in {} attempts", self.attempts),
                    );
                }
                // Open, then out along the approach, then fold and align anew, the vehicle held
                // still until the fingers are out: folding the open fingers while the vehicle
                // flew back to the standoff dragged them through a tilted bottle and knocked it
                // off the cube (3 of the 4 failed trials of batch seed 7, 2026-12-21).
                self.enter(
                    now_s,
                    GraspPhase::BackOff,
                    format!(
                        "the grasp was not confirmed (attempt {}); opening and backing off",
                        self.attempts
                    ),
                );
                self.gripper(true);
            }
            GraspPhase::BackOff => {
                // open: out along the approach, the way the fingers came in
                self.step = Step::Second;
                self.arm(self.pre_grasp(), self.wrist_rad);
            }
            GraspPhase::Release => {
                self.actions.push_back(GraspAction::Payload { kg: 0.0 });
                self.enter(now_s, GraspPhase::Return, "released at the drop point");
                self.goal_ned_m = Some(self.p.return_ned_m);
                self.arm(self.p.arm.hold, 0.0);
            }
            _ => {}
        }
    }

    /// Call at the setpoint rate (20 Hz) and after every answer.
    pub fn update(
        &mut self,
        now_s: f64,
        vehicle: Option<&Vehicle>,
        target: Option<&TargetEstimate>,
    ) {
        let dt_s = (now_s - self.last_now_s).max(0.0);
        self.last_now_s = now_s;
        if self.phase == GraspPhase::Finished {
            return;
        }
        let Some(v) = vehicle else {
            if now_s - self.vehicle_seen_s > self.p.cfg.stale_vehicle_s {
                self.fail(
                    now_s,
                    format!(
                        "the vehicle's position is stale for {:.1} s",
                        now_s - self.vehicle_seen_s
                    ),
                );
            }
            return;
        };
        self.vehicle_seen_s = now_s;
        if self.carrot_ned_m.is_none() {
            self.carrot_ned_m = Some(v.p_ned_m);
        }
        let target = match target {
            Some(t) if !self.plausible(t, v) => {
                self.implausible += 1;
                None
            }
            t => t,
        };
        if target.is_some() {
            self.target_seen_s = Some(now_s);
            self.implausible = 0;
        }
        let elapsed = now_s - self.phase_started_s;
        if elapsed > self.p.cfg.timeouts.of(self.phase) {
            let what = format!(
                "{} timed out after {:.0} s",
                self.phase.name(),
                self.p.cfg.timeouts.of(self.phase)
            );
            if self.phase == GraspPhase::Stow {
                let why = self.failure.take().unwrap_or_default();
                return self.finish(now_s, Err(format!("{why}; {what}")));
            }
            return self.fail(now_s, what);
        }
        let lost = self
            .target_seen_s
            .is_none_or(|t| now_s - t > self.p.cfg.lost_target_s);
        match self.phase {
            GraspPhase::Search => self.search(now_s, dt_s, target),
            GraspPhase::Align if lost => {
                self.locked = None;
                let why = match self.implausible {
                    0 => "the target was lost".to_string(),
                    n => format!("the target was lost ({n} estimates off the lock not followed)"),
                };
                self.losses_in_a_row += 1;
                if self.losses_in_a_row >= MAX_LOSSES_IN_A_ROW {
                    // A target that is seen but never reached (on the floor under the hold
                    // margin, knocked over): searching on would only spend the hover budget.
                    return self.fail(
                        now_s,
                        format!(
                            "{why}, {} times in a row without reaching the standoff",
                            self.losses_in_a_row
                        ),
                    );
                }
                self.enter(now_s, GraspPhase::Search, why);
                if self.arm_out {
                    self.pending = None;
                    self.arm(self.p.arm.hold, 0.0);
                }
            }
            GraspPhase::Align => self.align(now_s, dt_s, v, target),
            GraspPhase::Settle => {
                if let Some(t) = target {
                    self.locked = Some(*t);
                }
                let locked = self.locked;
                self.settle(now_s, dt_s, v, locked.as_ref())
            }
            GraspPhase::Lift => {
                // The servos reach their stall force a moment after the fingers stop; a climb
                // before that pulls the bottle (and a tilted one's tape) through a light grip.
                if now_s - self.phase_started_s < GRIP_SQUEEZE_S {
                    return self.hold();
                }
                self.fly(dt_s, self.p.cfg.creep_speed_mps);
                if self.step == Step::First && self.pending.is_none() && self.reached(v) {
                    // Closing again asks the servo where it stopped: on the bottle, or empty.
                    self.step = Step::Second;
                    self.gripper(false);
                }
            }
            GraspPhase::ToDrop => {
                self.fly(dt_s, self.p.cfg.align_speed_mps);
                if self.reached(v) {
                    self.enter(now_s, GraspPhase::Release, "over the drop point");
                    self.gripper(true);
                }
            }
            GraspPhase::Return => {
                self.fly(dt_s, self.p.cfg.align_speed_mps);
                if self.pending.is_none() && self.reached(v) {
                    self.finish(now_s, Ok(()));
                }
            }
            GraspPhase::Reach
                if matches!(self.step, Step::WaitPre | Step::Wait) && self.pending.is_none() =>
            {
                self.hold();
                if !self.at_grasp_for(now_s, v, AT_GRASP_DWELL_S) {
                    return;
                }
                if self.step == Step::WaitPre {
                    self.step = Step::Third;
                    self.settled_since_s = None;
                    let g = self.p.arm.grasp;
                    return self.arm(g, self.wrist_rad);
                }
                let miss = self.carrot_ned_m.map_or(0.0, |c| (v.p_ned_m - c).norm());
                self.enter(
                    now_s,
                    GraspPhase::Close,
                    format!(
                        "the gripper is around the target (the body {:.1} cm from the grasp position)",
                        miss * 100.0
                    ),
                );
                self.gripper(false);
            }
            GraspPhase::Reach
            | GraspPhase::Close
            | GraspPhase::BackOff
            | GraspPhase::Release
            | GraspPhase::Stow => self.hold(),
            GraspPhase::Finished => {}
        }
    }

    fn hold(&mut self) {
        if let Some(c) = self.carrot_ned_m {
            self.actions.push_back(GraspAction::Hold {
                p_ned_m: c,
                yaw_rad: self.p.yaw_rad,
            });
        }
    }

    /// Where the body holds for the release: the grasp point (the bottle carried at the grasp
    /// pose) over the drop point, the body at the drop height.
    fn drop_goal_ned_m(&self) -> Vector3<f64> {
        let offset = level_at(self.p.yaw_rad)
            * grasp_point_body(&self.p.arm.masses.arm_to_body(), self.p.arm.grasp);
        self.p.drop_ned_m - Vector3::new(offset.x, offset.y, 0.0)
    }

    /// Moves the carrot towards the goal and holds it.
    fn fly(&mut self, dt_s: f64, speed_mps: f64) {
        if let (Some(c), Some(g)) = (self.carrot_ned_m, self.goal_ned_m) {
            self.carrot_ned_m = Some(step_towards(c, g, speed_mps, dt_s));
        }
        self.hold();
    }

    /// At the goal: the carrot on it, the vehicle within `settle_tol_m`.
    fn reached(&self, v: &Vehicle) -> bool {
        match (self.carrot_ned_m, self.goal_ned_m) {
            (Some(c), Some(g)) => c == g && (v.p_ned_m - g).norm() <= self.p.cfg.settle_tol_m,
            _ => false,
        }
    }

    fn search(&mut self, now_s: f64, dt_s: f64, target: Option<&TargetEstimate>) {
        if target.is_some() {
            if self.pending.is_none() {
                self.enter(now_s, GraspPhase::Align, "the target is detected");
            }
            return self.hold();
        }
        let path = &self.p.search_path_ned_m;
        let goal = along_loop(path, self.search_s_m);
        let c = self.carrot_ned_m.unwrap_or(goal);
        // first to the path's start, then along it at the search speed
        let next = step_towards(c, goal, self.p.cfg.search_speed_mps, dt_s);
        if next == goal {
            self.search_s_m += self.p.cfg.search_speed_mps * dt_s;
        }
        self.carrot_ned_m = Some(next);
        self.goal_ned_m = Some(goal);
        self.hold();
    }

    /// Whether an estimate may be flown to. Once locked, one that jumped off the lock by more
    /// than `track_gate_m`, or `LOCK_GATE_PER_M` of the vehicle's distance from it if more (the
    /// estimate firms up as the vehicle closes in: depth error grows with distance), is not the
    /// target: at close range the depth window looks through the clear
    /// bottle at the floor, or the box catches the cube or a part of the bottle (a real-PX4 grasp
    /// flight followed such a jump 35 cm on and down, into the bottle). A real move of the
    /// target (knocked over) shows as a lost target, and the search locks on afresh. Never one
    /// that would hold the body under `min_hold_alt_m` above home.
    fn plausible(&self, t: &TargetEstimate, v: &Vehicle) -> bool {
        if -self.grasp_goal(t).z < self.p.cfg.min_hold_alt_m {
            return false;
        }
        match self.locked {
            Some(l) if self.phase != GraspPhase::Search => {
                let lock = Vector3::from(l.p_ned_m);
                let gate_m = self
                    .p
                    .cfg
                    .track_gate_m
                    .max(LOCK_GATE_PER_M * (lock - v.p_ned_m).norm());
                (Vector3::from(t.p_ned_m) - lock).norm() <= gate_m
            }
            _ => true,
        }
    }

    fn grasp_goal(&self, target: &TargetEstimate) -> Vector3<f64> {
        grasp_setpoint_ned(
            &Vector3::from(target.p_ned_m),
            self.p.yaw_rad,
            &self.p.arm.masses.arm_to_body(),
            self.seat(target),
        )
    }

    /// Where in the arm frame the target's axis goes at the grasp ([`seat_point`]): out along
    /// the approach from the grasp point as far as its angle to the approach needs to keep it
    /// off the palm. No axis seen counts as upright, as for the wrist.
    fn seat(&self, target: &TargetEstimate) -> ArmPoint {
        let axis = target
            .axis_ned
            .map_or(Vector3::new(0.0, 0.0, -1.0), Vector3::from);
        match self.approach_down_rad() {
            Some(alpha) => seat_point(
                self.p.arm.grasp,
                alpha,
                &axis,
                self.p.yaw_rad,
                &self.p.arm.masses.arm_to_body(),
            ),
            None => self.p.arm.grasp,
        }
    }

    /// The standoff: `standoff_m` short of the grasp position along the hold heading, at its
    /// height. The fast part of the approach ends there, with the front rotors' downwash well
    /// short of the target: at the grasp position the target is only a few centimetres outside
    /// the rotor discs' strong flow, and a real-PX4 flight that came straight in at the align
    /// speed overshot by 12 cm and blew the bottle over.
    fn standoff(&self, grasp_goal: Vector3<f64>) -> Vector3<f64> {
        grasp_goal - level_at(self.p.yaw_rad) * Vector3::new(self.p.cfg.standoff_m, 0.0, 0.0)
    }

    fn align(&mut self, now_s: f64, dt_s: f64, v: &Vehicle, target: Option<&TargetEstimate>) {
        if let Some(t) = target {
            self.locked = Some(*t);
        }
        // on the lock while the target is out of view (a retry starts at the grasp pose)
        if let Some(t) = self.locked {
            self.goal_ned_m = Some(self.standoff(self.grasp_goal(&t)));
        }
        self.fly(dt_s, self.p.cfg.align_speed_mps);
        // Still at the standoff for a whole track window before creeping in: the lock is then
        // made of frames taken at rest. Frames taken on the move are placed with the pose at
        // their capture only as well as the camera's latency is known, and the bottle leaves
        // the view during the creep, so a lock from the fast approach stays (batch trials at
        // 0.8x real time: 2-5 cm beyond the bottle, the render slower than camera_latency_ms).
        if self.pending.is_some() {
            self.settled_since_s = None;
            return;
        }
        if self.still_for(now_s, v, self.p.cfg.track_window_s) {
            if let Some(t) = self.locked {
                self.goal_ned_m = Some(self.grasp_goal(&t));
            }
            self.losses_in_a_row = 0;
            self.enter(
                now_s,
                GraspPhase::Settle,
                "at the standoff, still for a track window; creeping in",
            );
        }
    }

    /// Whether the vehicle has been at the goal, slower than `settle_speed_mps`, for `hold_s`;
    /// the clock restarts whenever it is not.
    fn still_for(&mut self, now_s: f64, v: &Vehicle, hold_s: f64) -> bool {
        let ok = self.reached(v) && v.v_ned_mps.norm() <= self.p.cfg.settle_speed_mps;
        self.dwell(now_s, ok, hold_s)
    }

    /// Whether `ok` has held for `hold_s` (the `settled_since_s` clock, restarted when not).
    fn dwell(&mut self, now_s: f64, ok: bool, hold_s: f64) -> bool {
        if !ok {
            self.settled_since_s = None;
            return false;
        }
        let since = *self.settled_since_s.get_or_insert(now_s);
        now_s - since >= hold_s
    }

    /// Whether the body has been within `reach_tol_m` of the carrot (the grasp position),
    /// slower than `settle_speed_mps`, for `hold_s`; the clock restarts whenever it is not.
    fn at_grasp_for(&mut self, now_s: f64, v: &Vehicle, hold_s: f64) -> bool {
        let near = self
            .carrot_ned_m
            .is_some_and(|c| (v.p_ned_m - c).norm() <= self.p.cfg.reach_tol_m);
        let ok = near && v.v_ned_mps.norm() <= self.p.cfg.settle_speed_mps;
        self.dwell(now_s, ok, hold_s)
    }

    /// Creeps from the standoff to the grasp position at `creep_speed_mps`, following the
    /// estimate (small moves only: [`GraspTask::plausible`]), and waits there until still.
    fn settle(&mut self, now_s: f64, dt_s: f64, v: &Vehicle, target: Option<&TargetEstimate>) {
        let Some(t) = target else {
            // a frame or two without the target: creep on the lock; `lost_target_s` decides
            return self.fly(dt_s, self.p.cfg.creep_speed_mps);
        };
        let goal = self.grasp_goal(t);
        if self.goal_ned_m.is_some_and(|g| (goal - g).norm() > 1e-9) {
            self.goal_ned_m = Some(goal);
            self.settled_since_s = None;
        }
        self.fly(dt_s, self.p.cfg.creep_speed_mps);
        if !self.still_for(now_s, v, self.p.cfg.settle_s) {
            return;
        }
        // Where the target really is for the arm, from where the vehicle really is.
        let (at, off) = target_in_arm(
            &Vector3::from(t.p_ned_m),
            &v.p_ned_m,
            &v.q_frd_to_ned,
            &self.p.arm.masses.arm_to_body(),
        );
        let miss = at.distance_m(&self.seat(t)).hypot(off);
        if miss > self.p.cfg.grasp_tol_m {
            return self.enter(
                now_s,
                GraspPhase::Align,
                format!(
                    "the target is {:.1} cm from the grasp point; realigning",
                    miss * 100.0
                ),
            );
        }
        let named = NamedPoint {
            name: "target",
            point: at,
        };
        if let Err(e) = check_point(
            &self.p.arm.geometry,
            &self.p.arm.masses.base_frd_m,
            &self.p.arm.flow,
            &named,
        ) {
            return self.enter(now_s, GraspPhase::Align, format!("{e}; realigning"));
        }
        let (wrist_rad, axis) = match (t.axis_ned, self.approach_down_rad()) {
            (Some(a), Some(alpha)) => (
                wrist_for_axis(&Vector3::from(a), self.p.yaw_rad, alpha),
                format!(
                    "the axis of {} detections, spread {:.1}°",
                    t.axes, t.axis_spread_deg
                ),
            ),
            _ => (0.0, "no axis seen: upright".to_string()),
        };
        self.wrist_rad = wrist_rad;
        self.enter(
            now_s,
            GraspPhase::Reach,
            format!(
                "settled {:.1} cm from the grasp point; wrist {:.1}° for {axis}",
                miss * 100.0,
                self.wrist_rad.to_degrees()
            ),
        );
        // The wrist turns first, at the hold pose, clear of the bottle: turned on the way down
        // the fingers swept an arc through a lying bottle and pushed it round 45° before the
        // close (batch seed 7, trials 11 and 14, bottles 70° over).
        self.arm(self.p.arm.hold, self.wrist_rad);
    }

    /// Link 2's angle below the arm's x at the grasp point: the wrist turns about it, and the
    /// reach goes in along it.
    fn approach_down_rad(&self) -> Option<f64> {
        self.p
            .arm
            .geometry
            .inverse(self.p.arm.grasp)
            .map(|q| q.shoulder_rad + q.elbow_rad)
            .ok()
    }

    /// `approach_back_m` back from the grasp point along link 2, where the reach goes in from
    /// and the back-off out to. Along link 2: the one line in both the arm's plane and the
    /// fingers' plane, so the bottle slides between the fingers. Along the arm's x the fingers
    /// also swept across their gap by sin(link 2's angle)·sin(wrist) of the way, into a tilted
    /// bottle (a real-PX4 flight pushed the 45° bottle over from 0.2 cm).
    fn pre_grasp(&self) -> ArmPoint {
        self.on_approach(self.p.cfg.approach_back_m)
            .unwrap_or(self.p.arm.grasp)
    }

    /// Where the swing from the hold pose ends: as far back along the approach as the arm
    /// reaches, up to twice `approach_back_m` (the shoulder's limit stops the shipped arm at 13
    /// cm), so the last stretch to the pre-grasp point runs along it. A swing straight to the
    /// pre-grasp point turns link 2 from pointing back to 63° down while the tip rises, so with
    /// the wrist turned for a lying bottle the forward finger sweeps low through the bottle
    /// (batch seed 7, trial 4: a 56° bottle shoved 6 cm and turned 64°, the close empty);
    /// `swing_clears_a_lying_bottle` below measures it.
    fn swing_out_point(&self) -> ArmPoint {
        let back_m = self.p.cfg.approach_back_m;
        (0..=20)
            .map(|i| back_m * (2.0 - 0.05 * f64::from(i)))
            .filter_map(|b| self.on_approach(b))
            .find(|p| self.p.arm.geometry.inverse(*p).is_ok())
            .unwrap_or_else(|| self.pre_grasp())
    }

    /// The point `back_m` back from the grasp point along link 2 (the approach).
    fn on_approach(&self, back_m: f64) -> Option<ArmPoint> {
        let g = self.p.arm.grasp;
        let (s, c) = self.approach_down_rad()?.sin_cos();
        Some(ArmPoint::new(g.x_m - back_m * c, g.y_m - back_m * s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::kinematics::{ArmGeometry, PlanarJoints};
    use crate::arm::settings::default_model;

    /// The shipped `[grasp]` with the values these tests count on spelled out.
    fn params() -> GraspParams {
        let mut g = crate::config::parse(crate::config::DEFAULT_TOML)
            .unwrap()
            .grasp;
        g.search_path_m = vec![[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]];
        g.search_alt_m = 1.2;
        g.search_speed_mps = 0.2;
        g.align_speed_mps = 0.5;
        g.settle_tol_m = 0.05;
        g.settle_speed_mps = 0.05;
        g.settle_s = 1.0;
        g.standoff_m = 0.25;
        g.creep_speed_mps = 0.1;
        g.grasp_tol_m = 0.03;
        g.reach_tol_m = 0.02;
        g.approach_back_m = 0.08;
        g.lift_m = 0.3;
        g.drop_m = [-1.0, 1.0];
        g.drop_alt_m = 1.5;
        g.max_attempts = 2;
        g.lost_target_s = 1.5;
        g.stale_vehicle_s = 0.5;
        g.timeouts = PhaseTimeouts {
            search_s: 60.0,
            align_s: 20.0,
            settle_s: 15.0,
            reach_s: 8.0,
            close_s: 3.0,
            lift_s: 10.0,
            to_drop_s: 30.0,
            release_s: 3.0,
            return_s: 30.0,
            stow_s: 8.0,
        };
        GraspParams::from_config(&g, default_model(), Vector3::zeros(), 0.0)
    }

    /// A vehicle that goes wherever the setpoint is (PX4's loops are not under test here), the arm
    /// and gripper answering at once.
    struct Sim {
        task: GraspTask,
        now_s: f64,
        vehicle: Vehicle,
        target: Option<[f64; 3]>,
        axis_ned: [f64; 3],
        holds_object: bool,
        /// The gripper finds itself empty when asked again at the top of the lift.
        slips_on_lift: bool,
        log: Vec<GraspAction>,
        arm_fails: bool,
        /// Where the body is off the setpoint it holds (an arm's swing pushing it).
        push_m: Vector3<f64>,
    }

    impl Sim {
        fn new(p: GraspParams) -> Sim {
            Sim {
                task: GraspTask::new(p, 0.0),
                now_s: 0.0,
                vehicle: Vehicle {
                    p_ned_m: Vector3::new(0.0, 0.0, -1.2),
                    v_ned_mps: Vector3::zeros(),
                    q_frd_to_ned: UnitQuaternion::identity(),
                },
                target: None,
                axis_ned: [0.0, 0.0, -1.0],
                holds_object: true,
                slips_on_lift: false,
                log: Vec::new(),
                arm_fails: false,
                push_m: Vector3::zeros(),
            }
        }

        fn estimate(&self) -> Option<TargetEstimate> {
            self.target.map(|p| TargetEstimate {
                p_ned_m: p,
                axis_ned: Some(self.axis_ned),
                axes: 5,
                axis_outliers: 0,
                axis_spread_deg: 1.0,
                inliers: 5,
                outliers: 0,
                spread_m: 0.005,
                age_s: 0.05,
            })
        }

        fn step(&mut self) {
            self.now_s += 0.05;
            let est = self.estimate();
            self.task
                .update(self.now_s, Some(&self.vehicle), est.as_ref());
            while let Some(a) = self.task.poll_action() {
                match &a {
                    GraspAction::Hold { p_ned_m, .. } => {
                        self.vehicle.p_ned_m = *p_ned_m + self.push_m
                    }
                    GraspAction::ArmMove { .. } => {
                        let r = if self.arm_fails {
                            Err("servo 2 silent".to_string())
                        } else {
                            Ok(())
                        };
                        self.task.arm_done(self.now_s, r);
                    }
                    GraspAction::Gripper { open } => {
                        let slipped = self.slips_on_lift && self.task.phase() == GraspPhase::Lift;
                        let holding = !open && self.holds_object && !slipped;
                        self.task.gripper_done(self.now_s, Ok(holding));
                    }
                    _ => {}
                }
                self.log.push(a);
            }
        }

        fn run_until(&mut self, max_s: f64, stop: impl Fn(&Sim) -> bool) {
            while self.now_s < max_s && !stop(self) {
                self.step();
            }
        }

        fn phases(&self) -> Vec<GraspPhase> {
            let mut out = vec![GraspPhase::Search];
            for a in &self.log {
                if let GraspAction::Transition { to, .. } = a {
                    out.push(*to);
                }
            }
            out
        }

        /// How many times the gripper was told to close.
        fn closes(&self) -> usize {
            self.log
                .iter()
                .filter(|a| matches!(a, GraspAction::Gripper { open: false }))
                .count()
        }

        /// The payloads announced for the CoG compensation, in order.
        fn payloads(&self) -> Vec<f64> {
            self.log
                .iter()
                .filter_map(|a| match a {
                    GraspAction::Payload { kg } => Some(*kg),
                    _ => None,
                })
                .collect()
        }

        fn finished(&self) -> Option<&Result<(), String>> {
            self.log.iter().find_map(|a| match a {
                GraspAction::Finished(r) => Some(r),
                _ => None,
            })
        }
    }

    #[test]
    fn the_whole_sequence_to_the_drop_and_back() {
        let mut s = Sim::new(params());
        s.run_until(3.0, |_| false);
        assert_eq!(s.task.phase(), GraspPhase::Search);
        let moved = s.vehicle.p_ned_m.x;
        assert!((moved - 0.6).abs() < 0.06, "constant search speed: {moved}");
        s.target = Some([1.5, 0.5, -0.3]);
        // leaning 45° to the right across the view
        let lean = 45f64.to_radians();
        s.axis_ned = [0.0, lean.sin(), -lean.cos()];
        s.run_until(120.0, |s| s.finished().is_some());
        use GraspPhase::*;
        assert_eq!(
            s.phases(),
            vec![Search, Align, Settle, Reach, Close, Lift, ToDrop, Release, Return, Finished],
            "{:#?}",
            s.log
        );
        assert_eq!(s.finished(), Some(&Ok(())));
        // the wrist at the bottle's tilt, the payload counted then released
        let moves: Vec<_> = s
            .log
            .iter()
            .filter_map(|a| match a {
                GraspAction::ArmMove { point, wrist_rad } => Some((*point, *wrist_rad)),
                _ => None,
            })
            .collect();
        let arm = default_model();
        // the wrist turned at the hold pose, then out, in to the pre-grasp and the grasp point
        assert_eq!(moves[0].0, arm.hold);
        assert_eq!(moves[0].1, moves[3].1);
        let moves = &moves[2..];
        assert_eq!(moves[1].0, arm.grasp);
        // link 2 points down at the grasp point, so the wrist turns more than the lean
        let q = arm.geometry.inverse(arm.grasp).unwrap();
        let want = super::super::grasp_geometry::wrist_for_axis(
            &Vector3::from(s.axis_ned),
            0.0,
            q.shoulder_rad + q.elbow_rad,
        );
        assert!((moves[1].1 - want).abs() < 1e-9, "{moves:?}");
        assert!(want > 50f64.to_radians(), "{}", want.to_degrees());
        // the pre-grasp point is back along link 2 (behind and above the grasp point)
        let alpha = q.shoulder_rad + q.elbow_rad;
        let (dx, dy) = (
            arm.grasp.x_m - moves[0].0.x_m,
            arm.grasp.y_m - moves[0].0.y_m,
        );
        let p = params();
        assert!(dx > 0.0 && dy > 0.0, "{moves:?}");
        assert!((dx.hypot(dy) - p.cfg.approach_back_m).abs() < 1e-9);
        assert!((dy.atan2(dx) - alpha).abs() < 1e-9, "along link 2");
        let payloads = s.payloads();
        assert_eq!(payloads, vec![arm.object_kg, 0.0]);
        assert!((s.vehicle.p_ned_m - Vector3::new(0.0, 0.0, -1.2)).norm() < 1e-9);
    }

    #[test]
    fn a_target_lost_while_aligning_goes_back_to_search() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(30.0, |s| s.task.phase() == GraspPhase::Align);
        s.target = None;
        s.run_until(40.0, |s| s.task.phase() == GraspPhase::Search);
        assert_eq!(s.task.phase(), GraspPhase::Search);
        let reason = s.log.iter().rev().find_map(|a| match a {
            GraspAction::Transition { reason, .. } => Some(reason.clone()),
            _ => None,
        });
        assert_eq!(reason.as_deref(), Some("the target was lost"));
    }

    /// At the grasp pose the bottle leaves the camera's view (the first real-PX4 flight): the
    /// task grasps on the estimate it arrived with.
    #[test]
    fn the_target_out_of_view_at_the_grasp_position_is_grasped_on_the_lock() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(30.0, |s| s.task.phase() == GraspPhase::Settle);
        s.target = None;
        s.run_until(120.0, |s| s.finished().is_some());
        assert_eq!(s.finished(), Some(&Ok(())), "{:?}", s.phases());
        assert!(
            !s.phases()[2..].contains(&GraspPhase::Search),
            "{:?}",
            s.phases()
        );
    }

    #[test]
    fn the_creep_starts_only_after_a_track_window_still_at_the_standoff() {
        let p = params();
        let mut s = Sim::new(params());
        s.target = Some([1.5, 0.5, -0.3]);
        let goal = grasp_goal_at(&p, [1.5, 0.5, -0.3]);
        let standoff = goal - Vector3::new(p.cfg.standoff_m, 0.0, 0.0);
        s.run_until(60.0, |s| (s.vehicle.p_ned_m - standoff).norm() < 1e-9);
        assert_eq!(s.task.phase(), GraspPhase::Align);
        // still drifting at the standoff: no creep
        s.vehicle.v_ned_mps = Vector3::new(0.2, 0.0, 0.0);
        s.run_until(s.now_s + 3.0, |_| false);
        assert_eq!(s.task.phase(), GraspPhase::Align);
        s.vehicle.v_ned_mps = Vector3::zeros();
        let still_s = s.now_s;
        s.run_until(still_s + 10.0, |s| s.task.phase() == GraspPhase::Settle);
        assert_eq!(s.task.phase(), GraspPhase::Settle);
        assert!(
            s.now_s - still_s >= p.cfg.track_window_s - 1e-9,
            "{}",
            s.now_s - still_s
        );
    }

    /// The fast approach ends at the standoff; the last `standoff_m` is crept at
    /// `creep_speed_mps`, and no setpoint ever lies beyond the grasp position.
    #[test]
    fn the_approach_stops_short_and_creeps_the_rest() {
        let p = params();
        let mut s = Sim::new(params());
        s.target = Some([1.5, 0.5, -0.3]);
        s.run_until(60.0, |s| s.task.phase() == GraspPhase::Reach);
        let goal = grasp_goal_at(&p, [1.5, 0.5, -0.3]);
        let mut phase = GraspPhase::Search;
        let mut prev: Option<Vector3<f64>> = None;
        let mut crept = 0.0;
        for a in &s.log {
            match a {
                GraspAction::Transition { to, .. } => phase = *to,
                GraspAction::Hold { p_ned_m, .. } => {
                    assert!(
                        p_ned_m.x <= goal.x + 1e-9,
                        "beyond the grasp position: {p_ned_m}"
                    );
                    if let (GraspPhase::Settle, Some(q)) = (phase, prev) {
                        let step = (p_ned_m - q).norm();
                        assert!(step <= p.cfg.creep_speed_mps * 0.05 + 1e-9, "{step}");
                        crept += step;
                    }
                    prev = Some(*p_ned_m);
                }
                _ => {}
            }
        }
        assert!((crept - p.cfg.standoff_m).abs() < 0.01, "crept {crept} m");
    }

    /// The real-PX4 flight that flew into the bottle: aligning, the estimate jumped 35 cm on and
    /// down to the floor (the depth window through the clear bottle). Not followed; lost after
    /// `lost_target_s`; and in the search no lock, but a grasp position that low is refused too.
    #[test]
    fn an_estimate_that_jumps_off_the_lock_or_below_the_floor_margin_is_not_flown_to() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(30.0, |s| s.task.phase() == GraspPhase::Align);
        let n = s.log.len();
        s.target = Some([1.35, 0.0, 0.02]);
        s.run_until(s.now_s + 10.0, |s| s.task.phase() == GraspPhase::Search);
        assert_eq!(s.task.phase(), GraspPhase::Search, "{:#?}", &s.log[n..]);
        let reason = s.log.iter().rev().find_map(|a| match a {
            GraspAction::Transition { reason, .. } => Some(reason.clone()),
            _ => None,
        });
        assert!(
            reason
                .as_deref()
                .is_some_and(|r| r.contains("not followed")),
            "{reason:?}"
        );
        s.run_until(s.now_s + 20.0, |_| false);
        assert_eq!(s.task.phase(), GraspPhase::Search, "{:?}", s.phases());
        let p = params();
        let lowest = s.log[n..]
            .iter()
            .filter_map(|a| match a {
                GraspAction::Hold { p_ned_m, .. } => Some(-p_ned_m.z),
                _ => None,
            })
            .fold(f64::INFINITY, f64::min);
        assert!(lowest >= p.cfg.min_hold_alt_m, "held {lowest} m above home");
        let grasp_alt = 0.3 + grasp_point_drop(&p);
        assert!(
            lowest > grasp_alt - 0.06,
            "never went for the jump: {lowest}"
        );
    }

    /// Where the body holds to grasp an upright target at `target_ned_m` (yaw 0, as the tests
    /// fly): its axis seated out along the approach.
    fn grasp_goal_at(p: &GraspParams, target_ned_m: [f64; 3]) -> Vector3<f64> {
        let q = p.arm.geometry.inverse(p.arm.grasp).unwrap();
        let seat = seat_point(
            p.arm.grasp,
            q.shoulder_rad + q.elbow_rad,
            &Vector3::new(0.0, 0.0, -1.0),
            0.0,
            &p.arm.masses.arm_to_body(),
        );
        assert!(seat.distance_m(&p.arm.grasp) > 0.015, "{seat}");
        grasp_setpoint_ned(
            &Vector3::from(target_ned_m),
            0.0,
            &p.arm.masses.arm_to_body(),
            seat,
        )
    }

    /// How far below the body the grasp point hangs (m, level body).
    fn grasp_point_drop(p: &GraspParams) -> f64 {
        super::super::grasp_geometry::grasp_point_body(&p.arm.masses.arm_to_body(), p.arm.grasp).z
    }

    /// The real-PX4 grasp-45 flight: out of view during the reach and close, the target
    /// counted as lost the moment the retry began, and the vehicle went back to search. (The
    /// simulated arm answers at once, so the reach and the close pass within one step.)
    #[test]
    fn a_retry_backs_off_to_the_standoff_and_gives_the_camera_time_to_find_the_target() {
        let p = params();
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.holds_object = false;
        s.run_until(60.0, |s| s.task.phase() == GraspPhase::Settle);
        s.target = None;
        s.run_until(s.now_s + 20.0, |s| s.task.phase() == GraspPhase::Align);
        assert_eq!(s.task.phase(), GraspPhase::Align, "{:#?}", s.log);
        let at_grasp = s.vehicle.p_ned_m;
        let n = s.log.len();
        s.run_until(s.now_s + 1.0, |_| false);
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(s.now_s + 30.0, |s| s.finished().is_some());
        let phases = s.phases();
        assert!(!phases[1..].contains(&GraspPhase::Search), "{phases:?}");
        assert_eq!(
            s.log
                .iter()
                .filter(|a| matches!(a, GraspAction::Gripper { open: false }))
                .count(),
            2,
            "retried"
        );
        let min_x = s.log[n..]
            .iter()
            .filter_map(|a| match a {
                GraspAction::Hold { p_ned_m, .. } => Some(p_ned_m.x),
                _ => None,
            })
            .fold(f64::INFINITY, f64::min);
        assert!(
            (min_x - (at_grasp.x - p.cfg.standoff_m)).abs() < 0.01,
            "backed off to {min_x} from {at_grasp}"
        );
    }

    /// Batch seed 7 (2026-12-21): with the wrist turned on the way down, the fingers swept
    /// through a lying bottle; after an unconfirmed close, the arm folded while the vehicle flew
    /// back to the standoff and dragged the open fingers through it.
    #[test]
    fn the_wrist_turns_clear_of_the_bottle_and_an_unconfirmed_grasp_backs_out_the_way_it_came() {
        let arm = default_model();
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.axis_ned = [0.0, 0.94, -0.34]; // 70° over, across the approach: a big wrist turn
        s.holds_object = false;
        s.run_until(60.0, |s| s.task.phase() == GraspPhase::Reach);
        s.run_until(s.now_s + 10.0, |s| s.task.phase() == GraspPhase::Align);
        let (swing, pre) = (s.task.swing_out_point(), s.task.pre_grasp());
        assert!(swing.distance_m(&pre) > 0.05, "{swing} {pre}");
        let name = |p: &ArmPoint| {
            [
                (arm.hold, "hold"),
                (swing, "swing"),
                (pre, "pre"),
                (arm.grasp, "grasp"),
            ]
            .iter()
            .find(|(q, _)| q.distance_m(p) < 1e-9)
            .map_or("?", |(_, n)| n)
        };
        let mut phase = GraspPhase::Search;
        let mut seq = Vec::new();
        for a in &s.log {
            match a {
                GraspAction::Transition { to, .. } => phase = *to,
                GraspAction::ArmMove { point, wrist_rad } => {
                    seq.push(format!("{}:{}", phase.name(), name(point)));
                    if phase == GraspPhase::Reach || phase == GraspPhase::BackOff {
                        assert!(wrist_rad.abs() > 0.5, "the wrist is turned: {wrist_rad}");
                    }
                }
                GraspAction::Gripper { open } if phase != GraspPhase::Search => seq.push(format!(
                    "{}:{}",
                    phase.name(),
                    if *open { "open" } else { "close" }
                )),
                _ => {}
            }
        }
        let end = seq
            .iter()
            .position(|x| x.starts_with("align:"))
            .map_or(seq.len(), |i| i + 1);
        assert_eq!(
            seq[..end],
            [
                "reach:hold",
                "reach:swing",
                "reach:pre",
                "reach:grasp",
                "close:close",
                "back_off:open",
                "back_off:pre",
                "back_off:swing",
                "align:hold"
            ],
            "{:#?}",
            s.log
        );
    }

    /// The fingers (the SITL gripper: from 5.5 cm behind the grasp point to 3.5 cm past it,
    /// their inner faces 5 cm either side of it, open, 4 cm tall) against a bottle lying across the arm's
    /// plane at the grasp point, with the wrist turned `wrist_rad` for it: the least clearance
    /// (m) over a move straight in joint space (trajectory.rs) through `points`.
    fn finger_clearance_m(geometry: &ArmGeometry, points: &[ArmPoint], wrist_rad: f64) -> f64 {
        let (bottle, radius_m) = (points[points.len() - 1], 0.0325);
        let bottle = ArmPoint::new(bottle.x_m, bottle.y_m);
        let mut least = f64::INFINITY;
        let joints: Vec<PlanarJoints> = points
            .iter()
            .map(|p| geometry.inverse(*p).unwrap())
            .collect();
        for (a, b) in joints.iter().zip(&joints[1..joints.len() - 1]) {
            for i in 0..=100 {
                let s = f64::from(i) / 100.0;
                let q = PlanarJoints {
                    shoulder_rad: a.shoulder_rad + (b.shoulder_rad - a.shoulder_rad) * s,
                    elbow_rad: a.elbow_rad + (b.elbow_rad - a.elbow_rad) * s,
                };
                let tip = geometry.forward(q);
                let (sn, cs) = (q.shoulder_rad + q.elbow_rad).sin_cos();
                // the close direction and the fingers' height both lie along the in-plane normal
                // to link 2, by sin and cos of the wrist
                for (side, h) in [-1.0, 1.0]
                    .into_iter()
                    .flat_map(|a| [(a, -0.02), (a, 0.0), (a, 0.02)])
                {
                    let off = side * 0.055 * wrist_rad.sin() + h * wrist_rad.cos();
                    for j in 0..=10 {
                        let along = -0.055 + 0.009 * f64::from(j);
                        let x = tip.x_m + along * cs - off * sn;
                        let y = tip.y_m + along * sn + off * cs;
                        let d = (x - bottle.x_m).hypot(y - bottle.y_m) - radius_m - 0.005;
                        least = least.min(d);
                    }
                }
            }
        }
        least
    }

    #[test]
    fn swing_clears_a_lying_bottle() {
        let s = Sim::new(params());
        let (t, arm) = (&s.task, &s.task.p.arm);
        for wrist_deg in [45.0f64, 60.0, 75.0, 90.0] {
            let w = wrist_deg.to_radians();
            let direct = [arm.hold, t.pre_grasp(), arm.grasp];
            let swung = [arm.hold, t.swing_out_point(), t.pre_grasp(), arm.grasp];
            let (d, c) = (
                finger_clearance_m(&arm.geometry, &direct, w),
                finger_clearance_m(&arm.geometry, &swung, w),
            );
            assert!(
                d < -0.015,
                "wrist {wrist_deg}°: straight to the pre-grasp point {d}"
            );
            assert!(c > 0.007, "wrist {wrist_deg}°: by the swing-out point {c}");
        }
    }

    #[test]
    fn the_move_in_and_the_close_each_wait_for_the_body_to_be_back_at_the_grasp_position() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(60.0, |s| s.task.phase() == GraspPhase::Reach);
        assert_eq!(s.task.phase(), GraspPhase::Reach);
        let grasp = s.task.p.arm.grasp;
        let moves_in = |s: &Sim| {
            s.log
                .iter()
                .filter(|a| matches!(a, GraspAction::ArmMove { point, .. } if *point == grasp))
                .count()
        };
        // the swing out to the pre-grasp point pushed the body 5 cm back: the fingers stay out
        s.push_m = Vector3::new(-0.05, 0.0, 0.0);
        s.run_until(s.now_s + 2.0, |_| false);
        assert_eq!(moves_in(&s), 0, "went in 5 cm short of the grasp position");
        assert_eq!(s.task.phase(), GraspPhase::Reach);
        // back: in once it has been still for the dwell, and the swing in pushes it back again
        s.push_m = Vector3::zeros();
        let t_back = s.now_s;
        s.run_until(s.now_s + 2.0, |s| moves_in(s) > 0);
        assert_eq!(moves_in(&s), 1);
        assert!(
            s.now_s - t_back >= AT_GRASP_DWELL_S - 1e-9,
            "{}",
            s.now_s - t_back
        );
        s.push_m = Vector3::new(-0.05, 0.0, 0.0);
        s.run_until(s.now_s + 2.0, |_| false);
        assert_eq!(s.closes(), 0, "closed 5 cm short of the grasp position");
        assert_eq!(s.task.phase(), GraspPhase::Reach);
        s.push_m = Vector3::zeros();
        let t_back = s.now_s;
        s.run_until(s.now_s + 2.0, |s| s.closes() > 0);
        assert_eq!(s.closes(), 1);
        assert!(
            s.now_s - t_back >= AT_GRASP_DWELL_S - 1e-9,
            "{}",
            s.now_s - t_back
        );
    }

    #[test]
    fn an_unconfirmed_grasp_retries_then_stows_and_fails() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.holds_object = false;
        s.run_until(120.0, |s| s.finished().is_some());
        let closes = s.closes();
        assert_eq!(closes, 2, "max_attempts");
        assert_eq!(
            s.finished(),
            Some(&Err("the grasp was not confirmed in 2 attempts".to_string()))
        );
        assert!(s
            .phases()
            .ends_with(&[GraspPhase::Stow, GraspPhase::Finished]));
        let last_move = s.log.iter().rev().find_map(|a| match a {
            GraspAction::ArmMove { point, .. } => Some(*point),
            _ => None,
        });
        assert_eq!(last_move, Some(default_model().hold), "stowed");
    }

    #[test]
    fn no_target_times_the_search_out() {
        let mut s = Sim::new(params());
        s.run_until(70.0, |s| s.finished().is_some());
        assert_eq!(
            s.finished(),
            Some(&Err("search timed out after 60 s".to_string()))
        );
    }

    #[test]
    fn a_stale_vehicle_fails_the_task() {
        let mut t = GraspTask::new(params(), 0.0);
        t.gripper_done(0.0, Ok(false));
        t.update(0.1, None, None);
        assert_eq!(t.phase(), GraspPhase::Search);
        t.update(0.7, None, None);
        assert_eq!(t.phase(), GraspPhase::Stow);
    }

    #[test]
    fn an_abort_stows_and_reports_why() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(30.0, |s| s.task.phase() == GraspPhase::Settle);
        s.task.abort(s.now_s, "operator");
        s.run_until(40.0, |s| s.finished().is_some());
        assert_eq!(s.finished(), Some(&Err("aborted: operator".to_string())));
    }

    #[test]
    fn an_arm_fault_while_stowing_still_finishes() {
        let mut s = Sim::new(params());
        s.target = Some([1.0, 0.0, -0.3]);
        s.run_until(30.0, |s| s.task.phase() == GraspPhase::Settle);
        s.arm_fails = true;
        s.run_until(60.0, |s| s.finished().is_some());
        let r = s.finished().cloned().unwrap().unwrap_err();
        assert!(
            r.starts_with("arm: servo 2 silent") && r.contains("did not stow"),
            "{r}"
        );
    }

    /// The shipped `[grasp]` flies the whole sequence too, from a home that is not the origin.
    #[test]
    fn the_shipped_config_flies_the_sequence() {
        let cfg = crate::config::parse(crate::config::DEFAULT_TOML).unwrap();
        let home = Vector3::new(2.0, -1.0, -0.1);
        let p = GraspParams::from_config(&cfg.grasp, default_model(), home, 0.0);
        assert_eq!(
            p.search_path_ned_m[0],
            home + Vector3::new(0.0, 0.0, -cfg.grasp.search_alt_m)
        );
        let mut s = Sim::new(p);
        s.vehicle.p_ned_m = home + Vector3::new(0.0, 0.0, -1.2);
        s.run_until(5.0, |_| false);
        s.target = Some([3.0, -0.8, -0.35]);
        s.run_until(200.0, |s| s.finished().is_some());
        assert_eq!(s.finished(), Some(&Ok(())), "{:#?}", s.phases());
        assert!((s.vehicle.p_ned_m - (home - Vector3::z() * cfg.grasp.search_alt_m)).norm() < 1e-9);
        let tc = track_config(&cfg.grasp);
        assert!(tc.max_age_s <= tc.window_s);
    }

    #[test]
    fn the_search_loops_its_path() {
        let path = [Vector3::new(0.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0)];
        assert_eq!(along_loop(&path, 0.5), Vector3::new(0.5, 0.0, 0.0));
        assert_eq!(
            along_loop(&path, 1.5),
            Vector3::new(0.5, 0.0, 0.0),
            "on the way back"
        );
        assert_eq!(along_loop(&path, 2.25), Vector3::new(0.25, 0.0, 0.0));
    }

    #[test]
    fn the_bottle_is_carried_at_the_grasp_pose_and_released_over_the_drop_point() {
        let p = params();
        let mut s = Sim::new(p.clone());
        s.target = Some([1.5, 0.5, -0.3]);
        let mut at_release = None;
        while s.now_s < 120.0 && s.finished().is_none() {
            s.step();
            // the gripper answers at once: the release and the turn home share a step
            let phase = s.task.phase();
            if at_release.is_none() && matches!(phase, GraspPhase::Release | GraspPhase::Return) {
                at_release = Some(s.vehicle.p_ned_m);
            }
        }
        assert_eq!(s.finished(), Some(&Ok(())), "{:#?}", s.log);
        // the wrist, the swing out, pre-grasp, grasp, and the fold only after the release
        let arm = default_model();
        let mut moves_after = Vec::new();
        let mut phase = GraspPhase::Search;
        for a in &s.log {
            match a {
                GraspAction::Transition { to, .. } => phase = *to,
                GraspAction::ArmMove { point, .. } => moves_after.push((phase, *point)),
                _ => {}
            }
        }
        assert_eq!(moves_after.len(), 5, "{moves_after:?}");
        assert_eq!(
            moves_after[0],
            (GraspPhase::Reach, arm.hold),
            "the wrist turns first"
        );
        assert_eq!(moves_after[3], (GraspPhase::Reach, arm.grasp));
        assert_eq!(moves_after[4], (GraspPhase::Return, arm.hold));
        // the grasp point, not the body, over the drop point
        let body = at_release.expect("released");
        let grip =
            body + level_at(p.yaw_rad) * grasp_point_body(&arm.masses.arm_to_body(), arm.grasp);
        let off_m = (grip.xy() - p.drop_ned_m.xy()).norm();
        assert!(
            off_m <= p.cfg.settle_tol_m + 1e-9,
            "grasp point {off_m} m off the drop point"
        );
        assert!((body.z - p.drop_ned_m.z).abs() <= p.cfg.settle_tol_m + 1e-9);
    }

    #[test]
    fn the_lift_squeezes_first_then_climbs_at_creep_speed_and_asks_the_gripper_again() {
        let p = params();
        let mut s = Sim::new(p.clone());
        s.target = Some([1.5, 0.5, -0.3]);
        s.run_until(120.0, |s| s.task.phase() == GraspPhase::Lift);
        let (t0, z0) = (s.now_s, s.vehicle.p_ned_m.z);
        let closes_before = s.closes();
        let mut z_prev = z0;
        while s.task.phase() == GraspPhase::Lift && s.now_s < t0 + 20.0 {
            s.step();
            let z = s.vehicle.p_ned_m.z;
            if s.now_s - t0 < GRIP_SQUEEZE_S - 1e-6 {
                assert_eq!(z, z0, "climbed {:.3} s into the squeeze", s.now_s - t0);
            }
            assert!(
                z_prev - z <= p.cfg.creep_speed_mps * 0.05 + 1e-9,
                "faster than creep speed"
            );
            z_prev = z;
        }
        assert_eq!(s.task.phase(), GraspPhase::ToDrop);
        assert!((z0 - s.vehicle.p_ned_m.z - p.cfg.lift_m).abs() < 1e-9);
        let closes = s.closes();
        assert_eq!(
            closes,
            closes_before + 1,
            "the gripper is asked once more at the top"
        );
    }

    #[test]
    fn a_bottle_that_slips_out_on_the_lift_is_searched_for_again_then_the_task_fails() {
        let mut s = Sim::new(params());
        s.target = Some([1.5, 0.5, -0.3]);
        s.slips_on_lift = true;
        s.run_until(200.0, |s| s.finished().is_some());
        let phases = s.phases();
        let slips = phases
            .windows(2)
            .filter(|w| w == &[GraspPhase::Lift, GraspPhase::Search])
            .count();
        assert_eq!(slips, 1, "{phases:?}");
        assert!(!phases.contains(&GraspPhase::ToDrop), "{phases:?}");
        assert_eq!(
            s.finished(),
            Some(&Err(
                "the target slipped out on the lift (2 attempts in all)".to_string()
            ))
        );
        // the empty gripper opened and the payload dropped from the compensation each time
        let payloads = s.payloads();
        let kg = default_model().object_kg;
        assert_eq!(payloads, vec![kg, 0.0, kg, 0.0]);
    }

    #[test]
    fn a_target_seen_and_lost_again_and_again_ends_the_task() {
        // batch seed 2008: the bottle knocked to the floor was seen, chased and lost 25 times
        // until the hover's budget ran out (266 s)
        let mut s = Sim::new(params());
        let (a, b) = ([3.0, 0.0, -0.3], [3.0, 0.6, -0.3]);
        s.target = Some(a);
        let mut flips = 0;
        while s.now_s < 120.0 && s.finished().is_none() {
            s.step();
            let k = (s.now_s / 2.0) as i32;
            if k != flips {
                flips = k;
                s.target = Some(if k % 2 == 0 { a } else { b });
            }
        }
        let phases = s.phases();
        assert!(!phases.contains(&GraspPhase::Settle), "{phases:?}");
        let Some(Err(why)) = s.finished() else {
            panic!("{phases:?}")
        };
        assert!(
            why.contains(&format!(
                "{MAX_LOSSES_IN_A_ROW} times in a row without reaching the standoff"
            )),
            "{why}"
        );
        let losses = phases
            .windows(2)
            .filter(|w| w == &[GraspPhase::Align, GraspPhase::Search])
            .count() as u32;
        assert_eq!(losses, MAX_LOSSES_IN_A_ROW - 1, "{phases:?}");
    }
}
