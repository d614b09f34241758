//! The async shell around a mission state machine: samples telemetry at 20 Hz, executes the
//! machine's actions on the [`Link`] (commands run as their own tasks, so a slow ACK never
//! stalls the setpoint ramp or an abort), publishes phase events, and keeps a
//! [`MissionState`] for `status`. On daemon shutdown it just ends: the link stops the offboard
//! stream and PX4 applies its offboard-loss failsafe (COM_OBL_RC_ACT).

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{broadcast, mpsc, watch};
use tokio::task::JoinHandle;

use super::hover::{Action, CommandKind, HoverMission, HoverParams, Snapshot};
use super::{Outcome, Phase};
use crate::config::Config;
use crate::control::{wait_true, Event};
use crate::link::{Link, Telemetry};

/// How often the machine is stepped (setpoint ramp resolution).
const TICK: Duration = Duration::from_millis(50);
/// A LOCAL_POSITION_NED older than this is treated as no position.
const POSITION_STALE: Duration = Duration::from_millis(500);

/// What `status` reports about the current or last mission.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MissionState {
    pub kind: String,
    pub phase: Option<Phase>,
    pub t_s: f64,
    pub outcome: Option<Outcome>,
    pub reason: Option<String>,
}

/// Handle to a running mission task.
pub struct MissionHandle {
    abort: mpsc::Sender<String>,
    state: watch::Receiver<MissionState>,
    task: JoinHandle<Outcome>,
}

impl MissionHandle {
    pub fn state(&self) -> MissionState {
        self.state.borrow().clone()
    }

    pub fn is_running(&self) -> bool {
        !self.task.is_finished()
    }

    /// Asks the mission to stop (it lands if airborne). False if it has already ended.
    pub fn abort(&self, reason: &str) -> bool {
        self.abort.try_send(reason.to_string()).is_ok()
    }

    pub async fn join(self) -> Option<Outcome> {
        self.task.await.ok()
    }
}

/// Summarises telemetry for the state machine.
pub fn snapshot(t: &Telemetry, streaming_for: Duration, now: Instant) -> Snapshot {
    let fresh = t
        .position_received_at
        .is_some_and(|at| now.saturating_duration_since(at) <= POSITION_STALE);
    Snapshot {
        connected: t.connected,
        armed: t.armed,
        mode: t.mode,
        landed_state: t.landed_state,
        p_ned_m: if fresh { t.p_ned_m } else { None },
        yaw_rad: t.attitude_rpy_rad.map(|rpy| rpy.z),
        streaming_for_s: streaming_for.as_secs_f64(),
    }
}

/// Starts a hover mission as a task.
pub fn spawn_hover(
    link: Link,
    cfg: Arc<Config>,
    events: broadcast::Sender<Event>,
    shutdown: watch::Receiver<bool>,
) -> MissionHandle {
    let (abort_tx, abort_rx) = mpsc::channel(4);
    let (state_tx, state_rx) = watch::channel(MissionState {
        kind: "hover".into(),
        ..Default::default()
    });
    let task = tokio::spawn(run_hover(link, cfg, events, state_tx, abort_rx, shutdown));
    MissionHandle {
        abort: abort_tx,
        state: state_rx,
        task,
    }
}

