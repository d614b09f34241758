//! One request/reply exchange on a half-duplex LX bus, as a sans-IO state machine: it says what
//! to send, is told every frame that arrives and every try that timed out, and decides whether
//! a frame is our own echo, the reply, or something stale. `driver::LxBus` is its I/O shell and
//! owns the clock (one deadline per try).
//!
//! Call order: send [`Transaction::frame`]; if [`Transaction::is_done_when_sent`], stop. Else feed
//! each decoded frame to [`Transaction::on_frame`] until it returns `Done`; when a try's
//! deadline passes call [`Transaction::on_timeout`], which either asks for a resend of the same
//! frame or gives the final error.

use std::time::Duration;

use super::{Cmd, CommandError, Frame, Reply, ReplyError, Request, BROADCAST_ID};

/// Whether the bus repeats our own transmission back to us. With the 74HC126 or open-drain
/// circuits the host's RX hears its own TX (`devices.md` §1, \[MH\], \[AB\]); whether a given USB
/// adapter does is not always known, so it is a setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Echo {
    /// Every request's echo must come back before its reply (and before a write counts as
    /// sent), which also proves the bytes reached the wire.
    #[default]
    Expect,
    /// Do not wait for an echo; drop it if one arrives.
    Ignore,
}

/// Timing of one bus. The servo's turnaround time is unconfirmed; libraries use 10–30 ms with up
/// to 3 tries (`devices.md` §1 "Reply timing"), so tune these on hardware.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BusConfig {
    /// How long one try waits for its echo and reply.
    pub timeout: Duration,
    /// Tries per request (0 counts as 1).
    pub tries: u32,
    pub echo: Echo,
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            timeout: Duration::from_millis(10),
            tries: 3,
            echo: Echo::Expect,
        }
    }
}

/// Every try ran out of time.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TimeoutError {
    #[error("servo {id}: no reply to {cmd} after {tries} tries (timeout {timeout_ms} ms)")]
    NoReply {
        id: u8,
        cmd: Cmd,
        tries: u32,
        timeout_ms: u64,
    },
    #[error(
        "servo {id}: no echo of {cmd} after {tries} tries (timeout {timeout_ms} ms); is the bus connected, and does this adapter echo (set echo to ignore if not)?"
    )]
    NoEcho {
        id: u8,
        cmd: Cmd,
        tries: u32,
        timeout_ms: u64,
    },
}

impl TimeoutError {
    /// The servo that did not answer.
    pub fn id(&self) -> u8 {
        match *self {
            TimeoutError::NoReply { id, .. } | TimeoutError::NoEcho { id, .. } => id,
        }
    }

    /// How many times the request went on the wire.
    pub fn tries(&self) -> u32 {
        match *self {
            TimeoutError::NoReply { tries, .. } | TimeoutError::NoEcho { tries, .. } => tries,
        }
    }
}

/// What a frame did to the exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Keep reading.
    Pending,
    /// Finished: the reply for reads, `None` for writes.
    Done(Option<Reply>),
}

/// Counts of the frames an exchange saw that were not its answer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TransactionStats {
    pub tries: u32,
    pub echoes: u32,
    pub stale_frames: u32,
    /// With [`Echo::Expect`]: tries whose echo did not come back intact, because a corrupt
    /// frame or someone else's frame came where it should have been (a bus collision, a
    /// garbled line). At most one per try.
    pub echo_mismatches: u32,
}

#[derive(Debug, Clone)]
pub struct Transaction {
    id: u8,
    cmd: Cmd,
    frame: Frame,
    wants_reply: bool,
    wants_echo: bool,
    echo_seen: bool,
    mismatch_this_try: bool,
    cfg: BusConfig,
    stats: TransactionStats,
}

