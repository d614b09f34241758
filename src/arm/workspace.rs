//! The flow-aware workspace (seed: Robotic Arm Motion Planning, Flow Distribution Validation):
//! which reachable points lie in the rotors' strong downwash, the check that the grasp, drop and
//! hold points do not, and the workspace map of the paper's figure.
//!
//! The paper measured the flow 16 cm below the rotor plane against the radial distance from the
//! body centre: weak near 8 cm, strongest near 21 cm (under the rotors), weak again beyond about
//! 30 cm. It used that one profile for the whole workspace, and so does this: a point below the
//! rotor plane is in strong flow when the profile at its radial distance reaches the threshold;
//! above the rotor plane there is no downwash. The arm moves in the body x–z plane, so the radial
//! distance is |x_b|.

use std::path::Path;

use image::{Rgb, RgbImage};
use nalgebra::Vector3;

use super::kinematics::{ArmGeometry, ArmPoint, PlanarJoints};

/// Flow speed (m/s) against radial distance (m), piecewise linear between the points, held
/// beyond the ends.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowProfile {
    points: Vec<(f64, f64)>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FlowProfileError {
    #[error("needs at least two [radius_m, flow_mps] points")]
    TooFew,
    #[error("point {index}: radius and flow must be finite and >= 0, got [{r_m}, {v_mps}]")]
    BadPoint { index: usize, r_m: f64, v_mps: f64 },
    #[error("point {index}: radii must increase ({r_m} after {prev_m})")]
    NotIncreasing { index: usize, r_m: f64, prev_m: f64 },
}

impl FlowProfile {
    pub fn new(points: &[[f64; 2]]) -> Result<Self, FlowProfileError> {
        if points.len() < 2 {
            return Err(FlowProfileError::TooFew);
        }
        for (i, &[r, v]) in points.iter().enumerate() {
            if !(r.is_finite() && v.is_finite() && r >= 0.0 && v >= 0.0) {
                return Err(FlowProfileError::BadPoint {
                    index: i,
                    r_m: r,
                    v_mps: v,
                });
            }
            if i > 0 && r <= points[i - 1][0] {
                return Err(FlowProfileError::NotIncreasing {
                    index: i,
                    r_m: r,
                    prev_m: points[i - 1][0],
                });
            }
        }
        Ok(FlowProfile {
            points: points.iter().map(|&[r, v]| (r, v)).collect(),
        })
    }

    pub fn flow_mps(&self, r_m: f64) -> f64 {
        let p = &self.points;
        let r = r_m.abs();
        if r <= p[0].0 {
            return p[0].1;
        }
        for w in p.windows(2) {
            let ((r0, v0), (r1, v1)) = (w[0], w[1]);
            if r <= r1 {
                return v0 + (v1 - v0) * (r - r0) / (r1 - r0);
            }
        }
        p[p.len() - 1].1
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Weak,
    Strong,
}

/// Classifies body-frame points by the downwash they sit in.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowMap {
    pub profile: FlowProfile,
    /// At or above this flow speed a point is in strong flow.
    pub strong_mps: f64,
    /// The rotor plane's z in the body frame (FRD, m; negative = above the body origin).
    pub rotor_plane_z_m: f64,
}

impl FlowMap {
    pub fn classify(&self, p_frd_m: &Vector3<f64>) -> (Flow, f64) {
        if p_frd_m.z <= self.rotor_plane_z_m {
            return (Flow::Weak, 0.0);
        }
        let v = self.profile.flow_mps(p_frd_m.x.hypot(p_frd_m.y));
        (
            if v >= self.strong_mps {
                Flow::Strong
            } else {
                Flow::Weak
            },
            v,
        )
    }
}

/// A named point the arm must be able to use (grasp, drop, hold).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NamedPoint {
    pub name: &'static str,
    pub point: ArmPoint,
}

/// The arm frame to the body frame (FRD) for a point in the arm's plane.
pub fn arm_to_body_m(base_frd_m: &Vector3<f64>, p: ArmPoint) -> Vector3<f64> {
    Vector3::new(base_frd_m.x + p.x_m, base_frd_m.y, base_frd_m.z + p.y_m)
}

/// Why a named point is unusable: unreachable, or in strong flow.
pub fn check_point(
    geometry: &ArmGeometry,
    base_frd_m: &Vector3<f64>,
    flow: &FlowMap,
    p: &NamedPoint,
) -> Result<PlanarJoints, String> {
    let q = geometry
        .inverse(p.point)
        .map_err(|e| format!("the {} point is not reachable: {e}", p.name))?;
    let body = arm_to_body_m(base_frd_m, p.point);
    if let (Flow::Strong, v) = flow.classify(&body) {
        return Err(format!(
            "the {} point {} lies in strong downwash: {:.2} m/s at {:.3} m from the body centre \
             (strong from {:.2} m/s); a light object there is blown away — move it inwards (< ~8 cm) \
             or outwards (> ~30 cm)",
            p.name,
            p.point,
            v,
            body.x.hypot(body.y),
            flow.strong_mps
        ));
    }
    Ok(q)
}

