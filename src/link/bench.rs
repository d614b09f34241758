//! `aerograsp bench link`: the link's timing figures, measured in-process over real loopback UDP.
//!
//! A small Rust MAVLink peer plays the autopilot (heartbeats, TIMESYNC answers, and it timestamps
//! what arrives), a second socket plays the VIO. Measured:
//! - VIO-in → aiding-out latency: from the VIO sender's `send` to the autopilot peer's receive of
//!   the forwarded ODOMETRY (so it includes two loopback hops; the daemon's own share is less),
//!   p50/p99 over the first `--samples` poses sent at 200 Hz (goal p99 ≤ 1 ms); the poses keep
//!   coming at 200 Hz as load until the bench ends;
//! - the offboard stream's inter-arrival jitter at the peer, |Δt − 1/rate| p50/p99 at 50 Hz over
//!   `--seconds` after a 1 s settle (goal p99 ≤ 5 ms), run at the same time as the VIO load.
//!
//! `--detect` adds a second phase of the same length, right after the first, with detection
//! running in the same process: the daemon's own vision path (`vision::pipeline::Pipeline`, so
//! the `DetectorWorker` thread; the shipped `[vision]` settings, `--model` and `--detect-threads`
//! over them) reads AGF1 frames over loopback TCP from a camera thread of the bench, like the
//! simulator's camera, at `--frame-hz` (default 15 Hz, the SITL camera's rate; paced, not as fast
//! as it goes). The frames are a synthetic 424×240 RGB-D scene: a lit gradient with a bright bar
//! at 25°, nearer than the background in depth. The model is loaded before the link starts, as
//! the daemon does; the pipeline starts when the baseline window ends and the detection window
//! opens after another 1 s settle. The first phase is the baseline, so the existing keys keep
//! their meaning; the ratio compares two windows of one run on one machine.
//!
//! Inference never runs on the reactor: the detector has its own thread (and, above 1 thread,
//! tract's private pool), the model loads in `spawn_blocking`, and only the frame reading and the
//! publishing are async tasks, as in the daemon. The runtime is built as the daemon's is
//! (multi-threaded, one worker per core; this bench used to fix 2 workers).
//!
//! JSON keys added by `--detect` (absent without it; ms unless named otherwise):
//! - `detect_model`, `detect_threads` (tract threads), `detect_frame_hz` (the camera's rate);
//! - `detect_setpoint_rate_hz`, `detect_setpoint_intervals`, `detect_setpoint_jitter_p50_ms`,
//!   `detect_setpoint_jitter_p99_ms`, `detect_setpoint_jitter_max_ms`: the stream in the
//!   detection window, as the `setpoint_*` keys are for the baseline window;
//! - `detect_jitter_p99_ratio`: `detect_setpoint_jitter_p99_ms / setpoint_jitter_p99_ms`;
//! - `detect_frames_in`, `detect_frames_dropped_busy`, `detect_frames_done`,
//!   `detect_frame_errors`: the pipeline's counters over the detection window;
//! - `detect_rate_hz`: frames detected per second in that window;
//! - `detect_latency_samples`, `detect_latency_median_ms`, `detect_latency_p99_ms`: per frame,
//!   from the camera's stamp (just before it writes the frame) to the result on the pipeline's
//!   watch channel; `detect_compute_median_ms`: the worker's preprocess + inference + decode;
//! - `detect_boxes_mean`: boxes per detected frame;
//! - `detect_vio_latency_p50_ms`, `detect_vio_latency_p99_ms`: the VIO latency of the poses sent
//!   in the detection window.
//!
//! Numbers from a debug build on a shared machine are pessimistic; use `--release` for figures.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::common::*;
use mavlink::{AsyncConnection, AsyncMavConnection, MavHeader};
use nalgebra::Vector3;
use tokio::sync::watch;

use super::{connection, Link, Setpoint};
use crate::config::{LinkConfig, VioConfig, VioInputFrame, VioOutput, VisionConfig};
use crate::vision::frame::{Frame, FrameHeader};
use crate::vision::pipeline::{FrameSourceConfig, Pipeline, VisionOutput, VisionStats};

