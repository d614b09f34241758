//! The async side of the flight log: one task per mission that taps the link, follows the event
//! stream, the vision output and the arm, and hands each as a [`Record`] to the writer thread. It
//! never waits on anyone: every hand-over is a `try_send` that counts what a full channel
//! refused, the link's tap included (a recorder behind never slows a setpoint).
//!
//! It starts before the mission is spawned (so the first phase is in the log) and ends
//! [`TAIL_AFTER_END`] after the mission's end (the last of the landing's telemetry), when asked
//! ([`Recorder::stop`], a new mission), or at daemon shutdown. Snapshots are asked of the vision
//! task at the grasp's key moments: `detected` (the first boxes once the grasp task runs, or once
//! the mission runs for other kinds), and the `settle`, `close` and `release` grasp events.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use tokio::sync::{broadcast, oneshot, watch};
use tokio::task::JoinHandle;

use super::records::{ArmLine, BoxLine, DetectionLine, FlightMeta, SetpointLine};
use super::writer::{self, Drops, Record};
use crate::arm::ArmHandle;
use crate::config::Config;
use crate::link::tap::{now_us, FrameSink, WireFrame};
use crate::link::{Link, Setpoint};
use crate::mission::grasp::Vehicle;
use crate::mission::grasp_geometry::{target_ned, CameraMount};
use crate::mission::grasp_shell::vehicle_of;
use crate::mission::Event;
use crate::shutdown::wait_true;
use crate::vision::grab::FrameGrabs;
use crate::vision::obb::Obb;
use crate::vision::pipeline::VisionOutput;

/// How often the arm's report is sampled.
pub const ARM_HZ: f64 = 5.0;
/// How often the mission's setpoint is sampled (the mission moves it at its 20 Hz tick, mostly
/// in steps; 10 Hz shows every hold point and the ramps' shape).
pub const SETPOINT_HZ: f64 = 10.0;
/// Records waiting for the writer at most: about 4 s of PX4's onboard stream.
const CHANNEL: usize = 4096;
/// Recording goes on this long after the mission's end.
pub const TAIL_AFTER_END: Duration = Duration::from_secs(2);
/// A snapshot not delivered within this (no camera frame came) is given up.
const GRAB_WAIT: Duration = Duration::from_secs(1);

/// What a recorder reads. `events` must be subscribed before the mission starts.
pub struct Sources {
    pub link: Link,
    pub events: broadcast::Receiver<Event>,
    pub vision: Option<watch::Receiver<Option<VisionOutput>>>,
    pub grabs: Option<FrameGrabs>,
    pub arm: Option<ArmHandle>,
    pub shutdown: watch::Receiver<bool>,
}

/// A running recorder.
pub struct Recorder {
    dir: PathBuf,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<()>,
}

/// The link's tap into the writer's channel.
struct TlogSink {
    tx: SyncSender<Record>,
    drops: Arc<Drops>,
}

