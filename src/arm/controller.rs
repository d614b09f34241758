//! The arm and DCS controller as a sans-IO state machine (seed: Control, its control diagram):
//! joint loops on POS_READ feedback around the servos' own position loops, and the slider loop
//! on the GY-53 distance, with the battery target from the CoG model as its setpoint and the
//! plan's battery speed as feedforward. It reads no clock and does no I/O: the arm task feeds it
//! measurements with their times and sends the [`ServoCommand`]s that [`ArmController::tick`]
//! returns.
//!
//! Safety rules it keeps: nothing moves before the joints have been read once (a plan starts
//! where the arm is, not where it was told to be); a target is checked against the joint limits
//! and the servo ranges before anything is planned; the slider stops and a fault is raised when
//! the GY-53 data is older than `stale_after_s`, and never drives past its limits.

use serde::Serialize;

use super::kinematics::ArmPoint;
use super::pid::Pid;
use super::settings::ArmModel;
use super::trajectory::{ArmJoints, Trajectory};

/// One command for the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoCommand {
    /// SERVO_MOVE_TIME_WRITE.
    Move { id: u8, units: u16, time_ms: u16 },
    /// SERVO_OR_MOTOR_MODE_WRITE in motor mode.
    MotorSpeed { id: u8, speed: i16 },
}

/// What the arm reports as wrong; a mission treats any of them as a reason to abort.
#[derive(Debug, Clone, PartialEq, Serialize, thiserror::Error)]
#[serde(tag = "fault", rename_all = "snake_case")]
pub enum ArmFault {
    #[error("servo {id} does not answer: {detail}")]
    ServoSilent { id: u8, detail: String },
    #[error("servo bus: {detail}")]
    Bus { detail: String },
    #[error("gy53: no distance for {age_ms} ms; the slider holds")]
    Gy53Stale { age_ms: u64 },
    #[error("{joint} did not reach its target: {error_deg:.1}° off {after_s:.1} s after the move")]
    NotReached {
        joint: &'static str,
        error_deg: f64,
        after_s: f64,
    },
}

/// Why a command was refused; nothing moved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmError {
    #[error(transparent)]
    Ik(#[from] super::kinematics::IkError),
    #[error(transparent)]
    Servo(#[from] super::servo_map::ServoMapError),
    #[error("arm: no joint reading yet; nothing moves before the arm's position is known")]
    NotReady,
    #[error("arm: the target θ {theta_deg:.1}° cannot be reached by the wrist (limits {lo_deg:.1}..{hi_deg:.1}°) as θ or θ+180°")]
    WristUnreachable {
        theta_deg: f64,
        lo_deg: f64,
        hi_deg: f64,
    },
    #[error("arm: {0}")]
    Fault(ArmFault),
}

/// Where a motion stands.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    Moving,
    Reached,
    NotReached(ArmFault),
}

/// The controller's view, for `status` and the journal.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ArmStatus {
    pub ready: bool,
    pub moving: bool,
    /// Measured shoulder, elbow, wrist (deg).
    pub joints_deg: Option<[f64; 3]>,
    pub target_deg: Option<[f64; 3]>,
    pub battery_target_m: Option<f64>,
    pub battery_m: Option<f64>,
    /// The battery target is beyond the slider's travel (the compensation is partial).
    pub slider_saturated: bool,
    /// The CoG's offset along body x with the battery where it is (m).
    pub cog_x_offset_m: Option<f64>,
    pub gripper_open: Option<bool>,
    pub payload_kg: f64,
    pub dcs: bool,
    pub faults: Vec<ArmFault>,
}