#[derive(Debug, Clone, clap::Args)]
pub struct BenchLinkArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// VIO poses to time.
    #[arg(long, default_value_t = 2000)]
    pub samples: usize,
    /// Setpoint stream measurement length, s (per phase with --detect).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// A second phase with the detector running on camera frames (the first is the baseline).
    #[arg(long)]
    pub detect: bool,
    /// The ONNX model for --detect (default: models/rotation_squeezedet.onnx, searched as for
    /// `detect`); anchors.json beside it.
    #[arg(long, value_name = "PATH", requires = "detect")]
    pub model: Option<PathBuf>,
    /// Camera frame rate for --detect, Hz.
    #[arg(long, default_value_t = 15.0, value_name = "HZ")]
    pub frame_hz: f64,
    /// tract threads for --detect (default: the shipped config's [vision] threads).
    #[arg(long, value_name = "N", requires = "detect")]
    pub detect_threads: Option<usize>,
}

/// What the bench core runs; [`BenchLinkArgs`] without the output format.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub samples: usize,
    pub seconds: f64,
    /// Settle before each measured window, s (1 s from the CLI).
    pub settle_s: f64,
    pub detect: Option<DetectOptions>,
}

#[derive(Debug, Clone)]
pub struct DetectOptions {
    /// `None`: the shipped `[vision] model` (the default model search).
    pub model: Option<PathBuf>,
    pub frame_hz: f64,
    /// `None`: the shipped `[vision] threads`.
    pub threads: Option<usize>,
}

/// The figures, in ms.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchLinkReport {
    pub vio_samples_sent: usize,
    pub vio_samples_received: usize,
    pub vio_latency_p50_ms: f64,
    pub vio_latency_p99_ms: f64,
    pub vio_latency_max_ms: f64,
    pub setpoint_rate_hz: f64,
    pub setpoint_intervals: usize,
    pub setpoint_jitter_p50_ms: f64,
    pub setpoint_jitter_p99_ms: f64,
    pub setpoint_jitter_max_ms: f64,
    /// The detection phase (`--detect`), its keys flat beside the baseline's.
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub detect: Option<DetectReport>,
}

/// The detection phase's figures (module doc: the keys).
#[derive(Debug, Clone, serde::Serialize)]
pub struct DetectReport {
    pub detect_model: PathBuf,
    pub detect_threads: usize,
    pub detect_frame_hz: f64,
    pub detect_setpoint_rate_hz: f64,
    pub detect_setpoint_intervals: usize,
    pub detect_setpoint_jitter_p50_ms: f64,
    pub detect_setpoint_jitter_p99_ms: f64,
    pub detect_setpoint_jitter_max_ms: f64,
    pub detect_jitter_p99_ratio: f64,
    pub detect_frames_in: u64,
    pub detect_frames_dropped_busy: u64,
    pub detect_frames_done: u64,
    pub detect_frame_errors: u64,
    pub detect_rate_hz: f64,
    pub detect_latency_samples: usize,
    pub detect_latency_median_ms: f64,
    pub detect_latency_p99_ms: f64,
    pub detect_compute_median_ms: f64,
    pub detect_boxes_mean: f64,
    pub detect_vio_latency_p50_ms: f64,
    pub detect_vio_latency_p99_ms: f64,
}

/// The value at quantile `q` of `v` (sorted in place); NaN for an empty set.
pub fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let idx = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[idx]
}

/// Position step per VIO sample: the sample index rides in the position, small enough never to
/// look like a VIO reset.
const INDEX_STEP_M: f64 = 1e-4;

