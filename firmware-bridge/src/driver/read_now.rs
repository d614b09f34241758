//! Reading what a port has right now, without waiting: the LX driver uses it to empty the OS
//! receive buffer before each request, so nothing that arrived earlier can answer it.

use std::future::poll_fn;
use std::io;
use std::pin::Pin;
use std::task::Poll;

use tokio::io::{AsyncRead, ReadBuf};

/// One read that does not wait: `None` when nothing is readable now, else what `read` gave
/// (`Ok(0)` is end of file).
///
/// Polling `poll_read` exactly once with the task's real context is what makes this correct
/// for tokio's readiness-based ports: if the fd is known readable the read happens, and if the
/// read would block the port clears its readiness and registers our waker (a spurious wake-up
/// later is harmless) and returns `Pending`, which we turn into `None` instead of waiting.
/// Readiness is only as fresh as the runtime's last look at the fd; call
/// [`tokio::task::yield_now`] first so the I/O driver has looked (it wakes a yielded task only
/// after polling the driver).
pub(crate) async fn read_now<P: AsyncRead + Unpin>(
    port: &mut P,
    buf: &mut [u8],
) -> Option<io::Result<usize>> {
    poll_fn(|cx| {
        let mut rb = ReadBuf::new(&mut *buf);
        match Pin::new(&mut *port).poll_read(cx, &mut rb) {
            Poll::Pending => Poll::Ready(None),
            Poll::Ready(Ok(())) => Poll::Ready(Some(Ok(rb.filled().len()))),
            Poll::Ready(Err(e)) => Poll::Ready(Some(Err(e))),
        }
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncWriteExt;

    #[tokio::test]
    async fn returns_what_is_there_then_none_then_eof() {
        let (mut a, mut b) = tokio::io::duplex(64);
        let mut buf = [0u8; 16];
        assert!(read_now(&mut b, &mut buf).await.is_none());
        a.write_all(&[1, 2, 3]).await.unwrap();
        assert_eq!(read_now(&mut b, &mut buf).await.unwrap().unwrap(), 3);
        assert_eq!(&buf[..3], &[1, 2, 3]);
        assert!(read_now(&mut b, &mut buf).await.is_none());
        drop(a);
        assert_eq!(read_now(&mut b, &mut buf).await.unwrap().unwrap(), 0);
    }
}
