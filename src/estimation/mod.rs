//! Estimation on the companion: the VIO → autopilot delay (the paper's method, velocity
//! cross-correlation), used to set EKF2_EV_DELAY, and the grasp target's track over recent
//! detections. Sans-IO; `link::vision` and the mission runner feed them.

pub mod delay;
pub mod target_track;

pub use delay::{DelayError, DelayEstimate, DelayEstimator, DelayEstimatorConfig};
pub use target_track::{TargetEstimate, TargetObservation, TargetTrack, TrackConfig};
