//! Inline detection in the daemon: the real `aerograsp run` with `[vision] enabled`, frames over a
//! real TCP socket from a frame server the test plays (AGF1, as the SITL camera serves them), the
//! STAND-IN detector model (tests/fixtures/vision, not the trained one), and the detections read
//! back through the control socket's `status`. Also: a camera that is down shows in `status`,
//! and a bad model stops the daemon at start-up with the file named, before it touches the
//! autopilot link.

use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[path = "common/daemon.rs"]
mod daemon;
#[path = "common/stub_frames.rs"]
mod stub_frames;
use daemon::{config_with, Daemon, READY_DEADLINE};
use stub_frames::{bar_frame, BAR_DEPTH_M};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vision")
        .join(name)
}

/// The stub's bar frame, encoded as the frame server sends it.
fn frame(seq: u64) -> Vec<u8> {
    bar_frame(seq).encode().expect("test frame encodes")
}

/// Serves frames at ~20 Hz to each client until `stop`; returns the port.
fn frame_server(stop: Arc<AtomicBool>) -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut conn) = conn else { return };
            let stop = stop.clone();
            std::thread::spawn(move || {
                for seq in 1.. {
                    if stop.load(Ordering::Relaxed) || conn.write_all(&frame(seq)).is_err() {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
            });
        }
    });
    port
}

fn vision_config(dir: &Path, source: &str, model: &Path) -> PathBuf {
    let socket = dir.join("control.sock");
    let source = format!("source = \"{source}\"");
    let model = format!("model = \"{}\"", model.display());
    config_with(
        dir,
        "udpin:127.0.0.1:0",
        &socket,
        &[
            (
                "enabled = false\n# \"tcp:HOST:PORT\"",
                "enabled = true\n# \"tcp:HOST:PORT\"",
            ),
            ("source = \"tcp:127.0.0.1:5600\"", &source),
            ("model = \"\"", &model),
            ("reconnect_s = 1.0", "reconnect_s = 0.2"),
        ],
    )
}

#[test]
fn frames_from_the_stream_come_out_as_detections_in_status() {
    let dir = tempfile::tempdir().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let port = frame_server(stop.clone());
    let model = fixture("stub_detector.onnx");
    let config = vision_config(dir.path(), &format!("tcp:127.0.0.1:{port}"), &model);
    let daemon = Daemon::spawn_config(dir.path(), &config, &[]);

    // the third frame of one connection: frames_done alone also counts a connection the
    // daemon dropped and remade (its seq starts again at 1), as it did once on a loaded CI VM
    let status = daemon.wait_for("three detected frames", READY_DEADLINE, |s| {
        s["vision"]["stats"]["frames_done"].as_u64().unwrap_or(0) >= 3
            && s["vision"]["last"]["seq"].as_u64().unwrap_or(0) >= 3
    });
    let v = &status["vision"];
    assert_eq!(v["running"], true, "{v}");
    assert_eq!(v["model"], model.display().to_string());
    let last = &v["last"];
    assert!(last["seq"].as_u64().unwrap() >= 3, "{last}");
    let dets = last["detections"].as_array().expect("detections array");
    assert!(!dets.is_empty(), "the stub finds the bright bar: {last}");
    for d in dets {
        assert!(
            d["w_px"].as_f64().unwrap() >= d["h_px"].as_f64().unwrap(),
            "{d}"
        );
        let theta = d["theta_rad"].as_f64().unwrap();
        assert!((0.0..std::f64::consts::PI).contains(&theta), "{d}");
    }
    // A box inside the image is localized from the 0.9 m depth, its centre a radius (half the
    // box's short side at that depth, fx 308 px) behind the front.
    let located: Vec<_> = dets.iter().filter(|d| !d["p_cam_m"].is_null()).collect();
    assert!(!located.is_empty(), "{last}");
    let d = located[0];
    let short_px = d["w_px"].as_f64().unwrap().min(d["h_px"].as_f64().unwrap());
    let want_m = BAR_DEPTH_M * (1.0 + 0.5 * short_px / 308.0);
    assert!(
        (d["p_cam_m"][2].as_f64().unwrap() - want_m).abs() < 1e-6,
        "{d}"
    );
    assert!(last["total_ms"].as_f64().unwrap() > 0.0);
    stop.store(true, Ordering::Relaxed);
}

#[test]
fn a_camera_that_is_down_shows_in_status_as_source_errors() {
    let dir = tempfile::tempdir().unwrap();
    // A port nobody listens on: bind one, note it, close it.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let model = fixture("stub_detector.onnx");
    let config = vision_config(dir.path(), &format!("tcp:127.0.0.1:{port}"), &model);
    let daemon = Daemon::spawn_config(dir.path(), &config, &[]);
    let status = daemon.wait_for("two failed connects", READY_DEADLINE, |s| {
        s["vision"]["stats"]["source_errors"].as_u64().unwrap_or(0) >= 2
    });
    let v = &status["vision"];
    assert_eq!(v["running"], true, "the task keeps trying: {v}");
    assert!(v["last"].is_null(), "no frame, no detections: {v}");
    assert_eq!(v["stats"]["frames_in"], 0, "{v}");
}

#[test]
fn with_vision_disabled_status_says_null_and_nothing_is_loaded() {
    let dir = tempfile::tempdir().unwrap();
    let config = config_with(
        dir.path(),
        "udpin:127.0.0.1:0",
        &dir.path().join("control.sock"),
        &[],
    );
    let daemon = Daemon::spawn_config(dir.path(), &config, &[]);
    let status = daemon.wait_for("status", READY_DEADLINE, |s| s["daemon"].is_object());
    assert!(status["vision"].is_null(), "{status}");
}

/// Runs the daemon with `model` and expects it to exit non-zero within the deadline, naming `needle`.
fn refuses_to_start(model: &Path, needle: &str) {
    let dir = tempfile::tempdir().unwrap();
    let config = vision_config(dir.path(), "tcp:127.0.0.1:9", model);
    let mut daemon = Daemon::spawn_config(dir.path(), &config, &[]);
    let end = Instant::now() + READY_DEADLINE;
    let code = loop {
        if let Some(status) = daemon.child.try_wait().unwrap() {
            break status.code();
        }
        assert!(
            Instant::now() < end,
            "daemon kept running:\n{}",
            daemon.log_text()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = daemon.log_text();
    assert_eq!(code, Some(1), "{log}");
    assert!(log.contains(needle), "log names {needle}:\n{log}");
    assert!(
        !daemon.socket.exists(),
        "control socket removed on the way out"
    );
}

#[test]
fn a_missing_model_stops_the_daemon_at_start_up_saying_where_it_looked() {
    let missing = Path::new("/nonexistent/aerograsp/model.onnx");
    refuses_to_start(missing, "/nonexistent/aerograsp/model.onnx");
}

#[test]
fn a_model_with_the_wrong_output_shape_stops_the_daemon_at_start_up() {
    let model = fixture("stub_wrong_output.onnx");
    refuses_to_start(&model, "stub_wrong_output.onnx");
}
