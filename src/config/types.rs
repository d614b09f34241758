//! The typed configuration: one struct per `config.toml` section. The default `config.toml` at the
//! repository root documents every field; keep the two in step. Unknown keys are rejected so a
//! typo never silently falls back to a default. Serialize is for the flight log, which keeps the
//! config in force (`flightlog`).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub link: LinkConfig,
    pub vio: VioConfig,
    pub offboard: OffboardConfig,
    pub ekf2: Ekf2Config,
    pub mission: MissionConfig,
    pub control: ControlConfig,
    pub vision: VisionConfig,
    pub arm: ArmConfig,
    pub grasp: GraspConfig,
    pub log: LogConfig,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    pub address: String,
    pub sysid: u8,
    pub compid: u8,
    pub autopilot_sysid: u8,
    pub autopilot_compid: u8,
    pub heartbeat_hz: f64,
    pub link_timeout_s: f64,
    pub heartbeat_timeout_s: f64,
    pub command_timeout_s: f64,
    pub command_attempts: u32,
    pub param_timeout_s: f64,
    pub param_attempts: u32,
    pub timesync_hz: f64,
    pub signing: SigningConfig,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SigningConfig {
    pub enabled: bool,
    pub key_file: String,
    pub link_id: u8,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum VioInputFrame {
    /// World ENU, body FLU (ROS / VINS-mono, the paper's convention).
    EnuFlu,
    /// World NED, body FRD (PX4's convention).
    NedFrd,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum VioOutput {
    Odometry,
    VisionPositionEstimate,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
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
    /// Only ODOMETRY from this MAVLink system id is used; 0 = any. Optional (`OPTIONAL_KEYS`).
    #[serde(default)]
    pub source_sysid: u8,
    /// Lets `address` listen beyond loopback (VIO on another computer). Optional.
    #[serde(default)]
    pub allow_remote: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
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

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Ekf2Config {
    pub apply: bool,
    pub ev_ctrl: i32,
    pub hgt_ref: i32,
    pub ev_delay_ms: f64,
    pub of_loss_t_s: f64,
    pub obl_rc_act: i32,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MissionConfig {
    pub takeoff_alt_m: f64,
    pub hover_s: f64,
    pub position_tolerance_m: f64,
    pub phase_timeout_s: f64,
    pub shutdown_land_s: f64,
}

/// `[grasp]`: the grasp mission (mission start --kind grasp); see src/mission/grasp.rs.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GraspConfig {
    pub camera_pos_frd_m: [f64; 3],
    pub camera_tilt_down_deg: f64,
    pub camera_latency_ms: f64,
    pub search_alt_m: f64,
    pub search_path_m: Vec<[f64; 2]>,
    pub search_speed_mps: f64,
    pub align_speed_mps: f64,
    pub standoff_m: f64,
    pub creep_speed_mps: f64,
    pub settle_tol_m: f64,
    pub settle_speed_mps: f64,
    pub settle_s: f64,
    pub grasp_tol_m: f64,
    pub reach_tol_m: f64,
    pub approach_back_m: f64,
    pub lift_m: f64,
    pub drop_m: [f64; 2],
    pub drop_alt_m: f64,
    pub max_attempts: u32,
    pub lost_target_s: f64,
    pub min_hold_alt_m: f64,
    pub stale_vehicle_s: f64,
    pub track_window_s: f64,
    pub track_min_observations: usize,
    pub track_gate_m: f64,
    pub track_max_age_s: f64,
    pub track_axis_gate_deg: f64,
    pub timeouts: GraspTimeoutsConfig,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GraspTimeoutsConfig {
    pub search_s: f64,
    pub align_s: f64,
    pub settle_s: f64,
    pub reach_s: f64,
    pub close_s: f64,
    pub lift_s: f64,
    pub to_drop_s: f64,
    pub release_s: f64,
    pub return_s: f64,
    pub stow_s: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    pub socket_path: String,
    pub allowed_group: String,
    pub max_line_bytes: usize,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    pub level: String,
    pub target: String,
    /// Flight logs: a folder per mission under it; empty = off (`flightlog`).
    pub dir: String,
}

/// Inline detection (reference: `vision::settings` reads it; config.toml documents each field).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub enabled: bool,
    pub source: String,
    pub replay_period_s: f64,
    pub model: String,
    pub threads: usize,
    pub thread_nice: i32,
    pub score_threshold: f64,
    pub top_n: usize,
    pub nms_iou: f64,
    pub iou: String,
    pub vote: bool,
    pub reconnect_s: f64,
}

/// The arm and the DCS (reference: `arm::settings` turns it into the typed model and checks it;
/// config.toml documents each field).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    pub enabled: bool,
    pub bus_port: String,
    pub gy53_port: String,
    pub gy53_baud: u32,
    pub bus_echo: String,
    pub bus_timeout_ms: f64,
    pub bus_tries: u32,
    pub gy53_mode: String,
    pub control_hz: f64,
    pub dcs: bool,
    pub shoulder_id: u8,
    pub elbow_id: u8,
    pub wrist_id: u8,
    pub slider_id: u8,
    pub gripper_id: u8,
    pub base_frd_m: [f64; 3],
    pub l1_m: f64,
    pub l2_m: f64,
    pub shoulder_zero_rad: f64,
    pub elbow_zero_rad: f64,
    pub wrist_zero_rad: f64,
    pub shoulder_direction: i8,
    pub elbow_direction: i8,
    pub wrist_direction: i8,
    pub shoulder_limits_rad: [f64; 2],
    pub elbow_limits_rad: [f64; 2],
    pub wrist_limits_rad: [f64; 2],
    pub max_joint_speed_rad_s: f64,
    pub reach_tolerance_deg: f64,
    pub settle_timeout_s: f64,
    pub joint_kp: f64,
    pub joint_ki: f64,
    pub joint_kd: f64,
    pub joint_max_correction_deg: f64,
    pub gripper_open_units: u16,
    pub gripper_closed_units: u16,
    pub gripper_move_ms: u16,
    pub gripper_hold_margin_units: u16,
    pub link1_mass_kg: f64,
    pub link1_cog_m: [f64; 3],
    pub link2_mass_kg: f64,
    pub link2_cog_m: [f64; 3],
    pub battery_mass_kg: f64,
    pub vehicle_mass_kg: f64,
    pub object_mass_kg: f64,
    pub slider_direction: i8,
    pub slider_limits_m: [f64; 2],
    pub slider_max_speed_mps: f64,
    pub slider_share: f64,
    pub gy53_zero_m: f64,
    pub gy53_stale_after_s: f64,
    pub slider_kp: f64,
    pub slider_ki: f64,
    pub slider_kd: f64,
    pub hold_point_m: [f64; 2],
    pub grasp_point_m: [f64; 2],
    pub drop_point_m: [f64; 2],
    pub flow_profile: Vec<[f64; 2]>,
    pub flow_strong_mps: f64,
    pub rotor_plane_z_m: f64,
    pub sweep_points_m: Vec<[f64; 2]>,
    pub sweep_wrist_deg: f64,
    pub sweep_dwell_s: f64,
}
