//! The arm task: the async shell that owns the servo bus and the GY-53 port, runs the
//! [`ArmController`] at `control_hz`, and takes commands through an [`ArmHandle`].
//!
//! Each tick reads the three joints (POS_READ), feeds the controller the newest GY-53 distance,
//! and sends its moves and the slider's speed. The GY-53 streams on its own task, so a slow or
//! dead sensor never holds up the joints. Serial I/O is tokio-serial's non-blocking fd, so
//! nothing here blocks the reactor.
//!
//! Faults: a servo that does not answer after the bus's retries, or a bus that fails, fails the
//! command in progress with the fault (the mission aborts on it and asks for the hold pose); a
//! port that vanishes (USB unplugged) is reopened every second, the slider stopped first where
//! the bus still works. Every wait a caller does has a deadline.

use std::time::{Duration, Instant};

use firmware_bridge::driver::{
    open_gy53_port, open_lx_port, BusConfig, BusError, BusStats, Gy53Config, Gy53Reader, LxBus,
};
use firmware_bridge::gy53::{Command as Gy53Command, RangeMode};
use firmware_bridge::lx::Position;
use serde::Serialize;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_serial::SerialStream;

use super::controller::{ArmController, ArmError, ArmFault, ArmStatus, Motion, ServoCommand};
use super::kinematics::ArmPoint;
use super::settings::{ArmModel, Gy53Mode};

/// How long a port that failed is left alone before it is opened again.
const REOPEN: Duration = Duration::from_secs(1);
/// Two gripper readings a control tick apart within this (LX units, 0.24° each) mean the
/// fingers have stopped.
const GRIPPER_STILL_UNITS: i16 = 3;

/// What the arm reports for `status`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ArmReport {
    #[serde(flatten)]
    pub controller: ArmStatus,
    pub bus_open: bool,
    pub bus_requests: u64,
    pub bus_timeouts: u64,
    pub bus_retries: u64,
    pub gy53_frames: u64,
    pub gy53_bad_frames: u64,
    /// Bytes skipped while resyncing on the GY-53's stream (garbage, partial frames).
    pub gy53_skipped_bytes: u64,
    /// Faults of the bus side (silent servos, a failed port), newest last, at most 8.
    pub bus_faults: Vec<ArmFault>,
}

enum Cmd {
    MoveTo {
        point: ArmPoint,
        wrist_rad: f64,
        reply: oneshot::Sender<Result<(), ArmError>>,
    },
    WristFor {
        theta_rad: f64,
        reply: oneshot::Sender<Result<f64, ArmError>>,
    },
    Gripper {
        open: bool,
        reply: oneshot::Sender<Result<i16, ArmError>>,
    },
    Payload {
        kg: f64,
    },
}

/// The way to the arm task: commands with deadlines and the latest report.
#[derive(Clone)]
pub struct ArmHandle {
    tx: mpsc::Sender<Cmd>,
    report: watch::Receiver<ArmReport>,
    pub hold: ArmPoint,
    pub grasp: ArmPoint,
    pub drop: ArmPoint,
    pub object_kg: f64,
}

impl ArmHandle {
    pub fn report(&self) -> ArmReport {
        self.report.borrow().clone()
    }

