//! The daemon against the MuJoCo PX4 stand-in (`sitl/`, `python -m aerograsp_sitl.sim`): a hover
//! mission started through the CLI, judged by the simulator's ground truth (the height reached,
//! back on the ground, not crashed). Skipped, saying so, when the simulator is not in this
//! checkout (it is built in parallel) — point AEROGRASP_SITL_DIR at a `sitl/` folder to run it.
//! Ports: the daemon binds 0 for the link and VIO and reports them in `status`; the simulator
//! is then pointed at them, so runs can go side by side.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;

const DEFAULT: &str = include_str!("../config.toml");
const DEADLINE: Duration = Duration::from_secs(30);

/// The `sitl/` folder and a Python with mujoco and pymavlink (`$AEROGRASP_PYTHON`, else
/// `<repo>/.venv/bin/python`).
fn sitl() -> Option<(PathBuf, PathBuf)> {
    let dir = std::env::var_os("AEROGRASP_SITL_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl"));
    let python = std::env::var_os("AEROGRASP_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    (dir.join("aerograsp_sitl/sim.py").exists() && python.exists()).then_some((dir, python))
}

/// A child process killed and reaped on drop.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        // SAFETY: a pid we spawned and have not reaped; SIGTERM first for a clean stop.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let end = Instant::now() + Duration::from_secs(5);
        while self.0.try_wait().ok().flatten().is_none() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn status(socket: &Path) -> Option<Value> {
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .args(["mission", "status", "--json", "--socket"])
        .arg(socket)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| serde_json::from_slice(&out.stdout).ok())
        .flatten()
}

fn request(socket: &Path, line: &str) -> Value {
    use std::io::Write;
    let mut s = std::os::unix::net::UnixStream::connect(socket).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    writeln!(s, "{line}").unwrap();
    let mut reply = String::new();
    BufReader::new(s).read_line(&mut reply).unwrap();
    serde_json::from_str(&reply).unwrap()
}

#[test]
fn hover_mission_in_the_mujoco_sitl_reaches_the_height_and_lands() {
    let Some((sitl, python)) = sitl() else {
        eprintln!("SKIP: no sitl/aerograsp_sitl/sim.py or no .venv python (set AEROGRASP_SITL_DIR, AEROGRASP_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("control.sock");
    let config = dir.path().join("aerograsp.toml");
    std::fs::write(
        &config,
        DEFAULT
            .replace(
                "address = \"udpin:0.0.0.0:14540\"",
                "address = \"udpin:127.0.0.1:0\"",
            )
            .replace(
                "address = \"udpin:127.0.0.1:14600\"",
                "address = \"udpin:127.0.0.1:0\"",
            )
            .replace(
                "socket_path = \"\"",
                &format!("socket_path = \"{}\"", socket.display()),
            )
            .replace("hover_s = 20.0", "hover_s = 3.0")
            .replace("target = \"auto\"", "target = \"stderr\""),
    )
    .unwrap();
    let log = dir.path().join("daemon.log");
    let _daemon = Proc(
        Command::new(env!("CARGO_BIN_EXE_aerograsp"))
            .args(["run", "--config"])
            .arg(&config)
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let end = Instant::now() + DEADLINE;
    let first = loop {
        if let Some(s) = status(&socket) {
            break s;
        }
        assert!(
            Instant::now() < end,
            "daemon did not answer: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let link_addr = first["link"]["local_addr"]
        .as_str()
        .expect("link local_addr")
        .to_string();
    let vio_addr = first["vio_local_addr"]
        .as_str()
        .expect("vio local addr")
        .to_string();

    let truth = dir.path().join("truth.jsonl");
    let mut sim = Proc(
        Command::new(&python)
            .args([
                "-m",
                "aerograsp_sitl.sim",
                "--no-camera",
                "--mavlink-listen",
                "127.0.0.1:0",
            ])
            .args([
                "--mavlink-remote",
                &link_addr,
                "--vio",
                &vio_addr,
                "--truth-log",
            ])
            .arg(&truth)
            .current_dir(&sitl)
            .env("PYTHONPATH", &sitl)
            .env("MUJOCO_GL", "egl")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(dir.path().join("sim.log")).unwrap())
            .spawn()
            .unwrap(),
    );
    let stdout = sim.0.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let ready = rx.recv_timeout(DEADLINE).expect("simulator ready line");
    assert!(ready.contains("\"ready\""), "{ready}");
    while !status(&socket).is_some_and(|s| s["link"]["connected"] == true) {
        assert!(Instant::now() < end + DEADLINE, "link never came up");
        std::thread::sleep(Duration::from_millis(100));
    }

    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .args(["mission", "start", "--watch", "--socket"])
        .arg(&socket)
        .output()
        .unwrap();
    let watch = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{watch}{}\n{}",
        String::from_utf8_lossy(&out.stderr),
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    assert!(
        watch.contains("phase landed") && watch.contains("mission success"),
        "{watch}"
    );

    // Judge by ground truth (NED: up is −z; the default takeoff_alt_m is 1.5 above the start).
    let records: Vec<Value> = std::fs::read_to_string(&truth)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    assert!(records.len() > 100, "truth log too short");
    let z0 = records[0]["p"][2].as_f64().unwrap();
    let top = records
        .iter()
        .filter_map(|r| r["p"][2].as_f64())
        .fold(f64::INFINITY, f64::min);
    let climbed_m = z0 - top;
    assert!(
        (climbed_m - 1.5).abs() < 0.25,
        "climbed {climbed_m:.2} m, wanted 1.5"
    );
    assert!(records.iter().all(|r| r["crashed"] == false), "crashed");
    let last = records.last().unwrap();
    assert_eq!(last["on_ground"], true, "{last}");
    eprintln!("sitl hover: climbed {climbed_m:.2} m");

    // The climb and the landing are motion enough for the VIO delay estimate (the simulator's
    // VIO lags ~140 ms); once PX4 has disarmed (COM_DISARM_LAND after touchdown), ev_delay may
    // write it.
    let end = Instant::now() + DEADLINE;
    while !status(&socket).is_some_and(|s| s["telemetry"]["armed"] == false) {
        assert!(Instant::now() < end, "PX4 never disarmed after landing");
        std::thread::sleep(Duration::from_millis(100));
    }
    let reply = request(&socket, r#"{"cmd":"ev_delay","apply":true}"#);
    eprintln!("sitl ev_delay: {reply}");
    assert_eq!(reply["ok"], true, "{reply}");
    assert_eq!(reply["applied"], true, "{reply}");
    let lag_ms = reply["estimate"]["lag_ms"].as_f64().unwrap();
    assert!(
        (lag_ms - 140.0).abs() < 40.0,
        "estimated {lag_ms:.0} ms, the simulator lags ~140 ms"
    );
    let echoed = reply["echoed"]["Real32"].as_f64().unwrap();
    assert!((echoed - lag_ms).abs() < 0.01, "PX4 echoed {echoed}");
}
