//! The typed configuration: one struct per `config.toml` section. The default `config.toml` at the
//! repository root documents every field; keep the two in step. Unknown keys are rejected so a
//! typo never silently falls back to a default.

use serde::Deserialize;

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub link: LinkConfig,
    pub vio: VioConfig,
    pub offboard: OffboardConfig,
    pub ekf2: Ekf2Config,
    pub mission: MissionConfig,
    pub control: ControlConfig,
    pub vision: VisionConfig,
    pub log: LogConfig,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    pub address: String,
    pub sysid: u8,
    pub compid: u8,
    pub autopilot_sysid: u8,
    pub autopilot_compid: u8,
    pub heartbeat_hz: f64,
    pub link_timeout_s: f64,
    pub command_timeout_s: f64,
    pub command_attempts: u32,
    pub param_timeout_s: f64,
    pub param_attempts: u32,
    pub timesync_hz: f64,
    pub signing: SigningConfig,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SigningConfig {
    pub enabled: bool,
    pub key_file: String,
    pub link_id: u8,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum VioInputFrame {
    /// World ENU, body FLU (ROS / VINS-mono, the paper's convention).
    EnuFlu,
    /// World NED, body FRD (PX4's convention).
    NedFrd,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum VioOutput {
    Odometry,
    VisionPositionEstimate,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VioConfig {
    pub address: String,
    pub input_frame: VioInputFrame,
    pub output: VioOutput,
    pub position_variance_m2: f64,
    pub orientation_variance_rad2: f64,
    pub min_rate_hz: f64,
    pub stale_after_s: f64,
    pub reset_jump_m: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OffboardConfig {
    pub rate_hz: f64,
    pub prestream_s: f64,
    pub pos_kp_xy: f64,
    pub pos_ki_xy: f64,
    pub pos_kd_xy: f64,
    pub pos_kp_z: f64,
    pub pos_ki_z: f64,
    pub pos_kd_z: f64,
    pub max_vel_xy_mps: f64,
    pub max_vel_up_mps: f64,
    pub max_vel_down_mps: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Ekf2Config {
    pub apply: bool,
    pub ev_ctrl: i32,
    pub hgt_ref: i32,
    pub ev_delay_ms: f64,
    pub of_loss_t_s: f64,
    pub obl_rc_act: i32,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MissionConfig {
    pub takeoff_alt_m: f64,
    pub hover_s: f64,
    pub position_tolerance_m: f64,
    pub phase_timeout_s: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    pub socket_path: String,
    pub allowed_group: String,
    pub max_line_bytes: usize,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    pub level: String,
    pub target: String,
}

/// Inline detection (reference: `vision::settings` reads it; config.toml documents each field).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub enabled: bool,
    pub source: String,
    pub replay_period_s: f64,
    pub model: String,
    pub threads: usize,
    pub score_threshold: f64,
    pub top_n: usize,
    pub nms_iou: f64,
    pub iou: String,
    pub vote: bool,
    pub reconnect_s: f64,
}
