//! `[arm]` of the config into the typed [`ArmModel`] the controller, the planner and the task
//! use, with every problem named by its key. The named points are checked here — reachable, and
//! outside the strong downwash — so a bad grasp point is refused when the daemon starts, not when
//! the arm is already over the bottle.

use std::time::Duration;

use firmware_bridge::driver::Echo;
use nalgebra::Vector3;

use super::cog::{LinkMass, MassModel};
use super::kinematics::{ArmGeometry, ArmPoint, PlanarJoints};
use super::pid::PidGains;
use super::servo_map::JointServo;
use super::trajectory::SpeedLimits;
use super::workspace::{check_point, FlowMap, FlowProfile, NamedPoint};
use crate::config::ArmConfig;

#[derive(Debug, Clone, PartialEq)]
pub struct GripperServo {
    pub id: u8,
    pub open_units: u16,
    pub closed_units: u16,
    pub move_ms: u16,
    pub hold_margin_units: u16,
}

impl GripperServo {
    /// After a close: the fingers stopped at `units`, at least `hold_margin_units` short of closed
    /// (towards open), so an object is between them. A servo read past closed (the wrong side)
    /// holds nothing.
    pub fn holds(&self, units: i16) -> bool {
        let (open, closed) = (i32::from(self.open_units), i32::from(self.closed_units));
        let toward_open = (i32::from(units) - closed) * (open - closed).signum();
        toward_open >= i32::from(self.hold_margin_units)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct SliderParams {
    pub id: u8,
    pub direction: f64,
    pub limits_m: (f64, f64),
    pub max_speed_mps: f64,
    pub zero_distance_m: f64,
    pub stale_after_s: f64,
    pub gains: PidGains,
}

/// One step of the arm-sweep mission.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepStep {
    pub point: ArmPoint,
    pub wrist_rad: f64,
}

/// The GY-53 ranging modes (devices.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gy53Mode {
    Long,
    Fast,
    Precise,
    General,
}

#[derive(Debug, Clone, PartialEq)]
pub struct BusSettings {
    pub port: String,
    pub echo: Echo,
    pub timeout: Duration,
    pub tries: u32,
    pub gy53_port: String,
    pub gy53_baud: u32,
    pub gy53_mode: Gy53Mode,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ArmModel {
    pub geometry: ArmGeometry,
    pub masses: MassModel,
    pub flow: FlowMap,
    pub shoulder: JointServo,
    pub elbow: JointServo,
    pub wrist: JointServo,
    pub gripper: GripperServo,
    pub slider: SliderParams,
    pub dcs: bool,
    pub joint_gains: PidGains,
    pub limits: SpeedLimits,
    pub period_s: f64,
    pub reach_tolerance_rad: f64,
    pub settle_timeout_s: f64,
    pub object_kg: f64,
    pub hold: ArmPoint,
    pub hold_joints: PlanarJoints,
    pub grasp: ArmPoint,
    pub drop: ArmPoint,
    pub sweep: Vec<SweepStep>,
    pub sweep_dwell_s: f64,
    pub bus: BusSettings,
}

/// Every problem with `[arm]`, as (dotted key, message).
pub fn check(c: &ArmConfig) -> Vec<(String, String)> {
    match model(c) {
        Ok(_) => Vec::new(),
        Err(problems) => problems,
    }
}

struct Problems(Vec<(String, String)>);

impl Problems {
    fn fail(&mut self, key: &str, message: impl Into<String>) {
        self.0.push((format!("arm.{key}"), message.into()));
    }
    fn positive(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v > 0.0) {
            self.fail(key, format!("must be a finite number > 0, got {v}"));
        }
    }
    fn non_negative(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v >= 0.0) {
            self.fail(key, format!("must be a finite number >= 0, got {v}"));
        }
    }
    fn finite(&mut self, key: &str, v: &[f64]) {
        if v.iter().any(|x| !x.is_finite()) {
            self.fail(key, format!("must be finite numbers, got {v:?}"));
        }
    }
    fn range(&mut self, key: &str, v: [f64; 2]) -> (f64, f64) {
        if !(v[0].is_finite() && v[1].is_finite() && v[0] < v[1]) {
            self.fail(
                key,
                format!("must be [low, high] with low < high, got {v:?}"),
            );
        }
        (v[0], v[1])
    }
    fn direction(&mut self, key: &str, v: i8) -> f64 {
        if v != 1 && v != -1 {
            self.fail(key, format!("must be 1 or -1, got {v}"));
        }
        f64::from(v)
    }
    fn id(&mut self, key: &str, v: u8) {
        if v > firmware_bridge::lx::MAX_SERVO_ID {
            self.fail(
                key,
                format!("must be a servo id 0..=253 (254 is broadcast), got {v}"),
            );
        }
    }
    fn units(&mut self, key: &str, v: u16) {
        if v > 1000 {
            self.fail(key, format!("must be a position 0..=1000, got {v}"));
        }
    }
}

