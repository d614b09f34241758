//! The MAVLink link to PX4: one connection, the tasks that keep it alive (heartbeat, timesync,
//! telemetry, offboard streamer) and a cloneable [`Link`] handle the rest of the daemon uses.
//!
//! CONTRACT (shared by the link and daemon authors): the public items in this file are the API the
//! daemon, the mission and the control socket build on. Their signatures stay; bodies and private
//! items are free. Add items as needed.

pub mod bench;
pub mod command;
pub mod connection;
pub mod frame_scan;
mod framer;
pub mod heartbeat;
pub mod offboard;
pub mod params;
pub mod px4_mode;
pub mod rates;
mod stream;
pub mod tap;
pub mod telemetry;
pub mod timesync;
mod udp;
pub mod vision;

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavCmd, MavMessage, MavResult, COMMAND_LONG_DATA, HEARTBEAT_DATA, PARAM_REQUEST_READ_DATA,
    PARAM_SET_DATA,
};
use mavlink::MavHeader;
use tokio::sync::{broadcast, mpsc, watch};

use crate::config::LinkConfig;
use command::{CommandAttempts, Step};
use connection::{Conn, Dispatch};
use heartbeat::HeartbeatMonitor;
use timesync::OffsetEstimator;

pub use command::CommandError;
pub use offboard::{Offboard, OffboardSetup, PositionLaw, Setpoint};
pub use params::{ParamError, ParamValue};
pub use px4_mode::Px4Mode;
pub use rates::{RateOutcome, RateRequest};
pub use telemetry::{LandedState, Telemetry};
pub use timesync::TimesyncState;

/// Something every part of the daemon may react to.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkEvent {
    /// The first autopilot HEARTBEAT arrived.
    Connected,
    /// Nothing from the autopilot for `link_timeout_s`, or no HEARTBEAT for `heartbeat_timeout_s`.
    Lost,
    /// A HEARTBEAT arrived again after [`LinkEvent::Lost`].
    Regained,
    /// A STATUSTEXT from the autopilot (also logged).
    StatusText { severity: u8, text: String },
}

/// Counters of what the reader saw; for status and tests. Everything counted as bad was
/// skipped; none of it is ever fatal. Every counter is live on every transport.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkStats {
    /// Frames that passed the CRC (and signature) check, decoded or not.
    pub frames_received: u64,
    /// Every frame-like thing rejected: `bad_crc + unknown_id + truncated + bad_signature +
    /// undecodable`.
    pub malformed: u64,
    /// Well-formed messages from a system/component we do not talk to (MAVLink 1 frames too):
    /// ignored. Such a sender is never adopted as `udpin:`'s peer.
    pub foreign: u64,
    /// Datagrams with the autopilot's ids from another address: for `udpin:` while the adopted
    /// autopilot is alive, for `udpout:` always (its autopilot is the destination). Dropped, not
    /// answered (the autopilot keeps the replies).
    pub retarget_refused: u64,
    pub frames_sent: u64,
    /// CRC-valid frames whose payload failed to decode (e.g. an enum value out of range).
    pub undecodable: u64,
    /// CRC-valid MAVLink 2 frames with a bad signature, or unsigned while signing is on.
    pub bad_signature: u64,
    /// Complete frames with a known message id and a wrong CRC.
    pub bad_crc: u64,
    /// Frame starts whose message id the common dialect does not know (garbage that happens to
    /// hold a magic byte lands here too: without the id there is no CRC to check).
    pub unknown_id: u64,
    /// Frame starts cut off by the end of their UDP datagram, or by the end of their TCP or
    /// serial connection.
    pub truncated: u64,
    /// Bytes outside any accepted frame (garbage, and every byte of a rejected frame).
    pub skipped_bytes: u64,
    /// CRC-valid MAVLink 1 frames: skipped, the link speaks MAVLink 2 only.
    pub v1_frames: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link: cannot open '{address}': {source}")]
    Open {
        address: String,
        source: std::io::Error,
    },
    #[error("link: signing key '{path}': {reason}")]
    SigningKey { path: String, reason: String },
    #[error("link: no heartbeat from the autopilot within {0:?}")]
    NoHeartbeat(Duration),
    #[error("link: stopped")]
    Stopped,
    #[error("link: config: {0}")]
    BadConfig(String),
    #[error("link: send failed: {0}")]
    Send(String),
}

