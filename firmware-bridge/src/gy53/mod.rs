//! The GY-53 (VL53L0X with an on-board MCU) UART protocol: 9600 8N1 by default, continuous
//! 8-byte distance frames out, 3-byte commands in (`shared/reference/devices.md` §3). Sans-IO;
//! `driver::Gy53Reader` is the async shell.

mod command;
mod frame;

pub use command::{Command, CommandError, COMMAND_HEADER, COMMAND_LEN};
pub use frame::{
    sum, DecodeError, Decoded, Decoder, DecoderStats, Measurement, RangeMode, DISTANCE_DATA_LEN,
    FRAME_LEN, HEADER, TYPE_DISTANCE,
};
