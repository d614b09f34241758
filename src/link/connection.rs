//! Opening a MAVLink connection, sending with our identity, and the one reader task.
//!
//! rust-mavlink 0.21 does the framing. Its `recv` retries every error silently on UDP, so the
//! reader uses `try_recv` and counts parse failures itself (`LinkStats::malformed`); frames with a
//! bad CRC or a bad signature are dropped inside the crate's frame decoder before we see them,
//! so those are skipped but not counted. The reader survives every `MessageReadError`.
//!
//! `udpin:` addresses are bound here with a std socket and handed to the crate, so port 0 works
//! and the bound address is known ([`Opened::local_addr`]) — the tests rely on that.
//!
//! Transport notes: `tcpin:` waits in `open` until one client connects (rust-mavlink accepts a
//! single stream); a TCP peer that goes away is not reconnected (the reader logs the EOF and keeps
//! polling). `udpin:` answers whoever spoke last, so nothing is sent before the autopilot's first
//! packet — PX4 SITL speaks first on its onboard port, as it does here.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{AsyncConnectable, AsyncConnection, AsyncMavConnection, MavHeader};
use tokio::sync::watch;

use super::{LinkError, LinkStats};

/// A freshly opened connection.
pub struct Opened {
    pub conn: AsyncConnection<MavMessage>,
    /// The bound local address for `udpin:` (so `udpin:127.0.0.1:0` is usable).
    pub local_addr: Option<SocketAddr>,
}

const FORMS: &str =
    "udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcpout:HOST:PORT, serial:DEVICE:BAUD";

/// Opens `address` (MAVLink 2 only on receive, MAVLink 2 on send).
pub async fn open(address: &str) -> Result<Opened, LinkError> {
    let open_err = |source: std::io::Error| LinkError::Open {
        address: address.to_string(),
        source,
    };
    let (scheme, rest) = address.split_once(':').ok_or_else(|| {
        open_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("no scheme; expected one of {FORMS}"),
        ))
    })?;
    let opened = match scheme {
        "udpin" => {
            let socket = UdpSocket::bind(rest).map_err(open_err)?;
            let local_addr = socket.local_addr().ok();
            let cfg = mavlink::UdpConfig::from_socket(socket, mavlink::UdpMode::Udpin)
                .map_err(open_err)?;
            let conn = cfg.connect_async::<MavMessage>().await.map_err(open_err)?;
            Opened { conn, local_addr }
        }
        "udpout" | "tcpin" | "tcpout" | "serial" => {
            let conn = mavlink::connect_async::<MavMessage>(address)
                .await
                .map_err(open_err)?;
            Opened {
                conn,
                local_addr: None,
            }
        }
        other => {
            return Err(open_err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("unknown scheme '{other}'; expected one of {FORMS}"),
            )))
        }
    };
    Ok(opened)
}

/// Reads a signing key: exactly 32 raw bytes, file mode 0600 (anything looser could leak it).
pub fn load_signing_key(path: &str) -> Result<[u8; 32], LinkError> {
    let err = |reason: String| LinkError::SigningKey {
        path: path.to_string(),
        reason,
    };
    if path.is_empty() {
        return Err(err("signing is enabled but key_file is empty".into()));
    }
    let meta = std::fs::metadata(path).map_err(|e| err(format!("cannot read: {e}")))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode != 0o600 {
            return Err(err(format!("mode is {mode:04o}, must be 0600")));
        }
    }
    if !meta.is_file() {
        return Err(err("not a regular file".into()));
    }
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read: {e}")))?;
    <[u8; 32]>::try_from(bytes.as_slice())
        .map_err(|_| err(format!("holds {} bytes, must be exactly 32", bytes.len())))
}

/// Turns on MAVLink 2 signing: outgoing frames signed, unsigned incoming frames rejected.
pub fn enable_signing(conn: &mut AsyncConnection<MavMessage>, key: [u8; 32], link_id: u8) {
    conn.setup_signing(Some(mavlink::SigningConfig::new(key, link_id, true, false)));
}

#[derive(Debug, Default)]
pub(crate) struct StatsCounters {
    received: AtomicU64,
    malformed: AtomicU64,
    foreign: AtomicU64,
    sent: AtomicU64,
}

impl StatsCounters {
    pub(crate) fn snapshot(&self) -> LinkStats {
        LinkStats {
            frames_received: self.received.load(Ordering::Relaxed),
            malformed: self.malformed.load(Ordering::Relaxed),
            foreign: self.foreign.load(Ordering::Relaxed),
            frames_sent: self.sent.load(Ordering::Relaxed),
        }
    }
}

