//! The grasp kind's async side, stepped by the runner at its 20 Hz tick while the hover mission
//! holds: detections from the vision task into the target track (camera → world at the
//! vehicle's current pose), the vehicle and the track's estimate into [`GraspTask`], and the
//! task's actions out: hold points to the hover mission, arm and gripper moves as their own
//! tasks (their answers come back on a channel and are fed in on the next tick), the task's
//! end to the hover mission's landing.
//!
//! A detection is placed with the vehicle's pose when its frame was taken (the pose history at
//! arrival less `camera_latency_ms`); of a frame's several boxes, the one nearest the track.

use std::time::Instant;

use nalgebra::{Isometry3, Vector3};
use tokio::sync::{broadcast, mpsc, watch};

use super::grasp::{track_config, GraspAction, GraspParams, GraspPhase, GraspTask, Vehicle};
use super::grasp_geometry::{axis_from_theta, target_ned, CameraMount};
use super::hover::HoverMission;
use super::Event;
use super::{arm_sweep, Phase};
use crate::arm::{ArmHandle, ArmModel, ArmPoint};
use crate::config::GraspConfig;
use crate::estimation::{Pose, PoseHistory, TargetObservation, TargetTrack};
use crate::link::Telemetry;
use crate::vision::pipeline::VisionOutput;

enum Answer {
    Arm(Result<(), String>),
    Gripper(Result<bool, String>),
}

/// One arm command for the worker. The arm takes one command at a time (a newer one supersedes
/// a waiting one, `arm::task`), so the task's moves, closes and payloads run in order on one
/// worker: sent side by side, a retry's "open" superseded its "back to hold" and failed the grasp
/// on the third real-PX4 flight.
enum Job {
    Move { point: ArmPoint, wrist_rad: f64 },
    Gripper { open: bool },
    Payload { kg: f64 },
}

/// Arm jobs queued at most (the task asks for two or three at a time).
const JOBS: usize = 16;

async fn run_jobs(
    arm: ArmHandle,
    model: ArmModel,
    mut jobs: mpsc::Receiver<Job>,
    answers: mpsc::Sender<Answer>,
) {
    let deadline = arm_sweep::move_deadline(&model);
    while let Some(job) = jobs.recv().await {
        let answer = match job {
            Job::Move { point, wrist_rad } => Answer::Arm(
                arm.move_to(point, wrist_rad, deadline)
                    .await
                    .map_err(|e| e.to_string()),
            ),
            Job::Gripper { open } => Answer::Gripper(
                arm.gripper(open, deadline)
                    .await
                    .map(|units| !open && model.gripper.holds(units))
                    .map_err(|e| e.to_string()),
            ),
            Job::Payload { kg } => {
                arm.set_payload(kg).await;
                continue;
            }
        };
        if answers.send(answer).await.is_err() {
            return;
        }
    }
}

/// A box with a corner this close to the image's edge (px) is not used for the target: the
/// border cuts the bottle there, and the box is the part in view, its centre and angle not the
/// bottle's. In the last 12 cm of the creep the D435's view (20° down, 43° tall) loses the
/// bottle's lower half under the arm, so those frames would pull the estimate up and the
/// axis off; the settle then goes on on the lock, made of whole-bottle frames.
pub const BORDER_MARGIN_PX: f64 = 2.0;

pub struct GraspShell {
    cfg: GraspConfig,
    model: ArmModel,
    vision: watch::Receiver<Option<VisionOutput>>,
    camera_to_body: Isometry3<f64>,
    track: TargetTrack,
    /// The vehicle's last poses, to place each frame with the pose it was taken at.
    poses: PoseHistory,
    task: Option<GraspTask>,
    hover_since_s: Option<f64>,
    jobs: mpsc::Sender<Job>,
    answers: mpsc::Receiver<Answer>,
    events: broadcast::Sender<Event>,
    /// The task is over and its end was handed to the hover mission.
    done: bool,
    /// The operator asked for the end (the mission ends `aborted`, not `failed`).
    aborted: bool,
    /// The fresh vehicle position of this tick, for the events.
    vehicle_ned_m: Option<[f64; 3]>,
}

/// Poses kept to place frames (s): longer than any frame's trip to the task.
const POSE_HISTORY_S: f64 = 1.0;

/// The most seconds a grasp may hover: every phase at its timeout (each wait has a deadline; the
/// hover mission's own `hover_s` is this).
pub fn hover_budget_s(cfg: &GraspConfig) -> f64 {
    arm_sweep::SETTLE_BEFORE_S + cfg.timeouts.total_s()
}

