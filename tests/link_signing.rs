//! MAVLink 2 signing on the link, against an in-process rust-mavlink peer on real UDP and TCP
//! sockets: a signed autopilot is heard, an unsigned one or one with another key is not (and its
//! frames are counted as `bad_signature`), and a key file with loose permissions or the wrong
//! size is refused before anything is opened.

use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::time::Duration;

mod common;

use aerograsp::config::{LinkConfig, OffboardConfig, SigningConfig};
use aerograsp::link::{Link, LinkError};
use mavlink::dialects::common::*;
use mavlink::{AsyncMavConnection, MavHeader};
use tokio::sync::watch;

fn cfg(key_file: &str) -> LinkConfig {
    cfg_at(key_file, "udpin:127.0.0.1:0")
}

fn cfg_at(key_file: &str, address: &str) -> LinkConfig {
    LinkConfig {
        heartbeat_hz: 1.0,
        link_timeout_s: 2.0,
        heartbeat_timeout_s: 3.5,
        timesync_hz: 10.0,
        signing: SigningConfig {
            enabled: true,
            key_file: key_file.into(),
            link_id: 3,
        },
        ..common::link_cfg(address)
    }
}

fn off() -> OffboardConfig {
    common::offboard_cfg()
}

fn key_file(dir: &tempfile::TempDir, key: &[u8], mode: u32) -> String {
    let p = dir.path().join("mavlink.key");
    std::fs::File::create(&p).unwrap().write_all(key).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    p.to_str().unwrap().to_string()
}

fn heartbeat() -> MavMessage {
    common::px4_heartbeat(0)
}

/// Sends heartbeats (signed with `key` if given) to `port` until `stop`, and reports whether
/// it heard a signed heartbeat back from the link.
async fn autopilot(port: u16, key: Option<[u8; 32]>, dur: Duration) -> bool {
    autopilot_at(&format!("udpout:127.0.0.1:{port}"), key, dur).await
}

/// [`autopilot`] over any of the crate's connections (`udpout:` or `tcpout:` to the link).
async fn autopilot_at(address: &str, key: Option<[u8; 32]>, dur: Duration) -> bool {
    let mut conn = mavlink::connect_async::<MavMessage>(address).await.unwrap();
    if let Some(k) = key {
        conn.setup_signing(Some(mavlink::SigningConfig::new(k, 1, true, false)));
    }
    let hdr = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let deadline = tokio::time::Instant::now() + dur;
    let mut heard = false;
    while tokio::time::Instant::now() < deadline {
        conn.send(&hdr, &heartbeat()).await.unwrap();
        if let Ok(Ok((h, MavMessage::HEARTBEAT(_)))) =
            tokio::time::timeout(Duration::from_millis(200), conn.recv()).await
        {
            heard |= h.component_id == 191;
        }
    }
    heard
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signed_peer_is_heard_unsigned_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let key = [0x5au8; 32];
    let path = key_file(&dir, &key, 0o600);
    let (_stop, rx) = watch::channel(false);

    let link = Link::start(
        &cfg(&path),
        aerograsp::guidance::offboard_setup(&off()),
        rx.clone(),
    )
    .await
    .expect("link with signing");
    let port = link.local_addr().unwrap().port();
    let heard = autopilot(port, Some(key), Duration::from_millis(1500)).await;
    link.wait_connected(Duration::from_millis(100))
        .await
        .expect("signed autopilot heard");
    assert!(
        heard,
        "the link's own heartbeat is signed and verifies with the key"
    );

    let link2 = Link::start(&cfg(&path), aerograsp::guidance::offboard_setup(&off()), rx)
        .await
        .expect("second link");
    let port2 = link2.local_addr().unwrap().port();
    autopilot(port2, None, Duration::from_millis(1200)).await;
    assert!(
        link2
            .wait_connected(Duration::from_millis(100))
            .await
            .is_err(),
        "unsigned heartbeats must be rejected"
    );
    let s = link2.stats();
    assert!(s.bad_signature > 0, "unsigned frames are counted: {s:?}");
    assert_eq!(s.frames_received, 0, "{s:?}");

    let (_stop3, rx3) = watch::channel(false);
    let link3 = Link::start(
        &cfg(&path),
        aerograsp::guidance::offboard_setup(&off()),
        rx3,
    )
    .await
    .expect("third link");
    let port3 = link3.local_addr().unwrap().port();
    autopilot(port3, Some([0xa5u8; 32]), Duration::from_millis(800)).await;
    assert!(
        link3
            .wait_connected(Duration::from_millis(100))
            .await
            .is_err(),
        "heartbeats signed with another key must be rejected"
    );
    assert!(link3.stats().bad_signature > 0, "{:?}", link3.stats());
}

#[tokio::test]
async fn loose_or_short_key_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (_stop, rx) = watch::channel(false);
    let path = key_file(&dir, &[1u8; 32], 0o644);
    match Link::start(
        &cfg(&path),
        aerograsp::guidance::offboard_setup(&off()),
        rx.clone(),
    )
    .await
    {
        Err(e @ LinkError::SigningKey { .. }) => {
            assert!(e.to_string().contains("must be 0600"), "{e}")
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a 0644 key was accepted"),
    }
    let path = key_file(&dir, &[1u8; 16], 0o600);
    match Link::start(&cfg(&path), aerograsp::guidance::offboard_setup(&off()), rx).await {
        Err(e) => assert!(e.to_string().contains("exactly 32"), "{e}"),
        Ok(_) => panic!("a 16-byte key was accepted"),
    }
}

/// The same rules on the stream transport (`tcpin:`, one client at a time): an unsigned client
/// is refused and counted, the next, signed, client is heard and verifies our signatures.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signing_on_tcp_as_on_udp() {
    let dir = tempfile::tempdir().unwrap();
    let key = [0x3cu8; 32];
    let path = key_file(&dir, &key, 0o600);
    let (_stop, rx) = watch::channel(false);
    let link = Link::start(
        &cfg_at(&path, "tcpin:127.0.0.1:0"),
        aerograsp::guidance::offboard_setup(&off()),
        rx,
    )
    .await
    .expect("tcpin link with signing");
    let to = format!("tcpout:{}", link.local_addr().expect("tcpin address"));

    autopilot_at(&to, None, Duration::from_millis(800)).await;
    let s = link.stats();
    assert!(s.bad_signature > 0, "unsigned frames are counted: {s:?}");
    assert_eq!(s.frames_received, 0, "{s:?}");
    assert!(!link.telemetry().borrow().connected);

    let heard = autopilot_at(&to, Some(key), Duration::from_millis(1500)).await;
    link.wait_connected(Duration::from_millis(100))
        .await
        .expect("the signed client, served after the unsigned one left, is heard");
    assert!(
        heard,
        "the link's heartbeat over TCP is signed with the key"
    );
}
