//! `aerograsp bench detect`: latency of the detector pipeline, stage by stage, on tract with 1
//! and 2 threads, and the same ONNX file on onnxruntime in the same run as the peer.
//!
//! Stages per iteration: preprocess (RGB8 → normalized NCHW tensor), inference (tract), decode +
//! NMS, and the end-to-end total; median and p99 (nearest rank) over `--iterations` after
//! `--warmup`. The peer is `tests/py/ort_bench.py` run by `$AEROGRASP_PYTHON` or the repository's
//! `.venv/bin/python`; when neither is there the output says so and carries no ratio. Figures from
//! a debug build are flagged (our crate's code is unoptimized there; dependencies, tract included,
//! are built at opt-level 3 by the workspace profile).

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use super::detector::{Detector, DetectorConfig};
use super::error::VisionError;

#[derive(Debug, Clone, clap::Args)]
pub struct BenchDetectArgs {
    /// Print one JSON document instead of text.
    #[arg(long)]
    pub json: bool,
    /// The ONNX model (default: models/rotation_squeezedet.onnx, searched as for `detect`).
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    /// anchors.json (default: beside the model).
    #[arg(long, value_name = "PATH")]
    pub anchors: Option<PathBuf>,
    /// Timed iterations per configuration.
    #[arg(long, default_value_t = 50)]
    pub iterations: usize,
    /// Untimed iterations first.
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    /// tract thread counts to time, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Skip the onnxruntime peer.
    #[arg(long)]
    pub no_peer: bool,
}

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Stat {
    pub median_ms: f64,
    pub p99_ms: f64,
}

