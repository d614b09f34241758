//! The LX bus-servo protocol (LX-15D, LX-16A, LX-224): 115200 8N1 on one half-duplex wire,
//! frames `55 55 | ID | Length | Cmd | params | Checksum` (`shared/reference/devices.md` §1).
//!
//! Layers, bottom up: [`Frame`] and [`checksum`] (untyped), [`Decoder`] (bytes → frames, with
//! resync), [`Request`] / [`Reply`] (typed, units in names), [`units`] (0..=1000 units ↔
//! degrees/radians), [`Transaction`] (one exchange on the half-duplex bus: echo, reply, retries).
//! Nothing here does I/O; `driver::LxBus` is the async shell.

mod cmd;
mod decode;
mod fault;
mod frame;
mod reply;
mod request;
mod transaction;
pub mod units;

pub use cmd::Cmd;
pub use decode::{DecodeError, Decoded, Decoder, DecoderStats};
pub use fault::FaultMask;
pub use frame::{
    checksum, Frame, BROADCAST_ID, HEADER, MAX_FRAME_LEN, MAX_LENGTH, MAX_PARAMS, MAX_SERVO_ID,
    MIN_LENGTH,
};
pub use reply::{Reply, ReplyError};
pub use request::{CommandError, MotorMode, Request};
pub use transaction::{BusConfig, Echo, Step, TimeoutError, Transaction, TransactionStats};
pub use units::Position;
