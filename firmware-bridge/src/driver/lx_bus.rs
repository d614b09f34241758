//! `LxBus`: the async transport of one LX servo bus. It empties the port of anything already
//! waiting, sends a request, discards the echo a single-wire half-duplex bus shows of our own
//! bytes, waits for the reply from the right servo with a per-try timeout, and retries; anything
//! else on the wire is counted (for the bus and per servo) and dropped. The typed commands
//! (`move_to`, `read_position`, ...) are in `lx_commands.rs`.
//!
//! The echo: with the 74HC126 or open-drain circuits the host's RX hears its own TX
//! (`devices.md` §1, \[MH\], \[AB\]). Whether a given adapter echoes is not always known, so it is a
//! setting: [`Echo::Expect`] waits for it (and so proves every write reached the wire),
//! [`Echo::Ignore`] does not wait but still drops it when it shows up.
//!
//! Writes are not flushed: on tokio-serial `flush` is `tcdrain`, a blocking call that would
//! stall a reactor thread for the whole wire time (and, on a pty, until the peer reads).
//! `write_all` already hands every byte to the kernel, which sends them in order, so nothing is
//! lost or reordered; what tcdrain used to absorb, the request's time on the wire, is added to
//! each try's deadline instead. The port must therefore pass writes straight to the OS, as
//! serial ports and ptys do; a user-space write buffer (`BufWriter`) would hold requests back.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{timeout_at, Instant};

use super::lx_stats::ServoTable;
pub use super::lx_stats::{BusStats, ServoStats};
use super::read_now::read_now;
use super::serial::LX_BAUD;
pub use crate::lx::{BusConfig, Echo};
use crate::lx::{
    Cmd, CommandError, DecodeError, Decoded, Decoder, Frame, Reply, ReplyError, Request, Step,
    TimeoutError, Transaction, MAX_SERVO_ID,
};

