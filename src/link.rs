//! The MAVLink edge: a byte transport behind a trait (UDP, serial, in-memory
//! for tests), MAVLink 2 framing and optional message signing with the
//! mavlink crate, and the translation of the autopilot's messages into
//! [`Telemetry`].
//!
//! Promises: every receive waits at most `recv_timeout` (the mavlink crate
//! skips bad bytes silently, so a receive without a timeout could hang);
//! only packets from the configured autopilot system/component are handed
//! on (others are counted); a datagram that holds no valid MAVLink 2 packet is
//! counted as garbage, never a panic (on a serial byte stream the decoder
//! resynchronises on the next frame marker; stray bytes there are skipped, not
//! counted); every packet we send carries our own system/component id and a
//! running sequence number.
//!
//! Signing (MAVLink 2 message signing, <https://mavlink.io/en/guide/message_signing.html>):
//! with a [`SigningKey`], every packet we send is signed (link id
//! [`SIGNING_LINK_ID`]), and an incoming packet is handed on only if it carries
//! a valid signature with a timestamp newer than the last one of its stream
//! (replays are refused); unsigned and wrongly signed packets are counted
//! ([`LinkCounts::unsigned`], [`LinkCounts::bad_signature`]) and ignored. The
//! signature is checked before the sender: an unauthenticated packet says
//! nothing about who sent it.

use std::collections::VecDeque;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message};
use propguard_core::detect::VehicleTime;

use propguard_core::state::Telemetry;

/// The signature link id of the daemon's packets (the SITL signs as 0, its ground stations as 1).
pub const SIGNING_LINK_ID: u8 = 2;

/// How a transport delivers bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Framing {
    /// Each receive is one datagram holding whole MAVLink packets (UDP, memory).
    Datagram,
    /// A byte stream: a packet may arrive split over several receives (serial).
    Stream,
}

/// Moves bytes to and from the autopilot: whole datagrams, or a byte stream (see [`Framing`]).
pub trait Transport: Send {
    /// Send one datagram (or write these bytes to the stream).
    fn send(&mut self, bytes: &[u8]) -> impl std::future::Future<Output = io::Result<()>> + Send;
    /// Receive one datagram (or what the stream has) into `buf`; returns its length.
    fn recv(&mut self, buf: &mut [u8]) -> impl std::future::Future<Output = io::Result<usize>> + Send;
    /// Datagrams (default) or a byte stream.
    fn framing(&self) -> Framing {
        Framing::Datagram
    }
}

/// UDP to one autopilot address (a connected socket: datagrams from anyone else are dropped by the OS).
#[derive(Debug)]
pub struct UdpTransport {
    socket: tokio::net::UdpSocket,
}

impl UdpTransport {
    /// Bind an ephemeral port and connect to `autopilot`.
    pub async fn connect(autopilot: SocketAddr) -> io::Result<UdpTransport> {
        let any: SocketAddr = match autopilot {
            SocketAddr::V4(a) if a.ip().is_loopback() => ([127, 0, 0, 1], 0).into(),
            SocketAddr::V4(_) => ([0, 0, 0, 0], 0).into(),
            SocketAddr::V6(_) => ([0u16; 8], 0).into(),
        };
        let socket = tokio::net::UdpSocket::bind(any).await?;
        socket.connect(autopilot).await?;
        Ok(UdpTransport { socket })
    }

    /// Our local address.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }
}

impl Transport for UdpTransport {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.socket.send(bytes).await.map(|_| ())
    }

    async fn recv(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        loop {
            match self.socket.recv(buf).await {
                // Nobody listening yet (ICMP port unreachable): keep waiting.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
                    tokio::time::sleep(Duration::from_millis(1)).await
                }
                other => return other,
            }
        }
    }
}

/// An in-memory datagram pipe (tests): [`MemoryTransport::pair`] gives both ends.
#[derive(Debug)]
pub struct MemoryTransport {
    tx: tokio::sync::mpsc::UnboundedSender<Vec<u8>>,
    rx: tokio::sync::mpsc::UnboundedReceiver<Vec<u8>>,
}

impl MemoryTransport {
    /// Two connected ends.
    pub fn pair() -> (MemoryTransport, MemoryTransport) {
        let (a_tx, b_rx) = tokio::sync::mpsc::unbounded_channel();
        let (b_tx, a_rx) = tokio::sync::mpsc::unbounded_channel();
        (
            MemoryTransport { tx: a_tx, rx: a_rx },
            MemoryTransport { tx: b_tx, rx: b_rx },
        )
    }
}