/// Our clock in ms for `time_boot_ms` fields (the same epoch as [`timesync::mono_ns`]).
pub fn time_boot_ms() -> u32 {
    (timesync::mono_ns() / 1_000_000) as u32
}

/// STATUSTEXTs kept for denial reasons.
const TEXT_HISTORY: usize = 32;
/// ACKs or PARAM_VALUEs queued for one waiter: it takes the next one; what a flood sends beyond
/// this is dropped at the reader instead of growing a queue.
const WAITER_QUEUE: usize = 4;
/// How long a denial waits for a late STATUSTEXT reason when none came before the ACK.
const REASON_GRACE: Duration = Duration::from_millis(150);

struct Inner {
    conn: Arc<Conn>,
    cfg: LinkConfig,
    telemetry_tx: watch::Sender<Telemetry>,
    events_tx: broadcast::Sender<LinkEvent>,
    timesync_tx: watch::Sender<TimesyncState>,
    monitor: Mutex<HeartbeatMonitor>,
    estimator: Mutex<OffsetEstimator>,
    acks: Mutex<HashMap<u32, mpsc::Sender<MavResult>>>,
    param_waiters: Mutex<Vec<(String, mpsc::Sender<ParamValue>)>>,
    texts: Mutex<VecDeque<(Instant, u8, String)>>,
    command_lock: tokio::sync::Mutex<()>,
    param_lock: tokio::sync::Mutex<()>,
    offboard: Offboard,
    local_addr: Option<SocketAddr>,
    /// How this connection's SET_MESSAGE_INTERVAL requests ended ([`rates`]).
    rates: Mutex<Vec<RateRequest>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Inner {
    fn emit(&self, event: LinkEvent) {
        match &event {
            LinkEvent::Lost => {
                tracing::warn!("link: autopilot heartbeat lost");
                self.telemetry_tx.send_modify(|t| t.connected = false);
            }
            LinkEvent::Connected | LinkEvent::Regained => {
                tracing::info!(
                    "link: autopilot heartbeat {}",
                    if event == LinkEvent::Connected {
                        "seen"
                    } else {
                        "regained"
                    }
                );
                self.telemetry_tx.send_modify(|t| t.connected = true);
            }
            LinkEvent::StatusText { .. } => {}
        }
        let _ = self.events_tx.send(event);
    }

    fn on_statustext(&self, severity: u8, text: String) {
        match severity {
            0..=3 => tracing::error!(severity, "px4: {text}"),
            4 => tracing::warn!(severity, "px4: {text}"),
            5 | 6 => tracing::info!(severity, "px4: {text}"),
            _ => tracing::debug!(severity, "px4: {text}"),
        }
        {
            let mut texts = lock(&self.texts);
            if texts.len() == TEXT_HISTORY {
                texts.pop_front();
            }
            texts.push_back((Instant::now(), severity, text.clone()));
        }
        let _ = self
            .events_tx
            .send(LinkEvent::StatusText { severity, text });
    }

    /// Target fields of 0 mean "everyone" (and are what older PX4 sends).
    fn addressed_to_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == 0 || target_system == self.cfg.sysid)
            && (target_component == 0 || target_component == self.cfg.compid)
    }

    fn reason_since(&self, since: Instant) -> Option<String> {
        let texts: Vec<_> = lock(&self.texts).iter().cloned().collect();
        command::pick_reason(&texts, since)
    }
}

