//! `aerograsp run`: the daemon. It wires the tasks — the PX4 link, the VIO forwarder, the control
//! socket, the link-event forwarder, a mission when one is started — and owns their lifetime:
//! one shutdown signal (`watch<bool>`) that every task watches, and a tracker that waits until
//! all have stopped (mini-redis style). It also speaks systemd's notify protocol: READY=1 once its
//! own tasks are up (with or without PX4, which STATUS= then says it waits for), STATUS= lines,
//! WATCHDOG=1 from the main loop.
//! With `[vision] enabled`, the detector is loaded before the link starts (a bad model stops the
//! daemon at start-up, naming the file) and its task publishes the newest detections, which
//! `status` reports.
//! With `[log] dir` set, each mission start also starts a flight recorder (`flightlog`).
//!
//! Safe state on shutdown: a stop request (SIGTERM, SIGINT) while a mission flies aborts the
//! mission and waits up to `[mission] shutdown_land_s` for it to land before anything stops:
//! the VIO forwarder and the link keep PX4's position alive for the landing, which an exit
//! would take away, and the journal says which happened. A second request stops at once. Then
//! the link stops the offboard stream (PX4 applies its offboard-loss failsafe, COM_OBL_RC_ACT),
//! any mission left ends as aborted, and the socket file is removed.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};
use tokio::sync::{broadcast, mpsc, watch};

use crate::arm::ArmHandle;
use crate::config::{self, Config, LogConfig};
use crate::control::{Command, ControlError, ControlSocket, Event, Reply, Request};
use crate::flightlog::Recorder;
use crate::link::vision::VioStatus;
use crate::link::{Link, LinkError, LinkEvent, ParamValue, Telemetry};
use crate::mission::runner::{MissionHandle, MissionState};
use crate::mission::{MissionKind, KINDS};
use crate::shutdown::wait_true;
use crate::vision::pipeline::{FrameSourceConfig, Pipeline, VisionOutput};

#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Config file (default: ./config.toml, then /etc/aerograsp/config.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error(transparent)]
    Control(#[from] ControlError),
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("vision: {0}")]
    Vision(String),
}

pub fn run(args: RunArgs) -> ExitCode {
    let cfg = match config::find(args.config.as_deref()).and_then(|p| config::load(&p)) {
        Ok(cfg) => cfg,
        Err(e) => {
            eprint!("{}", e.report());
            return ExitCode::FAILURE;
        }
    };
    init_tracing(&cfg.log);
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            tracing::error!("daemon: cannot start the tokio runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let result = runtime.block_on(async {
        let (stop_tx, stop_rx) = watch::channel(0u32);
        tokio::spawn(async move {
            for n in 1u32.. {
                wait_for_signal().await;
                tracing::info!("daemon: stop requested ({n})");
                if stop_tx.send(n).is_err() {
                    return;
                }
            }
        });
        serve(cfg, stop_rx).await
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e}");
            let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Status(&e.to_string())]);
            ExitCode::FAILURE
        }
    }
}

async fn wait_for_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    match (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) {
        (Ok(mut term), Ok(mut int)) => {
            tokio::select! {
                _ = term.recv() => {}
                _ = int.recv() => {}
            }
        }
        _ => {
            tracing::warn!("daemon: cannot install signal handlers; ctrl-c only");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Logging: journald under systemd (`log.target = auto` and JOURNAL_STREAM set) or when asked
/// for, stderr otherwise. RUST_LOG overrides `log.level`.
pub fn init_tracing(cfg: &LogConfig) {
    use tracing_subscriber::prelude::*;
    use tracing_subscriber::EnvFilter;
    // RUST_LOG first, then [log] level, then info; each through the one non-panicking parser
    let filter = std::env::var("RUST_LOG")
        .map_err(|e| e.to_string())
        .and_then(|v| config::log_filter(&v))
        .or_else(|_| config::log_filter(&cfg.level))
        .unwrap_or_else(|_| EnvFilter::new("info"));
    let want_journald = match cfg.target.as_str() {
        "journald" => true,
        "auto" => std::env::var_os("JOURNAL_STREAM").is_some(),
        _ => false,
    };
    let journald = if want_journald {
        match tracing_journald::layer() {
            Ok(layer) => Some(layer.with_syslog_identifier("aerograsp".into())),
            Err(e) => {
                eprintln!("aerograsp: journald unavailable ({e}); logging to stderr");
                None
            }
        }
    } else {
        None
    };
    // Colours only for a terminal: log files and `systemctl status` show escapes otherwise.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let stderr = journald.is_none().then(|| {
        tracing_subscriber::fmt::layer()
            .with_writer(std::io::stderr)
            .with_ansi(ansi)
    });
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(journald)
        .with(stderr)
        .try_init();
}

