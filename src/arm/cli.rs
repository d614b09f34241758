//! `aerograsp arm ...`: the arm's tools. `workspace` draws the flow-aware workspace map (the
//! paper's workspace figure) and checks the named points; `ik` solves one point; `cog` the
//! battery target of a pose — these open no port. `move` runs the arm task alone on the
//! configured ports (bring-up: the arm, the DCS and the GY-53 without a vehicle) and prints the
//! arm's report as JSON when the move has arrived.

use std::path::PathBuf;
use std::process::ExitCode;

use super::kinematics::{ArmPoint, PlanarJoints};
use super::settings::model;
use super::workspace::{arm_to_body_m, draw_map, sample, Flow, NamedPoint};

#[derive(Debug, clap::Args)]
pub struct ArmArgs {
    /// The config file (default: ./config.toml, then /etc/aerograsp/config.toml).
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    #[command(subcommand)]
    pub cmd: ArmCmd,
}

#[derive(Debug, clap::Subcommand)]
pub enum ArmCmd {
    /// Draw the workspace map: reachable points in weak (green) or strong (red) downwash, the
    /// grasp (purple), drop (blue) and hold (yellow) points as stars.
    Workspace {
        #[arg(long)]
        out: PathBuf,
        /// Joint sampling step (deg).
        #[arg(long, default_value_t = 2.0)]
        step_deg: f64,
    },
    /// The joint angles (downward elbow) for a point in the arm frame (x forward, y down, m).
    #[command(allow_negative_numbers = true)]
    Ik { x_m: f64, y_m: f64 },
    /// Move the grasp point to (x, y) in the arm frame (m) on the configured ports, with the DCS
    /// as configured; prints the arm's report as JSON once there. Point names: grasp, drop, hold.
    #[command(allow_negative_numbers = true)]
    Move {
        /// x_m y_m, or one of the named points.
        #[arg(num_args = 1..=2)]
        point: Vec<String>,
        #[arg(long, default_value_t = 0.0)]
        wrist_deg: f64,
        /// Overrides [arm] bus_port.
        #[arg(long)]
        bus_port: Option<String>,
        /// Overrides [arm] gy53_port.
        #[arg(long)]
        gy53_port: Option<String>,
        /// Stay this long after arriving (the DCS settles), then print.
        #[arg(long, default_value_t = 1.0)]
        settle_s: f64,
        /// Give up after this long (no reply, not reached).
        #[arg(long, default_value_t = 20.0)]
        timeout_s: f64,
    },
    /// The battery target (m along body x) for shoulder and elbow angles (deg).
    #[command(allow_negative_numbers = true)]
    Cog {
        shoulder_deg: f64,
        elbow_deg: f64,
        #[arg(long, default_value_t = 0.0)]
        payload_kg: f64,
    },
}

