//! Link-quality counters of an LX bus: [`BusStats`] for the whole bus and [`ServoStats`] per
//! servo id, so a report can say which servo (or which cable run) is the bad one.

use std::collections::BTreeMap;

use crate::lx::DecoderStats;

/// Counters of what the driver saw on the whole bus.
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
    /// Bytes already waiting in the port before a request went out (late replies, echoes of
    /// writes nobody waited for, noise), thrown away unread so they cannot answer it.
    pub drained_bytes: u64,
    pub decoder: DecoderStats,
}

/// Counters for one servo id. Broadcast requests are counted under id 254.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServoStats {
    pub requests: u64,
    /// Requests that got their reply (writes get none and are not counted here).
    pub replies: u64,
    /// Tries that ran out of time.
    pub timeouts: u64,
    /// Frames that failed the decoder's checks (checksum, or a length or id no frame has),
    /// counted for the id the bad frame names when it names a servo, else for the request's id.
    pub checksum_errors: u64,
    /// With echo expected: a frame, or a corrupt one, where this servo's request's echo
    /// should have been (a bus collision or a garbled line).
    pub echo_mismatches: u64,
    /// Tries beyond the first.
    pub retries: u64,
}

/// The per-servo counters, for the ids that have any.
#[derive(Debug, Clone, Default)]
pub(crate) struct ServoTable(BTreeMap<u8, ServoStats>);

impl ServoTable {
    pub(crate) fn get(&self, id: u8) -> ServoStats {
        self.0.get(&id).copied().unwrap_or_default()
    }

    pub(crate) fn entry(&mut self, id: u8) -> &mut ServoStats {
        self.0.entry(id).or_default()
    }

    pub(crate) fn all(&self) -> Vec<(u8, ServoStats)> {
        self.0.iter().map(|(&id, &s)| (id, s)).collect()
    }
}
