//! Typed servo → host replies. A reply carries the same command number as the read that asked
//! for it; its parameters are decoded here into values with their units in the field names.
//! [`Reply::encode`] is the inverse, used by emulators and to check parse → encode round trips.

use super::cmd::Cmd;
use super::frame::Frame;
use super::FaultMask;

/// Why a well-formed frame is not a reply we understand.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ReplyError {
    #[error("servo {id}: command byte {cmd} in reply is not in the LX command table")]
    UnknownCmd { id: u8, cmd: u8 },
    #[error("servo {id}: {cmd} is a write, which has no reply")]
    NotARead { id: u8, cmd: Cmd },
    #[error("servo {id}: {cmd} reply has {got} parameter bytes, expected {expected}")]
    WrongParamCount {
        id: u8,
        cmd: Cmd,
        got: usize,
        expected: usize,
    },
    #[error("servo {id}: {cmd} reply {field} is {value}, expected {expected}")]
    BadValue {
        id: u8,
        cmd: Cmd,
        field: &'static str,
        value: u8,
        expected: &'static str,
    },
}

/// One decoded reply. Positions are raw signed units (0.24°/unit; see `units`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply {
    /// The last MOVE_TIME_WRITE's values.
    MoveTime {
        pos_units: u16,
        time_ms: u16,
    },
    /// The preset MOVE_TIME_WAIT_WRITE's values.
    MoveTimeWait {
        pos_units: u16,
        time_ms: u16,
    },
    Id {
        id: u8,
    },
    AngleOffset {
        offset_units: i8,
    },
    AngleLimit {
        min_units: u16,
        max_units: u16,
    },
    VinLimit {
        min_mv: u16,
        max_mv: u16,
    },
    TempMaxLimit {
        temp_c: u8,
    },
    Temp {
        temp_c: u8,
    },
    Vin {
        vin_mv: u16,
    },
    /// Signed: the read angle may be negative.
    Pos {
        pos_units: i16,
    },
    /// Mode and the speed last set (the speed may be non-zero in servo mode).
    MotorMode {
        motor: bool,
        speed: i16,
        /// The byte between mode and speed, which the doc says is 0. Servos are not strict about
        /// it, so any value is accepted; it is kept so the frame re-encodes byte for byte.
        unused: u8,
    },
    LoadOrUnload {
        loaded: bool,
    },
    LedCtrl {
        on: bool,
    },
    LedError {
        faults: FaultMask,
    },
}

fn u16_at(p: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([p[i], p[i + 1]])
}

impl Reply {
    pub fn cmd(&self) -> Cmd {
        match self {
            Reply::MoveTime { .. } => Cmd::MoveTimeRead,
            Reply::MoveTimeWait { .. } => Cmd::MoveTimeWaitRead,
            Reply::Id { .. } => Cmd::IdRead,
            Reply::AngleOffset { .. } => Cmd::AngleOffsetRead,
            Reply::AngleLimit { .. } => Cmd::AngleLimitRead,
            Reply::VinLimit { .. } => Cmd::VinLimitRead,
            Reply::TempMaxLimit { .. } => Cmd::TempMaxLimitRead,
            Reply::Temp { .. } => Cmd::TempRead,
            Reply::Vin { .. } => Cmd::VinRead,
            Reply::Pos { .. } => Cmd::PosRead,
            Reply::MotorMode { .. } => Cmd::MotorModeRead,
            Reply::LoadOrUnload { .. } => Cmd::LoadOrUnloadRead,
            Reply::LedCtrl { .. } => Cmd::LedCtrlRead,
            Reply::LedError { .. } => Cmd::LedErrorRead,
        }
    }

