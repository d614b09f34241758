//! Overlap of two oriented boxes: the exact polygon IoU and the paper's cheap approximation IoU*.
//!
//! Exact: clip one rectangle by the other (Sutherland–Hodgman; both are convex, so the result is
//! their intersection polygon) and take its shoelace area, in f64, with both boxes expressed about
//! the midpoint of their centres so that boxes far from the image origin lose no precision. Points
//! within a tolerance scaled to the boxes' size count as inside, so shared and collinear edges
//! (the classic failure: identical boxes giving 1/3, touching boxes giving >0) come out right.
//! Zero-size or non-finite boxes give 0, never NaN.
//!
//! Approximate (the paper's IoU*): `IoU_hbb · |1 − Δθ/π|`. Our reading, documented because the
//! paper leaves it open: IoU_hbb is the IoU of the two boxes taken as axis-aligned rectangles with
//! the same (cx, cy, w, h) after normalization (w = long side), i.e. as if both were unrotated;
//! Δθ is the difference of the two long-side directions modulo π, folded into [0, π/2], so that
//! 1° and 179° are 2° apart and the factor stays in [0.5, 1]. Without the fold (reference
//! oriented-detection.md §3) the factor breaks at the 0/π seam or exceeds 1.

use std::f64::consts::PI;

use super::obb::{angle_diff_mod_pi, Obb};

/// Which overlap the NMS uses (config / `--iou`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum IouKind {
    /// The paper's IoU* (axis-aligned IoU times the angle factor): cheap.
    Approx,
    /// Polygon intersection over union: exact.
    #[default]
    Exact,
}

impl IouKind {
    pub fn iou(self, a: &Obb, b: &Obb) -> f64 {
        match self {
            IouKind::Approx => rotated_iou_approx(a, b),
            IouKind::Exact => rotated_iou_exact(a, b),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            IouKind::Approx => "approx",
            IouKind::Exact => "exact",
        }
    }
}

/// Up to 4 + 4 vertices survive clipping a quadrilateral by four half-planes.
const MAX_VERTS: usize = 16;

type Poly = ([(f64, f64); MAX_VERTS], usize);

/// Exact IoU of two oriented rectangles, in [0, 1].
pub fn rotated_iou_exact(a: &Obb, b: &Obb) -> f64 {
    if !a.is_finite() || !b.is_finite() {
        return 0.0;
    }
    let (area_a, area_b) = (a.area(), b.area());
    if area_a <= 0.0 || area_b <= 0.0 {
        return 0.0;
    }
    let (ox, oy) = ((a.cx + b.cx) / 2.0, (a.cy + b.cy) / 2.0);
    let pa = a.corners_about(ox, oy);
    let pb = b.corners_about(ox, oy);
    let scale = a.w.abs().max(a.h.abs()).max(b.w.abs()).max(b.h.abs());
    let inter = convex_intersection_area(&pa, &pb, scale).clamp(0.0, area_a.min(area_b));
    let union = area_a + area_b - inter;
    if union <= 0.0 || !union.is_finite() {
        return 0.0;
    }
    (inter / union).clamp(0.0, 1.0)
}

/// Area of the intersection of two positively oriented convex quadrilaterals.
fn convex_intersection_area(subject: &[(f64, f64); 4], clip: &[(f64, f64); 4], scale: f64) -> f64 {
    // Cross products below are lengths², so the tolerance is too.
    let eps = 1e-12 * scale * scale;
    let mut cur: Poly = ([(0.0, 0.0); MAX_VERTS], 4);
    cur.0[..4].copy_from_slice(subject);
    let mut next: Poly = ([(0.0, 0.0); MAX_VERTS], 0);
    for i in 0..4 {
        let (e0, e1) = (clip[i], clip[(i + 1) % 4]);
        let (ex, ey) = (e1.0 - e0.0, e1.1 - e0.1);
        // Signed distance (times the edge length) of p to the edge line; ≥ 0 is inside.
        let side = |p: (f64, f64)| ex * (p.1 - e0.1) - ey * (p.0 - e0.0);
        next.1 = 0;
        let n = cur.1;
        if n == 0 {
            return 0.0;
        }
        for j in 0..n {
            let s = cur.0[(j + n - 1) % n];
            let e = cur.0[j];
            let (ds, de) = (side(s), side(e));
            let (s_in, e_in) = (ds >= -eps, de >= -eps);
            if e_in != s_in {
                let t = ds / (ds - de);
                let t = if t.is_finite() {
                    t.clamp(0.0, 1.0)
                } else {
                    0.0
                };
                push(&mut next, (s.0 + t * (e.0 - s.0), s.1 + t * (e.1 - s.1)));
            }
            if e_in {
                push(&mut next, e);
            }
        }
        std::mem::swap(&mut cur, &mut next);
    }
    let (pts, n) = (&cur.0, cur.1);
    if n < 3 {
        return 0.0;
    }
    let mut twice = 0.0;
    for j in 0..n {
        let (p, q) = (pts[j], pts[(j + 1) % n]);
        twice += p.0 * q.1 - q.0 * p.1;
    }
    (twice / 2.0).max(0.0)
}