impl Dispatch for Inner {
    fn dispatch(&self, _header: MavHeader, msg: MavMessage) -> Option<MavMessage> {
        let now = Instant::now();
        if !matches!(msg, MavMessage::HEARTBEAT(_)) {
            lock(&self.monitor).on_message(now);
        }
        match &msg {
            MavMessage::HEARTBEAT(_) => {
                let ev = lock(&self.monitor).on_heartbeat(now);
                self.telemetry_tx.send_modify(|t| {
                    telemetry::apply(t, &msg, now);
                });
                if let Some(ev) = ev {
                    self.emit(ev);
                }
                return None;
            }
            MavMessage::TIMESYNC(ts) => {
                if !self.addressed_to_us(ts.target_system, ts.target_component) {
                    return None;
                }
                let our_now = timesync::mono_ns();
                if let Some(reply) = timesync::answer(ts, our_now, self.conn.target()) {
                    return Some(MavMessage::TIMESYNC(reply));
                }
                let state = {
                    let mut est = lock(&self.estimator);
                    est.on_reply(our_now, ts.tc1, ts.ts1);
                    est.state()
                };
                self.timesync_tx.send_if_modified(|s| {
                    let changed = *s != state;
                    *s = state;
                    changed
                });
                return None;
            }
            MavMessage::COMMAND_ACK(ack) => {
                // PX4 addresses ACKs to the command's sender; one for a GCS is not ours.
                if !self.addressed_to_us(ack.target_system, ack.target_component) {
                    return None;
                }
                if let Some(tx) = lock(&self.acks).get(&(ack.command as u32)) {
                    // a waiter needs the next answer or two; a flood of ACKs is dropped, not queued
                    let _ = tx.try_send(ack.result);
                }
                return None;
            }
            MavMessage::PARAM_VALUE(pv) => {
                let name = params::decode_name(&pv.param_id[..]);
                if let Some(value) = ParamValue::from_wire(pv.param_value, pv.param_type) {
                    for (n, tx) in lock(&self.param_waiters).iter() {
                        if *n == name {
                            let _ = tx.try_send(value);
                        }
                    }
                }
                return None;
            }
            MavMessage::STATUSTEXT(st) => {
                let text = params::decode_name(&st.text[..]);
                self.on_statustext(st.severity as u8, text);
                return None;
            }
            _ => {}
        }
        self.telemetry_tx
            .send_if_modified(|t| telemetry::apply(t, &msg, now));
        None
    }
}

async fn run_heartbeat(inner: Arc<Inner>, mut shutdown: watch::Receiver<bool>) {
    let hz = if inner.cfg.heartbeat_hz > 0.0 {
        inner.cfg.heartbeat_hz
    } else {
        1.0
    };
    let period = Duration::from_secs_f64(1.0 / hz);
    let mut next_beat = Instant::now();
    let mut ticker = tokio::time::interval(Duration::from_millis(50));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            c = shutdown.changed() => {
                if c.is_err() || *shutdown.borrow() { return; }
                continue;
            }
        }
        let now = Instant::now();
        if now >= next_beat {
            next_beat = now + period;
            let hb: HEARTBEAT_DATA = heartbeat::our_heartbeat();
            if let Err(e) = inner.conn.send(&MavMessage::HEARTBEAT(hb)).await {
                tracing::debug!("link: heartbeat not sent: {e}");
            }
        }
        let ev = lock(&inner.monitor).poll(now);
        if let Some(ev) = ev {
            inner.emit(ev);
        }
    }
}

async fn run_timesync(inner: Arc<Inner>, mut shutdown: watch::Receiver<bool>) {
    if inner.cfg.timesync_hz.is_nan() || inner.cfg.timesync_hz <= 0.0 {
        return;
    }
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / inner.cfg.timesync_hz));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            c = shutdown.changed() => {
                if c.is_err() || *shutdown.borrow() { return; }
                continue;
            }
        }
        let req = timesync::request(timesync::mono_ns(), inner.conn.target());
        if let Err(e) = inner.conn.send(&MavMessage::TIMESYNC(req)).await {
            tracing::debug!("link: timesync request not sent: {e}");
        }
    }
}

/// Requests the stream rates on every Connected, and on a Regained while disarmed (a PX4 that
/// restarted is back at its defaults, and it cannot restart in flight; in flight the requests
/// would queue the mission's commands, a land say, behind them); a lost link forgets the last
/// outcomes unless armed.
async fn run_rates(
    link: Link,
    mut events: broadcast::Receiver<LinkEvent>,
    mut shutdown: watch::Receiver<bool>,
) {
    loop {
        let ask = tokio::select! {
            ev = events.recv() => match ev {
                Ok(LinkEvent::Connected) => true,
                Ok(LinkEvent::Regained) => !link.inner.telemetry_tx.borrow().armed,
                Ok(LinkEvent::Lost) => {
                    // armed, PX4 cannot have restarted: what it accepted still holds
                    if !link.inner.telemetry_tx.borrow().armed {
                        *lock(&link.inner.rates) = rates::pending();
                    }
                    false
                }
                Ok(LinkEvent::StatusText { .. }) => false,
                // A flood of STATUSTEXTs may have hidden a (re)connection.
                Err(broadcast::error::RecvError::Lagged(_)) => {
                    link.inner.telemetry_tx.borrow().connected
                        && lock(&link.inner.rates).iter().any(|r| r.outcome == RateOutcome::Pending)
                }
                Err(broadcast::error::RecvError::Closed) => return,
            },
            c = shutdown.changed() => {
                if c.is_err() || *shutdown.borrow() { return; }
                false
            }
        };
        if ask {
            tokio::select! {
                _ = link.request_rates() => {}
                _ = shutdown.wait_for(|s| *s) => return,
            }
        }
    }
}

