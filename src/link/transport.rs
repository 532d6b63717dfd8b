//! Byte transports to the autopilot: UDP, serial and an in-memory pair for
//! tests, behind one trait, and the `udp:`/`serial:` endpoint syntax.

use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::LinkError;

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

/// An endpoint's text that says no endpoint, and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{text}`: {reason}")]
pub struct EndpointError {
    /// The text given.
    pub text: String,
    /// What is wrong with it.
    pub reason: String,
}

impl EndpointError {
    fn new(text: &str, reason: impl Into<String>) -> EndpointError {
        EndpointError {
            text: text.into(),
            reason: reason.into(),
        }
    }
}

impl Endpoint {
    /// Parse `udp:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`; the
    /// error says what is wrong with the text.
    pub fn parse(text: &str) -> Result<Endpoint, EndpointError> {
        if let Some(rest) = text.strip_prefix("serial:") {
            let usage =
                || EndpointError::new(text, "expected serial:DEVICE:BAUD, e.g. serial:/dev/ttyS0:921600");
            let (path, baud) = rest.rsplit_once(':').ok_or_else(usage)?;
            if path.is_empty() {
                return Err(usage());
            }
            let baud: u32 = baud
                .parse()
                .map_err(|_| EndpointError::new(text, format!("baud rate `{baud}` is not a number")))?;
            if !(50..=20_000_000).contains(&baud) {
                return Err(EndpointError::new(
                    text,
                    format!("baud rate {baud} is outside 50..=20000000"),
                ));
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
pub fn parse_udp(text: &str) -> Result<SocketAddr, EndpointError> {
    use std::net::ToSocketAddrs;
    let usage = || EndpointError::new(text, "expected udp:HOST:PORT or serial:DEVICE:BAUD");
    let rest = text
        .strip_prefix("udpout:")
        .or_else(|| text.strip_prefix("udp:"))
        .ok_or_else(usage)?;
    let (host, port) = rest.rsplit_once(':').ok_or_else(usage)?;
    let port: u16 = port
        .parse()
        .map_err(|_| EndpointError::new(text, "port must be 1..65535"))?;
    if port == 0 {
        return Err(EndpointError::new(text, "port 0 cannot be sent to"));
    }
    let host = host.trim_start_matches('[').trim_end_matches(']');
    (host, port)
        .to_socket_addrs()
        .map_err(|e| EndpointError::new(text, e.to_string()))?
        .next()
        .ok_or_else(|| EndpointError::new(text, "resolves to no address"))
}

#[cfg(test)]
mod tests {
    use super::*;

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
            let e = Endpoint::parse(bad).unwrap_err().to_string();
            assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
        }
        let e = Endpoint::parse("serial:").unwrap_err().to_string();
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
}