pub fn run(args: BenchLinkArgs) -> std::process::ExitCode {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        eprintln!("bench link: --seconds {}: want a number > 0", args.seconds);
        return std::process::ExitCode::from(2);
    }
    if args.detect && !(args.frame_hz.is_finite() && args.frame_hz > 0.0) {
        eprintln!(
            "bench link: --frame-hz {}: want a number > 0",
            args.frame_hz
        );
        return std::process::ExitCode::from(2);
    }
    // The daemon's runtime (`daemon::run`): multi-threaded, one worker per core, so the stream
    // competes with detection for the same cores as in the daemon.
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("bench link: cannot start the runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let opts = BenchOptions {
        samples: args.samples,
        seconds: args.seconds,
        settle_s: 1.0,
        detect: args.detect.then(|| DetectOptions {
            model: args.model.clone(),
            frame_hz: args.frame_hz,
            threads: args.detect_threads,
        }),
    };
    match rt.block_on(bench(&opts)) {
        Ok(r) => {
            if args.json {
                match serde_json::to_string(&r) {
                    Ok(s) => println!("{s}"),
                    Err(e) => {
                        eprintln!("bench link: {e}");
                        return std::process::ExitCode::FAILURE;
                    }
                }
            } else {
                print_table(&r);
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("bench link: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn print_table(r: &BenchLinkReport) {
    println!("link bench (in-process, loopback UDP)");
    println!(
        "  {:<24}p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  ({} of {} samples; goal p99 <= 1 ms)",
        "VIO in -> aiding out",
        r.vio_latency_p50_ms,
        r.vio_latency_p99_ms,
        r.vio_latency_max_ms,
        r.vio_samples_received,
        r.vio_samples_sent
    );
    let stream = if r.detect.is_some() {
        "setpoints, no detection"
    } else {
        "setpoint stream"
    };
    println!(
        "  {stream:<24}{:.2} Hz  jitter p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  ({} intervals; goal p99 <= 5 ms)",
        r.setpoint_rate_hz,
        r.setpoint_jitter_p50_ms,
        r.setpoint_jitter_p99_ms,
        r.setpoint_jitter_max_ms,
        r.setpoint_intervals
    );
    if let Some(d) = &r.detect {
        println!(
            "  {:<24}{:.2} Hz  jitter p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  ({} intervals; p99 {:.2}x the baseline)",
            "setpoints, detecting",
            d.detect_setpoint_rate_hz,
            d.detect_setpoint_jitter_p50_ms,
            d.detect_setpoint_jitter_p99_ms,
            d.detect_setpoint_jitter_max_ms,
            d.detect_setpoint_intervals,
            d.detect_jitter_p99_ratio
        );
        println!(
            "  {:<24}{:.2} Hz of {:.1} Hz offered  ({} done, {} dropped busy, {} errors; {} thread(s), {})",
            "detection",
            d.detect_rate_hz,
            d.detect_frame_hz,
            d.detect_frames_done,
            d.detect_frames_dropped_busy,
            d.detect_frame_errors,
            d.detect_threads,
            d.detect_model.display()
        );
        println!(
            "  {:<24}camera -> result median {:.3} ms  p99 {:.3} ms  compute median {:.3} ms  ({:.1} boxes)",
            "per frame",
            d.detect_latency_median_ms,
            d.detect_latency_p99_ms,
            d.detect_compute_median_ms,
            d.detect_boxes_mean
        );
        println!(
            "  {:<24}p50 {:.3} ms  p99 {:.3} ms",
            "VIO while detecting", d.detect_vio_latency_p50_ms, d.detect_vio_latency_p99_ms
        );
    }
}

#[derive(Default)]
struct Arrivals {
    setpoints: Vec<Instant>,
    odometry: Vec<(usize, Instant)>,
}

/// The setpoint stream within one window: (rate Hz, intervals, jitter p50, p99, max ms).
fn stream_figures(
    setpoints: &[Instant],
    from: Instant,
    until: Instant,
    period_ms: f64,
) -> (f64, usize, f64, f64, f64) {
    let sp: Vec<Instant> = setpoints
        .iter()
        .copied()
        .filter(|t| *t >= from && *t <= until)
        .collect();
    let mut jitter: Vec<f64> = sp
        .windows(2)
        .map(|w| ((w[1] - w[0]).as_secs_f64() * 1e3 - period_ms).abs())
        .collect();
    let rate = if sp.len() >= 2 {
        (sp.len() - 1) as f64 / (sp[sp.len() - 1] - sp[0]).as_secs_f64()
    } else {
        0.0
    };
    (
        rate,
        jitter.len(),
        percentile(&mut jitter, 0.5),
        percentile(&mut jitter, 0.99),
        percentile(&mut jitter, 1.0),
    )
}

/// What the bench saw of one published detection result.
struct Seen {
    at: Instant,
    latency_ms: f64,
    compute_ms: f64,
    boxes: usize,
}

/// The detector loaded and the camera waiting, before the detection phase.
struct Loaded {
    pipeline: Pipeline,
    source: FrameSourceConfig,
    reconnect: Duration,
    camera: Camera,
    threads: usize,
    frame_hz: f64,
}

/// The detection phase while it runs: the pipeline task, the camera thread, the watcher.
struct Detection {
    model: PathBuf,
    threads: usize,
    frame_hz: f64,
    stats: watch::Receiver<VisionStats>,
    pipeline: tokio::task::JoinHandle<Result<VisionStats, crate::vision::VisionError>>,
    watcher: tokio::task::JoinHandle<Vec<Seen>>,
    camera: Camera,
}

pub async fn bench(opts: &BenchOptions) -> Result<BenchLinkReport, String> {
    let (shutdown_tx, shutdown) = watch::channel(false);
    let settle = Duration::from_secs_f64(opts.settle_s);
    let window = Duration::from_secs_f64(opts.seconds);
    // The shipped defaults (config.toml), on loopback ports of our own: the bench measures
    // what a user's daemon would do.
    let defaults = crate::config::parse(crate::config::DEFAULT_TOML)
        .map_err(|_| "bench: the built-in default config does not parse".to_string())?;
    // The detector first, as in the daemon: its load is in neither window.
    let epoch = Instant::now();
    let loaded = match &opts.detect {
        Some(d) => Some(load_detection(d, &defaults.vision, epoch).await?),
        None => None,
    };
    let link_cfg = LinkConfig {
        address: "udpin:127.0.0.1:0".into(),
        link_timeout_s: 2.0,
        heartbeat_timeout_s: 3.5,
        ..defaults.link
    };
    // Position setpoints only: the companion law is not what this bench measures.
    let offboard = super::OffboardSetup::without_law(defaults.offboard.rate_hz);
    let link = Link::start(&link_cfg, offboard, shutdown.clone())
        .await
        .map_err(|e| e.to_string())?;
    let link_port = link
        .local_addr()
        .ok_or("link did not report its port")?
        .port();
    let vio_cfg = VioConfig {
        address: "udpin:127.0.0.1:0".into(),
        input_frame: VioInputFrame::EnuFlu,
        output: VioOutput::Odometry,
        ..defaults.vio
    };
    let vio = super::vision::spawn(&vio_cfg, link.clone(), shutdown.clone())
        .await
        .map_err(|e| e.to_string())?;
    let vio_port = vio
        .local_addr()
        .ok_or("vio did not report its port")?
        .port();

    // The autopilot.
    let ap = Arc::new(
        connection::open(&format!("udpout:127.0.0.1:{link_port}"))
            .await
            .map_err(|e| e.to_string())?
            .conn,
    );
    let arrivals = Arc::new(Mutex::new(Arrivals::default()));
    let ap_header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    {
        let ap = ap.clone();
        let mut stop = shutdown.clone();
        tokio::spawn(async move {
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0x0003_0000,
                mavtype: MavType::MAV_TYPE_HEXAROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                system_status: MavState::MAV_STATE_STANDBY,
                mavlink_version: 3,
            });
            let mut tick = tokio::time::interval(Duration::from_millis(500));
            loop {
                tokio::select! {
                    _ = tick.tick() => { let _ = ap.send(&ap_header, &hb).await; }
                    _ = stop.changed() => return,
                }
            }
        });
    }
    {
        let ap = ap.clone();
        let arrivals = arrivals.clone();
        let mut stop = shutdown.clone();
        tokio::spawn(async move {
            loop {
                let r = tokio::select! {
                    r = ap.try_recv() => r,
                    _ = stop.changed() => return,
                };
                let now = Instant::now();
                match r {
                    Ok((_, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))) => {
                        lock(&arrivals).setpoints.push(now)
                    }
                    Ok((_, MavMessage::ODOMETRY(o))) => {
                        // ENU x became NED y.
                        let idx = (o.y as f64 / INDEX_STEP_M).round();
                        if idx >= 0.0 {
                            lock(&arrivals).odometry.push((idx as usize, now));
                        }
                    }
                    Ok((_, MavMessage::TIMESYNC(ts))) if ts.tc1 == 0 => {
                        let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                            tc1: super::timesync::mono_ns().max(1),
                            ts1: ts.ts1,
                            target_system: 1,
                            target_component: 191,
                        });
                        let _ = ap.send(&ap_header, &reply).await;
                    }
                    _ => {}
                }
            }
        });
    }
    link.wait_connected(Duration::from_secs(5))
        .await
        .map_err(|e| e.to_string())?;
    let mut tele = link.telemetry();
    let _ = tokio::time::timeout(Duration::from_secs(1), tele.wait_for(|t| t.connected)).await;

    // The stream runs for the whole bench; the VIO load runs inside it.
    link.offboard().set(Setpoint::Position {
        p_ned_m: Vector3::new(0.0, 0.0, -1.5),
        yaw_rad: 0.0,
    });
    link.offboard().start();
    let stream_start = Instant::now();

    let vio_out = connection::open(&format!("udpout:127.0.0.1:{vio_port}"))
        .await
        .map_err(|e| e.to_string())?
        .conn;
    let sent_at = Arc::new(Mutex::new(Vec::<Instant>::with_capacity(opts.samples)));
    let vio_task = tokio::spawn(send_vio(vio_out, sent_at.clone(), shutdown.clone()));

    let base_from = stream_start + settle;
    let base_until = base_from + window;
    sleep_until(base_until).await;
    let (det_from, det_until) = (base_until + settle, base_until + settle + window);
    let mut detection = None;
    let mut det_window_stats = (VisionStats::default(), VisionStats::default());
    let mut det_window_time = window;
    if let Some(l) = loaded {
        let (out_tx, out_rx) = watch::channel(None);
        let stats = l.pipeline.stats();
        let model = l.pipeline.model_path().to_path_buf();
        let run = l
            .pipeline
            .run(l.source, out_tx, shutdown.clone(), l.reconnect);
        detection = Some(Detection {
            model,
            threads: l.threads,
            frame_hz: l.frame_hz,
            stats,
            pipeline: tokio::spawn(run),
            watcher: tokio::spawn(watch_results(out_rx, epoch)),
            camera: l.camera,
        });
    }
    if let Some(d) = &detection {
        sleep_until(det_from).await;
        let s0 = *d.stats.borrow();
        let t0 = Instant::now();
        sleep_until(det_until).await;
        det_window_stats = (s0, *d.stats.borrow());
        det_window_time = t0.elapsed();
    }
    // The VIO figures want their `samples` poses, however long that takes.
    let vio_deadline = Instant::now() + Duration::from_secs_f64(opts.samples as f64 * 0.02 + 5.0);
    while lock_vec(&sent_at).len() < opts.samples && Instant::now() < vio_deadline {
        if vio_task.is_finished() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    link.offboard().stop();
    let _ = shutdown_tx.send(true);
    match vio_task.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e),
        Err(e) => return Err(format!("vio sender task: {e}")),
    }

    let detected = match detection {
        Some(d) => {
            let stats = d
                .pipeline
                .await
                .map_err(|e| format!("vision task: {e}"))?
                .map_err(|e| e.to_string())?;
            let seen = d
                .watcher
                .await
                .map_err(|e| format!("vision watcher: {e}"))?;
            let camera_error = d.camera.stop().await;
            if stats.frames_done == 0 {
                return Err(match camera_error {
                    Some(e) => format!("no frame was detected: the bench camera: {e}"),
                    None => "no frame was detected".into(),
                });
            }
            Some((d.model, d.threads, d.frame_hz, seen))
        }
        None => None,
    };

    let a = lock(&arrivals);
    let sent_at = lock_vec(&sent_at).clone();
    let latency_of = |pick: &dyn Fn(usize, Instant) -> bool| -> Vec<f64> {
        a.odometry
            .iter()
            .filter(|(i, _)| *i < sent_at.len() && pick(*i, sent_at[*i]))
            .map(|(i, t)| t.saturating_duration_since(sent_at[*i]).as_secs_f64() * 1e3)
            .collect()
    };
    let mut latency = latency_of(&|i, _| i < opts.samples);
    let period_ms = 1e3 / defaults.offboard.rate_hz;
    let (rate, intervals, p50, p99, max) =
        stream_figures(&a.setpoints, base_from, base_until, period_ms);
    let detect = detected.map(|(model, threads, frame_hz, seen)| {
        let (d_rate, d_intervals, d_p50, d_p99, d_max) =
            stream_figures(&a.setpoints, det_from, det_until, period_ms);
        let seen: Vec<&Seen> = seen
            .iter()
            .filter(|s| s.at >= det_from && s.at <= det_until)
            .collect();
        let mut lat: Vec<f64> = seen.iter().map(|s| s.latency_ms).collect();
        let mut compute: Vec<f64> = seen.iter().map(|s| s.compute_ms).collect();
        let boxes_mean = if seen.is_empty() {
            f64::NAN
        } else {
            seen.iter().map(|s| s.boxes as f64).sum::<f64>() / seen.len() as f64
        };
        let mut vio_lat = latency_of(&|_, t| t >= det_from && t <= det_until);
        let (s0, s1) = det_window_stats;
        let done = s1.frames_done - s0.frames_done;
        DetectReport {
            detect_model: model,
            detect_threads: threads,
            detect_frame_hz: frame_hz,
            detect_setpoint_rate_hz: d_rate,
            detect_setpoint_intervals: d_intervals,
            detect_setpoint_jitter_p50_ms: d_p50,
            detect_setpoint_jitter_p99_ms: d_p99,
            detect_setpoint_jitter_max_ms: d_max,
            detect_jitter_p99_ratio: d_p99 / p99,
            detect_frames_in: s1.frames_in - s0.frames_in,
            detect_frames_dropped_busy: s1.frames_dropped_busy - s0.frames_dropped_busy,
            detect_frames_done: done,
            detect_frame_errors: s1.frame_errors - s0.frame_errors,
            detect_rate_hz: done as f64 / det_window_time.as_secs_f64(),
            detect_latency_samples: lat.len(),
            detect_latency_median_ms: percentile(&mut lat, 0.5),
            detect_latency_p99_ms: percentile(&mut lat, 0.99),
            detect_compute_median_ms: percentile(&mut compute, 0.5),
            detect_boxes_mean: boxes_mean,
            detect_vio_latency_p50_ms: percentile(&mut vio_lat, 0.5),
            detect_vio_latency_p99_ms: percentile(&mut vio_lat, 0.99),
        }
    });
    Ok(BenchLinkReport {
        vio_samples_sent: sent_at.len().min(opts.samples),
        vio_samples_received: latency.len(),
        vio_latency_p50_ms: percentile(&mut latency, 0.5),
        vio_latency_p99_ms: percentile(&mut latency, 0.99),
        vio_latency_max_ms: percentile(&mut latency, 1.0),
        setpoint_rate_hz: rate,
        setpoint_intervals: intervals,
        setpoint_jitter_p50_ms: p50,
        setpoint_jitter_p99_ms: p99,
        setpoint_jitter_max_ms: max,
        detect,
    })
}

