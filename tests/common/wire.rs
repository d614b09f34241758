//! Hand-made MAVLink bytes for the link tests: good frames from the autopilot (sysid 1,
//! compid 1), and the faults the link must skip and count — a bad CRC, an unknown message id,
//! printable noise.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader};

/// The autopilot's header with sequence `seq`.
pub fn ap(seq: u8) -> MavHeader {
    MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    }
}

/// `msg` as a MAVLink 2 frame from the autopilot.
pub fn v2(seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(ap(seq), msg);
    raw.raw_bytes().to_vec()
}

pub fn has_magic(bytes: &[u8]) -> bool {
    bytes.iter().any(|&b| b == 0xFD || b == 0xFE)
}

/// `msg` with its last CRC byte flipped and no magic byte inside, so exactly its length is
/// skipped (the sequence number is picked so that holds).
pub fn bad_crc(msg: &MavMessage) -> Vec<u8> {
    (0..=255u8)
        .map(|seq| {
            let mut f = v2(seq, msg);
            let last = f.len() - 1;
            f[last] ^= 0x5A;
            f
        })
        .find(|f| !has_magic(&f[1..]))
        .expect("some sequence number gives a magic-free frame")
}

/// A complete frame (9-byte payload, CRC) whose 3-byte message id 0x030201 is not in the
/// common dialect.
pub fn unknown_id_frame() -> Vec<u8> {
    let mut f = vec![0xFD, 0x09, 0x00, 0x00, 0x07, 0x01, 0x01, 0x01, 0x02, 0x03];
    f.extend_from_slice(&[0x55; 11]);
    f
}

/// Printable noise: no magic byte.
pub const NOISE: &[u8] = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n";
