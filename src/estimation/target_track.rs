//! The target's world position and axis from recent detections: a sliding window of
//! observations, position outliers gated off the window's median, the inliers averaged; their
//! axes averaged as an axis has no direction (the principal direction of Σ a aᵀ), those more than
//! `axis_gate_deg` off that mean left out and the rest averaged again. Sans-IO: time is passed
//! in, nothing reads a clock.
//!
//! Why a median gate and not a mean: a detection on the cube under the bottle, or a depth window
//! that caught the floor behind a thin bottle, lands tens of centimetres off; one such sample in
//! a mean of five moves the grasp point by more than the gripper's tolerance.
//!
//! Staleness is the caller's safety: [`TargetTrack::estimate`] says nothing once the newest inlier
//! is older than `max_age_s`, so a frozen or lost camera never leaves a target to fly to.

use std::collections::VecDeque;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// One localized detection in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetObservation {
    /// When the frame was taken (s, the caller's clock).
    pub t_s: f64,
    pub p_ned_m: Vector3<f64>,
    /// The target's axis in the world (unit; its sign does not matter), when the frame gave one
    /// ([`crate::mission::grasp_geometry::axis_from_theta`]).
    pub axis_ned: Option<Vector3<f64>>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackConfig {
    /// Observations older than this (s) are forgotten.
    pub window_s: f64,
    /// Inliers needed for an estimate.
    pub min_observations: usize,
    /// An observation farther than this from the window's median (m) is an outlier.
    pub gate_m: f64,
    /// No estimate once the newest inlier is older than this (s).
    pub max_age_s: f64,
    /// An axis farther than this from the inliers' mean axis (deg) is left out of it.
    pub axis_gate_deg: f64,
}

/// What the track says about the target now.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TargetEstimate {
    pub p_ned_m: [f64; 3],
    /// The mean axis (unit, pointing up: z ≤ 0), if any inlier had one.
    pub axis_ned: Option<[f64; 3]>,
    /// Axes averaged, and axes gated off.
    pub axes: usize,
    pub axis_outliers: usize,
    /// RMS angle of the averaged axes from their mean (deg).
    pub axis_spread_deg: f64,
    /// Inliers averaged, and observations gated off, in the window.
    pub inliers: usize,
    pub outliers: usize,
    /// RMS distance of the inliers from their mean (m).
    pub spread_m: f64,
    /// Age of the newest inlier (s).
    pub age_s: f64,
}

#[derive(Debug, Clone)]
pub struct TargetTrack {
    cfg: TrackConfig,
    obs: VecDeque<TargetObservation>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

impl TargetTrack {
    pub fn new(cfg: TrackConfig) -> Self {
        TargetTrack {
            cfg,
            obs: VecDeque::new(),
        }
    }

    /// Adds an observation. Non-finite or out-of-order ones are dropped (false).
    pub fn push(&mut self, o: TargetObservation) -> bool {
        let finite = o.t_s.is_finite()
            && o.p_ned_m.iter().all(|x| x.is_finite())
            && o.axis_ned
                .is_none_or(|a| a.iter().all(|x| x.is_finite()) && a.norm() > 0.0);
        if !finite || self.obs.back().is_some_and(|last| o.t_s < last.t_s) {
            return false;
        }
        self.obs.push_back(o);
        self.trim(o.t_s);
        true
    }

    /// Forgets everything (a new search, a VIO reset that moved the world frame).
    pub fn clear(&mut self) {
        self.obs.clear();
    }

    fn trim(&mut self, now_s: f64) {
        while self
            .obs
            .front()
            .is_some_and(|o| o.t_s < now_s - self.cfg.window_s)
        {
            self.obs.pop_front();
        }
    }

    /// Which of one frame's candidates (world positions of its located boxes, best score first)
    /// belongs to this track: the one nearest the estimate at `now_s`; with no estimate, the
    /// first. Why: a frame that shows two bottle-like things (a second bottle, a reflection, a
    /// phantom) would otherwise feed the track whichever scored higher in that frame, and a
    /// median over two alternating places holds neither of them.
    pub fn associate(&self, now_s: f64, candidates: &[Vector3<f64>]) -> Option<usize> {
        if candidates.is_empty() {
            return None;
        }
        let Some(e) = self.estimate(now_s) else {
            return Some(0);
        };
        let at = Vector3::from(e.p_ned_m);
        candidates
            .iter()
            .enumerate()
            .filter(|(_, p)| p.iter().all(|x| x.is_finite()))
            .min_by(|(_, a), (_, b)| (*a - at).norm().total_cmp(&(*b - at).norm()))
            .map(|(i, _)| i)
    }