async fn sleep_until(t: Instant) {
    tokio::time::sleep_until(tokio::time::Instant::from_std(t)).await;
}

/// VIO poses at 200 Hz until shutdown, each one's send time at its index.
async fn send_vio(
    vio_out: AsyncConnection<MavMessage>,
    sent_at: Arc<Mutex<Vec<Instant>>>,
    mut stop: watch::Receiver<bool>,
) -> Result<(), String> {
    let vio_header = MavHeader {
        system_id: 1,
        component_id: 197,
        sequence: 0,
    };
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    for i in 0.. {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.changed() => return Ok(()),
        }
        let mut cov = [0.0f32; 21];
        cov[0] = f32::NAN;
        let msg = MavMessage::ODOMETRY(ODOMETRY_DATA {
            x: (i as f64 * INDEX_STEP_M) as f32,
            q: [1.0, 0.0, 0.0, 0.0],
            pose_covariance: cov,
            velocity_covariance: cov,
            frame_id: MavFrame::MAV_FRAME_LOCAL_ENU,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
            ..Default::default()
        });
        lock_vec(&sent_at).push(Instant::now());
        vio_out
            .send(&vio_header, &msg)
            .await
            .map_err(|e| format!("vio send: {e}"))?;
    }
    Ok(())
}

/// Loads the detector through the daemon's path (`[vision]` → `Pipeline::start`) with the bench
/// camera as its source; the camera waits for the pipeline to connect.
async fn load_detection(
    d: &DetectOptions,
    shipped: &VisionConfig,
    epoch: Instant,
) -> Result<Loaded, String> {
    if !(d.frame_hz.is_finite() && d.frame_hz > 0.0) {
        return Err(format!("frame rate {} Hz: want > 0", d.frame_hz));
    }
    let camera = Camera::start(d.frame_hz, epoch).map_err(|e| format!("bench camera: {e}"))?;
    let vision_cfg = VisionConfig {
        source: format!("tcp:{}", camera.addr),
        model: d
            .model
            .as_ref()
            .map_or(shipped.model.clone(), |p| p.display().to_string()),
        threads: d.threads.unwrap_or(shipped.threads),
        ..shipped.clone()
    };
    let (source, detector) = crate::vision::settings::from_config(&vision_cfg)?;
    let threads = detector.threads;
    let pipeline = Pipeline::start(detector).await.map_err(|e| e.to_string())?;
    Ok(Loaded {
        pipeline,
        source,
        reconnect: Duration::from_secs_f64(shipped.reconnect_s),
        camera,
        threads,
        frame_hz: d.frame_hz,
    })
}