async fn run_hover(
    link: Link,
    cfg: Arc<Config>,
    events: broadcast::Sender<Event>,
    state: watch::Sender<MissionState>,
    mut abort: mpsc::Receiver<String>,
    mut shutdown: watch::Receiver<bool>,
) -> Outcome {
    let started = Instant::now();
    let params = HoverParams::from_config(&cfg.mission, &cfg.offboard);
    let mut mission = HoverMission::new(params, 0.0);
    let telemetry = link.telemetry();
    let (result_tx, mut results) = mpsc::channel::<(CommandKind, Result<(), String>)>(8);
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let now_s = started.elapsed().as_secs_f64();
        tokio::select! {
            _ = tick.tick() => {}
            Some((kind, result)) = results.recv() => mission.handle_result(now_s, kind, result),
            Some(reason) = abort.recv() => mission.abort(now_s, &reason),
            _ = wait_true(&mut shutdown) => {
                let reason = format!("daemon shutting down in phase {}; the offboard stream stops and PX4 fails safe", mission.phase());
                link.offboard().stop();
                finish(&events, &state, now_s, Outcome::Aborted, reason);
                return Outcome::Aborted;
            }
        }
        let now_s = started.elapsed().as_secs_f64();
        let snap = snapshot(
            &telemetry.borrow(),
            link.offboard().streaming_for(),
            Instant::now(),
        );
        mission.update(now_s, &snap);
        while let Some(action) = mission.poll_action() {
            match action {
                Action::EnterPhase(phase) => {
                    tracing::info!(%phase, t_s = now_s, "mission: phase");
                    state.send_modify(|s| {
                        s.phase = Some(phase);
                        s.t_s = now_s;
                    });
                    let _ = events.send(Event::Phase { phase, t_s: now_s });
                }
                Action::Ekf2Preflight => {
                    let (link, ekf2, tx) = (link.clone(), cfg.ekf2.clone(), result_tx.clone());
                    tokio::spawn(async move {
                        let r = ekf2_preflight(&link, &ekf2).await;
                        let _ = tx.send((CommandKind::Ekf2Preflight, r)).await;
                    });
                }
                Action::StartStream(sp) => {
                    link.offboard().set(sp);
                    link.offboard().start();
                }
                Action::SetSetpoint(sp) => link.offboard().set(sp),
                Action::Arm => {
                    let (link, tx) = (link.clone(), result_tx.clone());
                    tokio::spawn(async move {
                        let r = link.arm(false).await.map_err(|e| e.to_string());
                        let _ = tx.send((CommandKind::Arm, r)).await;
                    });
                }
                Action::SetMode(mode) => {
                    let (link, tx) = (link.clone(), result_tx.clone());
                    tokio::spawn(async move {
                        let r = link.set_mode(mode).await.map_err(|e| e.to_string());
                        let _ = tx.send((CommandKind::SetMode, r)).await;
                    });
                }
                Action::Land => {
                    let (link, tx) = (link.clone(), result_tx.clone());
                    tokio::spawn(async move {
                        let r = link.land().await.map_err(|e| e.to_string());
                        let _ = tx.send((CommandKind::Land, r)).await;
                    });
                }
                Action::Disarm => {
                    let link = link.clone();
                    tokio::spawn(async move {
                        if let Err(e) = link.disarm(false).await {
                            tracing::warn!("mission: disarm after stopping on the ground: {e}");
                        }
                    });
                }
                Action::StopStream => link.offboard().stop(),
                Action::Finish { outcome, reason } => {
                    finish(&events, &state, now_s, outcome, reason);
                    return outcome;
                }
            }
        }
    }
}

fn finish(
    events: &broadcast::Sender<Event>,
    state: &watch::Sender<MissionState>,
    now_s: f64,
    outcome: Outcome,
    reason: String,
) {
    match outcome {
        Outcome::Success => tracing::info!(reason = %reason, "mission: success"),
        _ => tracing::warn!(outcome = outcome.name(), reason = %reason, "mission: ended"),
    }
    state.send_modify(|s| {
        s.t_s = now_s;
        s.outcome = Some(outcome);
        s.reason = Some(reason.clone());
    });
    let _ = events.send(Event::MissionEnd { outcome, reason });
}

/// The EKF2 preflight of `link::params` in the mission's terms. Parameters PX4 reads only at
/// boot (EKF2_HGT_REF) do nothing until a reboot, so writing one fails the
/// preflight with that instruction rather than flying on the old value.
async fn ekf2_preflight(link: &Link, cfg: &crate::config::Ekf2Config) -> Result<(), String> {
    let applied = crate::link::params::ekf2_preflight(link, cfg)
        .await
        .map_err(|e| e.to_string())?;
    for a in &applied {
        tracing::info!(param = %a.name, to = %a.to, "mission: preflight wrote a parameter");
    }
    let needs_reboot: Vec<&str> = applied
        .iter()
        .filter(|a| a.reboot_required)
        .map(|a| a.name.as_str())
        .collect();
    if !needs_reboot.is_empty() {
        return Err(format!(
            "wrote {} which PX4 only reads at boot; reboot the autopilot and start again",
            needs_reboot.join(", ")
        ));
    }
    Ok(())
}
