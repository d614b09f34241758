//! The grasp geometry (seed: Object Localization, Autonomous Grasping): the camera's mount
//! (`T_C^B`), the target from the camera into the world, the vehicle position that puts the
//! target at the arm's grasp point, the target's axis in the world and the wrist angle that
//! matches it. Plain functions.
//!
//! Frames: body FRD, world NED (PX4's local frame), the camera's optical frame (+x right, +y
//! down, +z forward, as [`crate::vision::localize`] returns it), the arm frame (x forward, y
//! down, [`crate::arm::cog::MassModel::arm_to_body`] is `T_0^B`).
//!
//! The paper's grasp position is `p_s = p_w + T_B^W T_C^B p_t − T_B^W T_0^B p_g` with homogeneous
//! points, i.e. `p_s = p_w + R_B^W (T_C^B p_t − T_0^B p_g)`: one attitude for the detection and
//! the grasp. Here the two are split ([`target_ned`] at the detection's attitude, then
//! [`grasp_setpoint_ned`] for a level body at the hold yaw), because the vehicle is tilted
//! while it flies towards the target and level when it holds; the tests write the equation as
//! printed and show the two agree for a level vehicle.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::arm::ArmPoint;

/// Where the RGB-D camera sits on the body and how far it is pitched down from forward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMount {
    /// The optical centre in the body frame (FRD, m).
    pub pos_frd_m: Vector3<f64>,
    /// Pitch of the optical axis below the body's forward axis (rad; 0 = straight ahead).
    pub tilt_down_rad: f64,
}

impl CameraMount {
    pub fn from_config(g: &crate::config::GraspConfig) -> Self {
        CameraMount {
            pos_frd_m: Vector3::from(g.camera_pos_frd_m),
            tilt_down_rad: g.camera_tilt_down_deg.to_radians(),
        }
    }

    /// `T_C^B`: camera optical frame → body FRD. Unpitched, optical x (right) is body y, optical
    /// y (down) is body z, optical z (forward) is body x; the pitch turns the axis down about
    /// body y.
    pub fn camera_to_body(&self) -> Isometry3<f64> {
        let straight = Rotation3::from_basis_unchecked(&[
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 0.0, 0.0),
        ]);
        // about +y (right) by −tilt: forward (1, 0, 0) goes to (cos, 0, sin), i.e. down in FRD
        let pitch = Rotation3::from_axis_angle(&Vector3::y_axis(), -self.tilt_down_rad);
        Isometry3::from_parts(
            Translation3::from(self.pos_frd_m),
            UnitQuaternion::from_rotation_matrix(&(pitch * straight)),
        )
    }
}

/// The target in the world: `p_w + R_B^W T_C^B p_t` at the attitude the frame was taken with.
pub fn target_ned(
    p_body_ned_m: &Vector3<f64>,
    q_frd_to_ned: &UnitQuaternion<f64>,
    camera_to_body: &Isometry3<f64>,
    p_cam_m: &Vector3<f64>,
) -> Vector3<f64> {
    p_body_ned_m + q_frd_to_ned * (camera_to_body * Point3::from(*p_cam_m)).coords
}