/// Every result the pipeline publishes, until its sender is dropped (the pipeline ended).
async fn watch_results(mut rx: watch::Receiver<Option<VisionOutput>>, epoch: Instant) -> Vec<Seen> {
    let mut seen = Vec::new();
    while rx.changed().await.is_ok() {
        let at = Instant::now();
        let now_us = at.saturating_duration_since(epoch).as_micros() as f64;
        if let Some(o) = rx.borrow_and_update().as_ref() {
            seen.push(Seen {
                at,
                latency_ms: (now_us - o.stamp_us as f64) / 1e3,
                compute_ms: o.timings.total().as_secs_f64() * 1e3,
                boxes: o.detections.len(),
            });
        }
    }
    seen
}

/// The camera: a thread serving AGF1 frames to one client over loopback TCP at a fixed rate,
/// like the simulator's frame server (a process of its own there, so not on our reactor here).
struct Camera {
    addr: std::net::SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Option<String>>>,
}

impl Camera {
    fn start(frame_hz: f64, epoch: Instant) -> std::io::Result<Self> {
        let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let period = Duration::from_secs_f64(1.0 / frame_hz);
        let thread = std::thread::Builder::new()
            .name("bench-camera".into())
            .spawn({
                let stop = stop.clone();
                move || serve_frames(listener, synthetic_frame(), period, epoch, &stop)
            })?;
        Ok(Self {
            addr,
            stop,
            thread: Some(thread),
        })
    }