/// The typed model, or every problem found.
pub fn model(c: &ArmConfig) -> Result<ArmModel, Vec<(String, String)>> {
    let mut p = Problems(Vec::new());
    let echo = match c.bus_echo.as_str() {
        "expect" => Echo::Expect,
        "ignore" => Echo::Ignore,
        other => {
            p.fail(
                "bus_echo",
                format!("must be \"expect\" or \"ignore\", got \"{other}\""),
            );
            Echo::Ignore
        }
    };
    let gy53_mode = match c.gy53_mode.as_str() {
        "long" => Gy53Mode::Long,
        "fast" => Gy53Mode::Fast,
        "precise" => Gy53Mode::Precise,
        "general" => Gy53Mode::General,
        other => {
            p.fail(
                "gy53_mode",
                format!("must be \"long\", \"fast\", \"precise\" or \"general\", got \"{other}\""),
            );
            Gy53Mode::General
        }
    };
    if !matches!(c.gy53_baud, 9600 | 115_200) {
        p.fail(
            "gy53_baud",
            format!("the GY-53 speaks 9600 or 115200 baud, got {}", c.gy53_baud),
        );
    }
    if c.enabled && c.bus_port.is_empty() {
        p.fail(
            "bus_port",
            "must name the servo bus's serial port when the arm is enabled",
        );
    }
    if c.enabled && c.dcs && c.gy53_port.is_empty() {
        p.fail(
            "gy53_port",
            "must name the GY-53's serial port when the arm and the DCS are enabled",
        );
    }
    p.positive("bus_timeout_ms", c.bus_timeout_ms);
    if c.bus_tries < 1 {
        p.fail("bus_tries", "must be at least 1");
    }
    p.positive("control_hz", c.control_hz);
    if c.control_hz > 100.0 {
        p.fail(
            "control_hz",
            format!(
                "must be <= 100: each tick reads three servos, got {}",
                c.control_hz
            ),
        );
    }
    let ids = [
        ("shoulder_id", c.shoulder_id),
        ("elbow_id", c.elbow_id),
        ("wrist_id", c.wrist_id),
        ("slider_id", c.slider_id),
        ("gripper_id", c.gripper_id),
    ];
    for (i, (k, id)) in ids.iter().enumerate() {
        p.id(k, *id);
        if let Some((other, _)) = ids[..i].iter().find(|(_, o)| o == id) {
            p.fail(
                k,
                format!("servo id {id} is also {other}: each servo needs its own id"),
            );
        }
    }
    p.finite("base_frd_m", &c.base_frd_m);
    p.positive("l1_m", c.l1_m);
    p.positive("l2_m", c.l2_m);
    for (k, v) in [
        ("shoulder_zero_rad", c.shoulder_zero_rad),
        ("elbow_zero_rad", c.elbow_zero_rad),
        ("wrist_zero_rad", c.wrist_zero_rad),
        ("rotor_plane_z_m", c.rotor_plane_z_m),
        ("sweep_wrist_deg", c.sweep_wrist_deg),
        ("joint_kp", c.joint_kp),
        ("joint_ki", c.joint_ki),
        ("joint_kd", c.joint_kd),
        ("slider_kp", c.slider_kp),
        ("slider_ki", c.slider_ki),
        ("slider_kd", c.slider_kd),
        ("gy53_zero_m", c.gy53_zero_m),
    ] {
        p.finite(k, &[v]);
    }
    let sdir = p.direction("shoulder_direction", c.shoulder_direction);
    let edir = p.direction("elbow_direction", c.elbow_direction);
    let wdir = p.direction("wrist_direction", c.wrist_direction);
    let slider_dir = p.direction("slider_direction", c.slider_direction);
    let slim = p.range("shoulder_limits_rad", c.shoulder_limits_rad);
    let elim = p.range("elbow_limits_rad", c.elbow_limits_rad);
    let wlim = p.range("wrist_limits_rad", c.wrist_limits_rad);
    if elim.0 < 0.0 || elim.1 > std::f64::consts::PI {
        p.fail(
            "elbow_limits_rad",
            format!(
                "must lie within [0, pi], the downward-elbow branch the IK solves, got {:?}",
                c.elbow_limits_rad
            ),
        );
    }
    let sl = p.range("slider_limits_m", c.slider_limits_m);
    if !(sl.0 < 0.0 && sl.1 > 0.0) {
        p.fail("slider_limits_m", "must include 0, the balanced position");
    }
    p.positive("max_joint_speed_rad_s", c.max_joint_speed_rad_s);
    p.positive("reach_tolerance_deg", c.reach_tolerance_deg);
    p.positive("settle_timeout_s", c.settle_timeout_s);
    p.non_negative("joint_max_correction_deg", c.joint_max_correction_deg);
    p.units("gripper_open_units", c.gripper_open_units);
    p.units("gripper_closed_units", c.gripper_closed_units);
    let travel = c.gripper_open_units.abs_diff(c.gripper_closed_units);
    if c.gripper_hold_margin_units == 0 || c.gripper_hold_margin_units >= travel {
        p.fail(
            "gripper_hold_margin_units",
            format!(
                "must be within 1..{travel} (the gripper's travel), got {}",
                c.gripper_hold_margin_units
            ),
        );
    }
    p.positive("link1_mass_kg", c.link1_mass_kg);
    p.positive("link2_mass_kg", c.link2_mass_kg);
    p.finite("link1_cog_m", &c.link1_cog_m);
    p.finite("link2_cog_m", &c.link2_cog_m);
    p.positive("battery_mass_kg", c.battery_mass_kg);
    p.positive("vehicle_mass_kg", c.vehicle_mass_kg);
    p.non_negative("object_mass_kg", c.object_mass_kg);
    p.positive("slider_max_speed_mps", c.slider_max_speed_mps);
    if !(c.slider_share.is_finite() && c.slider_share > 0.0 && c.slider_share <= 1.0) {
        p.fail(
            "slider_share",
            format!("must be in (0, 1], got {}", c.slider_share),
        );
    }
    p.positive("gy53_stale_after_s", c.gy53_stale_after_s);
    p.positive("flow_strong_mps", c.flow_strong_mps);
    p.non_negative("sweep_dwell_s", c.sweep_dwell_s);
    let profile = match FlowProfile::new(&c.flow_profile) {
        Ok(f) => Some(f),
        Err(e) => {
            p.fail("flow_profile", e.to_string());
            None
        }
    };
    if !p.0.is_empty() {
        return Err(p.0);
    }
    let Some(profile) = profile else {
        return Err(p.0);
    };

    let geometry = ArmGeometry {
        l1_m: c.l1_m,
        l2_m: c.l2_m,
        shoulder_limits_rad: slim,
        elbow_limits_rad: elim,
    };
    let base = Vector3::from(c.base_frd_m);
    let flow = FlowMap {
        profile,
        strong_mps: c.flow_strong_mps,
        rotor_plane_z_m: c.rotor_plane_z_m,
    };
    let pt = |v: [f64; 2]| ArmPoint::new(v[0], v[1]);
    let (hold, grasp, drop) = (pt(c.hold_point_m), pt(c.grasp_point_m), pt(c.drop_point_m));
    let mut hold_joints = None;
    for (key, name, point) in [
        ("hold_point_m", "hold", hold),
        ("grasp_point_m", "grasp", grasp),
        ("drop_point_m", "drop", drop),
    ] {
        match check_point(&geometry, &base, &flow, &NamedPoint { name, point }) {
            Ok(q) if name == "hold" => hold_joints = Some(q),
            Ok(_) => {}
            Err(why) => p.fail(key, why),
        }
    }
    let servo = |id, zero_rad, direction, limits_rad| JointServo {
        id,
        zero_rad,
        direction,
        limits_rad,
    };
    let shoulder = servo(c.shoulder_id, c.shoulder_zero_rad, sdir, slim);
    let elbow = servo(c.elbow_id, c.elbow_zero_rad, edir, elim);
    let wrist = servo(c.wrist_id, c.wrist_zero_rad, wdir, wlim);
    // every joint's limits must be reachable by its servo, or a planned move fails half-way
    for (key, s) in [
        ("shoulder_limits_rad", &shoulder),
        ("elbow_limits_rad", &elbow),
        ("wrist_limits_rad", &wrist),
    ] {
        for q in [s.limits_rad.0, s.limits_rad.1] {
            if let Err(e) = s.units(q) {
                p.fail(
                    key,
                    format!("{e}: the limits must lie within the servo's 240° (check the zero)"),
                );
            }
        }
    }
    let mut sweep = Vec::new();
    for (i, v) in c.sweep_points_m.iter().enumerate() {
        let point = pt(*v);
        if let Err(e) = geometry.inverse(point) {
            p.fail("sweep_points_m", format!("point {i}: {e}"));
        }
        let last = i + 1 == c.sweep_points_m.len();
        sweep.push(SweepStep {
            point,
            wrist_rad: if last {
                c.sweep_wrist_deg.to_radians()
            } else {
                0.0
            },
        });
    }
    if let Some(last) = sweep.last() {
        if let Err(e) = wrist.units(last.wrist_rad) {
            p.fail("sweep_wrist_deg", e.to_string());
        }
    }
    let (Some(hold_joints), true) = (hold_joints, p.0.is_empty()) else {
        return Err(p.0);
    };
    let masses = MassModel {
        base_frd_m: base,
        l1_m: c.l1_m,
        l2_m: c.l2_m,
        link1: LinkMass {
            mass_kg: c.link1_mass_kg,
            cog_link_m: Vector3::from(c.link1_cog_m),
        },
        link2: LinkMass {
            mass_kg: c.link2_mass_kg,
            cog_link_m: Vector3::from(c.link2_cog_m),
        },
        battery_kg: c.battery_mass_kg,
        vehicle_kg: c.vehicle_mass_kg,
        reference: hold_joints,
    };
    Ok(ArmModel {
        geometry,
        masses,
        flow,
        shoulder,
        elbow,
        wrist,
        gripper: GripperServo {
            id: c.gripper_id,
            open_units: c.gripper_open_units,
            closed_units: c.gripper_closed_units,
            move_ms: c.gripper_move_ms,
            hold_margin_units: c.gripper_hold_margin_units,
        },
        slider: SliderParams {
            id: c.slider_id,
            direction: slider_dir,
            limits_m: sl,
            max_speed_mps: c.slider_max_speed_mps,
            zero_distance_m: c.gy53_zero_m,
            stale_after_s: c.gy53_stale_after_s,
            gains: PidGains {
                kp: c.slider_kp,
                ki: c.slider_ki,
                kd: c.slider_kd,
                limit: c.slider_max_speed_mps,
            },
        },
        dcs: c.dcs,
        joint_gains: PidGains {
            kp: c.joint_kp,
            ki: c.joint_ki,
            kd: c.joint_kd,
            limit: c.joint_max_correction_deg.to_radians(),
        },
        limits: SpeedLimits {
            joint_rad_s: c.max_joint_speed_rad_s,
            slider_mps: c.slider_max_speed_mps,
            slider_share: c.slider_share,
            min_duration_s: 1.0 / c.control_hz,
        },
        period_s: 1.0 / c.control_hz,
        reach_tolerance_rad: c.reach_tolerance_deg.to_radians(),
        settle_timeout_s: c.settle_timeout_s,
        object_kg: c.object_mass_kg,
        hold,
        hold_joints,
        grasp,
        drop,
        sweep,
        sweep_dwell_s: c.sweep_dwell_s,
        bus: BusSettings {
            port: c.bus_port.clone(),
            echo,
            timeout: Duration::from_secs_f64(c.bus_timeout_ms / 1000.0),
            tries: c.bus_tries,
            gy53_port: c.gy53_port.clone(),
            gy53_baud: c.gy53_baud,
            gy53_mode,
        },
    })
}