    async fn ask<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<Result<T, ArmError>>) -> Cmd,
        deadline: Duration,
        what: &str,
    ) -> Result<T, ArmError> {
        let (reply, rx) = oneshot::channel();
        let gone = || {
            ArmError::Fault(ArmFault::Bus {
                detail: "the arm task has stopped".into(),
            })
        };
        self.tx.send(make(reply)).await.map_err(|_| gone())?;
        match tokio::time::timeout(deadline, rx).await {
            Ok(Ok(r)) => r,
            Ok(Err(_)) => Err(gone()),
            Err(_) => Err(ArmError::Fault(ArmFault::Bus {
                detail: format!(
                    "{what} did not finish within {:.1} s",
                    deadline.as_secs_f64()
                ),
            })),
        }
    }

    /// Waits (up to `deadline`) until the arm has read its joints; else the faults that kept it
    /// from doing so.
    pub async fn wait_ready(&self, deadline: Duration) -> Result<(), ArmError> {
        let until = tokio::time::Instant::now() + deadline;
        let mut rx = self.report.clone();
        loop {
            let (ready, faults) = {
                let r = rx.borrow_and_update();
                (r.controller.ready, r.bus_faults.clone())
            };
            if ready {
                return Ok(());
            }
            if tokio::time::timeout_at(until, rx.changed()).await.is_err() {
                let why = faults
                    .last()
                    .map(|f| f.to_string())
                    .unwrap_or_else(|| "no reply on the bus".into());
                return Err(ArmError::Fault(ArmFault::Bus {
                    detail: format!(
                        "no joint reading within {:.1} s: {why}",
                        deadline.as_secs_f64()
                    ),
                }));
            }
        }
    }

    /// Moves the grasp point to `point` with the wrist at `wrist_rad`; returns once the joints
    /// are there, or with the fault (`deadline` bounds the whole wait).
    pub async fn move_to(
        &self,
        point: ArmPoint,
        wrist_rad: f64,
        deadline: Duration,
    ) -> Result<(), ArmError> {
        self.ask(
            |reply| Cmd::MoveTo {
                point,
                wrist_rad,
                reply,
            },
            deadline,
            "the arm move",
        )
        .await
    }

    /// The wrist angle the arm would use for a target at θ (θ or θ+π, the nearer in range).
    pub async fn wrist_for(&self, theta_rad: f64) -> Result<f64, ArmError> {
        self.ask(
            |reply| Cmd::WristFor { theta_rad, reply },
            Duration::from_secs(1),
            "the wrist query",
        )
        .await
    }

    /// Opens or closes the gripper; after its move time, where its servo stopped (LX units):
    /// see [`GripperServo::holds`](crate::arm::settings::GripperServo::holds).
    pub async fn gripper(&self, open: bool, deadline: Duration) -> Result<i16, ArmError> {
        self.ask(
            |reply| Cmd::Gripper { open, reply },
            deadline,
            "the gripper",
        )
        .await
    }

    /// The mass in the gripper (0 once released), for the compensation.
    pub async fn set_payload(&self, kg: f64) {
        let _ = self.tx.send(Cmd::Payload { kg }).await;
    }
}

/// Starts the arm task; it ends when `shutdown` turns true (after stopping the slider), and then
/// drops `token` (the daemon's task tracker).
pub fn spawn<T: Send + 'static>(
    model: ArmModel,
    shutdown: watch::Receiver<bool>,
    token: T,
) -> ArmHandle {
    let (tx, rx) = mpsc::channel(8);
    let (report_tx, report) = watch::channel(ArmReport::default());
    let handle = ArmHandle {
        tx,
        report,
        hold: model.hold,
        grasp: model.grasp,
        drop: model.drop,
        object_kg: model.object_kg,
    };
    let (gy_tx, gy_rx) = watch::channel(Gy53Feed::default());
    if model.dcs {
        tokio::spawn(run_gy53(model.bus.clone(), gy_tx, shutdown.clone()));
    }
    tokio::spawn(async move {
        run_arm(model, rx, report_tx, gy_rx, shutdown).await;
        drop(token);
    });
    handle
}

#[derive(Debug, Clone, Copy, Default)]
struct Gy53Feed {
    latest: Option<(u16, Instant)>,
    frames: u64,
    bad_frames: u64,
    skipped_bytes: u64,
}

fn gy53_mode(m: Gy53Mode) -> RangeMode {
    match m {
        Gy53Mode::Long => RangeMode::LongRange,
        Gy53Mode::Fast => RangeMode::Fast,
        Gy53Mode::Precise => RangeMode::HighPrecision,
        Gy53Mode::General => RangeMode::General,
    }
}

