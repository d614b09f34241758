//! `LxBus`: the async driver of one LX servo bus. It sends a request, discards the echo a
//! single-wire half-duplex bus shows of our own bytes, waits for the reply from the right servo
//! with a per-try timeout, and retries; anything else on the wire is counted and dropped.
//!
//! The echo: with the 74HC126 or open-drain circuits the host's RX hears its own TX
//! (`devices.md` §1, \[MH\], \[AB\]). Whether a given adapter echoes is not always known, so it is a
//! setting: [`Echo::Expect`] waits for it (and so proves every write reached the wire),
//! [`Echo::Ignore`] does not wait but still drops it when it shows up.

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{timeout_at, Instant};

pub use crate::lx::{BusConfig, Echo};
use crate::lx::{
    Cmd, CommandError, DecodeError, Decoded, Decoder, DecoderStats, Frame, Position, Reply,
    ReplyError, Request, Step, TimeoutError, Transaction, MAX_SERVO_ID,
};

/// Why a bus operation failed.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("servo bus: {0}")]
    Io(#[from] std::io::Error),
    #[error("servo bus: the port closed (end of file)")]
    Closed,
    /// No reply (or no echo) on any try; see [`TimeoutError`].
    #[error(transparent)]
    Timeout(#[from] TimeoutError),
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

/// Counters of what the driver saw, for link-quality reporting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    pub requests: u64,
    /// Tries beyond the first.
    pub retries: u64,
    /// Tries that ran out of time.
    pub timeouts: u64,
    pub echoes: u64,
    /// Well-formed frames that were neither our echo nor the reply we waited for.
    pub stale_frames: u64,
    pub decoder: DecoderStats,
}

/// One LX bus on any byte port.
pub struct LxBus<P> {
    port: P,
    cfg: BusConfig,
    decoder: Decoder,
    stats: BusStats,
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

    /// The last frame the decoder had to skip, for diagnostics.
    pub fn last_decode_error(&self) -> Option<&DecodeError> {
        self.last_decode_error.as_ref()
    }

    pub fn into_inner(self) -> P {
        self.port
    }

    /// Moves servo `id` to `pos`, arriving after `time_ms`.
    pub async fn move_to(&mut self, id: u8, pos: Position, time_ms: u16) -> Result<(), BusError> {
        self.request(id, Request::MoveTimeWrite { pos, time_ms })
            .await
            .map(|_| ())
    }

    /// The position of servo `id` in signed units (0.24°/unit; see `lx::units` to convert).
    pub async fn read_position(&mut self, id: u8) -> Result<i16, BusError> {
        match self.query(id, Request::PosRead).await? {
            Reply::Pos { pos_units } => Ok(pos_units),
            _ => unreachable_reply(id, Cmd::PosRead),
        }
    }

    /// The supply voltage at servo `id`, in mV.
    pub async fn read_vin(&mut self, id: u8) -> Result<u16, BusError> {
        match self.query(id, Request::VinRead).await? {
            Reply::Vin { vin_mv } => Ok(vin_mv),
            _ => unreachable_reply(id, Cmd::VinRead),
        }
    }

    /// The temperature of servo `id`, in °C.
    pub async fn read_temp(&mut self, id: u8) -> Result<u8, BusError> {
        match self.query(id, Request::TempRead).await? {
            Reply::Temp { temp_c } => Ok(temp_c),
            _ => unreachable_reply(id, Cmd::TempRead),
        }
    }

    /// Torque on (`true`) or off for servo `id`.
    pub async fn set_loaded(&mut self, id: u8, loaded: bool) -> Result<(), BusError> {
        self.request(id, Request::LoadOrUnloadWrite { loaded })
            .await
            .map(|_| ())
    }

    /// The ids among `ids` that answer ID_READ. A silent id is absent, not an error; a bus that
    /// shows no echo at all is.
    pub async fn scan(&mut self, ids: impl IntoIterator<Item = u8>) -> Result<Vec<u8>, BusError> {
        let mut found = Vec::new();
        for id in ids {
            match self.query(id, Request::IdRead).await {
                Ok(_) => found.push(id),
                Err(BusError::Timeout(TimeoutError::NoReply { .. })) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(found)
    }

    /// Renumbers servo `old` to `new` (saved in the servo) and checks that `new` answers with it.
    /// Refuses broadcast, which would renumber every servo on the bus.
    pub async fn set_id(&mut self, old: u8, new: u8) -> Result<(), BusError> {
        if old > MAX_SERVO_ID {
            return Err(BusError::Command {
                id: old,
                source: CommandError::NotAllowed {
                    cmd: Cmd::IdWrite,
                    id: old,
                    why: "set_id needs the id of one servo, and broadcast would renumber every servo on the bus",
                },
            });
        }
        self.request(old, Request::IdWrite { new_id: new }).await?;
        match self.query(new, Request::IdRead).await? {
            Reply::Id { id } if id == new => Ok(()),
            Reply::Id { id } => Err(BusError::IdNotChanged { old, new, got: id }),
            _ => unreachable_reply(new, Cmd::IdRead),
        }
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
    /// broadcast), `None` for writes.
    pub async fn request(&mut self, id: u8, req: Request) -> Result<Option<Reply>, BusError> {
        let mut t = Transaction::new(id, req, self.cfg)
            .map_err(|source| BusError::Command { id, source })?;
        let bytes = t.frame().encode();
        self.stats.requests += 1;
        let result = self.run(&mut t, &bytes).await;
        let ts = t.stats();
        self.stats.retries += u64::from(ts.tries - 1);
        self.stats.echoes += u64::from(ts.echoes);
        self.stats.stale_frames += u64::from(ts.stale_frames);
        result
    }

    async fn run(&mut self, t: &mut Transaction, bytes: &[u8]) -> Result<Option<Reply>, BusError> {
        loop {
            // Nothing received before our request can answer it.
            self.decoder.clear();
            self.send(bytes).await?;
            if t.is_done_when_sent() {
                return Ok(None);
            }
            let deadline = Instant::now() + self.cfg.timeout;
            loop {
                while let Some(got) = self.next_frame() {
                    if let Step::Done(reply) = t.on_frame(&got)? {
                        return Ok(reply);
                    }
                }
                match timeout_at(deadline, self.port.read(&mut self.buf)).await {
                    Err(_) => break,
                    Ok(Ok(0)) => return Err(BusError::Closed),
                    Ok(Ok(n)) => self.decoder.push(&self.buf[..n]),
                    Ok(Err(e)) => return Err(BusError::Io(e)),
                }
            }
            self.stats.timeouts += 1;
            t.on_timeout()?;
        }
    }

    async fn send(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.port.write_all(bytes).await?;
        self.port.flush().await?;
        Ok(())
    }

    fn next_frame(&mut self) -> Option<Frame> {
        loop {
            match self.decoder.decode() {
                Ok(Decoded::Frame(f)) => return Some(f),
                Ok(Decoded::NeedMore) => return None,
                Err(e) => self.last_decode_error = Some(e),
            }
        }
    }
}

/// `Reply::parse` picks the variant from the command byte, which `request` matched, so this
/// cannot happen; it is still an error rather than a panic.
fn unreachable_reply<T>(id: u8, cmd: Cmd) -> Result<T, BusError> {
    Err(BusError::Command {
        id,
        source: CommandError::NotAllowed {
            cmd,
            id,
            why: "the reply was of another kind",
        },
    })
}
