//! `LxBus` on real ptys (through tokio-serial) in each way a host meets an LX bus:
//! - a bare single-wire UART that hears its own bytes, with `Echo::Expect`;
//! - the same wire with `Echo::Ignore` (echo still dropped when it shows up);
//! - an adapter with a tri-state buffer that hears only the servos, with `Echo::Ignore`.
//!
//! Every scenario runs on all three: the typed commands, retries ending in the typed timeout, a
//! late reply after a timeout (not taken for the next request), late replies from another servo
//! or command arriving mid-request, garbage resynced and counted, and the port vanishing.

mod common;

use std::time::{Duration, Instant};

use common::{Fault, Servo, ServoBusEmu};
use firmware_bridge::driver::{
    open_lx_port, AngleLimits, BusConfig, BusError, Echo, LxBus, ModeReading, TimeoutError,
};
use firmware_bridge::lx::{Cmd, Position};

#[derive(Debug, Clone, Copy)]
struct Wiring {
    name: &'static str,
    /// Whether the host's RX hears its own TX.
    wire_echoes: bool,
    echo: Echo,
}

const WIRINGS: [Wiring; 3] = [
    Wiring {
        name: "single wire, echo expected",
        wire_echoes: true,
        echo: Echo::Expect,
    },
    Wiring {
        name: "single wire, echo ignored",
        wire_echoes: true,
        echo: Echo::Ignore,
    },
    Wiring {
        name: "tri-state adapter, no echo",
        wire_echoes: false,
        echo: Echo::Ignore,
    },
];

type Bus = LxBus<tokio_serial::SerialStream>;

fn start(w: Wiring, timeout_ms: u64, tries: u32) -> (ServoBusEmu, Bus) {
    let emu = ServoBusEmu::start(vec![Servo::new(1, 500), Servo::new(2, 250)], w.wire_echoes);
    let port = open_lx_port(&emu.slave_path).expect("tokio-serial opens the pty slave");
    let cfg = BusConfig {
        timeout: Duration::from_millis(timeout_ms),
        tries,
        echo: w.echo,
    };
    (emu, LxBus::new(port, cfg))
}

fn rebus(bus: Bus, timeout_ms: u64, tries: u32) -> Bus {
    let echo = bus.config().echo;
    let cfg = BusConfig {
        timeout: Duration::from_millis(timeout_ms),
        tries,
        echo,
    };
    LxBus::new(bus.into_inner(), cfg)
}

#[tokio::test]
async fn typed_commands_work_on_every_wiring() {
    for w in WIRINGS {
        let (emu, mut bus) = start(w, 300, 3);
        let n = w.name;
        bus.move_to(1, Position::from_units(640).unwrap(), 200)
            .await
            .unwrap();
        assert_eq!(bus.read_position(1).await.unwrap(), 640, "{n}");
        bus.stop(1).await.unwrap();

        bus.set_motor_speed(2, -500).await.unwrap();
        let mode = bus.read_mode(2).await.unwrap();
        assert_eq!(
            mode,
            ModeReading {
                motor: true,
                speed: -500
            },
            "{n}"
        );
        bus.set_servo_mode(2).await.unwrap();
        assert!(!bus.read_mode(2).await.unwrap().motor, "{n}");
        // A servo that is not strict about OR_MOTOR_MODE_READ's unused byte is still read.
        emu.with_servo(2, |s| s.mode_unused_byte = 0x5A);
        assert!(!bus.read_mode(2).await.unwrap().motor, "{n}");

        bus.adjust_offset(1, -10).await.unwrap();
        assert_eq!(bus.read_offset(1).await.unwrap(), -10, "{n}");
        bus.save_offset(1).await.unwrap();
        // With the echo ignored a write returns once sent; a read after it means the servo
        // has handled it (it serves frames in order).
        bus.read_temp(2).await.unwrap();
        assert_eq!(emu.servo(1).unwrap().saved_offset_units, Some(-10), "{n}");

        emu.with_servo(1, |s| (s.limit_min_units, s.limit_max_units) = (100, 900));
        assert_eq!(
            bus.read_limits(1).await.unwrap(),
            AngleLimits {
                min_units: 100,
                max_units: 900
            },
            "{n}"
        );
        bus.set_loaded(1, true).await.unwrap();
        assert!(bus.read_load(1).await.unwrap(), "{n}");
        assert_eq!(bus.read_id_broadcast().await.ok(), Some(1), "{n}");

        // Out of range: refused with the servo named, and nothing goes on the wire.
        let before = emu.received().len();
        let e = bus.set_motor_speed(1, 1500).await.unwrap_err();
        assert!(matches!(e, BusError::Command { id: 1, .. }), "{n}: {e:?}");
        assert_eq!(
            e.to_string(),
            "servo 1: motor speed 1500 is outside -1000..=1000"
        );
        assert!(bus.adjust_offset(1, 126).await.is_err(), "{n}");
        assert_eq!(emu.received().len(), before, "{n}");

        let s = bus.stats();
        assert_eq!((s.retries, s.timeouts, s.decoder.errors), (0, 0, 0), "{n}");
        let s1 = bus.servo_stats(1);
        assert_eq!(s1.retries, 0, "{n}");
        // Reads of servo 1: position, offset, limits, load.
        assert_eq!(s1.replies, 4, "{n}");
        assert!(s1.requests > s1.replies, "{n}");
    }
}