impl FrameSink for TlogSink {
    fn offer(&self, frame: WireFrame) {
        if self.tx.try_send(Record::Wire(frame)).is_err() {
            self.drops.frames.fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl Recorder {
    /// Starts recording a `kind` mission under `cfg.log.dir` (which must be set). The folder is
    /// made on the writer thread; an error there is logged and the mission flies unrecorded.
    pub fn start(cfg: &Config, kind: &str, sources: Sources) -> Result<Recorder, String> {
        let started_us = now_us();
        let root = PathBuf::from(&cfg.log.dir);
        let name = super::folder_name(started_us, kind);
        let config_toml = toml::to_string(cfg)
            .unwrap_or_else(|e| format!("# the config in force could not be written: {e}\n"));
        let meta = FlightMeta {
            kind: kind.to_string(),
            started_us,
            daemon_version: env!("CARGO_PKG_VERSION").to_string(),
            link_address: cfg.link.address.clone(),
            ..Default::default()
        };
        let (tx, rx) = sync_channel(CHANNEL);
        let drops = Arc::new(Drops::default());
        let thread = writer::spawn(
            root.clone(),
            name.clone(),
            meta,
            config_toml,
            rx,
            drops.clone(),
        )
        .map_err(|e| format!("flightlog: cannot start the writer thread: {e}"))?;
        let sink: Arc<dyn FrameSink> = Arc::new(TlogSink {
            tx: tx.clone(),
            drops: drops.clone(),
        });
        sources.link.tap_frames(sink.clone());
        let (stop_tx, stop_rx) = oneshot::channel();
        let camera_to_body = CameraMount::from_config(&cfg.grasp).camera_to_body();
        let grasp = kind == crate::mission::MissionKind::Grasp.name();
        let task = tokio::spawn(async move {
            let link = sources.link.clone();
            let out = Out { tx, drops };
            collect(sources, &out, stop_rx, camera_to_body, grasp).await;
            link.untap_frames(&sink);
            drop(sink);
            drop(out);
            match tokio::task::spawn_blocking(move || thread.join()).await {
                Ok(Ok(Some((dir, m)))) => tracing::info!(
                    dir = %dir.display(),
                    frames = m.tlog_frames,
                    dropped_frames = m.dropped_frames,
                    dropped_records = m.dropped_records,
                    "flightlog: flight written"
                ),
                Ok(Ok(None)) => {}
                _ => tracing::error!("flightlog: the writer thread failed"),
            }
        });
        Ok(Recorder {
            dir: root.join(name),
            stop: Some(stop_tx),
            task,
        })
    }

    /// Where the flight goes (`-2` is appended by the writer in the rare case it is taken).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Ends the recording soon (the writer finishes on its own).
    pub fn stop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    /// Stops and waits (at most `timeout`) until the folder is complete.
    pub async fn finish(mut self, timeout: Duration) {
        self.stop();
        if tokio::time::timeout(timeout, self.task).await.is_err() {
            tracing::warn!(dir = %self.dir.display(), "flightlog: not finished within {timeout:?}");
        }
    }
}

/// The writer's channel and the drop counters.
struct Out {
    tx: SyncSender<Record>,
    drops: Arc<Drops>,
}

impl Out {
    fn send(&self, record: Record) {
        if self.tx.try_send(record).is_err() {
            self.drops.records.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The snapshot label an event asks for, if any.
fn snapshot_label(event: &Event) -> Option<&'static str> {
    match event {
        Event::Grasp { what, .. } => match what.as_str() {
            "settle" => Some("settle"),
            "close" => Some("close"),
            "release" => Some("release"),
            _ => None,
        },
        _ => None,
    }
}

/// Asks the vision task for the next frame, once per label.
fn snapshot(
    label: &'static str,
    taken: &mut HashSet<&'static str>,
    grabs: Option<&FrameGrabs>,
    out: &Out,
) {
    let Some(grabs) = grabs else { return };
    if !taken.insert(label) {
        return;
    }
    let rx = grabs.grab();
    let (tx, drops) = (out.tx.clone(), out.drops.clone());
    tokio::spawn(async move {
        if let Ok(Ok(frame)) = tokio::time::timeout(GRAB_WAIT, rx).await {
            Out { tx, drops }.send(Record::Snapshot {
                t_us: now_us(),
                label: label.to_string(),
                frame,
            });
        }
    });
}

/// One vision output as a line, each target also placed in NED with the vehicle's pose now.
pub fn detection_line(
    out: &VisionOutput,
    vehicle: Option<&Vehicle>,
    camera_to_body: &Isometry3<f64>,
    t_us: u64,
) -> DetectionLine {
    let boxes = out
        .detections
        .iter()
        .map(|d| {
            let p_cam_m = d.target.map(|t| t.p_cam_m);
            box_line(
                &d.detection.obb,
                d.detection.score,
                p_cam_m,
                vehicle,
                camera_to_body,
            )
        })
        .collect();
    DetectionLine {
        t_us,
        seq: out.seq,
        stamp_us: out.stamp_us,
        boxes,
        vehicle_ned_m: vehicle.map(|v| [v.p_ned_m.x, v.p_ned_m.y, v.p_ned_m.z]),
    }
}

/// One box, its target placed as the grasp shell places it (`grasp_geometry::target_ned`).
fn box_line(
    o: &Obb,
    score: f64,
    p_cam_m: Option<[f64; 3]>,
    vehicle: Option<&Vehicle>,
    camera_to_body: &Isometry3<f64>,
) -> BoxLine {
    let target_ned_m = match (p_cam_m, vehicle) {
        (Some(p), Some(v)) => {
            let p = target_ned(
                &v.p_ned_m,
                &v.q_frd_to_ned,
                camera_to_body,
                &Vector3::from(p),
            );
            Some([p.x, p.y, p.z])
        }
        _ => None,
    };
    BoxLine {
        cx_px: o.cx,
        cy_px: o.cy,
        w_px: o.w,
        h_px: o.h,
        theta_rad: o.theta_rad,
        score,
        p_cam_m,
        target_ned_m,
    }
}

fn setpoint_line(sp: &Setpoint, t_us: u64) -> SetpointLine {
    let v3 = |v: &Vector3<f64>| Some([v.x, v.y, v.z]);
    let (kind, p_ned_m, v_ned_mps, yaw_rad) = match sp {
        Setpoint::Position { p_ned_m, yaw_rad } => ("position", v3(p_ned_m), None, *yaw_rad),
        Setpoint::CompanionPosition { p_ned_m, yaw_rad } => {
            ("companion_position", v3(p_ned_m), None, *yaw_rad)
        }
        Setpoint::Velocity { v_ned_mps, yaw_rad } => ("velocity", None, v3(v_ned_mps), *yaw_rad),
    };
    SetpointLine {
        t_us,
        kind: kind.to_string(),
        p_ned_m,
        v_ned_mps,
        yaw_rad,
    }
}

async fn changed(vision: &mut Option<watch::Receiver<Option<VisionOutput>>>) -> bool {
    match vision.as_mut() {
        Some(v) => v.changed().await.is_ok(),
        None => std::future::pending().await,
    }
}

async fn collect(
    mut s: Sources,
    out: &Out,
    mut stop: oneshot::Receiver<()>,
    camera_to_body: Isometry3<f64>,
    grasp: bool,
) {
    let telemetry = s.link.telemetry();
    let mut arm_tick = tokio::time::interval(Duration::from_secs_f64(1.0 / ARM_HZ));
    arm_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut setpoint_tick = tokio::time::interval(Duration::from_secs_f64(1.0 / SETPOINT_HZ));
    setpoint_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut end_at: Option<tokio::time::Instant> = None;
    let mut taken = HashSet::new();
    // "detected" is the first boxes the grasp task could act on
    let mut looking = !grasp;
    loop {
        let tail = async {
            match end_at {
                Some(t) => tokio::time::sleep_until(t).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = &mut stop => return,
            _ = wait_true(&mut s.shutdown) => return,
            _ = tail => return,
            ev = s.events.recv() => match ev {
                Ok(event) => {
                    if let Some(label) = snapshot_label(&event) {
                        snapshot(label, &mut taken, s.grabs.as_ref(), out);
                    }
                    match &event {
                        Event::MissionEnd { .. } => {
                            end_at = Some(tokio::time::Instant::now() + TAIL_AFTER_END);
                        }
                        Event::Grasp { what, .. } if what == "start" => looking = true,
                        _ => {}
                    }
                    out.send(Record::Event { t_us: now_us(), event });
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    out.drops.records.fetch_add(n, Ordering::Relaxed);
                }
                Err(broadcast::error::RecvError::Closed) => return,
            },
            alive = changed(&mut s.vision) => {
                if !alive {
                    s.vision = None;
                    continue;
                }
                let Some(latest) = s.vision.as_mut().and_then(|v| v.borrow_and_update().clone()) else {
                    continue;
                };
                let vehicle = vehicle_of(&telemetry.borrow(), Instant::now());
                let line = detection_line(&latest, vehicle.as_ref(), &camera_to_body, now_us());
                if looking && !line.boxes.is_empty() {
                    snapshot("detected", &mut taken, s.grabs.as_ref(), out);
                }
                out.send(Record::Detection(line));
            }
            _ = setpoint_tick.tick() => {
                let offboard = s.link.offboard();
                if let Some(sp) = offboard.setpoint().filter(|_| offboard.is_streaming()) {
                    out.send(Record::Setpoint(setpoint_line(&sp, now_us())));
                }
            }
            _ = arm_tick.tick(), if s.arm.is_some() => {
                if let Some(arm) = &s.arm {
                    let r = arm.report().controller;
                    out.send(Record::Arm(ArmLine {
                        t_us: now_us(),
                        joints_deg: r.joints_deg,
                        target_deg: r.target_deg,
                        gripper_open: r.gripper_open,
                        battery_m: r.battery_m,
                    }));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn flightlog_boxes_place_targets_as_the_grasp_does() {
        let cfg = crate::config::parse(crate::config::DEFAULT_TOML).unwrap();
        let cam = CameraMount::from_config(&cfg.grasp).camera_to_body();
        let obb = Obb {
            cx: 200.0,
            cy: 120.0,
            w: 60.0,
            h: 20.0,
            theta_rad: 1.2,
        };
        let v = Vehicle {
            p_ned_m: Vector3::new(1.0, 2.0, -1.5),
            v_ned_mps: Vector3::zeros(),
            q_frd_to_ned: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3),
        };
        let b = box_line(&obb, 0.9, Some([0.1, 0.2, 1.5]), Some(&v), &cam);
        let want = target_ned(
            &v.p_ned_m,
            &v.q_frd_to_ned,
            &cam,
            &Vector3::new(0.1, 0.2, 1.5),
        );
        assert!((Vector3::from(b.target_ned_m.unwrap()) - want).norm() < 1e-12);
        assert_eq!((b.cx_px, b.theta_rad, b.score), (200.0, 1.2, 0.9));
        assert_eq!(box_line(&obb, 0.9, None, Some(&v), &cam).target_ned_m, None);
        assert_eq!(
            box_line(&obb, 0.9, Some([0.0; 3]), None, &cam).target_ned_m,
            None
        );
    }

    fn output(seq: u64) -> VisionOutput {
        use crate::vision::decode::Detection;
        use crate::vision::detector::{LocatedDetection, Timings};
        let obb = Obb {
            cx: 100.0,
            cy: 50.0,
            w: 40.0,
            h: 10.0,
            theta_rad: 0.5,
        };
        VisionOutput {
            seq,
            stamp_us: seq,
            image_px: [424, 240],
            detections: vec![LocatedDetection {
                detection: Detection {
                    obb,
                    score: 0.8,
                    anchor: 1,
                },
                target: None,
            }],
            timings: Timings::default(),
            stats: Default::default(),
            received_at: None,
        }
    }

    fn frame(seq: u64) -> crate::vision::frame::Frame {
        crate::vision::frame::Frame {
            header: crate::vision::frame::FrameHeader {
                seq,
                stamp_us: seq,
                width: 8,
                height: 4,
                fx: 1.0,
                fy: 1.0,
                cx: 4.0,
                cy: 2.0,
                depth_scale: 0.001,
            },
            rgb: vec![90; 8 * 4 * 3],
            depth: vec![0; 8 * 4],
        }
    }

    /// The async side on a real (peerless) link: events, detections and snapshots at the right
    /// moments end up in the folder, and the end is written into flight.json.
    #[tokio::test]
    async fn flightlog_recorder_collects_a_mission() {
        let root = tempfile::tempdir().unwrap();
        let mut cfg = crate::config::parse(crate::config::DEFAULT_TOML).unwrap();
        cfg.log.dir = root.path().display().to_string();
        cfg.link.address = "udpin:127.0.0.1:0".into();
        let (_stop_tx, shutdown) = watch::channel(false);
        let link = Link::start(
            &cfg.link,
            crate::link::OffboardSetup::without_law(cfg.offboard.rate_hz),
            shutdown.clone(),
        )
        .await
        .unwrap();
        let (events, _) = broadcast::channel(16);
        let (vision_tx, vision) = watch::channel(None);
        let grabs = FrameGrabs::default();
        let sources = Sources {
            link,
            events: events.subscribe(),
            vision: Some(vision),
            grabs: Some(grabs.clone()),
            arm: None,
            shutdown,
        };
        let recorder = Recorder::start(&cfg, "grasp", sources).unwrap();
        let pause = || tokio::time::sleep(Duration::from_millis(100));
        let grasp = |what: &str, reason: Option<&str>| Event::Grasp {
            what: what.into(),
            t_s: 1.0,
            reason: reason.map(String::from),
            target_ned_m: None,
            vehicle_ned_m: None,
        };
        // boxes before the grasp task runs are logged but are not its "detected" moment
        vision_tx.send_replace(Some(output(1)));
        pause().await;
        grabs.serve(&frame(1));
        let _ = events.send(grasp("start", None));
        pause().await;
        vision_tx.send_replace(Some(output(2)));
        pause().await;
        grabs.serve(&frame(3));
        let _ = events.send(grasp("settle", Some("at the standoff")));
        let _ = events.send(grasp("settle", Some("again")));
        pause().await;
        grabs.serve(&frame(4));
        let _ = events.send(Event::MissionEnd {
            outcome: crate::mission::Outcome::Failed,
            reason: "test".into(),
        });
        pause().await;
        let dir = recorder.dir().to_path_buf();
        recorder.finish(Duration::from_secs(5)).await;

        let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap();
        let meta: FlightMeta = serde_json::from_str(&read(super::super::files::META)).unwrap();
        assert_eq!(
            (meta.kind.as_str(), meta.outcome.as_deref()),
            ("grasp", Some("failed"))
        );
        assert!(meta.ended_us.is_some());
        assert_eq!(read(super::super::files::EVENTS).lines().count(), 4);
        let dets: Vec<DetectionLine> =
            super::super::jsonl::parse(&dir, &read(super::super::files::DETECTIONS)).unwrap();
        assert_eq!(dets.iter().map(|d| d.seq).collect::<Vec<_>>(), [1, 2]);
        assert_eq!(dets[0].vehicle_ned_m, None, "no telemetry, no pose");
        let snaps: Vec<super::super::records::SnapshotLine> =
            super::super::jsonl::parse(&dir, &read(super::super::files::SNAPSHOTS)).unwrap();
        let got: Vec<_> = snaps.iter().map(|s| (s.label.as_str(), s.seq)).collect();
        assert_eq!(got, [("detected", 3), ("settle", 4)], "each label once");
        assert!(dir.join("snapshot-detected.jpg").is_file());
        let toml_text = read(super::super::files::CONFIG);
        assert!(toml_text.contains(&format!("dir = \"{}\"", root.path().display())));
    }
}
