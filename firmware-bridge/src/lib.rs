//! Wire protocols of the aerograsp devices' firmware, as sans-IO codecs plus thin async drivers.
//!
//! - [`lx`]: the LX bus-servo protocol (LX-15D, LX-16A, LX-224 share it): typed requests with
//!   their units, typed replies, and a chunk-fed frame decoder that resyncs byte by byte.
//! - [`gy53`]: the GY-53 (VL53L0X) time-of-flight module's UART frames and commands.
//! - [`driver`]: the async shells over any `AsyncRead + AsyncWrite` port: [`driver::LxBus`]
//!   (half-duplex echo handling, per-request timeout and retries) and [`driver::Gy53Reader`],
//!   plus helpers that open real serial ports with the devices' settings.
//!
//! The codecs read no clock and do no I/O, so they are tested on byte streams alone and fuzzed
//! (`fuzz/`); facts about the wire come from `shared/reference/devices.md`.

mod bytequeue;
pub mod driver;
pub mod gy53;
pub mod lx;
