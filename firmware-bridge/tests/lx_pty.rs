//! The LX driver against a servo-bus emulator on a real pty (opened through tokio-serial, as
//! the daemon opens the real bus): positions read back, a missing servo times out with the
//! clear error, corrupted replies are resynced, echo on and off.

mod common;

use std::time::Duration;

use common::{Fault, Servo, ServoBusEmu};
use firmware_bridge::driver::{open_lx_port, BusConfig, BusError, Echo, LxBus, TimeoutError};
use firmware_bridge::lx::{Position, Request};

/// Generous per-try timeout for tests that must succeed on a loaded machine; the timeout test
/// uses the production-like 10 ms.
const RELAXED: BusConfig = BusConfig {
    timeout: Duration::from_millis(300),
    tries: 3,
    echo: Echo::Expect,
};

fn arm_servos() -> Vec<Servo> {
    vec![Servo::new(1, 500), Servo::new(2, 250), Servo::new(3, -5)]
}

fn bus(emu: &ServoBusEmu, cfg: BusConfig) -> LxBus<tokio_serial::SerialStream> {
    let port = open_lx_port(&emu.slave_path).expect("tokio-serial opens the pty slave");
    LxBus::new(port, cfg)
}

#[tokio::test]
async fn positions_read_back_after_moves() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(&emu, RELAXED);
    assert_eq!(bus.read_position(3).await.unwrap(), -5);
    for (id, units) in [(1u8, 100u16), (2, 900), (3, 0)] {
        bus.move_to(id, Position::from_units(units).unwrap(), 500)
            .await
            .unwrap();
    }
    for (id, units) in [(1u8, 100i16), (2, 900), (3, 0)] {
        assert_eq!(bus.read_position(id).await.unwrap(), units, "servo {id}");
    }
    assert_eq!(bus.read_vin(2).await.unwrap(), 7400);
    assert_eq!(bus.read_temp(1).await.unwrap(), 31);
    // The emulator saw exactly the reference bytes for servo 1's move: 100 units in 500 ms.
    let moves: Vec<Vec<u8>> = emu
        .received()
        .into_iter()
        .filter(|f| f[4] == 1 && f[2] == 1)
        .collect();
    assert_eq!(
        moves,
        vec![vec![
            0x55, 0x55, 0x01, 0x07, 0x01, 0x64, 0x00, 0xF4, 0x01, 0x9D
        ]]
    );
    let s = bus.stats();
    // Every request's echo was seen and dropped, and none was mistaken for a reply.
    assert_eq!(s.echoes, s.requests);
    assert_eq!(s.retries, 0);
}

#[tokio::test]
async fn missing_servo_times_out_with_the_clear_error() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(&emu, BusConfig::default());
    let err = bus.read_position(9).await.unwrap_err();
    assert!(matches!(
        err,
        BusError::Timeout(TimeoutError::NoReply {
            id: 9,
            tries: 3,
            ..
        })
    ));
    assert_eq!(
        err.to_string(),
        "servo 9: no reply to POS_READ after 3 tries (timeout 10 ms)"
    );
    // The tries really went on the wire.
    let asked = emu.received().iter().filter(|f| f[2] == 9).count();
    assert_eq!(asked, 3);
}

#[tokio::test]
async fn garbage_before_a_reply_is_resynced_within_the_try() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(&emu, RELAXED);
    // A false header whose length swallows the real reply's start, then line noise.
    emu.push_fault(Fault::GarbageFirst(vec![
        0x55, 0x55, 0x02, 0x05, 0x00, 0x13,
    ]));
    assert_eq!(bus.read_position(2).await.unwrap(), 250);
    let s = bus.stats();
    assert!(s.decoder.errors >= 1, "{s:?}");
    assert_eq!(s.retries, 0);
    let e = bus
        .last_decode_error()
        .expect("the garbage was reported")
        .to_string();
    assert!(
        e.starts_with("lx: frame from servo 2 (command 0) at stream byte 6"),
        "{e}"
    );
}