/// Removes a waiter from a table when the waiting future ends (also on cancellation).
struct AckGuard<'a> {
    inner: &'a Inner,
    command: u32,
}
impl Drop for AckGuard<'_> {
    fn drop(&mut self) {
        lock(&self.inner.acks).remove(&self.command);
    }
}

/// Cloneable handle to the running link tasks.
#[derive(Clone)]
pub struct Link {
    inner: Arc<Inner>,
}

impl Link {
    /// Opens `cfg.address`, spawns the link tasks and returns at once (it does not wait for the
    /// autopilot). Every task stops when `shutdown` turns true; the offboard streamer stops
    /// sending, so PX4 holds and then applies COM_OBL_RC_ACT.
    pub async fn start(
        cfg: &LinkConfig,
        offboard: OffboardSetup,
        shutdown: watch::Receiver<bool>,
    ) -> Result<Link, LinkError> {
        if cfg.sysid == cfg.autopilot_sysid && cfg.compid == cfg.autopilot_compid {
            return Err(LinkError::BadConfig(format!(
                "sysid {} compid {} is the autopilot's own identity; PX4 drops commands from it (use compid 191)",
                cfg.sysid, cfg.compid
            )));
        }
        // The key is checked before anything is opened, so a bad key never leaves a socket behind.
        let mut key = if cfg.signing.enabled {
            Some(connection::load_signing_key(&cfg.signing.key_file)?)
        } else {
            None
        };
        let opened =
            connection::open_link(&cfg.address, key.map(|k| (k, cfg.signing.link_id))).await;
        // The framer keeps the one copy it signs with; ours goes now, opened or not.
        if let Some(k) = key.as_mut() {
            connection::wipe(k);
        }
        let (transport, local_addr) = opened?;
        let conn = Arc::new(Conn::new(
            transport,
            (cfg.sysid, cfg.compid),
            (cfg.autopilot_sysid, cfg.autopilot_compid),
        ));
        let (telemetry_tx, telemetry_rx) = watch::channel(Telemetry::default());
        let (events_tx, _) = broadcast::channel(256);
        let (timesync_tx, _) = watch::channel(TimesyncState::default());
        let link_timeout = Duration::from_secs_f64(cfg.link_timeout_s.max(0.01));
        let heartbeat_timeout = Duration::from_secs_f64(cfg.heartbeat_timeout_s.max(0.01));
        let inner = Arc::new(Inner {
            conn: conn.clone(),
            cfg: cfg.clone(),
            telemetry_tx,
            events_tx,
            timesync_tx,
            monitor: Mutex::new(HeartbeatMonitor::new(link_timeout, heartbeat_timeout)),
            estimator: Mutex::new(OffsetEstimator::new()),
            acks: Mutex::new(HashMap::new()),
            param_waiters: Mutex::new(Vec::new()),
            texts: Mutex::new(VecDeque::new()),
            command_lock: tokio::sync::Mutex::new(()),
            param_lock: tokio::sync::Mutex::new(()),
            offboard: Offboard::new(telemetry_rx, offboard.rate_hz),
            local_addr,
            rates: Mutex::new(rates::pending()),
        });
        // Subscribed before the reader runs, so the first Connected cannot be missed.
        let rate_events = inner.events_tx.subscribe();
        tokio::spawn(connection::run_reader(
            conn.clone(),
            inner.clone(),
            shutdown.clone(),
        ));
        tokio::spawn(run_heartbeat(inner.clone(), shutdown.clone()));
        tokio::spawn(run_timesync(inner.clone(), shutdown.clone()));
        let shutdown_rates = shutdown.clone();
        tokio::spawn(offboard::run_streamer(
            inner.offboard.shared(),
            conn,
            offboard.law,
            shutdown,
        ));
        let link = Link { inner };
        tokio::spawn(run_rates(link.clone(), rate_events, shutdown_rates));
        tracing::info!(address = %cfg.address, "link: started");
        Ok(link)
    }