impl Transport for MemoryTransport {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.tx
            .send(bytes.to_vec())
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "peer gone"))
    }

    async fn recv(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.rx.recv().await {
            Some(d) => {
                let n = d.len().min(buf.len());
                buf[..n].copy_from_slice(&d[..n]);
                Ok(n)
            }
            None => std::future::pending().await,
        }
    }
}

/// A serial port (`serial:/dev/ttyS0:921600`): 8N1, no flow control, a byte stream.
pub struct SerialTransport {
    port: tokio_serial::SerialStream,
    path: PathBuf,
}

impl std::fmt::Debug for SerialTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialTransport")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl SerialTransport {
    /// Open `path` at `baud` (needs a tokio runtime with I/O enabled).
    pub fn open(path: &Path, baud: u32) -> Result<SerialTransport, LinkError> {
        let builder = tokio_serial::new(path.to_string_lossy(), baud)
            .data_bits(tokio_serial::DataBits::Eight)
            .parity(tokio_serial::Parity::None)
            .stop_bits(tokio_serial::StopBits::One)
            .flow_control(tokio_serial::FlowControl::None);
        let port = tokio_serial::SerialStream::open(&builder).map_err(|e| LinkError::Serial {
            path: path.to_path_buf(),
            baud,
            reason: e.description,
        })?;
        Ok(SerialTransport {
            port,
            path: path.to_path_buf(),
        })
    }

    /// The device.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Transport for SerialTransport {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        use tokio::io::AsyncWriteExt;
        self.port.write_all(bytes).await
    }

    async fn recv(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        use tokio::io::AsyncReadExt;
        match self.port.read(buf).await? {
            0 => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!("serial port {} closed", self.path.display()),
            )),
            n => Ok(n),
        }
    }

    fn framing(&self) -> Framing {
        Framing::Stream
    }
}

/// Where the autopilot is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// `udp:HOST:PORT` (or `udpout:`): the daemon sends there first.
    Udp(SocketAddr),
    /// `serial:DEVICE:BAUD`.
    Serial {
        /// The device, e.g. `/dev/ttyS0`.
        path: PathBuf,
        /// Bits per second.
        baud: u32,
    },
}

impl Endpoint {
    /// Parse `udp:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`; the
    /// error says what is wrong with the text.
    pub fn parse(text: &str) -> Result<Endpoint, String> {
        if let Some(rest) = text.strip_prefix("serial:") {
            let usage = || format!("`{text}`: expected serial:DEVICE:BAUD, e.g. serial:/dev/ttyS0:921600");
            let (path, baud) = rest.rsplit_once(':').ok_or_else(usage)?;
            if path.is_empty() {
                return Err(usage());
            }
            let baud: u32 = baud
                .parse()
                .map_err(|_| format!("`{text}`: baud rate `{baud}` is not a number"))?;
            if !(50..=20_000_000).contains(&baud) {
                return Err(format!("`{text}`: baud rate {baud} is outside 50..=20000000"));
            }
            return Ok(Endpoint::Serial {
                path: PathBuf::from(path),
                baud,
            });
        }
        parse_udp(text).map(Endpoint::Udp)
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Udp(a) => write!(f, "udp:{a}"),
            Endpoint::Serial { path, baud } => write!(f, "serial:{}:{baud}", path.display()),
        }
    }
}

/// `udp:HOST:PORT` (or `udpout:`) → a socket address.
pub fn parse_udp(text: &str) -> Result<SocketAddr, String> {
    use std::net::ToSocketAddrs;
    let usage = || format!("`{text}`: expected udp:HOST:PORT or serial:DEVICE:BAUD");
    let rest = text
        .strip_prefix("udpout:")
        .or_else(|| text.strip_prefix("udp:"))
        .ok_or_else(usage)?;
    let (host, port) = rest.rsplit_once(':').ok_or_else(usage)?;
    let port: u16 = port
        .parse()
        .map_err(|_| format!("`{text}`: port must be 1..65535"))?;
    if port == 0 {
        return Err(format!("`{text}`: port 0 cannot be sent to"));
    }
    let host = host.trim_start_matches('[').trim_end_matches(']');
    (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("`{text}`: {e}"))?
        .next()
        .ok_or_else(|| format!("`{text}`: resolves to no address"))
}

