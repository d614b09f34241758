//! `aerograsp check-config` as a user runs it: the real binary on files in a temp dir. Each bad
//! file must name the file, the line and the field; the default config must pass.

use std::path::Path;
use std::process::Command;

const DEFAULT: &str = include_str!("../config.toml");

fn check(path: &Path) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .arg("check-config")
        .arg(path)
        .output()
        .expect("run aerograsp");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn line_of(text: &str, starts: &str) -> usize {
    text.lines()
        .position(|l| l.starts_with(starts))
        .expect("line present")
        + 1
}

#[test]
fn the_default_config_passes() {
    let (ok, stdout, stderr) = check(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config.toml"
    )));
    assert!(ok, "{stderr}");
    assert!(stdout.trim_end().ends_with("ok"), "{stdout}");
}

#[test]
fn unknown_key_names_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let text = DEFAULT.replace("[offboard]\n", "[offboard]\nrate_hzz = 50.0\n");
    let path = write(dir.path(), "unknown.toml", &text);
    let (ok, _, stderr) = check(&path);
    assert!(!ok);
    let want = format!(
        "{}:{}: offboard.rate_hzz: unknown key 'rate_hzz'",
        path.display(),
        line_of(&text, "rate_hzz")
    );
    assert!(stderr.contains(&want), "wanted `{want}` in:\n{stderr}");
}

#[test]
fn wrong_type_names_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let text = DEFAULT.replace("sysid = 1\n", "sysid = \"one\"\n");
    let path = write(dir.path(), "type.toml", &text);
    let (ok, _, stderr) = check(&path);
    assert!(!ok);
    let want = format!(
        "{}:{}: link.sysid: invalid type: string \"one\"",
        path.display(),
        line_of(&text, "sysid")
    );
    assert!(stderr.contains(&want), "wanted `{want}` in:\n{stderr}");
}

#[test]
fn out_of_range_values_are_all_reported() {
    let dir = tempfile::tempdir().unwrap();
    let text = DEFAULT
        .replace("compid = 191", "compid = 1")
        .replace("command_attempts = 3", "command_attempts = 0")
        .replace(
            "address = \"udpin:127.0.0.1:14600\"",
            "address = \"udp:127.0.0.1:14600\"",
        );
    let path = write(dir.path(), "range.toml", &text);
    let (ok, _, stderr) = check(&path);
    assert!(!ok);
    let p = path.display();
    for want in [
        format!(
            "{p}:{}: link.compid: must not be 1",
            line_of(&text, "compid = 1")
        ),
        format!(
            "{p}:{}: link.command_attempts: must be at least 1",
            line_of(&text, "command_attempts")
        ),
        format!(
            "{p}:{}: vio.address: 'udp:127.0.0.1:14600': unknown scheme 'udp'",
            line_of(&text, "address = \"udp:")
        ),
    ] {
        assert!(stderr.contains(&want), "wanted `{want}` in:\n{stderr}");
    }
    assert_eq!(stderr.lines().count(), 3, "{stderr}");
}

#[test]
fn a_missing_file_says_where_it_looked() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("absent.toml");
    let (ok, _, stderr) = check(&path);
    assert!(!ok);
    assert!(stderr.contains(&path.display().to_string()), "{stderr}");
    // Without an argument it names both search paths.
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .arg("check-config")
        .current_dir(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("config.toml") && stderr.contains("/etc/aerograsp/config.toml"),
        "{stderr}"
    );
}

#[test]
fn run_refuses_a_bad_config_with_the_same_report() {
    let dir = tempfile::tempdir().unwrap();
    let text = DEFAULT.replace("compid = 191", "compid = 1");
    let path = write(dir.path(), "bad.toml", &text);
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .args(["run", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let want = format!(
        "{}:{}: link.compid: must not be 1",
        path.display(),
        line_of(&text, "compid = 1")
    );
    assert!(stderr.contains(&want), "wanted `{want}` in:\n{stderr}");
}

#[test]
fn run_with_an_unopenable_link_fails_and_leaves_no_socket() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("control.sock");
    let text = DEFAULT
        .replace(
            "address = \"udpin:0.0.0.0:14540\"",
            "address = \"serial:/nonexistent/tty:57600\"",
        )
        .replace(
            "socket_path = \"\"",
            &format!("socket_path = \"{}\"", socket.display()),
        )
        .replace("target = \"auto\"", "target = \"stderr\"");
    let path = write(dir.path(), "serial.toml", &text);
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .args(["run", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/nonexistent/tty"), "{stderr}");
    assert!(!socket.exists(), "socket file left behind");
}

/// `aerograsp check-config | head`-style use: a closed stdout ends the CLI quietly, not with a
/// panic (Rust ignores SIGPIPE unless the binary restores it).
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader); // the reader has gone before the CLI prints its "ok"
    let out = Command::new(env!("CARGO_BIN_EXE_aerograsp"))
        .arg("check-config")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml"))
        .stdout(writer)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_ne!(out.status.code(), Some(101), "{stderr}");
}