pub struct ArmController {
    model: ArmModel,
    traj: Option<Trajectory>,
    /// Where the plan wants the joints now (None before the first reading).
    reference: Option<ArmJoints>,
    measured: Option<(ArmJoints, f64)>,
    slider: Option<(f64, f64)>,
    joint_pid: [Pid; 3],
    /// The joint loops' last corrections (rad), held while a move runs.
    joint_correction: [f64; 3],
    slider_pid: Pid,
    last_tick_s: Option<f64>,
    first_tick_s: Option<f64>,
    payload_kg: f64,
    gripper_open: Option<bool>,
    gy53_stale: bool,
    saturated: bool,
    battery_target_m: Option<f64>,
}

impl ArmController {
    pub fn new(model: ArmModel) -> Self {
        let jg = model.joint_gains;
        let sg = model.slider.gains;
        ArmController {
            model,
            traj: None,
            reference: None,
            measured: None,
            slider: None,
            joint_pid: [Pid::new(jg), Pid::new(jg), Pid::new(jg)],
            joint_correction: [0.0; 3],
            slider_pid: Pid::new(sg),
            last_tick_s: None,
            first_tick_s: None,
            payload_kg: 0.0,
            gripper_open: None,
            gy53_stale: false,
            saturated: false,
            battery_target_m: None,
        }
    }

    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    /// Joint angles from POS_READ (units → rad with the calibration).
    pub fn on_joint_units(&mut self, units: [i16; 3], now_s: f64) {
        let m = &self.model;
        let j = ArmJoints {
            shoulder_rad: m.shoulder.angle_rad(i32::from(units[0])),
            elbow_rad: m.elbow.angle_rad(i32::from(units[1])),
            wrist_rad: m.wrist.angle_rad(i32::from(units[2])),
        };
        self.measured = Some((j, now_s));
        if self.reference.is_none() {
            self.reference = Some(j);
        }
    }

    /// A GY-53 distance (mm) received at `now_s`.
    pub fn on_slider_distance(&mut self, distance_mm: u16, now_s: f64) {
        let p = f64::from(distance_mm) / 1000.0 - self.model.slider.zero_distance_m;
        self.slider = Some((p, now_s));
    }

    pub fn measured(&self) -> Option<ArmJoints> {
        self.measured.map(|(j, _)| j)
    }

    pub fn set_payload(&mut self, kg: f64) {
        if kg.is_finite() && kg >= 0.0 {
            self.payload_kg = kg;
        }
    }

    /// Plans a move of all three joints from where the plan is now.
    pub fn move_joints(&mut self, target: ArmJoints, now_s: f64) -> Result<&Trajectory, ArmError> {
        let from = self.reference.ok_or(ArmError::NotReady)?;
        let m = &self.model;
        m.shoulder.units(target.shoulder_rad)?;
        m.elbow.units(target.elbow_rad)?;
        m.wrist.units(target.wrist_rad)?;
        let t = Trajectory::plan(from, target, now_s, self.payload_kg, &m.masses, &m.limits);
        tracing::debug!(
            duration_s = t.duration_s,
            limited_by = t.limited_by,
            "arm: planned a move"
        );
        Ok(self.traj.insert(t))
    }

    /// Moves the grasp point to `p` (downward elbow) with the wrist at `wrist_rad`.
    pub fn move_to(
        &mut self,
        p: ArmPoint,
        wrist_rad: f64,
        now_s: f64,
    ) -> Result<&Trajectory, ArmError> {
        let q = self.model.geometry.inverse(p)?;
        self.move_joints(
            ArmJoints {
                shoulder_rad: q.shoulder_rad,
                elbow_rad: q.elbow_rad,
                wrist_rad,
            },
            now_s,
        )
    }

    /// The wrist angle for a target at θ: θ or θ+π, the nearer within the limits.
    pub fn wrist_for(&self, theta_rad: f64) -> Result<f64, ArmError> {
        let lim = self.model.wrist.limits_rad;
        let current = self.reference.map_or(0.0, |r| r.wrist_rad);
        super::servo_map::wrist_for_target(theta_rad, current, lim).ok_or(
            ArmError::WristUnreachable {
                theta_deg: theta_rad.to_degrees(),
                lo_deg: lim.0.to_degrees(),
                hi_deg: lim.1.to_degrees(),
            },
        )
    }

