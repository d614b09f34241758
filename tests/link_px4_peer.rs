//! The link against a real pymavlink process playing PX4 (`tests/peers/px4_peer.py`), over real
//! UDP sockets on OS-assigned ports; the last two tests run the same peer over TCP (pymavlink's
//! `tcp:` client to the link's `tcpin:`) and over serial (the link and pymavlink each open one
//! end of a null-modem cable made of two ptys). Each test starts its own link and its own peer.
//!
//! The peer needs Python with pymavlink: `$AEROGRASP_PYTHON`, else `<repo>/.venv/bin/python`.
//! With neither, each test prints why and passes without running (nothing to test against).

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use aerograsp::config::{LinkConfig, OffboardConfig, VioConfig, VioInputFrame, VioOutput};
use aerograsp::link::{self, CommandError, Link, ParamValue, Setpoint};
use nalgebra::Vector3;
use serde_json::Value;
use tokio::sync::{mpsc, watch};

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("AEROGRASP_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    p.exists().then_some(p)
}

/// The peer process; killed and reaped on drop, whatever the test did.
struct Peer {
    child: Child,
    rx: mpsc::UnboundedReceiver<Value>,
    seen: Vec<Value>,
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Peer {
    async fn start(link_port: u16, extra: &[&str]) -> Option<Peer> {
        Peer::start_at(&format!("127.0.0.1:{link_port}"), extra).await
    }

    /// The peer sending to `target` (HOST:PORT, or a device with `--transport serial`).
    async fn start_at(target: &str, extra: &[&str]) -> Option<Peer> {
        let Some(py) = python() else {
            panic!(
                "no python with pymavlink: run scripts/setup (or set AEROGRASP_PYTHON); \
                 this test needs its real peer"
            );
        };
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peers/px4_peer.py");
        let mut child = Command::new(py)
            .arg(script)
            .arg("--target")
            .arg(target)
            .arg("--duration")
            .arg("45")
            .args(extra)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the peer");
        let stdout = child.stdout.take().expect("peer stdout");
        let (tx, rx) = mpsc::unbounded_channel();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    if tx.send(v).is_err() {
                        break;
                    }
                }
            }
        });
        let mut peer = Peer {
            child,
            rx,
            seen: Vec::new(),
        };
        peer.wait_for(|v| v["ev"] == "ready", Duration::from_secs(20))
            .await
            .expect("peer ready within 20 s");
        Some(peer)
    }

    /// The next event matching `pred` within `timeout` (events before it are kept in `seen`).
    async fn wait_for(
        &mut self,
        pred: impl Fn(&Value) -> bool,
        timeout: Duration,
    ) -> Option<Value> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.rx.recv()).await {
                Ok(Some(v)) => {
                    self.seen.push(v.clone());
                    if pred(&v) {
                        return Some(v);
                    }
                }
                _ => return None,
            }
        }
    }

    /// Every event for `dur`.
    async fn collect(&mut self, dur: Duration) -> Vec<Value> {
        let deadline = tokio::time::Instant::now() + dur;
        let mut out = Vec::new();
        while let Ok(Some(v)) = tokio::time::timeout_at(deadline, self.rx.recv()).await {
            self.seen.push(v.clone());
            out.push(v);
        }
        out
    }
}

fn link_cfg() -> LinkConfig {
    LinkConfig {
        heartbeat_hz: 1.0,
        command_timeout_s: 0.4,
        command_attempts: 3,
        param_timeout_s: 0.4,
        param_attempts: 3,
        timesync_hz: 10.0,
        ..common::link_cfg("udpin:127.0.0.1:0")
    }
}

/// The VIO input on a free loopback port, ENU/FLU in as the paper's VINS-mono gives it.
fn vio_cfg(output: VioOutput) -> VioConfig {
    VioConfig {
        address: "udpin:127.0.0.1:0".into(),
        input_frame: VioInputFrame::EnuFlu,
        output,
        position_variance_m2: 0.0025,
        orientation_variance_rad2: 0.0025,
        min_rate_hz: 5.0,
        stale_after_s: 0.5,
        reset_jump_m: 0.5,
        source_sysid: 0,
        allow_remote: false,
    }
}

