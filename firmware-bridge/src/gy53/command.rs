//! Host → GY-53 commands (\[GYPDF\]): three bytes `A5 cmd sum`, sum = (0xA5 + cmd) & 0xFF.
//! Nothing persists across power-down without [`Command::SaveConfig`].

use super::RangeMode;

pub const COMMAND_HEADER: u8 = 0xA5;
pub const COMMAND_LEN: usize = 3;

/// A command the module accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Stream frames continuously (the power-on default).
    ContinuousOutput,
    /// Send one frame per query.
    Query,
    /// Save baud rate, mode and output mode.
    SaveConfig,
    SetMode(RangeMode),
    Baud9600,
    Baud115200,
}

/// Why three bytes are not a GY-53 command.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    #[error("gy53: command is {0} bytes, expected 3")]
    WrongLength(usize),
    #[error("gy53: command starts with 0x{0:02X}, expected 0xA5")]
    BadHeader(u8),
    #[error("gy53: command checksum 0x{got:02X}, expected 0x{expected:02X}")]
    BadChecksum { got: u8, expected: u8 },
    #[error("gy53: command byte 0x{0:02X} is not one the module accepts")]
    Unknown(u8),
}

impl Command {
    pub fn code(self) -> u8 {
        match self {
            Command::ContinuousOutput => 0x45,
            Command::Query => 0x15,
            Command::SaveConfig => 0x25,
            Command::SetMode(m) => 0x50 + m as u8,
            Command::Baud9600 => 0xAE,
            Command::Baud115200 => 0xAF,
        }
    }

    pub fn encode(self) -> [u8; COMMAND_LEN] {
        let c = self.code();
        [COMMAND_HEADER, c, COMMAND_HEADER.wrapping_add(c)]
    }

    pub fn parse(bytes: &[u8]) -> Result<Command, CommandError> {
        let [h, c, s] = *bytes else {
            return Err(CommandError::WrongLength(bytes.len()));
        };
        if h != COMMAND_HEADER {
            return Err(CommandError::BadHeader(h));
        }
        let expected = COMMAND_HEADER.wrapping_add(c);
        if s != expected {
            return Err(CommandError::BadChecksum { got: s, expected });
        }
        Ok(match c {
            0x45 => Command::ContinuousOutput,
            0x15 => Command::Query,
            0x25 => Command::SaveConfig,
            0x50..=0x53 => match RangeMode::from_u8(c - 0x50) {
                Some(m) => Command::SetMode(m),
                None => return Err(CommandError::Unknown(c)),
            },
            0xAE => Command::Baud9600,
            0xAF => Command::Baud115200,
            _ => return Err(CommandError::Unknown(c)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vendor_command_bytes() {
        let table: [(Command, [u8; 3]); 9] = [
            (Command::ContinuousOutput, [0xA5, 0x45, 0xEA]),
            (Command::Query, [0xA5, 0x15, 0xBA]),
            (Command::SaveConfig, [0xA5, 0x25, 0xCA]),
            (Command::SetMode(RangeMode::LongRange), [0xA5, 0x50, 0xF5]),
            (Command::SetMode(RangeMode::Fast), [0xA5, 0x51, 0xF6]),
            (
                Command::SetMode(RangeMode::HighPrecision),
                [0xA5, 0x52, 0xF7],
            ),
            (Command::SetMode(RangeMode::General), [0xA5, 0x53, 0xF8]),
            (Command::Baud9600, [0xA5, 0xAE, 0x53]),
            (Command::Baud115200, [0xA5, 0xAF, 0x54]),
        ];
        for (cmd, bytes) in table {
            assert_eq!(cmd.encode(), bytes, "{cmd:?}");
            assert_eq!(Command::parse(&bytes), Ok(cmd));
        }
    }

    #[test]
    fn bad_commands_are_named() {
        assert_eq!(
            Command::parse(&[0xA5, 0x45, 0xEB]).unwrap_err().to_string(),
            "gy53: command checksum 0xEB, expected 0xEA"
        );
        assert_eq!(
            Command::parse(&[0xA5, 0x46, 0xEB]).unwrap_err().to_string(),
            "gy53: command byte 0x46 is not one the module accepts"
        );
        assert!(Command::parse(&[0xA5]).is_err());
    }
}
