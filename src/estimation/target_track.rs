//! The target's world position and axis from recent detections: a sliding window of
//! observations, outliers gated off the window's median, the inliers averaged (θ by its doubled
//! angle: a box's axis has no direction). Sans-IO: time is passed in, nothing reads a clock.
//!
//! Why a median gate and not a mean: a detection on the cube under the bottle, or a depth window
//! that caught the floor behind a thin bottle, lands tens of centimetres off; one such sample in
//! a mean of five moves the grasp point by more than the gripper's tolerance.
//!
//! Staleness is the caller's safety: [`TargetTrack::estimate`] says nothing once the newest inlier
//! is older than `max_age_s`, so a frozen or lost camera never leaves a target to fly to.

use std::collections::VecDeque;

use nalgebra::Vector3;

/// One localized detection in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetObservation {
    /// When the frame was taken (s, the caller's clock).
    pub t_s: f64,
    pub p_ned_m: Vector3<f64>,
    /// The box's axis (rad, π-periodic; [`crate::mission::grasp_geometry::wrist_from_theta`]).
    pub theta_rad: f64,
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
}

/// What the track says about the target now.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TargetEstimate {
    pub p_ned_m: [f64; 3],
    pub theta_rad: f64,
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
        let finite =
            o.t_s.is_finite() && o.theta_rad.is_finite() && o.p_ned_m.iter().all(|x| x.is_finite());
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
        let (s, c) = inliers.iter().fold((0.0f64, 0.0f64), |(s, c), o| {
            (s + (2.0 * o.theta_rad).sin(), c + (2.0 * o.theta_rad).cos())
        });
        let theta_rad = (0.5 * s.atan2(c)).rem_euclid(std::f64::consts::PI);
        Some(TargetEstimate {
            p_ned_m: [mean.x, mean.y, mean.z],
            theta_rad,
            inliers: inliers.len(),
            outliers: outliers.len(),
            spread_m,
            age_s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> TrackConfig {
        TrackConfig {
            window_s: 2.0,
            min_observations: 3,
            gate_m: 0.1,
            max_age_s: 0.5,
        }
    }

    fn obs(t_s: f64, p: [f64; 3], theta_rad: f64) -> TargetObservation {
        TargetObservation {
            t_s,
            p_ned_m: Vector3::from(p),
            theta_rad,
        }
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
    fn theta_averages_across_the_wrap() {
        let mut t = TargetTrack::new(cfg());
        let pi = std::f64::consts::PI;
        for (i, th) in [0.02, pi - 0.02, 0.04, pi - 0.04].iter().enumerate() {
            t.push(obs(i as f64 * 0.1, [0.0; 3], *th));
        }
        let e = t.estimate(0.35).unwrap();
        assert_eq!(e.inliers, 4);
        let d = e.theta_rad.min(pi - e.theta_rad);
        assert!(d < 1e-9, "a plain mean would say π/2: {e:?}");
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
