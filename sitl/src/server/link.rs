//! The UDP edge: addresses, the MAVLink 2 connection, signing keys, and the
//! receive task that turns datagrams into decoded messages.
//!
//! This is the only part of the server that touches a socket. It promises:
//! - `--listen udp:HOST:PORT` binds HOST:PORT (port 0 picks a free one; see
//!   [`Link::local_addr`]) and answers whichever peer last sent it a packet it
//!   accepted — a `udpin` endpoint cannot send before it has heard from a
//!   peer, like PX4's UDP server mode. With a signing key only a validly
//!   signed packet moves the reply address: an unsigned stranger's datagram
//!   is dropped and does not turn the telemetry towards it (the mavlink
//!   crate's own `udpin` connection does, before it checks the signature; a
//!   stranger's five unsigned DISARMs then cost the signed daemon its
//!   telemetry while it flew the vehicle, and 1 of 2 loaded CI runs
//!   crashed). That is why the socket and the framing are written here;
//! - `--connect udp:HOST:PORT` sends to a ground station listening there
//!   (MAVProxy's `--master udp:HOST:PORT`, QGroundControl's 14550);
//! - MAVLink 2 only, every outgoing packet from system 1, component 1;
//! - with a signing key, outgoing packets are signed and unsigned (or wrongly
//!   signed, or replayed) incoming packets are dropped;
//! - a malformed datagram is skipped, never a panic; the receive task hands
//!   messages over through a bounded queue and counts what it had to drop.

use std::fmt;
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use std::sync::Mutex;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message, SigningData};
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// Our MAVLink system id.
pub const SYSTEM_ID: u8 = 1;
/// Our MAVLink component id (MAV_COMP_ID_AUTOPILOT1).
pub const COMPONENT_ID: u8 = 1;
/// Messages the receive task may queue before it drops new ones.
const INBOX_CAPACITY: usize = 4096;

/// The async MAVLink connection type used at both ends.
pub type Connection = mavlink::AsyncConnection<MavMessage>;

/// Where the link is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkAddress {
    /// Bind here and answer the last peer (`udpin`).
    Listen(SocketAddr),
    /// Send to a ground station here (`udpout`).
    Connect(SocketAddr),
}

impl LinkAddress {
    /// Parse `--listen` text: `udp:HOST:PORT` (or `udpin:HOST:PORT`).
    pub fn listen(text: &str) -> Result<LinkAddress, LinkError> {
        let addr = parse_udp(text, &["udp", "udpin"])?;
        Ok(LinkAddress::Listen(addr))
    }

    /// Parse `--connect` text: `udp:HOST:PORT` (or `udpout:HOST:PORT`).
    pub fn connect(text: &str) -> Result<LinkAddress, LinkError> {
        let addr = parse_udp(text, &["udp", "udpout"])?;
        if addr.port() == 0 {
            return Err(LinkError::Address {
                text: text.into(),
                reason: "port 0 cannot be sent to".into(),
            });
        }
        Ok(LinkAddress::Connect(addr))
    }
}

impl fmt::Display for LinkAddress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkAddress::Listen(a) => write!(f, "udpin:{a}"),
            LinkAddress::Connect(a) => write!(f, "udpout:{a}"),
        }
    }
}