fn push(poly: &mut Poly, p: (f64, f64)) {
    // A convex clip adds at most one vertex per half-plane, so 4 + 4 never overflows 16; the
    // guard only keeps a pathological input from panicking.
    if poly.1 < MAX_VERTS {
        poly.0[poly.1] = p;
        poly.1 += 1;
    }
}

/// IoU of the two boxes taken as axis-aligned (cx, cy, w, h) rectangles, after normalization.
pub fn hbb_iou(a: &Obb, b: &Obb) -> f64 {
    let (a, b) = (a.normalized(), b.normalized());
    if !a.is_finite() || !b.is_finite() || a.area() <= 0.0 || b.area() <= 0.0 {
        return 0.0;
    }
    let ix = ((a.cx + a.w / 2.0).min(b.cx + b.w / 2.0) - (a.cx - a.w / 2.0).max(b.cx - b.w / 2.0))
        .max(0.0);
    let iy = ((a.cy + a.h / 2.0).min(b.cy + b.h / 2.0) - (a.cy - a.h / 2.0).max(b.cy - b.h / 2.0))
        .max(0.0);
    let inter = ix * iy;
    let union = a.area() + b.area() - inter;
    if union <= 0.0 {
        0.0
    } else {
        (inter / union).clamp(0.0, 1.0)
    }
}