/// Waits until every task holding a token has dropped it.
struct Tracker {
    token: Option<mpsc::Sender<()>>,
    done: mpsc::Receiver<()>,
}

impl Tracker {
    fn new() -> Self {
        let (token, done) = mpsc::channel(1);
        Tracker {
            token: Some(token),
            done,
        }
    }
    fn token(&self) -> mpsc::Sender<()> {
        self.token
            .clone()
            .expect("tracker tokens are handed out before wait")
    }
    /// True when all stopped within `timeout`.
    async fn wait(mut self, timeout: Duration) -> bool {
        self.token = None;
        tokio::time::timeout(timeout, self.done.recv())
            .await
            .is_ok()
    }
}

fn notify(states: &[sd_notify::NotifyState]) {
    if let Err(e) = sd_notify::notify(false, states) {
        tracing::debug!("daemon: sd_notify failed: {e}");
    }
}

/// Runs the daemon until a stop is requested: `stop` counts the requests (0 none; 1 lands a
/// flying mission first, see the module doc; 2 or more stop at once). Binds the control socket
/// first, so a second daemon is refused before it touches the link.
pub async fn serve(cfg: Config, mut stop: watch::Receiver<u32>) -> Result<(), DaemonError> {
    // The tasks stop on `shutdown`, which turns true only after a flying mission has landed.
    let (shutdown_tx, shutdown) = watch::channel(false);
    let cfg = Arc::new(cfg);
    let started = Instant::now();
    let socket = ControlSocket::bind(
        &config::socket_path(&cfg.control),
        &cfg.control.allowed_group,
    )?;
    tracing::info!(socket = %socket.path().display(), "daemon: control socket ready");
    let vision = if cfg.vision.enabled {
        match start_vision(&cfg).await {
            Ok(v) => Some(v),
            Err(e) => {
                socket.close();
                return Err(e);
            }
        }
    } else {
        None
    };
    notify(&[sd_notify::NotifyState::Status(&format!(
        "waiting for the autopilot on {}",
        cfg.link.address
    ))]);
    let link = match Link::start(
        &cfg.link,
        crate::guidance::offboard_setup(&cfg.offboard),
        shutdown.clone(),
    )
    .await
    {
        Ok(link) => link,
        Err(e) => {
            socket.close();
            return Err(e.into());
        }
    };

    let (events_tx, _) = broadcast::channel::<Event>(256);
    let (requests_tx, mut requests) = mpsc::channel::<Request>(16);
    let tracker = Tracker::new();

    {
        let (token, events, shutdown) = (tracker.token(), events_tx.clone(), shutdown.clone());
        let max_line = cfg.control.max_line_bytes;
        tokio::spawn(async move {
            socket.serve(max_line, requests_tx, events, shutdown).await;
            drop(token);
        });
    }
    {
        let (token, events, link, shutdown) = (
            tracker.token(),
            events_tx.clone(),
            link.clone(),
            shutdown.clone(),
        );
        tokio::spawn(async move {
            forward_link_events(link, events, shutdown).await;
            drop(token);
        });
    }
    {
        let (token, events, shutdown) = (tracker.token(), events_tx.subscribe(), shutdown.clone());
        tokio::spawn(async move {
            mission_status_lines(events, shutdown).await;
            drop(token);
        });
    }
    // VIO aiding is not needed for the link itself (PX4 may have GPS or none in a bench test),
    // so a VIO port that cannot open is reported, not fatal.
    let vio = match crate::link::vision::spawn(&cfg.vio, link.clone(), shutdown.clone()).await {
        Ok(handle) => Some(handle),
        Err(e) => {
            tracing::error!("daemon: VIO forwarder not started: {e}");
            None
        }
    };
    let vio_local_addr = vio.as_ref().and_then(|h| h.local_addr());
    let vio = vio.map(|h| h.status());
    let vision = vision.map(|(pipeline, source)| {
        spawn_vision(pipeline, source, &cfg, tracker.token(), shutdown.clone())
    });
    // The config was checked at load, the named points included; the ports open in the task,
    // which keeps trying (a USB adapter plugged in late, or unplugged in flight).
    let arm = if cfg.arm.enabled {
        match crate::arm::settings::model(&cfg.arm) {
            Ok(model) => {
                tracing::info!(bus = %cfg.arm.bus_port, gy53 = %cfg.arm.gy53_port, dcs = cfg.arm.dcs, "daemon: arm enabled");
                Some(crate::arm::spawn(model, shutdown.clone(), tracker.token()))
            }
            Err(problems) => {
                tracing::error!("daemon: [arm] is invalid, arm not started: {problems:?}");
                None
            }
        }
    } else {
        None
    };

    // READY=1 once our own services are up, PX4 or not: waiting for its heartbeat here would have
    // systemd kill and restart the daemon every TimeoutStartSec while PX4 is powered off, and a
    // restart fixes nothing. STATUS= says what it waits for; `announce_link_up` updates it.
    notify(&[
        sd_notify::NotifyState::Ready,
        sd_notify::NotifyState::Status(&format!(
            "waiting for PX4: no heartbeat yet on {}",
            cfg.link.address
        )),
    ]);
    {
        let (token, link, address, mut shutdown) = (
            tracker.token(),
            link.clone(),
            cfg.link.address.clone(),
            shutdown.clone(),
        );
        tokio::spawn(async move {
            tokio::select! {
                _ = announce_link_up(&link, &address) => {}
                _ = wait_true(&mut shutdown) => {}
            }
            drop(token);
        });
    }

    let watchdog_period = watchdog_period();
    let mut watchdog = tokio::time::interval(watchdog_period.unwrap_or(Duration::from_secs(3600)));
    let mut core = Core {
        cfg: cfg.clone(),
        link: link.clone(),
        vio,
        vio_local_addr,
        vision,
        arm,
        events: events_tx.clone(),
        shutdown: shutdown.clone(),
        mission: None,
        recorder: None,
        started,
        stopping: false,
    };
    let mut landing_until: Option<tokio::time::Instant> = None;
    loop {
        let stops = *stop.borrow();
        if stops >= 2 {
            if landing_until.is_some() {
                tracing::warn!(
                    "daemon: a second stop request: stopping now, not waiting for the landing"
                );
            }
            break;
        }
        if stops == 1 && landing_until.is_none() {
            match core.begin_stop(cfg.mission.shutdown_land_s) {
                Some(until) => landing_until = Some(until),
                None => break,
            }
        }
        if landing_until.is_some() && !core.mission.as_ref().is_some_and(|m| m.is_running()) {
            let m = core.mission.as_ref().map(|m| m.state());
            tracing::info!(
                outcome = ?m.as_ref().and_then(|m| m.outcome),
                phase = ?m.as_ref().and_then(|m| m.phase),
                "daemon: the mission ended before the stop"
            );
            break;
        }
        let until = landing_until
            .unwrap_or_else(|| tokio::time::Instant::now() + Duration::from_secs(3600));
        tokio::select! {
            Some(request) = requests.recv() => core.handle(request),
            _ = watchdog.tick(), if watchdog_period.is_some() => notify(&[sd_notify::NotifyState::Watchdog]),
            r = stop.changed() => if r.is_err() { break },
            // the mission's end is polled at the tick: it has no channel of its own here
            _ = tokio::time::sleep(Duration::from_millis(100)), if landing_until.is_some() => {}
            _ = tokio::time::sleep_until(until), if landing_until.is_some() => {
                tracing::error!(
                    "daemon: the mission did not end within {} s of the stop request; stopping the \
                     offboard stream, PX4 applies its offboard-loss failsafe",
                    cfg.mission.shutdown_land_s
                );
                break;
            }
        }
    }
    let _ = shutdown_tx.send(true);

    notify(&[
        sd_notify::NotifyState::Stopping,
        sd_notify::NotifyState::Status("shutting down"),
    ]);
    link.offboard().stop();
    if let Some(mission) = core.mission.take() {
        let _ = tokio::time::timeout(Duration::from_secs(2), mission.join()).await;
    }
    if let Some(recorder) = core.recorder.take() {
        recorder.finish(Duration::from_secs(3)).await;
    }
    drop(core);
    if !tracker.wait(Duration::from_secs(3)).await {
        tracing::warn!("daemon: some tasks did not stop within 3 s");
    }
    tracing::info!("daemon: stopped");
    Ok(())
}