    /// How the last requests for the streams the daemon relies on ended (all `Pending` before
    /// the autopilot's first heartbeat and after a lost link).
    pub fn rate_requests(&self) -> Vec<RateRequest> {
        lock(&self.inner.rates).clone()
    }

    /// Asks for every stream of [`rates::STREAM_RATES`] in turn. The first unanswered request
    /// ends the round: an autopilot that does not answer SET_MESSAGE_INTERVAL would otherwise
    /// hold every command behind it for attempts × timeout per stream.
    async fn request_rates(&self) {
        for (i, r) in rates::STREAM_RATES.iter().enumerate() {
            let result = self
                .command_long(
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    [
                        r.msg_id as f32,
                        rates::interval_us(r.hz),
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                    ],
                )
                .await;
            let outcome = rates::outcome_of(&result);
            match &outcome {
                RateOutcome::Pending => {}
                RateOutcome::Accepted => {
                    tracing::debug!("link: {} at {} Hz accepted", r.name, r.hz)
                }
                RateOutcome::Refused { result } => tracing::warn!(
                    "link: {} at {} Hz refused ({result}); the autopilot's rate stands",
                    r.name,
                    r.hz
                ),
                RateOutcome::Failed { error } => tracing::warn!(
                    "link: {} at {} Hz not set ({error}); the autopilot's rate stands",
                    r.name,
                    r.hz
                ),
            }
            let give_up = matches!(outcome, RateOutcome::Failed { .. });
            lock(&self.inner.rates)[i].outcome = outcome;
            if give_up {
                return;
            }
        }
        let accepted = lock(&self.inner.rates)
            .iter()
            .filter(|r| r.outcome == RateOutcome::Accepted)
            .count();
        tracing::info!(
            "link: message rates set ({accepted} of {} accepted)",
            rates::STREAM_RATES.len()
        );
    }

    /// Waits until the autopilot's heartbeat has been seen.
    pub async fn wait_connected(&self, timeout: Duration) -> Result<(), LinkError> {
        let mut rx = self.inner.telemetry_tx.subscribe();
        let r = tokio::time::timeout(timeout, async {
            rx.wait_for(|t| t.connected).await.is_ok()
        })
        .await;
        match r {
            Ok(true) => Ok(()),
            Ok(false) => Err(LinkError::Stopped),
            Err(_) => Err(LinkError::NoHeartbeat(timeout)),
        }
    }

    /// Latest-value telemetry.
    pub fn telemetry(&self) -> watch::Receiver<Telemetry> {
        self.inner.telemetry_tx.subscribe()
    }

    pub fn events(&self) -> broadcast::Receiver<LinkEvent> {
        self.inner.events_tx.subscribe()
    }

    pub fn stats(&self) -> LinkStats {
        self.inner.conn.stats.snapshot()
    }

    pub fn timesync(&self) -> watch::Receiver<TimesyncState> {
        self.inner.timesync_tx.subscribe()
    }