    /// Stops and joins the thread; why it had stopped early, if it had.
    async fn stop(mut self) -> Option<String> {
        self.stop.store(true, Ordering::Relaxed);
        let t = self.thread.take()?;
        tokio::task::spawn_blocking(move || t.join().ok().flatten())
            .await
            .ok()
            .flatten()
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Serves until `stop`; `Some(why)` if it ended otherwise before a client was served.
fn serve_frames(
    listener: std::net::TcpListener,
    mut frame: Frame,
    period: Duration,
    epoch: Instant,
    stop: &AtomicBool,
) -> Option<String> {
    let mut stream = loop {
        if stop.load(Ordering::Relaxed) {
            return Some("no client connected".into());
        }
        match listener.accept() {
            Ok((s, _)) => break s,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5))
            }
            Err(e) => return Some(format!("accept: {e}")),
        }
    };
    let setup = stream
        .set_nonblocking(false)
        .and_then(|()| stream.set_nodelay(true))
        .and_then(|()| stream.set_write_timeout(Some(Duration::from_secs(2))));
    if let Err(e) = setup {
        return Some(format!("socket: {e}"));
    }
    let mut next = Instant::now();
    let mut seq = 0;
    while !stop.load(Ordering::Relaxed) {
        frame.header.seq = seq;
        frame.header.stamp_us = epoch.elapsed().as_micros() as u64;
        let bytes = match frame.encode() {
            Ok(b) => b,
            Err(e) => return Some(e.to_string()),
        };
        if let Err(e) = stream.write_all(&bytes) {
            // The pipeline closes its end when it stops; before that this is a real failure.
            return (seq == 0).then(|| format!("write: {e}"));
        }
        seq += 1;
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    None
}