pub fn run(args: ArmArgs) -> ExitCode {
    let cfg =
        match crate::config::find(args.config.as_deref()).and_then(|p| crate::config::load(&p)) {
            Ok(mut c) => {
                if let ArmCmd::Move {
                    bus_port,
                    gy53_port,
                    ..
                } = &args.cmd
                {
                    if let Some(p) = bus_port {
                        c.arm.bus_port = p.clone();
                    }
                    if let Some(p) = gy53_port {
                        c.arm.gy53_port = p.clone();
                    }
                }
                c
            }
            Err(e) => {
                eprint!("{}", e.report());
                return ExitCode::FAILURE;
            }
        };
    let m = match model(&cfg.arm) {
        Ok(m) => m,
        Err(problems) => {
            for (k, msg) in problems {
                eprintln!("{k}: {msg}");
            }
            return ExitCode::FAILURE;
        }
    };
    match args.cmd {
        ArmCmd::Workspace { out, step_deg } => {
            if !(step_deg.is_finite() && step_deg >= 0.1) {
                eprintln!("arm workspace: --step-deg must be at least 0.1, got {step_deg}");
                return ExitCode::FAILURE;
            }
            let base = m.masses.base_frd_m;
            let samples = sample(&m.geometry, &base, &m.flow, step_deg.to_radians());
            let named = [
                NamedPoint {
                    name: "grasp",
                    point: m.grasp,
                },
                NamedPoint {
                    name: "drop",
                    point: m.drop,
                },
                NamedPoint {
                    name: "hold",
                    point: m.hold,
                },
            ];
            if let Err(e) = draw_map(&samples, &base, &m.flow, &named, &out) {
                eprintln!("arm workspace: {e}");
                return ExitCode::FAILURE;
            }
            let strong = samples.iter().filter(|s| s.flow == Flow::Strong).count();
            println!(
                "{}: {} reachable points, {} in weak flow (green), {} in strong flow (red)",
                out.display(),
                samples.len(),
                samples.len() - strong,
                strong
            );
            for n in named {
                let b = arm_to_body_m(&base, n.point);
                let (_, v) = m.flow.classify(&b);
                println!(
                    "  {:<5} {} (body x {:.3} m, z {:.3} m): flow {:.2} m/s, weak",
                    n.name, n.point, b.x, b.z, v
                );
            }
            ExitCode::SUCCESS
        }
        ArmCmd::Ik { x_m, y_m } => match m.geometry.inverse(ArmPoint::new(x_m, y_m)) {
            Ok(q) => {
                println!(
                    "{{\"shoulder_deg\": {:.3}, \"elbow_deg\": {:.3}, \"battery_target_m\": {:.4}}}",
                    q.shoulder_rad.to_degrees(),
                    q.elbow_rad.to_degrees(),
                    m.masses.battery_target_m(q, 0.0)
                );
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("{e}");
                ExitCode::FAILURE
            }
        },
        ArmCmd::Move {
            point,
            wrist_deg,
            settle_s,
            timeout_s,
            ..
        } => {
            let target = match point.as_slice() {
                [name] if name == "grasp" => m.grasp,
                [name] if name == "drop" => m.drop,
                [name] if name == "hold" => m.hold,
                [x, y] => match (x.parse::<f64>(), y.parse::<f64>()) {
                    (Ok(x), Ok(y)) => ArmPoint::new(x, y),
                    _ => {
                        eprintln!("arm move: '{x} {y}' is not two numbers (m)");
                        return ExitCode::FAILURE;
                    }
                },
                other => {
                    eprintln!("arm move: give x_m y_m, or grasp, drop or hold (got {other:?})");
                    return ExitCode::FAILURE;
                }
            };
            if m.bus.port.is_empty() || (m.dcs && m.bus.gy53_port.is_empty()) {
                eprintln!("arm move: needs [arm] bus_port (and gy53_port with the DCS on), or --bus-port/--gy53-port");
                return ExitCode::FAILURE;
            }
            if !(settle_s.is_finite()
                && settle_s >= 0.0
                && timeout_s.is_finite()
                && timeout_s > 0.0)
            {
                eprintln!("arm move: --settle-s must be >= 0 and --timeout-s > 0");
                return ExitCode::FAILURE;
            }
            match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt.block_on(move_once(
                    m,
                    target,
                    wrist_deg.to_radians(),
                    settle_s,
                    timeout_s,
                )),
                Err(e) => {
                    eprintln!("arm move: cannot start the runtime: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        ArmCmd::Cog {
            shoulder_deg,
            elbow_deg,
            payload_kg,
        } => {
            let q = PlanarJoints {
                shoulder_rad: shoulder_deg.to_radians(),
                elbow_rad: elbow_deg.to_radians(),
            };
            let cogs = m.masses.cogs_body_m(q);
            println!(
                "{{\"battery_target_m\": {:.5}, \"x_moment_kgm\": {:.6}, \"link1_frd_m\": [{:.5}, {:.5}, {:.5}], \"link2_frd_m\": [{:.5}, {:.5}, {:.5}]}}",
                m.masses.battery_target_m(q, payload_kg),
                m.masses.x_moment_kgm(q, payload_kg),
                cogs[0].x, cogs[0].y, cogs[0].z, cogs[1].x, cogs[1].y, cogs[1].z
            );
            ExitCode::SUCCESS
        }
    }
}

async fn move_once(
    m: super::ArmModel,
    target: ArmPoint,
    wrist_rad: f64,
    settle_s: f64,
    timeout_s: f64,
) -> ExitCode {
    use std::time::{Duration, Instant};
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let (token, mut done) = tokio::sync::mpsc::channel::<()>(1);
    let arm = super::spawn(m, stop_rx, token);
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    let result = async {
        // the arm must have read its joints (and the GY-53 its first distance) before it moves
        arm.wait_ready(deadline.saturating_duration_since(Instant::now()))
            .await
            .map_err(|e| e.to_string())?;
        let left = deadline.saturating_duration_since(Instant::now());
        arm.move_to(target, wrist_rad, left)
            .await
            .map_err(|e| e.to_string())?;
        tokio::time::sleep(Duration::from_secs_f64(settle_s)).await;
        Ok::<(), String>(())
    }
    .await;
    let report = arm.report();
    // a fault while settling (the GY-53 died, a servo went silent) fails the command too
    let result = result.and_then(|()| {
        match report
            .controller
            .faults
            .first()
            .or(report.bus_faults.last())
        {
            Some(f) => Err(format!("arrived, then: {f}")),
            None => Ok(()),
        }
    });
    let _ = stop_tx.send(true);
    let _ = tokio::time::timeout(Duration::from_secs(2), done.recv()).await;
    match serde_json::to_string(&report) {
        Ok(s) => println!("{s}"),
        Err(e) => eprintln!("arm move: report: {e}"),
    }
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("arm move: {e}");
            ExitCode::FAILURE
        }
    }
}
