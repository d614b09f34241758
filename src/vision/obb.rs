//! Oriented boxes in image pixels: the one box type that decoding, IoU, NMS, drawing and
//! localization share.
//!
//! Convention (docs/CONTRACTS.md): `w` is the long side, `theta_rad` is the angle of the long side
//! from the image +x axis towards +y (image y points down), in [0, π). The same rectangle can be
//! written (w, h, θ), (h, w, θ + π/2) or (w, h, θ + π); [`Obb::normalized`] picks the one above so
//! that parameters can be compared. IoU does not care, comparisons of θ do.

use std::f64::consts::{FRAC_PI_2, PI};

/// An oriented rectangle in pixels of the image it was found in.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Obb {
    pub cx: f64,
    pub cy: f64,
    pub w: f64,
    pub h: f64,
    pub theta_rad: f64,
}

/// Wraps an angle into [0, π). A result that rounds to π (a tiny negative input) becomes 0.
pub fn wrap_pi(theta_rad: f64) -> f64 {
    let t = theta_rad.rem_euclid(PI);
    if t >= PI {
        0.0
    } else {
        t
    }
}

/// The smallest difference between two line directions (angles modulo π), in [0, π/2].
pub fn angle_diff_mod_pi(a_rad: f64, b_rad: f64) -> f64 {
    let d = (a_rad - b_rad).rem_euclid(PI);
    d.min(PI - d).max(0.0)
}

impl Obb {
    pub fn new(cx: f64, cy: f64, w: f64, h: f64, theta_rad: f64) -> Self {
        Self {
            cx,
            cy,
            w,
            h,
            theta_rad,
        }
    }

    /// The same rectangle with `w ≥ h ≥ 0` and θ in [0, π).
    pub fn normalized(self) -> Self {
        let (w, h) = (self.w.abs(), self.h.abs());
        let (w, h, theta) = if h > w {
            (h, w, self.theta_rad + FRAC_PI_2)
        } else {
            (w, h, self.theta_rad)
        };
        Self {
            cx: self.cx,
            cy: self.cy,
            w,
            h,
            theta_rad: wrap_pi(theta),
        }
    }

    pub fn area(&self) -> f64 {
        (self.w * self.h).abs()
    }

    /// True when every parameter is a finite number.
    pub fn is_finite(&self) -> bool {
        [self.cx, self.cy, self.w, self.h, self.theta_rad]
            .iter()
            .all(|v| v.is_finite())
    }

    /// The four corners, in order around the box, positively oriented (counter-clockwise with y
    /// up, i.e. clockwise as drawn on a y-down image): c + (±w/2)·u + (±h/2)·v with u along the
    /// long side and v = u rotated by +90°.
    pub fn corners(&self) -> [(f64, f64); 4] {
        self.corners_about(0.0, 0.0)
    }

    /// Whether all four corners lie at least `margin_px` inside a `width`×`height` image: a box
    /// the border cuts is the visible part of the object, its centre and angle not the object's.
    pub fn clear_of_border(&self, width: u32, height: u32, margin_px: f64) -> bool {
        let (w, h) = (f64::from(width), f64::from(height));
        self.is_finite()
            && self.corners().iter().all(|&(x, y)| {
                x >= margin_px && y >= margin_px && x <= w - margin_px && y <= h - margin_px
            })
    }

    /// The corners relative to the point (ox, oy): used by the IoU to keep the arithmetic near 0
    /// for boxes far from the image origin.
    pub fn corners_about(&self, ox: f64, oy: f64) -> [(f64, f64); 4] {
        let (s, c) = self.theta_rad.sin_cos();
        let (hw, hh) = (self.w.abs() / 2.0, self.h.abs() / 2.0);
        let (ux, uy) = (c * hw, s * hw);
        let (vx, vy) = (-s * hh, c * hh);
        let (x, y) = (self.cx - ox, self.cy - oy);
        [
            (x + ux + vx, y + uy + vy),
            (x - ux + vx, y - uy + vy),
            (x - ux - vx, y - uy - vy),
            (x + ux - vx, y + uy - vy),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn normalization_swaps_short_long_and_wraps() {
        let b = Obb::new(10.0, 20.0, 4.0, 8.0, 0.3).normalized();
        assert!(close(b.w, 8.0) && close(b.h, 4.0));
        assert!(close(b.theta_rad, 0.3 + FRAC_PI_2));
        let b = Obb::new(0.0, 0.0, 8.0, 4.0, -0.1).normalized();
        assert!(close(b.theta_rad, PI - 0.1));
        let b = Obb::new(0.0, 0.0, 8.0, 4.0, 3.0 * PI + 0.2).normalized();
        assert!(close(b.theta_rad, 0.2));
        let b = Obb::new(0.0, 0.0, 2.0, 6.0, FRAC_PI_2).normalized();
        assert!(
            close(b.theta_rad, 0.0),
            "θ+π/2 = π must wrap to 0, got {}",
            b.theta_rad
        );
        assert!(wrap_pi(-1e-18) < PI);
    }

    #[test]
    fn a_box_the_border_cuts_is_not_clear_of_it() {
        // 40 × 10 at 30°: its corners reach 19.8 px out in x and 14.3 px in y from the centre
        let inside = Obb::new(100.0, 50.0, 40.0, 10.0, 30f64.to_radians());
        assert!(inside.clear_of_border(424, 240, 3.0));
        for (cx, cy) in [(22.0, 50.0), (402.0, 50.0), (100.0, 17.0), (100.0, 223.0)] {
            let cut = Obb { cx, cy, ..inside };
            assert!(!cut.clear_of_border(424, 240, 3.0), "({cx}, {cy})");
        }
        let nan = Obb {
            cx: f64::NAN,
            ..inside
        };
        assert!(!nan.clear_of_border(424, 240, 3.0));
    }

    #[test]
    fn corners_follow_the_long_side_and_y_down() {
        // θ = 90°: the long side points along +y (down the image).
        let c = Obb::new(5.0, 5.0, 10.0, 2.0, FRAC_PI_2).corners();
        let ys: Vec<f64> = c.iter().map(|p| p.1).collect();
        let xs: Vec<f64> = c.iter().map(|p| p.0).collect();
        assert!(close(ys.iter().cloned().fold(f64::MIN, f64::max), 10.0));
        assert!(close(ys.iter().cloned().fold(f64::MAX, f64::min), 0.0));
        assert!(close(xs.iter().cloned().fold(f64::MIN, f64::max), 6.0));
        // Positive orientation: the shoelace sum is +w·h.
        let mut a2 = 0.0;
        for i in 0..4 {
            let (p, q) = (c[i], c[(i + 1) % 4]);
            a2 += p.0 * q.1 - q.0 * p.1;
        }
        assert!(close(a2 / 2.0, 20.0));
    }

    #[test]
    fn angle_difference_is_modulo_pi() {
        let one = 1f64.to_radians();
        assert!(close(
            angle_diff_mod_pi(one, 179f64.to_radians()),
            2.0 * one
        ));
        assert!(close(angle_diff_mod_pi(0.0, FRAC_PI_2), FRAC_PI_2));
        assert!(close(angle_diff_mod_pi(0.1, 0.1 + PI), 0.0));
    }
}
