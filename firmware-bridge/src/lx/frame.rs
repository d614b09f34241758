//! The LX frame: `55 55 | ID | Length | Cmd | Prm1..PrmN | Checksum`, Length = N + 3,
//! Checksum = !(ID + Length + Cmd + params) (low byte). This is the untyped layer both the
//! decoder and the typed requests/replies sit on.

use super::cmd::Cmd;

/// The two header bytes that start every frame.
pub const HEADER: [u8; 2] = [0x55, 0x55];
/// The id every servo acts on; none replies except to ID_READ.
pub const BROADCAST_ID: u8 = 0xFE;
/// The highest id a single servo can have.
pub const MAX_SERVO_ID: u8 = 0xFD;
/// No command in the table carries more than four parameter bytes.
pub const MAX_PARAMS: usize = 4;
/// Length byte bounds implied by 0..=4 parameters.
pub const MIN_LENGTH: u8 = 3;
pub const MAX_LENGTH: u8 = MAX_PARAMS as u8 + 3;
/// Longest frame on the wire (header + id + length + cmd + 4 params + checksum).
pub const MAX_FRAME_LEN: usize = MAX_PARAMS + 6;

/// `!(id + length + cmd + params)`, low byte, as \[LXPDF\] §3 defines it.
pub fn checksum(id: u8, length: u8, cmd: u8, params: &[u8]) -> u8 {
    let sum = params.iter().fold(
        u32::from(id) + u32::from(length) + u32::from(cmd),
        |acc, &b| acc + u32::from(b),
    );
    !(sum as u8)
}

/// One well-formed frame (header, length and checksum already checked or about to be computed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    id: u8,
    cmd: u8,
    params: [u8; MAX_PARAMS],
    n_params: u8,
}

impl Frame {
    /// A frame for `id` (0..=254) with a raw command byte; `None` if `id` is 0xFF or there are
    /// more than four parameter bytes, which no LX frame has.
    pub fn new(id: u8, cmd: u8, params: &[u8]) -> Option<Frame> {
        if id > BROADCAST_ID || params.len() > MAX_PARAMS {
            return None;
        }
        let mut p = [0u8; MAX_PARAMS];
        p[..params.len()].copy_from_slice(params);
        Some(Frame {
            id,
            cmd,
            params: p,
            n_params: params.len() as u8,
        })
    }

    pub fn id(&self) -> u8 {
        self.id
    }

    /// The raw command byte, which may be a number the table does not list.
    pub fn cmd_byte(&self) -> u8 {
        self.cmd
    }

    pub fn cmd(&self) -> Option<Cmd> {
        Cmd::from_u8(self.cmd)
    }

    pub fn params(&self) -> &[u8] {
        &self.params[..usize::from(self.n_params)]
    }

    pub fn length_byte(&self) -> u8 {
        self.n_params + 3
    }

    pub fn checksum(&self) -> u8 {
        checksum(self.id, self.length_byte(), self.cmd, self.params())
    }

    /// Bytes on the wire: Length + 3.
    pub fn wire_len(&self) -> usize {
        usize::from(self.length_byte()) + 3
    }

    pub fn encode_into(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&HEADER);
        out.extend_from_slice(&[self.id, self.length_byte(), self.cmd]);
        out.extend_from_slice(self.params());
        out.push(self.checksum());
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.wire_len());
        self.encode_into(&mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scope_capture_vin_read() {
        // `55 55 01 03 1B E0` was captured on a scope (tlfong01 blog) and matches [LXPDF].
        let f = Frame::new(1, 27, &[]).unwrap();
        assert_eq!(f.encode(), [0x55, 0x55, 0x01, 0x03, 0x1B, 0xE0]);
        assert_eq!(f.wire_len(), 6);
    }

    #[test]
    fn rejects_impossible_frames() {
        assert!(Frame::new(0xFF, 1, &[]).is_none());
        assert!(Frame::new(1, 1, &[0; 5]).is_none());
        assert!(Frame::new(BROADCAST_ID, 11, &[]).is_some());
    }
}
