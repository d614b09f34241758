//! Malformed input on the link's UDP transports, from a raw UDP socket playing the autopilot on
//! real loopback sockets (OS-assigned ports): garbage bytes, a flipped CRC byte, a truncated
//! frame, an unknown message id, a MAVLink 1 frame and an undecodable payload arrive between good
//! heartbeats. The link must skip each, count each in `LinkStats`, and keep working.
//!
//! The raw socket builds frames with rust-mavlink's serializer and reads the link's frames with
//! rust-mavlink's own decoder, so neither side of the check is the link's scanner.

use std::net::SocketAddr;
use std::time::Duration;

mod common;
use common::stats_until;
use common::wire::{ap, bad_crc, has_magic, v2, NOISE};

use aerograsp::config::{LinkConfig, OffboardConfig};
use aerograsp::link::Link;
use mavlink::dialects::common::*;
use mavlink::{MAVLinkV1MessageRaw, MavlinkVersion, Message};
use tokio::net::UdpSocket;
use tokio::sync::watch;

fn cfg(address: String) -> LinkConfig {
    common::link_cfg(&address)
}

fn off() -> OffboardConfig {
    common::offboard_cfg()
}

fn heartbeat() -> MavMessage {
    common::px4_heartbeat(0x0003_0000)
}

fn position() -> MavMessage {
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: 1500,
        x: 1.0,
        y: 2.0,
        z: -3.0,
        vx: 0.1,
        vy: 0.0,
        vz: 0.0,
    })
}

/// A CRC-valid heartbeat whose MAV_TYPE (payload byte 4) is out of range.
fn undecodable_heartbeat() -> Vec<u8> {
    let mut f = v2(9, &heartbeat());
    f[10 + 4] = 250;
    let crc_at = f.len() - 2;
    let crc = mavlink::calculate_crc(&f[1..crc_at], MavMessage::extra_crc(0));
    f[crc_at..].copy_from_slice(&crc.to_le_bytes());
    f
}

/// Reads datagrams on `sock` until one holds a HEARTBEAT from the link (compid 191).
async fn link_heartbeat(sock: &UdpSocket, within: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + within;
    let mut buf = vec![0u8; 2048];
    while let Ok(Ok((n, _))) = tokio::time::timeout_at(deadline, sock.recv_from(&mut buf)).await {
        let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
        while let Ok((h, msg)) = reader.read_message::<MavMessage>(MavlinkVersion::V2) {
            if h.component_id == 191 && matches!(msg, MavMessage::HEARTBEAT(_)) {
                return true;
            }
        }
    }
    false
}

