//! The link over its stream transports, on real loopback sockets (OS-assigned ports) and real
//! ptys (the link opens the slave as `serial:/dev/pts/N:921600`, the test plays the autopilot on
//! the master):
//! - both directions: the autopilot's heartbeat connects the link, and the link's heartbeat
//!   (compid 191) reaches the autopilot (TCP against a rust-mavlink tcpin peer, and a pty);
//! - faults: garbage bytes, a bad-CRC frame and an unknown-id frame between good ones are
//!   skipped and counted while the good frames still arrive, and a frame written byte by byte
//!   still parses (TCP and pty);
//! - lifecycle: `tcpin:` starts without a client, serves one client at a time and the next after
//!   the first leaves (its cut-off frame counted as truncated); `tcpout:` reconnects after the
//!   autopilot closes and reopens its listener; a refused `tcpout:` or a missing serial device is
//!   a start-up error naming the address.
//!
//! The test side builds frames with rust-mavlink's serializer and reads the link's frames with
//! rust-mavlink's own decoder, so neither side of a check is the link's scanner.

use std::io::Write;
use std::time::Duration;

mod common;
use common::stats_until;
use common::wire::{bad_crc, unknown_id_frame, v2, NOISE};

use aerograsp::config::{LinkConfig, OffboardConfig};
use aerograsp::link::{Link, LinkError, LinkStats};
use mavlink::dialects::common::*;
use mavlink::{AsyncMavConnection, MavHeader, MavlinkVersion};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;

fn cfg(address: String) -> LinkConfig {
    LinkConfig {
        link_timeout_s: 2.0,
        heartbeat_timeout_s: 3.5,
        timesync_hz: 10.0,
        ..common::link_cfg(&address)
    }
}

fn off() -> OffboardConfig {
    common::offboard_cfg()
}

fn heartbeat() -> MavMessage {
    common::px4_heartbeat(0x0006_0000)
}

const AP: MavHeader = MavHeader {
    system_id: 1,
    component_id: 1,
    sequence: 0,
};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcp_both_directions() {
    // rust-mavlink's tcpin needs a port number: take a free one from the OS, then release it.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let server = tokio::spawn(async move {
        mavlink::connect_async::<MavMessage>(&format!("tcpin:127.0.0.1:{port}")).await
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (_stop, rx) = watch::channel(false);
    let link = Link::start(
        &cfg(format!("tcpout:127.0.0.1:{port}")),
        aerograsp::guidance::offboard_setup(&off()),
        rx,
    )
    .await
    .expect("tcpout link");
    let ap = server.await.unwrap().expect("tcpin accepted the link");
    ap.send(&AP, &heartbeat()).await.unwrap();
    link.wait_connected(Duration::from_secs(3))
        .await
        .expect("heartbeat over TCP");
    let got = tokio::time::timeout(Duration::from_secs(3), async {
        loop {
            if let Ok((h, MavMessage::HEARTBEAT(hb))) = ap.recv().await {
                if h.component_id == 191 {
                    return hb;
                }
            }
        }
    })
    .await
    .expect("our heartbeat over TCP");
    assert_eq!(got.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
    let mut t = link.telemetry();
    let t = t.wait_for(|t| t.mode.is_some()).await.unwrap().clone();
    assert_eq!(t.mode, Some(aerograsp::link::Px4Mode::Offboard));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serial_pty_both_directions() {
    let (mut master, slave_fd, slave_path) = common::pty::open_raw();
    let (_stop, rx) = watch::channel(false);
    let link = Link::start(
        &cfg(format!("serial:{slave_path}:921600")),
        aerograsp::guidance::offboard_setup(&off()),
        rx,
    )
    .await
    .expect("serial link");
    let reader = master.try_clone().unwrap();
    let (tx, mut heard) = tokio::sync::mpsc::unbounded_channel();
    std::thread::spawn(move || {
        let mut r = mavlink::MavlinkReader::new(reader);
        while let Ok((h, m)) = r.read_message::<MavMessage>(MavlinkVersion::V2) {
            if h.component_id == 191 && matches!(m, MavMessage::HEARTBEAT(_)) {
                let _ = tx.send(());
            }
        }
    });
    let mut connected = false;
    for _ in 0..30 {
        let mut frame = Vec::new();
        mavlink::write_v2_msg(&mut frame, AP, &heartbeat()).unwrap();
        master.write_all(&frame).unwrap();
        if link
            .wait_connected(Duration::from_millis(100))
            .await
            .is_ok()
        {
            connected = true;
            break;
        }
    }
    assert!(connected, "the link heard the autopilot over the pty");
    tokio::time::timeout(Duration::from_secs(3), heard.recv())
        .await
        .expect("our heartbeat over the pty")
        .unwrap();
    drop(link);
    unsafe { libc::close(slave_fd) };
}

// ---- helpers for the fault and lifecycle tests ----

fn position(z: f32) -> MavMessage {
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: 1500,
        x: 1.0,
        y: 2.0,
        z,
        vx: 0.1,
        vy: 0.0,
        vz: 0.0,
    })
}

