//! `Gy53Reader`: the async reader of a GY-53 in continuous-output mode. It streams distances,
//! drops (and counts, in [`Gy53Stats::decoder`]) corrupt frames and noise, resyncing on the next
//! header, and calls the sensor stale when no good frame arrives within the configured time, so
//! a dead cable is an error rather than a hang.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{timeout_at, Instant};

use crate::gy53::{Command, DecodeError, Decoded, Decoder, DecoderStats, Measurement};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Gy53Config {
    /// With no good frame for this long, [`Gy53Reader::next`] fails. High-precision mode (the
    /// default) updates every ~200 ms, so the default allows several missed frames.
    pub stale_after: Duration,
}

impl Default for Gy53Config {
    fn default() -> Self {
        Gy53Config {
            stale_after: Duration::from_millis(1000),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Gy53Error {
    #[error("gy53: {0}")]
    Io(#[from] std::io::Error),
    #[error("gy53: the port closed (end of file)")]
    Closed,
    #[error("gy53: no distance frame for {waited_ms} ms")]
    Stale { waited_ms: u64 },
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Gy53Stats {
    pub measurements: u64,
    pub decoder: DecoderStats,
}

/// Streams [`Measurement`]s from a GY-53 port.
pub struct Gy53Reader<P> {
    port: P,
    cfg: Gy53Config,
    decoder: Decoder,
    last_decode_error: Option<DecodeError>,
    measurements: u64,
    buf: [u8; 64],
}

impl<P: AsyncRead + AsyncWrite + Unpin> Gy53Reader<P> {
    pub fn new(port: P, cfg: Gy53Config) -> Gy53Reader<P> {
        Gy53Reader {
            port,
            cfg,
            decoder: Decoder::new(),
            last_decode_error: None,
            measurements: 0,
            buf: [0; 64],
        }
    }

    pub fn stats(&self) -> Gy53Stats {
        Gy53Stats {
            measurements: self.measurements,
            decoder: self.decoder.stats(),
        }
    }

    pub fn last_decode_error(&self) -> Option<&DecodeError> {
        self.last_decode_error.as_ref()
    }

    pub fn into_inner(self) -> P {
        self.port
    }

    /// Sends a command (mode, output mode, baud, save).
    ///
    /// Not flushed: on tokio-serial `flush` is `tcdrain`, which blocks a reactor thread for the
    /// wire time (3 bytes at 9600 baud is 3 ms) or, on a pty, until the peer reads. `write_all`
    /// has already handed the bytes to the kernel, which sends them in order; the module's
    /// answer is awaited through [`Gy53Reader::next`]'s own deadline anyway.
    pub async fn send(&mut self, cmd: Command) -> Result<(), Gy53Error> {
        self.port.write_all(&cmd.encode()).await?;
        Ok(())
    }

    /// The next good measurement.
    pub async fn next(&mut self) -> Result<Measurement, Gy53Error> {
        let deadline = Instant::now() + self.cfg.stale_after;
        loop {
            loop {
                match self.decoder.decode() {
                    Ok(Decoded::Measurement(m)) => {
                        self.measurements += 1;
                        return Ok(m);
                    }
                    Ok(Decoded::NeedMore) => break,
                    Err(e) => self.last_decode_error = Some(e),
                }
            }
            match timeout_at(deadline, self.port.read(&mut self.buf)).await {
                Err(_) => {
                    return Err(Gy53Error::Stale {
                        waited_ms: self.cfg.stale_after.as_millis() as u64,
                    })
                }
                Ok(Ok(0)) => return Err(Gy53Error::Closed),
                Ok(Ok(n)) => self.decoder.push(&self.buf[..n]),
                Ok(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Ok(Err(e)) => return Err(Gy53Error::Io(e)),
            }
        }
    }
}