/// A link that cannot be opened, or a signing key that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The UDP socket.
    #[error("cannot open udp:{address}: {source}")]
    Udp {
        /// The autopilot address.
        address: SocketAddr,
        /// The OS error.
        source: io::Error,
    },
    /// The serial port.
    #[error("cannot open serial port {} at {baud} baud: {reason}", path.display())]
    Serial {
        /// The device.
        path: PathBuf,
        /// Bits per second asked for.
        baud: u32,
        /// What the OS said.
        reason: String,
    },
    /// The signing key file.
    #[error("signing key {}: {reason}", path.display())]
    Key {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// A MAVLink 2 signing secret (32 bytes; never printed).
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// The key with these 32 bytes.
    pub fn from_bytes(bytes: [u8; 32]) -> SigningKey {
        SigningKey(bytes)
    }

    /// Read a key file: exactly 32 raw bytes, or 64 hexadecimal digits
    /// (surrounding whitespace allowed) — the format of propguard-sitl's
    /// `--signing-key`, and pymavlink's `setup_signing` secret. Refused when
    /// the file cannot be read, is not a regular file, holds anything else, or (on Unix) can be read
    /// or written by group or others (`mode & 0o077 != 0`: `chmod 600` it).
    pub fn read(path: &Path) -> Result<SigningKey, LinkError> {
        let bad = |reason: String| LinkError::Key {
            path: path.to_path_buf(),
            reason,
        };
        // Checked before reading: a device or FIFO (`/dev/zero`) would be read forever.
        let meta = std::fs::metadata(path).map_err(|e| bad(format!("cannot read it: {e}")))?;
        if !meta.is_file() {
            return Err(bad("not a regular file".into()));
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = meta.permissions().mode();
            if mode & 0o077 != 0 {
                return Err(bad(format!(
                    "mode {:04o} lets group or others at the secret; `chmod 600 {}`",
                    mode & 0o7777,
                    path.display()
                )));
            }
        }
        let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read it: {e}")))?;
        SigningKey::parse(&bytes).map_err(bad)
    }

    /// The key in a key file's contents (see [`SigningKey::read`]).
    pub fn parse(bytes: &[u8]) -> Result<SigningKey, String> {
        let text = std::str::from_utf8(bytes).ok().map(str::trim);
        if let Some(hex) = text.filter(|t| t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit())) {
            let mut key = [0u8; 32];
            for (i, k) in key.iter_mut().enumerate() {
                *k = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
            }
            return Ok(SigningKey(key));
        }
        <[u8; 32]>::try_from(bytes).map(SigningKey).map_err(|_| {
            format!(
                "expected 32 raw bytes or 64 hex digits, found {} bytes that are neither",
                bytes.len()
            )
        })
    }

    /// The secret.
    pub fn bytes(&self) -> &[u8; 32] {
        &self.0
    }
}

/// Counters of the link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounts {
    /// Packets accepted from the autopilot.
    pub accepted: u64,
    /// Packets from another system/component (ignored).
    pub wrong_sender: u64,
    /// Datagrams with no valid MAVLink 2 packet (and packets of unknown messages).
    pub garbage: u64,
    /// Unsigned packets while signing is on (ignored).
    pub unsigned: u64,
    /// Packets with a wrong or replayed signature (ignored).
    pub bad_signature: u64,
    /// Packets sent.
    pub sent: u64,
    /// Send errors.
    pub send_errors: u64,
    /// Datagrams dropped undecoded: more than the inbound rate limit.
    pub rate_limited: u64,
}

/// Inbound rate limit: a token bucket of datagrams on wall time, so that a
/// flood on the port (a misconfigured router, an attacker) costs no more
/// than `per_s` decodes and signature checks a second. Stream transports
/// (serial) are limited by their baud rate and not counted.
#[derive(Debug, Clone, Copy)]
struct RateLimit {
    per_s: f64,
    burst: f64,
    tokens: f64,
    last: Option<tokio::time::Instant>,
}

impl RateLimit {
    /// `per_s` datagrams a second, bursts of a fifth of a second's worth.
    fn new(per_s: u32) -> RateLimit {
        let per_s = f64::from(per_s);
        let burst = (per_s / 5.0).max(1.0);
        RateLimit {
            per_s,
            burst,
            tokens: burst,
            last: None,
        }
    }

