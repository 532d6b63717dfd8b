//! The MAVLink edge: a byte transport behind a trait ([`transport`]: UDP,
//! serial, in-memory for tests), MAVLink 2 framing and optional message
//! signing ([`signing`]) with the mavlink crate. What the messages mean is
//! [`crate::protocol`]'s.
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
use std::path::PathBuf;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message};

mod signing;
mod transport;

pub use signing::{KeyFormatError, SigningKey, SIGNING_LINK_ID};
pub use transport::{
    parse_udp, Endpoint, EndpointError, Framing, MemoryTransport, SerialTransport, Transport, UdpTransport,
};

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

    /// Our own (system, component), as every message we send says.
    pub fn ours(&self) -> (u8, u8) {
        // The header's system id was made from a u8 (`MavLink::new`).
        (self.header.system_id as u8, self.header.component_id)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{heartbeat, statustext};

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
}
