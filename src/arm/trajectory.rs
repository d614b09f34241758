//! Joint trajectories the compensation can keep up with (seed: "we limit the rotation speed of
//! each joint … to make sure it does not exceed the maximum compensation speed of the linear
//! slider").
//!
//! A move is a straight line in joint space with a smoothstep time law (`3s² − 2s³`: zero
//! speed at both ends, so the servos are never asked for a step in speed). Its duration is the
//! longest of: each joint at its speed limit, and the battery target — which follows the joints
//! through the CoG model — at a fraction of the slider's top speed, so the slider loop is never
//! asked for more than it can do.

use super::cog::MassModel;
use super::kinematics::PlanarJoints;

/// Shoulder, elbow and wrist angles (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmJoints {
    pub shoulder_rad: f64,
    pub elbow_rad: f64,
    pub wrist_rad: f64,
}

impl ArmJoints {
    pub fn planar(&self) -> PlanarJoints {
        PlanarJoints {
            shoulder_rad: self.shoulder_rad,
            elbow_rad: self.elbow_rad,
        }
    }

    fn as_array(&self) -> [f64; 3] {
        [self.shoulder_rad, self.elbow_rad, self.wrist_rad]
    }

    fn lerp(&self, to: &ArmJoints, s: f64) -> ArmJoints {
        ArmJoints {
            shoulder_rad: self.shoulder_rad + (to.shoulder_rad - self.shoulder_rad) * s,
            elbow_rad: self.elbow_rad + (to.elbow_rad - self.elbow_rad) * s,
            wrist_rad: self.wrist_rad + (to.wrist_rad - self.wrist_rad) * s,
        }
    }
}

/// The limits a plan respects.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedLimits {
    pub joint_rad_s: f64,
    pub slider_mps: f64,
    /// The share of the slider's top speed a plan may ask of it (the rest is the loop's margin
    /// for errors and disturbances).
    pub slider_share: f64,
    pub min_duration_s: f64,
}

/// Peak of d/ds of the smoothstep law, relative to a linear one.
pub const SMOOTHSTEP_PEAK: f64 = 1.5;
const SLIDER_SAMPLES: usize = 64;

#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub from: ArmJoints,
    pub to: ArmJoints,
    pub start_s: f64,
    pub duration_s: f64,
    pub payload_kg: f64,
    /// What bounded the duration: "joint speed", "slider speed" or "minimum".
    pub limited_by: &'static str,
}

/// The sample of a trajectory at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryPoint {
    pub joints: ArmJoints,
    pub battery_m: f64,
    pub battery_mps: f64,
    pub done: bool,
}

impl Trajectory {
    pub fn plan(
        from: ArmJoints,
        to: ArmJoints,
        start_s: f64,
        payload_kg: f64,
        masses: &MassModel,
        limits: &SpeedLimits,
    ) -> Trajectory {
        let a = from.as_array();
        let b = to.as_array();
        let max_dq = a
            .iter()
            .zip(b)
            .map(|(x, y)| (y - x).abs())
            .fold(0.0, f64::max);
        let t_joint = SMOOTHSTEP_PEAK * max_dq / limits.joint_rad_s;
        let mut max_dpb_ds: f64 = 0.0;
        let mut prev = masses.battery_target_m(from.planar(), payload_kg);
        for i in 1..=SLIDER_SAMPLES {
            let s = i as f64 / SLIDER_SAMPLES as f64;
            let p = masses.battery_target_m(from.lerp(&to, s).planar(), payload_kg);
            max_dpb_ds = max_dpb_ds.max((p - prev).abs() * SLIDER_SAMPLES as f64);
            prev = p;
        }
        let t_slider = SMOOTHSTEP_PEAK * max_dpb_ds / (limits.slider_mps * limits.slider_share);
        let (duration_s, limited_by) = if t_slider > t_joint && t_slider > limits.min_duration_s {
            (t_slider, "slider speed")
        } else if t_joint > limits.min_duration_s {
            (t_joint, "joint speed")
        } else {
            (limits.min_duration_s, "minimum")
        };
        Trajectory {
            from,
            to,
            start_s,
            duration_s,
            payload_kg,
            limited_by,
        }
    }

    pub fn end_s(&self) -> f64 {
        self.start_s + self.duration_s
    }