    fn admit(&mut self, now: tokio::time::Instant) -> bool {
        if let Some(last) = self.last {
            let dt = now.saturating_duration_since(last).as_secs_f64();
            self.tokens = (self.tokens + dt * self.per_s).min(self.burst);
        }
        self.last = Some(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// The bytes a stream transport delivered and the decoder has not taken yet.
#[derive(Debug, Default)]
struct Pending(VecDeque<u8>);

impl io::Read for Pending {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = buf.len().min(self.0.len());
        for (d, s) in buf.iter_mut().zip(self.0.drain(..n)) {
            *d = s;
        }
        Ok(n)
    }
}

/// A MAVLink 2 session with one autopilot.
pub struct MavLink<T> {
    transport: T,
    header: MavHeader,
    autopilot: (u8, u8),
    recv_timeout: Duration,
    buf: Vec<u8>,
    /// Stream transports: the decoder, which keeps a packet split over receives.
    stream: Option<MavlinkReader<Pending>>,
    signing: Option<mavlink::SigningData>,
    pending: VecDeque<MavMessage>,
    rate: Option<RateLimit>,
    /// Counters.
    pub counts: LinkCounts,
}

impl<T: std::fmt::Debug> std::fmt::Debug for MavLink<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MavLink")
            .field("transport", &self.transport)
            .field("header", &self.header)
            .field("autopilot", &self.autopilot)
            .field("signing", &self.signing.is_some())
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl<T: Transport> MavLink<T> {
    /// A session over `transport` as (`system_id`, `component_id`), accepting only `autopilot`.
    pub fn new(transport: T, ours: (u8, u8), autopilot: (u8, u8), recv_timeout: Duration) -> MavLink<T> {
        let stream = (transport.framing() == Framing::Stream).then(|| MavlinkReader::new(Pending::default()));
        MavLink {
            transport,
            header: MavHeader {
                system_id: u32::from(ours.0),
                component_id: ours.1,
                sequence: 0,
            },
            autopilot,
            recv_timeout,
            buf: vec![0u8; 65_536],
            stream,
            signing: None,
            pending: VecDeque::new(),
            rate: None,
            counts: LinkCounts::default(),
        }
    }

    /// Decode at most `per_s` datagrams a second (0: no limit); the rest
    /// are dropped undecoded and counted (`rate_limited`).
    pub fn with_rate_limit(mut self, per_s: u32) -> MavLink<T> {
        self.rate = (per_s > 0 && self.stream.is_none()).then(|| RateLimit::new(per_s));
        self
    }

    /// Sign what we send and accept only validly signed packets (`None`: no signing).
    pub fn with_signing(mut self, key: Option<&SigningKey>) -> MavLink<T> {
        self.signing = key.map(|k| {
            mavlink::SigningData::from_config(mavlink::SigningConfig::new(
                *k.bytes(),
                SIGNING_LINK_ID,
                true,
                false,
            ))
        });
        self
    }

    /// Whether signing is on.
    pub fn signing(&self) -> bool {
        self.signing.is_some()
    }

    /// The autopilot's (system, component).
    pub fn autopilot(&self) -> (u8, u8) {
        self.autopilot
    }

    /// Send one message (errors are counted and returned).
    pub async fn send(&mut self, message: &MavMessage) -> io::Result<()> {
        let mut bytes = Vec::with_capacity(280);
        mavlink::write_v2_msg_signed(&mut bytes, self.header, message, self.signing.as_ref())
            .map_err(|e| io::Error::other(e.to_string()))?;
        self.header.sequence = self.header.sequence.wrapping_add(1);
        match self.transport.send(&bytes).await {
            Ok(()) => {
                self.counts.sent += 1;
                Ok(())
            }
            Err(e) => {
                self.counts.send_errors += 1;
                Err(e)
            }
        }
    }

    /// The next message from the autopilot, or `None` after the receive timeout.
    pub async fn recv(&mut self) -> io::Result<Option<MavMessage>> {
        if let Some(m) = self.pending.pop_front() {
            return Ok(Some(m));
        }
        let until = tokio::time::Instant::now() + self.recv_timeout;
        loop {
            let n = match tokio::time::timeout_at(until, self.transport.recv(&mut self.buf)).await {
                Err(_) => return Ok(None),
                Ok(r) => r?,
            };
            if let Some(rate) = self.rate.as_mut() {
                if !rate.admit(tokio::time::Instant::now()) {
                    self.counts.rate_limited += 1;
                    continue;
                }
            }
            self.decode(n);
            if let Some(m) = self.pending.pop_front() {
                return Ok(Some(m));
            }
        }
    }

    /// Take the first `n` bytes of `buf`: one datagram, or the next piece of the stream.
    fn decode(&mut self, n: usize) {
        let mut frames = Vec::new();
        match self.stream.as_mut() {
            Some(reader) => {
                reader.get_mut().0.extend(&self.buf[..n]);
                while let Ok(raw) = reader.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
                    frames.push(raw);
                }
            }
            None => {
                let mut reader = MavlinkReader::new(&self.buf[..n]);
                while let Ok(raw) = reader.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
                    frames.push(raw);
                }
                if frames.is_empty() {
                    self.counts.garbage += 1;
                }
            }
        }
        for raw in frames {
            self.accept(&raw);
        }
    }