    /// The bound local address when the link listens (`udpin:`, `tcpin:`), e.g. for port 0.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.inner.local_addr
    }

    /// Copies every frame to and from the autopilot, as on the wire, to `sink` from now on
    /// (replacing a sink set before). The flight recorder's tlog ([`tap`]).
    pub fn tap_frames(&self, sink: Arc<dyn tap::FrameSink>) {
        self.inner.conn.tap.set(Some(sink));
    }

    /// Stops copying frames to `sink`, unless another sink has replaced it since.
    pub fn untap_frames(&self, sink: &Arc<dyn tap::FrameSink>) {
        self.inner.conn.tap.clear_if(sink);
    }

    /// Sends any message with our identity (used by the VIO forwarder).
    pub async fn send_message(&self, msg: &MavMessage) -> Result<(), LinkError> {
        self.inner.conn.send(msg).await.map_err(LinkError::Send)
    }

    /// COMMAND_LONG to the autopilot with ACK wait and retries (confirmation counter bumped on
    /// each retry). A denial carries PX4's STATUSTEXT reason when one came.
    pub async fn command_long(
        &self,
        command: mavlink::dialects::common::MavCmd,
        params: [f32; 7],
    ) -> Result<(), CommandError> {
        let inner = &*self.inner;
        let timeout = Duration::from_secs_f64(inner.cfg.command_timeout_s.max(0.01));
        let mut attempts = CommandAttempts::new(command, inner.cfg.command_attempts, timeout);
        if !inner.telemetry_tx.borrow().connected {
            return Err(CommandError::LinkDown {
                command: attempts.name().to_string(),
            });
        }
        let _serial = inner.command_lock.lock().await;
        let (tx, mut rx) = mpsc::channel(WAITER_QUEUE);
        lock(&inner.acks).insert(command as u32, tx);
        let _guard = AckGuard {
            inner,
            command: command as u32,
        };
        let first_sent = Instant::now();
        let mut step = attempts.start();
        let mut deadline;
        loop {
            match step {
                Step::Done(r) => return r,
                Step::Send { confirmation } => {
                    let msg = COMMAND_LONG_DATA {
                        param1: params[0],
                        param2: params[1],
                        param3: params[2],
                        param4: params[3],
                        param5: params[4],
                        param6: params[5],
                        param7: params[6],
                        command,
                        target_system: inner.cfg.autopilot_sysid,
                        target_component: inner.cfg.autopilot_compid,
                        confirmation,
                    };
                    if let Err(message) = inner.conn.send(&MavMessage::COMMAND_LONG(msg)).await {
                        return Err(CommandError::Send {
                            command: attempts.name().to_string(),
                            message,
                        });
                    }
                    deadline = tokio::time::Instant::now() + timeout;
                }
                Step::Wait => deadline = tokio::time::Instant::now() + timeout,
            }
            step = match tokio::time::timeout_at(deadline, rx.recv()).await {
                Err(_) => attempts.on_timeout(),
                Ok(None) => {
                    return Err(CommandError::LinkDown {
                        command: attempts.name().to_string(),
                    })
                }
                Ok(Some(result)) => {
                    let reason = if CommandAttempts::is_denial(result) {
                        match inner.reason_since(first_sent) {
                            Some(r) => Some(r),
                            None => {
                                tokio::time::sleep(REASON_GRACE).await;
                                inner.reason_since(first_sent)
                            }
                        }
                    } else {
                        None
                    };
                    attempts.on_ack(result, reason)
                }
            };
        }
    }

    pub async fn arm(&self, force: bool) -> Result<(), CommandError> {
        let p2 = if force { command::ARM_FORCE_MAGIC } else { 0.0 };
        self.command_long(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await
    }

    pub async fn disarm(&self, force: bool) -> Result<(), CommandError> {
        let p2 = if force { command::ARM_FORCE_MAGIC } else { 0.0 };
        self.command_long(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await
    }

    /// DO_SET_MODE in PX4's form (param1 base_mode with CUSTOM_MODE_ENABLED, param2 main, param3 sub).
    pub async fn set_mode(&self, mode: Px4Mode) -> Result<(), CommandError> {
        self.command_long(MavCmd::MAV_CMD_DO_SET_MODE, mode.do_set_mode_params())
            .await
    }

    /// NAV_LAND (AUTO.LAND).
    pub async fn land(&self) -> Result<(), CommandError> {
        // NaN yaw/lat/lon/alt: "use the current", as PX4 reads them.
        let nan = f32::NAN;
        self.command_long(
            MavCmd::MAV_CMD_NAV_LAND,
            [0.0, 0.0, 0.0, nan, nan, nan, nan],
        )
        .await
    }

    /// AUTO.LOITER.
    pub async fn hold(&self) -> Result<(), CommandError> {
        self.set_mode(Px4Mode::AutoLoiter).await
    }

    /// Sends `msg` and waits for a PARAM_VALUE named `name`, retrying on timeout.
    async fn param_exchange(&self, name: &str, msg: MavMessage) -> Result<ParamValue, ParamError> {
        let inner = &*self.inner;
        if !inner.telemetry_tx.borrow().connected {
            return Err(ParamError::LinkDown {
                name: name.to_string(),
            });
        }
        let timeout = Duration::from_secs_f64(inner.cfg.param_timeout_s.max(0.01));
        let attempts = inner.cfg.param_attempts.max(1);
        let _serial = inner.param_lock.lock().await;
        let (tx, mut rx) = mpsc::channel(WAITER_QUEUE);
        lock(&inner.param_waiters).push((name.to_string(), tx));
        struct Remove<'a>(&'a Inner, String);
        impl Drop for Remove<'_> {
            fn drop(&mut self) {
                lock(&self.0.param_waiters).retain(|(n, _)| *n != self.1);
            }
        }
        let _guard = Remove(inner, name.to_string());
        for _ in 0..attempts {
            if inner.conn.send(&msg).await.is_err() {
                return Err(ParamError::LinkDown {
                    name: name.to_string(),
                });
            }
            match tokio::time::timeout(timeout, rx.recv()).await {
                Ok(Some(v)) => return Ok(v),
                Ok(None) => {
                    return Err(ParamError::LinkDown {
                        name: name.to_string(),
                    })
                }
                Err(_) => {}
            }
        }
        Err(ParamError::Timeout {
            name: name.to_string(),
            attempts,
            timeout,
        })
    }

    pub async fn param_get(&self, name: &str) -> Result<ParamValue, ParamError> {
        let id = params::encode_name(name)?;
        let msg = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: self.inner.cfg.autopilot_sysid,
            target_component: self.inner.cfg.autopilot_compid,
            param_id: id.into(),
        });
        self.param_exchange(name, msg).await
    }

    /// Sets and waits for the PARAM_VALUE echo; returns the echoed value.
    pub async fn param_set(&self, name: &str, value: ParamValue) -> Result<ParamValue, ParamError> {
        let id = params::encode_name(name)?;
        let (param_value, param_type) = value.to_wire();
        let msg = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value,
            target_system: self.inner.cfg.autopilot_sysid,
            target_component: self.inner.cfg.autopilot_compid,
            param_id: id.into(),
            param_type,
        });
        let got = self.param_exchange(name, msg).await?;
        if !got.matches(value) {
            return Err(ParamError::Mismatch {
                name: name.to_string(),
                wanted: value,
                got,
            });
        }
        Ok(got)
    }

    /// The offboard setpoint streamer.
    pub fn offboard(&self) -> &Offboard {
        &self.inner.offboard
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    /// The shipped defaults (config.toml) with short command/param timeouts.
    fn defaults() -> crate::config::Config {
        crate::config::parse(crate::config::DEFAULT_TOML)
            .unwrap_or_else(|_| panic!("the built-in config.toml does not parse"))
    }

    fn cfg() -> LinkConfig {
        LinkConfig {
            address: "udpin:127.0.0.1:0".into(),
            command_timeout_s: 0.1,
            command_attempts: 2,
            param_timeout_s: 0.1,
            param_attempts: 2,
            ..defaults().link
        }
    }

    fn off() -> OffboardSetup {
        OffboardSetup::without_law(defaults().offboard.rate_hz)
    }

    #[tokio::test]
    async fn refuses_the_autopilots_own_identity() {
        let (_tx, rx) = watch::channel(false);
        let bad = LinkConfig { compid: 1, ..cfg() };
        match Link::start(&bad, off(), rx).await {
            Err(e @ LinkError::BadConfig(_)) => assert!(e.to_string().contains("compid 1"), "{e}"),
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("started as the autopilot"),
        }
    }

    #[tokio::test]
    async fn nothing_goes_out_before_the_autopilot_is_heard() {
        let (_tx, rx) = watch::channel(false);
        let link = Link::start(&cfg(), off(), rx).await.unwrap();
        assert!(matches!(
            link.arm(false).await,
            Err(CommandError::LinkDown { .. })
        ));
        assert!(matches!(
            link.param_get("EKF2_EV_CTRL").await,
            Err(ParamError::LinkDown { .. })
        ));
        assert!(matches!(
            link.param_get("A_NAME_LONGER_THAN_16").await,
            Err(ParamError::NameTooLong { .. })
        ));
        assert!(matches!(
            link.wait_connected(Duration::from_millis(50)).await,
            Err(LinkError::NoHeartbeat(_))
        ));
        assert!(!link.telemetry().borrow().connected);
    }
}