/// The default config's arm model: the one fixture the arm's tests share.
#[cfg(test)]
pub(crate) fn default_model() -> ArmModel {
    let cfg = crate::config::parse(crate::config::DEFAULT_TOML).expect("default config");
    model(&cfg.arm).expect("default arm")
}

#[cfg(test)]
mod gripper_tests {
    use super::GripperServo;

    #[test]
    fn the_grasp_is_confirmed_by_where_the_fingers_stopped() {
        let mut g = GripperServo {
            id: 5,
            open_units: 700,
            closed_units: 300,
            move_ms: 400,
            hold_margin_units: 30,
        };
        assert!(!g.holds(300), "fully closed: empty");
        assert!(!g.holds(320));
        assert!(g.holds(330) && g.holds(450));
        assert!(!g.holds(250), "past closed");
        // a gripper that closes towards higher units
        (g.open_units, g.closed_units) = (300, 700);
        assert!(g.holds(650) && !g.holds(690) && !g.holds(720));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_arm() -> ArmConfig {
        crate::config::parse(crate::config::DEFAULT_TOML)
            .expect("default config")
            .arm
    }

    #[test]
    fn the_default_config_makes_a_model_with_the_hold_pose_balanced() {
        let m = model(&default_arm()).unwrap();
        assert!(
            (m.hold_joints.shoulder_rad - 0.5).abs() < 0.01,
            "{:?}",
            m.hold_joints
        );
        assert!(
            (m.hold_joints.elbow_rad - 2.55).abs() < 0.01,
            "{:?}",
            m.hold_joints
        );
        assert!(m.masses.battery_target_m(m.hold_joints, 0.0).abs() < 1e-12);
        assert_eq!(m.sweep.len(), 4);
        assert!((m.sweep[3].wrist_rad - 90f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn a_grasp_point_in_strong_flow_is_refused_at_start_up() {
        let mut c = default_arm();
        c.grasp_point_m = [0.15, 0.25];
        let problems = check(&c);
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].0, "arm.grasp_point_m");
        assert!(problems[0].1.contains("strong downwash"), "{problems:?}");
    }

    #[test]
    fn bad_values_are_named() {
        let mut c = default_arm();
        c.bus_echo = "sometimes".into();
        c.elbow_id = 1;
        c.slider_limits_m = [0.1, 0.2];
        c.drop_point_m = [0.9, 0.0];
        c.enabled = true;
        let keys: Vec<String> = check(&c).into_iter().map(|(k, _)| k).collect();
        for k in [
            "arm.bus_echo",
            "arm.elbow_id",
            "arm.slider_limits_m",
            "arm.bus_port",
            "arm.gy53_port",
        ] {
            assert!(keys.iter().any(|x| x == k), "{k} not in {keys:?}");
        }
        let mut c = default_arm();
        c.drop_point_m = [0.9, 0.0];
        let problems = check(&c);
        assert_eq!(problems[0].0, "arm.drop_point_m");
        assert!(problems[0].1.contains("out of reach"), "{problems:?}");
        // limits the servo cannot reach with its zero
        let mut c = default_arm();
        c.elbow_zero_rad = 0.0;
        let problems = check(&c);
        assert!(
            problems
                .iter()
                .any(|(k, m)| k == "arm.elbow_limits_rad" && m.contains("240")),
            "{problems:?}"
        );
    }
}
