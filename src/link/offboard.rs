//! The offboard setpoint streamer and the companion-side position loop.

use nalgebra::Vector3;

/// What the streamer sends; it repeats the latest at `rate_hz`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// PX4 closes the position loop (type mask position + yaw, 2552).
    Position { p_ned_m: Vector3<f64>, yaw_rad: f64 },
    /// Velocity + yaw (type mask 2503).
    Velocity { v_ned_mps: Vector3<f64>, yaw_rad: f64 },
    /// The paper's split: the companion runs the position PID and sends velocity setpoints
    /// (limited by `[offboard]`), PX4 runs the velocity loop.
    CompanionPosition { p_ned_m: Vector3<f64>, yaw_rad: f64 },
}

/// Handle to the streamer task (part of [`super::Link`]).
pub struct Offboard {
    _private: (),
}

impl Offboard {
    /// Replaces the setpoint the streamer repeats.
    pub fn set(&self, setpoint: Setpoint) {
        let _ = setpoint;
        todo!()
    }
    /// Starts streaming (the latest setpoint, or hold-current-position if none).
    pub fn start(&self) {
        todo!()
    }
    /// Stops streaming (PX4 then holds for COM_FAIL_ACT_T and applies COM_OBL_RC_ACT if in offboard).
    pub fn stop(&self) {
        todo!()
    }
    pub fn is_streaming(&self) -> bool {
        todo!()
    }
    /// How long the stream has been running without a gap; the mission waits for `prestream_s`.
    pub fn streaming_for(&self) -> std::time::Duration {
        todo!()
    }
}
