//! Joint angles ↔ LX-15D position units, and the wrist angle for a target's θ.
//!
//! An LX-15D turns over 240° in 0..=1000 units (0.24°/unit, 500 = centre; devices.md §1). Each
//! joint is mounted with its own zero and sense, so
//! `q_rad = zero_rad + direction * (units - 500) * 0.24°` (the calibration `aerograsp servo
//! offset` refines). A command outside 0..=1000 is an error here, never a clamp: the servo would
//! silently stop short.
//!
//! The wrist: the gripper's two fingers close across the jaw, so a target at θ and at θ + π is the
//! same grasp. Of the two, the one nearer the wrist's current angle that lies within its limits
//! is taken (less travel, and never a turn through a limit).

use std::f64::consts::PI;

/// 0.24° in radians: one LX position unit.
pub const RAD_PER_UNIT: f64 = 0.24 * PI / 180.0;
pub const CENTRE_UNITS: i32 = 500;
pub const MAX_UNITS: i32 = 1000;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointServo {
    pub id: u8,
    /// The joint angle at 500 units.
    pub zero_rad: f64,
    /// +1 or −1: the sense of the servo against the joint's.
    pub direction: f64,
    pub limits_rad: (f64, f64),
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServoMapError {
    #[error(
        "arm: servo {id}: {angle_deg:.1}° is outside the joint's limits {lo_deg:.1}..{hi_deg:.1}°"
    )]
    OutsideLimits {
        id: u8,
        angle_deg: f64,
        lo_deg: f64,
        hi_deg: f64,
    },
    #[error("arm: servo {id}: {angle_deg:.1}° needs {units} units, outside the servo's 0..=1000")]
    OutsideServoRange { id: u8, angle_deg: f64, units: i32 },
    #[error("arm: servo {id}: angle is not finite")]
    NotFinite { id: u8 },
}

impl JointServo {
    pub fn angle_rad(&self, units: i32) -> f64 {
        self.zero_rad + self.direction * f64::from(units - CENTRE_UNITS) * RAD_PER_UNIT
    }

    /// The units for `q_rad`, checked against the joint limits and the servo range.
    pub fn units(&self, q_rad: f64) -> Result<u16, ServoMapError> {
        if !q_rad.is_finite() {
            return Err(ServoMapError::NotFinite { id: self.id });
        }
        let (lo, hi) = self.limits_rad;
        // Limits are checked with a tenth of a unit of slack, so a planned point at a limit
        // (or a round trip through units) is not refused for a rounding error.
        let slack = RAD_PER_UNIT * 0.1;
        if q_rad < lo - slack || q_rad > hi + slack {
            return Err(ServoMapError::OutsideLimits {
                id: self.id,
                angle_deg: q_rad.to_degrees(),
                lo_deg: lo.to_degrees(),
                hi_deg: hi.to_degrees(),
            });
        }
        let units = CENTRE_UNITS
            + ((q_rad - self.zero_rad) / (self.direction * RAD_PER_UNIT)).round() as i32;
        if !(0..=MAX_UNITS).contains(&units) {
            return Err(ServoMapError::OutsideServoRange {
                id: self.id,
                angle_deg: q_rad.to_degrees(),
                units,
            });
        }
        Ok(units as u16)
    }
}

/// The wrist angle (rad) for a target rotated by `theta_rad` (the detector's θ, in the wrist's
/// sense): θ or θ + π (mod 2π), whichever is within `limits_rad` and nearer `current_rad`.
/// `None` when neither is within the limits.
pub fn wrist_for_target(theta_rad: f64, current_rad: f64, limits_rad: (f64, f64)) -> Option<f64> {
    if !theta_rad.is_finite() {
        return None;
    }
    let (lo, hi) = limits_rad;
    let mut best: Option<f64> = None;
    // the candidates: θ + kπ for every k that can land within the limits
    let k_lo = ((lo - theta_rad) / PI).floor() as i64 - 1;
    let k_hi = ((hi - theta_rad) / PI).ceil() as i64 + 1;
    for k in k_lo..=k_hi {
        let c = theta_rad + k as f64 * PI;
        if c < lo || c > hi {
            continue;
        }
        let nearer = best.is_none_or(|b| (c - current_rad).abs() < (b - current_rad).abs());
        if nearer {
            best = Some(c);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shoulder() -> JointServo {
        JointServo {
            id: 1,
            zero_rad: 0.85,
            direction: 1.0,
            limits_rad: (-0.6, 2.3),
        }
    }

    #[test]
    fn units_and_angles_round_trip() {
        let s = shoulder();
        assert_eq!(s.units(0.85).unwrap(), 500);
        for u in [157, 300, 500, 777, 845] {
            assert_eq!(s.units(s.angle_rad(u)).unwrap() as i32, u);
        }
        // 120° from the centre is the servo's end
        let reversed = JointServo {
            direction: -1.0,
            limits_rad: (-3.0, 3.0),
            ..s
        };
        assert_eq!(reversed.units(0.85 - 100.0 * RAD_PER_UNIT).unwrap(), 600);
    }

    #[test]
    fn outside_limits_or_range_is_an_error() {
        let s = shoulder();
        assert!(matches!(
            s.units(2.4),
            Err(ServoMapError::OutsideLimits { id: 1, .. })
        ));
        assert!(matches!(
            s.units(f64::NAN),
            Err(ServoMapError::NotFinite { id: 1 })
        ));
        let wide = JointServo {
            limits_rad: (-10.0, 10.0),
            ..s
        };
        let e = wide.units(0.85 + 2.2).unwrap_err();
        assert!(
            matches!(e, ServoMapError::OutsideServoRange { units, .. } if units > 1000),
            "{e}"
        );
    }

    #[test]
    fn wrist_takes_the_nearer_of_theta_and_theta_plus_pi() {
        let lim = (-1.6, 1.6);
        let d = |x: f64| x.to_radians();
        // 30° target, wrist at 0: 30°
        assert!((wrist_for_target(d(30.0), 0.0, lim).unwrap() - d(30.0)).abs() < 1e-12);
        // 150° is out of the ±91.7° range, −30° is the same grasp
        assert!((wrist_for_target(d(150.0), 0.0, lim).unwrap() - d(-30.0)).abs() < 1e-12);
        // 80° with the wrist at −80°: −100° is out of range, so 80°
        assert!((wrist_for_target(d(80.0), d(-80.0), lim).unwrap() - d(80.0)).abs() < 1e-12);
        // with a wider wrist both are in range: the nearer one wins
        let wide = (-2.0, 2.0);
        assert!((wrist_for_target(d(80.0), d(-80.0), wide).unwrap() - d(-100.0)).abs() < 1e-12);
        // θ given as 200° (mod 2π) works too
        assert!((wrist_for_target(d(200.0), 0.0, lim).unwrap() - d(20.0)).abs() < 1e-9);
        assert_eq!(wrist_for_target(f64::NAN, 0.0, lim), None);
        // a wrist that turns less than 180° cannot reach every θ
        assert_eq!(wrist_for_target(d(90.0), 0.0, (d(-10.0), d(10.0))), None);
    }
}