#[tokio::test]
async fn a_corrupted_reply_is_dropped_and_the_retry_succeeds() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(&emu, RELAXED);
    emu.push_fault(Fault::FlipChecksum);
    assert_eq!(bus.read_vin(1).await.unwrap(), 7400);
    let s = bus.stats();
    assert_eq!(s.decoder.errors, 1, "{s:?}");
    assert_eq!(s.retries, 1);
    assert_eq!(
        bus.last_decode_error().unwrap().to_string(),
        "lx: frame from servo 1 (VIN_READ) at stream byte 6 has checksum 0xDB, expected 0xDA; resyncing"
    );
}

#[tokio::test]
async fn a_dropped_reply_is_retried() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(
        &emu,
        BusConfig {
            timeout: Duration::from_millis(50),
            ..RELAXED
        },
    );
    emu.push_fault(Fault::Silence);
    assert_eq!(bus.read_position(1).await.unwrap(), 500);
    assert_eq!(bus.stats().retries, 1);
}

#[tokio::test]
async fn scan_and_set_id() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(
        &emu,
        BusConfig {
            timeout: Duration::from_millis(50),
            tries: 2,
            echo: Echo::Expect,
        },
    );
    assert_eq!(bus.scan(1..=6).await.unwrap(), vec![1, 2, 3]);
    let mut relaxed = LxBus::new(bus.into_inner(), RELAXED);
    relaxed.set_id(3, 7).await.unwrap();
    assert_eq!(relaxed.read_position(7).await.unwrap(), -5);
    let err = relaxed.set_id(0xFE, 1).await.unwrap_err().to_string();
    assert!(
        err.contains("broadcast would renumber every servo"),
        "{err}"
    );
}

#[tokio::test]
async fn echo_free_adapter_with_echo_ignore() {
    let emu = ServoBusEmu::start(arm_servos(), false);
    let mut bus = bus(
        &emu,
        BusConfig {
            echo: Echo::Ignore,
            ..RELAXED
        },
    );
    bus.move_to(2, Position::CENTRE, 0).await.unwrap();
    assert_eq!(bus.read_position(2).await.unwrap(), 500);
    assert_eq!(bus.stats().echoes, 0);
}

#[tokio::test]
async fn echo_ignore_still_discards_an_echo() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(
        &emu,
        BusConfig {
            echo: Echo::Ignore,
            ..RELAXED
        },
    );
    assert_eq!(bus.read_position(1).await.unwrap(), 500);
    assert_eq!(bus.stats().echoes, 1);
}

#[tokio::test]
async fn expecting_an_echo_on_a_silent_wire_is_a_clear_error() {
    let emu = ServoBusEmu::start(arm_servos(), false);
    let mut bus = bus(
        &emu,
        BusConfig {
            timeout: Duration::from_millis(10),
            tries: 2,
            echo: Echo::Expect,
        },
    );
    let err = bus
        .request(1, Request::LoadOrUnloadWrite { loaded: true })
        .await
        .unwrap_err();
    assert!(
        err.to_string()
            .starts_with("servo 1: no echo of LOAD_OR_UNLOAD_WRITE after 2 tries (timeout 10 ms)"),
        "{err}"
    );
}

#[tokio::test]
async fn a_stray_reply_from_another_servo_is_not_taken() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(&emu, RELAXED);
    // A well-formed POS_READ reply from servo 3 (say, late from an earlier timed-out request)
    // arrives between our echo and servo 2's reply.
    emu.push_fault(Fault::GarbageFirst(common::lx_frame(
        3,
        28,
        &777i16.to_le_bytes(),
    )));
    assert_eq!(bus.read_position(2).await.unwrap(), 250);
    let s = bus.stats();
    assert_eq!((s.stale_frames, s.retries, s.decoder.errors), (1, 0, 0));
}

#[tokio::test]
async fn a_garbled_echo_means_the_reply_is_not_trusted_and_the_request_is_retried() {
    let emu = ServoBusEmu::start(arm_servos(), true);
    let mut bus = bus(
        &emu,
        BusConfig {
            timeout: Duration::from_millis(100),
            ..RELAXED
        },
    );
    emu.push_fault(Fault::CorruptEcho);
    assert_eq!(bus.read_position(1).await.unwrap(), 500);
    let s = bus.stats();
    // First try: the echo failed its checksum, so the reply that followed was dropped as stale.
    assert_eq!(
        (s.retries, s.stale_frames, s.decoder.errors),
        (1, 1, 1),
        "{s:?}"
    );
}