/// Half of WATCHDOG_USEC, as sd_watchdog_enabled(3) reads it: WATCHDOG_PID, when set, must be us
/// (sd-notify's helper also demands that it is set, which not every supervisor does).
fn watchdog_period() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.trim().parse().ok()?;
    if let Ok(pid) = std::env::var("WATCHDOG_PID") {
        if pid.trim().parse::<u32>().ok() != Some(std::process::id()) {
            return None;
        }
    }
    (usec > 0).then(|| Duration::from_micros(usec / 2).max(Duration::from_millis(10)))
}

/// Logs the wait for PX4's first heartbeat and puts "link up" in systemd's STATUS= once it comes.
async fn announce_link_up(link: &Link, address: &str) {
    loop {
        match link.wait_connected(Duration::from_secs(5)).await {
            Ok(()) => break,
            Err(LinkError::Stopped) => return,
            Err(_) => {
                tracing::info!(
                    address,
                    "daemon: still waiting for the autopilot's heartbeat"
                );
            }
        }
    }
    tracing::info!(address, "daemon: autopilot heartbeat seen; link up");
    notify(&[sd_notify::NotifyState::Status(&format!(
        "link up on {address}"
    ))]);
}

async fn forward_link_events(
    link: Link,
    events: broadcast::Sender<Event>,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut rx = link.events();
    loop {
        let ev = tokio::select! {
            ev = rx.recv() => ev,
            _ = wait_true(&mut shutdown) => return,
        };
        let out = match ev {
            Ok(LinkEvent::Connected) => Event::Link {
                state: "connected".into(),
            },
            Ok(LinkEvent::Lost) => {
                notify(&[sd_notify::NotifyState::Status("autopilot link lost")]);
                Event::Link {
                    state: "lost".into(),
                }
            }
            Ok(LinkEvent::Regained) => {
                notify(&[sd_notify::NotifyState::Status("link up (regained)")]);
                Event::Link {
                    state: "regained".into(),
                }
            }
            Ok(LinkEvent::StatusText { severity, text }) => Event::Statustext { severity, text },
            Err(broadcast::error::RecvError::Lagged(n)) => {
                tracing::warn!("daemon: missed {n} link events");
                continue;
            }
            Err(broadcast::error::RecvError::Closed) => return,
        };
        let _ = events.send(out);
    }
}