/// A level body at `yaw_rad` (NED heading).
pub fn level_at(yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

/// The grasp point `p_g` of the arm frame, in the body frame (`T_0^B p_g`).
pub fn grasp_point_body(arm_to_body: &Isometry3<f64>, grasp: ArmPoint) -> Vector3<f64> {
    (arm_to_body * Point3::new(grasp.x_m, grasp.y_m, 0.0)).coords
}

/// How far past the grasp point along the approach the target's axis is seated, per unit of
/// |cos| of the angle between the axis and the approach (m). The grasp point is midway along
/// the open fingers, 4.3 cm out from the palm: an axis square to the approach sits clear of the
/// palm there, but one the approach meets obliquely does not — under link 2's 63° approach an
/// upright bottle reaches 2.1 cm into the palm and the wrist servo (the SITL gripper posed by
/// hand), and in flight the arm's move in hooked a 15° and a 25° bottle off the cube with the
/// palm (batch seed 7, trials 3 and 5). Measured with the SITL physics
/// (sitl/tests/test_grasp_physics.py), upright to 75° over: seated 1.5 cm out the palm stays
/// clear and every bottle is lifted; seated 2.5 cm the 60° one slips off the fingertips on the
/// lift, and 3-4 cm loses the 30° and 45° ones too. 2 cm × |cos| (1.8 cm upright, 1.3 cm at
/// 45°, 0.5 cm at 75°) keeps each in that window.
pub const SEAT_PER_COS_M: f64 = 0.02;

/// The point of the arm frame where a target with axis `axis_ned` is put (the grasp point,
/// moved out along the approach by [`SEAT_PER_COS_M`] × |cos| of the axis's angle to it), for
/// a level body at `yaw_rad` with link 2 at `approach_down_rad` below the arm's x.
pub fn seat_point(
    grasp: ArmPoint,
    approach_down_rad: f64,
    axis_ned: &Vector3<f64>,
    yaw_rad: f64,
    arm_to_body: &Isometry3<f64>,
) -> ArmPoint {
    let (s, c) = approach_down_rad.sin_cos();
    let approach_ned = level_at(yaw_rad) * (arm_to_body.rotation * Vector3::new(c, s, 0.0));
    let cos_phi = match axis_ned.try_normalize(1e-9) {
        Some(a) => a.dot(&approach_ned).abs().min(1.0),
        None => 0.0,
    };
    let out_m = SEAT_PER_COS_M * cos_phi;
    ArmPoint::new(grasp.x_m + out_m * c, grasp.y_m + out_m * s)
}

/// Where the body must hold (NED) so that the grasp point is on the target, level at `yaw_rad`.
pub fn grasp_setpoint_ned(
    target_ned_m: &Vector3<f64>,
    yaw_rad: f64,
    arm_to_body: &Isometry3<f64>,
    grasp: ArmPoint,
) -> Vector3<f64> {
    target_ned_m - level_at(yaw_rad) * grasp_point_body(arm_to_body, grasp)
}

/// Where a world point is for the arm of a body at `p_body_ned_m`, `q_frd_to_ned`: the point in
/// the arm's plane (x forward, y down) and its distance out of that plane (m, + = body left).
pub fn target_in_arm(
    target_ned_m: &Vector3<f64>,
    p_body_ned_m: &Vector3<f64>,
    q_frd_to_ned: &UnitQuaternion<f64>,
    arm_to_body: &Isometry3<f64>,
) -> (ArmPoint, f64) {
    let in_body = q_frd_to_ned.inverse() * (target_ned_m - p_body_ned_m);
    let in_arm = arm_to_body.inverse() * Point3::from(in_body);
    (ArmPoint::new(in_arm.x, in_arm.y), in_arm.z)
}

/// The target's axis in the world from its box's θ (the long side's angle from image +x towards
/// +y). Not from depth: a clear PET bottle has almost none (in the SITL render only its label
/// and cap, flat, with the floor seen through the rest; RealSense's stereo fails on transparent
/// plastic the same way), so a principal axis of the depth points is a blob. One image angle
/// leaves one freedom: the axis lies in the plane through the camera and the image line, and is
/// taken to lie also in the vertical plane across the line of sight (upright, or tilted sideways
/// as the paper's oblique test; a tilt towards the camera does not show on the image). Square
/// pixels assumed (the D435's fx and fy differ by 0.3 %). Unit, pointing up (z ≤ 0); `None`
/// when the two planes are one (a camera looking straight down).
pub fn axis_from_theta(
    p_cam_m: &Vector3<f64>,
    theta_rad: f64,
    q_cam_to_ned: &UnitQuaternion<f64>,
) -> Option<Vector3<f64>> {
    let n = q_cam_to_ned * p_cam_m.cross(&Vector3::new(theta_rad.cos(), theta_rad.sin(), 0.0));
    let los = q_cam_to_ned * p_cam_m;
    let h = Vector3::new(los.x, los.y, 0.0);
    let d = n.cross(&h);
    if !(h.norm() > 1e-6 * los.norm() && d.norm() > 1e-6 * n.norm() * h.norm()) {
        return None;
    }
    Some(up(d.normalize()))
}

fn up(d: Vector3<f64>) -> Vector3<f64> {
    if d.z > 0.0 {
        -d
    } else {
        d
    }
}

/// The wrist angle (rad, in [−π/2, π/2)) that puts a target's axis in the fingers' plane, for a
/// level body at `yaw_rad` with link 2 pointing `approach_down_rad` below forward (the shoulder
/// and elbow angles summed, [`crate::arm::kinematics`]).
///
/// The gripper's conventions (the SITL model, sitl/aerograsp_sitl/world.py `gripper_axes_ned`):
/// the wrist turns right-handed about link 2's outward axis `x_a`; at wrist 0 the line in the
/// fingers' plane across the approach is `u0`, in the arm's plane, the body's up for a level
/// link. At wrist w it is `u0 cos w + (x_a × u0) sin w`, and `x_a × u0` is the body's right; so
/// w = atan2(axis · right, axis · u0), the axis seen along the approach. An upright bottle is
/// gripped at wrist 0 for any approach.
pub fn wrist_for_axis(axis_ned: &Vector3<f64>, yaw_rad: f64, approach_down_rad: f64) -> f64 {
    let d = level_at(yaw_rad).inverse() * axis_ned;
    let (s, c) = approach_down_rad.sin_cos();
    let u0 = Vector3::new(s, 0.0, -c);
    let w = d.y.atan2(d.dot(&u0));
    // into [−π/2, π/2): an axis has no direction
    (w + FRAC_PI_2).rem_euclid(PI) - FRAC_PI_2
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::cog::{LinkMass, MassModel};
    use crate::arm::kinematics::PlanarJoints;

    /// The paper's equation as printed: one attitude `q_frd_to_ned` for detection and grasp.
    fn paper_grasp_position(
        p_body_ned_m: &Vector3<f64>,
        q_frd_to_ned: &UnitQuaternion<f64>,
        camera_to_body: &Isometry3<f64>,
        p_cam_m: &Vector3<f64>,
        arm_to_body: &Isometry3<f64>,
        grasp: ArmPoint,
    ) -> Vector3<f64> {
        let t_b_w = Isometry3::from_parts(Translation3::from(*p_body_ned_m), *q_frd_to_ned);
        let seen = t_b_w * (camera_to_body * Point3::from(*p_cam_m));
        let reach = t_b_w * (arm_to_body * Point3::new(grasp.x_m, grasp.y_m, 0.0));
        p_body_ned_m + (seen - reach)
    }

    /// The smallest angle between two axes (π-periodic angles), rad in [0, π/2].
    fn axis_angle_between(a_rad: f64, b_rad: f64) -> f64 {
        let d = (a_rad - b_rad).rem_euclid(PI);
        d.min(PI - d)
    }

    fn close(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    /// The SITL D435 (sitl/aerograsp_sitl/assets, FLU "0.14 0 -0.01": 0.14 m ahead, 0.01 m
    /// below, 20° down).
    fn d435() -> CameraMount {
        CameraMount {
            pos_frd_m: Vector3::new(0.14, 0.0, 0.01),
            tilt_down_rad: 20f64.to_radians(),
        }
    }

    fn arm_mount() -> Isometry3<f64> {
        let none = LinkMass {
            mass_kg: 0.0,
            cog_link_m: Vector3::zeros(),
        };
        MassModel {
            base_frd_m: Vector3::new(0.06, 0.0, 0.075),
            l1_m: 0.23,
            l2_m: 0.20,
            link1: none,
            link2: none,
            battery_kg: 0.0,
            vehicle_kg: 1.0,
            reference: PlanarJoints {
                shoulder_rad: 0.0,
                elbow_rad: 0.0,
            },
        }
        .arm_to_body()
    }

    #[test]
    fn the_optical_axis_points_forward_and_down_by_the_tilt() {
        let t = d435().camera_to_body();
        let axis = t.rotation * Vector3::z();
        let s = 20f64.to_radians();
        assert!(
            close(&axis, &Vector3::new(s.cos(), 0.0, s.sin()), 1e-12),
            "{axis}"
        );
        // image right is body right; image down is down and a little backwards
        assert!(close(&(t.rotation * Vector3::x()), &Vector3::y(), 1e-12));
        let down = t.rotation * Vector3::y();
        assert!(
            close(&down, &Vector3::new(-s.sin(), 0.0, s.cos()), 1e-12),
            "{down}"
        );
        // the same axes as the MuJoCo camera's xyaxes="0 -1 0 0.3420 0 0.9397" (FLU, y up)
        assert!((down.x + 0.3420).abs() < 1e-4 && (down.z - 0.9397).abs() < 1e-4);
    }

    /// Hand-computed: a point 1 m along the optical axis of a level vehicle at (1, 2, −1.5) NED
    /// heading east (yaw 90°) is 0.14 + cos 20° ahead (east) and 0.01 + sin 20° below.
    #[test]
    fn a_point_on_the_axis_lands_ahead_and_below_in_the_world() {
        let p = target_ned(
            &Vector3::new(1.0, 2.0, -1.5),
            &level_at(FRAC_PI_2),
            &d435().camera_to_body(),
            &Vector3::new(0.0, 0.0, 1.0),
        );
        let s = 20f64.to_radians();
        let want = Vector3::new(1.0, 2.0 + 0.14 + s.cos(), -1.5 + 0.01 + s.sin());
        assert!(close(&p, &want, 1e-12), "{p} vs {want}");
    }

    /// Hand-computed: an upright axis under a 63° approach is met at 27° (|cos| = sin 63°), so
    /// it is seated 2 sin 63° cm out along link 2; an axis square to the approach (lying across
    /// the arm's plane) is not moved; the heading does not matter.
    #[test]
    fn the_seat_moves_an_oblique_axis_out_along_the_approach() {
        let grasp = ArmPoint::new(0.32, 0.18);
        let alpha = 63f64.to_radians();
        for yaw in [0.0, 1.1, -2.9] {
            let up = seat_point(
                grasp,
                alpha,
                &Vector3::new(0.0, 0.0, -1.0),
                yaw,
                &arm_mount(),
            );
            let out = SEAT_PER_COS_M * alpha.sin();
            let want = ArmPoint::new(0.32 + out * alpha.cos(), 0.18 + out * alpha.sin());
            assert!(up.distance_m(&want) < 1e-12, "{yaw}: {up} vs {want}");
            let across = level_at(yaw) * Vector3::new(0.0, 1.0, 0.0);
            let lying = seat_point(grasp, alpha, &across, yaw, &arm_mount());
            assert!(lying.distance_m(&grasp) < 1e-12, "{yaw}: {lying}");
        }
        // a zero axis (no direction at all) is treated as square: the grasp point itself
        let none = seat_point(grasp, alpha, &Vector3::zeros(), 0.0, &arm_mount());
        assert!(none.distance_m(&grasp) < 1e-12);
    }

    /// The grasp setpoint puts the arm's grasp point on the target: round trip through
    /// `target_in_arm`, and by hand for yaw 0.
    #[test]
    fn holding_at_the_setpoint_puts_the_grasp_point_on_the_target() {
        let grasp = ArmPoint::new(0.32, 0.18);
        let target = Vector3::new(3.0, -1.0, -0.3);
        for yaw in [0.0, 0.7, -2.5, PI] {
            let sp = grasp_setpoint_ned(&target, yaw, &arm_mount(), grasp);
            let (at, off) = target_in_arm(&target, &sp, &level_at(yaw), &arm_mount());
            assert!(
                at.distance_m(&grasp) < 1e-12 && off.abs() < 1e-12,
                "{yaw}: {at:?} {off}"
            );
        }
        // yaw 0: the grasp point is 0.06 + 0.32 ahead and 0.075 + 0.18 below the body
        let sp = grasp_setpoint_ned(&target, 0.0, &arm_mount(), grasp);
        assert!(
            close(&sp, &Vector3::new(3.0 - 0.38, -1.0, -0.3 - 0.255), 1e-12),
            "{sp}"
        );
    }

    #[test]
    fn the_paper_equation_is_the_same_for_a_level_vehicle() {
        let (p_w, p_t, grasp) = (
            Vector3::new(0.5, -0.2, -1.2),
            Vector3::new(0.05, 0.3, 0.9),
            ArmPoint::new(0.32, 0.18),
        );
        let yaw = 0.4;
        let q = level_at(yaw);
        let cam = d435().camera_to_body();
        let paper = paper_grasp_position(&p_w, &q, &cam, &p_t, &arm_mount(), grasp);
        let split = grasp_setpoint_ned(&target_ned(&p_w, &q, &cam, &p_t), yaw, &arm_mount(), grasp);
        assert!(close(&paper, &split, 1e-12), "{paper} vs {split}");
        // tilted (flying towards it): the printed form keeps the tilt in the arm offset; the split
        // form levels it, which is where the vehicle will hold
        let tilted = q * UnitQuaternion::from_euler_angles(0.0, -0.15, 0.0);
        let paper = paper_grasp_position(&p_w, &tilted, &cam, &p_t, &arm_mount(), grasp);
        let split = grasp_setpoint_ned(
            &target_ned(&p_w, &tilted, &cam, &p_t),
            yaw,
            &arm_mount(),
            grasp,
        );
        assert!(
            (paper - split).norm() > 0.02,
            "a 8.6° pitch moves the arm offset by cm"
        );
    }

    /// The wrist's grip line at wrist `w` for link 2 `alpha` below forward, body FRD (the
    /// convention `wrist_for_axis` documents, written out as the SITL model builds it).
    fn grip_line(alpha: f64, w: f64) -> Vector3<f64> {
        let x_a = Vector3::new(alpha.cos(), 0.0, alpha.sin());
        let u0 = Vector3::new(alpha.sin(), 0.0, -alpha.cos());
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(x_a), w) * u0
    }

    #[test]
    fn the_wrist_puts_the_axis_in_the_fingers_plane() {
        let deg = |d: f64| d.to_radians();
        let across = |tilt: f64| Vector3::new(0.0, tilt.sin(), -tilt.cos());
        // a level link: the wrist is the tilt across the view, ±
        assert!(
            wrist_for_axis(&across(0.0), 0.0, 0.0).abs() < 1e-12,
            "upright"
        );
        assert!((wrist_for_axis(&across(deg(45.0)), 0.0, 0.0) - deg(45.0)).abs() < 1e-12);
        assert!((wrist_for_axis(&across(deg(-30.0)), 0.0, 0.0) + deg(30.0)).abs() < 1e-12);
        // upright is wrist 0 for any approach
        assert!(wrist_for_axis(&across(0.0), 0.3, deg(65.0)).abs() < 1e-12);
        // hand-computed: 45° across, link 2 65° down: tan w = sin 45° / (cos 45° cos 65°)
        let w = wrist_for_axis(&across(deg(45.0)), 0.0, deg(65.0));
        assert!(
            (w - (1.0 / deg(65.0).cos()).atan()).abs() < 1e-12,
            "{}",
            w.to_degrees()
        );
        assert!((w.to_degrees() - 67.09).abs() < 0.01);
        // for any axis and approach, the grip line at that wrist is the axis seen along x_a
        for (axis, alpha, yaw) in [
            (Vector3::new(0.3, 0.5, -0.8), deg(65.0), 0.0),
            (Vector3::new(-0.6, 0.2, -0.3), deg(40.0), 1.1),
            (Vector3::new(0.1, -0.9, -0.2), deg(80.0), -2.0),
        ] {
            let w = wrist_for_axis(&axis, yaw, alpha);
            assert!((-FRAC_PI_2..FRAC_PI_2).contains(&w));
            let d = (level_at(yaw).inverse() * axis).normalize();
            let x_a = Vector3::new(alpha.cos(), 0.0, alpha.sin());
            let seen = (d - x_a * d.dot(&x_a)).normalize();
            let g = grip_line(alpha, w);
            assert!(
                seen.cross(&g).norm() < 1e-9,
                "{axis} {alpha} {yaw}: {seen} vs {g}"
            );
        }
    }

    /// The image angle of a world axis through a camera-frame point, as the detector labels it.
    fn theta_of(p_cam: &Vector3<f64>, axis_cam: &Vector3<f64>) -> f64 {
        let (a, b) = (p_cam - axis_cam * 0.05, p_cam + axis_cam * 0.05);
        let (du, dv) = (b.x / b.z - a.x / a.z, b.y / b.z - a.y / a.z);
        dv.atan2(du).rem_euclid(PI)
    }

    #[test]
    fn the_box_angle_gives_the_axis_across_the_line_of_sight() {
        let deg = |d: f64| d.to_radians();
        let yaw = 0.6;
        let q_cam = level_at(yaw) * d435().camera_to_body().rotation;
        for (tilt_deg, p_cam) in [
            (0.0, Vector3::new(0.0, 0.0, 0.9)),
            (45.0, Vector3::new(0.0, 0.05, 0.7)),
            (-60.0, Vector3::new(0.2, -0.1, 1.2)),
        ] {
            // tilted sideways in the vertical plane across the horizontal line of sight
            let los = q_cam * p_cam;
            let h = Vector3::new(los.x, los.y, 0.0).normalize();
            let side = Vector3::z().cross(&h);
            let t: f64 = deg(tilt_deg);
            let truth = Vector3::new(0.0, 0.0, -t.cos()) + side * t.sin();
            let theta = theta_of(&p_cam, &(q_cam.inverse() * truth));
            let got = axis_from_theta(&p_cam, theta, &q_cam).unwrap();
            assert!(got.z <= 0.0);
            assert!(
                got.cross(&truth).norm() < 1e-9,
                "{tilt_deg}: {got} vs {truth}"
            );
        }
        // a camera looking straight down has no vertical plane to pick
        let straight_down = UnitQuaternion::rotation_between(
            &(d435().camera_to_body().rotation * Vector3::z()),
            &Vector3::z(),
        )
        .unwrap()
            * d435().camera_to_body().rotation;
        assert_eq!(
            axis_from_theta(&Vector3::new(0.0, 0.0, 1.0), 0.3, &straight_down),
            None
        );
    }

    #[test]
    fn axis_angles_wrap_at_pi() {
        assert!((axis_angle_between(0.05, PI - 0.05) - 0.1).abs() < 1e-12);
        assert!((axis_angle_between(1.0, 1.0 + PI) - 0.0).abs() < 1e-12);
        assert!((axis_angle_between(0.0, FRAC_PI_2) - FRAC_PI_2).abs() < 1e-12);
    }
}