/// The paper's IoU* = IoU_hbb · (1 − Δθ/π), Δθ folded into [0, π/2] (see the module doc).
pub fn rotated_iou_approx(a: &Obb, b: &Obb) -> f64 {
    let d = angle_diff_mod_pi(a.normalized().theta_rad, b.normalized().theta_rad);
    hbb_iou(a, b) * (1.0 - d / PI)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

    fn b(cx: f64, cy: f64, w: f64, h: f64, t: f64) -> Obb {
        Obb::new(cx, cy, w, h, t)
    }

    #[test]
    fn identical_boxes_give_one_at_any_angle_and_place() {
        for t in [0.0, 0.1, FRAC_PI_4, FRAC_PI_2, 3.0] {
            for (cx, cy) in [(0.0, 0.0), (200.0, 100.0), (1e7, -3e6)] {
                let x = b(cx, cy, 30.0, 10.0, t);
                let iou = rotated_iou_exact(&x, &x);
                assert!((iou - 1.0).abs() < 1e-9, "t {t} at ({cx},{cy}): {iou}");
            }
        }
    }

    #[test]
    fn equivalent_parametrizations_give_one() {
        let x = b(5.0, 5.0, 30.0, 10.0, 0.4);
        let y = b(5.0, 5.0, 10.0, 30.0, 0.4 + FRAC_PI_2);
        let z = b(5.0, 5.0, 30.0, 10.0, 0.4 + PI);
        assert!((rotated_iou_exact(&x, &y) - 1.0).abs() < 1e-9);
        assert!((rotated_iou_exact(&x, &z) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn known_overlaps() {
        // Half-shifted axis-aligned squares: inter 50, union 150.
        let iou = rotated_iou_exact(&b(0.0, 0.0, 10.0, 10.0, 0.0), &b(5.0, 0.0, 10.0, 10.0, 0.0));
        assert!((iou - 1.0 / 3.0).abs() < 1e-12);
        // A square and itself rotated 45°: the octagon has area 2(√2−1)·s² for side s.
        let s = 10.0;
        let oct = 8.0 * (s / 2.0) * (s / 2.0) * (PI / 8.0).tan();
        let iou = rotated_iou_exact(&b(0.0, 0.0, s, s, 0.0), &b(0.0, 0.0, s, s, FRAC_PI_4));
        assert!((iou - oct / (2.0 * s * s - oct)).abs() < 1e-12, "{iou}");
        // A cross: two 20×2 bars at 90°, inter 4, union 76.
        let iou = rotated_iou_exact(
            &b(0.0, 0.0, 20.0, 2.0, 0.0),
            &b(0.0, 0.0, 20.0, 2.0, FRAC_PI_2),
        );
        assert!((iou - 4.0 / 76.0).abs() < 1e-12, "{iou}");
        // Contained: a 2×2 inside a 10×10, rotated.
        let iou = rotated_iou_exact(&b(1.0, 1.0, 2.0, 2.0, 0.3), &b(0.0, 0.0, 10.0, 10.0, 0.0));
        assert!((iou - 4.0 / 100.0).abs() < 1e-12);
    }

    #[test]
    fn touching_disjoint_and_degenerate_boxes() {
        // Shared edge only: zero area.
        let iou = rotated_iou_exact(
            &b(0.0, 0.0, 10.0, 10.0, 0.0),
            &b(10.0, 0.0, 10.0, 10.0, 0.0),
        );
        assert!(iou.abs() < 1e-9, "{iou}");
        let iou = rotated_iou_exact(
            &b(0.0, 0.0, 10.0, 10.0, 0.0),
            &b(100.0, 0.0, 10.0, 10.0, 0.7),
        );
        assert_eq!(iou, 0.0);
        for z in [
            b(0.0, 0.0, 0.0, 10.0, 0.0),
            b(0.0, 0.0, 10.0, 0.0, 0.3),
            b(0.0, 0.0, 0.0, 0.0, 0.0),
        ] {
            assert_eq!(rotated_iou_exact(&z, &b(0.0, 0.0, 10.0, 10.0, 0.0)), 0.0);
            assert_eq!(rotated_iou_exact(&z, &z), 0.0);
        }
        let nan = b(f64::NAN, 0.0, 1.0, 1.0, 0.0);
        assert_eq!(rotated_iou_exact(&nan, &nan), 0.0);
        let inf = b(0.0, 0.0, f64::INFINITY, 1.0, 0.0);
        assert_eq!(rotated_iou_exact(&inf, &b(0.0, 0.0, 1.0, 1.0, 0.0)), 0.0);
    }

    #[test]
    fn far_from_the_origin_matches_near_the_origin() {
        let (x, y) = (b(3.0, 1.0, 40.0, 12.0, 0.5), b(6.0, -2.0, 35.0, 15.0, 1.1));
        let near = rotated_iou_exact(&x, &y);
        let sh = |o: Obb| Obb {
            cx: o.cx + 1e6,
            cy: o.cy - 2e6,
            ..o
        };
        let far = rotated_iou_exact(&sh(x), &sh(y));
        assert!(near > 0.1 && (near - far).abs() < 1e-9, "{near} vs {far}");
    }

    #[test]
    fn approx_iou_folds_the_angle() {
        let x = b(0.0, 0.0, 30.0, 10.0, 1f64.to_radians());
        let y = b(0.0, 0.0, 30.0, 10.0, 179f64.to_radians());
        let iou = rotated_iou_approx(&x, &y);
        assert!((iou - (1.0 - 2.0 / 180.0)).abs() < 1e-9, "{iou}");
        let y = b(0.0, 0.0, 30.0, 10.0, 1f64.to_radians() + FRAC_PI_2);
        assert!((rotated_iou_approx(&x, &y) - 0.5).abs() < 1e-9);
        // Same box written short-side-first is the same box.
        let y = b(0.0, 0.0, 10.0, 30.0, 1f64.to_radians() + FRAC_PI_2);
        assert!((rotated_iou_approx(&x, &y) - 1.0).abs() < 1e-9);
        for k in [IouKind::Approx, IouKind::Exact] {
            let v = k.iou(&x, &b(3.0, 2.0, 0.0, 5.0, 0.0));
            assert!(v == 0.0, "{} gave {v}", k.name());
        }
    }
}