    pub fn at(&self, now_s: f64, masses: &MassModel) -> TrajectoryPoint {
        let tau = ((now_s - self.start_s) / self.duration_s).clamp(0.0, 1.0);
        let s = tau * tau * (3.0 - 2.0 * tau);
        let ds_dt = 6.0 * tau * (1.0 - tau) / self.duration_s;
        let joints = self.from.lerp(&self.to, s);
        let battery_m = masses.battery_target_m(joints.planar(), self.payload_kg);
        // the battery's speed along the plan, by a small step in s
        let h = 1e-4;
        let ahead = masses.battery_target_m(
            self.from.lerp(&self.to, (s + h).min(1.0)).planar(),
            self.payload_kg,
        );
        let behind = masses.battery_target_m(
            self.from.lerp(&self.to, (s - h).max(0.0)).planar(),
            self.payload_kg,
        );
        let span = (s + h).min(1.0) - (s - h).max(0.0);
        let battery_mps = if span > 0.0 {
            (ahead - behind) / span * ds_dt
        } else {
            0.0
        };
        TrajectoryPoint {
            joints,
            battery_m,
            battery_mps,
            done: tau >= 1.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::cog::MassModel;

    fn masses() -> MassModel {
        crate::arm::settings::default_model().masses
    }

    const STOW: ArmJoints = ArmJoints {
        shoulder_rad: 0.5,
        elbow_rad: 2.55,
        wrist_rad: 0.0,
    };
    const OUT: ArmJoints = ArmJoints {
        shoulder_rad: 0.0,
        elbow_rad: 1.1,
        wrist_rad: 1.5,
    };

    fn limits(slider_mps: f64) -> SpeedLimits {
        SpeedLimits {
            joint_rad_s: 1.5,
            slider_mps,
            slider_share: 0.7,
            min_duration_s: 0.2,
        }
    }

    /// The fastest the plan asks of each joint and of the battery, by sampling it.
    fn peak_speeds(t: &Trajectory, m: &MassModel) -> (f64, f64) {
        let n = 2000;
        let dt = t.duration_s / n as f64;
        let (mut joint, mut battery) = (0.0_f64, 0.0_f64);
        let mut prev = t.at(t.start_s, m);
        for i in 1..=n {
            let p = t.at(t.start_s + dt * i as f64, m);
            for (a, b) in [
                (p.joints.shoulder_rad, prev.joints.shoulder_rad),
                (p.joints.elbow_rad, prev.joints.elbow_rad),
                (p.joints.wrist_rad, prev.joints.wrist_rad),
            ] {
                joint = joint.max((a - b).abs() / dt);
            }
            battery = battery.max((p.battery_m - prev.battery_m).abs() / dt);
            prev = p;
        }
        (joint, battery)
    }

    #[test]
    fn a_slow_slider_stretches_the_move_and_it_is_never_outrun() {
        let m = masses();
        for slider in [0.5, 0.15, 0.05] {
            let t = Trajectory::plan(STOW, OUT, 1.0, 0.0, &m, &limits(slider));
            let (joint, battery) = peak_speeds(&t, &m);
            assert!(joint <= 1.5 * 1.001, "{slider}: joint {joint}");
            assert!(
                battery <= slider * 0.7 * 1.02,
                "{slider}: battery {battery} ({})",
                t.limited_by
            );
            if slider == 0.05 {
                assert_eq!(t.limited_by, "slider speed");
            }
        }
        let fast = Trajectory::plan(STOW, OUT, 0.0, 0.0, &m, &limits(0.5));
        assert_eq!(fast.limited_by, "joint speed");
    }

    #[test]
    fn starts_and_ends_where_asked_with_the_battery_following() {
        let m = masses();
        let t = Trajectory::plan(STOW, OUT, 2.0, 0.0, &m, &limits(0.15));
        let a = t.at(1.0, &m);
        assert_eq!(a.joints, STOW);
        assert!((a.battery_m - m.battery_target_m(STOW.planar(), 0.0)).abs() < 1e-12);
        assert!(a.battery_mps == 0.0 && !a.done);
        let b = t.at(t.end_s() + 1.0, &m);
        assert_eq!(b.joints, OUT);
        assert!(b.done);
        assert!((b.battery_m - m.battery_target_m(OUT.planar(), 0.0)).abs() < 1e-12);
        // the feedforward speed is the derivative of the target
        let mid = t.start_s + t.duration_s * 0.4;
        let (p0, p1) = (t.at(mid - 1e-4, &m), t.at(mid + 1e-4, &m));
        let fd = (p1.battery_m - p0.battery_m) / 2e-4;
        assert!(
            (t.at(mid, &m).battery_mps - fd).abs() < 1e-3 * fd.abs().max(1e-3),
            "{fd}"
        );
    }

    #[test]
    fn a_zero_move_takes_the_minimum_time() {
        let m = masses();
        let t = Trajectory::plan(STOW, STOW, 0.0, 0.0, &m, &limits(0.15));
        assert_eq!((t.duration_s, t.limited_by), (0.2, "minimum"));
    }
}