/// A 424×240 scene the detector can chew on: a lit floor-to-wall gradient with a bright bar
/// (an upright bottle's size at ~1 m, tilted 25°) 1.0 m away in front of a wall at 2.5 m. The
/// intrinsics are the SITL D435's (fovy 42.95°).
fn synthetic_frame() -> Frame {
    let (w, h) = (424usize, 240usize);
    let f_px = 120.0 / (42.95f64.to_radians() / 2.0).tan();
    let (bar_cx, bar_cy, bar_half_w, bar_half_h) = (230.0, 125.0, 14.0, 55.0);
    let (sin, cos) = 25f64.to_radians().sin_cos();
    let mut rgb = Vec::with_capacity(w * h * 3);
    let mut depth = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f64 - bar_cx, y as f64 - bar_cy);
            // The pixel in the bar's own axes.
            let (u, v) = (dx * cos + dy * sin, -dx * sin + dy * cos);
            if u.abs() <= bar_half_w && v.abs() <= bar_half_h {
                let shade = (1.0 - (u / bar_half_w).powi(2) * 0.3) * 255.0;
                rgb.extend([shade as u8, (shade * 0.95) as u8, (shade * 0.85) as u8]);
                depth.push(1000);
            } else {
                let g = y as f64 / h as f64;
                rgb.extend([
                    (60.0 + 80.0 * g + 20.0 * (x as f64 / w as f64)) as u8,
                    (70.0 + 60.0 * g) as u8,
                    (90.0 + 30.0 * (1.0 - g)) as u8,
                ]);
                depth.push(2500);
            }
        }
    }
    Frame {
        header: FrameHeader {
            seq: 0,
            stamp_us: 0,
            width: w as u32,
            height: h as u32,
            fx: f_px,
            fy: f_px,
            cx: (w as f64 - 1.0) / 2.0,
            cy: (h as f64 - 1.0) / 2.0,
            depth_scale: 0.001,
        },
        rgb,
        depth,
    }
}