impl Transaction {
    pub fn new(id: u8, req: Request, cfg: BusConfig) -> Result<Transaction, CommandError> {
        let frame = req.encode(id)?;
        let cmd = req.cmd();
        // No servo answers a broadcast except ID_READ ([LXPDF] Table 4 note).
        let wants_reply = cmd.is_read() && (id != BROADCAST_ID || cmd == Cmd::IdRead);
        let wants_echo = cfg.echo == Echo::Expect;
        Ok(Transaction {
            id,
            cmd,
            frame,
            wants_reply,
            wants_echo,
            echo_seen: !wants_echo,
            mismatch_this_try: false,
            cfg: BusConfig {
                tries: cfg.tries.max(1),
                ..cfg
            },
            stats: TransactionStats {
                tries: 1,
                ..TransactionStats::default()
            },
        })
    }

    /// The frame to send now (the same one on every try).
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    pub fn cmd(&self) -> Cmd {
        self.cmd
    }

    /// The servo the request is addressed to ([`BROADCAST_ID`] for broadcast).
    pub fn id(&self) -> u8 {
        self.id
    }

    /// With [`Echo::Expect`], whether this try's echo is still to come: anything that arrives
    /// now is where our own bytes should be.
    pub fn awaiting_echo(&self) -> bool {
        !self.echo_seen
    }

    /// The decoder dropped a corrupt frame. Returns `true` when it came where our echo should
    /// have been, so it is our own garbled bytes (counted as an echo mismatch) rather than a
    /// servo's bad reply.
    pub fn on_corrupt_frame(&mut self) -> bool {
        if self.echo_seen {
            return false;
        }
        self.note_echo_mismatch();
        true
    }

    fn note_echo_mismatch(&mut self) {
        if !self.mismatch_this_try {
            self.mismatch_this_try = true;
            self.stats.echo_mismatches += 1;
        }
    }

    /// A write on a bus whose echo is ignored: nothing will come back to wait for.
    pub fn is_done_when_sent(&self) -> bool {
        !self.wants_reply && !self.wants_echo
    }

    pub fn stats(&self) -> TransactionStats {
        self.stats
    }

    /// Classifies one received frame.
    pub fn on_frame(&mut self, got: &Frame) -> Result<Step, ReplyError> {
        if *got == self.frame {
            self.stats.echoes += 1;
            self.echo_seen = true;
            if !self.wants_reply {
                return Ok(Step::Done(None));
            }
            return Ok(Step::Pending);
        }
        // Both id and command must match: a late reply to an earlier request for another servo,
        // or for another read of this one, must not answer this one.
        let ours =
            got.cmd_byte() == self.cmd as u8 && (got.id() == self.id || self.id == BROADCAST_ID);
        // A reply cannot precede the echo of its request, so before the echo it is stale.
        if self.wants_reply && self.echo_seen && ours {
            return Ok(Step::Done(Some(Reply::parse(got)?)));
        }
        if !self.echo_seen {
            self.note_echo_mismatch();
        }
        self.stats.stale_frames += 1;
        Ok(Step::Pending)
    }