    pub fn gripper(&mut self, open: bool) -> ServoCommand {
        self.gripper_open = Some(open);
        let g = &self.model.gripper;
        ServoCommand::Move {
            id: g.id,
            units: if open { g.open_units } else { g.closed_units },
            time_ms: g.move_ms,
        }
    }

    /// Whether the last move has arrived: the plan is over and every joint is within the
    /// tolerance, or it is late by `settle_timeout_s` and names the joint that is off.
    pub fn motion(&self, now_s: f64) -> Motion {
        let Some(t) = &self.traj else {
            return Motion::Reached;
        };
        if now_s < t.end_s() {
            return Motion::Moving;
        }
        let Some((j, _)) = self.measured else {
            return Motion::Moving;
        };
        let errs = [
            ("shoulder", t.to.shoulder_rad - j.shoulder_rad),
            ("elbow", t.to.elbow_rad - j.elbow_rad),
            ("wrist", t.to.wrist_rad - j.wrist_rad),
        ];
        let worst = errs
            .iter()
            .copied()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .unwrap_or(("shoulder", 0.0));
        if worst.1.abs() <= self.model.reach_tolerance_rad {
            Motion::Reached
        } else if now_s > t.end_s() + self.model.settle_timeout_s {
            Motion::NotReached(ArmFault::NotReached {
                joint: worst.0,
                error_deg: worst.1.to_degrees(),
                after_s: now_s - t.end_s(),
            })
        } else {
            Motion::Moving
        }
    }

    /// One control step: the joint commands for the next period and the slider's speed.
    pub fn tick(&mut self, now_s: f64) -> Vec<ServoCommand> {
        let dt = self
            .last_tick_s
            .map_or(self.model.period_s, |t| (now_s - t).clamp(0.0, 1.0));
        self.last_tick_s = Some(now_s);
        self.first_tick_s.get_or_insert(now_s);
        let mut out = Vec::with_capacity(4);
        let period = self.model.period_s;
        let moving = self.traj.as_ref().is_some_and(|t| now_s < t.end_s());
        let (reference, battery_target, battery_ff) = match &self.traj {
            // aim at where the plan will be one period on: the servo takes that period to get there
            Some(t) => {
                let p = t.at(now_s + period, &self.model.masses);
                (Some(p.joints), Some(p.battery_m), p.battery_mps)
            }
            None => (
                self.reference,
                self.reference.map(|r| {
                    self.model
                        .masses
                        .battery_target_m(r.planar(), self.payload_kg)
                }),
                0.0,
            ),
        };
        if let Some(r) = reference {
            self.reference = Some(r);
            let fresh = self
                .measured
                .filter(|(_, at)| now_s - at <= 3.0 * period)
                .map(|(j, _)| j);
            let time_ms = (period * 1000.0).round().clamp(1.0, 30000.0) as u16;
            let m = &self.model;
            let joints = [
                (&m.shoulder, r.shoulder_rad, fresh.map(|j| j.shoulder_rad)),
                (&m.elbow, r.elbow_rad, fresh.map(|j| j.elbow_rad)),
                (&m.wrist, r.wrist_rad, fresh.map(|j| j.wrist_rad)),
            ];
            for (i, (servo, want, got)) in joints.into_iter().enumerate() {
                // the loop learns the servo's steady sag while the plan is at rest and holds what
                // it learnt during a move: mid-move the servo lags the plan by design (each
                // command is one period ahead), which is not an error to integrate
                let correction = match got {
                    Some(got) if !moving => self.joint_pid[i].update(want - got, dt),
                    Some(_) => self.joint_correction[i],
                    None => {
                        self.joint_pid[i].reset();
                        0.0
                    }
                };
                self.joint_correction[i] = correction;
                // the correction may not push the command past the joint's limits
                let (lo, hi) = servo.limits_rad;
                let cmd = (want + correction).clamp(lo, hi);
                if let Ok(units) = servo.units(cmd) {
                    out.push(ServoCommand::Move {
                        id: servo.id,
                        units,
                        time_ms,
                    });
                }
            }
        }
        out.push(self.slider_step(now_s, dt, battery_target, battery_ff));
        out
    }

