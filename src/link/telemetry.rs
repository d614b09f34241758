//! Latest-value telemetry from the autopilot.

use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};

use super::Px4Mode;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub enum LandedState {
    #[default]
    Unknown,
    OnGround,
    InAir,
    Takeoff,
    Landing,
}

/// What the autopilot last said. `None` = never received (or invalid, for the position).
#[derive(Debug, Clone, Default)]
pub struct Telemetry {
    pub connected: bool,
    pub last_heartbeat: Option<Instant>,
    pub armed: bool,
    pub custom_mode: u32,
    pub mode: Option<Px4Mode>,
    /// MAV_STATE of the autopilot's heartbeat.
    pub system_status: u8,
    pub landed_state: LandedState,
    pub q_body_to_ned: Option<UnitQuaternion<f64>>,
    pub attitude_rpy_rad: Option<Vector3<f64>>,
    /// LOCAL_POSITION_NED (PX4 stops it while its estimate is invalid).
    pub p_ned_m: Option<Vector3<f64>>,
    pub v_ned_mps: Option<Vector3<f64>>,
    /// Autopilot boot time of the last LOCAL_POSITION_NED, ms.
    pub position_time_boot_ms: Option<u32>,
    pub position_received_at: Option<Instant>,
    pub distance_m: Option<f64>,
    /// ESTIMATOR_STATUS flags.
    pub estimator_flags: Option<u16>,
    pub battery_voltage_v: Option<f64>,
    pub battery_remaining_pct: Option<i8>,
}
