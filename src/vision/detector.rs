//! The detector: the ONNX model on tract, its input preprocessing and the decode, plus
//! `DetectorWorker`, which runs all of it on a dedicated thread fed through channels (inference
//! never runs on the async reactor).
//!
//! Start-up does the slow and fallible work once: find the model (an explicit path, or
//! `models/rotation_squeezedet.onnx` under the working directory or a folder above the binary),
//! read `anchors.json` beside it, fix the input fact to 1×3×H×W from anchors.json, check the
//! model's declared input and its output shape against anchors.json and the contract
//! (1×486×Fh×Fw, and `preds_fine` where anchors.json has a fine level), then
//! `into_optimized().into_runnable()` and keep one tract state for every frame.
//!
//! Per frame nothing is allocated for preprocessing: the input tensor is kept behind an `Arc`
//! that tract releases after each run, and it is refilled in place (per-channel lookup table for
//! `(p/255 − mean)/std`). Images of another size with the model's aspect ratio (±2 %, e.g.
//! 848×480) are resized bilinearly straight into that tensor and the boxes scaled back; other
//! aspect ratios are refused, because scaling an oriented box unevenly does not give a rectangle.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;

use super::decode::{calibration_caveat, Anchors, DecodeConfig, Decoder, Detection};
use super::error::VisionError;
use super::frame::Frame;
use super::localize::{localize, Target};

pub const DEFAULT_MODEL: &str = "models/rotation_squeezedet.onnx";
pub const MAX_THREADS: usize = 64;
const ASPECT_TOLERANCE: f64 = 0.02;

#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    /// The ONNX file; `None` searches for [`DEFAULT_MODEL`].
    pub model: Option<PathBuf>,
    /// `None`: `anchors.json` in the model's folder.
    pub anchors: Option<PathBuf>,
    /// tract threads: 1 is tract's single-threaded executor, more a private rayon pool.
    pub threads: usize,
    /// The worker thread's nice value (0..=19), set before the model loads so a pool's threads
    /// inherit it: inference takes what the flight tasks leave (reference: [`DetectorWorker`]).
    pub nice: i32,
    pub decode: DecodeConfig,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            model: None,
            anchors: None,
            threads: 1,
            nice: 0,
            decode: DecodeConfig::default(),
        }
    }
}

/// Time spent per stage on one image.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Timings {
    pub preprocess: Duration,
    pub inference: Duration,
    pub decode: Duration,
}

impl Timings {
    pub fn total(&self) -> Duration {
        self.preprocess + self.inference + self.decode
    }
}