/// The vehicle from telemetry, `None` unless its position, velocity and attitude are fresh.
pub fn vehicle_of(t: &Telemetry, now: Instant) -> Option<Vehicle> {
    Some(Vehicle {
        p_ned_m: t.fresh_p_ned_m(now)?,
        v_ned_mps: t.fresh_v_ned_mps(now)?,
        q_frd_to_ned: t.fresh_q_body_to_ned(now)?,
    })
}

impl GraspShell {
    pub fn new(
        cfg: GraspConfig,
        model: ArmModel,
        arm: ArmHandle,
        vision: watch::Receiver<Option<VisionOutput>>,
        events: broadcast::Sender<Event>,
    ) -> Self {
        let (answers_tx, answers) = mpsc::channel(JOBS);
        let (jobs, jobs_rx) = mpsc::channel(JOBS);
        tokio::spawn(run_jobs(arm.clone(), model.clone(), jobs_rx, answers_tx));
        GraspShell {
            camera_to_body: CameraMount::from_config(&cfg).camera_to_body(),
            poses: PoseHistory::new(POSE_HISTORY_S),
            track: TargetTrack::new(track_config(&cfg)),
            cfg,
            model,
            vision,
            task: None,
            hover_since_s: None,
            jobs,
            answers,
            events,
            done: false,
            aborted: false,
            vehicle_ned_m: None,
        }
    }

    pub fn phase(&self) -> Option<GraspPhase> {
        self.task.as_ref().map(GraspTask::phase)
    }

    /// The operator's abort while the task runs: the task stows the arm, then ends, and the hover
    /// mission lands. False when there is no task to take it (the runner aborts the flight).
    pub fn abort(&mut self, now_s: f64, reason: &str) -> bool {
        match self.task.as_mut() {
            Some(t) if !self.done => {
                t.abort(now_s, reason);
                self.aborted = true;
                true
            }
            _ => false,
        }
    }

    /// The mission ended with the task still running (link lost, PX4 took over, a landing for
    /// another reason): the arm goes to hold, since whoever lands next meets the arm first.
    pub fn stow_if_out(&self, arm: &ArmHandle) {
        if self.done || self.task.is_none() {
            return;
        }
        let (arm, deadline) = (arm.clone(), arm_sweep::move_deadline(&self.model));
        tokio::spawn(async move {
            match arm.move_to(arm.hold, 0.0, deadline).await {
                Ok(()) => tracing::info!("grasp: mission ended mid-task; the arm is at hold"),
                Err(e) => tracing::error!(
                    "grasp: mission ended mid-task; the arm did not reach hold: {e}"
                ),
            }
        });
    }

    /// One step: call after the hover mission's own update.
    pub fn tick(&mut self, now_s: f64, mission: &mut HoverMission, telemetry: &Telemetry) {
        if self.done {
            return;
        }
        let now = Instant::now();
        if mission.phase() == Phase::Hover && self.hover_since_s.is_none() {
            self.hover_since_s = Some(now_s);
        }
        if self.task.is_none() {
            let settled = self
                .hover_since_s
                .is_some_and(|t| now_s - t >= arm_sweep::SETTLE_BEFORE_S);
            let (true, Some(home)) = (
                settled && mission.phase() == Phase::Hover,
                mission.home_ned_m(),
            ) else {
                return;
            };
            let params =
                GraspParams::from_config(&self.cfg, self.model.clone(), home, mission.yaw_rad());
            self.task = Some(GraspTask::new(params, now_s));
            self.event("start", now_s, None, None);
        }
        let vehicle = vehicle_of(telemetry, now);
        if let Some(v) = &vehicle {
            self.poses.push(Pose {
                t_s: now_s,
                p_ned_m: v.p_ned_m,
                q_frd_to_ned: v.q_frd_to_ned,
            });
        }
        self.observe(now_s, now, vehicle.as_ref());
        let Some(task) = self.task.as_mut() else {
            return;
        };
        while let Ok(a) = self.answers.try_recv() {
            match a {
                Answer::Arm(r) => task.arm_done(now_s, r),
                Answer::Gripper(r) => task.gripper_done(now_s, r),
            }
        }
        let estimate = self.track.estimate(now_s);
        task.update(now_s, vehicle.as_ref(), estimate.as_ref());
        let target = self.task.as_ref().and_then(GraspTask::target).or(estimate);
        self.vehicle_ned_m = vehicle.map(|v| v.p_ned_m.into());
        while let Some(action) = self.task.as_mut().and_then(GraspTask::poll_action) {
            self.execute(now_s, action, mission, target.map(|e| e.p_ned_m));
        }
    }