async fn start(address: String) -> (Link, watch::Sender<bool>) {
    let (stop, rx) = watch::channel(false);
    let link = Link::start(
        &cfg(address),
        aerograsp::guidance::offboard_setup(&off()),
        rx,
    )
    .await
    .expect("link starts");
    (link, stop)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_skips_and_counts_every_kind_of_bad_input() {
    let (link, _stop) = start("udpin:127.0.0.1:0".into()).await;
    let to: SocketAddr = link.local_addr().expect("udpin port");
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();

    sock.send_to(&v2(0, &heartbeat()), to).await.unwrap();
    link.wait_connected(Duration::from_secs(5))
        .await
        .expect("first good heartbeat heard");
    let clean = link.stats();
    assert_eq!(clean.malformed, 0, "{clean:?}");
    assert_eq!(clean.skipped_bytes, 0, "{clean:?}");

    let bad_crc = bad_crc(&heartbeat());
    let truncated = v2(2, &heartbeat())[..12].to_vec();
    assert!(!has_magic(&truncated[1..]));
    // A frame start whose 3-byte message id (0x030201) is not in the common dialect.
    let mut unknown = vec![0xFD, 0x09, 0x00, 0x00, 0x07, 0x01, 0x01, 0x01, 0x02, 0x03];
    unknown.extend_from_slice(&[0x55; 11]);
    let mut v1 = MAVLinkV1MessageRaw::new();
    v1.serialize_message(ap(4), &heartbeat());
    // PX4 packs several frames into one datagram: garbage and a bad frame between good ones.
    let mut packed = v2(5, &position());
    packed.extend_from_slice(NOISE);
    packed.extend_from_slice(&bad_crc);
    packed.extend_from_slice(&v2(6, &heartbeat()));

    let datagrams: Vec<Vec<u8>> = vec![
        NOISE.to_vec(),
        bad_crc.clone(),
        v2(1, &heartbeat()),
        truncated.clone(),
        unknown.clone(),
        v1.raw_bytes().to_vec(),
        undecodable_heartbeat(),
        packed,
        v2(7, &heartbeat()),
    ];
    for d in &datagrams {
        sock.send_to(d, to).await.unwrap();
    }
    let want_skipped =
        (2 * NOISE.len() + 2 * bad_crc.len() + truncated.len() + unknown.len()) as u64;
    // good: 4 heartbeats/positions after `clean`, plus the undecodable one reaching the decoder.
    let s = stats_until(&link, |s| {
        s.frames_received >= clean.frames_received + 5 && s.skipped_bytes >= want_skipped
    })
    .await;
    assert_eq!(s.bad_crc, 2, "{s:?}");
    assert_eq!(s.truncated, 1, "{s:?}");
    assert_eq!(s.unknown_id, 1, "{s:?}");
    assert_eq!(s.v1_frames, 1, "{s:?}");
    assert_eq!(s.undecodable, 1, "{s:?}");
    assert_eq!(s.bad_signature, 0, "{s:?}");
    assert_eq!(s.malformed, 5, "{s:?}");
    assert_eq!(s.skipped_bytes, want_skipped, "{s:?}");
    assert_eq!(s.frames_received, clean.frames_received + 5, "{s:?}");

    // The frames around the garbage got through and the link still talks to us.
    assert_eq!(
        link.telemetry().borrow().p_ned_m.map(|p| p.z),
        Some(-3.0),
        "LOCAL_POSITION_NED from the packed datagram"
    );
    assert!(link.telemetry().borrow().connected);
    assert!(
        link_heartbeat(&sock, Duration::from_secs(2)).await,
        "the link still sends to the autopilot"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_does_not_follow_a_sender_of_garbage() {
    let (link, _stop) = start("udpin:127.0.0.1:0".into()).await;
    let to = link.local_addr().expect("udpin port");
    let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let stranger = UdpSocket::bind("127.0.0.1:0").await.unwrap();

    autopilot.send_to(&v2(0, &heartbeat()), to).await.unwrap();
    link.wait_connected(Duration::from_secs(5)).await.unwrap();
    stranger.send_to(NOISE, to).await.unwrap();
    stranger.send_to(&bad_crc(&heartbeat()), to).await.unwrap();
    stats_until(&link, |s| s.bad_crc == 1).await;
    assert!(
        link_heartbeat(&autopilot, Duration::from_secs(2)).await,
        "replies stay with the autopilot"
    );
    assert!(
        !link_heartbeat(&stranger, Duration::from_millis(600)).await,
        "garbage does not redirect the link"
    );
    // Nor does a good frame while the autopilot is alive (tests/link_udp_hijack.rs has the rest).
    autopilot.send_to(&v2(1, &heartbeat()), to).await.unwrap();
    stranger.send_to(&v2(1, &heartbeat()), to).await.unwrap();
    assert!(!link_heartbeat(&stranger, Duration::from_millis(600)).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpout_counts_too() {
    let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let port = autopilot.local_addr().unwrap().port();
    let (link, _stop) = start(format!("udpout:127.0.0.1:{port}")).await;
    // udpout speaks first; answer from where its heartbeat came from.
    let mut buf = vec![0u8; 2048];
    let (_, from) = tokio::time::timeout(Duration::from_secs(3), autopilot.recv_from(&mut buf))
        .await
        .expect("udpout sends its heartbeat unasked")
        .unwrap();
    let mut d = NOISE.to_vec();
    d.extend_from_slice(&bad_crc(&heartbeat()));
    d.extend_from_slice(&v2(3, &heartbeat()));
    autopilot.send_to(&d, from).await.unwrap();
    link.wait_connected(Duration::from_secs(3))
        .await
        .expect("heartbeat behind garbage heard");
    let s = stats_until(&link, |s| s.bad_crc == 1).await;
    assert_eq!(s.bad_crc, 1, "{s:?}");
    assert_eq!(
        s.skipped_bytes,
        (NOISE.len() + bad_crc(&heartbeat()).len()) as u64
    );
}

/// PX4 speaks MAVLink 1 until it hears MAVLink 2 from its partner; a `udpin` link that waited for
/// a v2 frame before answering would never get one (both sides silent in v2).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_adopts_a_mavlink1_autopilot_and_answers_in_v2() {
    let (link, _stop) = start("udpin:127.0.0.1:0".into()).await;
    let to = link.local_addr().expect("udpin port");
    let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut v1 = MAVLinkV1MessageRaw::new();
    v1.serialize_message(ap(0), &heartbeat());
    autopilot.send_to(v1.raw_bytes(), to).await.unwrap();
    assert!(
        link_heartbeat(&autopilot, Duration::from_secs(3)).await,
        "the link answers a v1-only autopilot with its v2 heartbeat"
    );
    assert_eq!(link.stats().v1_frames, 1);
}