    /// The estimate at `now_s`, or `None`: too few inliers in the window, or the newest too old.
    pub fn estimate(&self, now_s: f64) -> Option<TargetEstimate> {
        let recent: Vec<&TargetObservation> = self
            .obs
            .iter()
            .filter(|o| o.t_s >= now_s - self.cfg.window_s && o.t_s <= now_s)
            .collect();
        if recent.len() < self.cfg.min_observations {
            return None;
        }
        let med = Vector3::from_fn(|i, _| median(recent.iter().map(|o| o.p_ned_m[i]).collect()));
        let (inliers, outliers): (Vec<&TargetObservation>, Vec<&TargetObservation>) = recent
            .iter()
            .copied()
            .partition(|o| (o.p_ned_m - med).norm() <= self.cfg.gate_m);
        if inliers.len() < self.cfg.min_observations {
            return None;
        }
        let newest = inliers.iter().map(|o| o.t_s).fold(f64::MIN, f64::max);
        let age_s = now_s - newest;
        if age_s > self.cfg.max_age_s {
            return None;
        }
        let n = inliers.len() as f64;
        let mean = inliers.iter().map(|o| o.p_ned_m).sum::<Vector3<f64>>() / n;
        let spread_m = (inliers
            .iter()
            .map(|o| (o.p_ned_m - mean).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        let axes: Vec<Vector3<f64>> = inliers
            .iter()
            .filter_map(|o| o.axis_ned.map(|a| a.normalize()))
            .collect();
        let axis = mean_axis(&axes, self.cfg.axis_gate_deg.to_radians());
        Some(TargetEstimate {
            p_ned_m: [mean.x, mean.y, mean.z],
            axis_ned: axis.map(|a| [a.axis.x, a.axis.y, a.axis.z]),
            axes: axis.map_or(0, |a| a.used),
            axis_outliers: axis.map_or(0, |a| axes.len() - a.used),
            axis_spread_deg: axis.map_or(0.0, |a| a.spread_rad.to_degrees()),
            inliers: inliers.len(),
            outliers: outliers.len(),
            spread_m,
            age_s,
        })
    }
}

#[derive(Debug, Clone, Copy)]
struct MeanAxis {
    axis: Vector3<f64>,
    used: usize,
    spread_rad: f64,
}

/// The principal direction of Σ a aᵀ (sign-free), pointing up.
fn principal(axes: &[&Vector3<f64>]) -> Option<Vector3<f64>> {
    if axes.is_empty() {
        return None;
    }
    let m = axes
        .iter()
        .map(|a| *a * a.transpose())
        .sum::<Matrix3<f64>>();
    let eig = SymmetricEigen::new(m);
    let i = eig.eigenvalues.imax();
    let a = eig.eigenvectors.column(i).into_owned().normalize();
    let a = if a.z > 0.0 { -a } else { a };
    a.iter().all(|x| x.is_finite()).then_some(a)
}

fn angle_between_axes(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.dot(b).abs().min(1.0).acos()
}

/// The axes' mean, those beyond `gate_rad` of the first mean left out of the second.
fn mean_axis(axes: &[Vector3<f64>], gate_rad: f64) -> Option<MeanAxis> {
    let all: Vec<&Vector3<f64>> = axes.iter().collect();
    let first = principal(&all)?;
    let kept: Vec<&Vector3<f64>> = all
        .iter()
        .copied()
        .filter(|a| angle_between_axes(a, &first) <= gate_rad)
        .collect();
    let axis = principal(&kept)?;
    let spread_rad = (kept
        .iter()
        .map(|a| angle_between_axes(a, &axis).powi(2))
        .sum::<f64>()
        / kept.len() as f64)
        .sqrt();
    Some(MeanAxis {
        axis,
        used: kept.len(),
        spread_rad,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn cfg() -> TrackConfig {
        TrackConfig {
            window_s: 2.0,
            min_observations: 3,
            gate_m: 0.1,
            max_age_s: 0.5,
            axis_gate_deg: 15.0,
        }
    }

    /// An observation with its axis tilted `tilt_rad` from up towards east.
    fn obs(t_s: f64, p: [f64; 3], tilt_rad: f64) -> TargetObservation {
        TargetObservation {
            t_s,
            p_ned_m: Vector3::from(p),
            axis_ned: Some(Vector3::new(0.0, tilt_rad.sin(), -tilt_rad.cos())),
        }
    }

    fn tilt_of(e: &TargetEstimate) -> f64 {
        let a = e.axis_ned.unwrap();
        a[1].atan2(-a[2])
    }

    #[test]
    fn a_second_bottle_in_the_frame_does_not_pull_the_track() {
        let mut t = TargetTrack::new(cfg());
        let real = [2.0, 1.0, -0.3];
        let phantom = Vector3::new(2.0, 1.35, -0.3);
        // no track yet: the best-scored box (the first) is taken, whatever it is
        assert_eq!(t.associate(0.0, &[phantom, Vector3::from(real)]), Some(0));
        assert_eq!(t.associate(0.0, &[]), None);
        for i in 0..4 {
            t.push(obs(i as f64 * 0.1, real, 0.0));
        }
        // the phantom scores higher in every frame from now on; the real bottle is still chosen
        for i in 4..20 {
            let now = i as f64 * 0.1;
            let real_now = Vector3::from(real) + Vector3::new(0.003 * (i % 3) as f64, 0.0, 0.0);
            let pick = t.associate(now, &[phantom, real_now]).unwrap();
            assert_eq!(pick, 1, "frame {i}");
            t.push(TargetObservation {
                t_s: now,
                p_ned_m: [phantom, real_now][pick],
                axis_ned: None,
            });
        }
        let e = t.estimate(1.9).unwrap();
        assert!((Vector3::from(e.p_ned_m) - Vector3::from(real)).norm() < 0.01);
        assert_eq!(e.outliers, 0);
        // a frame with only the phantom in it still gives it (the gate then leaves it out)
        assert_eq!(t.associate(2.0, &[phantom]), Some(0));
        assert_eq!(t.associate(2.0, &[Vector3::new(f64::NAN, 0.0, 0.0)]), None);
    }

    #[test]
    fn a_floor_hit_does_not_move_the_target() {
        let mut t = TargetTrack::new(cfg());
        for (i, dx) in [0.004, -0.003, 0.002, -0.001].iter().enumerate() {
            t.push(obs(i as f64 * 0.1, [2.0 + dx, 1.0, -0.3], 1.5));
        }
        // the depth window caught the floor 0.6 m behind the bottle
        t.push(obs(0.4, [2.6, 1.0, 0.0], 1.5));
        let e = t.estimate(0.45).unwrap();
        assert_eq!((e.inliers, e.outliers), (4, 1));
        assert!((e.p_ned_m[0] - 2.0005).abs() < 1e-9, "{e:?}");
        assert!(e.spread_m < 0.004, "{e:?}");
    }

    #[test]
    fn axes_average_whichever_way_they_point() {
        let mut t = TargetTrack::new(cfg());
        // the same near-upright axis, given up and down
        for (i, tilt) in [0.02, 0.02 + PI, -0.02, -0.02 - PI].iter().enumerate() {
            t.push(obs(i as f64 * 0.1, [0.0; 3], *tilt));
        }
        let e = t.estimate(0.35).unwrap();
        assert_eq!((e.axes, e.axis_outliers), (4, 0));
        assert!(
            tilt_of(&e).abs() < 1e-9,
            "a plain mean would cancel out: {e:?}"
        );
        assert!(e.axis_ned.unwrap()[2] < 0.0, "points up");
        assert!((e.axis_spread_deg - 0.02f64.to_degrees()).abs() < 1e-6);
    }

    #[test]
    fn a_wild_axis_is_gated_off_the_mean() {
        let mut t = TargetTrack::new(cfg());
        let deg = |d: f64| d.to_radians();
        for (i, tilt) in [45.0, 44.0, 46.0, 45.5, -40.0].iter().enumerate() {
            t.push(obs(i as f64 * 0.1, [0.0; 3], deg(*tilt)));
        }
        let e = t.estimate(0.45).unwrap();
        assert_eq!((e.axes, e.axis_outliers), (4, 1), "{e:?}");
        assert!(
            (tilt_of(&e) - deg(45.125)).abs() < deg(0.01),
            "{}",
            tilt_of(&e).to_degrees()
        );
        // an observation with no axis still places the target
        let mut t = TargetTrack::new(cfg());
        for i in 0..3 {
            t.push(TargetObservation {
                axis_ned: None,
                ..obs(i as f64 * 0.1, [1.0, 0.0, 0.0], 0.0)
            });
        }
        let e = t.estimate(0.25).unwrap();
        assert_eq!((e.inliers, e.axes, e.axis_ned), (3, 0, None));
        assert!(!t.push(TargetObservation {
            axis_ned: Some(Vector3::zeros()),
            ..obs(0.3, [1.0, 0.0, 0.0], 0.0)
        }));
    }

    #[test]
    fn no_estimate_once_the_camera_goes_quiet() {
        let mut t = TargetTrack::new(cfg());
        for i in 0..5 {
            t.push(obs(i as f64 * 0.1, [1.0, 0.0, 0.0], 1.0));
        }
        assert!(t.estimate(0.5).is_some());
        assert!(t.estimate(0.95).is_none(), "newest is 0.55 s old");
        // out of the window altogether
        assert!(t.estimate(10.0).is_none());
    }

    #[test]
    fn too_few_or_bad_observations_give_nothing() {
        let mut t = TargetTrack::new(cfg());
        assert!(t.estimate(0.0).is_none());
        assert!(!t.push(obs(0.0, [f64::NAN, 0.0, 0.0], 1.0)));
        t.push(obs(0.1, [0.0; 3], 1.0));
        assert!(!t.push(obs(0.05, [0.0; 3], 1.0)), "out of order");
        t.push(obs(0.2, [0.0; 3], 1.0));
        assert!(t.estimate(0.2).is_none(), "2 of 3");
        // three scattered apart: no majority within the gate
        let mut t = TargetTrack::new(cfg());
        for (i, x) in [0.0, 0.5, 1.0].iter().enumerate() {
            t.push(obs(i as f64 * 0.1, [*x, 0.0, 0.0], 1.0));
        }
        assert!(t.estimate(0.2).is_none());
    }
}