    /// The newest frame's located box that continues the track into it, placed with the pose when
    /// the frame was taken (`camera_latency_ms` before it reached the pipeline), or now when
    /// that is not known.
    fn observe(&mut self, now_s: f64, now: Instant, vehicle: Option<&Vehicle>) {
        if !self.vision.has_changed().unwrap_or(false) {
            return;
        }
        let out = self.vision.borrow_and_update().clone();
        let (Some(out), Some(v)) = (out, vehicle) else {
            return;
        };
        // best score first; a box without depth (no valid pixel in its window) is skipped, and
        // so is one the image's border cuts
        let [width, height] = out.image_px;
        let located: Vec<_> = out
            .detections
            .iter()
            .filter(|d| {
                d.detection
                    .obb
                    .clear_of_border(width, height, BORDER_MARGIN_PX)
            })
            .filter_map(|d| d.target.map(|t| (d.detection, t)))
            .collect();
        if located.is_empty() {
            return;
        }
        let taken_s = out.received_at.map(|at| {
            now_s
                - now.saturating_duration_since(at).as_secs_f64()
                - self.cfg.camera_latency_ms / 1000.0
        });
        let (p_body, q_body) = match taken_s.and_then(|t| self.poses.at(t)) {
            Some(pose) => (pose.p_ned_m, pose.q_frd_to_ned),
            None => (v.p_ned_m, v.q_frd_to_ned),
        };
        let placed: Vec<Vector3<f64>> = located
            .iter()
            .map(|(_, t)| {
                target_ned(
                    &p_body,
                    &q_body,
                    &self.camera_to_body,
                    &Vector3::from(t.p_cam_m),
                )
            })
            .collect();
        // of several boxes, the one that continues the track (a second bottle-like thing in
        // view must not pull it); with no track yet, the best score
        let Some(i) = self.track.associate(now_s, &placed) else {
            return;
        };
        let ((det, target), p) = (located[i], placed[i]);
        let q_cam_to_ned = q_body * self.camera_to_body.rotation;
        self.track.push(TargetObservation {
            t_s: now_s,
            p_ned_m: p,
            axis_ned: axis_from_theta(
                &Vector3::from(target.p_cam_m),
                det.obb.theta_rad,
                &q_cam_to_ned,
            ),
        });
    }

    fn execute(
        &mut self,
        now_s: f64,
        action: GraspAction,
        mission: &mut HoverMission,
        target_ned_m: Option<[f64; 3]>,
    ) {
        match action {
            GraspAction::Hold { p_ned_m, yaw_rad } => mission.move_hold(p_ned_m, yaw_rad),
            GraspAction::ArmMove { point, wrist_rad } => {
                self.send(now_s, Job::Move { point, wrist_rad })
            }
            GraspAction::Gripper { open } => {
                if !open {
                    // the close at the top of the lift only asks the gripper whether it still holds
                    let lifting =
                        self.task.as_ref().map(GraspTask::phase) == Some(GraspPhase::Lift);
                    let what = if lifting { "recheck" } else { "close" };
                    self.event(what, now_s, None, target_ned_m);
                }
                self.send(now_s, Job::Gripper { open })
            }
            GraspAction::Payload { kg } => self.send(now_s, Job::Payload { kg }),
            GraspAction::Transition { from, to, reason } => {
                tracing::info!(from = from.name(), to = to.name(), reason = %reason, t_s = now_s, "grasp: phase");
                self.event(to.name(), now_s, Some(reason), target_ned_m);
            }
            GraspAction::Finished(result) => {
                self.done = true;
                match result {
                    Ok(()) => mission.end_hover(now_s, "grasp mission complete"),
                    Err(e) if self.aborted => mission.abort(now_s, &format!("grasp: {e}")),
                    Err(e) => mission.fail(now_s, &format!("grasp: {e}")),
                }
            }
        }
    }

    fn send(&mut self, now_s: f64, job: Job) {
        if self.jobs.try_send(job).is_err() {
            // the worker is gone or far behind: nothing more can be asked of the arm
            if let Some(t) = self.task.as_mut() {
                t.abort(now_s, "the arm's command queue is full or closed");
            }
        }
    }

    fn event(&self, what: &str, t_s: f64, reason: Option<String>, target_ned_m: Option<[f64; 3]>) {
        let _ = self.events.send(Event::Grasp {
            what: what.to_string(),
            t_s,
            reason,
            target_ned_m,
            vehicle_ned_m: self.vehicle_ned_m,
        });
    }
}
