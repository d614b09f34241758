//! The byte buffer behind both frame decoders: bytes are appended in whatever chunks the port
//! gives, consumed from the front, and every byte keeps its position in the whole stream so
//! errors can name it. [`FrameSync`] is the part of a decoder both protocols share: hunting for a
//! two-byte header, dropping one byte to resync after a bad frame, and the counters.

/// A FIFO of received bytes with a running stream offset.
#[derive(Debug, Default, Clone)]
pub(crate) struct ByteQueue {
    buf: Vec<u8>,
    start: usize,
    /// Stream offset of `buf[start]`.
    offset: u64,
}

impl ByteQueue {
    pub(crate) fn push(&mut self, bytes: &[u8]) {
        // Compact before growing so the buffer stays a few frames long however long the stream.
        if self.start > 0 && (self.start == self.buf.len() || self.start >= 256) {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    pub(crate) fn bytes(&self) -> &[u8] {
        &self.buf[self.start..]
    }

    pub(crate) fn len(&self) -> usize {
        self.buf.len() - self.start
    }

    /// Stream offset of the first unconsumed byte.
    pub(crate) fn offset(&self) -> u64 {
        self.offset
    }

    pub(crate) fn consume(&mut self, n: usize) {
        let n = n.min(self.len());
        self.start += n;
        self.offset += n as u64;
    }

    /// Drops everything buffered (the offset still counts the dropped bytes).
    pub(crate) fn clear(&mut self) {
        let n = self.len();
        self.consume(n);
    }

    /// Drops bytes up to the first occurrence of `first` (which may be the header's first byte),
    /// returning how many were dropped.
    pub(crate) fn skip_to(&mut self, first: u8) -> usize {
        let n = self
            .bytes()
            .iter()
            .position(|&b| b == first)
            .unwrap_or(self.len());
        self.consume(n);
        n
    }
}

/// Counters for link-quality reporting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    pub frames: u64,
    pub errors: u64,
    /// Bytes dropped while hunting for a header, including the first byte of each bad frame.
    pub skipped_bytes: u64,
}

/// Header hunting, byte-wise resync and counting over a [`ByteQueue`]; the protocol's decoder
/// judges what follows the header.
#[derive(Debug, Default, Clone)]
pub(crate) struct FrameSync {
    q: ByteQueue,
    stats: DecoderStats,
    last_frame_offset: u64,
}

impl FrameSync {
    pub(crate) fn push(&mut self, bytes: &[u8]) {
        self.q.push(bytes);
    }

    pub(crate) fn buffered(&self) -> usize {
        self.q.len()
    }

    /// The buffered bytes, starting at the header once [`FrameSync::hunt`] found one.
    pub(crate) fn bytes(&self) -> &[u8] {
        self.q.bytes()
    }

    pub(crate) fn stats(&self) -> DecoderStats {
        self.stats
    }

    pub(crate) fn last_frame_offset(&self) -> u64 {
        self.last_frame_offset
    }

    /// Drops everything buffered, counting it as skipped.
    pub(crate) fn clear(&mut self) {
        self.stats.skipped_bytes += self.q.len() as u64;
        self.q.clear();
    }

    /// Drops bytes until the buffer starts with `header`; returns the header's stream offset, or
    /// `None` when more bytes are needed to tell.
    pub(crate) fn hunt(&mut self, header: [u8; 2]) -> Option<u64> {
        loop {
            self.stats.skipped_bytes += self.q.skip_to(header[0]) as u64;
            let b = self.q.bytes();
            if b.len() < 2 {
                return None;
            }
            if b[1] == header[1] {
                return Some(self.q.offset());
            }
            self.skip_one();
        }
    }

    /// Drops the first byte (not a frame start after all): the next hunt resyncs from the next.
    pub(crate) fn skip_one(&mut self) {
        self.q.consume(1);
        self.stats.skipped_bytes += 1;
    }

    /// A bad frame: counted, its first byte dropped so decoding resyncs, `e` returned.
    pub(crate) fn fail<T, E>(&mut self, e: E) -> Result<T, E> {
        self.skip_one();
        self.stats.errors += 1;
        Err(e)
    }

    /// A good frame of `len` bytes at `offset`: consumed and counted.
    pub(crate) fn accept(&mut self, len: usize, offset: u64) {
        self.q.consume(len);
        self.last_frame_offset = offset;
        self.stats.frames += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_survive_compaction() {
        let mut q = ByteQueue::default();
        for i in 0..1000u32 {
            q.push(&[(i % 50) as u8, 0x55]);
            assert_eq!(q.skip_to(0x55), 1);
            assert_eq!(q.offset(), u64::from(i) * 2 + 1);
            q.consume(1);
        }
        assert_eq!(q.len(), 0);
        assert!(q.buf.len() < 600, "buffer grew to {}", q.buf.len());
    }
}