fn offboard_cfg() -> OffboardConfig {
    OffboardConfig {
        rate_hz: 50.0,
        pos_kp_xy: 0.95,
        max_vel_up_mps: 0.7,
        ..common::offboard_cfg()
    }
}

struct Rig {
    link: Link,
    peer: Peer,
    _shutdown: watch::Sender<bool>,
}

async fn rig(extra: &[&str]) -> Option<Rig> {
    rig_with(link_cfg(), extra).await
}

async fn rig_with(cfg: LinkConfig, extra: &[&str]) -> Option<Rig> {
    rig_started(cfg, |link| {
        let port = link.local_addr().expect("udpin reports its port").port();
        Peer::start(port, extra)
    })
    .await
}

/// The link under test on `cfg`, with the daemon's companion position law.
async fn start_link(cfg: &LinkConfig, shutdown: watch::Receiver<bool>) -> Link {
    Link::start(
        cfg,
        aerograsp::guidance::offboard_setup(&offboard_cfg()),
        shutdown,
    )
    .await
    .expect("link starts")
}

/// Starts the link, then the peer `start_peer` makes for it, and waits for the heartbeat.
async fn rig_started<F: std::future::Future<Output = Option<Peer>>>(
    cfg: LinkConfig,
    start_peer: impl FnOnce(&Link) -> F,
) -> Option<Rig> {
    let (shutdown, rx) = watch::channel(false);
    let link = start_link(&cfg, rx).await;
    let peer = start_peer(&link).await?;
    link.wait_connected(Duration::from_secs(10))
        .await
        .expect("autopilot heartbeat");
    Some(Rig {
        link,
        peer,
        _shutdown: shutdown,
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn heartbeat_identity_and_telemetry() {
    let Some(mut r) = rig(&[]).await else { return };
    let hb = r
        .peer
        .wait_for(|v| v["ev"] == "heartbeat", Duration::from_secs(5))
        .await
        .expect("our heartbeat reaches the peer");
    assert_eq!(hb["sysid"], 1);
    assert_eq!(hb["compid"], 191);
    assert_eq!(hb["type"], 18, "MAV_TYPE_ONBOARD_CONTROLLER");
    assert_eq!(hb["autopilot"], 8, "MAV_AUTOPILOT_INVALID");
    let mut t = r.link.telemetry();
    let t = t
        .wait_for(|t| t.p_ned_m.is_some())
        .await
        .expect("telemetry")
        .clone();
    assert!(t.connected);
    assert_eq!(t.mode, Some(link::Px4Mode::Posctl));
    assert!(!t.armed);
    assert_eq!(t.p_ned_m, Some(Vector3::new(1.0, 2.0, -3.0)));
}

/// The SET_MESSAGE_INTERVAL requests the peer saw, as (message id, interval µs), until every
/// stream of the table was asked for once (or `within` ran out).
async fn rate_requests_seen(peer: &mut Peer, within: Duration) -> Vec<(u64, f64)> {
    let want = link::rates::STREAM_RATES.len();
    let mut got: Vec<(u64, f64)> = Vec::new();
    let deadline = Instant::now() + within;
    while got.len() < want {
        let left = deadline.saturating_duration_since(Instant::now());
        let Some(v) = peer.wait_for(|v| v["ev"] == "message_interval", left).await else {
            break;
        };
        got.push((
            v["msg_id"].as_u64().unwrap(),
            v["interval_us"].as_f64().unwrap(),
        ));
    }
    got
}

fn expected_rate_requests() -> Vec<(u64, f64)> {
    link::rates::STREAM_RATES
        .iter()
        .map(|r| (r.msg_id as u64, 1e6 / r.hz))
        .collect()
}

async fn all_rates_accepted(link: &Link, within: Duration) -> bool {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        if link
            .rate_requests()
            .iter()
            .all(|r| r.outcome == link::RateOutcome::Accepted)
        {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    false
}

/// The link asks for every stream it relies on when the autopilot appears and again when a
/// lost link comes back (a PX4 that restarted is at its defaults again); before, it asked for
/// nothing and lived on PX4's ONBOARD defaults.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_rates_are_requested_on_connect_and_after_a_regained_link() {
    let cfg = LinkConfig {
        link_timeout_s: 1.5,
        heartbeat_timeout_s: 3.5,
        ..link_cfg()
    };
    let Some(mut r) = rig_with(cfg, &["--silent-at", "3.0", "--silent-for", "3.0"]).await else {
        return;
    };
    let first = rate_requests_seen(&mut r.peer, Duration::from_secs(3)).await;
    assert_eq!(first, expected_rate_requests());
    assert!(
        all_rates_accepted(&r.link, Duration::from_secs(2)).await,
        "{:?}",
        r.link.rate_requests()
    );
    let mut events = r.link.events();
    assert_eq!(
        next_link_event(&mut events).await,
        Some(link::LinkEvent::Lost)
    );
    let deadline = Instant::now() + Duration::from_secs(1);
    while !r
        .link
        .rate_requests()
        .iter()
        .all(|r| r.outcome == link::RateOutcome::Pending)
    {
        assert!(
            Instant::now() < deadline,
            "a lost link forgets the outcomes"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(
        next_link_event(&mut events).await,
        Some(link::LinkEvent::Regained)
    );
    let again = rate_requests_seen(&mut r.peer, Duration::from_secs(3)).await;
    assert_eq!(
        again,
        expected_rate_requests(),
        "asked again after the link came back"
    );
    assert!(all_rates_accepted(&r.link, Duration::from_secs(2)).await);
}

/// An autopilot that never answers SET_MESSAGE_INTERVAL costs one request's retries, not one per
/// stream: the round stops, the failure is reported, and commands behind it go through.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unanswered_rate_request_ends_the_round() {
    let Some(mut r) = rig(&["--ignore-message-interval"]).await else {
        return;
    };
    let t0 = Instant::now();
    r.link
        .arm(false)
        .await
        .expect("arm goes through behind the rate requests");
    let waited = t0.elapsed();
    // one request: 3 attempts of 0.4 s; six would be 7.2 s
    assert!(waited < Duration::from_secs(4), "arm waited {waited:?}");
    r.peer.collect(Duration::from_secs(2)).await; // into `seen`
    let asked: Vec<u64> = r
        .peer
        .seen
        .iter()
        .filter(|v| v["ev"] == "message_interval")
        .map(|v| v["msg_id"].as_u64().unwrap())
        .collect();
    let first = link::rates::STREAM_RATES[0].msg_id as u64;
    assert_eq!(
        asked,
        vec![first; 3],
        "three tries of the first stream, nothing after"
    );
    let report = r.link.rate_requests();
    assert!(
        matches!(report[0].outcome, link::RateOutcome::Failed { .. }),
        "{report:?}"
    );
    assert!(report[1..]
        .iter()
        .all(|r| r.outcome == link::RateOutcome::Pending));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dropped_ack_is_retried_with_confirmation() {
    let Some(mut r) = rig(&["--drop-first-command"]).await else {
        return;
    };
    r.link.arm(false).await.expect("arm accepted on the retry");
    let cmds: Vec<_> = r
        .peer
        .seen
        .iter()
        .filter(|v| v["ev"] == "command")
        .cloned()
        .collect();
    let mut cmds = cmds;
    while cmds.len() < 2 {
        let v = r
            .peer
            .wait_for(|v| v["ev"] == "command", Duration::from_secs(2))
            .await
            .expect("both sends seen");
        cmds.push(v);
    }
    assert_eq!(cmds[0]["confirmation"], 0);
    assert_eq!(cmds[1]["confirmation"], 1);
    assert_eq!(cmds[1]["command"], 400);
    assert_eq!(cmds[1]["params"][0], 1.0);
    assert_eq!(cmds[1]["target"], serde_json::json!([1, 1]));
    assert_eq!(
        (cmds[1]["sysid"].clone(), cmds[1]["compid"].clone()),
        (1.into(), 191.into())
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn denial_carries_statustext_reason() {
    let reason = "Arming denied: no valid position estimate";
    let Some(r) = rig(&["--deny-arm", reason]).await else {
        return;
    };
    let mut events = r.link.events();
    match r.link.arm(false).await {
        Err(CommandError::Denied {
            result,
            reason: Some(got),
            ..
        }) => {
            assert_eq!(result, "MAV_RESULT_TEMPORARILY_REJECTED");
            assert_eq!(got, reason);
        }
        other => panic!("expected a denial with reason, got {other:?}"),
    }
    // The STATUSTEXT is also an event.
    let ev = tokio::time::timeout(Duration::from_secs(2), async {
        loop {
            if let Ok(link::LinkEvent::StatusText { text, .. }) = events.recv().await {
                return text;
            }
        }
    })
    .await
    .expect("statustext event");
    assert_eq!(ev, reason);
    // Mode, land and hold go through too (accepted by this peer); DO_SET_MODE in PX4's form.
    r.link
        .set_mode(link::Px4Mode::Offboard)
        .await
        .expect("set_mode");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn set_mode_sends_main_and_sub() {
    let Some(mut r) = rig(&[]).await else { return };
    r.link
        .set_mode(link::Px4Mode::AutoLand)
        .await
        .expect("set_mode");
    let c = r
        .peer
        .seen
        .iter()
        .chain(std::iter::empty())
        .find(|v| v["ev"] == "command")
        .cloned();
    let c = match c {
        Some(c) => c,
        None => r
            .peer
            .wait_for(|v| v["ev"] == "command", Duration::from_secs(2))
            .await
            .unwrap(),
    };
    assert_eq!(c["command"], 176);
    assert_eq!(c["params"], serde_json::json!([1.0, 4.0, 6.0]));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn timesync_answered_and_offset_converges() {
    let Some(mut r) = rig(&[]).await else { return };
    let reply = r
        .peer
        .wait_for(|v| v["ev"] == "timesync_reply", Duration::from_secs(5))
        .await
        .expect("our answer to the peer's TIMESYNC");
    assert!(reply["tc1"].as_i64().unwrap() > 0);
    assert_eq!(reply["ours"], true, "ts1 echoed unchanged");
    let mut ts = r.link.timesync();
    let s = tokio::time::timeout(Duration::from_secs(10), ts.wait_for(|s| s.converged))
        .await
        .expect("converges within 10 s")
        .expect("timesync channel");
    let s = *s;
    assert!(s.samples >= aerograsp::link::timesync::CONVERGENCE_SAMPLES);
    assert!(s.rtt_ns.unwrap() < 10_000_000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn setpoint_stream_rate_and_mask() {
    let Some(mut r) = rig(&[]).await else { return };
    let mut t = r.link.telemetry();
    // hold takes a fresh position and heading (a stale one would be "stand still, yaw ignored")
    t.wait_for(|t| {
        let now = Instant::now();
        t.fresh_p_ned_m(now).is_some() && t.fresh_yaw_rad(now).is_some()
    })
    .await
    .expect("position and attitude telemetry");
    let off = r.link.offboard();
    assert!(!off.is_streaming());
    // No setpoint set: start() holds the current position.
    off.start();
    let first = r
        .peer
        .wait_for(|v| v["ev"] == "setpoint", Duration::from_secs(3))
        .await
        .expect("setpoints arrive");
    assert_eq!(first["type_mask"], 2552);
    assert_eq!(first["frame"], 1);
    assert_eq!(first["target"], serde_json::json!([1, 1]));
    assert_eq!(
        (first["x"].as_f64(), first["z"].as_f64()),
        (Some(1.0), Some(-3.0))
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(off.streaming_for() > Duration::from_millis(200));
    let events = r.peer.collect(Duration::from_secs(10)).await;
    let times: Vec<f64> = events
        .iter()
        .filter(|v| v["ev"] == "setpoint")
        .map(|v| v["t"].as_f64().unwrap())
        .collect();
    let rate = (times.len() - 1) as f64 / (times[times.len() - 1] - times[0]);
    assert!(
        (rate - 50.0).abs() <= 2.5,
        "rate {rate:.2} Hz over {} setpoints",
        times.len()
    );
    // Velocity setpoints carry the other mask.
    off.set(Setpoint::Velocity {
        v_ned_mps: Vector3::new(0.0, 0.0, -0.5),
        yaw_rad: 0.0,
    });
    let v = r
        .peer
        .wait_for(
            |v| v["ev"] == "setpoint" && v["type_mask"] == 2503,
            Duration::from_secs(2),
        )
        .await
        .expect("velocity setpoint");
    assert_eq!(v["vz"], -0.5);
    // The companion loop: target 1 m north of the peer's (1, 2, -3) → vx = kp·1 = 0.95.
    off.set(Setpoint::CompanionPosition {
        p_ned_m: Vector3::new(2.0, 2.0, -3.0),
        yaw_rad: 0.0,
    });
    let v = r
        .peer
        .wait_for(
            |v| v["ev"] == "setpoint" && (v["vx"].as_f64().unwrap_or(0.0) - 0.95).abs() < 1e-3,
            Duration::from_secs(2),
        )
        .await
        .expect("companion PID velocity");
    assert_eq!(v["type_mask"], 2503);
    off.stop();
    assert_eq!(off.streaming_for(), Duration::ZERO);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn aiding_forwarded_rotated_to_ned() {
    let (shutdown, rx) = watch::channel(false);
    let link = start_link(&link_cfg(), rx.clone()).await;
    let vio_cfg = vio_cfg(VioOutput::Odometry);
    let vio = link::vision::spawn(&vio_cfg, link.clone(), rx)
        .await
        .expect("vio");
    let vio_port = vio.local_addr().expect("vio port").port();
    let port = link.local_addr().unwrap().port();
    let vio_target = format!("127.0.0.1:{vio_port}");
    let Some(mut peer) = Peer::start(port, &["--vio-target", &vio_target]).await else {
        return;
    };
    link.wait_connected(Duration::from_secs(10))
        .await
        .expect("heartbeat");
    let o = peer
        .wait_for(|v| v["ev"] == "odometry", Duration::from_secs(5))
        .await
        .expect("aiding forwarded");
    assert_eq!(
        (o["x"].as_f64(), o["y"].as_f64(), o["z"].as_f64()),
        (Some(2.0), Some(1.0), Some(-3.0))
    );
    assert_eq!(o["frame_id"], 1, "MAV_FRAME_LOCAL_NED");
    assert_eq!(o["child_frame_id"], 12, "MAV_FRAME_BODY_FRD");
    assert_eq!(o["estimator_type"], 3, "MAV_ESTIMATOR_TYPE_VIO");
    assert!((o["cov"][0].as_f64().unwrap() - 0.0025).abs() < 1e-6);
    let mut status = vio.status();
    let s = tokio::time::timeout(
        Duration::from_secs(5),
        status.wait_for(|s| s.forwarded > 20 && s.rate_hz > 20.0),
    )
    .await
    .expect("vio status")
    .unwrap()
    .clone();
    assert!(!s.stale);
    assert_eq!(s.resets, 0);
    drop(shutdown);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn params_bytewise_and_ekf2_preflight() {
    let Some(mut r) = rig(&[]).await else { return };
    let echoed = r
        .link
        .param_set("EKF2_EV_CTRL", ParamValue::Int32(3))
        .await
        .expect("set");
    assert_eq!(echoed, ParamValue::Int32(3));
    let ev = r
        .peer
        .wait_for(|v| v["ev"] == "param_set", Duration::from_secs(2))
        .await
        .expect("param_set seen");
    assert_eq!(ev["name"], "EKF2_EV_CTRL");
    assert_eq!(ev["bits"], 3, "INT32 is bit-copied, not converted to 3.0");
    assert_eq!(ev["type"], 6);
    assert_eq!(
        r.link.param_get("EKF2_EV_CTRL").await.unwrap(),
        ParamValue::Int32(3)
    );
    assert_eq!(
        r.link.param_get("COM_OF_LOSS_T").await.unwrap(),
        ParamValue::Real32(1.0)
    );
    assert!(matches!(
        r.link.param_get("NO_SUCH_PARAM").await,
        Err(aerograsp::link::ParamError::Timeout { attempts: 3, .. })
    ));
    let mut cfg = aerograsp::config::Ekf2Config {
        apply: false,
        ev_ctrl: 1,
        hgt_ref: 2,
        ev_delay_ms: 140.0,
        of_loss_t_s: 1.0,
        obl_rc_act: 4,
    };
    let e = link::params::ekf2_preflight(&r.link, &cfg)
        .await
        .unwrap_err();
    let link::params::PreflightError::Mismatches(m) = e else {
        panic!("{e}")
    };
    let names: Vec<_> = m.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "EKF2_EV_CTRL",
            "EKF2_HGT_REF",
            "EKF2_EV_DELAY",
            "COM_OBL_RC_ACT"
        ]
    );
    cfg.apply = true;
    let applied = link::params::ekf2_preflight(&r.link, &cfg)
        .await
        .expect("applied");
    assert_eq!(applied.len(), 4);
    assert!(applied
        .iter()
        .any(|a| a.name == "EKF2_HGT_REF" && a.reboot_required));
    assert!(applied
        .iter()
        .any(|a| a.name == "EKF2_EV_DELAY" && !a.reboot_required));
    assert!(
        link::params::ekf2_preflight(&r.link, &cfg)
            .await
            .unwrap()
            .is_empty(),
        "now matching"
    );
}

/// Waits for the peer's garbage burst (`--garbage-at`) and checks that each kind in it was
/// skipped and counted; returns the stats after it.
async fn garbage_counted(r: &mut Rig) -> link::LinkStats {
    r.peer
        .wait_for(|v| v["ev"] == "garbage_sent", Duration::from_secs(5))
        .await
        .expect("garbage sent");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = r.link.stats();
    assert!(s.malformed >= 3, "{s:?}");
    assert!(s.unknown_id >= 1, "the unknown-id start: {s:?}");
    assert!(s.bad_crc >= 1, "the flipped CRC byte: {s:?}");
    assert!(s.undecodable >= 1, "the out-of-range enum: {s:?}");
    assert!(s.foreign >= 1, "sysid 42: {s:?}");
    assert!(s.skipped_bytes >= 47, "{s:?}");
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_bytes_counted_and_skipped() {
    let Some(mut r) = rig(&["--garbage-at", "1.5"]).await else {
        return;
    };
    let before = garbage_counted(&mut r).await;
    // The reader survived: frames keep coming and commands still work.
    r.link
        .arm(false)
        .await
        .expect("link still works after garbage");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let after = r.link.stats();
    assert!(after.frames_received > before.frames_received);
    assert!(after.frames_sent > 0);
    assert!(r.link.telemetry().borrow().connected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silence_loses_the_link_and_a_heartbeat_regains_it() {
    let cfg = LinkConfig {
        link_timeout_s: 1.5,
        heartbeat_timeout_s: 3.5,
        ..link_cfg()
    };
    // Silence starts after the peer's second heartbeat (1 Hz from its start): with 0.5 s a peer
    // that stalled at start-up under load could go silent before its first heartbeat.
    let Some(r) = rig_with(cfg, &["--silent-at", "1.5", "--silent-for", "3.0"]).await else {
        return;
    };
    let mut events = r.link.events();
    assert_eq!(
        next_link_event(&mut events).await,
        Some(link::LinkEvent::Lost)
    );
    assert!(!r.link.telemetry().borrow().connected);
    assert!(matches!(
        r.link.arm(false).await,
        Err(CommandError::LinkDown { .. })
    ));
    assert_eq!(
        next_link_event(&mut events).await,
        Some(link::LinkEvent::Regained)
    );
    assert!(r.link.telemetry().borrow().connected);
}

/// Heartbeats stop, telemetry goes on: up through a missed beat or two, lost at the heartbeat
/// bound. With the old heartbeat-only 1.5 s this lost the link 1.5 s after the last beat.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missed_heartbeats_with_telemetry_lose_the_link_only_at_the_heartbeat_bound() {
    let cfg = LinkConfig {
        link_timeout_s: 1.5,
        heartbeat_timeout_s: 3.5,
        ..link_cfg()
    };
    let Some(r) = rig_with(
        cfg,
        &["--no-heartbeat-at", "1.5", "--no-heartbeat-for", "8.0"],
    )
    .await
    else {
        return;
    };
    let mut events = r.link.events();
    let started = Instant::now();
    assert_eq!(
        next_link_event(&mut events).await,
        Some(link::LinkEvent::Lost)
    );
    // The last heartbeat came at about 1.0 s of the peer's clock, before `started`; the link
    // connected on the first (0 s): lost about 4.5 s after connecting (it was 2.5 s with the
    // heartbeat-only 1.5 s bound).
    let after = started.elapsed();
    assert!(
        after >= Duration::from_millis(3200),
        "lost {after:?} after connecting: a missed heartbeat with telemetry flowing is not a lost link"
    );
    assert!(!r.link.telemetry().borrow().connected);
}

/// The next loss/regain event (STATUSTEXTs skipped), within 6 s. `Connected` is skipped too:
/// the link flips `telemetry.connected` before it broadcasts the event (so that a receiver of
/// `Lost`/`Regained` sees the new state), so a subscription made right after `wait_connected`
/// can still catch the start-up `Connected`.
async fn next_link_event(
    events: &mut tokio::sync::broadcast::Receiver<link::LinkEvent>,
) -> Option<link::LinkEvent> {
    let fut = async {
        loop {
            match events.recv().await {
                Ok(link::LinkEvent::StatusText { .. } | link::LinkEvent::Connected) => continue,
                Ok(e) => return Some(e),
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(_) => return None,
            }
        }
    };
    tokio::time::timeout(Duration::from_secs(6), fut)
        .await
        .ok()
        .flatten()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_vio_rate_measured_and_stale_detected() {
    let (shutdown, rx) = watch::channel(false);
    let link = start_link(&link_cfg(), rx.clone()).await;
    let vio_cfg = vio_cfg(VioOutput::VisionPositionEstimate);
    let vio = link::vision::spawn(&vio_cfg, link.clone(), rx)
        .await
        .expect("vio");
    let vio_target = format!("127.0.0.1:{}", vio.local_addr().unwrap().port());
    let port = link.local_addr().unwrap().port();
    let Some(peer) = Peer::start(port, &["--vio-target", &vio_target, "--vio-rate", "4"]).await
    else {
        return;
    };
    let mut status = vio.status();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let s = status.borrow_and_update().clone();
    assert!((s.rate_hz - 4.0).abs() < 1.0, "rate {:.2} Hz", s.rate_hz);
    assert!(!s.stale);
    assert!(s.forwarded >= 8, "{s:?}");
    // The VIO (the peer) goes away: the status turns stale.
    drop(peer);
    let s = tokio::time::timeout(Duration::from_secs(3), status.wait_for(|s| s.stale))
        .await
        .expect("stale within 3 s")
        .unwrap()
        .clone();
    assert!(s.last_age_s.unwrap() > 0.5);
    drop(shutdown);
}

/// Two raw ptys joined master to master by two copying threads: a serial cable between their
/// slaves. The threads end when both ends of a side are closed (the master reads EIO).
struct NullModem {
    ends: [String; 2],
    slave_fds: [libc::c_int; 2],
}

impl NullModem {
    fn new() -> NullModem {
        let mut masters = Vec::new();
        let mut ends = Vec::new();
        let mut slave_fds = Vec::new();
        for _ in 0..2 {
            let (master, slave_fd, path) = common::pty::open_raw();
            ends.push(path);
            masters.push(master);
            slave_fds.push(slave_fd);
        }
        for (from, to) in [(0, 1), (1, 0)] {
            let mut r = masters[from].try_clone().unwrap();
            let mut w = masters[to].try_clone().unwrap();
            std::thread::spawn(move || {
                let _ = std::io::copy(&mut r, &mut w);
            });
        }
        NullModem {
            ends: [ends[0].clone(), ends[1].clone()],
            slave_fds: [slave_fds[0], slave_fds[1]],
        }
    }
}

impl Drop for NullModem {
    fn drop(&mut self) {
        for fd in self.slave_fds {
            unsafe { libc::close(fd) };
        }
    }
}

/// The peer over a stream transport: who the peer is, what it sent, and what the link counted.
async fn stream_peer_rig(
    cfg: LinkConfig,
    peer_target: impl FnOnce(&Link) -> (String, &'static str),
) -> Option<Rig> {
    rig_started(cfg, |link| {
        let (target, transport) = peer_target(link);
        async move {
            Peer::start_at(&target, &["--transport", transport, "--garbage-at", "2.0"]).await
        }
    })
    .await
}

/// What every stream transport must do with the pymavlink peer: both heartbeats, telemetry,
/// TIMESYNC answered both ways, a command acknowledged, and the peer's garbage counted.
async fn peer_works_over_a_stream(mut r: Rig) {
    let hb = r
        .peer
        .wait_for(|v| v["ev"] == "heartbeat", Duration::from_secs(5))
        .await
        .expect("our heartbeat reaches the peer");
    assert_eq!(
        (hb["sysid"].clone(), hb["compid"].clone()),
        (1.into(), 191.into())
    );
    let mut t = r.link.telemetry();
    let got = tokio::time::timeout(Duration::from_secs(5), t.wait_for(|t| t.p_ned_m.is_some()))
        .await
        .expect("telemetry within 5 s")
        .expect("telemetry")
        .p_ned_m;
    assert_eq!(got, Some(Vector3::new(1.0, 2.0, -3.0)));
    let reply = r
        .peer
        .wait_for(|v| v["ev"] == "timesync_reply", Duration::from_secs(5))
        .await
        .expect("our answer to the peer's TIMESYNC");
    assert_eq!(reply["ours"], true);
    r.link.arm(false).await.expect("arm acknowledged");
    garbage_counted(&mut r).await;
    let mut ts = r.link.timesync();
    tokio::time::timeout(Duration::from_secs(10), ts.wait_for(|s| s.converged))
        .await
        .expect("timesync converges within 10 s")
        .expect("timesync channel");
    assert!(r.link.telemetry().borrow().connected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_over_tcp() {
    let cfg = LinkConfig {
        address: "tcpin:127.0.0.1:0".into(),
        ..link_cfg()
    };
    let Some(r) = stream_peer_rig(cfg, |link| {
        let at = link.local_addr().expect("tcpin reports its address");
        (at.to_string(), "tcp")
    })
    .await
    else {
        return;
    };
    peer_works_over_a_stream(r).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_over_serial() {
    let cable = NullModem::new();
    let cfg = LinkConfig {
        address: format!("serial:{}:921600", cable.ends[0]),
        ..link_cfg()
    };
    let peer_end = cable.ends[1].clone();
    let Some(r) = stream_peer_rig(cfg, move |_| (peer_end, "serial")).await else {
        return;
    };
    peer_works_over_a_stream(r).await;
    drop(cable);
}
