//! The one place where frames are converted: world ENU ↔ NED and body FLU ↔ FRD, for positions,
//! velocities and attitude quaternions. PX4 speaks NED/FRD; the paper, ROS and the VIO speak
//! ENU/FLU. Everything that crosses that seam in Rust goes through here, so a sign error can only
//! live (and be tested) in one file.
//!
//! Both changes of basis are proper rotations (det +1), so they compose cleanly with quaternions:
//! ENU→NED swaps x/y and flips z (180° about the (1,1,0)/√2 axis), FLU→FRD flips y and z (180°
//! about x). Each is its own inverse.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The rotation taking ENU coordinates to NED coordinates (also NED → ENU: it is an involution).
pub fn rot_enu_to_ned() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 1.0, 0.0, //
        1.0, 0.0, 0.0, //
        0.0, 0.0, -1.0,
    ))
}

/// The rotation taking FLU body coordinates to FRD body coordinates (and back).
pub fn rot_flu_to_frd() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0, //
        0.0, 0.0, -1.0,
    ))
}

/// A world vector (position or velocity) from ENU to NED: (e, n, u) → (n, e, −u).
pub fn enu_to_ned(v_enu: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v_enu.y, v_enu.x, -v_enu.z)
}

/// A world vector from NED to ENU (the same swap).
pub fn ned_to_enu(v_ned: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v_ned.y, v_ned.x, -v_ned.z)
}

/// A body vector from FLU to FRD: (f, l, u) → (f, −l, −u).
pub fn flu_to_frd(v_flu: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v_flu.x, -v_flu.y, -v_flu.z)
}

/// A body vector from FRD to FLU (the same flip).
pub fn frd_to_flu(v_frd: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v_frd.x, -v_frd.y, -v_frd.z)
}

/// The attitude as ROS writes it (body FLU → world ENU) to PX4's (body FRD → world NED):
/// q_frd_to_ned = R_enu→ned · q_flu_to_enu · R_frd→flu.
pub fn q_flu_to_enu_to_q_frd_to_ned(q_flu_to_enu: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r_enu_to_ned = UnitQuaternion::from_rotation_matrix(&rot_enu_to_ned());
    let r_frd_to_flu = UnitQuaternion::from_rotation_matrix(&rot_flu_to_frd());
    r_enu_to_ned * q_flu_to_enu * r_frd_to_flu
}

/// The inverse of [`q_flu_to_enu_to_q_frd_to_ned`].
pub fn q_frd_to_ned_to_q_flu_to_enu(q_frd_to_ned: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r_ned_to_enu = UnitQuaternion::from_rotation_matrix(&rot_enu_to_ned());
    let r_flu_to_frd = UnitQuaternion::from_rotation_matrix(&rot_flu_to_frd());
    r_ned_to_enu * q_frd_to_ned * r_flu_to_frd
}

/// A pose (body FLU in world ENU, as ROS and the VIO give it) as PX4's (body FRD in world NED).
pub fn pose_enu_flu_to_ned_frd(pose: &Isometry3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(enu_to_ned(&pose.translation.vector)),
        q_flu_to_enu_to_q_frd_to_ned(&pose.rotation),
    )
}

/// The inverse of [`pose_enu_flu_to_ned_frd`].
pub fn pose_ned_frd_to_enu_flu(pose: &Isometry3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(ned_to_enu(&pose.translation.vector)),
        q_frd_to_ned_to_q_flu_to_enu(&pose.rotation),
    )
}

/// MAVLink order (w, x, y, z) → nalgebra, normalised. `None` for a zero, NaN or infinite quaternion
/// (wire data: never trusted to be unit length).
pub fn quat_from_wxyz(q: [f32; 4]) -> Option<UnitQuaternion<f64>> {
    let v = nalgebra::Quaternion::new(q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64);
    let n = v.norm();
    if !n.is_finite() || n < 1e-6 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(v))
}