    /// One CRC-valid frame: signature, then sender, then the message.
    fn accept(&mut self, raw: &MAVLinkMessageRaw) {
        let MAVLinkMessageRaw::V2(v2) = raw else { return };
        if let Some(signing) = &self.signing {
            if !signing.verify_signature(v2) {
                if v2.incompatibility_flags() & mavlink::consts::v2::IFLAG_SIGNED == 0 {
                    self.counts.unsigned += 1;
                } else {
                    self.counts.bad_signature += 1;
                }
                return;
            }
        }
        if v2.system_id() != u32::from(self.autopilot.0) || v2.component_id() != self.autopilot.1 {
            self.counts.wrong_sender += 1;
            return;
        }
        match MavMessage::parse(MavlinkVersion::V2, v2.message_id(), v2.payload()) {
            Ok(m) => {
                self.counts.accepted += 1;
                self.pending.push_back(m);
            }
            Err(_) => self.counts.garbage += 1,
        }
    }
}

/// The telemetry in an autopilot message, if it carries any the daemon uses.
pub fn telemetry(message: &MavMessage) -> Option<Telemetry> {
    use dialect::MavLandedState as L;
    Some(match message {
        MavMessage::ATTITUDE_QUATERNION(d) => Telemetry::Attitude {
            t: VehicleTime::from_ms(u64::from(d.time_boot_ms)),
            q_wxyz: [d.q1, d.q2, d.q3, d.q4].map(f64::from),
            rate_body_rad_s: [d.rollspeed, d.pitchspeed, d.yawspeed].map(f64::from),
        },
        MavMessage::LOCAL_POSITION_NED(d) => Telemetry::Position {
            t: VehicleTime::from_ms(u64::from(d.time_boot_ms)),
            position_ned_m: [d.x, d.y, d.z].map(f64::from),
            velocity_ned_m_s: [d.vx, d.vy, d.vz].map(f64::from),
        },
        MavMessage::ODOMETRY(d)
            if d.frame_id == dialect::MavFrame::MAV_FRAME_LOCAL_NED
                && d.child_frame_id == dialect::MavFrame::MAV_FRAME_BODY_FRD =>
        {
            let [w, x, y, z] = d.q.map(f64::from);
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
            let v = q * nalgebra::Vector3::new(f64::from(d.vx), f64::from(d.vy), f64::from(d.vz));
            Telemetry::Position {
                t: VehicleTime::from_us(d.time_usec),
                position_ned_m: [d.x, d.y, d.z].map(f64::from),
                velocity_ned_m_s: v.into(),
            }
        }
        MavMessage::POSITION_TARGET_LOCAL_NED(d)
            if d.coordinate_frame == dialect::MavFrame::MAV_FRAME_LOCAL_NED =>
        {
            Telemetry::PositionTarget {
                position_ned_m: [d.x, d.y, d.z].map(f64::from),
            }
        }
        MavMessage::HEARTBEAT(d) => Telemetry::Status {
            armed: Some(
                d.base_mode
                    .contains(dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            ),
            in_air: None,
        },
        MavMessage::EXTENDED_SYS_STATE(d) => Telemetry::Status {
            armed: None,
            in_air: match d.landed_state {
                L::MAV_LANDED_STATE_IN_AIR | L::MAV_LANDED_STATE_TAKEOFF | L::MAV_LANDED_STATE_LANDING => {
                    Some(true)
                }
                L::MAV_LANDED_STATE_ON_GROUND => Some(false),
                _ => None,
            },
        },
        _ => return None,
    })
}

/// Our HEARTBEAT: a companion computer (MAV_TYPE_ONBOARD_CONTROLLER).
pub fn heartbeat(engaged: bool) -> MavMessage {
    MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: dialect::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: dialect::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: dialect::MavModeFlag::empty(),
        system_status: if engaged {
            dialect::MavState::MAV_STATE_CRITICAL
        } else {
            dialect::MavState::MAV_STATE_ACTIVE
        },
        mavlink_version: 3,
    })
}

