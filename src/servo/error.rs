//! The one-line failures of `aerograsp servo`: each names what was wrong (the argument, the
//! port and its OS error, the servo that did not answer) so a bench user can act on it.

use std::fmt;

use firmware_bridge::driver::{BusError, OpenError};

#[derive(Debug)]
pub enum ServoError {
    /// An argument that cannot be right (bad id, position out of range); nothing was sent.
    Arg(String),
    /// The port would not open.
    Open(OpenError),
    /// The bus failed: no reply, a vanished port, an argument the protocol refuses.
    Bus(BusError),
    /// set-id refused to renumber, and why.
    Refused(String),
    /// The runtime could not start.
    Runtime(std::io::Error),
}

impl From<BusError> for ServoError {
    fn from(e: BusError) -> Self {
        ServoError::Bus(e)
    }
}

impl fmt::Display for ServoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ServoError::Arg(msg) | ServoError::Refused(msg) => f.write_str(msg),
            ServoError::Open(e) => {
                write!(f, "cannot open {}: {}", e.path, e.source.description)?;
                f.write_str(open_hint(e.source.kind))
            }
            ServoError::Bus(BusError::Io(e)) => {
                write!(f, "the servo port failed: {e} (was the adapter unplugged?)")
            }
            ServoError::Bus(BusError::Closed) => {
                f.write_str("the servo port closed (was the adapter unplugged?)")
            }
            ServoError::Bus(e) => write!(f, "{e}"),
            ServoError::Runtime(e) => write!(f, "cannot start the async runtime: {e}"),
        }
    }
}

/// What the OS error usually means for a serial port on a bench.
fn open_hint(kind: tokio_serial::ErrorKind) -> &'static str {
    match kind {
        // serialport reports a port another program holds (flock or TIOCEXCL) as NoDevice.
        tokio_serial::ErrorKind::NoDevice => " (port busy: is another program using it?)",
        tokio_serial::ErrorKind::Io(std::io::ErrorKind::NotFound) => {
            " (no such port: is the adapter plugged in?)"
        }
        tokio_serial::ErrorKind::Io(std::io::ErrorKind::PermissionDenied) => {
            " (is this user in the dialout group?)"
        }
        _ => "",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_bridge::driver::TimeoutError;
    use firmware_bridge::lx::Cmd;

    fn open_error(kind: tokio_serial::ErrorKind, what: &str) -> ServoError {
        ServoError::Open(OpenError {
            device: "servo bus",
            path: "/dev/ttyUSB7".into(),
            baud: 115_200,
            source: tokio_serial::Error::new(kind, what),
        })
    }

    #[test]
    fn every_error_is_one_line_naming_what_was_wrong() {
        let missing = open_error(
            tokio_serial::ErrorKind::Io(std::io::ErrorKind::NotFound),
            "No such file or directory",
        );
        assert_eq!(
            missing.to_string(),
            "cannot open /dev/ttyUSB7: No such file or directory (no such port: is the adapter plugged in?)"
        );
        let busy = open_error(
            tokio_serial::ErrorKind::NoDevice,
            "Unable to acquire exclusive lock on serial port",
        );
        assert!(busy
            .to_string()
            .ends_with("(port busy: is another program using it?)"));
        let silent = ServoError::Bus(BusError::Timeout(TimeoutError::NoReply {
            id: 9,
            cmd: Cmd::PosRead,
            tries: 3,
            timeout_ms: 20,
        }));
        assert_eq!(
            silent.to_string(),
            "servo 9: no reply to POS_READ after 3 tries (timeout 20 ms)"
        );
        let gone = ServoError::Bus(BusError::Closed);
        for e in [missing, busy, silent, gone] {
            assert!(!e.to_string().contains('\n'), "{e}");
        }
    }
}
