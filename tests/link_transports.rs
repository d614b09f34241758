//! The link over its other transports: TCP (the link as tcpout to a rust-mavlink tcpin peer) and
//! serial (a real pty pair: the link opens the slave as `serial:/dev/pts/N:921600`, the test
//! plays the autopilot on the master). Each test checks both directions: the autopilot's
//! heartbeat connects the link, and the link's heartbeat (compid 191) reaches the autopilot.

use std::io::Write;
use std::os::fd::FromRawFd;
use std::time::Duration;

mod common;

use aerograsp::config::{LinkConfig, OffboardConfig};
use aerograsp::link::Link;
use mavlink::dialects::common::*;
use mavlink::{AsyncMavConnection, MavHeader, MavlinkVersion};
use tokio::sync::watch;

fn cfg(address: String) -> LinkConfig {
    LinkConfig {
        link_timeout_s: 2.0,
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
    let link = Link::start(&cfg(format!("tcpout:127.0.0.1:{port}")), &off(), rx)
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
    let (mut master, master_fd, slave_fd, slave_path) = unsafe {
        let (mut m, mut s) = (0, 0);
        let mut name = [0 as libc::c_char; 128];
        let rc = libc::openpty(
            &mut m,
            &mut s,
            name.as_mut_ptr(),
            std::ptr::null(),
            std::ptr::null(),
        );
        assert_eq!(rc, 0, "openpty");
        // Raw from the start, so nothing we write is echoed or line-edited.
        let mut tio: libc::termios = std::mem::zeroed();
        libc::tcgetattr(s, &mut tio);
        libc::cfmakeraw(&mut tio);
        libc::tcsetattr(s, libc::TCSANOW, &tio);
        let path = std::ffi::CStr::from_ptr(name.as_ptr())
            .to_str()
            .unwrap()
            .to_string();
        (std::fs::File::from_raw_fd(m), m, s, path)
    };
    let _ = master_fd;
    let (_stop, rx) = watch::channel(false);
    let link = Link::start(&cfg(format!("serial:{slave_path}:921600")), &off(), rx)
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