fn parse_udp(text: &str, schemes: &[&str]) -> Result<SocketAddr, LinkError> {
    let bad = |reason: &str| LinkError::Address {
        text: text.to_string(),
        reason: reason.to_string(),
    };
    let (scheme, rest) = text
        .split_once(':')
        .ok_or_else(|| bad("expected udp:HOST:PORT"))?;
    if !schemes.contains(&scheme) {
        return Err(bad(&format!("scheme must be one of {}", schemes.join(", "))));
    }
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| bad("expected udp:HOST:PORT"))?;
    let port: u16 = port.parse().map_err(|_| bad("port must be a number 0..65535"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    (host, port)
        .to_socket_addrs()
        .map_err(|e| bad(&format!("cannot resolve host: {e}")))?
        .next()
        .ok_or_else(|| bad("host resolves to no address"))
}

/// A link that cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// Bad address text.
    #[error("link address `{text}`: {reason}")]
    Address {
        /// The text given.
        text: String,
        /// What is wrong.
        reason: String,
    },
    /// The socket could not be opened.
    #[error("cannot open {address}: {source}")]
    Socket {
        /// The address.
        address: LinkAddress,
        /// The OS error.
        source: std::io::Error,
    },
    /// The signing key file could not be used.
    #[error("signing key {path}: {reason}")]
    Key {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Read a MAVLink 2 signing key: a file holding exactly 32 raw bytes, or
/// 64 hexadecimal digits (surrounding whitespace allowed). pymavlink's
/// `setup_signing(key)` takes the same 32 bytes; MAVProxy's
/// `signing setup PASSPHRASE` uses SHA-256(PASSPHRASE) as the key.
pub fn read_signing_key(path: &Path) -> Result<[u8; 32], LinkError> {
    let bad = |reason: String| LinkError::Key {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    parse_signing_key(&bytes).map_err(bad)
}

/// The key in `bytes` (see [`read_signing_key`]).
pub fn parse_signing_key(bytes: &[u8]) -> Result<[u8; 32], String> {
    let text = std::str::from_utf8(bytes).ok().map(str::trim);
    if let Some(hex) = text.filter(|t| t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit())) {
        let mut key = [0u8; 32];
        for (i, k) in key.iter_mut().enumerate() {
            *k = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
        }
        return Ok(key);
    }
    <[u8; 32]>::try_from(bytes).map_err(|_| {
        format!(
            "expected 32 raw bytes or 64 hex digits, found {} bytes that are neither",
            bytes.len()
        )
    })
}

/// One message as received.
#[derive(Debug, Clone)]
pub struct Incoming {
    /// Its header (sender's system and component).
    pub header: MavHeader,
    /// The decoded message.
    pub message: MavMessage,
}

/// Counters of the link.
#[derive(Debug, Default)]
pub struct LinkCounters {
    /// Messages received and decoded.
    pub received: AtomicU64,
    /// Messages dropped because the inbox was full.
    pub inbox_dropped: AtomicU64,
}

/// The socket end shared by the sender and the receive task.
struct Socket {
    socket: UdpSocket,
    /// `Listen`: the last accepted sender; `Connect`: the ground station.
    peer: Mutex<Option<SocketAddr>>,
    signing: Option<SigningData>,
    /// `Connect`: the socket is connected to the peer.
    connected: bool,
}

/// The open link.
pub struct Link {
    socket: Arc<Socket>,
    sequence: u8,
    local_addr: SocketAddr,
    address: LinkAddress,
    inbox: mpsc::Receiver<Incoming>,
    counters: Arc<LinkCounters>,
    receiver: JoinHandle<()>,
    sent: u64,
    send_errors: u64,
}

impl Link {
    /// Open the socket, set up signing, start the receive task (needs a tokio runtime).
    pub async fn open(address: LinkAddress, signing_key: Option<[u8; 32]>) -> Result<Link, LinkError> {
        let socket_err = |source| LinkError::Socket { address, source };
        let (socket, peer) = match address {
            LinkAddress::Listen(a) => (UdpSocket::bind(a).await.map_err(socket_err)?, None),
            LinkAddress::Connect(a) => {
                let any: SocketAddr = if a.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    ([0u16; 8], 0).into()
                };
                let s = UdpSocket::bind(any).await.map_err(socket_err)?;
                // Connected: only the ground station's datagrams come in.
                s.connect(a).await.map_err(socket_err)?;
                (s, Some(a))
            }
        };
        let local_addr = socket.local_addr().map_err(socket_err)?;
        let signing =
            signing_key.map(|key| SigningData::from_config(mavlink::SigningConfig::new(key, 0, true, false)));
        let socket = Arc::new(Socket {
            socket,
            connected: peer.is_some(),
            peer: Mutex::new(peer),
            signing,
        });
        let (tx, inbox) = mpsc::channel(INBOX_CAPACITY);
        let counters = Arc::new(LinkCounters::default());
        let listen = matches!(address, LinkAddress::Listen(_));
        let receiver = tokio::spawn(receive_loop(socket.clone(), listen, tx, counters.clone()));
        Ok(Link {
            socket,
            sequence: 0,
            local_addr,
            address,
            inbox,
            counters,
            receiver,
            sent: 0,
            send_errors: 0,
        })
    }

    /// The bound local address (the real port when 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The address configured.
    pub fn address(&self) -> LinkAddress {
        self.address
    }

    /// The next received message, if one is waiting (never blocks).
    pub fn try_recv(&mut self) -> Option<Incoming> {
        self.inbox.try_recv().ok()
    }

    /// The next received message; `None` once the receiver has stopped.
    pub async fn recv(&mut self) -> Option<Incoming> {
        self.inbox.recv().await
    }

    /// Send one message from system 1, component 1. Failures are counted, not
    /// returned: a ground station that is not there yet is no error.
    pub async fn send(&mut self, message: &MavMessage) {
        let header = MavHeader {
            system_id: u32::from(SYSTEM_ID),
            component_id: COMPONENT_ID,
            sequence: 0,
        };
        self.send_as(&header, message).await;
    }

    /// Send a message under another sender's header (forwarding), counted like [`Link::send`].
    /// The sequence number is the link's own, as the mavlink crate's connections do.
    pub async fn send_as(&mut self, header: &MavHeader, message: &MavMessage) {
        let peer = *self.socket.peer.lock().unwrap_or_else(|e| e.into_inner());
        let Some(peer) = peer else {
            return; // no peer yet (udpin before the first packet)
        };
        let header = MavHeader {
            sequence: self.sequence,
            ..*header
        };
        self.sequence = self.sequence.wrapping_add(1);
        let mut bytes = Vec::with_capacity(280);
        if mavlink::write_v2_msg_signed(&mut bytes, header, message, self.socket.signing.as_ref()).is_err() {
            self.send_errors += 1;
            return;
        }
        let sent = if self.socket.connected {
            self.socket.socket.send(&bytes).await
        } else {
            self.socket.socket.send_to(&bytes, peer).await
        };
        match sent {
            Ok(_) => self.sent += 1,
            Err(_) => self.send_errors += 1,
        }
    }

    /// Messages sent, send errors, messages received, messages dropped at the inbox.
    pub fn counts(&self) -> (u64, u64, u64, u64) {
        (
            self.sent,
            self.send_errors,
            self.counters.received.load(Ordering::Relaxed),
            self.counters.inbox_dropped.load(Ordering::Relaxed),
        )
    }
}

impl fmt::Debug for Link {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Link")
            .field("address", &self.address)
            .field("local_addr", &self.local_addr)
            .field("sent", &self.sent)
            .finish_non_exhaustive()
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.receiver.abort();
    }
}