/// The fault sequence both stream tests send after the link is connected: garbage, a bad CRC
/// and an unknown id between good frames. Returns the bytes and how many of them are skipped.
fn faulty_stream() -> (Vec<u8>, u64) {
    let bad = bad_crc(&heartbeat());
    let unknown = unknown_id_frame();
    let mut bytes = Vec::new();
    for part in [
        &v2(10, &heartbeat())[..],
        NOISE,
        &bad,
        &v2(11, &heartbeat()),
        &unknown,
        NOISE,
        &v2(12, &heartbeat()),
    ] {
        bytes.extend_from_slice(part);
    }
    let skipped = 2 * NOISE.len() + bad.len() + unknown.len();
    (bytes, skipped as u64)
}

/// Waits until the telemetry holds a position with this `z` (the frame that carries it got
/// through), for at most 5 s.
async fn position_seen(link: &Link, z: f64) -> bool {
    let mut t = link.telemetry();
    tokio::time::timeout(
        Duration::from_secs(5),
        t.wait_for(|t| t.p_ned_m.map(|p| p.z) == Some(z)),
    )
    .await
    .is_ok_and(|r| r.is_ok())
}

/// Reads `stream` until the bytes so far hold a HEARTBEAT from the link (compid 191), decoded
/// by rust-mavlink's reader; false if none comes `within`.
async fn tcp_hears_link(stream: &mut TcpStream, within: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + within;
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    loop {
        let mut reader = mavlink::MavlinkReader::new(&got[..]);
        while let Ok((h, m)) = reader.read_message::<MavMessage>(MavlinkVersion::V2) {
            if h.component_id == 191 && matches!(m, MavMessage::HEARTBEAT(_)) {
                return true;
            }
        }
        match tokio::time::timeout_at(deadline, stream.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => got.extend_from_slice(&buf[..n]),
            _ => return false,
        }
    }
}