async fn run_gy53(
    bus: super::settings::BusSettings,
    feed: watch::Sender<Gy53Feed>,
    mut shutdown: watch::Receiver<bool>,
) {
    let (mut bad_before, mut skipped_before) = (0, 0);
    loop {
        if *shutdown.borrow() {
            return;
        }
        match open_gy53_port(&bus.gy53_port, bus.gy53_baud) {
            Err(e) => tracing::warn!("arm: {e}; trying again in {} s", REOPEN.as_secs()),
            Ok(port) => {
                let mut reader = Gy53Reader::new(
                    port,
                    Gy53Config {
                        stale_after: Duration::from_secs(2),
                    },
                );
                let setup = async {
                    reader
                        .send(Gy53Command::SetMode(gy53_mode(bus.gy53_mode)))
                        .await?;
                    reader.send(Gy53Command::ContinuousOutput).await
                };
                if let Err(e) = setup.await {
                    tracing::warn!("arm: gy53 set-up: {e}");
                }
                loop {
                    tokio::select! {
                        r = reader.next() => match r {
                            Ok(m) => {
                                let stats = reader.stats();
                                feed.send_modify(|f| {
                                    f.latest = Some((m.distance_mm, Instant::now()));
                                    f.frames += 1;
                                    f.bad_frames = bad_before + stats.decoder.errors;
                                    f.skipped_bytes = skipped_before + stats.decoder.skipped_bytes;
                                });
                            }
                            Err(e) => {
                                tracing::warn!("arm: {e}; reopening {}", bus.gy53_port);
                                bad_before += reader.stats().decoder.errors;
                                skipped_before += reader.stats().decoder.skipped_bytes;
                                break;
                            }
                        },
                        _ = shutdown.changed() => return,
                    }
                }
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(REOPEN) => {}
            _ = shutdown.changed() => return,
        }
    }
}

/// A command waiting for the arm to arrive.
enum Pending {
    Move(oneshot::Sender<Result<(), ArmError>>),
    /// Answered with the gripper servo's position once its move time is over and it has stopped
    /// moving (the last reading, to compare the next with).
    Gripper(oneshot::Sender<Result<i16, ArmError>>, Instant, Option<i16>),
}

struct Arm {
    ctl: ArmController,
    bus: Option<LxBus<SerialStream>>,
    bus_cfg: BusConfig,
    next_open: Instant,
    pending: Option<Pending>,
    faults: Vec<ArmFault>,
    stats_before: BusStats,
    started: Instant,
    /// Commands to send with the next tick's (the gripper's).
    queued: Vec<ServoCommand>,
}

impl Arm {
    fn queued_gripper(&mut self, c: ServoCommand) {
        self.queued.push(c);
    }

    fn now_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    fn fault(&mut self, f: ArmFault) {
        // a servo that stays silent fails every tick: say it once, not 20 times a second
        let repeat = self.faults.last() == Some(&f);
        if !repeat {
            tracing::warn!("arm: fault: {f}");
        }
        match self.pending.take() {
            Some(Pending::Move(tx)) => {
                let _ = tx.send(Err(ArmError::Fault(f.clone())));
            }
            Some(Pending::Gripper(tx, ..)) => {
                let _ = tx.send(Err(ArmError::Fault(f.clone())));
            }
            None => {}
        }
        if !repeat {
            self.faults.push(f);
            if self.faults.len() > 8 {
                self.faults.remove(0);
            }
        }
    }

    fn bus_failed(&mut self, e: &BusError) {
        if let Some(bus) = self.bus.take() {
            let s = bus.stats();
            self.stats_before.requests += s.requests;
            self.stats_before.timeouts += s.timeouts;
            self.stats_before.retries += s.retries;
        }
        self.next_open = Instant::now() + REOPEN;
        self.fault(ArmFault::Bus {
            detail: e.to_string(),
        });
    }

    /// A bus error: a silent servo is its own fault; anything else takes the port down.
    fn on_error(&mut self, id: u8, e: BusError) {
        match e {
            BusError::Timeout(t) => self.fault(ArmFault::ServoSilent {
                id,
                detail: t.to_string(),
            }),
            other => self.bus_failed(&other),
        }
    }

    fn ensure_open(&mut self, port: &str) {
        if self.bus.is_some() || Instant::now() < self.next_open {
            return;
        }
        match open_lx_port(port) {
            Ok(p) => {
                tracing::info!(port, "arm: servo bus open");
                self.bus = Some(LxBus::new(p, self.bus_cfg));
            }
            Err(e) => {
                self.next_open = Instant::now() + REOPEN;
                self.fault(ArmFault::Bus {
                    detail: e.to_string(),
                });
            }
        }
    }

    async fn read_joints(&mut self) {
        let m = self.ctl.model();
        let ids = [m.shoulder.id, m.elbow.id, m.wrist.id];
        let mut units = [0i16; 3];
        for (i, id) in ids.into_iter().enumerate() {
            let Some(bus) = self.bus.as_mut() else { return };
            match bus.read_position(id).await {
                Ok(u) => units[i] = u,
                Err(e) => return self.on_error(id, e),
            }
        }
        let now = self.now_s();
        self.ctl.on_joint_units(units, now);
    }

    async fn send(&mut self, cmds: &[ServoCommand]) {
        for c in cmds {
            let Some(bus) = self.bus.as_mut() else { return };
            let (id, r) = match *c {
                ServoCommand::Move { id, units, time_ms } => match Position::from_units(units) {
                    Ok(pos) => (id, bus.move_to(id, pos, time_ms).await),
                    Err(e) => {
                        tracing::warn!("arm: servo {id}: {e}");
                        continue;
                    }
                },
                ServoCommand::MotorSpeed { id, speed } => {
                    (id, bus.set_motor_speed(id, speed).await)
                }
            };
            if let Err(e) = r {
                return self.on_error(id, e);
            }
        }
    }

    fn report(&self, gy: &Gy53Feed) -> ArmReport {
        let s = self.bus.as_ref().map(|b| b.stats()).unwrap_or_default();
        ArmReport {
            controller: self.ctl.status(self.now_s()),
            bus_open: self.bus.is_some(),
            bus_requests: self.stats_before.requests + s.requests,
            bus_timeouts: self.stats_before.timeouts + s.timeouts,
            bus_retries: self.stats_before.retries + s.retries,
            gy53_frames: gy.frames,
            gy53_bad_frames: gy.bad_frames,
            gy53_skipped_bytes: gy.skipped_bytes,
            bus_faults: self.faults.clone(),
        }
    }
}

async fn run_arm(
    model: ArmModel,
    mut rx: mpsc::Receiver<Cmd>,
    report: watch::Sender<ArmReport>,
    gy: watch::Receiver<Gy53Feed>,
    mut shutdown: watch::Receiver<bool>,
) {
    let port = model.bus.port.clone();
    let bus_cfg = BusConfig {
        timeout: model.bus.timeout,
        tries: model.bus.tries,
        echo: model.bus.echo,
    };
    let period = Duration::from_secs_f64(model.period_s);
    let dcs = model.dcs;
    let mut arm = Arm {
        ctl: ArmController::new(model),
        bus: None,
        bus_cfg,
        next_open: Instant::now(),
        pending: None,
        faults: Vec::new(),
        stats_before: BusStats::default(),
        started: Instant::now(),
        queued: Vec::new(),
    };
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut gy53_seen: Option<Instant> = None;
    let mut gy53_faulted = false;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            Some(cmd) = rx.recv() => { handle(&mut arm, cmd); continue; }
            // true, or the sender gone (the daemon is ending either way)
            _ = stopping(&mut shutdown) => {
                // leave the battery where it is, not running
                let id = arm.ctl.model().slider.id;
                arm.send(&[ServoCommand::MotorSpeed { id, speed: 0 }]).await;
                tracing::info!("arm: stopped (slider halted)");
                return;
            }
        }
        arm.ensure_open(&port);
        if arm.bus.is_none() {
            report.send_replace(arm.report(&gy.borrow()));
            continue;
        }
        arm.read_joints().await;
        let feed = *gy.borrow();
        if let Some((mm, at)) = feed.latest {
            if gy53_seen != Some(at) {
                gy53_seen = Some(at);
                let t = arm.now_s() - at.elapsed().as_secs_f64();
                arm.ctl.on_slider_distance(mm, t);
            }
        }
        let now = arm.now_s();
        let mut cmds = std::mem::take(&mut arm.queued);
        cmds.extend(arm.ctl.tick(now));
        arm.send(&cmds).await;
        match arm.ctl.gy53_fault(now) {
            Some(f) if dcs && !gy53_faulted && arm.ctl.measured().is_some() => {
                gy53_faulted = true;
                arm.fault(f);
            }
            None => gy53_faulted = false,
            _ => {}
        }
        let now = arm.now_s();
        match arm.pending.take() {
            Some(Pending::Move(tx)) => match arm.ctl.motion(now) {
                Motion::Moving => arm.pending = Some(Pending::Move(tx)),
                Motion::Reached => {
                    let _ = tx.send(Ok(()));
                }
                Motion::NotReached(f) => {
                    arm.pending = Some(Pending::Move(tx));
                    arm.fault(f);
                }
            },
            Some(Pending::Gripper(tx, until, last)) => {
                if Instant::now() >= until {
                    // Where the fingers stopped: short of closed means something is between them.
                    // Read until two readings a tick apart agree: the move time is the servo's
                    // plan, and fingers still travelling read "short of closed" too (the first
                    // real-PX4 grasp flight confirmed a close that way, on an empty gripper).
                    let id = arm.ctl.model().gripper.id;
                    let read = match arm.bus.as_mut() {
                        Some(bus) => Some(bus.read_position(id).await),
                        None => None,
                    };
                    match read {
                        Some(Ok(units))
                            if last.is_some_and(|l| (units - l).abs() <= GRIPPER_STILL_UNITS) =>
                        {
                            let _ = tx.send(Ok(units));
                        }
                        Some(Ok(units)) => {
                            arm.pending = Some(Pending::Gripper(tx, until, Some(units)))
                        }
                        Some(Err(e)) => {
                            arm.pending = Some(Pending::Gripper(tx, until, last));
                            arm.on_error(id, e);
                        }
                        // the bus is down: wait for it to reopen (the caller has a deadline)
                        None => arm.pending = Some(Pending::Gripper(tx, until, last)),
                    }
                } else {
                    arm.pending = Some(Pending::Gripper(tx, until, last));
                }
            }
            None => {}
        }
        report.send_replace(arm.report(&gy.borrow()));
    }
}