    /// The reply a frame carries.
    pub fn parse(frame: &Frame) -> Result<Reply, ReplyError> {
        let id = frame.id();
        let cmd = frame.cmd().ok_or(ReplyError::UnknownCmd {
            id,
            cmd: frame.cmd_byte(),
        })?;
        let expected = cmd.reply_params().ok_or(ReplyError::NotARead { id, cmd })?;
        let p = frame.params();
        if p.len() != expected {
            return Err(ReplyError::WrongParamCount {
                id,
                cmd,
                got: p.len(),
                expected,
            });
        }
        let flag = |field: &'static str, v: u8| match v {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(ReplyError::BadValue {
                id,
                cmd,
                field,
                value,
                expected: "0 or 1",
            }),
        };
        Ok(match cmd {
            Cmd::MoveTimeRead => Reply::MoveTime {
                pos_units: u16_at(p, 0),
                time_ms: u16_at(p, 2),
            },
            Cmd::MoveTimeWaitRead => Reply::MoveTimeWait {
                pos_units: u16_at(p, 0),
                time_ms: u16_at(p, 2),
            },
            Cmd::IdRead => Reply::Id { id: p[0] },
            Cmd::AngleOffsetRead => Reply::AngleOffset {
                offset_units: p[0] as i8,
            },
            Cmd::AngleLimitRead => Reply::AngleLimit {
                min_units: u16_at(p, 0),
                max_units: u16_at(p, 2),
            },
            // The doc's "6500~10000mv … default 6500v" text is an erratum; both are u16 mV.
            Cmd::VinLimitRead => Reply::VinLimit {
                min_mv: u16_at(p, 0),
                max_mv: u16_at(p, 2),
            },
            Cmd::TempMaxLimitRead => Reply::TempMaxLimit { temp_c: p[0] },
            Cmd::TempRead => Reply::Temp { temp_c: p[0] },
            Cmd::VinRead => Reply::Vin {
                vin_mv: u16_at(p, 0),
            },
            Cmd::PosRead => Reply::Pos {
                pos_units: i16::from_le_bytes([p[0], p[1]]),
            },
            Cmd::MotorModeRead => Reply::MotorMode {
                motor: flag("mode", p[0])?,
                speed: i16::from_le_bytes([p[2], p[3]]),
                unused: p[1],
            },
            Cmd::LoadOrUnloadRead => Reply::LoadOrUnload {
                loaded: flag("load flag", p[0])?,
            },
            Cmd::LedCtrlRead => Reply::LedCtrl {
                on: !flag("LED flag", p[0])?,
            },
            Cmd::LedErrorRead => {
                if p[0] > FaultMask::ALL.bits() {
                    return Err(ReplyError::BadValue {
                        id,
                        cmd,
                        field: "fault mask",
                        value: p[0],
                        expected: "0..=7",
                    });
                }
                Reply::LedError {
                    faults: FaultMask::from_bits(p[0]),
                }
            }
            _ => return Err(ReplyError::NotARead { id, cmd }),
        })
    }

    /// The frame servo `id` sends with this reply.
    pub fn encode(&self, id: u8) -> Option<Frame> {
        let mut p = [0u8; 4];
        let n = match *self {
            Reply::MoveTime { pos_units, time_ms } | Reply::MoveTimeWait { pos_units, time_ms } => {
                p[..2].copy_from_slice(&pos_units.to_le_bytes());
                p[2..].copy_from_slice(&time_ms.to_le_bytes());
                4
            }
            Reply::AngleLimit {
                min_units: a,
                max_units: b,
            }
            | Reply::VinLimit {
                min_mv: a,
                max_mv: b,
            } => {
                p[..2].copy_from_slice(&a.to_le_bytes());
                p[2..].copy_from_slice(&b.to_le_bytes());
                4
            }
            Reply::MotorMode {
                motor,
                speed,
                unused,
            } => {
                p[0] = u8::from(motor);
                p[1] = unused;
                p[2..].copy_from_slice(&speed.to_le_bytes());
                4
            }
            Reply::Vin { vin_mv } => {
                p[..2].copy_from_slice(&vin_mv.to_le_bytes());
                2
            }
            Reply::Pos { pos_units } => {
                p[..2].copy_from_slice(&pos_units.to_le_bytes());
                2
            }
            Reply::Id { id } => {
                p[0] = id;
                1
            }
            Reply::AngleOffset { offset_units } => {
                p[0] = offset_units as u8;
                1
            }
            Reply::TempMaxLimit { temp_c } | Reply::Temp { temp_c } => {
                p[0] = temp_c;
                1
            }
            Reply::LoadOrUnload { loaded } => {
                p[0] = u8::from(loaded);
                1
            }
            Reply::LedCtrl { on } => {
                p[0] = u8::from(!on);
                1
            }
            Reply::LedError { faults } => {
                p[0] = faults.bits();
                1
            }
        };
        Frame::new(id, self.cmd() as u8, &p[..n])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(bytes: &[u8]) -> Frame {
        Frame::new(bytes[2], bytes[4], &bytes[5..bytes.len() - 1]).unwrap()
    }

    #[test]
    fn reference_reply_vectors() {
        let pos = [0x55, 0x55, 0x01, 0x05, 0x1C, 0xFB, 0xFF, 0xE3];
        assert_eq!(
            Reply::parse(&frame(&pos)).unwrap(),
            Reply::Pos { pos_units: -5 }
        );
        assert_eq!(
            Reply::Pos { pos_units: -5 }.encode(1).unwrap().encode(),
            pos
        );
        let vin = [0x55, 0x55, 0x01, 0x05, 0x1B, 0xE8, 0x1C, 0xDA];
        assert_eq!(
            Reply::parse(&frame(&vin)).unwrap(),
            Reply::Vin { vin_mv: 7400 }
        );
        assert_eq!(Reply::Vin { vin_mv: 7400 }.encode(1).unwrap().encode(), vin);
    }

    #[test]
    fn reply_lengths_match_the_table() {
        // Replies are 7 (1 param), 8 (2 params) or 10 (4 params) bytes on the wire.
        for cmd in Cmd::ALL {
            if let Some(n) = cmd.reply_params() {
                assert!([1, 2, 4].contains(&n), "{cmd}");
            }
        }
    }

    #[test]
    fn errors_name_servo_command_and_value() {
        let short = Frame::new(2, 28, &[0x10]).unwrap();
        assert_eq!(
            Reply::parse(&short).unwrap_err().to_string(),
            "servo 2: POS_READ reply has 1 parameter bytes, expected 2"
        );
        let load = Frame::new(3, 32, &[2]).unwrap();
        assert_eq!(
            Reply::parse(&load).unwrap_err().to_string(),
            "servo 3: LOAD_OR_UNLOAD_READ reply load flag is 2, expected 0 or 1"
        );
        let write = Frame::new(1, 1, &[0, 0, 0, 0]).unwrap();
        assert_eq!(
            Reply::parse(&write).unwrap_err().to_string(),
            "servo 1: MOVE_TIME_WRITE is a write, which has no reply"
        );
        let gap = Frame::new(1, 5, &[]).unwrap();
        assert_eq!(
            Reply::parse(&gap).unwrap_err().to_string(),
            "servo 1: command byte 5 in reply is not in the LX command table"
        );
    }

    #[test]
    fn motor_mode_reply_with_a_non_zero_unused_byte_is_accepted() {
        // Mode 1 (motor), unused byte 0x7F, speed -500: the doc says the second byte is 0, but
        // servos are not strict there, and rejecting the reply would make the mode unreadable.
        let f = Frame::new(4, 30, &[0x01, 0x7F, 0x0C, 0xFE]).unwrap();
        let r = Reply::parse(&f).unwrap();
        assert_eq!(
            r,
            Reply::MotorMode {
                motor: true,
                speed: -500,
                unused: 0x7F
            }
        );
        assert_eq!(r.encode(4), Some(f));
        // The mode byte is still judged: it selects what the speed means.
        let bad_mode = Frame::new(4, 30, &[0x02, 0x00, 0x00, 0x00]).unwrap();
        assert_eq!(
            Reply::parse(&bad_mode).unwrap_err().to_string(),
            "servo 4: OR_MOTOR_MODE_READ reply mode is 2, expected 0 or 1"
        );
    }

    #[test]
    fn every_reply_round_trips() {
        let all = [
            Reply::MoveTime {
                pos_units: 1200,
                time_ms: 7,
            },
            Reply::MoveTimeWait {
                pos_units: 0,
                time_ms: 65535,
            },
            Reply::Id { id: 9 },
            Reply::AngleOffset { offset_units: -3 },
            Reply::AngleLimit {
                min_units: 0,
                max_units: 1000,
            },
            Reply::VinLimit {
                min_mv: 6500,
                max_mv: 10_000,
            },
            Reply::TempMaxLimit { temp_c: 85 },
            Reply::Temp { temp_c: 41 },
            Reply::Vin { vin_mv: 8123 },
            Reply::Pos { pos_units: -32768 },
            Reply::MotorMode {
                motor: false,
                speed: -12,
                unused: 0,
            },
            Reply::LoadOrUnload { loaded: true },
            Reply::LedCtrl { on: true },
            Reply::LedError {
                faults: FaultMask::LOCKED_ROTOR.union(FaultMask::OVER_TEMPERATURE),
            },
        ];
        for r in all {
            let f = r.encode(5).unwrap();
            assert_eq!(Some(f.params().len()), r.cmd().reply_params());
            assert_eq!(Reply::parse(&f).unwrap(), r);
        }
    }
}