/// Keeps systemd's STATUS= line on the mission (`systemctl status aerograsp` shows it).
async fn mission_status_lines(
    mut events: broadcast::Receiver<Event>,
    mut shutdown: watch::Receiver<bool>,
) {
    loop {
        let ev = tokio::select! {
            ev = events.recv() => ev,
            _ = wait_true(&mut shutdown) => return,
        };
        let line = match ev {
            Ok(Event::Phase { phase, .. }) => format!("link up; mission phase {phase}"),
            Ok(Event::MissionEnd { outcome, reason }) => {
                format!("link up; last mission {}: {reason}", outcome.name())
            }
            Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => return,
        };
        notify(&[sd_notify::NotifyState::Status(&line)]);
    }
}

/// The request handler: owns the mission slot.
struct Core {
    cfg: Arc<Config>,
    link: Link,
    vio: Option<watch::Receiver<VioStatus>>,
    /// Where the VIO forwarder listens (for `udpin:...:0`).
    vio_local_addr: Option<std::net::SocketAddr>,
    vision: Option<VisionTask>,
    arm: Option<ArmHandle>,
    events: broadcast::Sender<Event>,
    shutdown: watch::Receiver<bool>,
    mission: Option<MissionHandle>,
    /// The flight log of the current or last mission (`[log] dir`).
    recorder: Option<Recorder>,
    started: Instant,
    /// A stop was requested: no new mission starts.
    stopping: bool,
}

