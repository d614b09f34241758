//! The arm-sweep mission (the paper's aerial arm test, seed: Aerial Robotic Arm Moving Test):
//! the hover mission, and while it holds, the arm moves through the configured workspace points,
//! turns the wrist at the last, dwells at each, and comes back to the hold pose before the
//! landing. This file is the sweep's script: which arm steps, with which deadlines — plain data
//! the runner executes on the [`crate::arm::ArmHandle`].

use std::time::Duration;

use crate::arm::settings::ArmModel;
use crate::arm::trajectory::SMOOTHSTEP_PEAK;
use crate::arm::ArmPoint;

/// The hover holds this long before the sweep starts: the paper's arm moves "after finishing the
/// takeoff procedure", and the first seconds of a hover are still the takeoff's overshoot.
pub const SETTLE_BEFORE_S: f64 = 3.0;

/// One arm step: go to `point` with the wrist at `wrist_rad`, then stay `dwell_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub point: ArmPoint,
    pub wrist_rad: f64,
    pub dwell_s: f64,
}

/// The sweep: the configured points, then the hold pose (wrist straight), each with its dwell.
pub fn steps(model: &ArmModel) -> Vec<Step> {
    let mut out: Vec<Step> = model
        .sweep
        .iter()
        .map(|s| Step {
            point: s.point,
            wrist_rad: s.wrist_rad,
            dwell_s: model.sweep_dwell_s,
        })
        .collect();
    out.push(Step {
        point: model.hold,
        wrist_rad: 0.0,
        dwell_s: model.sweep_dwell_s,
    });
    out
}

/// The deadline of one move: long enough for the slowest plan the limits allow over the whole
/// workspace, plus the settling the controller allows.
pub fn move_deadline(model: &ArmModel) -> Duration {
    // the longest joint travel is the full range of the widest joint; the slider's worst case is
    // its full travel; both at the smoothstep's peak speed
    let widest = [
        model.shoulder.limits_rad,
        model.elbow.limits_rad,
        model.wrist.limits_rad,
    ]
    .iter()
    .map(|(lo, hi)| hi - lo)
    .fold(0.0, f64::max);
    let t_joint = SMOOTHSTEP_PEAK * widest / model.limits.joint_rad_s;
    let (lo, hi) = model.slider.limits_m;
    let t_slider =
        SMOOTHSTEP_PEAK * (hi - lo) / (model.limits.slider_mps * model.limits.slider_share);
    Duration::from_secs_f64(t_joint.max(t_slider) + model.settle_timeout_s + 2.0)
}

/// How long the hover may last at most: every step's move deadline and dwell, plus a margin.
pub fn hover_budget_s(model: &ArmModel) -> f64 {
    let per_move = move_deadline(model).as_secs_f64();
    steps(model)
        .iter()
        .map(|s| per_move + s.dwell_s)
        .sum::<f64>()
        + 10.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> ArmModel {
        crate::arm::settings::default_model()
    }

    #[test]
    fn sweep_ends_at_the_hold_pose_with_the_wrist_turned_on_the_way() {
        let m = model();
        let s = steps(&m);
        assert_eq!(s.len(), m.sweep.len() + 1);
        assert_eq!(s.last().unwrap().point, m.hold);
        assert_eq!(s.last().unwrap().wrist_rad, 0.0);
        assert!(s
            .iter()
            .any(|x| (x.wrist_rad.to_degrees() - 90.0).abs() < 1e-9));
    }

    #[test]
    fn every_planned_move_fits_its_deadline() {
        let m = model();
        let deadline = move_deadline(&m).as_secs_f64();
        let mut from = crate::arm::trajectory::ArmJoints {
            shoulder_rad: m.hold_joints.shoulder_rad,
            elbow_rad: m.hold_joints.elbow_rad,
            wrist_rad: 0.0,
        };
        for s in steps(&m) {
            let q = m.geometry.inverse(s.point).unwrap();
            let to = crate::arm::trajectory::ArmJoints {
                shoulder_rad: q.shoulder_rad,
                elbow_rad: q.elbow_rad,
                wrist_rad: s.wrist_rad,
            };
            let t =
                crate::arm::trajectory::Trajectory::plan(from, to, 0.0, 0.0, &m.masses, &m.limits);
            assert!(
                t.duration_s + m.settle_timeout_s < deadline,
                "{} vs {deadline}",
                t.duration_s
            );
            from = to;
        }
        assert!(hover_budget_s(&m) > deadline * steps(&m).len() as f64);
    }
}