pub fn stat(samples: &[Duration]) -> Stat {
    let mut ms: Vec<f64> = samples.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    ms.sort_by(|a, b| a.total_cmp(b));
    if ms.is_empty() {
        return Stat {
            median_ms: f64::NAN,
            p99_ms: f64::NAN,
        };
    }
    let n = ms.len();
    let median = if n % 2 == 1 {
        ms[n / 2]
    } else {
        (ms[n / 2 - 1] + ms[n / 2]) / 2.0
    };
    let rank = ((0.99 * n as f64).ceil() as usize).clamp(1, n);
    Stat {
        median_ms: median,
        p99_ms: ms[rank - 1],
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct PeerResult {
    pub engine: String,
    pub version: String,
    pub median_ms: f64,
    pub p99_ms: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ThreadRun {
    pub threads: usize,
    pub preprocess: Stat,
    pub inference: Stat,
    pub decode_nms: Stat,
    pub total: Stat,
    pub total_median_ms: f64,
    pub detections: usize,
    pub peer: Option<PeerResult>,
    pub peer_error: Option<String>,
    /// tract inference median / onnxruntime median (> 1: tract is slower).
    pub tract_over_ort: Option<f64>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub model: PathBuf,
    pub build: &'static str,
    pub iterations: usize,
    pub warmup: usize,
    /// `[vision] threads` of the shipped config: what the daemon runs.
    pub daemon_threads: usize,
    /// End-to-end median per tract thread count (keys are the counts), from this run.
    pub total_median_ms_by_threads: std::collections::BTreeMap<String, f64>,
    /// tract inference median / onnxruntime's at the same thread count, from this run (the ratio
    /// is the figure to compare across machines; absolute times swing with the machine).
    pub tract_over_ort_by_threads: std::collections::BTreeMap<String, f64>,
    /// The end-to-end median at `daemon_threads`, when that count was timed.
    pub total_median_ms_at_daemon_threads: Option<f64>,
    pub runs: Vec<ThreadRun>,
}

/// A deterministic 424×240-like test image: gradients and bars (content matters little to a CNN's
/// latency, but keeps the decode stage realistic with some confident anchors).
fn synthetic_rgb(w: usize, h: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let bar = ((x / 23 + y / 17) % 5 == 0) as u8 * 120;
            v.extend([
                (x * 255 / w) as u8 ^ bar,
                (y * 255 / h) as u8,
                ((x + y) % 256) as u8,
            ]);
        }
    }
    v
}

/// Candidate repository roots: the working directory, the folders above the binary, and the
/// source tree this binary was built from.
fn repo_roots() -> Vec<PathBuf> {
    let mut roots = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        roots.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    roots.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    roots
}

fn find_in_roots(rel: &str) -> Option<PathBuf> {
    repo_roots()
        .into_iter()
        .map(|r| r.join(rel))
        .find(|p| p.is_file())
}

fn run_peer(
    model: &Path,
    threads: usize,
    iterations: usize,
    warmup: usize,
) -> Result<PeerResult, String> {
    let python = match std::env::var_os("AEROGRASP_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => find_in_roots(".venv/bin/python")
            .ok_or("no python for the onnxruntime peer: set AEROGRASP_PYTHON or create .venv in the repository")?,
    };
    let script = find_in_roots("tests/py/ort_bench.py")
        .ok_or("tests/py/ort_bench.py not found from the working directory")?;
    let mut child = Command::new(&python)
        .arg(&script)
        .arg(model)
        .args([
            "--threads",
            &threads.to_string(),
            "--iterations",
            &iterations.to_string(),
            "--warmup",
            &warmup.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot start {}: {e}", python.display()))?;
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if Instant::now() > deadline => {
                let _ = child.kill();
                let _ = child.wait();
                return Err("onnxruntime peer took over 300 s; killed".into());
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => return Err(format!("waiting for the onnxruntime peer: {e}")),
        }
    }
    let out = child
        .wait_with_output()
        .map_err(|e| format!("onnxruntime peer: {e}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("").to_string();
        return Err(format!("onnxruntime peer failed ({}): {last}", out.status));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("");
    let v: serde_json::Value = serde_json::from_str(line)
        .map_err(|e| format!("onnxruntime peer printed '{line}': {e}"))?;
    let num = |k: &str| {
        v.get(k)
            .and_then(|x| x.as_f64())
            .ok_or(format!("onnxruntime peer output lacks {k}"))
    };
    Ok(PeerResult {
        engine: "onnxruntime".into(),
        version: v
            .get("version")
            .and_then(|x| x.as_str())
            .unwrap_or("?")
            .to_string(),
        median_ms: num("median_ms")?,
        p99_ms: num("p99_ms")?,
    })
}

fn bench_threads(
    args: &BenchDetectArgs,
    threads: usize,
) -> Result<(PathBuf, ThreadRun), VisionError> {
    let cfg = DetectorConfig {
        model: args.model.clone(),
        anchors: args.anchors.clone(),
        threads,
        ..DetectorConfig::default()
    };
    let mut det = Detector::load(&cfg)?;
    let (ih, iw) = det.anchors().input_hw;
    let rgb = synthetic_rgb(iw, ih);
    let mut samples: [Vec<Duration>; 4] = Default::default();
    let mut detections = 0;
    for i in 0..args.warmup + args.iterations {
        let t0 = Instant::now();
        let (dets, t) = det.detect(&rgb, iw, ih)?;
        let total = t0.elapsed();
        detections = dets.len();
        if i >= args.warmup {
            samples[0].push(t.preprocess);
            samples[1].push(t.inference);
            samples[2].push(t.decode);
            samples[3].push(total);
        }
    }
    let total = stat(&samples[3]);
    let run = ThreadRun {
        threads,
        preprocess: stat(&samples[0]),
        inference: stat(&samples[1]),
        decode_nms: stat(&samples[2]),
        total,
        total_median_ms: total.median_ms,
        detections,
        peer: None,
        peer_error: None,
        tract_over_ort: None,
    };
    Ok((det.model_path().to_path_buf(), run))
}

pub fn bench(args: &BenchDetectArgs) -> Result<BenchReport, VisionError> {
    let daemon_threads = crate::config::parse(crate::config::DEFAULT_TOML)
        .map(|c| c.vision.threads)
        .unwrap_or(1);
    let mut runs = Vec::new();
    let mut model = PathBuf::new();
    for &threads in &args.threads {
        let (m, mut run) = bench_threads(args, threads)?;
        model = m;
        if args.no_peer {
            run.peer_error = Some("skipped (--no-peer)".into());
        } else {
            match run_peer(&model, threads, args.iterations, args.warmup) {
                Ok(p) => {
                    run.tract_over_ort = Some(run.inference.median_ms / p.median_ms);
                    run.peer = Some(p);
                }
                Err(e) => run.peer_error = Some(e),
            }
        }
        runs.push(run);
    }
    Ok(BenchReport {
        model,
        build: if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        },
        iterations: args.iterations,
        warmup: args.warmup,
        daemon_threads,
        total_median_ms_by_threads: runs
            .iter()
            .map(|r| (r.threads.to_string(), r.total_median_ms))
            .collect(),
        tract_over_ort_by_threads: runs
            .iter()
            .filter_map(|r| Some((r.threads.to_string(), r.tract_over_ort?)))
            .collect(),
        total_median_ms_at_daemon_threads: runs
            .iter()
            .find(|r| r.threads == daemon_threads)
            .map(|r| r.total_median_ms),
        runs,
    })
}

pub fn run(args: BenchDetectArgs) -> ExitCode {
    if args.iterations == 0 || args.threads.is_empty() {
        eprintln!("aerograsp bench detect: --iterations and --threads must not be empty or 0");
        return ExitCode::from(2);
    }
    let report = match bench(&args) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("aerograsp bench detect: {e}");
            return ExitCode::from(1);
        }
    };
    if args.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => {
                eprintln!("aerograsp bench detect: {e}");
                return ExitCode::from(1);
            }
        }
        return ExitCode::SUCCESS;
    }
    println!(
        "model {} ({} build, {} iterations after {} warm-up)",
        report.model.display(),
        report.build,
        report.iterations,
        report.warmup
    );
    if report.build == "debug" {
        println!(
            "note: debug build; our code is unoptimized (tract itself is built at opt-level 3)"
        );
    }
    println!(
        "the daemon runs tract at {} thread(s) ([vision] threads)",
        report.daemon_threads
    );
    for r in &report.runs {
        println!("tract, {} thread(s), {} boxes:", r.threads, r.detections);
        for (name, s) in [
            ("preprocess", r.preprocess),
            ("inference", r.inference),
            ("decode+nms", r.decode_nms),
            ("total", r.total),
        ] {
            println!(
                "  {name:<11} median {:8.3} ms   p99 {:8.3} ms",
                s.median_ms, s.p99_ms
            );
        }
        match (&r.peer, &r.peer_error) {
            (Some(p), _) => println!(
                "  onnxruntime {} ({} thread(s)): median {:.3} ms, p99 {:.3} ms; tract/ort inference = {:.2}",
                p.version,
                r.threads,
                p.median_ms,
                p.p99_ms,
                r.tract_over_ort.unwrap_or(f64::NAN)
            ),
            (None, Some(e)) => println!("  onnxruntime peer unavailable: {e}"),
            (None, None) => {}
        }
    }
    ExitCode::SUCCESS
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_p99_by_nearest_rank() {
        let d: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        let s = stat(&d);
        assert_eq!((s.median_ms, s.p99_ms), (50.5, 99.0));
        let s = stat(&[Duration::from_millis(3)]);
        assert_eq!((s.median_ms, s.p99_ms), (3.0, 3.0));
        assert!(stat(&[]).median_ms.is_nan());
    }
}