impl Core {
    /// The first stop request: a running mission is aborted (in the air it lands, on the ground
    /// it disarms) and the daemon waits for its end until the returned deadline; `None`: nothing
    /// runs, stop now.
    fn begin_stop(&mut self, land_s: f64) -> Option<tokio::time::Instant> {
        self.stopping = true;
        let m = self.mission.as_ref().filter(|m| m.is_running())?;
        let phase = m.state().phase.map(|p| p.name()).unwrap_or("starting");
        if !m.abort("the daemon is stopping") {
            return None;
        }
        tracing::warn!(
            phase,
            "daemon: stop requested with a mission running: aborting it and waiting up to {land_s} s \
             for it to end (in the air: land) before the link and the VIO stop"
        );
        notify(&[sd_notify::NotifyState::Status(&format!(
            "stopping: the mission (phase {phase}) is aborted; waiting for it to land"
        ))]);
        Some(tokio::time::Instant::now() + Duration::from_secs_f64(land_s))
    }

    fn handle(&mut self, request: Request) {
        let Request { command, reply } = request;
        let answer: Reply = match command {
            Command::Status => Ok(self.status()),
            Command::MissionStart { kind } => self.start_mission(&kind),
            Command::MissionAbort => match &self.mission {
                Some(m) if m.is_running() && m.abort("requested over the control socket") => {
                    Ok(fields(json!({"aborting": true, "phase": m.state().phase})))
                }
                _ => Err("mission: no mission is running".into()),
            },
            Command::EvDelay { apply } => {
                // Writing a parameter waits for PX4's echo; answer from a task to keep the loop free.
                let link = self.link.clone();
                let busy = self.mission.as_ref().is_some_and(|m| m.is_running());
                let vio = self.vio.as_ref().map(|v| v.borrow().clone());
                tokio::spawn(async move {
                    let _ = reply.send(ev_delay(&link, vio, apply, busy).await);
                });
                return;
            }
        };
        let _ = reply.send(answer);
    }

    fn start_mission(&mut self, kind: &str) -> Reply {
        if self.stopping {
            return Err("mission: the daemon is stopping; not starting".into());
        }
        let Some(mission_kind) = MissionKind::parse(kind) else {
            return Err(format!(
                "mission: unknown kind '{kind}' (known: {})",
                KINDS.join(", ")
            ));
        };
        if mission_kind.needs_arm() && self.arm.is_none() {
            return Err(format!(
                "mission: {kind} needs the arm: set [arm] enabled = true with bus_port and gy53_port"
            ));
        }
        if mission_kind.needs_vision() && self.vision.is_none() {
            return Err(format!(
                "mission: {kind} needs the detector: set [vision] enabled = true with its source"
            ));
        }
        if let Some(m) = &self.mission {
            if m.is_running() {
                let phase = m.state().phase.map(|p| p.name()).unwrap_or("starting");
                return Err(format!(
                    "mission: a {} mission is already running (phase {phase})",
                    m.state().kind
                ));
            }
        }
        if !self.link.telemetry().borrow().connected {
            return Err(format!(
                "mission: no autopilot heartbeat on {}; not starting",
                self.cfg.link.address
            ));
        }
        let flight_log = self.start_recorder(mission_kind);
        let handle = crate::mission::runner::spawn(
            mission_kind,
            self.link.clone(),
            self.cfg.clone(),
            self.arm.clone(),
            self.vision.as_ref().map(|v| v.latest.clone()),
            self.events.clone(),
            self.shutdown.clone(),
        );
        self.mission = Some(handle);
        tracing::info!(kind, "mission: started");
        let mut reply = fields(json!({"started": true, "kind": kind}));
        match flight_log {
            Some(Ok(dir)) => reply.insert("flight_log".into(), dir.into()),
            Some(Err(e)) => reply.insert("flight_log_error".into(), e.into()),
            None => None,
        };
        Ok(reply)
    }

    /// A new flight folder for this mission, before it starts (its first phase is logged); the
    /// folder's path, or why there is none, for the reply (`None`: logs are off). A recorder
    /// that cannot start does not keep the mission on the ground: the error is logged and replied.
    fn start_recorder(&mut self, kind: MissionKind) -> Option<Result<String, String>> {
        if let Some(mut old) = self.recorder.take() {
            old.stop();
        }
        if self.cfg.log.dir.is_empty() {
            return None;
        }
        let sources = crate::flightlog::Sources {
            link: self.link.clone(),
            events: self.events.subscribe(),
            vision: self.vision.as_ref().map(|v| v.latest.clone()),
            grabs: self.vision.as_ref().map(|v| v.grabs.clone()),
            arm: self.arm.clone(),
            shutdown: self.shutdown.clone(),
        };
        match Recorder::start(&self.cfg, kind.name(), sources) {
            Ok(r) => {
                let dir = r.dir().display().to_string();
                tracing::info!(dir, "flightlog: recording");
                self.recorder = Some(r);
                Some(Ok(dir))
            }
            Err(e) => {
                tracing::error!("{e}");
                Some(Err(e))
            }
        }
    }

