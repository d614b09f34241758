//! The VIO input port on the link's own transports: over UDP and TCP, garbage and a bad-CRC frame
//! between good ODOMETRY frames are skipped and counted in `VioStatus::input` while the good
//! ones are still forwarded to the autopilot (here a plain UDP socket that only listens); over
//! `tcpin:` a second VIO client is served after the first leaves. With `vio.source_sysid` set,
//! ODOMETRY from another system is counted as foreign and not forwarded. A rotated pose with a
//! body-FRD twist arrives at the autopilot with the hand-computed NED/FRD quaternion and
//! velocity, stamped with our clock at arrival.

use std::net::SocketAddr;
use std::time::Duration;

mod common;

use aerograsp::config::{VioConfig, VioInputFrame, VioOutput};
use aerograsp::link::vision::{self, VioHandle, VioStatus};
use aerograsp::link::Link;
use common::wire::{bad_crc, v2, NOISE};
use mavlink::dialects::common::*;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpStream, UdpSocket};
use tokio::sync::watch;

const DEADLINE: Duration = Duration::from_secs(10);

fn odometry(x: f32) -> MavMessage {
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        x,
        y: 2.0,
        z: 1.0,
        q: [1.0, 0.0, 0.0, 0.0],
        frame_id: MavFrame::MAV_FRAME_LOCAL_ENU,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        ..Default::default()
    })
}

/// `msg` as a MAVLink 2 frame from system `sysid` (the VIO's component, 197).
fn v2_from(sysid: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = mavlink::MAVLinkV2MessageRaw::new();
    let header = mavlink::MavHeader {
        system_id: sysid as u32,
        component_id: 197,
        sequence: 0,
    };
    raw.serialize_message(header, msg);
    raw.raw_bytes().to_vec()
}

fn vio_cfg(address: &str) -> VioConfig {
    VioConfig {
        address: address.into(),
        input_frame: VioInputFrame::EnuFlu,
        output: VioOutput::Odometry,
        position_variance_m2: 0.0025,
        orientation_variance_rad2: 0.0025,
        min_rate_hz: 5.0,
        stale_after_s: 0.5,
        reset_jump_m: 0.5,
        source_sysid: 0,
        allow_remote: false,
    }
}

/// The link as `udpout` to a listening socket (the autopilot side), and the VIO forwarder.
async fn start(vio_address: &str) -> (VioHandle, UdpSocket, watch::Sender<bool>) {
    start_with(vio_cfg(vio_address)).await
}

async fn start_with(cfg: VioConfig) -> (VioHandle, UdpSocket, watch::Sender<bool>) {
    let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let ap_addr = autopilot.local_addr().unwrap();
    let (stop, rx) = watch::channel(false);
    let link = Link::start(
        &common::link_cfg(&format!("udpout:{ap_addr}")),
        aerograsp::guidance::offboard_setup(&common::offboard_cfg()),
        rx.clone(),
    )
    .await
    .expect("link");
    let vio = vision::spawn(&cfg, link, rx)
        .await
        .expect("vio input opens");
    (vio, autopilot, stop)
}

async fn status_until(vio: &VioHandle, what: &str, done: impl Fn(&VioStatus) -> bool) -> VioStatus {
    let mut rx = vio.status();
    let deadline = tokio::time::Instant::now() + DEADLINE;
    loop {
        let s = rx.borrow_and_update().clone();
        if done(&s) {
            return s;
        }
        match tokio::time::timeout_at(deadline, rx.changed()).await {
            Ok(Ok(())) => {}
            _ => panic!("timed out waiting for {what}; last {s:?}"),
        }
    }
}