/// Writes `bytes` one at a time, each its own write, with a pause so that the reader sees them
/// as separate reads.
async fn tcp_write_bytewise(stream: &mut TcpStream, bytes: &[u8]) {
    for b in bytes {
        stream.write_all(std::slice::from_ref(b)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

async fn start(address: String) -> (Link, watch::Sender<bool>) {
    let (stop, rx) = watch::channel(false);
    let link = tokio::time::timeout(
        Duration::from_secs(2),
        Link::start(
            &cfg(address.clone()),
            aerograsp::guidance::offboard_setup(&off()),
            rx,
        ),
    )
    .await
    .unwrap_or_else(|_| panic!("Link::start({address}) blocked"))
    .unwrap_or_else(|e| panic!("Link::start({address}): {e}"));
    (link, stop)
}

/// A raw pty pair: the master as a file, the slave's path and fd (kept open until the end, so
/// the slave stays configured raw).
struct Pty {
    master: std::fs::File,
    slave_fd: libc::c_int,
    slave_path: String,
}

impl Pty {
    fn open() -> Pty {
        let (master, slave_fd, slave_path) = common::pty::open_raw();
        Pty {
            master,
            slave_fd,
            slave_path,
        }
    }

    /// Drains the master on a thread (so the link's writes never block) and reports each
    /// heartbeat from the link.
    fn listen(&self) -> tokio::sync::mpsc::UnboundedReceiver<()> {
        let reader = self.master.try_clone().unwrap();
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        std::thread::spawn(move || {
            let mut r = mavlink::MavlinkReader::new(reader);
            loop {
                match r.read_message::<MavMessage>(MavlinkVersion::V2) {
                    Ok((h, MavMessage::HEARTBEAT(_))) if h.component_id == 191 => {
                        let _ = tx.send(());
                    }
                    Ok(_) => {}
                    Err(mavlink::error::MessageReadError::Io(_)) => return,
                    Err(_) => {}
                }
            }
        });
        rx
    }

    /// Sends heartbeats until the link reports the autopilot connected, then waits until the
    /// link has read every one of them (so counts taken next are a clean baseline).
    async fn connect(&mut self, link: &Link) {
        for sent in 1..=30u64 {
            self.master.write_all(&v2(0, &heartbeat())).unwrap();
            if link
                .wait_connected(Duration::from_millis(100))
                .await
                .is_ok()
            {
                stats_until(link, |s| s.frames_received >= sent).await;
                return;
            }
        }
        panic!("the link never heard the autopilot over the pty");
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        unsafe { libc::close(self.slave_fd) };
    }
}

// ---- fault tests ----

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcp_skips_and_counts_garbage_bad_crc_and_unknown_ids() {
    let (link, _stop) = start("tcpin:127.0.0.1:0".into()).await;
    let to = link.local_addr().expect("tcpin reports its bound address");
    let mut ap = TcpStream::connect(to).await.unwrap();
    ap.set_nodelay(true).unwrap();
    ap.write_all(&v2(0, &heartbeat())).await.unwrap();
    link.wait_connected(Duration::from_secs(5))
        .await
        .expect("heartbeat over tcpin");
    let clean = link.stats();
    assert_eq!((clean.malformed, clean.skipped_bytes), (0, 0), "{clean:?}");

    let (bytes, skipped) = faulty_stream();
    ap.write_all(&bytes).await.unwrap();
    // The last good frame, split into single-byte writes.
    tcp_write_bytewise(&mut ap, &v2(13, &position(-3.0))).await;
    assert!(
        position_seen(&link, -3.0).await,
        "a frame written byte by byte parses"
    );
    faults_counted_exactly(&link, &clean, skipped).await;
    assert!(
        tcp_hears_link(&mut ap, Duration::from_secs(3)).await,
        "the link still sends to the autopilot"
    );
}

/// After [`faulty_stream`] and one good frame: exactly its faults counted, its 4 good frames in.
async fn faults_counted_exactly(link: &Link, clean: &LinkStats, skipped: u64) {
    let s = stats_until(link, |s| {
        s.frames_received >= clean.frames_received + 4 && s.skipped_bytes >= skipped
    })
    .await;
    assert_eq!(s.bad_crc, 1, "{s:?}");
    assert_eq!(s.unknown_id, 1, "{s:?}");
    assert_eq!(s.skipped_bytes, skipped, "{s:?}");
    assert_eq!(s.malformed, 2, "{s:?}");
    assert_eq!(s.truncated, 0, "{s:?}");
    assert_eq!(s.frames_received, clean.frames_received + 4, "{s:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pty_skips_and_counts_garbage_bad_crc_and_unknown_ids() {
    let mut pty = Pty::open();
    let (link, _stop) = start(format!("serial:{}:921600", pty.slave_path)).await;
    let mut heard = pty.listen();
    pty.connect(&link).await;
    let clean = link.stats();
    assert_eq!((clean.malformed, clean.skipped_bytes), (0, 0), "{clean:?}");

    let (bytes, skipped) = faulty_stream();
    pty.master.write_all(&bytes).unwrap();
    for b in v2(13, &position(-4.0)) {
        pty.master.write_all(&[b]).unwrap();
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    assert!(
        position_seen(&link, -4.0).await,
        "a frame written byte by byte parses"
    );
    faults_counted_exactly(&link, &clean, skipped).await;
    tokio::time::timeout(Duration::from_secs(3), heard.recv())
        .await
        .expect("our heartbeat over the pty")
        .unwrap();
}

// ---- lifecycle tests ----

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stray_frame_start_does_not_hold_the_frames_behind_it() {
    let (link, _stop) = start("tcpin:127.0.0.1:0".into()).await;
    let to = link.local_addr().expect("tcpin reports its bound address");
    let mut ap = TcpStream::connect(to).await.unwrap();
    ap.write_all(&v2(0, &heartbeat())).await.unwrap();
    link.wait_connected(Duration::from_secs(5))
        .await
        .expect("heartbeat over tcpin");
    // A MAVLink 2 header promising a 255-byte payload, then one good frame, then the peer
    // pauses: without a stall rule the good frame would wait for ~250 more bytes.
    let mut bytes = vec![0xFD, 0xFF, 0x00, 0x00, 0x00, 0x01, 0x01, 0x21, 0x00, 0x00];
    bytes.extend_from_slice(&v2(1, &position(-7.0)));
    ap.write_all(&bytes).await.unwrap();
    assert!(
        position_seen(&link, -7.0).await,
        "the frame behind the stray start arrives while the stream is quiet"
    );
    let s = link.stats();
    assert_eq!(s.truncated, 1, "the stray start is counted: {s:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcpin_serves_one_client_at_a_time_and_then_the_next() {
    // `start` fails the test if it blocks: no client exists yet.
    let (link, _stop) = start("tcpin:127.0.0.1:0".into()).await;
    let to = link.local_addr().expect("tcpin reports its bound address");
    assert_ne!(to.port(), 0);
    assert!(link.stats().frames_sent == 0);

    let mut first = TcpStream::connect(to).await.unwrap();
    first.write_all(&v2(0, &heartbeat())).await.unwrap();
    link.wait_connected(Duration::from_secs(5))
        .await
        .expect("first client heard");
    assert!(tcp_hears_link(&mut first, Duration::from_secs(3)).await);

    // A second client waits in the backlog while the first is served.
    let mut second = TcpStream::connect(to).await.unwrap();
    assert!(
        !tcp_hears_link(&mut second, Duration::from_millis(600)).await,
        "the second client is not served while the first is connected"
    );

    // The first leaves in the middle of a frame: that candidate is dropped and counted.
    let hb = v2(1, &heartbeat());
    first.write_all(&hb[..hb.len() / 2]).await.unwrap();
    drop(first);
    let s = stats_until(&link, |s| s.truncated == 1).await;
    assert_eq!(s.truncated, 1, "{s:?}");

    heard_and_answered(&link, &mut second, 0, -5.0).await;
}

/// The peer on `tcp` sends a position with `z`: the link must hear it and keep sending back.
async fn heard_and_answered(link: &Link, tcp: &mut TcpStream, seq: u8, z: f32) {
    tcp.write_all(&v2(seq, &position(z))).await.unwrap();
    assert!(
        position_seen(link, z as f64).await,
        "the peer is heard (z {z})"
    );
    assert!(
        tcp_hears_link(tcp, Duration::from_secs(3)).await,
        "the peer is answered"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcpout_reconnects_after_the_autopilot_restarts() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let at = listener.local_addr().unwrap();
    let (link, _stop) = start(format!("tcpout:{at}")).await;
    let (mut ap, _) = tokio::time::timeout(Duration::from_secs(3), listener.accept())
        .await
        .expect("the link connects at start")
        .unwrap();
    ap.write_all(&v2(0, &heartbeat())).await.unwrap();
    link.wait_connected(Duration::from_secs(5)).await.unwrap();
    assert!(tcp_hears_link(&mut ap, Duration::from_secs(3)).await);

    // The autopilot goes away entirely (connection and listener), then comes back.
    drop(ap);
    drop(listener);
    // While it is away, sends fail at once, saying why, instead of waiting for the peer.
    let mut refused = None;
    for _ in 0..50 {
        let r = tokio::time::timeout(Duration::from_secs(2), link.send_message(&heartbeat()))
            .await
            .expect("a send while the peer is away does not block");
        // A write that raced the peer's close may fail first with the socket's own error.
        let e = r.err().map(|e| e.to_string()).unwrap_or_default();
        if e.contains("no peer yet") {
            refused = Some(e);
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let refused = refused.expect("sends fail once the link has seen the peer go");
    assert!(refused.contains("reconnecting"), "{refused}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let listener = TcpListener::bind(at).await.expect("rebind the same port");
    let (mut ap, _) = tokio::time::timeout(Duration::from_secs(10), listener.accept())
        .await
        .expect("the link reconnects")
        .unwrap();
    heard_and_answered(&link, &mut ap, 1, -6.0).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serial_reopens_after_the_device_goes_away() {
    // The link opens a stable name (as udev's /dev/serial/by-id/... links are) that points at
    // whichever pty is the autopilot's end now.
    let dir = tempfile::tempdir().unwrap();
    let name = dir.path().join("ttyFC");
    let mut first = Pty::open();
    std::os::unix::fs::symlink(&first.slave_path, &name).unwrap();
    let (link, _stop) = start(format!("serial:{}:921600", name.display())).await;
    first.connect(&link).await;

    // The autopilot reboots: its end of the line goes away, and comes back as another device.
    drop(first);
    let mut second = Pty::open();
    let tmp = dir.path().join("ttyFC.new");
    std::os::unix::fs::symlink(&second.slave_path, &tmp).unwrap();
    std::fs::rename(&tmp, &name).unwrap();
    let mut heard = second.listen();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let mut seen = false;
    while !seen && tokio::time::Instant::now() < deadline {
        // What is written before the link reopens the device is lost, as on a real line.
        second.master.write_all(&v2(1, &position(-7.0))).unwrap();
        seen = tokio::time::timeout(Duration::from_millis(200), async {
            let mut t = link.telemetry();
            let _ = t.wait_for(|t| t.p_ned_m.map(|p| p.z) == Some(-7.0)).await;
        })
        .await
        .is_ok();
    }
    assert!(seen, "heard on the reopened device");
    tokio::time::timeout(Duration::from_secs(3), heard.recv())
        .await
        .expect("our heartbeat on the reopened device")
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unreachable_stream_addresses_fail_start_naming_the_address() {
    // A port that was free a moment ago: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("ttyNONE");
    for address in [
        format!("tcpout:127.0.0.1:{port}"),
        format!("serial:{}:921600", missing.display()),
    ] {
        let (_stop, rx) = watch::channel(false);
        match Link::start(
            &cfg(address.clone()),
            aerograsp::guidance::offboard_setup(&off()),
            rx,
        )
        .await
        {
            Err(e @ LinkError::Open { .. }) => {
                assert!(e.to_string().contains(&address), "{e}")
            }
            Err(e) => panic!("{address}: wrong error: {e}"),
            Ok(_) => panic!("{address}: started"),
        }
    }
}