    fn status(&self) -> Map<String, Value> {
        let telemetry = self.link.telemetry().borrow().clone();
        let mission: Option<MissionState> = self.mission.as_ref().map(|m| m.state());
        let vio: Option<VioStatus> = self.vio.as_ref().map(|v| v.borrow().clone());
        fields(json!({
            "daemon": {
                "version": env!("CARGO_PKG_VERSION"),
                "uptime_s": self.started.elapsed().as_secs_f64(),
            },
            "link": {
                "address": self.cfg.link.address,
                "local_addr": self.link.local_addr().map(|a| a.to_string()),
                "connected": telemetry.connected,
                "stats": self.link.stats(),
                "message_rates": self.link.rate_requests(),
            },
            "telemetry": telemetry_summary(&telemetry),
            "timesync": *self.link.timesync().borrow(),
            "offboard": {
                "streaming": self.link.offboard().is_streaming(),
                "streaming_for_s": self.link.offboard().streaming_for().as_secs_f64(),
            },
            "delay": vio.as_ref().and_then(|v| v.delay),
            "delay_problem": vio.as_ref().and_then(|v| v.delay_problem.clone()),
            "vio": vio,
            "vio_local_addr": self.vio_local_addr.map(|a| a.to_string()),
            "vision": self.vision.as_ref().map(VisionTask::status),
            "arm": self.arm.as_ref().map(ArmHandle::report),
            "mission": mission,
        }))
    }
}

/// Loads the detector named by `[vision]`; the error names the field or the model file.
async fn start_vision(cfg: &Config) -> Result<(Pipeline, FrameSourceConfig), DaemonError> {
    let (source, detector) =
        crate::vision::settings::from_config(&cfg.vision).map_err(DaemonError::Vision)?;
    let pipeline = Pipeline::start(detector)
        .await
        .map_err(|e| DaemonError::Vision(e.to_string()))?;
    tracing::info!(
        model = %pipeline.model_path().display(),
        source = %cfg.vision.source,
        "vision: detector loaded"
    );
    Ok((pipeline, source))
}

/// The running vision task as `status` sees it.
struct VisionTask {
    model: PathBuf,
    source: String,
    latest: watch::Receiver<Option<VisionOutput>>,
    /// Copies of camera frames on request (the flight log's snapshots).
    grabs: crate::vision::grab::FrameGrabs,
    stats: watch::Receiver<crate::vision::pipeline::VisionStats>,
    /// Set when the task has ended: why.
    ended: watch::Receiver<Option<String>>,
}

fn spawn_vision(
    pipeline: Pipeline,
    source: FrameSourceConfig,
    cfg: &Config,
    token: mpsc::Sender<()>,
    shutdown: watch::Receiver<bool>,
) -> VisionTask {
    let (latest_tx, latest) = watch::channel(None);
    let (ended_tx, ended) = watch::channel(None);
    let model = pipeline.model_path().to_path_buf();
    let stats = pipeline.stats();
    let grabs = pipeline.frame_grabs();
    let reconnect = Duration::from_secs_f64(cfg.vision.reconnect_s);
    tokio::spawn(async move {
        let why = match pipeline.run(source, latest_tx, shutdown, reconnect).await {
            Ok(stats) => {
                tracing::info!(frames = stats.frames_done, "vision: stopped");
                format!("stopped after {} frames", stats.frames_done)
            }
            Err(e) => {
                tracing::error!("vision: {e}");
                e.to_string()
            }
        };
        let _ = ended_tx.send(Some(why));
        drop(token);
    });
    VisionTask {
        model,
        source: cfg.vision.source.clone(),
        latest,
        grabs,
        stats,
        ended,
    }
}

