//! The byte buffer behind both frame decoders: bytes are appended in whatever chunks the port
//! gives, consumed from the front, and every byte keeps its position in the whole stream so
//! errors can name it.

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
