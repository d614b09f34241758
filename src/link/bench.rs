//! `aerograsp bench link`: the link's timing figures, measured in-process over real loopback UDP.
//!
//! A small Rust MAVLink peer plays the autopilot (heartbeats, TIMESYNC answers, and it timestamps
//! what arrives), a second socket plays the VIO. Measured:
//! - VIO-in → aiding-out latency: from the VIO sender's `send` to the autopilot peer's receive of
//!   the forwarded ODOMETRY (so it includes two loopback hops; the daemon's own share is less),
//!   p50/p99 over `--samples` poses sent at 200 Hz (goal p99 ≤ 1 ms);
//! - the offboard stream's inter-arrival jitter at the peer, |Δt − 1/rate| p50/p99 at 50 Hz over
//!   `--seconds` (goal p99 ≤ 5 ms), run at the same time as the VIO load.
//!
//! Numbers from a debug build on a shared machine are pessimistic; use `--release` for figures.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::*;
use mavlink::{AsyncMavConnection, MavHeader};
use nalgebra::Vector3;
use tokio::sync::watch;

use super::{connection, Link, Setpoint};
use crate::config::{LinkConfig, VioConfig, VioInputFrame, VioOutput};

#[derive(Debug, Clone, clap::Args)]
pub struct BenchLinkArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// VIO poses to time.
    #[arg(long, default_value_t = 2000)]
    pub samples: usize,
    /// Setpoint stream measurement length, s.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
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
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("bench link: cannot start the runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    match rt.block_on(bench(args.samples, args.seconds)) {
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
                println!("link bench (in-process, loopback UDP)");
                println!(
                    "  VIO in -> aiding out  p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  ({} of {} samples; goal p99 <= 1 ms)",
                    r.vio_latency_p50_ms,
                    r.vio_latency_p99_ms,
                    r.vio_latency_max_ms,
                    r.vio_samples_received,
                    r.vio_samples_sent
                );
                println!(
                    "  setpoint stream       {:.2} Hz  jitter p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  ({} intervals; goal p99 <= 5 ms)",
                    r.setpoint_rate_hz,
                    r.setpoint_jitter_p50_ms,
                    r.setpoint_jitter_p99_ms,
                    r.setpoint_jitter_max_ms,
                    r.setpoint_intervals
                );
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("bench link: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[derive(Default)]
struct Arrivals {
    setpoints: Vec<Instant>,
    odometry: Vec<(usize, Instant)>,
}

async fn bench(samples: usize, seconds: f64) -> Result<BenchLinkReport, String> {
    let (shutdown_tx, shutdown) = watch::channel(false);
    // The shipped defaults (config.toml), on loopback ports of our own: the bench measures
    // what a user's daemon would do.
    let defaults = crate::config::parse(crate::config::DEFAULT_TOML)
        .map_err(|_| "bench: the built-in default config does not parse".to_string())?;
    let link_cfg = LinkConfig {
        address: "udpin:127.0.0.1:0".into(),
        link_timeout_s: 2.0,
        heartbeat_timeout_s: 3.5,
        ..defaults.link
    };
    let off_cfg = defaults.offboard;
    let link = Link::start(&link_cfg, &off_cfg, shutdown.clone())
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
    let vio_header = MavHeader {
        system_id: 1,
        component_id: 197,
        sequence: 0,
    };
    let mut sent_at = Vec::with_capacity(samples);
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    for i in 0..samples {
        tick.tick().await;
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
        sent_at.push(Instant::now());
        vio_out
            .send(&vio_header, &msg)
            .await
            .map_err(|e| format!("vio send: {e}"))?;
    }
    let elapsed = stream_start.elapsed().as_secs_f64();
    if elapsed < seconds + 1.0 {
        tokio::time::sleep(Duration::from_secs_f64(seconds + 1.0 - elapsed)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    link.offboard().stop();
    let _ = shutdown_tx.send(true);

    let a = lock(&arrivals);
    let mut latency: Vec<f64> = a
        .odometry
        .iter()
        .filter(|(i, _)| *i < sent_at.len())
        .map(|(i, t)| t.saturating_duration_since(sent_at[*i]).as_secs_f64() * 1e3)
        .collect();
    // Skip the first second of the stream (start-up), then use `seconds` of it.
    let from = stream_start + Duration::from_secs(1);
    let until = from + Duration::from_secs_f64(seconds);
    let sp: Vec<Instant> = a
        .setpoints
        .iter()
        .copied()
        .filter(|t| *t >= from && *t <= until)
        .collect();
    let period_ms = 1e3 / off_cfg.rate_hz;
    let mut jitter: Vec<f64> = sp
        .windows(2)
        .map(|w| ((w[1] - w[0]).as_secs_f64() * 1e3 - period_ms).abs())
        .collect();
    let rate = if sp.len() >= 2 {
        (sp.len() - 1) as f64 / (sp[sp.len() - 1] - sp[0]).as_secs_f64()
    } else {
        0.0
    };
    Ok(BenchLinkReport {
        vio_samples_sent: sent_at.len(),
        vio_samples_received: latency.len(),
        vio_latency_p50_ms: percentile(&mut latency, 0.5),
        vio_latency_p99_ms: percentile(&mut latency, 0.99),
        vio_latency_max_ms: percentile(&mut latency, 1.0),
        setpoint_rate_hz: rate,
        setpoint_intervals: jitter.len(),
        setpoint_jitter_p50_ms: percentile(&mut jitter, 0.5),
        setpoint_jitter_p99_ms: percentile(&mut jitter, 0.99),
        setpoint_jitter_max_ms: percentile(&mut jitter, 1.0),
    })
}

fn lock(m: &Mutex<Arrivals>) -> std::sync::MutexGuard<'_, Arrivals> {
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

    /// The bench runs end to end (short), so `aerograsp bench link` cannot rot.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn bench_runs() {
        let r = bench(100, 1.0).await.unwrap();
        assert_eq!(r.vio_samples_sent, 100);
        assert!(r.vio_samples_received >= 90, "{r:?}");
        assert!(r.setpoint_intervals >= 40, "{r:?}");
    }
}