impl VisionTask {
    fn status(&self) -> Value {
        let latest = self.latest.borrow().clone();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let last = latest.as_ref().map(|o| {
            json!({
                "seq": o.seq,
                "stamp_us": o.stamp_us,
                "detections": o.detections.iter().map(|d| json!({
                    "cx_px": d.detection.obb.cx,
                    "cy_px": d.detection.obb.cy,
                    "w_px": d.detection.obb.w,
                    "h_px": d.detection.obb.h,
                    "theta_rad": d.detection.obb.theta_rad,
                    "score": d.detection.score,
                    "p_cam_m": d.target.map(|t| t.p_cam_m),
                })).collect::<Vec<_>>(),
                "preprocess_ms": ms(o.timings.preprocess),
                "inference_ms": ms(o.timings.inference),
                "decode_ms": ms(o.timings.decode),
                "total_ms": ms(o.timings.total()),
            })
        });
        json!({
            "model": self.model.display().to_string(),
            "source": self.source,
            "running": self.ended.borrow().is_none(),
            "ended": *self.ended.borrow(),
            "stats": *self.stats.borrow(),
            "last": last,
        })
    }
}

fn fields(v: Value) -> Map<String, Value> {
    match v {
        Value::Object(m) => m,
        _ => Map::new(),
    }
}

fn telemetry_summary(t: &Telemetry) -> Value {
    let now = Instant::now();
    let v3 = |v: Option<nalgebra::Vector3<f64>>| v.map(|v| [v.x, v.y, v.z]);
    json!({
        "armed": t.armed,
        "mode": t.mode,
        "landed_state": t.landed_state,
        "system_status": t.system_status,
        "heartbeat_age_s": t.last_heartbeat.map(|at| now.saturating_duration_since(at).as_secs_f64()),
        // the mission frame: PX4's local position less the resets absorbed (frame_offset_ned_m)
        "p_ned_m": v3(t.p_ned_m),
        "frame_offset_ned_m": [t.frame_offset_ned_m.x, t.frame_offset_ned_m.y, t.frame_offset_ned_m.z],
        "position_resets": t.position_resets,
        "v_ned_mps": v3(t.v_ned_mps),
        "position_age_s": t.position_received_at.map(|at| now.saturating_duration_since(at).as_secs_f64()),
        "attitude_rpy_rad": v3(t.attitude_rpy_rad),
        "distance_m": t.distance_m,
        "estimator_flags": t.estimator_flags,
        "battery_voltage_v": t.battery_voltage_v,
        "battery_remaining_pct": t.battery_remaining_pct,
    })
}

/// `ev_delay`: reports the VIO delay estimate; with `apply`, writes it to EKF2_EV_DELAY, only
/// while disarmed and no mission runs (EKF2 applies it to the next vision sample, as long as it
/// is within EKF2_DELAY_MAX; changing the fusion time of the VIO in flight is not done behind
/// the pilot's back).
async fn ev_delay(
    link: &Link,
    vio: Option<VioStatus>,
    apply: bool,
    mission_running: bool,
) -> Reply {
    // Refuse the unsafe request first, whatever the estimate.
    if apply && link.telemetry().borrow().armed {
        return Err(
            "ev_delay: refusing to write EKF2_EV_DELAY while armed; land and disarm first".into(),
        );
    }
    if apply && mission_running {
        return Err("ev_delay: refusing to write EKF2_EV_DELAY while a mission runs".into());
    }
    let Some(vio) = vio else {
        return Err("ev_delay: the VIO forwarder is not running".into());
    };
    let Some(estimate) = vio.delay else {
        let why = vio
            .delay_problem
            .unwrap_or_else(|| "none computed yet".into());
        return Err(format!("ev_delay: no delay estimate: {why}"));
    };
    let lag_ms = estimate.lag_ms;
    if !apply {
        return Ok(fields(json!({"estimate": estimate, "applied": false})));
    }
    if !(0.0..=300.0).contains(&lag_ms) {
        return Err(format!(
            "ev_delay: estimate {lag_ms:.0} ms is outside EKF2_EV_DELAY's 0..=300 ms; not written"
        ));
    }
    let echoed = link
        .param_set("EKF2_EV_DELAY", ParamValue::Real32(lag_ms as f32))
        .await
        .map_err(|e| format!("ev_delay: {e}"))?;
    tracing::info!(
        lag_ms,
        "daemon: EKF2_EV_DELAY written from the delay estimate"
    );
    Ok(fields(json!({
        "estimate": estimate,
        "applied": true,
        "echoed": echoed,
        "reboot_required": crate::link::params::reboot_required("EKF2_EV_DELAY"),
    })))
}