/// Until shutdown turns true or its sender is gone.
async fn stopping(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|stop| *stop).await;
}

fn handle(arm: &mut Arm, cmd: Cmd) {
    let now = arm.now_s();
    // a new command replaces one still waiting: its caller is told
    let supersede = |arm: &mut Arm| {
        let superseded = || {
            ArmError::Fault(ArmFault::Bus {
                detail: "superseded by a newer arm command".into(),
            })
        };
        match arm.pending.take() {
            Some(Pending::Move(tx)) => {
                let _ = tx.send(Err(superseded()));
            }
            Some(Pending::Gripper(tx, ..)) => {
                let _ = tx.send(Err(superseded()));
            }
            None => {}
        }
    };
    match cmd {
        Cmd::MoveTo {
            point,
            wrist_rad,
            reply,
        } => match arm.ctl.move_to(point, wrist_rad, now) {
            Ok(t) => {
                tracing::info!(
                    point = %point,
                    wrist_deg = wrist_rad.to_degrees(),
                    duration_s = t.duration_s,
                    limited_by = t.limited_by,
                    "arm: move"
                );
                supersede(arm);
                arm.pending = Some(Pending::Move(reply));
            }
            Err(e) => {
                let _ = reply.send(Err(e));
            }
        },
        Cmd::WristFor { theta_rad, reply } => {
            let _ = reply.send(arm.ctl.wrist_for(theta_rad));
        }
        Cmd::Gripper { open, reply } => {
            let c = arm.ctl.gripper(open);
            let ms = arm.ctl.model().gripper.move_ms;
            supersede(arm);
            arm.pending = Some(Pending::Gripper(
                reply,
                Instant::now() + Duration::from_millis(u64::from(ms)),
                None,
            ));
            // sent on the next tick with the joints' commands
            arm.queued_gripper(c);
        }
        Cmd::Payload { kg } => arm.ctl.set_payload(kg),
    }
}
