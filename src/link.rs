//! The MAVLink edge: a byte transport behind a trait (UDP, in-memory for
//! tests), MAVLink 2 framing with the mavlink crate, and the translation of
//! the autopilot's messages into [`Telemetry`].
//!
//! Promises: every receive waits at most `recv_timeout` (the mavlink crate
//! skips bad bytes silently, so a receive without a timeout could hang);
//! only packets from the configured autopilot system/component are handed
//! on (others are counted); a datagram that holds no valid MAVLink 2 packet is
//! counted as garbage, never a panic; every packet we send carries our own
//! system/component id and a running sequence number.

use std::collections::VecDeque;
use std::io;
use std::net::SocketAddr;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use propguard_core::detect::VehicleTime;

use crate::core::state::Telemetry;

/// Moves whole datagrams.
pub trait Transport: Send {
    /// Send one datagram.
    fn send(&mut self, bytes: &[u8]) -> impl std::future::Future<Output = io::Result<()>> + Send;
    /// Receive one datagram into `buf`; returns its length.
    fn recv(&mut self, buf: &mut [u8]) -> impl std::future::Future<Output = io::Result<usize>> + Send;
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

/// Counters of the link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounts {
    /// Packets accepted from the autopilot.
    pub accepted: u64,
    /// Packets from another system/component (ignored).
    pub wrong_sender: u64,
    /// Datagrams with no valid MAVLink 2 packet.
    pub garbage: u64,
    /// Packets sent.
    pub sent: u64,
    /// Send errors.
    pub send_errors: u64,
}

/// A MAVLink 2 session with one autopilot.
#[derive(Debug)]
pub struct MavLink<T> {
    transport: T,
    header: MavHeader,
    autopilot: (u8, u8),
    recv_timeout: Duration,
    buf: Vec<u8>,
    pending: VecDeque<MavMessage>,
    /// Counters.
    pub counts: LinkCounts,
}

impl<T: Transport> MavLink<T> {
    /// A session over `transport` as (`system_id`, `component_id`), accepting only `autopilot`.
    pub fn new(transport: T, ours: (u8, u8), autopilot: (u8, u8), recv_timeout: Duration) -> MavLink<T> {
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
            pending: VecDeque::new(),
            counts: LinkCounts::default(),
        }
    }

    /// The autopilot's (system, component).
    pub fn autopilot(&self) -> (u8, u8) {
        self.autopilot
    }

    /// Send one message (errors are counted and returned).
    pub async fn send(&mut self, message: &MavMessage) -> io::Result<()> {
        let mut bytes = Vec::with_capacity(280);
        mavlink::write_v2_msg(&mut bytes, self.header, message)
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
            self.decode_datagram(n);
            if let Some(m) = self.pending.pop_front() {
                return Ok(Some(m));
            }
        }
    }

    fn decode_datagram(&mut self, n: usize) {
        let mut reader = MavlinkReader::new(&self.buf[..n]);
        let mut any = false;
        while let Ok((h, m)) = reader.read_message::<MavMessage>(MavlinkVersion::V2) {
            any = true;
            if h.system_id == u32::from(self.autopilot.0) && h.component_id == self.autopilot.1 {
                self.counts.accepted += 1;
                self.pending.push_back(m);
            } else {
                self.counts.wrong_sender += 1;
            }
        }
        if !any {
            self.counts.garbage += 1;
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
        MavMessage::ACTUATOR_OUTPUT_STATUS(d) if d.active >= 4 => Telemetry::MotorOutputs {
            t: VehicleTime::from_us(d.time_usec),
            command: std::array::from_fn(|i| f64::from(d.actuator[i])),
        },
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
}