/// Why a bus operation failed.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The port failed: on a vanished port (adapter unplugged, pty master closed) writes give
    /// EIO or ENXIO. See [`BusError::is_link_lost`].
    #[error("servo bus: {0}")]
    Io(#[from] std::io::Error),
    /// Reading gave end of file: the other end of the port is gone.
    #[error("servo bus: the port closed (end of file)")]
    Closed,
    /// No reply (or no echo) on any try; carries the servo id and the tries, see
    /// [`TimeoutError`].
    #[error(transparent)]
    Timeout(#[from] TimeoutError),
    /// The request was refused before anything was sent (an argument out of range, a command
    /// that cannot go to that id).
    #[error("servo {id}: {source}")]
    Command {
        id: u8,
        #[source]
        source: CommandError,
    },
    #[error(transparent)]
    Reply(#[from] ReplyError),
    #[error("servo {old}: set id to {new}, but the servo at {new} reports id {got}")]
    IdNotChanged { old: u8, new: u8, got: u8 },
}

impl BusError {
    /// The port itself is gone or broken: every later request will fail the same way until it
    /// is reopened, so a mission should stop using the arm rather than retry.
    pub fn is_link_lost(&self) -> bool {
        matches!(self, BusError::Io(_) | BusError::Closed)
    }

    /// The servo that did not answer, for a timeout.
    pub fn silent_servo(&self) -> Option<u8> {
        match self {
            BusError::Timeout(t) => Some(t.id()),
            _ => None,
        }
    }
}

/// At most this many stale bytes are drained before a request, so a bus that never stops
/// talking delays a request by a bounded amount instead of starving it.
const DRAIN_LIMIT_BYTES: usize = 4096;

/// Time the kernel needs to shift `n` bytes out at 115200 8N1 (10 bits per byte).
fn wire_time(n: usize) -> Duration {
    Duration::from_micros((n as u64 * 10 * 1_000_000).div_ceil(u64::from(LX_BAUD)))
}

/// One LX bus on any byte port that passes writes straight to the OS (see the module doc).
pub struct LxBus<P> {
    pub(super) port: P,
    cfg: BusConfig,
    decoder: Decoder,
    stats: BusStats,
    servos: ServoTable,
    last_decode_error: Option<DecodeError>,
    buf: [u8; 64],
}

impl<P: AsyncRead + AsyncWrite + Unpin> LxBus<P> {
    pub fn new(port: P, cfg: BusConfig) -> LxBus<P> {
        LxBus {
            port,
            cfg: BusConfig {
                tries: cfg.tries.max(1),
                ..cfg
            },
            decoder: Decoder::new(),
            stats: BusStats::default(),
            servos: ServoTable::default(),
            last_decode_error: None,
            buf: [0; 64],
        }
    }

    pub fn config(&self) -> BusConfig {
        self.cfg
    }

    pub fn stats(&self) -> BusStats {
        BusStats {
            decoder: self.decoder.stats(),
            ..self.stats
        }
    }

    /// The counters of servo `id` (all zero for an id never addressed).
    pub fn servo_stats(&self, id: u8) -> ServoStats {
        self.servos.get(id)
    }

    /// Every id with counters, in id order.
    pub fn all_servo_stats(&self) -> Vec<(u8, ServoStats)> {
        self.servos.all()
    }

    /// The last frame the decoder had to skip, for diagnostics.
    pub fn last_decode_error(&self) -> Option<&DecodeError> {
        self.last_decode_error.as_ref()
    }

    pub fn into_inner(self) -> P {
        self.port
    }

    /// A read that must be answered.
    pub async fn query(&mut self, id: u8, req: Request) -> Result<Reply, BusError> {
        let cmd = req.cmd();
        match self.request(id, req).await? {
            Some(reply) => Ok(reply),
            None => Err(BusError::Command {
                id,
                source: CommandError::NotAllowed {
                    cmd,
                    id,
                    why: "it gets no reply (a write, or a read sent to broadcast)",
                },
            }),
        }
    }

    /// Sends any request; returns the reply for reads addressed to one servo (and ID_READ to
    /// broadcast), `None` for writes. Arguments are checked before anything is sent.
    pub async fn request(&mut self, id: u8, req: Request) -> Result<Option<Reply>, BusError> {
        let mut t = Transaction::new(id, req, self.cfg)
            .map_err(|source| BusError::Command { id, source })?;
        let bytes = t.frame().encode();
        self.stats.requests += 1;
        self.servos.entry(id).requests += 1;
        let result = self.run(&mut t, &bytes).await;
        let ts = t.stats();
        self.stats.retries += u64::from(ts.tries - 1);
        self.stats.echoes += u64::from(ts.echoes);
        self.stats.stale_frames += u64::from(ts.stale_frames);
        let servo = self.servos.entry(id);
        servo.retries += u64::from(ts.tries - 1);
        servo.echo_mismatches += u64::from(ts.echo_mismatches);
        if matches!(result, Ok(Some(_))) {
            servo.replies += 1;
        }
        result
    }

    async fn run(&mut self, t: &mut Transaction, bytes: &[u8]) -> Result<Option<Reply>, BusError> {
        loop {
            // Nothing received before our request can answer it: neither what the decoder
            // holds nor what is still in the OS buffer (a reply that came after its try timed
            // out would otherwise be taken as the answer to this one).
            self.decoder.clear();
            self.drain().await?;
            self.send(bytes).await?;
            if t.is_done_when_sent() {
                return Ok(None);
            }
            let deadline = Instant::now() + self.cfg.timeout + wire_time(bytes.len());
            loop {
                while let Some(got) = self.next_frame(t) {
                    if let Step::Done(reply) = t.on_frame(&got)? {
                        return Ok(reply);
                    }
                }
                match timeout_at(deadline, self.port.read(&mut self.buf)).await {
                    Err(_) => break,
                    Ok(Ok(0)) => return Err(BusError::Closed),
                    Ok(Ok(n)) => self.decoder.push(&self.buf[..n]),
                    Ok(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Ok(Err(e)) => return Err(BusError::Io(e)),
                }
            }
            self.stats.timeouts += 1;
            self.servos.entry(t.id()).timeouts += 1;
            t.on_timeout()?;
        }
    }

    /// Throws away whatever the port has right now, without waiting for more.
    ///
    /// The yield lets the runtime poll its I/O driver first, so bytes that arrived since it
    /// last looked are seen as readable; then reads polled once (see `read_now`) take what is
    /// there. A byte that lands in the microseconds between the two is read after the request
    /// and judged like any other frame (it is dropped unless its id and command match).
    async fn drain(&mut self) -> Result<(), BusError> {
        tokio::task::yield_now().await;
        let mut drained = 0;
        while drained < DRAIN_LIMIT_BYTES {
            match read_now(&mut self.port, &mut self.buf).await {
                None => break,
                Some(Ok(0)) => return Err(BusError::Closed),
                Some(Ok(n)) => drained += n,
                Some(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Some(Err(e)) => return Err(BusError::Io(e)),
            }
        }
        self.stats.drained_bytes += drained as u64;
        Ok(())
    }

    async fn send(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        // No flush: see the module doc.
        self.port.write_all(bytes).await?;
        Ok(())
    }

    fn next_frame(&mut self, t: &mut Transaction) -> Option<Frame> {
        loop {
            match self.decoder.decode() {
                Ok(Decoded::Frame(f)) => return Some(f),
                Ok(Decoded::NeedMore) => return None,
                Err(e) => {
                    self.count_decode_error(&e, t);
                    self.last_decode_error = Some(e);
                }
            }
        }
    }

    fn count_decode_error(&mut self, e: &DecodeError, t: &mut Transaction) {
        if t.on_corrupt_frame() {
            // Where our own bytes should be: a garbled echo (counted by the transaction), not
            // the servo's checksum error.
            return;
        }
        let named = match *e {
            DecodeError::BadChecksum { id, .. } | DecodeError::BadLength { id, .. } => Some(id),
            DecodeError::BadId { .. } => None,
        };
        let id = named.filter(|&id| id <= MAX_SERVO_ID).unwrap_or(t.id());
        self.servos.entry(id).checksum_errors += 1;
    }
}

/// `Reply::parse` picks the variant from the command byte, which `request` matched, so this
/// cannot happen; it is still an error rather than a panic.
pub(super) fn unreachable_reply<T>(id: u8, cmd: Cmd) -> Result<T, BusError> {
    Err(BusError::Command {
        id,
        source: CommandError::NotAllowed {
            cmd,
            id,
            why: "the reply was of another kind",
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_time_at_115200() {
        // 86.8 µs per byte: a 6-byte request is 0.52 ms, a 10-byte one 0.87 ms (devices.md §1).
        assert_eq!(wire_time(6), Duration::from_micros(521));
        assert_eq!(wire_time(10), Duration::from_micros(869));
    }

    #[test]
    fn link_lost_and_silent_servo() {
        let t = BusError::Timeout(TimeoutError::NoReply {
            id: 4,
            cmd: Cmd::PosRead,
            tries: 3,
            timeout_ms: 20,
        });
        assert_eq!(t.silent_servo(), Some(4));
        assert!(!t.is_link_lost());
        assert!(BusError::Closed.is_link_lost());
        assert!(BusError::Io(std::io::Error::other("EIO")).is_link_lost());
    }
}