/// nalgebra → MAVLink order (w, x, y, z).
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f32; 4] {
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

/// Yaw of a body-FRD → NED attitude (rotation about down, from north towards east), rad.
pub fn yaw_ned_rad(q_frd_to_ned: &UnitQuaternion<f64>) -> f64 {
    q_frd_to_ned.euler_angles().2
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn close(a: &Vector3<f64>, b: &Vector3<f64>) -> bool {
        (a - b).norm() < 1e-9
    }

    #[test]
    fn known_world_vectors() {
        assert_eq!(
            enu_to_ned(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(2.0, 1.0, -3.0)
        );
        // East in ENU is +y in NED.
        assert_eq!(enu_to_ned(&Vector3::x()), Vector3::y());
        assert_eq!(
            ned_to_enu(&Vector3::new(2.0, 1.0, -3.0)),
            Vector3::new(1.0, 2.0, 3.0)
        );
    }

    #[test]
    fn known_body_vectors() {
        assert_eq!(
            flu_to_frd(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(1.0, -2.0, -3.0)
        );
        assert_eq!(
            frd_to_flu(&Vector3::new(1.0, -2.0, -3.0)),
            Vector3::new(1.0, 2.0, 3.0)
        );
    }

    #[test]
    fn rotations_are_proper_and_match_vector_functions() {
        assert!((rot_enu_to_ned().matrix().determinant() - 1.0).abs() < 1e-12);
        assert!((rot_flu_to_frd().matrix().determinant() - 1.0).abs() < 1e-12);
        let v = Vector3::new(0.3, -1.2, 4.5);
        assert!(close(&(rot_enu_to_ned() * v), &enu_to_ned(&v)));
        assert!(close(&(rot_flu_to_frd() * v), &flu_to_frd(&v)));
    }

    #[test]
    fn round_trips() {
        let v = Vector3::new(0.3, -1.2, 4.5);
        assert!(close(&ned_to_enu(&enu_to_ned(&v)), &v));
        assert!(close(&frd_to_flu(&flu_to_frd(&v)), &v));
        let q = UnitQuaternion::from_euler_angles(0.1, -0.4, 2.0);
        let back = q_frd_to_ned_to_q_flu_to_enu(&q_flu_to_enu_to_q_frd_to_ned(&q));
        assert!(back.angle_to(&q) < 1e-9);
    }

    #[test]
    fn identity_enu_attitude_faces_east_in_ned() {
        // A ROS body at identity points its nose (+x FLU) east: in NED that is yaw +90°, level.
        let q = q_flu_to_enu_to_q_frd_to_ned(&UnitQuaternion::identity());
        let (roll, pitch, yaw) = q.euler_angles();
        assert!(
            roll.abs() < 1e-9 && pitch.abs() < 1e-9,
            "roll {roll} pitch {pitch}"
        );
        assert!((yaw - FRAC_PI_2).abs() < 1e-9, "yaw {yaw}");
    }

    #[test]
    fn nose_north_in_enu_is_yaw_zero_in_ned() {
        // ENU yaw +90° (nose to north) is NED yaw 0.
        let q_enu = UnitQuaternion::from_euler_angles(0.0, 0.0, FRAC_PI_2);
        let q = q_flu_to_enu_to_q_frd_to_ned(&q_enu);
        assert!(yaw_ned_rad(&q).abs() < 1e-9);
    }

    #[test]
    fn attitude_maps_body_vectors_consistently() {
        // Rotating a body vector in FLU/ENU then converting equals converting then rotating in FRD/NED.
        let q_enu = UnitQuaternion::from_euler_angles(0.2, 0.3, -1.1);
        let q_ned = q_flu_to_enu_to_q_frd_to_ned(&q_enu);
        let b_flu = Vector3::new(1.0, 2.0, -0.5);
        let via_enu = enu_to_ned(&(q_enu * b_flu));
        let via_ned = q_ned * flu_to_frd(&b_flu);
        assert!(close(&via_enu, &via_ned));
    }

    #[test]
    fn wire_quaternions_are_checked() {
        assert!(quat_from_wxyz([0.0; 4]).is_none());
        assert!(quat_from_wxyz([f32::NAN, 0.0, 0.0, 0.0]).is_none());
        let q = quat_from_wxyz([2.0, 0.0, 0.0, 0.0]).unwrap();
        assert!(q.angle() < 1e-12);
        let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let back = quat_from_wxyz(quat_to_wxyz(&q)).unwrap();
        assert!(back.angle_to(&q) < 1e-6);
    }

    #[test]
    fn poses_convert_points_consistently() {
        let pose_enu = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.8),
        );
        let pose_ned = pose_enu_flu_to_ned_frd(&pose_enu);
        assert!(close(
            &pose_ned.translation.vector,
            &Vector3::new(2.0, 1.0, -3.0)
        ));
        // A point on the body (e.g. the gripper, given in FLU) lands on the same world point.
        let b_flu = Vector3::new(0.3, -0.1, -0.2);
        let w_enu = pose_enu.transform_point(&b_flu.into()).coords;
        let w_ned = pose_ned.transform_point(&flu_to_frd(&b_flu).into()).coords;
        assert!(close(&enu_to_ned(&w_enu), &w_ned));
        let back = pose_ned_frd_to_enu_flu(&pose_ned);
        assert!(close(
            &back.translation.vector,
            &pose_enu.translation.vector
        ));
        assert!(back.rotation.angle_to(&pose_enu.rotation) < 1e-9);
    }
}
