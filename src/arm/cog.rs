//! CoG compensation (the paper's DCS): where the battery must sit on its slider so that the
//! vehicle's CoG stays over the geometric centre while the arm moves (seed: CoG Compensation).
//!
//! Each link's CoG is carried from its link frame to the body frame with the paper's transforms,
//! `x_b = T_0^B T_i^0 x_i^c`: `T_i^0` from the joint angles (a rotation about the joint's z,
//! then the link length along the new x), `T_0^B` the fixed arm mount (arm frame x forward, y down
//! → body FRD x and z). The paper's `p_b = Σ m_i x_bi / m_b` assumes the pose it was balanced in
//! contributes nothing; here that is explicit: the vehicle is balanced with the arm at the hold
//! pose and the battery at 0 (its symmetric placement), so the battery moves by the change of the
//! links' x-moment since then, and by all of a grasped object's (it was not on board before).

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::kinematics::PlanarJoints;

/// One moving mass of the arm: its CoG in its own link frame (m; frame at the joint, x along the
/// link).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkMass {
    pub mass_kg: f64,
    pub cog_link_m: Vector3<f64>,
}

/// The masses and the mount the compensation needs.
#[derive(Debug, Clone, PartialEq)]
pub struct MassModel {
    /// The shoulder axis in the body frame (FRD, m).
    pub base_frd_m: Vector3<f64>,
    pub l1_m: f64,
    pub l2_m: f64,
    /// Link 1 (from the shoulder) and link 2 with the wrist servo and the gripper (from the
    /// elbow). The wrist turns about link 2's axis, which moves its CoG by millimetres at most.
    pub link1: LinkMass,
    pub link2: LinkMass,
    pub battery_kg: f64,
    /// Take-off mass with the battery and the arm (the paper: 4.08 kg).
    pub vehicle_kg: f64,
    /// The pose the vehicle is balanced in with the battery at 0.
    pub reference: PlanarJoints,
}

impl MassModel {
    /// `T_0^B`: the arm frame (x forward, y down, z = x × y = body left) into body FRD.
    pub fn arm_to_body(&self) -> Isometry3<f64> {
        let r = Rotation3::from_basis_unchecked(&[
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, -1.0, 0.0),
        ]);
        Isometry3::from_parts(
            Translation3::from(self.base_frd_m),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }

    /// `T_1^0` and `T_2^0` at the joints: frames at the shoulder and at the elbow, x along each
    /// link (the D-H frame before the link's own translation).
    pub fn link_frames(&self, q: PlanarJoints) -> (Isometry3<f64>, Isometry3<f64>) {
        let rz = |a: f64| UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a);
        let t1 = Isometry3::from_parts(Translation3::identity(), rz(q.shoulder_rad));
        let t2 =
            t1 * Isometry3::from_parts(Translation3::new(self.l1_m, 0.0, 0.0), rz(q.elbow_rad));
        (t1, t2)
    }

    /// The CoGs of link 1, link 2 and of a payload at the grasp point, in the body frame (FRD, m).
    pub fn cogs_body_m(&self, q: PlanarJoints) -> [Point3<f64>; 3] {
        let tb = self.arm_to_body();
        let (t1, t2) = self.link_frames(q);
        [
            tb * t1 * Point3::from(self.link1.cog_link_m),
            tb * t2 * Point3::from(self.link2.cog_link_m),
            tb * t2 * Point3::new(self.l2_m, 0.0, 0.0),
        ]
    }

    /// The arm's x-moment (kg m) about the body origin, with `payload_kg` in the gripper.
    pub fn x_moment_kgm(&self, q: PlanarJoints, payload_kg: f64) -> f64 {
        let [c1, c2, c3] = self.cogs_body_m(q);
        self.link1.mass_kg * c1.x + self.link2.mass_kg * c2.x + payload_kg * c3.x
    }

    /// Where the battery must be (m along body x, + forward) for the CoG to stay centred.
    pub fn battery_target_m(&self, q: PlanarJoints, payload_kg: f64) -> f64 {
        let shift = self.x_moment_kgm(q, payload_kg) - self.x_moment_kgm(self.reference, 0.0);
        -shift / self.battery_kg
    }

    /// The vehicle's CoG offset along body x (m) with the battery at `battery_m`: what the
    /// flight controller has to fight (0 when the compensation keeps up).
    pub fn cog_x_offset_m(&self, q: PlanarJoints, payload_kg: f64, battery_m: f64) -> f64 {
        let shift = self.x_moment_kgm(q, payload_kg) - self.x_moment_kgm(self.reference, 0.0);
        (shift + self.battery_kg * battery_m) / (self.vehicle_kg + payload_kg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> MassModel {
        crate::arm::settings::default_model().masses
    }

    #[test]
    fn transforms_put_the_links_where_the_kinematics_does() {
        let m = model();
        let q = PlanarJoints {
            shoulder_rad: 0.3,
            elbow_rad: 1.1,
        };
        let [_, _, grasp] = m.cogs_body_m(q);
        let p = crate::arm::settings::default_model().geometry.forward(q);
        assert!((grasp.x - (0.06 + p.x_m)).abs() < 1e-12, "{grasp}");
        assert!((grasp.z - (0.075 + p.y_m)).abs() < 1e-12, "{grasp}");
        assert!(grasp.y.abs() < 1e-12);
    }

    #[test]
    fn battery_goes_back_as_the_arm_goes_forward() {
        let m = model();
        assert!(m.battery_target_m(m.reference, 0.0).abs() < 1e-12);
        let out = PlanarJoints {
            shoulder_rad: 0.0,
            elbow_rad: 1.1,
        };
        let p_b = m.battery_target_m(out, 0.0);
        assert!(p_b < -0.05, "{p_b}");
        // compensated, the CoG stays centred; uncompensated, it moves forward
        assert!(m.cog_x_offset_m(out, 0.0, p_b).abs() < 1e-12);
        assert!(m.cog_x_offset_m(out, 0.0, 0.0) > 0.005);
        // a held object needs more
        assert!(m.battery_target_m(out, 0.02) < p_b);
    }

    #[test]
    fn moment_matches_a_hand_computation() {
        let m = model();
        // straight forward: link 1 CoG at 0.06 + 0.152, link 2 at 0.06 + 0.23 + 0.135
        let q = PlanarJoints {
            shoulder_rad: 0.0,
            elbow_rad: 0.0,
        };
        let want = 0.13 * (0.06 + 0.152) + 0.244 * (0.06 + 0.23 + 0.135) + 0.1 * (0.06 + 0.43);
        assert!((m.x_moment_kgm(q, 0.1) - want).abs() < 1e-12);
    }
}