#[tokio::test]
async fn a_silent_servo_is_retried_then_a_typed_timeout() {
    for w in WIRINGS {
        let (emu, mut bus) = start(w, 15, 3);
        let n = w.name;
        let t0 = Instant::now();
        let e = bus.read_position(9).await.unwrap_err();
        assert!(
            matches!(
                e,
                BusError::Timeout(TimeoutError::NoReply {
                    id: 9,
                    cmd: Cmd::PosRead,
                    tries: 3,
                    ..
                })
            ),
            "{n}: {e:?}"
        );
        assert_eq!(e.silent_servo(), Some(9));
        assert!(!e.is_link_lost());
        assert!(t0.elapsed() >= Duration::from_millis(45), "{n}");
        let asked = emu.received().iter().filter(|f| f[2] == 9).count();
        assert_eq!(asked, 3, "{n}: every try went on the wire");
        let s9 = bus.servo_stats(9);
        assert_eq!(
            (s9.requests, s9.replies, s9.timeouts, s9.retries),
            (1, 0, 3, 2),
            "{n}"
        );
        // The other servos are untouched, and the bus still works.
        assert_eq!(bus.servo_stats(1), Default::default(), "{n}");
        assert_eq!(bus.read_position(1).await.unwrap(), 500, "{n}");
        let ids: Vec<u8> = bus.all_servo_stats().iter().map(|(id, _)| *id).collect();
        assert_eq!(ids, vec![1, 9], "{n}");
    }
}

#[tokio::test]
async fn a_late_reply_after_a_timeout_is_not_taken_for_the_next_request() {
    for w in WIRINGS {
        let (emu, mut bus) = start(w, 30, 1);
        let n = w.name;
        emu.push_fault(Fault::Late(Duration::from_millis(80)));
        let e = bus.read_position(1).await.unwrap_err();
        assert_eq!(e.silent_servo(), Some(1), "{n}: {e:?}");
        // The reply (position 500) lands in the OS buffer; then the servo moves.
        tokio::time::sleep(Duration::from_millis(150)).await;
        emu.with_servo(1, |s| s.pos_units = 123);
        // Same servo, same command: only the drain before sending can tell the late reply
        // from the answer.
        assert_eq!(bus.read_position(1).await.unwrap(), 123, "{n}");
        assert_eq!(bus.stats().drained_bytes, 8, "{n}: the 8-byte POS reply");
    }
}

#[tokio::test]
async fn late_replies_from_another_servo_or_command_mid_request_are_dropped() {
    for w in WIRINGS {
        let n = w.name;
        // (late request, then the request it lands in the middle of).
        let (emu, bus) = start(w, 20, 1);
        let mut bus = Some(bus);
        for (late_id, late_cmd, id, cmd) in [(2u8, 28u8, 1u8, 28u8), (1, 26, 1, 27)] {
            let mut b = rebus(bus.take().unwrap(), 20, 1);
            emu.push_fault(Fault::Late(Duration::from_millis(150)));
            let e = match late_cmd {
                28 => b.read_position(late_id).await.unwrap_err(),
                _ => b.read_temp(late_id).await.unwrap_err(),
            };
            assert!(matches!(e, BusError::Timeout(_)), "{n}: {e:?}");
            // The next request's own reply comes after the late one, which therefore arrives
            // while this request waits.
            let mut b = rebus(b, 800, 1);
            emu.push_fault(Fault::Late(Duration::from_millis(300)));
            match cmd {
                28 => assert_eq!(b.read_position(id).await.unwrap(), 500, "{n}"),
                _ => assert_eq!(b.read_vin(id).await.unwrap(), 7400, "{n}"),
            }
            let s = b.stats();
            assert_eq!((s.stale_frames, s.drained_bytes), (1, 0), "{n} {late_cmd}");
            bus = Some(b);
        }
    }
}