    /// A try's deadline passed: `Ok(())` means send [`Transaction::frame`] again.
    pub fn on_timeout(&mut self) -> Result<(), TimeoutError> {
        if self.stats.tries < self.cfg.tries {
            self.stats.tries += 1;
            self.echo_seen = !self.wants_echo;
            self.mismatch_this_try = false;
            return Ok(());
        }
        let (id, cmd, tries) = (self.id, self.cmd, self.cfg.tries);
        let timeout_ms = self.cfg.timeout.as_millis() as u64;
        Err(if self.echo_seen {
            TimeoutError::NoReply {
                id,
                cmd,
                tries,
                timeout_ms,
            }
        } else {
            TimeoutError::NoEcho {
                id,
                cmd,
                tries,
                timeout_ms,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lx::Position;

    fn pos_reply(id: u8, units: i16) -> Frame {
        Reply::Pos { pos_units: units }.encode(id).unwrap()
    }

    #[test]
    fn echo_then_reply() {
        let mut t = Transaction::new(2, Request::PosRead, BusConfig::default()).unwrap();
        let echo = *t.frame();
        // A reply before our echo is a leftover from an earlier exchange.
        assert_eq!(t.on_frame(&pos_reply(2, 1)), Ok(Step::Pending));
        assert_eq!(t.on_frame(&echo), Ok(Step::Pending));
        assert_eq!(t.on_frame(&pos_reply(3, 7)), Ok(Step::Pending)); // another servo
        assert_eq!(
            t.on_frame(&pos_reply(2, 250)),
            Ok(Step::Done(Some(Reply::Pos { pos_units: 250 })))
        );
        let s = t.stats();
        assert_eq!((s.tries, s.echoes, s.stale_frames), (1, 1, 2));
        // Only the frame before our echo was where the echo should have been.
        assert_eq!(s.echo_mismatches, 1);
    }

    #[test]
    fn a_garbled_echo_is_one_echo_mismatch_per_try() {
        let mut t = Transaction::new(1, Request::PosRead, BusConfig::default()).unwrap();
        // The echo fails its checksum, then the servo's reply comes while the echo is still
        // missing: one collision, counted once, and the reply is not trusted.
        assert!(t.on_corrupt_frame());
        assert_eq!(t.on_frame(&pos_reply(1, 500)), Ok(Step::Pending));
        t.on_timeout().unwrap();
        let echo = *t.frame();
        t.on_frame(&echo).unwrap();
        // After the echo, a corrupt frame is the servo's, not ours.
        assert!(!t.on_corrupt_frame());
        assert_eq!(t.stats().echo_mismatches, 1);
        let ignore = BusConfig {
            echo: Echo::Ignore,
            ..BusConfig::default()
        };
        let mut t = Transaction::new(1, Request::PosRead, ignore).unwrap();
        assert!(!t.on_corrupt_frame());
    }

    #[test]
    fn a_late_reply_is_taken_only_when_id_and_command_both_match() {
        for echo in [Echo::Expect, Echo::Ignore] {
            let cfg = BusConfig {
                echo,
                ..BusConfig::default()
            };
            let mut t = Transaction::new(2, Request::PosRead, cfg).unwrap();
            let own = *t.frame();
            t.on_frame(&own).unwrap();
            // Late replies to earlier requests: the same command from another servo, another
            // command from the same servo, and both different.
            let late = [
                pos_reply(5, 111),
                Reply::Vin { vin_mv: 7400 }.encode(2).unwrap(),
                Reply::Temp { temp_c: 40 }.encode(7).unwrap(),
            ];
            for f in &late {
                assert_eq!(t.on_frame(f), Ok(Step::Pending), "{echo:?} {f:?}");
            }
            assert_eq!(
                t.on_frame(&pos_reply(2, 250)),
                Ok(Step::Done(Some(Reply::Pos { pos_units: 250 })))
            );
            let s = t.stats();
            assert_eq!((s.stale_frames, s.echo_mismatches), (3, 0), "{echo:?}");
        }
    }

    #[test]
    fn echo_ignored_still_drops_the_echo() {
        let cfg = BusConfig {
            echo: Echo::Ignore,
            ..BusConfig::default()
        };
        let mut t = Transaction::new(1, Request::VinRead, cfg).unwrap();
        let echo = *t.frame();
        assert_eq!(t.on_frame(&echo), Ok(Step::Pending));
        let vin = Reply::Vin { vin_mv: 7400 }.encode(1).unwrap();
        assert_eq!(
            t.on_frame(&vin),
            Ok(Step::Done(Some(Reply::Vin { vin_mv: 7400 })))
        );
        let w = Request::MoveTimeWrite {
            pos: Position::CENTRE,
            time_ms: 0,
        };
        assert!(Transaction::new(1, w, cfg).unwrap().is_done_when_sent());
    }

    #[test]
    fn a_write_is_done_when_its_echo_returns() {
        let w = Request::LoadOrUnloadWrite { loaded: true };
        let mut t = Transaction::new(1, w, BusConfig::default()).unwrap();
        assert!(!t.is_done_when_sent());
        let echo = *t.frame();
        assert_eq!(t.on_frame(&echo), Ok(Step::Done(None)));
    }

    #[test]
    fn retries_then_names_what_was_missing() {
        let mut t = Transaction::new(9, Request::PosRead, BusConfig::default()).unwrap();
        let echo = *t.frame();
        for _ in 0..2 {
            t.on_frame(&echo).unwrap();
            t.on_timeout().unwrap();
        }
        t.on_frame(&echo).unwrap();
        let e = t.on_timeout().unwrap_err();
        assert_eq!(
            e.to_string(),
            "servo 9: no reply to POS_READ after 3 tries (timeout 10 ms)"
        );
        let mut silent = Transaction::new(4, Request::MoveStop, BusConfig::default()).unwrap();
        silent.on_timeout().unwrap();
        silent.on_timeout().unwrap();
        let e = silent.on_timeout().unwrap_err();
        assert!(matches!(
            e,
            TimeoutError::NoEcho {
                id: 4,
                tries: 3,
                ..
            }
        ));
        assert_eq!((e.id(), e.tries()), (4, 3));
    }

    #[test]
    fn broadcast_id_read_takes_any_servo_and_other_broadcast_reads_get_none() {
        let mut t = Transaction::new(BROADCAST_ID, Request::IdRead, BusConfig::default()).unwrap();
        let echo = *t.frame();
        t.on_frame(&echo).unwrap();
        let r = Reply::Id { id: 6 }.encode(6).unwrap();
        assert_eq!(t.on_frame(&r), Ok(Step::Done(Some(Reply::Id { id: 6 }))));
        let mut b = Transaction::new(BROADCAST_ID, Request::PosRead, BusConfig::default()).unwrap();
        let echo = *b.frame();
        assert_eq!(b.on_frame(&echo), Ok(Step::Done(None)));
    }

    #[test]
    fn a_malformed_reply_is_an_error_naming_the_servo() {
        let mut t = Transaction::new(3, Request::LoadOrUnloadRead, BusConfig::default()).unwrap();
        let echo = *t.frame();
        t.on_frame(&echo).unwrap();
        let bad = Frame::new(3, Cmd::LoadOrUnloadRead as u8, &[9]).unwrap();
        assert_eq!(
            t.on_frame(&bad).unwrap_err().to_string(),
            "servo 3: LOAD_OR_UNLOAD_READ reply load flag is 9, expected 0 or 1"
        );
    }

    #[test]
    fn bus_transcript_at_every_chunk_size() {
        // What RX hears on a half-duplex bus for POS_READ to servo 1: a leftover VIN reply, line
        // noise, our own request, then the reference POS reply (pos −5).
        let mut rx = vec![0x55, 0x55, 0x01, 0x05, 0x1B, 0xE8, 0x1C, 0xDA, 0x00, 0x55];
        rx.extend_from_slice(&[0x55, 0x55, 0x01, 0x03, 0x1C, 0xDF]);
        rx.extend_from_slice(&[0x55, 0x55, 0x01, 0x05, 0x1C, 0xFB, 0xFF, 0xE3]);
        for chunk in 1..=rx.len() {
            let mut t = Transaction::new(1, Request::PosRead, BusConfig::default()).unwrap();
            let mut d = crate::lx::Decoder::new();
            let mut done = None;
            let mut errors = 0;
            for c in rx.chunks(chunk) {
                d.push(c);
                loop {
                    match d.decode() {
                        Ok(crate::lx::Decoded::Frame(f)) => {
                            if let Step::Done(r) = t.on_frame(&f).unwrap() {
                                done = Some(r);
                            }
                        }
                        Ok(crate::lx::Decoded::NeedMore) => break,
                        Err(_) => errors += 1,
                    }
                }
            }
            let want = Some(Some(Reply::Pos { pos_units: -5 }));
            assert_eq!(done, want, "chunk {chunk}");
            let s = t.stats();
            assert_eq!(
                (s.echoes, s.stale_frames, errors),
                (1, 1, 1),
                "chunk {chunk}"
            );
        }
    }
}