/// One sampled reachable point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub joints: PlanarJoints,
    pub point: ArmPoint,
    pub flow: Flow,
}

/// Reachable points over the joint limits, every `step_rad` in each joint.
pub fn sample(
    geometry: &ArmGeometry,
    base_frd_m: &Vector3<f64>,
    flow: &FlowMap,
    step_rad: f64,
) -> Vec<Sample> {
    let step = step_rad.max(1e-3);
    let (s_lo, s_hi) = geometry.shoulder_limits_rad;
    let (e_lo, e_hi) = geometry.elbow_limits_rad;
    let ns = ((s_hi - s_lo) / step).floor() as usize;
    let ne = ((e_hi - e_lo) / step).floor() as usize;
    let mut out = Vec::with_capacity((ns + 1) * (ne + 1));
    for i in 0..=ns {
        for j in 0..=ne {
            let joints = PlanarJoints {
                shoulder_rad: s_lo + step * i as f64,
                elbow_rad: e_lo + step * j as f64,
            };
            let point = geometry.forward(joints);
            let (f, _) = flow.classify(&arm_to_body_m(base_frd_m, point));
            out.push(Sample {
                joints,
                point,
                flow: f,
            });
        }
    }
    out
}

/// Draws the workspace like the paper's figure, in the body x–z plane (x forward to the right,
/// down is down): reachable points green (weak flow) or red (strong), the rotor plane and the
/// rotors' radius in grey, the body centre as a cross, and the named points as stars: grasp
/// purple, drop blue, hold yellow.
pub fn draw_map(
    samples: &[Sample],
    base_frd_m: &Vector3<f64>,
    flow: &FlowMap,
    named: &[NamedPoint],
    out: &Path,
) -> Result<(), String> {
    const W: u32 = 720;
    const H: u32 = 640;
    // body x from −0.30 to 0.60 m, body z (down) from −0.15 to 0.65 m
    let (x0, x1, z0, z1) = (-0.30, 0.60, -0.15, 0.65);
    let px = |x: f64| ((x - x0) / (x1 - x0) * f64::from(W)) as i64;
    let pz = |z: f64| ((z - z0) / (z1 - z0) * f64::from(H)) as i64;
    let mut img = RgbImage::from_pixel(W, H, Rgb([250, 250, 250]));
    let grey = Rgb([170, 170, 170]);
    hline(&mut img, pz(flow.rotor_plane_z_m), grey);
    for r in [-0.275, 0.275] {
        vline(&mut img, px(r), grey);
    }
    for s in samples {
        let b = arm_to_body_m(base_frd_m, s.point);
        let c = match s.flow {
            Flow::Weak => Rgb([40, 160, 60]),
            Flow::Strong => Rgb([210, 40, 40]),
        };
        disc(&mut img, px(b.x), pz(b.z), 2, c);
    }
    cross(&mut img, px(0.0), pz(0.0), 8, Rgb([0, 0, 0]));
    cross(
        &mut img,
        px(base_frd_m.x),
        pz(base_frd_m.z),
        5,
        Rgb([90, 90, 90]),
    );
    for n in named {
        let b = arm_to_body_m(base_frd_m, n.point);
        let c = match n.name {
            "grasp" => Rgb([150, 40, 200]),
            "drop" => Rgb([30, 80, 230]),
            _ => Rgb([230, 190, 0]),
        };
        star(&mut img, px(b.x), pz(b.z), 9, c);
    }
    img.save(out)
        .map_err(|e| format!("cannot write the workspace map to {}: {e}", out.display()))
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn hline(img: &mut RgbImage, y: i64, c: Rgb<u8>) {
    for x in 0..i64::from(img.width()) {
        if x % 6 < 3 {
            put(img, x, y, c);
        }
    }
}

fn vline(img: &mut RgbImage, x: i64, c: Rgb<u8>) {
    for y in 0..i64::from(img.height()) {
        if y % 6 < 3 {
            put(img, x, y, c);
        }
    }
}

fn disc(img: &mut RgbImage, cx: i64, cy: i64, r: i64, c: Rgb<u8>) {
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy <= r * r {
                put(img, cx + dx, cy + dy, c);
            }
        }
    }
}

fn cross(img: &mut RgbImage, cx: i64, cy: i64, r: i64, c: Rgb<u8>) {
    for d in -r..=r {
        for w in -1..=1 {
            put(img, cx + d, cy + w, c);
            put(img, cx + w, cy + d, c);
        }
    }
}

