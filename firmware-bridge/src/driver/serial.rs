//! Opening the devices' real serial ports with their wire settings: the LX bus at 115200 8N1
//! (\[LXPDF\] §2), the GY-53 at 9600 8N1 by default (115200 selectable, \[GYPDF\]).

use tokio_serial::{DataBits, FlowControl, Parity, SerialPortBuilderExt, SerialStream, StopBits};

pub const LX_BAUD: u32 = 115_200;
pub const GY53_BAUD: u32 = 9_600;

/// A port that would not open, with the device, path and settings it was opened for.
#[derive(Debug, thiserror::Error)]
#[error("{device}: cannot open {path} at {baud} 8N1: {source}")]
pub struct OpenError {
    pub device: &'static str,
    pub path: String,
    pub baud: u32,
    #[source]
    pub source: tokio_serial::Error,
}

fn open(device: &'static str, path: &str, baud: u32) -> Result<SerialStream, OpenError> {
    tokio_serial::new(path, baud)
        .data_bits(DataBits::Eight)
        .parity(Parity::None)
        .stop_bits(StopBits::One)
        .flow_control(FlowControl::None)
        .open_native_async()
        .map_err(|source| OpenError {
            device,
            path: path.to_string(),
            baud,
            source,
        })
}

/// The LX servo bus at 115200 8N1. Must be called inside a tokio runtime.
pub fn open_lx_port(path: &str) -> Result<SerialStream, OpenError> {
    open("servo bus", path, LX_BAUD)
}

/// The GY-53 port at `baud` (normally [`GY53_BAUD`]), 8N1. Must be called inside a tokio runtime.
pub fn open_gy53_port(path: &str, baud: u32) -> Result<SerialStream, OpenError> {
    open("gy53", path, baud)
}