    fn slider_step(
        &mut self,
        now_s: f64,
        dt: f64,
        target: Option<f64>,
        ff_mps: f64,
    ) -> ServoCommand {
        let s = &self.model.slider;
        let stop = ServoCommand::MotorSpeed { id: s.id, speed: 0 };
        if !self.model.dcs {
            self.battery_target_m = Some(0.0);
            return stop;
        }
        let Some(target) = target else {
            return stop;
        };
        let (lo, hi) = s.limits_m;
        self.saturated = target < lo || target > hi;
        let target = target.clamp(lo, hi);
        self.battery_target_m = Some(target);
        let Some((p, _)) = self.slider.filter(|(_, at)| now_s - at <= s.stale_after_s) else {
            if self.slider.is_some() && !self.gy53_stale {
                tracing::warn!("arm: GY-53 data stale; the slider holds");
            }
            // no distance yet is not stale until gy53_fault's grace has passed
            self.gy53_stale = self.slider.is_some();
            self.slider_pid.reset();
            return stop;
        };
        self.gy53_stale = false;
        let ff = if self.saturated { 0.0 } else { ff_mps };
        let v = ff + self.slider_pid.update(target - p, dt);
        // never drive into an end of the rails
        let v = if (p >= hi && v > 0.0) || (p <= lo && v < 0.0) {
            0.0
        } else {
            v
        };
        let speed = (s.direction * v / s.max_speed_mps * 1000.0)
            .round()
            .clamp(-1000.0, 1000.0) as i16;
        ServoCommand::MotorSpeed { id: s.id, speed }
    }

    /// The GY-53's staleness as a fault (`None` while it is fresh).
    pub fn gy53_fault(&self, now_s: f64) -> Option<ArmFault> {
        if !self.model.dcs {
            return None;
        }
        // before the first distance, the sensor gets stale_after_s from the first tick to speak
        let since = self.slider.map(|(_, at)| at).or(self.first_tick_s);
        let age_s = since.map_or(0.0, |at| now_s - at);
        (self.gy53_stale || age_s > self.model.slider.stale_after_s).then(|| ArmFault::Gy53Stale {
            age_ms: if age_s.is_finite() {
                (age_s * 1000.0) as u64
            } else {
                u64::MAX
            },
        })
    }

