//! Async shells over the sans-IO codecs: they own a port (anything `AsyncRead + AsyncWrite`,
//! a real serial port in production, a pty in tests), move bytes between it and a decoder, and
//! add what needs a clock: per-request timeouts, retries, staleness.

mod gy53_reader;
mod lx_bus;
mod lx_commands;
mod lx_stats;
mod read_now;
mod serial;

pub use crate::lx::TimeoutError;
pub use gy53_reader::{Gy53Config, Gy53Error, Gy53Reader, Gy53Stats};
pub use lx_bus::{BusConfig, BusError, BusStats, Echo, LxBus, ServoStats};
pub use lx_commands::{AngleLimits, ModeReading};
pub use serial::{open_gy53_port, open_lx_port, OpenError, GY53_BAUD, LX_BAUD};