/// A five-pointed star: filled where the polar radius is inside the star's outline.
fn star(img: &mut RgbImage, cx: i64, cy: i64, r: i64, c: Rgb<u8>) {
    let rf = r as f64;
    for dy in -r..=r {
        for dx in -r..=r {
            let (x, y) = (dx as f64, dy as f64);
            let rho = x.hypot(y);
            let phi = (-y).atan2(x) - std::f64::consts::FRAC_PI_2;
            let sector = std::f64::consts::TAU / 5.0;
            let a = (phi.rem_euclid(sector) - sector / 2.0).abs() / (sector / 2.0);
            // outline radius from the inner (0.45 r) to the tip (r)
            let edge = rf * (0.45 + 0.55 * (1.0 - a));
            if rho <= edge {
                put(img, cx + dx, cy + dy, c);
            }
        }
    }
    for d in -r - 1..=r + 1 {
        put(img, cx + d, cy + r + 2, Rgb([0, 0, 0]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flow() -> FlowMap {
        crate::arm::settings::default_model().flow
    }

    fn geometry() -> ArmGeometry {
        crate::arm::settings::default_model().geometry
    }

    #[test]
    fn profile_interpolates_and_holds_its_ends() {
        let f = flow();
        assert!((f.profile.flow_mps(0.21) - 6.5).abs() < 1e-12);
        assert!((f.profile.flow_mps(0.17) - 5.0).abs() < 1e-12);
        assert!((f.profile.flow_mps(1.0) - 0.5).abs() < 1e-12);
        assert!((f.profile.flow_mps(-0.21) - 6.5).abs() < 1e-12);
    }

    #[test]
    fn bad_profiles_name_the_point() {
        assert_eq!(
            FlowProfile::new(&[[0.0, 1.0]]),
            Err(FlowProfileError::TooFew)
        );
        let e = FlowProfile::new(&[[0.0, 1.0], [0.1, -1.0]]).unwrap_err();
        assert!(matches!(e, FlowProfileError::BadPoint { index: 1, .. }));
        let e = FlowProfile::new(&[[0.0, 1.0], [0.2, 1.0], [0.1, 1.0]]).unwrap_err();
        assert!(e.to_string().contains("point 2"), "{e}");
    }

    #[test]
    fn weak_near_the_centre_and_outside_strong_under_the_rotors() {
        let f = flow();
        assert_eq!(f.classify(&Vector3::new(0.05, 0.0, 0.2)).0, Flow::Weak);
        assert_eq!(f.classify(&Vector3::new(0.21, 0.0, 0.2)).0, Flow::Strong);
        assert_eq!(f.classify(&Vector3::new(-0.21, 0.0, 0.2)).0, Flow::Strong);
        assert_eq!(f.classify(&Vector3::new(0.38, 0.0, 0.2)).0, Flow::Weak);
        // above the rotors there is no downwash
        assert_eq!(f.classify(&Vector3::new(0.21, 0.0, -0.1)).0, Flow::Weak);
    }

    #[test]
    fn a_grasp_point_in_strong_flow_is_refused_with_the_reason() {
        let (g, f) = (geometry(), flow());
        let base = Vector3::new(0.06, 0.0, 0.075);
        let p = NamedPoint {
            name: "grasp",
            point: ArmPoint::new(0.15, 0.25),
        };
        let e = check_point(&g, &base, &f, &p).unwrap_err();
        assert!(e.contains("grasp") && e.contains("strong downwash"), "{e}");
        let far = NamedPoint {
            name: "grasp",
            point: ArmPoint::new(0.32, 0.18),
        };
        check_point(&g, &base, &f, &far).unwrap();
        let out = NamedPoint {
            name: "drop",
            point: ArmPoint::new(0.6, 0.0),
        };
        assert!(check_point(&g, &base, &f, &out)
            .unwrap_err()
            .contains("not reachable"));
    }

    #[test]
    fn the_sampled_workspace_has_both_kinds_and_draws() {
        let (g, f) = (geometry(), flow());
        let base = Vector3::new(0.06, 0.0, 0.075);
        let s = sample(&g, &base, &f, 0.05);
        assert!(s.iter().any(|s| s.flow == Flow::Weak) && s.iter().any(|s| s.flow == Flow::Strong));
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("map.png");
        let named = [NamedPoint {
            name: "grasp",
            point: ArmPoint::new(0.32, 0.18),
        }];
        draw_map(&s, &base, &f, &named, &out).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count([40, 160, 60]) > 100 && count([210, 40, 40]) > 100);
        assert!(count([150, 40, 200]) > 20);
        let e = draw_map(&s, &base, &f, &named, Path::new("/nonexistent/dir/map.png")).unwrap_err();
        assert!(e.contains("/nonexistent/dir/map.png"), "{e}");
    }
}
