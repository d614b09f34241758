//! The vision task for the daemon: frames from a source (the SITL TCP stream or a replay folder)
//! into the `DetectorWorker` thread, and the newest result out on a `watch` channel.
//!
//! The detector is the slow stage, so the task keeps it fed with the newest frame and drops frames
//! that arrive while it is busy (counted), like a camera driver; results are never queued behind
//! stale frames. A broken TCP stream is reconnected after `reconnect` (the frame format cannot
//! resync inside a stream, reference: `frame`). The task stops when `shutdown` turns true, leaving
//! nothing behind (the worker thread finishes its frame and exits). A copy of a frame is handed
//! out only when asked for ([`Pipeline::frame_grabs`], the flight recorder's snapshots).

use std::path::PathBuf;
use std::time::Duration;

use tokio::sync::{mpsc, watch};

use super::detector::{
    resolve_model_path, DetectReply, DetectorConfig, DetectorWorker, LocatedDetection, Timings,
};
use super::error::VisionError;
use super::frame::{read_frame_file, Frame, FrameError, FrameStream, ReplaySource};
use super::grab::FrameGrabs;

#[derive(Debug, Clone, PartialEq)]
pub enum FrameSourceConfig {
    /// `host:port` of an AGF1 frame server (SITL: 127.0.0.1:5600).
    Tcp(String),
    /// A folder of `*.agf` frame files, played once at `period` per frame.
    Replay { dir: PathBuf, period: Duration },
}

/// The newest detection result.
#[derive(Debug, Clone, serde::Serialize)]
pub struct VisionOutput {
    pub seq: u64,
    pub stamp_us: u64,
    /// The frame's size (px, width × height): the boxes are in its pixels.
    pub image_px: [u32; 2],
    /// Best score first; each with its target position when depth allowed.
    pub detections: Vec<LocatedDetection>,
    pub timings: Timings,
    pub stats: VisionStats,
    /// When the frame reached the pipeline (its capture was a camera latency before).
    #[serde(skip)]
    pub received_at: Option<std::time::Instant>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct VisionStats {
    pub frames_in: u64,
    pub frames_dropped_busy: u64,
    pub frames_done: u64,
    pub frame_errors: u64,
    pub source_errors: u64,
    /// Frames refused as not newer than the one before ([`FrameError::NotNewer`]).
    pub frames_not_newer: u64,
}

/// Runs until `shutdown` is true (or a replay ends and its last frame is done): [`Pipeline::start`]
/// then [`Pipeline::run`].
pub async fn run(
    source: FrameSourceConfig,
    cfg: DetectorConfig,
    out: watch::Sender<Option<VisionOutput>>,
    shutdown: watch::Receiver<bool>,
    reconnect: Duration,
) -> Result<VisionStats, VisionError> {
    Pipeline::start(cfg)
        .await?
        .run(source, out, shutdown, reconnect)
        .await
}

/// A loaded detector waiting for its frames. Starting is separate from running so the daemon can
/// refuse to start on a bad model (missing file, wrong shapes) before it touches the autopilot.
pub struct Pipeline {
    worker: DetectorWorker,
    replies: mpsc::Receiver<DetectReply>,
    model: PathBuf,
    stats: watch::Sender<VisionStats>,
    grabs: FrameGrabs,
}

impl Pipeline {
    /// Loads the model on the detector's own thread (off the reactor).
    pub async fn start(mut cfg: DetectorConfig) -> Result<Self, VisionError> {
        // Resolved once here, and the worker loads exactly this file (no second search).
        let model = resolve_model_path(cfg.model.as_deref())?;
        cfg.model = Some(model.clone());
        let (worker, replies) = tokio::task::spawn_blocking(move || DetectorWorker::spawn(cfg, 1))
            .await
            .map_err(|e| VisionError::Worker(format!("model loading task failed: {e}")))??;
        Ok(Self {
            worker,
            replies,
            model,
            stats: watch::channel(VisionStats::default()).0,
            grabs: FrameGrabs::default(),
        })
    }

    /// The counters as they change, also before the first frame is done (a camera that is
    /// down shows as `source_errors` here, while the output stays `None`).
    pub fn stats(&self) -> watch::Receiver<VisionStats> {
        self.stats.subscribe()
    }

    /// Where to ask for a copy of the next frame.
    pub fn frame_grabs(&self) -> FrameGrabs {
        self.grabs.clone()
    }

    /// The model file that was loaded.
    pub fn model_path(&self) -> &std::path::Path {
        &self.model
    }