async fn receive_loop(
    socket: Arc<Socket>,
    listen: bool,
    tx: mpsc::Sender<Incoming>,
    counters: Arc<LinkCounters>,
) {
    let mut buf = vec![0u8; 65_536];
    loop {
        let (n, from) = match socket.socket.recv_from(&mut buf).await {
            Ok(r) => r,
            // A transport error (e.g. ICMP port unreachable reported on
            // Linux): keep listening.
            Err(_) => {
                tokio::time::sleep(std::time::Duration::from_millis(1)).await;
                continue;
            }
        };
        let mut reader = MavlinkReader::new(&buf[..n]);
        while let Ok(raw) = reader.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
            let Some(incoming) = accept(&raw, socket.signing.as_ref()) else {
                continue;
            };
            if listen {
                *socket.peer.lock().unwrap_or_else(|e| e.into_inner()) = Some(from);
            }
            counters.received.fetch_add(1, Ordering::Relaxed);
            match tx.try_send(incoming) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(_)) => {
                    counters.inbox_dropped.fetch_add(1, Ordering::Relaxed);
                }
                Err(mpsc::error::TrySendError::Closed(_)) => return,
            }
        }
    }
}

/// One CRC-valid MAVLink 2 frame: its signature (with a key), then its message.
fn accept(raw: &MAVLinkMessageRaw, signing: Option<&SigningData>) -> Option<Incoming> {
    let MAVLinkMessageRaw::V2(v2) = raw else {
        return None;
    };
    if signing.is_some_and(|s| !s.verify_signature(v2)) {
        return None;
    }
    let message = MavMessage::parse(MavlinkVersion::V2, v2.message_id(), v2.payload()).ok()?;
    let header = MavHeader {
        system_id: v2.system_id(),
        component_id: v2.component_id(),
        sequence: v2.sequence(),
    };
    Some(Incoming { header, message })
}

impl FromStr for LinkAddress {
    type Err = LinkError;

    /// `udpin:HOST:PORT` / `udp:HOST:PORT` → listen; `udpout:HOST:PORT` → connect.
    fn from_str(s: &str) -> Result<LinkAddress, LinkError> {
        if s.starts_with("udpout:") {
            LinkAddress::connect(s)
        } else {
            LinkAddress::listen(s)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_addresses() {
        assert_eq!(
            LinkAddress::listen("udp:127.0.0.1:14540").unwrap(),
            LinkAddress::Listen("127.0.0.1:14540".parse().unwrap())
        );
        assert!(matches!(
            LinkAddress::listen("udpin:localhost:0").unwrap(),
            LinkAddress::Listen(_)
        ));
        assert_eq!(
            LinkAddress::connect("udp:127.0.0.1:14550").unwrap(),
            LinkAddress::Connect("127.0.0.1:14550".parse().unwrap())
        );
        for bad in [
            "127.0.0.1:14540",
            "tcp:127.0.0.1:1",
            "udp:127.0.0.1",
            "udp:127.0.0.1:x",
            "udp:1.2.3.4:70000",
        ] {
            assert!(LinkAddress::listen(bad).is_err(), "{bad}");
        }
        assert!(LinkAddress::connect("udp:127.0.0.1:0").is_err());
        assert!(LinkAddress::connect("udpin:127.0.0.1:5").is_err());
    }

    #[test]
    fn parses_keys() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = parse_signing_key(hex.as_bytes()).unwrap();
        assert_eq!(k[1], 0x11);
        assert_eq!(k[31], 0xff);
        assert_eq!(parse_signing_key(&[7u8; 32]).unwrap(), [7u8; 32]);
        assert!(parse_signing_key(b"short").is_err());
        assert!(parse_signing_key(&[0u8; 33]).is_err());
    }
}