#[tokio::test]
async fn garbage_is_resynced_and_counted_for_the_servo_it_names() {
    for w in WIRINGS {
        let n = w.name;
        let (emu, mut bus) = start(w, 300, 3);
        // Noise, then a false header naming servo 2 whose length swallows the real reply's
        // start: the decoder must resync onto servo 1's reply within the same try.
        let garbage = vec![0x00, 0x13, 0x55, 0x55, 0x02, 0x05, 0x00, 0x13];
        emu.push_fault(Fault::GarbageFirst(garbage.clone()));
        assert_eq!(bus.read_position(1).await.unwrap(), 500, "{n}");
        let s = bus.stats();
        assert_eq!((s.decoder.errors, s.retries), (1, 0), "{n}");
        assert_eq!(s.decoder.skipped_bytes, garbage.len() as u64, "{n}");
        assert_eq!(bus.servo_stats(2).checksum_errors, 1, "{n}");
        assert_eq!(bus.servo_stats(1).checksum_errors, 0, "{n}");

        // A frame with id 0xFF names no servo: counted for the one asked.
        emu.push_fault(Fault::GarbageFirst(vec![0x55, 0x55, 0xFF, 0x03]));
        assert_eq!(bus.read_vin(1).await.unwrap(), 7400, "{n}");
        assert_eq!(bus.servo_stats(1).checksum_errors, 1, "{n}");

        // A corrupted reply: counted for its servo, dropped, and the retry answers.
        emu.push_fault(Fault::FlipChecksum);
        assert_eq!(bus.read_temp(2).await.unwrap(), 31, "{n}");
        let s2 = bus.servo_stats(2);
        assert_eq!((s2.checksum_errors, s2.retries), (2, 1), "{n}");
        let e = bus.last_decode_error().unwrap().to_string();
        assert!(e.contains("servo 2 (TEMP_READ)"), "{n}: {e}");
    }
}

#[tokio::test]
async fn a_garbled_echo_is_counted_as_an_echo_mismatch() {
    let w = WIRINGS[0];
    let (emu, mut bus) = start(w, 100, 3);
    emu.push_fault(Fault::CorruptEcho);
    assert_eq!(bus.read_position(1).await.unwrap(), 500);
    let s1 = bus.servo_stats(1);
    // The corrupt echo is ours, not the servo's: an echo mismatch, not a checksum error; the
    // reply after it is not trusted, and the retry succeeds.
    assert_eq!(
        (s1.echo_mismatches, s1.checksum_errors, s1.retries),
        (1, 0, 1)
    );
}

#[tokio::test]
async fn a_port_that_vanishes_mid_request_is_an_error_not_a_panic() {
    for w in WIRINGS {
        let n = w.name;
        let (emu, mut bus) = start(w, 200, 3);
        assert_eq!(bus.read_position(1).await.unwrap(), 500, "{n}");
        emu.push_fault(Fault::Unplug);
        let t0 = Instant::now();
        let e = bus.read_position(1).await.unwrap_err();
        assert!(e.is_link_lost(), "{n}: {e:?}");
        // Seen at once, not after every try's timeout.
        assert!(t0.elapsed() < Duration::from_millis(200), "{n}");
        assert!(emu.state.lock().unwrap().unplugged, "{n}");
        // Later requests, writes included, fail the same way.
        let e = bus.move_to(1, Position::CENTRE, 0).await.unwrap_err();
        assert!(e.is_link_lost(), "{n}: {e:?}");
        let e = bus.read_vin(2).await.unwrap_err();
        assert!(e.is_link_lost(), "{n}: {e:?}");
    }
}
