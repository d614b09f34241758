//! Estimation on the companion: the VIO → autopilot delay (the paper's method, velocity
//! cross-correlation), used to set EKF2_EV_DELAY. Sans-IO; `link::vision` feeds it.

pub mod delay;

pub use delay::{DelayError, DelayEstimate, DelayEstimator, DelayEstimatorConfig};