fn lock(m: &Mutex<Arrivals>) -> std::sync::MutexGuard<'_, Arrivals> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn lock_vec(m: &Mutex<Vec<Instant>>) -> std::sync::MutexGuard<'_, Vec<Instant>> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles() {
        let mut v: Vec<f64> = (1..=100).map(|x| x as f64).collect();
        assert_eq!(percentile(&mut v, 0.5), 50.0);
        assert_eq!(percentile(&mut v, 0.99), 99.0);
        assert_eq!(percentile(&mut v, 1.0), 100.0);
        assert!(percentile(&mut [], 0.5).is_nan());
    }

    #[test]
    fn the_synthetic_frame_is_a_valid_agf1_frame() {
        let f = synthetic_frame();
        let bytes = f.encode().unwrap();
        let mut dec = crate::vision::frame::FrameDecoder::new();
        dec.push(&bytes);
        assert_eq!(dec.next_frame().unwrap().as_ref(), Some(&f));
    }

    /// The bench runs end to end (short), so `aerograsp bench link` cannot rot.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn bench_runs() {
        let r = bench(&BenchOptions {
            samples: 100,
            seconds: 1.0,
            settle_s: 1.0,
            detect: None,
        })
        .await
        .unwrap();
        assert_eq!(r.vio_samples_sent, 100);
        assert!(r.vio_samples_received >= 90, "{r:?}");
        assert!(r.setpoint_intervals >= 40, "{r:?}");
        assert!(r.detect.is_none());
        let json = serde_json::to_value(&r).unwrap();
        assert!(json.get("detect_frames_done").is_none(), "{json}");
    }

    /// `--detect` on the stub model: both phases are there, frames were detected in the second,
    /// and every jitter figure is a number. No timing thresholds: the figures belong to the
    /// bench's output.
    #[tokio::test(flavor = "multi_thread")]
    async fn bench_with_detection_reports_both_phases() {
        let model = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/vision/stub_detector.onnx");
        let r = bench(&BenchOptions {
            samples: 100,
            seconds: 0.75,
            settle_s: 0.25,
            detect: Some(DetectOptions {
                model: Some(model.clone()),
                frame_hz: 15.0,
                threads: None,
            }),
        })
        .await
        .unwrap();
        let d = r.detect.as_ref().expect("a detection phase");
        assert!(r.setpoint_intervals > 0, "{r:?}");
        assert!(d.detect_setpoint_intervals > 0, "{r:?}");
        for v in [
            r.setpoint_jitter_p50_ms,
            r.setpoint_jitter_p99_ms,
            r.setpoint_jitter_max_ms,
            d.detect_setpoint_jitter_p50_ms,
            d.detect_setpoint_jitter_p99_ms,
            d.detect_setpoint_jitter_max_ms,
        ] {
            assert!(v.is_finite(), "{r:?}");
        }
        assert!(d.detect_frames_done > 0, "{r:?}");
        assert!(d.detect_rate_hz > 0.0, "{r:?}");
        assert!(d.detect_latency_median_ms.is_finite(), "{r:?}");
        assert_eq!(d.detect_model, model);
        let json = serde_json::to_value(&r).unwrap();
        for key in [
            "setpoint_jitter_p99_ms",
            "detect_setpoint_jitter_p99_ms",
            "detect_rate_hz",
        ] {
            assert!(
                json.get(key).is_some_and(|v| v.is_number()),
                "{key}: {json}"
            );
        }
    }
}