    pub fn status(&self, now_s: f64) -> ArmStatus {
        let deg = |j: ArmJoints| {
            [
                j.shoulder_rad.to_degrees(),
                j.elbow_rad.to_degrees(),
                j.wrist_rad.to_degrees(),
            ]
        };
        let battery_m = self.slider.map(|(p, _)| p);
        let cog = match (self.measured, battery_m) {
            (Some((j, _)), Some(b)) => Some(self.model.masses.cog_x_offset_m(
                j.planar(),
                self.payload_kg,
                b,
            )),
            _ => None,
        };
        ArmStatus {
            // ready to move: the joints were read, and with the DCS on, the battery's position too
            ready: self.measured.is_some() && (!self.model.dcs || self.slider.is_some()),
            moving: matches!(self.motion(now_s), Motion::Moving),
            joints_deg: self.measured.map(|(j, _)| deg(j)),
            target_deg: self
                .traj
                .as_ref()
                .map(|t| deg(t.to))
                .or(self.reference.map(deg)),
            battery_target_m: self.battery_target_m,
            battery_m,
            slider_saturated: self.saturated,
            cog_x_offset_m: cog,
            gripper_open: self.gripper_open,
            payload_kg: self.payload_kg,
            dcs: self.model.dcs,
            faults: self.gy53_fault(now_s).into_iter().collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(dcs: bool) -> ArmController {
        let mut m = crate::arm::settings::default_model();
        m.dcs = dcs;
        ArmController::new(m)
    }

    /// The servo units of the hold pose.
    fn hold_units(c: &ArmController) -> [i16; 3] {
        let m = c.model();
        [
            m.shoulder.units(m.hold_joints.shoulder_rad).unwrap() as i16,
            m.elbow.units(m.hold_joints.elbow_rad).unwrap() as i16,
            m.wrist.units(0.0).unwrap() as i16,
        ]
    }

    fn moves(cmds: &[ServoCommand]) -> Vec<(u8, u16)> {
        cmds.iter()
            .filter_map(|c| match *c {
                ServoCommand::Move { id, units, .. } => Some((id, units)),
                _ => None,
            })
            .collect()
    }

    fn speed(cmds: &[ServoCommand]) -> i16 {
        cmds.iter()
            .find_map(|c| match *c {
                ServoCommand::MotorSpeed { speed, .. } => Some(speed),
                _ => None,
            })
            .expect("every tick commands the slider")
    }

    #[test]
    fn nothing_moves_before_the_joints_are_read() {
        let mut c = controller(true);
        let cmds = c.tick(0.0);
        assert!(moves(&cmds).is_empty(), "{cmds:?}");
        assert_eq!(speed(&cmds), 0);
        let target = ArmJoints {
            shoulder_rad: 0.0,
            elbow_rad: 1.0,
            wrist_rad: 0.0,
        };
        assert!(matches!(
            c.move_joints(target, 0.0),
            Err(ArmError::NotReady)
        ));
        assert!(!c.status(0.0).ready);
    }

    #[test]
    fn a_move_follows_its_plan_and_arrives() {
        let mut c = controller(false);
        let u = hold_units(&c);
        c.on_joint_units(u, 0.0);
        let t = c.move_to(c.model().grasp, 0.5, 0.0).unwrap().clone();
        let target = [
            c.model().shoulder.units(t.to.shoulder_rad).unwrap(),
            c.model().elbow.units(t.to.elbow_rad).unwrap(),
            c.model().wrist.units(0.5).unwrap(),
        ];
        let mut now = 0.0;
        let mut last = Vec::new();
        while now < t.end_s() + 4.0 {
            now += 0.05;
            last = moves(&c.tick(now));
            // a perfect servo: where it was told to be
            let m = c.model();
            let to_units = |id: u8| last.iter().find(|(i, _)| *i == id).unwrap().1 as i16;
            let measured = [
                to_units(m.shoulder.id),
                to_units(m.elbow.id),
                to_units(m.wrist.id),
            ];
            c.on_joint_units(measured, now);
            assert_eq!(
                c.motion(now) == Motion::Reached,
                now >= t.end_s(),
                "at {now}"
            );
        }
        let got: Vec<u16> = last.iter().map(|(_, u)| *u).collect();
        assert_eq!(got, target.to_vec());
    }

    #[test]
    fn an_impossible_target_plans_nothing() {
        let mut c = controller(false);
        c.on_joint_units(hold_units(&c), 0.0);
        let before = moves(&c.tick(0.05));
        let far = ArmPoint::new(0.6, 0.0);
        assert!(matches!(c.move_to(far, 0.0, 0.05), Err(ArmError::Ik(_))));
        let beyond = ArmJoints {
            shoulder_rad: 0.0,
            elbow_rad: 1.0,
            wrist_rad: 2.5,
        };
        assert!(matches!(
            c.move_joints(beyond, 0.05),
            Err(ArmError::Servo(_))
        ));
        c.on_joint_units(hold_units(&c), 0.1);
        assert_eq!(moves(&c.tick(0.1)), before, "the arm holds where it was");
    }

    #[test]
    fn the_joint_loop_takes_out_a_steady_sag() {
        let mut c = controller(false);
        let u = hold_units(&c);
        c.on_joint_units(u, 0.0);
        let sag_units = 5; // the servo settles 1.2° short under the arm's weight
        let mut now = 0.0;
        let mut last = Vec::new();
        for _ in 0..200 {
            now += 0.05;
            last = moves(&c.tick(now));
            let cmd: Vec<i16> = last.iter().map(|(_, u)| *u as i16).collect();
            c.on_joint_units([cmd[0] - sag_units, cmd[1] - sag_units, cmd[2]], now);
        }
        // the commands lead by the sag, so the measured joints sit on the target
        assert_eq!(last[0].1 as i16, u[0] + sag_units, "{last:?}");
        assert_eq!(last[1].1 as i16, u[1] + sag_units, "{last:?}");
        assert_eq!(last[2].1 as i16, u[2]);
    }

    #[test]
    fn the_slider_follows_the_target_holds_when_stale_and_never_runs_into_an_end() {
        let mut c = controller(true);
        c.on_joint_units(hold_units(&c), 0.0);
        c.on_slider_distance(200, 0.0); // battery at 0
        c.move_to(c.model().grasp, 0.0, 0.0).unwrap();
        let mut now = 0.0;
        let mut saw_back = false;
        for _ in 0..20 {
            now += 0.05;
            c.on_joint_units(hold_units(&c), now);
            c.on_slider_distance(200, now);
            saw_back |= speed(&c.tick(now)) < 0;
        }
        assert!(
            saw_back,
            "the arm goes forward, so the battery must go back"
        );
        // no distance for longer than stale_after_s: the slider stops and it is a fault
        now += 1.0;
        c.on_joint_units(hold_units(&c), now);
        assert_eq!(speed(&c.tick(now)), 0);
        assert!(matches!(
            c.gy53_fault(now),
            Some(ArmFault::Gy53Stale { .. })
        ));
        // at the rear end with the target beyond it: no speed further back
        c.on_slider_distance(55, now); // -0.145 m, past the -0.14 limit
        c.on_joint_units(hold_units(&c), now + 0.05);
        assert!(speed(&c.tick(now + 0.05)) >= 0);
        assert!(c.gy53_fault(now + 0.05).is_none());
    }

    #[test]
    fn no_distance_yet_is_not_stale_until_the_grace_has_passed() {
        let mut c = controller(true);
        c.tick(0.0);
        assert!(c.gy53_fault(0.2).is_none());
        assert!(c.gy53_fault(0.6).is_some());
        let mut off = controller(false);
        off.tick(0.0);
        assert!(off.gy53_fault(5.0).is_none());
        assert_eq!(speed(&off.tick(5.0)), 0);
    }

    #[test]
    fn a_joint_that_does_not_arrive_is_named() {
        let mut c = controller(false);
        let u = hold_units(&c);
        c.on_joint_units(u, 0.0);
        let t = c.move_to(c.model().grasp, 0.0, 0.0).unwrap().clone();
        // the elbow never leaves the hold pose
        let mut now = 0.0;
        while now < t.end_s() + 3.0 {
            now += 0.05;
            let cmds = moves(&c.tick(now));
            c.on_joint_units([cmds[0].1 as i16, u[1], cmds[2].1 as i16], now);
        }
        match c.motion(now) {
            Motion::NotReached(ArmFault::NotReached { joint, .. }) => assert_eq!(joint, "elbow"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_wrist_takes_theta_or_theta_plus_pi() {
        let mut c = controller(false);
        c.on_joint_units(hold_units(&c), 0.0);
        let w = c.wrist_for(170f64.to_radians()).unwrap();
        assert!((w.to_degrees() + 10.0).abs() < 1e-9, "{}", w.to_degrees());
    }
}