    pub async fn run(
        self,
        source: FrameSourceConfig,
        out: watch::Sender<Option<VisionOutput>>,
        mut shutdown: watch::Receiver<bool>,
        reconnect: Duration,
    ) -> Result<VisionStats, VisionError> {
        let Pipeline {
            worker,
            mut replies,
            stats: stats_tx,
            grabs,
            ..
        } = self;
        let (frame_tx, mut frame_rx) = mpsc::channel::<Result<Frame, FrameError>>(2);
        let reader = tokio::spawn(read_frames(source, frame_tx, shutdown.clone(), reconnect));
        let mut stats = VisionStats::default();
        let mut in_flight = 0u32;
        // arrival of the frames in the detector, by seq (at most a few in flight)
        let mut arrivals: std::collections::VecDeque<(u64, std::time::Instant)> =
            std::collections::VecDeque::new();
        let mut source_done = false;
        let mut frozen = false;
        loop {
            if source_done && in_flight == 0 {
                break;
            }
            tokio::select! {
                _ = shutdown.changed() => {
                    if *shutdown.borrow() {
                        break;
                    }
                }
                f = frame_rx.recv(), if !source_done => match f {
                    Some(Ok(frame)) => {
                        if frozen {
                            tracing::info!("vision: new frames again (frame {})", frame.header.seq);
                        }
                        frozen = false;
                        stats.frames_in += 1;
                        grabs.serve(&frame);
                        let (seq, at) = (frame.header.seq, std::time::Instant::now());
                        match worker.try_submit(frame) {
                            Ok(()) => {
                                in_flight += 1;
                                arrivals.push_back((seq, at));
                                if arrivals.len() > 8 {
                                    arrivals.pop_front();
                                }
                            }
                            Err(_) => stats.frames_dropped_busy += 1,
                        }
                    }
                    Some(Err(e @ FrameError::NotNewer { .. })) => {
                        // once per spell of them: a frozen camera repeats at its frame rate
                        if !frozen {
                            tracing::warn!("vision: {e}");
                        }
                        frozen = true;
                        stats.frames_not_newer += 1;
                    }
                    Some(Err(e)) => {
                        stats.source_errors += 1;
                        // A camera that is not up yet fails once per reconnect period: say
                        // it once, then rarely.
                        if stats.source_errors == 1 || stats.source_errors % 60 == 0 {
                            let n = stats.source_errors;
                            tracing::warn!("vision: {e} ({n} source errors so far)");
                        }
                    }
                    None => source_done = true,
                },
                r = replies.recv() => match r {
                    Some(reply) => {
                        in_flight = in_flight.saturating_sub(1);
                        let at = arrivals.iter().find(|(s, _)| *s == reply.seq).map(|(_, t)| *t);
                        arrivals.retain(|(s, _)| *s > reply.seq);
                        publish(reply, at, &mut stats, &out);
                    }
                    None => return Err(VisionError::Worker("the detector thread stopped".into())),
                },
            }
            stats_tx.send_if_modified(|s| std::mem::replace(s, stats) != stats);
        }
        reader.abort();
        drop(frame_rx);
        // The worker ends once its queue is closed; its replies are dropped with the receiver.
        drop(replies);
        tokio::task::spawn_blocking(move || worker.shutdown())
            .await
            .ok();
        Ok(stats)
    }
}

fn publish(
    reply: DetectReply,
    received_at: Option<std::time::Instant>,
    stats: &mut VisionStats,
    out: &watch::Sender<Option<VisionOutput>>,
) {
    match reply.result {
        Ok((detections, timings)) => {
            stats.frames_done += 1;
            out.send_replace(Some(VisionOutput {
                seq: reply.seq,
                stamp_us: reply.stamp_us,
                image_px: reply.image_px,
                detections,
                timings,
                stats: *stats,
                received_at,
            }));
        }
        Err(e) => {
            stats.frame_errors += 1;
            tracing::warn!("vision: frame {}: {e}", reply.seq);
        }
    }
}

/// `Some(NotNewer)` when `f` is stamped no later than the last frame passed on; otherwise
/// records its stamp.
fn not_newer(f: &Frame, last_stamp_us: &mut Option<u64>) -> Option<FrameError> {
    let stamp_us = f.header.stamp_us;
    match *last_stamp_us {
        Some(last) if stamp_us <= last => Some(FrameError::NotNewer {
            seq: f.header.seq,
            stamp_us,
            last_stamp_us: last,
        }),
        _ => {
            *last_stamp_us = Some(stamp_us);
            None
        }
    }
}

async fn read_frames(
    source: FrameSourceConfig,
    tx: mpsc::Sender<Result<Frame, FrameError>>,
    shutdown: watch::Receiver<bool>,
    reconnect: Duration,
) {
    match source {
        FrameSourceConfig::Tcp(addr) => {
            while !*shutdown.borrow() {
                match FrameStream::connect(&addr).await {
                    Ok(mut stream) => {
                        // a new connection may be a restarted camera: its clock starts anew
                        let mut last_stamp_us = None;
                        loop {
                            match stream.next_frame().await {
                                Ok(Some(f)) => {
                                    let sent = match not_newer(&f, &mut last_stamp_us) {
                                        Some(e) => tx.send(Err(e)).await,
                                        None => tx.send(Ok(f)).await,
                                    };
                                    if sent.is_err() {
                                        return;
                                    }
                                }
                                Ok(None) => break,
                                Err(e) => {
                                    if tx.send(Err(e)).await.is_err() {
                                        return;
                                    }
                                    break;
                                }
                            }
                        }
                    }
                    Err(e) => {
                        if tx.send(Err(e)).await.is_err() {
                            return;
                        }
                    }
                }
                tokio::time::sleep(reconnect).await;
            }
        }
        FrameSourceConfig::Replay { dir, period } => {
            let replay = match ReplaySource::open(&dir) {
                Ok(r) => r,
                Err(e) => {
                    let _ = tx.send(Err(e)).await;
                    return;
                }
            };
            for path in replay.paths().to_vec() {
                let f = tokio::task::spawn_blocking(move || read_frame_file(&path))
                    .await
                    .unwrap_or_else(|e| {
                        Err(FrameError::Io(format!("replay reader task failed: {e}")))
                    });
                if tx.send(f).await.is_err() {
                    return;
                }
                tokio::time::sleep(period).await;
            }
        }
    }
}