/// Where the default model is looked for, in order: `./models/…`, then `models/…` in each folder
/// above the running binary (so `target/debug/aerograsp` finds the repository's copy).
pub fn default_model_candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        out.push(cwd.join(DEFAULT_MODEL));
    }
    if let Ok(exe) = std::env::current_exe() {
        for dir in exe.ancestors().skip(1) {
            let p = dir.join(DEFAULT_MODEL);
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    out
}

/// The model file to load: `explicit` if given (it must exist), else the first default candidate.
pub fn resolve_model_path(explicit: Option<&Path>) -> Result<PathBuf, VisionError> {
    let looked = match explicit {
        Some(p) => vec![p.to_path_buf()],
        None => default_model_candidates(),
    };
    looked
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or(VisionError::ModelNotFound { looked })
}

fn datum_name(dt: DatumType) -> String {
    // DatumType has no Display; its Debug form is the bare type name (F32, I64, ...).
    format!("{dt:?}").to_lowercase()
}

fn shape_str(shape: &[usize]) -> String {
    shape
        .iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("×")
}

/// The loaded model with its buffers. Build it on the thread that runs it (see
/// [`DetectorWorker`]): loading is slow and inference blocks.
pub struct Detector {
    model_path: PathBuf,
    plan: Arc<TypedRunnableModel>,
    state: TypedSimpleState,
    input: Arc<Tensor>,
    executor: Executor,
    threads: usize,
    decoder: Decoder,
    decode_cfg: DecodeConfig,
    /// Per channel: raw byte → normalized value.
    lut: [[f32; 256]; 3],
}

impl Detector {
    pub fn load(cfg: &DetectorConfig) -> Result<Self, VisionError> {
        let model_path = resolve_model_path(cfg.model.as_deref())?;
        let anchors_path = match &cfg.anchors {
            Some(p) => p.clone(),
            None => model_path.with_file_name("anchors.json"),
        };
        let anchors = Anchors::load(&anchors_path)?;
        let model_err = |message: String| VisionError::Model {
            path: model_path.clone(),
            message,
        };
        if cfg.threads == 0 || cfg.threads > MAX_THREADS {
            return Err(model_err(format!(
                "threads = {}: want 1..={MAX_THREADS}",
                cfg.threads
            )));
        }
        let (ih, iw) = anchors.input_hw;
        let want_in = [1, 3, ih, iw];
        let mut want_outs = vec![anchors.preds_shape()];
        want_outs.extend(anchors.fine.as_ref().map(|f| f.preds_shape()));
        let onnx = tract_onnx::onnx();
        let model = onnx
            .model_for_path(&model_path)
            .map_err(|e| model_err(format!("cannot load onnx: {e:#}")))?;
        let (n_in, n_out) = (model.inputs.len(), model.outputs.len());
        if n_in != 1 || n_out != want_outs.len() {
            let want = if want_outs.len() == 1 {
                "1 (preds)"
            } else {
                "2 (preds, preds_fine: anchors.json has a fine level)"
            };
            return Err(model_err(format!(
                "has {n_in} inputs and {n_out} outputs, the contract wants 1 (image) and {want}"
            )));
        }
        let declared = model
            .input_fact(0)
            .ok()
            .and_then(|f| f.shape.as_concrete_finite().ok().flatten());
        if let Some(d) = declared {
            if d.as_slice() != want_in {
                return Err(model_err(format!(
                    "input has shape {}, but {} and the contract want {}",
                    shape_str(&d),
                    anchors.path.display(),
                    shape_str(&want_in)
                )));
            }
        }
        if !super::malloc_tuning::keep_large_blocks_in_heap() {
            tracing::debug!(
                "malloc thresholds not applied (not glibc): tract tensors come from mmap"
            );
        }
        let typed = model
            .with_input_fact(0, f32::fact(want_in).into())
            .and_then(|m| m.into_optimized())
            .map_err(|e| {
                model_err(format!(
                    "cannot prepare for input {}: {e:#}",
                    shape_str(&want_in)
                ))
            })?;
        for (n, want_out) in want_outs.iter().enumerate() {
            let name = ["preds", "preds_fine"][n];
            let out_fact = typed
                .output_fact(n)
                .map_err(|e| model_err(format!("{e:#}")))?;
            match out_fact.shape.as_concrete() {
                Some(s) if s == want_out && out_fact.datum_type == f32::datum_type() => {}
                Some(s) => {
                    return Err(model_err(format!(
                        "output {name} has shape {} ({}), but {} and the contract want {} (f32)",
                        shape_str(s),
                        datum_name(out_fact.datum_type),
                        anchors.path.display(),
                        shape_str(want_out)
                    )))
                }
                None => {
                    return Err(model_err(format!(
                        "output {name} shape is not fixed, want {}",
                        shape_str(want_out)
                    )))
                }
            }
        }
        let plan = typed
            .into_runnable()
            .map_err(|e| model_err(format!("cannot make runnable: {e:#}")))?;
        let state = plan
            .spawn()
            .map_err(|e| model_err(format!("cannot start: {e:#}")))?;
        let input = Tensor::zero::<f32>(&want_in).map_err(|e| model_err(format!("{e:#}")))?;
        let executor = if cfg.threads == 1 {
            Executor::SingleThread
        } else {
            Executor::multithread(cfg.threads)
        };
        if let Some(caveat) = calibration_caveat(&anchors, &cfg.decode) {
            tracing::warn!("{caveat}");
        }
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, out) in table.iter_mut().enumerate() {
                *out = (v as f32 / 255.0 - anchors.mean[c]) / anchors.std[c];
            }
        }
        Ok(Self {
            model_path,
            plan,
            state,
            input: Arc::new(input),
            executor,
            threads: cfg.threads,
            decoder: Decoder::new(anchors),
            decode_cfg: cfg.decode,
            lut,
        })
    }

    pub fn model_path(&self) -> &Path {
        &self.model_path
    }

    pub fn anchors(&self) -> &Anchors {
        self.decoder.anchors()
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub fn decode_config(&self) -> &DecodeConfig {
        &self.decode_cfg
    }

    pub fn set_decode_config(&mut self, cfg: DecodeConfig) {
        self.decode_cfg = cfg;
    }

    /// (sx, sy): image pixels per network-input pixel, or an error for a size the model cannot
    /// take (wrong buffer length, or another aspect ratio).
    pub fn input_scale(&self, width: usize, height: usize) -> Result<(f64, f64), VisionError> {
        let (ih, iw) = self.anchors().input_hw;
        let size_err = |message: String| VisionError::InputSize {
            width,
            height,
            message,
        };
        if width == 0 || height == 0 {
            return Err(size_err("empty image".into()));
        }
        let (sx, sy) = (width as f64 / iw as f64, height as f64 / ih as f64);
        if (sx / sy - 1.0).abs() > ASPECT_TOLERANCE {
            return Err(size_err(format!(
                "aspect ratio {:.3} differs from the model input {iw}x{ih} ({:.3}); crop or pad it to that shape first",
                width as f64 / height as f64,
                iw as f64 / ih as f64
            )));
        }
        Ok((sx, sy))
    }

    /// Fills the input tensor from row-major RGB8 pixels (resizing if the size differs).
    pub fn preprocess(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(f64, f64), VisionError> {
        let (sx, sy) = self.input_scale(width, height)?;
        if rgb.len() != width * height * 3 {
            return Err(VisionError::InputSize {
                width,
                height,
                message: format!("{} bytes of RGB, want {}", rgb.len(), width * height * 3),
            });
        }
        let (ih, iw) = self.anchors().input_hw;
        if Arc::get_mut(&mut self.input).is_none() {
            // tract kept a reference (it does not after a run); start a fresh buffer once.
            self.input =
                Arc::new(Tensor::zero::<f32>(&[1, 3, ih, iw]).map_err(|e| self.preds_err(e))?);
        }
        let lut = &self.lut;
        let Some(tensor) = Arc::get_mut(&mut self.input) else {
            return Err(VisionError::Preds("input tensor is shared".into()));
        };
        let mut view = tensor
            .try_as_plain_ram_mut()
            .map_err(|e| VisionError::Preds(format!("{e:#}")))?;
        let data = view
            .as_slice_mut::<f32>()
            .map_err(|e| VisionError::Preds(format!("{e:#}")))?;
        let plane = ih * iw;
        if width == iw && height == ih {
            for (p, px) in rgb.chunks_exact(3).enumerate() {
                data[p] = lut[0][px[0] as usize];
                data[plane + p] = lut[1][px[1] as usize];
                data[2 * plane + p] = lut[2][px[2] as usize];
            }
        } else {
            resize_bilinear_into(rgb, width, height, data, iw, ih, lut);
        }
        Ok((sx, sy))
    }

    fn preds_err(&self, e: impl std::fmt::Display) -> VisionError {
        VisionError::Model {
            path: self.model_path.clone(),
            message: e.to_string(),
        }
    }

    /// Runs the network on the prepared input and decodes; boxes in network-input pixels.
    fn infer_and_decode(&mut self, timings: &mut Timings) -> Result<Vec<Detection>, VisionError> {
        let t0 = Instant::now();
        let input = self.input.clone().into_tvalue();
        let state = &mut self.state;
        // The whole graph runs on one of the pool's workers. Run from this thread instead, each
        // parallel op is a cross-thread hand-off that parks this thread and wakes it again:
        // ~390 context switches a frame at 2 threads, and no faster than 1 thread on this VM.
        let executor = self.executor.clone();
        let run = move || multithread_tract_scope(executor, || state.run(tvec![input]));
        let outputs = match &self.executor {
            Executor::MultiThread(pool) => pool.install(run),
            _ => run(),
        }
        .map_err(|e| VisionError::Model {
            path: self.model_path.clone(),
            message: format!("inference failed: {e:#}"),
        })?;
        timings.inference = t0.elapsed();
        let t1 = Instant::now();
        let preds = output_slice(&outputs, 0)?;
        let fine = match outputs.len() {
            1 => None,
            _ => Some(output_slice(&outputs, 1)?),
        };
        let dets = self.decoder.decode(preds, fine, &self.decode_cfg)?.to_vec();
        timings.decode = t1.elapsed();
        Ok(dets)
    }

    /// Detects in one RGB8 image; boxes in that image's pixels.
    pub fn detect(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(Vec<Detection>, Timings), VisionError> {
        let mut timings = Timings::default();
        let t0 = Instant::now();
        let (sx, sy) = self.preprocess(rgb, width, height)?;
        timings.preprocess = t0.elapsed();
        let mut dets = self.infer_and_decode(&mut timings)?;
        if sx != 1.0 || sy != 1.0 {
            let s = (sx + sy) / 2.0;
            for d in &mut dets {
                d.obb.cx *= sx;
                d.obb.cy *= sy;
                d.obb.w *= s;
                d.obb.h *= s;
            }
        }
        Ok((dets, timings))
    }

    /// The raw outputs for one image, `preds` then `preds_fine` where the model has it (for
    /// cross-checks and debugging).
    pub fn raw_preds(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Vec<Vec<f32>>, VisionError> {
        self.preprocess(rgb, width, height)?;
        let input = self.input.clone().into_tvalue();
        let outputs = self
            .plan
            .run(tvec![input])
            .map_err(|e| VisionError::Model {
                path: self.model_path.clone(),
                message: format!("inference failed: {e:#}"),
            })?;
        (0..outputs.len())
            .map(|n| output_slice(&outputs, n).map(<[f32]>::to_vec))
            .collect()
    }
}

/// Output `n` of a run as flat f32s.
fn output_slice(outputs: &TVec<TValue>, n: usize) -> Result<&[f32], VisionError> {
    let out = outputs
        .get(n)
        .ok_or_else(|| VisionError::Preds(format!("model returned no output {n}")))?;
    let view = out
        .try_as_plain_ram()
        .map_err(|e| VisionError::Preds(format!("{e:#}")))?;
    view.as_slice::<f32>()
        .map_err(|e| VisionError::Preds(format!("{e:#}")))
}

/// Bilinear resize with pixel-centre alignment (OpenCV INTER_LINEAR, no antialiasing), written
/// normalized into the NCHW planes of `out`.
fn resize_bilinear_into(
    src: &[u8],
    sw: usize,
    sh: usize,
    out: &mut [f32],
    dw: usize,
    dh: usize,
    lut: &[[f32; 256]; 3],
) {
    let plane = dw * dh;
    let (fx, fy) = (sw as f32 / dw as f32, sh as f32 / dh as f32);
    let coord = |d: usize, f: f32, n: usize| -> (usize, usize, f32) {
        let s = ((d as f32 + 0.5) * f - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, s - i0 as f32)
    };
    for y in 0..dh {
        let (y0, y1, wy) = coord(y, fy, sh);
        for x in 0..dw {
            let (x0, x1, wx) = coord(x, fx, sw);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| lut[c][src[(yy * sw + xx) * 3 + c] as usize];
                let top = p(x0, y0) * (1.0 - wx) + p(x1, y0) * wx;
                let bot = p(x0, y1) * (1.0 - wx) + p(x1, y1) * wx;
                out[c * plane + y * dw + x] = top * (1.0 - wy) + bot * wy;
            }
        }
    }
}

/// A detection with its localized target (`None` when the window had no valid depth).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LocatedDetection {
    pub detection: Detection,
    pub target: Option<Target>,
}

/// What the worker sends back for each frame.
#[derive(Debug)]
pub struct DetectReply {
    pub seq: u64,
    pub stamp_us: u64,
    /// The frame's size (px): the boxes are in its pixels.
    pub image_px: [u32; 2],
    pub result: Result<(Vec<LocatedDetection>, Timings), VisionError>,
}

/// Raises the calling thread's nice value (Linux: per thread; threads it starts inherit it).
fn lower_this_thread(nice: i32) -> std::io::Result<()> {
    // SAFETY: gettid and setpriority take plain integers and touch no memory of ours.
    let rc = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, nice)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The detector on its own thread. Frames go in through a bounded channel (a full queue means
/// the detector is behind: `try_submit` hands the frame back so the caller can drop it); replies
/// come out through another, in order.
pub struct DetectorWorker {
    frames: Option<tokio::sync::mpsc::Sender<Frame>>,
    thread: Option<JoinHandle<()>>,
}

impl DetectorWorker {
    /// Starts the thread and waits for the model to load (~0.1 s; from async code call this in
    /// `spawn_blocking`). `queue` frames may wait.
    pub fn spawn(
        cfg: DetectorConfig,
        queue: usize,
    ) -> Result<(Self, tokio::sync::mpsc::Receiver<DetectReply>), VisionError> {
        let (frame_tx, mut frame_rx) = tokio::sync::mpsc::channel::<Frame>(queue.max(1));
        let (reply_tx, reply_rx) = tokio::sync::mpsc::channel::<DetectReply>(queue.max(1) + 1);
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), VisionError>>(1);
        let thread = std::thread::Builder::new()
            .name("detector".into())
            .spawn(move || {
                // On 2 cores a flat-out detector took the CPU the MAVLink link, the VIO and (in
                // SITL) the simulator needed; niced, it runs on what they leave and drops frames.
                if cfg.nice > 0 {
                    if let Err(e) = lower_this_thread(cfg.nice) {
                        tracing::warn!("detector: cannot lower the thread's priority: {e}");
                    }
                }
                let mut det = match Detector::load(&cfg) {
                    Ok(d) => {
                        let _ = ready_tx.send(Ok(()));
                        d
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                while let Some(frame) = frame_rx.blocking_recv() {
                    let reply = DetectReply {
                        seq: frame.header.seq,
                        stamp_us: frame.header.stamp_us,
                        image_px: [frame.header.width, frame.header.height],
                        result: detect_frame(&mut det, &frame),
                    };
                    if reply_tx.blocking_send(reply).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| VisionError::Worker(format!("cannot start the detector thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok((
                Self {
                    frames: Some(frame_tx),
                    thread: Some(thread),
                },
                reply_rx,
            )),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => Err(VisionError::Worker(
                "the detector thread died while loading the model".into(),
            )),
        }
    }

    /// Queues a frame; gives it back if the queue is full or the worker has stopped.
    pub fn try_submit(&self, frame: Frame) -> Result<(), Frame> {
        match &self.frames {
            Some(tx) => tx.try_send(frame).map_err(|e| match e {
                tokio::sync::mpsc::error::TrySendError::Full(f)
                | tokio::sync::mpsc::error::TrySendError::Closed(f) => f,
            }),
            None => Err(frame),
        }
    }

    /// A sender for async producers (`send().await` waits for room).
    pub fn sender(&self) -> Option<tokio::sync::mpsc::Sender<Frame>> {
        self.frames.clone()
    }

    /// Closes the frame queue and waits for the thread to finish the frames already queued. The
    /// reply receiver must keep being drained (or be dropped) for this to return.
    pub fn shutdown(mut self) {
        self.frames = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn detect_frame(
    det: &mut Detector,
    frame: &Frame,
) -> Result<(Vec<LocatedDetection>, Timings), VisionError> {
    let (w, h) = (frame.header.width as usize, frame.header.height as usize);
    let (dets, timings) = det.detect(&frame.rgb, w, h)?;
    let intr = frame.header.intrinsics();
    let located = dets
        .into_iter()
        .map(|d| LocatedDetection {
            detection: d,
            target: localize(&d.obb, &frame.depth, w, h, &intr).ok(),
        })
        .collect();
    Ok((located, timings))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The nice values of this process's threads named `name` (/proc: field 19 of their stat).
    fn nice_of_threads(name: &str) -> Vec<i32> {
        let mut out = Vec::new();
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
            return out;
        };
        for task in tasks.flatten() {
            let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
            let stat = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
            // after the ")" that closes comm: state is field 3, nice field 19
            let nice = stat
                .rfind(')')
                .and_then(|i| stat.get(i + 2..))
                .and_then(|rest| rest.split(' ').nth(16))
                .and_then(|n| n.parse().ok());
            if let (true, Some(n)) = (comm.trim() == name, nice) {
                out.push(n);
            }
        }
        out
    }

    #[test]
    fn the_worker_thread_runs_at_the_configured_nice_value() {
        let model =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vision/stub_detector.onnx");
        let (worker, _replies) = DetectorWorker::spawn(
            DetectorConfig {
                model: Some(model),
                nice: 7,
                ..DetectorConfig::default()
            },
            1,
        )
        .unwrap();
        // the model has loaded, so the thread set its priority before that (other tests' workers
        // run at 0 in this process)
        let nices = nice_of_threads("detector");
        assert!(
            nices.contains(&7),
            "detector threads' nice values: {nices:?}"
        );
        drop(worker);
    }

    #[test]
    fn the_input_buffer_is_reused_across_frames() {
        let model =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vision/stub_detector.onnx");
        let mut det = Detector::load(&DetectorConfig {
            model: Some(model),
            ..DetectorConfig::default()
        })
        .unwrap();
        let rgb = vec![128u8; 424 * 240 * 3];
        let before = Arc::as_ptr(&det.input);
        for _ in 0..3 {
            det.detect(&rgb, 424, 240).unwrap();
            assert_eq!(
                Arc::strong_count(&det.input),
                1,
                "tract released the input after the run"
            );
        }
        assert_eq!(
            Arc::as_ptr(&det.input),
            before,
            "no new input tensor was allocated"
        );
    }
}