/// The connection with our identity and the autopilot's address; shared by every task.
pub(crate) struct Conn {
    conn: AsyncConnection<MavMessage>,
    header: MavHeader,
    target: (u8, u8),
    pub(crate) stats: StatsCounters,
}

impl Conn {
    pub(crate) fn new(conn: AsyncConnection<MavMessage>, ours: (u8, u8), target: (u8, u8)) -> Self {
        Self {
            conn,
            header: MavHeader {
                system_id: ours.0 as u32,
                component_id: ours.1,
                sequence: 0,
            },
            target,
            stats: StatsCounters::default(),
        }
    }

    /// (sysid, compid) of the autopilot.
    pub(crate) fn target(&self) -> (u8, u8) {
        self.target
    }

    /// Sends one message with our sysid/compid (the crate numbers the sequence).
    pub(crate) async fn send(&self, msg: &MavMessage) -> Result<(), String> {
        match self.conn.send(&self.header, msg).await {
            Ok(0) => Err("no peer yet (udpin has not heard from the autopilot)".into()),
            Ok(_) => {
                self.stats.sent.fetch_add(1, Ordering::Relaxed);
                Ok(())
            }
            Err(e) => Err(e.to_string()),
        }
    }
}

/// What the reader hands on: messages from the autopilot only. A returned message is sent at
/// once from the reader (the TIMESYNC answer, which must not queue behind anything).
pub(crate) trait Dispatch: Send + Sync {
    fn dispatch(&self, header: MavHeader, msg: MavMessage) -> Option<MavMessage>;
}

/// The one reader: parses, counts, filters by sender, dispatches. Never ends on bad input.
pub(crate) async fn run_reader<D: Dispatch + ?Sized>(
    conn: Arc<Conn>,
    sink: Arc<D>,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut io_errors: u64 = 0;
    loop {
        let r = tokio::select! {
            r = conn.conn.try_recv() => r,
            c = shutdown.changed() => {
                if c.is_err() || *shutdown.borrow() { return; }
                continue;
            }
        };
        match r {
            Ok((header, msg)) => {
                conn.stats.received.fetch_add(1, Ordering::Relaxed);
                if (header.system_id, header.component_id) != (conn.target.0 as u32, conn.target.1)
                {
                    conn.stats.foreign.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
                if let Some(reply) = sink.dispatch(header, msg) {
                    if let Err(e) = conn.send(&reply).await {
                        tracing::debug!("link: reply not sent: {e}");
                    }
                }
            }
            Err(MessageReadError::Parse(e)) => {
                conn.stats.received.fetch_add(1, Ordering::Relaxed);
                conn.stats.malformed.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("link: malformed frame skipped: {e}");
            }
            Err(MessageReadError::Io(e)) => {
                io_errors += 1;
                // Log the first and then rarely: a dead TCP peer or an ICMP-refused udpout repeats.
                if io_errors == 1 || io_errors % 100 == 0 {
                    tracing::warn!("link: read error ({io_errors} so far): {e}");
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn signing_key_rules() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("key");
        let path = p.to_str().unwrap();
        std::fs::File::create(&p)
            .unwrap()
            .write_all(&[7u8; 32])
            .unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = load_signing_key(path).unwrap_err().to_string();
        assert!(e.contains("mode is 0644, must be 0600"), "{e}");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(load_signing_key(path).unwrap(), [7u8; 32]);
        std::fs::write(&p, [1u8; 31]).unwrap();
        let e = load_signing_key(path).unwrap_err().to_string();
        assert!(e.contains("holds 31 bytes, must be exactly 32"), "{e}");
        assert!(load_signing_key("")
            .unwrap_err()
            .to_string()
            .contains("key_file is empty"));
    }

    #[tokio::test]
    async fn bad_addresses_are_named() {
        let Err(e) = open("udp://:14540").await else {
            panic!("opened")
        };
        assert!(e.to_string().contains("unknown scheme 'udp'"), "{e}");
        let Err(e) = open("nothing").await else {
            panic!("opened")
        };
        assert!(e.to_string().contains("no scheme"), "{e}");
    }

    #[tokio::test]
    async fn udpin_port_zero_reports_its_port() {
        let o = open("udpin:127.0.0.1:0").await.unwrap();
        let a = o.local_addr.unwrap();
        assert_ne!(a.port(), 0);
    }
}
