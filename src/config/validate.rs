//! Range and consistency checks on a [`Config`] that deserialized: what serde's types cannot say
//! (a rate must be positive, compid must not be 1, an address must have a known form). Every
//! rule reports the dotted key it is about, so the loader can add the line.

use super::address::{parse_address, Address};
use super::Config;

/// PX4 sends HEARTBEAT at 1 Hz on every MAVLink instance, whatever our own rate.
const PX4_HEARTBEAT_PERIOD_S: f64 = 1.0;

/// One failed rule: the dotted key path and what is wrong with its value.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    pub path: String,
    pub message: String,
}

struct Rules(Vec<Violation>);

impl Rules {
    fn fail(&mut self, path: &str, message: impl Into<String>) {
        self.0.push(Violation {
            path: path.to_string(),
            message: message.into(),
        });
    }
    fn positive(&mut self, path: &str, value: f64) {
        if !(value.is_finite() && value > 0.0) {
            self.fail(path, format!("must be a finite number > 0, got {value}"));
        }
    }
    fn non_negative(&mut self, path: &str, value: f64) {
        if !(value.is_finite() && value >= 0.0) {
            self.fail(path, format!("must be a finite number >= 0, got {value}"));
        }
    }
    fn at_least_one(&mut self, path: &str, value: u32) {
        if value < 1 {
            self.fail(path, format!("must be at least 1, got {value}"));
        }
    }
    fn address(&mut self, path: &str, value: &str) {
        if let Err(message) = parse_address(value) {
            self.fail(path, message);
        }
    }
}