/// Counts ODOMETRY frames the autopilot side received from the link until `n` have come.
async fn autopilot_gets_odometry(sock: &UdpSocket, n: usize) {
    let mut buf = vec![0u8; 2048];
    let mut got = 0;
    let deadline = tokio::time::Instant::now() + DEADLINE;
    while got < n {
        let (len, _) = tokio::time::timeout_at(deadline, sock.recv_from(&mut buf))
            .await
            .expect("forwarded ODOMETRY in time")
            .unwrap();
        let mut r = mavlink::MavlinkReader::new(&buf[..len]);
        while let Ok((_, m)) = r.read_message::<MavMessage>(mavlink::MavlinkVersion::V2) {
            if let MavMessage::ODOMETRY(o) = m {
                assert_eq!((o.x, o.y, o.z), (2.0, 1.0, -1.0), "ENU (1, 2, 1) as NED");
                got += 1;
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udp_input_counts_faults_and_still_forwards() {
    let (vio, autopilot, _stop) = start("udpin:127.0.0.1:0").await;
    let addr: SocketAddr = vio.local_addr().expect("udpin reports its port");
    let bad = bad_crc(&odometry(9.0));
    let mut datagram = NOISE.to_vec();
    datagram.extend_from_slice(&bad);
    datagram.extend_from_slice(&v2(1, &odometry(1.0)));
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    sender.send_to(&datagram, addr).await.unwrap();
    sender.send_to(&v2(2, &odometry(1.0)), addr).await.unwrap();

    let s = status_until(&vio, "two good frames in", |s| s.input.frames_received >= 2).await;
    assert_eq!(s.input.bad_crc, 1, "{s:?}");
    assert_eq!(
        s.input.skipped_bytes,
        (NOISE.len() + bad.len()) as u64,
        "{s:?}"
    );
    autopilot_gets_odometry(&autopilot, 2).await;
    let s = status_until(&vio, "two forwarded", |s| s.forwarded >= 2).await;
    assert_eq!(s.rejected, 0, "{s:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcp_input_byte_by_byte_and_a_second_client() {
    let (vio, autopilot, _stop) = start("tcpin:127.0.0.1:0").await;
    let addr = vio.local_addr().expect("tcpin reports its port");

    let mut first = TcpStream::connect(addr).await.unwrap();
    let mut bytes = NOISE.to_vec();
    bytes.extend_from_slice(&bad_crc(&odometry(9.0)));
    bytes.extend_from_slice(&v2(1, &odometry(1.0)));
    for b in bytes {
        first.write_all(&[b]).await.unwrap();
    }
    let s = status_until(&vio, "the first client's frame", |s| {
        s.input.frames_received >= 1
    })
    .await;
    assert_eq!(s.input.bad_crc, 1, "{s:?}");
    autopilot_gets_odometry(&autopilot, 1).await;
    drop(first);

    let mut second = TcpStream::connect(addr).await.unwrap();
    second.write_all(&v2(2, &odometry(1.0))).await.unwrap();
    status_until(&vio, "the second client's frame", |s| {
        s.input.frames_received >= 2
    })
    .await;
    autopilot_gets_odometry(&autopilot, 1).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udp_input_takes_only_the_configured_source_sysid() {
    let (vio, autopilot, _stop) = start_with(VioConfig {
        source_sysid: 1,
        ..vio_cfg("udpin:127.0.0.1:0")
    })
    .await;
    let addr = vio.local_addr().expect("udpin reports its port");
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    // From system 42 first: forwarded, it would reach the autopilot before the good one and
    // fail `autopilot_gets_odometry`'s position check (x 9 m).
    sender
        .send_to(&v2_from(42, &odometry(9.0)), addr)
        .await
        .unwrap();
    sender
        .send_to(&v2_from(1, &odometry(1.0)), addr)
        .await
        .unwrap();
    let s = status_until(&vio, "both frames in, one forwarded", |s| {
        s.input.frames_received >= 2 && s.forwarded >= 1
    })
    .await;
    assert_eq!(s.input.foreign, 1, "{s:?}");
    assert_eq!(s.forwarded, 1, "{s:?}");
    autopilot_gets_odometry(&autopilot, 1).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rotated_pose_reaches_the_autopilot_in_ned_frd_with_our_stamp() {
    use aerograsp::link::timesync::mono_ns;
    let (vio, autopilot, _stop) = start("udpin:127.0.0.1:0").await;
    let addr = vio.local_addr().expect("udpin reports its port");
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    // yaw 30° then pitch 10° in ENU/FLU (see the converter's unit tests for the numbers).
    let msg = MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec: 42,
        x: 1.0,
        y: 2.0,
        z: 3.0,
        q: [0.962_250_2, -0.022_557_6, 0.084_186_0, 0.257_834_2],
        vx: 0.3,
        vy: -0.2,
        vz: 0.1,
        frame_id: MavFrame::MAV_FRAME_LOCAL_ENU,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        ..Default::default()
    });
    let before_us = (mono_ns() / 1000) as u64;
    sender.send_to(&v2(1, &msg), addr).await.unwrap();
    let mut buf = vec![0u8; 2048];
    let out = tokio::time::timeout(DEADLINE, async {
        loop {
            let (len, _) = autopilot.recv_from(&mut buf).await.unwrap();
            let mut r = mavlink::MavlinkReader::new(&buf[..len]);
            while let Ok((_, m)) = r.read_message::<MavMessage>(mavlink::MavlinkVersion::V2) {
                if let MavMessage::ODOMETRY(o) = m {
                    return o;
                }
            }
        }
    })
    .await
    .expect("the pose is forwarded");
    let after_us = (mono_ns() / 1000) as u64;
    assert!(
        (before_us..=after_us).contains(&out.time_usec),
        "time_usec {} is not our arrival time (sent at {before_us}, heard at {after_us} µs)",
        out.time_usec
    );
    assert_eq!((out.x, out.y, out.z), (2.0, 1.0, -3.0));
    // yaw 60°, pitch −10° in NED/FRD, up to the quaternion's sign.
    let want = [0.862_729_9f32, 0.043_577_9, -0.075_479_1, 0.498_097_4];
    let sign = if out.q[0] < 0.0 { -1.0 } else { 1.0 };
    for (got, want) in out.q.iter().zip(want) {
        assert!(
            (sign * got - want).abs() < 2e-6,
            "q {:?}, want {want:?}",
            out.q
        );
    }
    for (got, want) in [out.vx, out.vy, out.vz]
        .into_iter()
        .zip([0.3f32, -0.2, 0.1])
    {
        assert!(
            (got - want).abs() < 1e-6,
            "v_frd ({}, {}, {}): a BODY_FRD twist stays as sent",
            out.vx,
            out.vy,
            out.vz
        );
    }
    assert_eq!(out.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
    assert_eq!(out.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
}
