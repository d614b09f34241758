//! The GY-53 reader against an emulated module on a real pty at 9600 8N1 (opened through
//! tokio-serial): a continuous stream with corruption in it, mode commands, query mode, and a
//! silent sensor reported as stale.

mod common;

use std::time::Duration;

use common::{gy53_frame, Gy53Emu, Gy53State};
use firmware_bridge::driver::{open_gy53_port, Gy53Config, Gy53Error, Gy53Reader, GY53_BAUD};
use firmware_bridge::gy53::{Command, RangeMode};

fn reader(emu: &Gy53Emu, stale_ms: u64) -> Gy53Reader<tokio_serial::SerialStream> {
    let port = open_gy53_port(&emu.slave_path, GY53_BAUD).expect("tokio-serial opens the pty");
    Gy53Reader::new(
        port,
        Gy53Config {
            stale_after: Duration::from_millis(stale_ms),
        },
    )
}

#[tokio::test]
async fn corrupted_stream_yields_every_good_frame_in_order() {
    let mut script = Vec::new();
    script.extend_from_slice(&[0x00, 0x5A, 0x13]); // line noise
    let mut expected = Vec::new();
    for i in 0..20u16 {
        let d = 100 + i * 37;
        let mut f = gy53_frame(d, 2);
        if i % 5 == 3 {
            f[7] ^= 0x10; // a bad sum: this frame must be dropped
        } else {
            expected.push(d);
        }
        script.extend_from_slice(&f);
        if i == 7 {
            script.extend_from_slice(&[0x5A, 0x5A, 0x99]); // a header with a bad type
        }
    }
    let emu = Gy53Emu::start(Gy53State {
        script: script.into(),
        chunk: 5, // frames straddle writes
        period_ms: 1,
        ..Gy53State::default()
    });
    let mut r = reader(&emu, 2000);
    let mut got = Vec::new();
    for _ in 0..expected.len() {
        let m = r.next().await.unwrap();
        assert_eq!(m.mode(), Some(RangeMode::HighPrecision));
        got.push(m.distance_mm);
    }
    assert_eq!(got, expected);
    let s = r.stats();
    assert_eq!(s.decoder.errors, 5, "{s:?}"); // 4 bad sums + 1 bad type
    assert_eq!(s.measurements, expected.len() as u64);
}

#[tokio::test]
async fn garbage_between_frames_is_resynced_and_every_byte_counted() {
    // Line noise with no header byte, a false header with a bad type, more noise: the reader
    // must give the three good frames and account for exactly the 14 bytes it threw away.
    let mut script = vec![0x00, 0x13, 0xFF, 0x42];
    script.extend_from_slice(&gy53_frame(100, 1));
    script.extend_from_slice(&[0x5A, 0x5A, 0x16]);
    script.extend_from_slice(&gy53_frame(200, 1));
    script.extend_from_slice(&[0x01, 0x02, 0x03, 0xA5, 0x5B, 0x00, 0x99]);
    script.extend_from_slice(&gy53_frame(300, 1));
    let emu = Gy53Emu::start(Gy53State {
        script: script.into(),
        chunk: 3,
        period_ms: 1,
        ..Gy53State::default()
    });
    let mut r = reader(&emu, 2000);
    for want in [100, 200, 300] {
        assert_eq!(r.next().await.unwrap().distance_mm, want);
    }
    let s = r.stats();
    assert_eq!(
        (s.measurements, s.decoder.errors, s.decoder.skipped_bytes),
        (3, 1, 14),
        "{s:?}"
    );
    assert!(r
        .last_decode_error()
        .unwrap()
        .to_string()
        .contains("data type 0x16"));
}

#[tokio::test]
async fn mode_command_changes_the_mode_byte_and_query_mode_answers_queries() {
    let emu = Gy53Emu::start(Gy53State {
        mode: 2,
        distance_mm: 640,
        continuous: true,
        period_ms: 5,
        ..Gy53State::default()
    });
    let mut r = reader(&emu, 2000);
    assert_eq!(r.next().await.unwrap().distance_mm, 640);
    r.send(Command::SetMode(RangeMode::Fast)).await.unwrap();
    let mut switched = false;
    for _ in 0..200 {
        if r.next().await.unwrap().mode() == Some(RangeMode::Fast) {
            switched = true;
            break;
        }
    }
    assert!(switched, "the module never reported fast mode");
    assert!(emu
        .state
        .lock()
        .unwrap()
        .commands
        .contains(&[0xA5, 0x51, 0xF6]));

    r.send(Command::Query).await.unwrap();
    // Drain what was streamed before the switch; then the module is silent until asked.
    let mut r = Gy53Reader::new(
        r.into_inner(),
        Gy53Config {
            stale_after: Duration::from_millis(150),
        },
    );
    while r.next().await.is_ok() {}
    emu.state.lock().unwrap().distance_mm = 1077;
    r.send(Command::Query).await.unwrap();
    let m = r.next().await.unwrap();
    assert_eq!((m.distance_mm, m.mode()), (1077, Some(RangeMode::Fast)));
}

#[tokio::test]
async fn a_silent_sensor_is_stale() {
    let emu = Gy53Emu::start(Gy53State {
        period_ms: 5,
        ..Gy53State::default()
    });
    let mut r = reader(&emu, 100);
    let err = r.next().await.unwrap_err();
    assert!(matches!(err, Gy53Error::Stale { waited_ms: 100 }));
    assert_eq!(err.to_string(), "gy53: no distance frame for 100 ms");
}
