//! `udpin:` must keep answering its autopilot, whoever else sends to the port: on real loopback
//! sockets (OS-assigned ports), strangers send well-formed frames while the autopilot (sysid 1,
//! compid 1) keeps talking, and what the link sends must still go to the autopilot alone:
//! - a MAVLink 2 frame from another system (sysid 42);
//! - a MAVLink 1 frame from another system (PX4 speaks v1 first, so v1 once adopted anyone);
//! - a frame with the autopilot's own ids from another address while the autopilot is alive.
//!
//! And the case re-targeting is kept for: the autopilot goes silent (PX4 restarted) and comes
//! back on another port; after the silence the link follows it, and still not a stranger.
//!
//! The test side builds frames with rust-mavlink's serializer and reads the link's frames with
//! rust-mavlink's own decoder, so neither side of the check is the link's scanner.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

mod common;
use common::stats_until;

use aerograsp::link::Link;
use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion};
use tokio::net::UdpSocket;
use tokio::sync::watch;

fn heartbeat() -> MavMessage {
    common::px4_heartbeat(0x0003_0000)
}

fn header(sysid: u8, compid: u8) -> MavHeader {
    MavHeader {
        system_id: sysid as u32,
        component_id: compid,
        sequence: 0,
    }
}

fn v2_from(sysid: u8, compid: u8) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header(sysid, compid), &heartbeat());
    raw.raw_bytes().to_vec()
}

fn v1_from(sysid: u8, compid: u8) -> Vec<u8> {
    let mut raw = MAVLinkV1MessageRaw::new();
    raw.serialize_message(header(sysid, compid), &heartbeat());
    raw.raw_bytes().to_vec()
}

/// Whether `sock` gets any frame from the link (sysid 1, compid 191) `within`.
async fn hears_link(sock: &UdpSocket, within: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + within;
    let mut buf = vec![0u8; 2048];
    while let Ok(Ok((n, _))) = tokio::time::timeout_at(deadline, sock.recv_from(&mut buf)).await {
        let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
        while let Ok((h, _)) = reader.read_message::<MavMessage>(MavlinkVersion::V2) {
            if (h.system_id, h.component_id) == (1, 191) {
                return true;
            }
        }
    }
    false
}

/// Empties what the link already sent to `sock`, so the next check sees only what comes next.
async fn drain(sock: &UdpSocket) {
    let mut buf = vec![0u8; 2048];
    while let Ok(Ok(_)) = tokio::time::timeout(Duration::ZERO, sock.recv_from(&mut buf)).await {}
}

async fn start() -> (Link, SocketAddr, watch::Sender<bool>) {
    let (stop, rx) = watch::channel(false);
    // Heartbeats at 5 Hz: what the link sends, so where it goes is what is checked.
    let link = Link::start(
        &common::link_cfg("udpin:127.0.0.1:0"),
        aerograsp::guidance::offboard_setup(&common::offboard_cfg()),
        rx,
    )
    .await
    .expect("link starts");
    let to = link.local_addr().expect("udpin port");
    (link, to, stop)
}

