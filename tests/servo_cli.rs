//! `aerograsp servo ...` as a bench user runs it: the real binary against the LX servo-bus
//! emulator of `firmware-bridge/tests/common` on a real pty, with the echoing single-wire bus
//! and the echo-free adapter. Errors must be one line naming what was wrong, with exit 1;
//! usage errors exit 2; a value out of range sends nothing.

#[path = "../firmware-bridge/tests/common/mod.rs"]
mod lx_emu;

use std::process::Command;

use lx_emu::{Fault, Servo, ServoBusEmu};
use serde_json::Value;

struct Out {
    code: i32,
    stdout: String,
    stderr: String,
}

fn servo(port: &str, args: &[&str]) -> Out {
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .args(["servo", "--port", port])
        .args(args)
        .output()
        .expect("run aerograsp");
    Out {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Relaxed timing so a loaded CI machine does not lose replies; errors still come quickly.
const T: [&str; 4] = ["--timeout-ms", "200", "--tries", "2"];

fn with(args: &[&str]) -> Vec<String> {
    T.iter().chain(args).map(|s| s.to_string()).collect()
}

fn run(emu: &ServoBusEmu, args: &[&str]) -> Out {
    let a = with(args);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    servo(&emu.slave_path, &a)
}

fn json(out: &Out) -> Value {
    assert_eq!(out.code, 0, "stderr: {}", out.stderr);
    serde_json::from_str(out.stdout.trim()).unwrap_or_else(|e| panic!("{e}: {}", out.stdout))
}

/// One clear line on stderr, exit 1.
fn error_line(out: &Out) -> String {
    assert_eq!(out.code, 1, "stdout: {} stderr: {}", out.stdout, out.stderr);
    let lines: Vec<&str> = out.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{}", out.stderr);
    assert!(!out.stderr.contains("panicked"), "{}", out.stderr);
    lines[0].to_string()
}

/// With the echo ignored a write returns once it is sent, before the emulator thread has
/// handled it; wait (bounded) for what it should have done.
fn eventually(what: &str, cond: impl Fn() -> bool) {
    let t0 = std::time::Instant::now();
    while !cond() {
        assert!(t0.elapsed() < std::time::Duration::from_secs(3), "{what}");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

fn three() -> Vec<Servo> {
    vec![Servo::new(1, 500), Servo::new(2, 250), Servo::new(3, -5)]
}

#[test]
fn scan_on_every_wiring() {
    // (wire echoes, --echo)
    for (echoes, echo) in [(true, "expect"), (true, "ignore"), (false, "ignore")] {
        let emu = ServoBusEmu::start(three(), echoes);
        // Silent ids cost every try's timeout: shorter ones here.
        let t = ["--timeout-ms", "60", "--tries", "2", "--echo", echo];
        let scan = |ids: &str, json: bool| {
            let mut a = t.to_vec();
            if json {
                a.push("--json");
            }
            servo(&emu.slave_path, &[&a[..], &["scan", "--ids", ids]].concat())
        };
        let out = scan("0-6", true);
        assert_eq!(
            json(&out),
            serde_json::json!({"found": [1, 2, 3]}),
            "{echo}"
        );
        let out = scan("2-9", false);
        assert_eq!(out.code, 0, "{}", out.stderr);
        assert_eq!(out.stdout.trim(), "found 2 servos: 2 3");
    }
}

#[test]
fn read_reports_every_field() {
    let emu = ServoBusEmu::start(three(), true);
    emu.with_servo(3, |s| {
        s.offset_units = -10;
        (s.limit_min_units, s.limit_max_units) = (100, 900);
        s.motor = true;
        s.speed = -300;
        s.loaded = true;
        // Not strict about the unused byte of OR_MOTOR_MODE_READ, like real servos.
        s.mode_unused_byte = 0x33;
    });
    let j = json(&run(&emu, &["read", "3", "--json"]));
    assert_eq!(
        j,
        serde_json::json!({
            "id": 3, "pos_units": -5, "pos_deg": -1.2, "vin_mv": 7400, "temp_c": 31,
            "loaded": true, "offset_units": -10, "limit_min_units": 100, "limit_max_units": 900,
            "mode": "motor", "motor_speed": -300
        })
    );
    let out = run(&emu, &["read", "1"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    for want in [
        "servo 1",
        "position     500 units (120.00°)",
        "voltage      7400 mV",
        "temperature  31 °C",
        "torque       off (unloaded)",
        "mode         servo",
    ] {
        assert!(out.stdout.contains(want), "{want} in {}", out.stdout);
    }
}

#[test]
fn move_and_its_range_check() {
    let emu = ServoBusEmu::start(three(), false);
    let out = run(&emu, &["move", "2", "700", "--time", "500"]);
    assert_eq!(out.code, 0, "{}", out.stderr);
    assert_eq!(
        out.stdout.trim(),
        "servo 2: moving to 700 units (168.00°) in 500 ms"
    );
    eventually("servo 2 moved", || emu.servo(2).unwrap().pos_units == 700);
    // MOVE_TIME_WRITE id 2, 700 units (0x02BC), 500 ms (0x01F4).
    let moves: Vec<Vec<u8>> = emu.received().into_iter().filter(|f| f[4] == 1).collect();
    assert_eq!(
        moves,
        vec![lx_emu::lx_frame(2, 1, &[0xBC, 0x02, 0xF4, 0x01])]
    );

    let sent = emu.received().len();
    let e = error_line(&run(&emu, &["move", "2", "1001"]));
    assert_eq!(
        e,
        "aerograsp servo: position '1001' is out of range: must be 0–1000 units (0–240°)"
    );
    let e = error_line(&run(&emu, &["move", "2", "500", "--time", "40000"]));
    assert!(e.contains("move time '40000' is out of range"), "{e}");
    assert_eq!(emu.received().len(), sent, "nothing was sent");
}

#[test]
fn bad_ids_silent_servos_and_ports_are_one_line_errors() {
    let emu = ServoBusEmu::start(three(), true);
    for bad in ["254", "abc", "-1"] {
        let e = error_line(&run(&emu, &["read", bad]));
        assert_eq!(
            e,
            format!("aerograsp servo: bad servo id '{bad}': must be 0–253")
        );
    }
    let e = error_line(&run(&emu, &["read", "9"]));
    assert_eq!(
        e,
        "aerograsp servo: servo 9: no reply to POS_READ after 2 tries (timeout 200 ms)"
    );
    assert_eq!(emu.received().iter().filter(|f| f[2] == 9).count(), 2);

    let e = error_line(&servo("/dev/aerograsp-no-such-port", &["read", "1"]));
    assert_eq!(
        e,
        "aerograsp servo: cannot open /dev/aerograsp-no-such-port: No such file or directory (no such port: is the adapter plugged in?)"
    );

    // Busy: another program holds the port (serialport takes an exclusive lock).
    let held = serialport::new(&emu.slave_path, 115_200)
        .open()
        .expect("hold the port");
    let e = error_line(&run(&emu, &["read", "1"]));
    assert!(
        e.starts_with(&format!("aerograsp servo: cannot open {}:", emu.slave_path)),
        "{e}"
    );
    assert!(
        e.ends_with("(port busy: is another program using it?)"),
        "{e}"
    );
    drop(held);
    assert_eq!(run(&emu, &["read", "1"]).code, 0);
}

#[test]
fn a_port_that_vanishes_is_an_error_not_a_panic() {
    let emu = ServoBusEmu::start(three(), true);
    emu.push_fault(Fault::Unplug);
    let e = error_line(&run(&emu, &["read", "1"]));
    assert!(e.contains("(was the adapter unplugged?)"), "{e}");
}

#[test]
fn usage_errors_exit_2() {
    let emu = ServoBusEmu::start(three(), true);
    assert_eq!(run(&emu, &[]).code, 2);
    assert_eq!(run(&emu, &["move", "1"]).code, 2);
    assert_eq!(run(&emu, &["--tries", "0", "read", "1"]).code, 2);
    assert_eq!(run(&emu, &["--echo", "sometimes", "read", "1"]).code, 2);
    assert!(emu.received().is_empty());
}

#[test]
fn load_unload_and_offset() {
    for echoes in [true, false] {
        let emu = ServoBusEmu::start(three(), echoes);
        let out = run(&emu, &["load", "all"]);
        assert_eq!(out.stdout.trim(), "all servos: torque on (broadcast)");
        eventually("all loaded", || {
            (1..=3).all(|id| emu.servo(id).unwrap().loaded)
        });
        // A broadcast write goes out once, to 0xFE.
        let bc: Vec<Vec<u8>> = emu.received().into_iter().filter(|f| f[4] == 31).collect();
        assert_eq!(bc, vec![lx_emu::lx_frame(0xFE, 31, &[1])]);
        let j = json(&run(&emu, &["unload", "2", "--json"]));
        assert_eq!(j, serde_json::json!({"id": 2, "loaded": false}));
        eventually("servo 2 unloaded", || !emu.servo(2).unwrap().loaded);
        assert!(emu.servo(1).unwrap().loaded);

        let j = json(&run(&emu, &["offset", "1", "--json"]));
        assert_eq!(j["offset_units"], 0);
        let out = run(&emu, &["offset", "1", "-10"]);
        assert_eq!(
            out.stdout.trim(),
            "servo 1: offset -10 units (-2.40°), applied but not saved (add --save to keep it after power-off)"
        );
        assert_eq!(emu.servo(1).unwrap().saved_offset_units, None);
        let j = json(&run(&emu, &["offset", "1", "12", "--save", "--json"]));
        assert_eq!(
            j,
            serde_json::json!({"id": 1, "offset_units": 12, "offset_deg": 2.88, "saved": true})
        );
        assert_eq!(emu.servo(1).unwrap().saved_offset_units, Some(12));
        let e = error_line(&run(&emu, &["offset", "1", "126"]));
        assert!(e.contains("offset '126' is out of range"), "{e}");
    }
}

#[test]
fn set_id_only_with_one_servo_alone_on_the_bus() {
    // A full scan of 0-253 is part of the check: keep the tries short.
    let fast = ["--timeout-ms", "25", "--tries", "1"];
    let emu = ServoBusEmu::start(three(), true);
    let out = servo(
        &emu.slave_path,
        &[&fast[..], &["set-id", "1", "7"]].concat(),
    );
    let e = error_line(&Out {
        stderr: out
            .stderr
            .lines()
            .filter(|l| !l.starts_with("set-id: scanning"))
            .collect::<Vec<_>>()
            .join("\n"),
        ..out
    });
    assert_eq!(
        e,
        "aerograsp servo: set-id refused: a scan found servos [1, 2, 3]; set-id needs servo 1 alone on the bus (disconnect the others)"
    );
    assert!(
        !emu.received().iter().any(|f| f[4] == 13),
        "no ID_WRITE was sent"
    );

    let emu = ServoBusEmu::start(vec![Servo::new(3, -5)], true);
    let e = error_line(&servo(
        &emu.slave_path,
        &[&fast[..], &["set-id", "4", "7"]].concat(),
    ));
    assert_eq!(
        e,
        "aerograsp servo: set-id refused: the servo on the bus answers as 3, not 4"
    );
    let e = error_line(&servo(
        &emu.slave_path,
        &[&fast[..], &["set-id", "3", "254"]].concat(),
    ));
    assert_eq!(e, "aerograsp servo: bad servo id '254': must be 0–253");
    let out = servo(
        &emu.slave_path,
        &[&fast[..], &["--json", "set-id", "3", "7"]].concat(),
    );
    assert_eq!(json(&out), serde_json::json!({"old": 3, "new": 7}));
    assert_eq!(emu.servo(7).unwrap().pos_units, -5);
    assert!(emu.servo(3).is_none());
}

/// The LX-15D emulator of `sitl/` (`python -m aerograsp_sitl.servo_bus`), written separately
/// from the Rust codec and the Rust test emulator; killed and reaped on drop.
struct PyServoBus {
    child: std::process::Child,
    link: String,
    _dir: tempfile::TempDir,
}

impl Drop for PyServoBus {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn python() -> std::path::PathBuf {
    if let Some(p) = std::env::var_os("AEROGRASP_PYTHON") {
        return p.into();
    }
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        p.exists(),
        "no {}: run scripts/setup (or set AEROGRASP_PYTHON); this test needs its Python peer",
        p.display()
    );
    p
}

impl PyServoBus {
    fn start(echo: bool) -> PyServoBus {
        use std::io::BufRead;
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("lx").to_string_lossy().into_owned();
        let mut cmd = Command::new(python());
        cmd.args(["-m", "aerograsp_sitl.servo_bus", "--link", &link])
            .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/sitl"))
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit());
        if !echo {
            cmd.arg("--no-echo");
        }
        let mut child = cmd.spawn().expect("start the Python servo bus");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let _ = tx.send(line);
            }
        });
        let bus = PyServoBus {
            child,
            link,
            _dir: dir,
        };
        let line = rx
            .recv_timeout(std::time::Duration::from_secs(30))
            .expect("the Python servo bus printed no ready line");
        let ready: Value = serde_json::from_str(&line).expect("a JSON ready line");
        assert_eq!(ready["event"], "ready", "{line}");
        assert_eq!(ready["echo"], echo, "{line}");
        bus
    }
}

#[test]
fn against_the_python_servo_bus_emulator() {
    for (echo, flag) in [(true, "expect"), (true, "ignore"), (false, "ignore")] {
        let py = PyServoBus::start(echo);
        let go = |args: &[&str]| {
            let a = with(&[&["--echo", flag], args].concat());
            let a: Vec<&str> = a.iter().map(String::as_str).collect();
            servo(&py.link, &a)
        };
        let found = json(&go(&["--json", "scan", "--ids", "0-7"]));
        assert_eq!(
            found,
            serde_json::json!({"found": [1, 2, 3, 4, 5]}),
            "{flag}"
        );
        let r = json(&go(&["--json", "read", "1"]));
        for key in [
            "pos_units",
            "pos_deg",
            "vin_mv",
            "temp_c",
            "loaded",
            "offset_units",
            "limit_min_units",
            "limit_max_units",
            "motor_speed",
        ] {
            assert!(r.get(key).is_some(), "{key} in {r}");
        }
        assert_eq!(r["mode"], "servo");
        assert_eq!(go(&["move", "2", "500", "--time", "0"]).code, 0);
        // The emulated joint follows its setpoint with a lag.
        let t0 = std::time::Instant::now();
        loop {
            let pos = json(&go(&["--json", "read", "2"]))["pos_units"]
                .as_i64()
                .unwrap();
            if (pos - 500).abs() <= 3 {
                break;
            }
            assert!(t0.elapsed().as_secs() < 10, "servo 2 stuck at {pos}");
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let o = json(&go(&["--json", "offset", "3", "-20", "--save"]));
        assert_eq!(
            (o["offset_units"].as_i64(), o["saved"].as_bool()),
            (Some(-20), Some(true))
        );
        let e = error_line(&go(&["read", "9"]));
        assert!(
            e.contains("servo 9: no reply to POS_READ after 2 tries"),
            "{e}"
        );
        if flag == "expect" {
            // Once: the check's full scan of 0-253 is slow at relaxed timing.
            let fast = ["--echo", flag, "--timeout-ms", "25", "--tries", "1"];
            let out = servo(&py.link, &[&fast[..], &["set-id", "1", "9"]].concat());
            assert_eq!(out.code, 1);
            assert!(
                out.stderr.contains("set-id refused"),
                "five servos on the bus: {}",
                out.stderr
            );
        }
    }
}
