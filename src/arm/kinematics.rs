//! Forward and inverse kinematics of the paper's planar 2-link arm (seed: Robotic Arm Motion
//! Planning), in the arm frame 0: origin on the shoulder axis, `x` forward and `y` down (body FRD
//! x and z), so a positive joint angle turns a link from forward towards down. The wrist (θ3)
//! turns the gripper about the last link and does not move the grasp point, so the workspace is
//! the 2-link one.
//!
//! The IK takes the paper's downward-elbow branch, θ2 ∈ [0, π]. The paper prints
//! θ1 = arctan(x²/y²) − arccos(…): that is a typo (it is not even the right quadrant); the
//! geometry gives θ1 = atan2(y, x) − atan2(L2 sin θ2, L1 + L2 cos θ2), which equals
//! atan2(y, x) − arccos((x² + y² + L1² − L2²) / (2 L1 r)) on that branch.

use std::fmt;

/// A point in the arm frame (m): `x_m` forward, `y_m` down from the shoulder axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmPoint {
    pub x_m: f64,
    pub y_m: f64,
}

impl ArmPoint {
    pub const fn new(x_m: f64, y_m: f64) -> Self {
        ArmPoint { x_m, y_m }
    }

    pub fn distance_m(&self, other: &ArmPoint) -> f64 {
        (self.x_m - other.x_m).hypot(self.y_m - other.y_m)
    }
}

impl fmt::Display for ArmPoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({:.3}, {:.3}) m", self.x_m, self.y_m)
    }
}

/// Shoulder and elbow angles (rad) in the paper's convention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarJoints {
    pub shoulder_rad: f64,
    pub elbow_rad: f64,
}

/// Link lengths (m) and the joint limits (rad, inclusive) the IK must respect.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmGeometry {
    pub l1_m: f64,
    pub l2_m: f64,
    pub shoulder_limits_rad: (f64, f64),
    pub elbow_limits_rad: (f64, f64),
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("arm: {point} is not a finite point")]
    NotFinite { point: ArmPoint },
    #[error(
        "arm: {point} is out of reach: {r_m:.3} m from the shoulder, reach is {min_m:.3}..{max_m:.3} m"
    )]
    OutOfReach {
        point: ArmPoint,
        r_m: f64,
        min_m: f64,
        max_m: f64,
    },
    #[error("arm: {point} needs the {joint} at {angle_deg:.1}°, outside its limits {lo_deg:.1}..{hi_deg:.1}°")]
    JointLimit {
        point: ArmPoint,
        joint: &'static str,
        angle_deg: f64,
        lo_deg: f64,
        hi_deg: f64,
    },
}

impl ArmGeometry {
    /// The grasp point of the joints (the paper's forward kinematics).
    pub fn forward(&self, q: PlanarJoints) -> ArmPoint {
        let a12 = q.shoulder_rad + q.elbow_rad;
        ArmPoint {
            x_m: self.l1_m * q.shoulder_rad.cos() + self.l2_m * a12.cos(),
            y_m: self.l1_m * q.shoulder_rad.sin() + self.l2_m * a12.sin(),
        }
    }

    /// Where the elbow is (m, arm frame): link 1's end.
    pub fn elbow_point(&self, q: PlanarJoints) -> ArmPoint {
        ArmPoint {
            x_m: self.l1_m * q.shoulder_rad.cos(),
            y_m: self.l1_m * q.shoulder_rad.sin(),
        }
    }