/// The autopilot's heartbeat every 200 ms from `sock` until the returned sender is dropped, so
/// it stays alive in the link's eyes for as long as the test says.
fn keep_alive(sock: Arc<UdpSocket>, to: SocketAddr) -> watch::Sender<()> {
    let (tx, mut rx) = watch::channel(());
    tokio::spawn(async move {
        loop {
            let _ = sock.send_to(&v2_from(1, 1), to).await;
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                _ = rx.changed() => return,
            }
        }
    });
    tx
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn strangers_cannot_redirect_udpin_while_the_autopilot_is_alive() {
    let (link, to, _stop) = start().await;
    let autopilot = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let _alive = keep_alive(autopilot.clone(), to);
    link.wait_connected(Duration::from_secs(5))
        .await
        .expect("the autopilot's heartbeat connects the link");
    assert!(
        hears_link(&autopilot, Duration::from_secs(2)).await,
        "the link answers the autopilot"
    );

    let cases: [(&str, Vec<u8>); 4] = [
        ("a MAVLink 2 frame from sysid 42", v2_from(42, 1)),
        ("a MAVLink 1 frame from sysid 42", v1_from(42, 1)),
        (
            "a MAVLink 2 frame with the autopilot's ids from another address",
            v2_from(1, 1),
        ),
        (
            "a MAVLink 1 frame with the autopilot's ids from another address",
            v1_from(1, 1),
        ),
    ];
    for (what, bytes) in cases {
        let stranger = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        for _ in 0..3 {
            stranger.send_to(&bytes, to).await.unwrap();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        drain(&autopilot).await;
        assert!(
            !hears_link(&stranger, Duration::from_millis(800)).await,
            "{what} redirected the link to the stranger"
        );
        assert!(
            hears_link(&autopilot, Duration::from_secs(1)).await,
            "after {what}, the autopilot no longer hears the link"
        );
    }
    let s = stats_until(&link, |s| s.retarget_refused >= 6 && s.foreign >= 6).await;
    // Three datagrams of each kind: sysid 42 is foreign (v2 and v1), the autopilot's ids from
    // another address are refused re-targets (v2 and v1).
    assert_eq!(s.foreign, 6, "{s:?}");
    assert_eq!(s.retarget_refused, 6, "{s:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_follows_the_autopilot_to_a_new_port_after_it_went_silent() {
    let (link, to, _stop) = start().await;
    let old = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let alive = keep_alive(old.clone(), to);
    link.wait_connected(Duration::from_secs(5)).await.unwrap();
    assert!(hears_link(&old, Duration::from_secs(2)).await);

    // PX4 restarts: silence, then the same ids from another port.
    drop(alive);
    let new = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let stranger = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    tokio::time::sleep(Duration::from_millis(3500)).await;
    // Even after the silence, only the autopilot's ids may take the replies.
    stranger.send_to(&v2_from(42, 1), to).await.unwrap();
    stranger.send_to(&v1_from(42, 1), to).await.unwrap();
    assert!(
        !hears_link(&stranger, Duration::from_millis(600)).await,
        "a stranger took over the silent link"
    );
    let _alive = keep_alive(new.clone(), to);
    assert!(
        hears_link(&new, Duration::from_secs(2)).await,
        "the link follows the autopilot to its new port"
    );
    drain(&old).await;
    assert!(
        !hears_link(&old, Duration::from_millis(600)).await,
        "the old port is let go"
    );
}

/// `udpout:` knows where its autopilot is: the destination. Frames with the autopilot's ids from
/// any other address are a spoof and are dropped, counted as `retarget_refused`; before, a
/// stranger's heartbeat connected the link and its LOCAL_POSITION_NED became the telemetry.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpout_takes_the_autopilot_only_from_its_destination() {
    let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let (_stop, rx) = watch::channel(false);
    let link = Link::start(
        &common::link_cfg(&format!("udpout:{}", autopilot.local_addr().unwrap())),
        aerograsp::guidance::offboard_setup(&common::offboard_cfg()),
        rx,
    )
    .await
    .expect("link starts");
    // the link speaks first; its heartbeat says where it listens
    let mut buf = vec![0u8; 2048];
    let (_, link_addr) =
        tokio::time::timeout(Duration::from_secs(5), autopilot.recv_from(&mut buf))
            .await
            .expect("udpout sends its heartbeat unasked")
            .unwrap();
    let mut position = MAVLinkV2MessageRaw::new();
    position.serialize_message(
        header(1, 1),
        &MavMessage::LOCAL_POSITION_NED(mavlink::dialects::common::LOCAL_POSITION_NED_DATA {
            x: 5.0,
            ..Default::default()
        }),
    );
    let spoof = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for _ in 0..3 {
        spoof.send_to(&v2_from(1, 1), link_addr).await.unwrap();
        spoof
            .send_to(position.raw_bytes(), link_addr)
            .await
            .unwrap();
    }
    let s = stats_until(&link, |s| s.retarget_refused >= 6).await;
    assert_eq!(s.retarget_refused, 6, "{s:?}");
    let t = link.telemetry().borrow().clone();
    assert!(!t.connected, "a spoofed heartbeat connected the link");
    assert_eq!(t.p_ned_m, None, "a spoofed position became the telemetry");
    autopilot.send_to(&v2_from(1, 1), link_addr).await.unwrap();
    link.wait_connected(Duration::from_secs(3))
        .await
        .expect("the autopilot at the destination is heard");
}