/// MAV_CMD_SET_MESSAGE_INTERVAL for message `id` at `hz` to `target`.
pub fn set_message_interval(target: (u8, u8), id: u32, hz: f64) -> MavMessage {
    MavMessage::COMMAND_LONG(dialect::COMMAND_LONG_DATA {
        param1: id as f32,
        param2: (1e6 / hz) as f32,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command: dialect::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system: target.0,
        target_component: target.1,
        confirmation: 0,
    })
}

/// STATUSTEXT (truncated to 50 characters; MAV_SEVERITY number).
pub fn statustext(severity: u8, text: &str) -> MavMessage {
    let severity = match severity {
        0..=2 => dialect::MavSeverity::MAV_SEVERITY_CRITICAL,
        3 => dialect::MavSeverity::MAV_SEVERITY_ERROR,
        4 => dialect::MavSeverity::MAV_SEVERITY_WARNING,
        5 => dialect::MavSeverity::MAV_SEVERITY_NOTICE,
        _ => dialect::MavSeverity::MAV_SEVERITY_INFO,
    };
    let mut bytes = [0u8; 50];
    for (d, s) in bytes.iter_mut().zip(text.bytes()) {
        *d = s;
    }
    MavMessage::STATUSTEXT(dialect::STATUSTEXT_DATA {
        severity,
        text: bytes.into(),
        id: 0,
        chunk_seq: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "current_thread")]
    async fn only_the_autopilot_is_heard_and_garbage_is_counted() {
        let (a, b) = MemoryTransport::pair();
        let mut daemon = MavLink::new(a, (1, 191), (1, 1), Duration::from_millis(20));
        let mut autopilot = MavLink::new(b, (1, 1), (1, 191), Duration::from_millis(20));
        let mut stranger_end = MavLink::new(
            MemoryTransport::pair().0,
            (7, 1),
            (1, 191),
            Duration::from_millis(1),
        );
        let _ = &mut stranger_end;
        autopilot.send(&heartbeat(false)).await.unwrap();
        // A packet from system 7 on the same pipe.
        let mut bytes = Vec::new();
        let h = MavHeader {
            system_id: 7,
            component_id: 1,
            sequence: 0,
        };
        mavlink::write_v2_msg(&mut bytes, h, &heartbeat(false)).unwrap();
        autopilot.transport.send(&bytes).await.unwrap();
        autopilot.transport.send(b"garbage bytes").await.unwrap();
        assert!(matches!(
            daemon.recv().await.unwrap(),
            Some(MavMessage::HEARTBEAT(_))
        ));
        assert!(daemon.recv().await.unwrap().is_none(), "the rest times out");
        assert_eq!(daemon.counts.accepted, 1);
        assert_eq!(daemon.counts.wrong_sender, 1);
        assert_eq!(daemon.counts.garbage, 1);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_flood_beyond_the_rate_limit_is_dropped_undecoded_and_counted() {
        let (a, b) = MemoryTransport::pair();
        let mut daemon = MavLink::new(a, (1, 191), (1, 1), Duration::from_millis(20)).with_rate_limit(100);
        let mut autopilot = MavLink::new(b, (1, 1), (1, 191), Duration::from_millis(20));
        for _ in 0..1000 {
            autopilot.send(&heartbeat(false)).await.unwrap();
        }
        let started = tokio::time::Instant::now();
        while daemon.recv().await.unwrap().is_some() {}
        let elapsed = started.elapsed().as_secs_f64();
        let c = daemon.counts;
        assert_eq!(c.accepted + c.rate_limited, 1000, "{c:?}");
        // A burst of 20, then 100 a second.
        let allowed = 20.0 + 100.0 * elapsed + 1.0;
        assert!(
            c.accepted as f64 <= allowed,
            "{} accepted in {elapsed} s: {c:?}",
            c.accepted
        );
        assert!(c.accepted >= 20, "{c:?}");
        assert!(c.rate_limited >= 900, "{c:?}");
        // The limit refills: after a pause the autopilot is heard again.
        tokio::time::sleep(Duration::from_millis(100)).await;
        autopilot.send(&heartbeat(false)).await.unwrap();
        assert!(
            daemon.recv().await.unwrap().is_some(),
            "not heard after the flood"
        );
    }

    const KEY: [u8; 32] = [7u8; 32];

    fn pair_signed(
        daemon_key: Option<[u8; 32]>,
        autopilot_key: Option<[u8; 32]>,
    ) -> (MavLink<MemoryTransport>, MavLink<MemoryTransport>) {
        let (a, b) = MemoryTransport::pair();
        let k = |k: Option<[u8; 32]>| k.map(SigningKey::from_bytes);
        let daemon =
            MavLink::new(a, (1, 191), (1, 1), Duration::from_millis(20)).with_signing(k(daemon_key).as_ref());
        let autopilot = MavLink::new(b, (1, 1), (1, 191), Duration::from_millis(20))
            .with_signing(k(autopilot_key).as_ref());
        (daemon, autopilot)
    }

    #[tokio::test(flavor = "current_thread")]
    async fn with_signing_only_validly_signed_packets_are_heard() {
        // Signed with the right key: heard, both ways.
        let (mut daemon, mut autopilot) = pair_signed(Some(KEY), Some(KEY));
        autopilot.send(&heartbeat(false)).await.unwrap();
        assert!(matches!(
            daemon.recv().await.unwrap(),
            Some(MavMessage::HEARTBEAT(_))
        ));
        daemon.send(&heartbeat(true)).await.unwrap();
        assert!(matches!(
            autopilot.recv().await.unwrap(),
            Some(MavMessage::HEARTBEAT(_))
        ));
        assert_eq!(autopilot.counts.accepted, 1);
        assert_eq!((daemon.counts.unsigned, daemon.counts.bad_signature), (0, 0));

        // Unsigned: ignored and counted.
        let (mut daemon, mut autopilot) = pair_signed(Some(KEY), None);
        autopilot.send(&heartbeat(false)).await.unwrap();
        assert!(daemon.recv().await.unwrap().is_none());
        assert_eq!((daemon.counts.accepted, daemon.counts.unsigned), (0, 1));

        // Signed with another key: ignored and counted.
        let (mut daemon, mut autopilot) = pair_signed(Some(KEY), Some([8u8; 32]));
        autopilot.send(&heartbeat(false)).await.unwrap();
        assert!(daemon.recv().await.unwrap().is_none());
        assert_eq!((daemon.counts.accepted, daemon.counts.bad_signature), (0, 1));
        // ... and the other side refuses what the daemon signs.
        daemon.send(&heartbeat(false)).await.unwrap();
        assert!(autopilot.recv().await.unwrap().is_none());
        assert_eq!(autopilot.counts.bad_signature, 1);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_replayed_signed_packet_is_refused() {
        let (mut daemon, mut autopilot) = pair_signed(Some(KEY), None);
        let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new(KEY, 0, true, false));
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let mut bytes = Vec::new();
        mavlink::write_v2_msg_signed(&mut bytes, h, &heartbeat(false), Some(&signing)).unwrap();
        autopilot.transport.send(&bytes).await.unwrap();
        autopilot.transport.send(&bytes).await.unwrap();
        assert!(daemon.recv().await.unwrap().is_some());
        assert!(daemon.recv().await.unwrap().is_none(), "the replay is heard");
        assert_eq!((daemon.counts.accepted, daemon.counts.bad_signature), (1, 1));
    }

    #[tokio::test(flavor = "current_thread")]
    async fn without_signing_signed_packets_are_still_heard() {
        let (mut daemon, mut autopilot) = pair_signed(None, Some(KEY));
        autopilot.send(&heartbeat(false)).await.unwrap();
        assert!(daemon.recv().await.unwrap().is_some());
    }

    /// Bytes in pieces of `chunk`: a serial line's view of the same packets.
    #[derive(Debug)]
    struct Trickle {
        rx: tokio::sync::mpsc::UnboundedReceiver<Vec<u8>>,
        chunk: usize,
        rest: VecDeque<u8>,
    }

    impl Transport for Trickle {
        async fn send(&mut self, _bytes: &[u8]) -> io::Result<()> {
            Ok(())
        }

        async fn recv(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            if self.rest.is_empty() {
                match self.rx.recv().await {
                    Some(d) => self.rest.extend(d),
                    None => std::future::pending().await,
                }
            }
            let n = self.chunk.min(buf.len()).min(self.rest.len());
            for (d, s) in buf.iter_mut().zip(self.rest.drain(..n)) {
                *d = s;
            }
            Ok(n)
        }

        fn framing(&self) -> Framing {
            Framing::Stream
        }
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_byte_stream_is_reassembled_across_receives_and_noise() {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        let trickle = Trickle {
            rx,
            chunk: 5,
            rest: VecDeque::new(),
        };
        let key = SigningKey::from_bytes(KEY);
        let mut daemon =
            MavLink::new(trickle, (1, 191), (1, 1), Duration::from_millis(20)).with_signing(Some(&key));
        let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new(KEY, 0, true, false));
        let mut bytes = b"\xfd\x09 line noise \x00\xff".to_vec();
        for seq in 0..3u8 {
            let h = MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: seq,
            };
            mavlink::write_v2_msg_signed(&mut bytes, h, &statustext(6, "hello"), Some(&signing)).unwrap();
            bytes.extend_from_slice(b"junk");
        }
        tx.send(bytes).unwrap();
        for _ in 0..3 {
            assert!(
                matches!(daemon.recv().await.unwrap(), Some(MavMessage::STATUSTEXT(_))),
                "{:?}",
                daemon.counts
            );
        }
        assert!(daemon.recv().await.unwrap().is_none());
        assert_eq!(daemon.counts.accepted, 3);
        assert_eq!(daemon.counts.bad_signature + daemon.counts.unsigned, 0);
    }

    #[test]
    fn endpoints_parse_and_bad_ones_say_why() {
        assert_eq!(
            Endpoint::parse("udp:127.0.0.1:14540").unwrap(),
            Endpoint::Udp(([127, 0, 0, 1], 14540).into())
        );
        assert_eq!(
            Endpoint::parse("serial:/dev/ttyS0:921600").unwrap(),
            Endpoint::Serial {
                path: "/dev/ttyS0".into(),
                baud: 921_600
            }
        );
        assert_eq!(
            Endpoint::parse("serial:/dev/serial/by-id/usb-PX4:57600").unwrap(),
            Endpoint::Serial {
                path: "/dev/serial/by-id/usb-PX4".into(),
                baud: 57_600
            }
        );
        for (bad, says) in [
            ("serial:/dev/ttyS0", "expected serial:DEVICE:BAUD"),
            ("serial::921600", "expected serial:DEVICE:BAUD"),
            ("serial:/dev/ttyS0:fast", "baud rate `fast` is not a number"),
            ("serial:/dev/ttyS0:0", "outside"),
            (
                "tcp:127.0.0.1:5760",
                "expected udp:HOST:PORT or serial:DEVICE:BAUD",
            ),
            ("udp:127.0.0.1:0", "port 0"),
            ("udp:127.0.0.1:x", "port must be"),
        ] {
            let e = Endpoint::parse(bad).unwrap_err();
            assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
        }
        let e = Endpoint::parse("serial:").unwrap_err();
        assert!(e.contains("expected serial:DEVICE:BAUD"), "{e}");
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_missing_serial_device_is_an_error_naming_it() {
        let e = SerialTransport::open(Path::new("/dev/propguard-no-such-tty"), 921_600).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("/dev/propguard-no-such-tty") && text.contains("921600"),
            "{text}"
        );
    }

    fn key_file(tag: &str, contents: &[u8], mode: u32) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("propguard-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(tag);
        std::fs::write(&path, contents).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        }
        path
    }

    #[test]
    fn key_files_are_read_and_bad_ones_refused_naming_the_file() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = SigningKey::read(&key_file("hex", hex.as_bytes(), 0o600)).unwrap();
        assert_eq!((k.bytes()[1], k.bytes()[31]), (0x11, 0xff));
        assert_eq!(format!("{k:?}"), "SigningKey(..)", "the secret is never printed");
        let raw = SigningKey::read(&key_file("raw", &[9u8; 32], 0o400)).unwrap();
        assert_eq!(raw.bytes(), &[9u8; 32]);
        let refusals = [
            (key_file("short", b"0011", 0o600), "found 4 bytes"),
            (key_file("long", &[0u8; 33], 0o600), "found 33 bytes"),
            (
                std::env::temp_dir().join("propguard-no-such-key"),
                "cannot read it",
            ),
        ];
        for (path, says) in refusals {
            let e = SigningKey::read(&path).unwrap_err().to_string();
            assert!(e.contains(&path.display().to_string()) && e.contains(says), "{e}");
        }
        #[cfg(unix)]
        for mode in [0o640, 0o604, 0o660, 0o610] {
            let path = key_file(&format!("mode{mode:o}"), &[9u8; 32], mode);
            let e = SigningKey::read(&path).unwrap_err().to_string();
            assert!(
                e.contains(&path.display().to_string())
                    && e.contains(&format!("{mode:04o}"))
                    && e.contains("chmod 600"),
                "{e}"
            );
        }
    }
}