    /// The downward-elbow joints that put the grasp point at `p`, or why none do. Nothing is
    /// clamped: a point the arm cannot reach exactly is an error, so nothing moves towards it.
    pub fn inverse(&self, p: ArmPoint) -> Result<PlanarJoints, IkError> {
        if !(p.x_m.is_finite() && p.y_m.is_finite()) {
            return Err(IkError::NotFinite { point: p });
        }
        let (l1, l2) = (self.l1_m, self.l2_m);
        let r = p.x_m.hypot(p.y_m);
        let (min_m, max_m) = ((l1 - l2).abs(), l1 + l2);
        // A hair of slack so the workspace boundary (and FK round trips onto it) stays reachable.
        const SLACK_M: f64 = 1e-9;
        if r > max_m + SLACK_M || r < min_m - SLACK_M || r == 0.0 {
            return Err(IkError::OutOfReach {
                point: p,
                r_m: r,
                min_m,
                max_m,
            });
        }
        let c2 = ((r * r - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
        let elbow_rad = c2.acos();
        let raw = p.y_m.atan2(p.x_m) - (l2 * elbow_rad.sin()).atan2(l1 + l2 * elbow_rad.cos());
        // the difference of two atan2s spans (-2π, 2π): the same direction, within (-π, π]
        let shoulder_rad =
            (raw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        let q = PlanarJoints {
            shoulder_rad,
            elbow_rad,
        };
        check_limit(p, "shoulder", shoulder_rad, self.shoulder_limits_rad)?;
        check_limit(p, "elbow", elbow_rad, self.elbow_limits_rad)?;
        Ok(q)
    }
}

fn check_limit(
    p: ArmPoint,
    joint: &'static str,
    q: f64,
    (lo, hi): (f64, f64),
) -> Result<(), IkError> {
    // rounding slack: a point made by FK at a limit must solve back to it
    const SLACK_RAD: f64 = 1e-9;
    if q < lo - SLACK_RAD || q > hi + SLACK_RAD {
        return Err(IkError::JointLimit {
            point: p,
            joint,
            angle_deg: q.to_degrees(),
            lo_deg: lo.to_degrees(),
            hi_deg: hi.to_degrees(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> ArmGeometry {
        crate::arm::settings::default_model().geometry
    }

    #[test]
    fn forward_of_known_poses() {
        let g = geometry();
        let straight = g.forward(PlanarJoints {
            shoulder_rad: 0.0,
            elbow_rad: 0.0,
        });
        assert!((straight.x_m - 0.43).abs() < 1e-12 && straight.y_m.abs() < 1e-12);
        let down = g.forward(PlanarJoints {
            shoulder_rad: std::f64::consts::FRAC_PI_2,
            elbow_rad: 0.0,
        });
        assert!(
            down.x_m.abs() < 1e-12 && (down.y_m - 0.43).abs() < 1e-12,
            "{down}"
        );
        // elbow at 90°: link 2 points down from a forward link 1
        let l = g.forward(PlanarJoints {
            shoulder_rad: 0.0,
            elbow_rad: std::f64::consts::FRAC_PI_2,
        });
        assert!(
            (l.x_m - 0.23).abs() < 1e-12 && (l.y_m - 0.20).abs() < 1e-12,
            "{l}"
        );
    }

    #[test]
    fn inverse_round_trips_over_the_workspace() {
        let g = geometry();
        let mut n = 0;
        for i in 0..=40 {
            for j in 1..=40 {
                let q = PlanarJoints {
                    shoulder_rad: -0.6 + 2.9 * i as f64 / 40.0,
                    elbow_rad: 2.9 * j as f64 / 40.0,
                };
                let p = g.forward(q);
                let back = g.inverse(p).unwrap_or_else(|e| panic!("{q:?}: {e}"));
                assert!(
                    (back.shoulder_rad - q.shoulder_rad).abs() < 1e-9,
                    "{q:?} -> {back:?}"
                );
                assert!(
                    (back.elbow_rad - q.elbow_rad).abs() < 1e-9,
                    "{q:?} -> {back:?}"
                );
                n += 1;
            }
        }
        assert_eq!(n, 41 * 40);
    }

    #[test]
    fn inverse_takes_the_downward_elbow_branch() {
        let g = geometry();
        let q = g.inverse(ArmPoint::new(0.32, 0.18)).unwrap();
        assert!(q.elbow_rad > 0.0);
        // the same point on the other branch would have the elbow below the line to the wrist
        let e = g.elbow_point(q);
        let slope = 0.18 / 0.32;
        assert!(
            e.y_m < slope * e.x_m,
            "elbow {e} is above the shoulder-wrist line"
        );
    }

    #[test]
    fn the_papers_printed_formula_is_not_what_is_solved() {
        // arctan(x²/y²) differs from atan2(y, x) for any point off the diagonal.
        let (x, y) = (0.32_f64, 0.18_f64);
        assert!(((x * x / (y * y)).atan() - y.atan2(x)).abs() > 0.3);
    }

    #[test]
    fn unreachable_points_are_errors() {
        let g = geometry();
        assert!(matches!(
            g.inverse(ArmPoint::new(0.5, 0.0)),
            Err(IkError::OutOfReach { .. })
        ));
        assert!(matches!(
            g.inverse(ArmPoint::new(0.01, 0.0)),
            Err(IkError::OutOfReach { .. })
        ));
        assert!(matches!(
            g.inverse(ArmPoint::new(0.0, 0.0)),
            Err(IkError::OutOfReach { .. })
        ));
        assert!(matches!(
            g.inverse(ArmPoint::new(f64::NAN, 0.1)),
            Err(IkError::NotFinite { .. })
        ));
        // reachable by length, but only with the shoulder far above forward
        let e = g.inverse(ArmPoint::new(0.05, -0.35)).unwrap_err();
        assert!(
            matches!(
                e,
                IkError::JointLimit {
                    joint: "shoulder",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("shoulder"), "{e}");
    }
}
