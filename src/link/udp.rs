//! The link's own UDP transport (`udpin:` / `udpout:`), so that every byte that arrives passes
//! through [`FrameScanner`] and what is thrown away is counted.
//!
//! Semantics are rust-mavlink's and PX4's: `udpin:` binds the address and answers the last peer
//! it heard from (nothing can be sent before that); `udpout:` binds an ephemeral port and sends
//! to the address, accepting datagrams from anyone. One difference: `udpin:` only adopts a peer
//! whose datagram held a frame that passed the CRC (and, when signing is on, the signature), so a
//! stray sender of garbage cannot steal the replies.
//!
//! Each datagram is scanned on its own ([`FrameScanner::finish`] at its end): MAVLink senders put
//! whole frames in a datagram, so a frame cut off at the end is truncated, not continued.
//!
//! Framing, sequence numbers and signing are [`Framer`]'s (shared with the TCP and serial
//! transport). Outgoing frames are built and sent under one lock: a signed stream's timestamps
//! must leave in order.

use std::net::SocketAddr;
use std::sync::Mutex;

use mavlink::dialects::common::MavMessage;
use mavlink::MavHeader;
use tokio::net::UdpSocket;

use super::frame_scan::{Frame, FrameScanner};
use super::framer::Framer;

/// Largest UDP payload.
const MAX_DATAGRAM: usize = 65_536;

pub(crate) struct UdpLink {
    socket: UdpSocket,
    /// Where replies go: fixed for udpout, the last good peer for udpin.
    peer: Mutex<Option<SocketAddr>>,
    follow_peer: bool,
    framer: Framer,
    send_lock: tokio::sync::Mutex<()>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl UdpLink {
    /// `udpin:`: `socket` is already bound (std, so that port 0 is known to the caller).
    pub(crate) fn udpin(socket: std::net::UdpSocket) -> std::io::Result<Self> {
        socket.set_nonblocking(true)?;
        Ok(Self::new(UdpSocket::from_std(socket)?, None, true))
    }

    /// `udpout:HOST:PORT`.
    pub(crate) async fn udpout(rest: &str) -> std::io::Result<Self> {
        let dest = tokio::net::lookup_host(rest).await?.next().ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("'{rest}' resolves to no address"),
            )
        })?;
        let any: SocketAddr = if dest.is_ipv4() {
            ([0, 0, 0, 0], 0).into()
        } else {
            (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
        };
        Ok(Self::new(UdpSocket::bind(any).await?, Some(dest), false))
    }

    fn new(socket: UdpSocket, peer: Option<SocketAddr>, follow_peer: bool) -> Self {
        Self {
            socket,
            peer: Mutex::new(peer),
            follow_peer,
            framer: Framer::new(),
            send_lock: tokio::sync::Mutex::new(()),
        }
    }

    pub(crate) fn local_addr(&self) -> Option<SocketAddr> {
        self.socket.local_addr().ok()
    }

    /// Signs what we send; unsigned incoming frames are rejected (`allow_unsigned` false).
    pub(crate) fn enable_signing(&mut self, key: [u8; 32], link_id: u8) {
        self.framer.enable_signing(key, link_id);
    }

    pub(crate) fn signing_enabled(&self) -> bool {
        self.framer.signing_enabled()
    }

    pub(crate) fn framer(&self) -> &Framer {
        &self.framer
    }

    /// Receives one datagram and returns its CRC-valid frames and its sender; what the scanner
    /// threw away is in `scanner.counts()`.
    pub(crate) async fn recv(
        &self,
        buf: &mut Vec<u8>,
        scanner: &mut FrameScanner,
    ) -> std::io::Result<(Vec<Frame>, SocketAddr)> {
        buf.resize(MAX_DATAGRAM, 0);
        let (n, from) = self.socket.recv_from(buf).await?;
        scanner.push(&buf[..n]);
        let mut frames = Vec::new();
        while let Some(f) = scanner.next_frame() {
            frames.push(f);
        }
        frames.extend(scanner.finish());
        Ok((frames, from))
    }

    /// udpin: answer `from` from now on (called for a datagram with an accepted frame).
    pub(crate) fn heard_from(&self, from: SocketAddr) {
        if self.follow_peer {
            *lock(&self.peer) = Some(from);
        }
    }

    /// Sends one MAVLink 2 frame; `Ok(0)` when udpin has no peer yet.
    pub(crate) async fn send(
        &self,
        header: &MavHeader,
        msg: &MavMessage,
    ) -> std::io::Result<usize> {
        let _order = self.send_lock.lock().await;
        let Some(dest) = *lock(&self.peer) else {
            return Ok(0);
        };
        let out = self.framer.frame(header, msg)?;
        let n = self.socket.send_to(&out, dest).await?;
        if n != out.len() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::WriteZero,
                format!("udp: sent {n} of {} bytes", out.len()),
            ));
        }
        Ok(n)
    }
}
