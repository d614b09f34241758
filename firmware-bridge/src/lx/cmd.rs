//! The LX command numbers and their frame lengths, from the reference's command table
//! (`devices.md` §1, \[LXPDF\] Table 2/4). Errata honoured: ANGLE_OFFSET_READ is 19 (not 9) with
//! request Length 3 and reply Length 4.

use std::fmt;

/// One LX command number. A reply carries the same number as the read that asked for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Cmd {
    MoveTimeWrite = 1,
    MoveTimeRead = 2,
    MoveTimeWaitWrite = 7,
    MoveTimeWaitRead = 8,
    MoveStart = 11,
    MoveStop = 12,
    IdWrite = 13,
    IdRead = 14,
    AngleOffsetAdjust = 17,
    AngleOffsetWrite = 18,
    AngleOffsetRead = 19,
    AngleLimitWrite = 20,
    AngleLimitRead = 21,
    VinLimitWrite = 22,
    VinLimitRead = 23,
    TempMaxLimitWrite = 24,
    TempMaxLimitRead = 25,
    TempRead = 26,
    VinRead = 27,
    PosRead = 28,
    MotorModeWrite = 29,
    MotorModeRead = 30,
    LoadOrUnloadWrite = 31,
    LoadOrUnloadRead = 32,
    LedCtrlWrite = 33,
    LedCtrlRead = 34,
    LedErrorWrite = 35,
    LedErrorRead = 36,
}

impl Cmd {
    pub const ALL: [Cmd; 28] = [
        Cmd::MoveTimeWrite,
        Cmd::MoveTimeRead,
        Cmd::MoveTimeWaitWrite,
        Cmd::MoveTimeWaitRead,
        Cmd::MoveStart,
        Cmd::MoveStop,
        Cmd::IdWrite,
        Cmd::IdRead,
        Cmd::AngleOffsetAdjust,
        Cmd::AngleOffsetWrite,
        Cmd::AngleOffsetRead,
        Cmd::AngleLimitWrite,
        Cmd::AngleLimitRead,
        Cmd::VinLimitWrite,
        Cmd::VinLimitRead,
        Cmd::TempMaxLimitWrite,
        Cmd::TempMaxLimitRead,
        Cmd::TempRead,
        Cmd::VinRead,
        Cmd::PosRead,
        Cmd::MotorModeWrite,
        Cmd::MotorModeRead,
        Cmd::LoadOrUnloadWrite,
        Cmd::LoadOrUnloadRead,
        Cmd::LedCtrlWrite,
        Cmd::LedCtrlRead,
        Cmd::LedErrorWrite,
        Cmd::LedErrorRead,
    ];

    /// The command with this number; `None` for the gaps (3–6, 9–10, 15–16) and beyond 36.
    pub fn from_u8(value: u8) -> Option<Cmd> {
        Cmd::ALL.iter().copied().find(|c| *c as u8 == value)
    }

    /// The protocol's name without the `SERVO_` prefix, as used in errors (`POS_READ`).
    pub fn name(self) -> &'static str {
        match self {
            Cmd::MoveTimeWrite => "MOVE_TIME_WRITE",
            Cmd::MoveTimeRead => "MOVE_TIME_READ",
            Cmd::MoveTimeWaitWrite => "MOVE_TIME_WAIT_WRITE",
            Cmd::MoveTimeWaitRead => "MOVE_TIME_WAIT_READ",
            Cmd::MoveStart => "MOVE_START",
            Cmd::MoveStop => "MOVE_STOP",
            Cmd::IdWrite => "ID_WRITE",
            Cmd::IdRead => "ID_READ",
            Cmd::AngleOffsetAdjust => "ANGLE_OFFSET_ADJUST",
            Cmd::AngleOffsetWrite => "ANGLE_OFFSET_WRITE",
            Cmd::AngleOffsetRead => "ANGLE_OFFSET_READ",
            Cmd::AngleLimitWrite => "ANGLE_LIMIT_WRITE",
            Cmd::AngleLimitRead => "ANGLE_LIMIT_READ",
            Cmd::VinLimitWrite => "VIN_LIMIT_WRITE",
            Cmd::VinLimitRead => "VIN_LIMIT_READ",
            Cmd::TempMaxLimitWrite => "TEMP_MAX_LIMIT_WRITE",
            Cmd::TempMaxLimitRead => "TEMP_MAX_LIMIT_READ",
            Cmd::TempRead => "TEMP_READ",
            Cmd::VinRead => "VIN_READ",
            Cmd::PosRead => "POS_READ",
            Cmd::MotorModeWrite => "OR_MOTOR_MODE_WRITE",
            Cmd::MotorModeRead => "OR_MOTOR_MODE_READ",
            Cmd::LoadOrUnloadWrite => "LOAD_OR_UNLOAD_WRITE",
            Cmd::LoadOrUnloadRead => "LOAD_OR_UNLOAD_READ",
            Cmd::LedCtrlWrite => "LED_CTRL_WRITE",
            Cmd::LedCtrlRead => "LED_CTRL_READ",
            Cmd::LedErrorWrite => "LED_ERROR_WRITE",
            Cmd::LedErrorRead => "LED_ERROR_READ",
        }
    }

    /// Number of parameter bytes in the request (host → servo).
    pub fn request_params(self) -> usize {
        match self {
            Cmd::MoveTimeWrite
            | Cmd::MoveTimeWaitWrite
            | Cmd::AngleLimitWrite
            | Cmd::VinLimitWrite
            | Cmd::MotorModeWrite => 4,
            Cmd::IdWrite
            | Cmd::AngleOffsetAdjust
            | Cmd::TempMaxLimitWrite
            | Cmd::LoadOrUnloadWrite
            | Cmd::LedCtrlWrite
            | Cmd::LedErrorWrite => 1,
            _ => 0,
        }
    }

    /// Number of parameter bytes in the servo's reply; `None` for writes, which get no reply.
    pub fn reply_params(self) -> Option<usize> {
        match self {
            Cmd::MoveTimeRead
            | Cmd::MoveTimeWaitRead
            | Cmd::AngleLimitRead
            | Cmd::VinLimitRead
            | Cmd::MotorModeRead => Some(4),
            Cmd::VinRead | Cmd::PosRead => Some(2),
            Cmd::IdRead
            | Cmd::AngleOffsetRead
            | Cmd::TempMaxLimitRead
            | Cmd::TempRead
            | Cmd::LoadOrUnloadRead
            | Cmd::LedCtrlRead
            | Cmd::LedErrorRead => Some(1),
            _ => None,
        }
    }

    /// Whether the servo answers this command.
    pub fn is_read(self) -> bool {
        self.reply_params().is_some()
    }
}

impl fmt::Display for Cmd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_round_trip_and_gaps_are_empty() {
        for c in Cmd::ALL {
            assert_eq!(Cmd::from_u8(c as u8), Some(c));
        }
        for gap in [0u8, 3, 4, 5, 6, 9, 10, 15, 16, 37, 0xFF] {
            assert_eq!(Cmd::from_u8(gap), None, "cmd {gap}");
        }
    }

    #[test]
    fn erratum_offset_read_is_19_with_short_frames() {
        assert_eq!(Cmd::AngleOffsetRead as u8, 19);
        assert_eq!(Cmd::AngleOffsetRead.request_params(), 0);
        assert_eq!(Cmd::AngleOffsetRead.reply_params(), Some(1));
    }
}