pub fn validate(cfg: &Config) -> Vec<Violation> {
    let mut r = Rules(Vec::new());

    let link = &cfg.link;
    r.address("link.address", &link.address);
    if link.sysid == 0 {
        r.fail("link.sysid", "must be 1..=255 (0 is the broadcast id)");
    }
    if link.compid == 0 {
        r.fail("link.compid", "must be 1..=255 (0 is the broadcast id)");
    }
    if link.compid == 1 {
        r.fail(
            "link.compid",
            "must not be 1: PX4 drops commands from its own component id (use 191)",
        );
    }
    if link.autopilot_sysid == 0 {
        r.fail("link.autopilot_sysid", "must be 1..=255");
    }
    if link.compid != 1
        && link.sysid == link.autopilot_sysid
        && link.compid == link.autopilot_compid
    {
        r.fail(
            "link.compid",
            format!(
                "equals link.autopilot_compid ({}) on the same system",
                link.autopilot_compid
            ),
        );
    }
    r.positive("link.heartbeat_hz", link.heartbeat_hz);
    r.positive("link.link_timeout_s", link.link_timeout_s);
    r.positive("link.heartbeat_timeout_s", link.heartbeat_timeout_s);
    if link.heartbeat_timeout_s.is_finite() && link.heartbeat_timeout_s <= PX4_HEARTBEAT_PERIOD_S {
        // PX4 sends its heartbeat at 1 Hz; a timeout within one period flaps.
        r.fail(
            "link.heartbeat_timeout_s",
            format!(
                "{} s is not longer than PX4's heartbeat period ({PX4_HEARTBEAT_PERIOD_S} s)",
                link.heartbeat_timeout_s
            ),
        );
    }
    if link.link_timeout_s.is_finite()
        && link.heartbeat_timeout_s.is_finite()
        && link.link_timeout_s > link.heartbeat_timeout_s
    {
        r.fail(
            "link.link_timeout_s",
            format!(
                "{} s is longer than link.heartbeat_timeout_s ({} s): silence would never be the first sign",
                link.link_timeout_s, link.heartbeat_timeout_s
            ),
        );
    }
    r.positive("link.command_timeout_s", link.command_timeout_s);
    r.at_least_one("link.command_attempts", link.command_attempts);
    r.positive("link.param_timeout_s", link.param_timeout_s);
    r.at_least_one("link.param_attempts", link.param_attempts);
    r.positive("link.timesync_hz", link.timesync_hz);
    if link.signing.enabled && link.signing.key_file.trim().is_empty() {
        r.fail(
            "link.signing.key_file",
            "must be set when link.signing.enabled = true",
        );
    }

    let vio = &cfg.vio;
    r.address("vio.address", &vio.address);
    r.positive("vio.position_variance_m2", vio.position_variance_m2);
    r.positive(
        "vio.orientation_variance_rad2",
        vio.orientation_variance_rad2,
    );
    r.positive("vio.min_rate_hz", vio.min_rate_hz);
    r.positive("vio.stale_after_s", vio.stale_after_s);
    r.positive("vio.reset_jump_m", vio.reset_jump_m);
    if let Ok(Address::UdpIn(bind) | Address::TcpIn(bind)) = parse_address(&vio.address) {
        if !bind.ip().is_loopback() && !vio.allow_remote {
            r.fail(
                "vio.address",
                format!(
                    "'{}' listens beyond loopback, so any host that reaches it could steer \
                     EKF2's position; listen on 127.0.0.1, or set vio.allow_remote = true \
                     (and vio.source_sysid) for a VIO on another computer",
                    vio.address
                ),
            );
        }
    }

    let ob = &cfg.offboard;
    r.positive("offboard.rate_hz", ob.rate_hz);
    if ob.rate_hz.is_finite() && ob.rate_hz > 0.0 && ob.rate_hz < 2.0 {
        r.fail(
            "offboard.rate_hz",
            format!("{} Hz is under PX4's 2 Hz minimum", ob.rate_hz),
        );
    }
    r.non_negative("offboard.prestream_s", ob.prestream_s);
    for (path, v) in [
        ("offboard.pos_kp_xy", ob.pos_kp_xy),
        ("offboard.pos_ki_xy", ob.pos_ki_xy),
        ("offboard.pos_kd_xy", ob.pos_kd_xy),
        ("offboard.pos_kp_z", ob.pos_kp_z),
        ("offboard.pos_ki_z", ob.pos_ki_z),
        ("offboard.pos_kd_z", ob.pos_kd_z),
    ] {
        r.non_negative(path, v);
    }
    r.positive("offboard.max_vel_xy_mps", ob.max_vel_xy_mps);
    r.positive("offboard.max_vel_up_mps", ob.max_vel_up_mps);
    r.positive("offboard.max_vel_down_mps", ob.max_vel_down_mps);

    let ekf = &cfg.ekf2;
    if !(0..=15).contains(&ekf.ev_ctrl) {
        r.fail(
            "ekf2.ev_ctrl",
            format!("must be a bitmask in 0..=15, got {}", ekf.ev_ctrl),
        );
    }
    if !(0..=3).contains(&ekf.hgt_ref) {
        r.fail(
            "ekf2.hgt_ref",
            format!(
                "must be 0 baro, 1 GPS, 2 range or 3 vision, got {}",
                ekf.hgt_ref
            ),
        );
    }
    if !(ekf.ev_delay_ms.is_finite() && (0.0..=300.0).contains(&ekf.ev_delay_ms)) {
        r.fail(
            "ekf2.ev_delay_ms",
            format!(
                "must be in 0..=300 ms (PX4's range), got {}",
                ekf.ev_delay_ms
            ),
        );
    }
    r.positive("ekf2.of_loss_t_s", ekf.of_loss_t_s);
    if !(0..=7).contains(&ekf.obl_rc_act) {
        r.fail(
            "ekf2.obl_rc_act",
            format!("must be in 0..=7, got {}", ekf.obl_rc_act),
        );
    }

    let m = &cfg.mission;
    r.positive("mission.takeoff_alt_m", m.takeoff_alt_m);
    r.non_negative("mission.hover_s", m.hover_s);
    r.positive("mission.position_tolerance_m", m.position_tolerance_m);
    r.positive("mission.phase_timeout_s", m.phase_timeout_s);
    r.positive("mission.shutdown_land_s", m.shutdown_land_s);

    let g = &cfg.grasp;
    for (i, v) in g.camera_pos_frd_m.iter().enumerate() {
        if !v.is_finite() {
            r.fail(
                &format!("grasp.camera_pos_frd_m[{i}]"),
                format!("must be finite, got {v}"),
            );
        }
    }
    if !(g.camera_tilt_down_deg.is_finite() && (-90.0..=90.0).contains(&g.camera_tilt_down_deg)) {
        r.fail(
            "grasp.camera_tilt_down_deg",
            format!("must be within -90..=90, got {}", g.camera_tilt_down_deg),
        );
    }
    r.positive("grasp.search_alt_m", g.search_alt_m);
    r.positive("grasp.drop_alt_m", g.drop_alt_m);
    if g.search_path_m.is_empty() {
        r.fail("grasp.search_path_m", "needs at least one point");
    }
    for (i, p) in g.search_path_m.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            r.fail(
                &format!("grasp.search_path_m[{i}]"),
                format!("must be finite, got {p:?}"),
            );
        }
    }
    if !g.drop_m.iter().all(|v| v.is_finite()) {
        r.fail(
            "grasp.drop_m",
            format!("must be finite, got {:?}", g.drop_m),
        );
    }
    for (key, v) in [
        ("search_speed_mps", g.search_speed_mps),
        ("align_speed_mps", g.align_speed_mps),
        ("settle_tol_m", g.settle_tol_m),
        ("creep_speed_mps", g.creep_speed_mps),
        ("settle_speed_mps", g.settle_speed_mps),
        ("grasp_tol_m", g.grasp_tol_m),
        ("reach_tol_m", g.reach_tol_m),
        ("lost_target_s", g.lost_target_s),
        ("min_hold_alt_m", g.min_hold_alt_m),
        ("stale_vehicle_s", g.stale_vehicle_s),
        ("track_window_s", g.track_window_s),
        ("track_gate_m", g.track_gate_m),
        ("track_max_age_s", g.track_max_age_s),
    ] {
        r.positive(&format!("grasp.{key}"), v);
    }
    for (key, v) in [
        ("settle_s", g.settle_s),
        ("approach_back_m", g.approach_back_m),
        ("standoff_m", g.standoff_m),
        ("lift_m", g.lift_m),
        ("camera_latency_ms", g.camera_latency_ms),
    ] {
        r.non_negative(&format!("grasp.{key}"), v);
    }
    r.at_least_one("grasp.max_attempts", g.max_attempts);
    if !(g.track_axis_gate_deg > 0.0 && g.track_axis_gate_deg <= 90.0) {
        r.fail(
            "grasp.track_axis_gate_deg",
            format!(
                "must be in (0, 90] (an axis is never more than 90° off another), got {}",
                g.track_axis_gate_deg
            ),
        );
    }
    if g.track_min_observations < 1 {
        r.fail("grasp.track_min_observations", "must be at least 1, got 0");
    }
    if g.track_max_age_s.is_finite() && g.track_max_age_s > g.track_window_s {
        r.fail(
            "grasp.track_max_age_s",
            format!(
                "{} s is longer than grasp.track_window_s ({} s): the window forgets first",
                g.track_max_age_s, g.track_window_s
            ),
        );
    }
    let t = &g.timeouts;
    for (key, v) in [
        ("search_s", t.search_s),
        ("align_s", t.align_s),
        ("settle_s", t.settle_s),
        ("reach_s", t.reach_s),
        ("close_s", t.close_s),
        ("lift_s", t.lift_s),
        ("to_drop_s", t.to_drop_s),
        ("release_s", t.release_s),
        ("return_s", t.return_s),
        ("stow_s", t.stow_s),
    ] {
        r.positive(&format!("grasp.timeouts.{key}"), v);
    }
    if g.settle_s.is_finite() && t.settle_s.is_finite() && g.settle_s >= t.settle_s {
        r.fail(
            "grasp.settle_s",
            format!(
                "{} s is not shorter than grasp.timeouts.settle_s ({} s): it could never settle",
                g.settle_s, t.settle_s
            ),
        );
    }

    let c = &cfg.control;
    if c.max_line_bytes < 64 {
        r.fail(
            "control.max_line_bytes",
            format!("must be at least 64, got {}", c.max_line_bytes),
        );
    }
    if c.allowed_group.contains(['\0', ':', '\n']) {
        r.fail(
            "control.allowed_group",
            format!("'{}' is not a group name", c.allowed_group),
        );
    }

    for (path, message) in crate::vision::settings::check(&cfg.vision) {
        r.fail(path, message);
    }
    for (path, message) in crate::arm::settings::check(&cfg.arm) {
        r.fail(&path, message);
    }

    let log = &cfg.log;
    if let Err(e) = super::log_filter(&log.level) {
        r.fail("log.level", e);
    }
    if !matches!(log.target.as_str(), "auto" | "stderr" | "journald") {
        r.fail(
            "log.target",
            format!("'{}' is not one of auto, stderr, journald", log.target),
        );
    }
    // Relative to what? Under systemd the working directory is /, so only an absolute path says
    // where the flights go.
    if !log.dir.is_empty() && (!log.dir.starts_with('/') || log.dir.contains('\0')) {
        r.fail(
            "log.dir",
            format!(
                "'{}' is not an absolute path (or \"\" for no flight logs)",
                log.dir
            ),
        );
    }
    r.0
}
