//! A minimal ground station on the mavlink crate: enough to fly the SITL from
//! tests and benchmarks (and a reference for the daemon's link).
//!
//! It connects `udpout` to the server and sends a HEARTBEAT at once, because
//! a `udpin` endpoint cannot answer before it has heard from its peer. Every
//! wait has a timeout (the mavlink crate skips bad packets silently, so a
//! receive without one can hang). Messages are taken only from the vehicle
//! (system 1, component 1).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use mavlink::{AsyncConnectable, AsyncMavConnection, MavHeader, MavlinkVersion, UdpConfig, UdpMode};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use super::link::{Connection, COMPONENT_ID, SYSTEM_ID};

/// A ground station connected to one SITL.
pub struct GroundStation {
    conn: Arc<Connection>,
    rx: mpsc::UnboundedReceiver<MavMessage>,
    task: JoinHandle<()>,
    header: MavHeader,
}

impl std::fmt::Debug for GroundStation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GroundStation")
            .field("header", &self.header)
            .finish_non_exhaustive()
    }
}

impl GroundStation {
    /// Our system id (a ground station's usual 255).
    pub const SYSTEM_ID: u8 = 255;
    /// Our component id (MAV_COMP_ID_MISSIONPLANNER).
    pub const COMPONENT_ID: u8 = 190;

    /// Connect to a SITL listening at `server`.
    pub async fn connect(server: SocketAddr) -> std::io::Result<GroundStation> {
        GroundStation::connect_signed(server, None).await
    }

    /// Connect, signing every packet with `key` when given.
    pub async fn connect_signed(server: SocketAddr, key: Option<[u8; 32]>) -> std::io::Result<GroundStation> {
        let any: SocketAddr = match server {
            SocketAddr::V4(a) if a.ip().is_loopback() => ([127, 0, 0, 1], 0).into(),
            SocketAddr::V4(_) => ([0, 0, 0, 0], 0).into(),
            SocketAddr::V6(_) => ([0u16; 8], 0).into(),
        };
        let socket = std::net::UdpSocket::bind(any)?;
        socket.connect(server)?;
        let mut conn = UdpConfig::from_socket(socket, UdpMode::Udpout)?
            .connect_async::<MavMessage>()
            .await?;
        conn.set_protocol_version(MavlinkVersion::V2);
        if let Some(key) = key {
            conn.setup_signing(Some(mavlink::SigningConfig::new(key, 1, true, false)));
        }
        let conn = Arc::new(conn);
        let (tx, rx) = mpsc::unbounded_channel();
        let reader = conn.clone();
        let task = tokio::spawn(async move {
            loop {
                match reader.recv().await {
                    Ok((h, m)) if h.system_id == u32::from(SYSTEM_ID) && h.component_id == COMPONENT_ID => {
                        if tx.send(m).is_err() {
                            return;
                        }
                    }
                    Ok(_) => {}
                    Err(_) => tokio::time::sleep(Duration::from_millis(1)).await,
                }
            }
        });
        let header = MavHeader {
            system_id: u32::from(Self::SYSTEM_ID),
            component_id: Self::COMPONENT_ID,
            sequence: 0,
        };
        let gcs = GroundStation {
            conn,
            rx,
            task,
            header,
        };
        gcs.heartbeat().await?;
        Ok(gcs)
    }

    /// Send one message.
    pub async fn send(&self, message: &MavMessage) -> std::io::Result<()> {
        self.conn
            .send(&self.header, message)
            .await
            .map(|_| ())
            .map_err(|e| std::io::Error::other(e.to_string()))
    }

    /// Send a ground-station HEARTBEAT.
    pub async fn heartbeat(&self) -> std::io::Result<()> {
        self.send(&MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: dialect::MavType::MAV_TYPE_GCS,
            autopilot: dialect::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: dialect::MavModeFlag::empty(),
            system_status: dialect::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }))
        .await
    }

    /// The next message from the vehicle, or `None` after `timeout`.
    pub async fn next(&mut self, timeout: Duration) -> Option<MavMessage> {
        tokio::time::timeout(timeout, self.rx.recv()).await.ok().flatten()
    }

    /// Every message received so far and not yet taken.
    pub fn drain(&mut self) -> Vec<MavMessage> {
        let mut all = Vec::new();
        while let Ok(m) = self.rx.try_recv() {
            all.push(m);
        }
        all
    }

    /// Wait until `f` picks a message (`Some`), at most `timeout`; messages
    /// it passes over are dropped.
    pub async fn wait_for<T>(
        &mut self,
        timeout: Duration,
        mut f: impl FnMut(&MavMessage) -> Option<T>,
    ) -> Option<T> {
        let until = tokio::time::Instant::now() + timeout;
        loop {
            let left = until.checked_duration_since(tokio::time::Instant::now())?;
            let m = self.next(left).await?;
            if let Some(t) = f(&m) {
                return Some(t);
            }
        }
    }

    /// Send COMMAND_LONG and wait for its COMMAND_ACK (at most `timeout`).
    pub async fn command(
        &mut self,
        command: MavCmd,
        params: [f32; 7],
        timeout: Duration,
    ) -> Option<MavResult> {
        let [param1, param2, param3, param4, param5, param6, param7] = params;
        self.send(&MavMessage::COMMAND_LONG(dialect::COMMAND_LONG_DATA {
            param1,
            param2,
            param3,
            param4,
            param5,
            param6,
            param7,
            command,
            target_system: SYSTEM_ID,
            target_component: COMPONENT_ID,
            confirmation: 0,
        }))
        .await
        .ok()?;
        self.wait_for(timeout, |m| match m {
            MavMessage::COMMAND_ACK(a) if a.command == command => Some(a.result),
            _ => None,
        })
        .await
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL for message `id` (µs; −1 off, 0 default).
    pub async fn set_message_interval(
        &mut self,
        id: u32,
        interval_us: f32,
        timeout: Duration,
    ) -> Option<MavResult> {
        self.command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
            timeout,
        )
        .await
    }

    /// SET_ACTUATOR_CONTROL_TARGET group 0 with M1..M4 = `motors`, unstamped.
    pub async fn actuator_override(&self, motors: [f32; 4]) -> std::io::Result<()> {
        self.actuator_override_at(motors, 0).await
    }

    /// The same, stamped with the vehicle time (µs) of the state it answers,
    /// as the PropGuard daemon does (what a lock-step SITL waits for).
    pub async fn actuator_override_at(&self, motors: [f32; 4], time_usec: u64) -> std::io::Result<()> {
        let mut controls = [0.0f32; 8];
        controls[..4].copy_from_slice(&motors);
        self.send(&MavMessage::SET_ACTUATOR_CONTROL_TARGET(
            dialect::SET_ACTUATOR_CONTROL_TARGET_DATA {
                time_usec,
                controls,
                group_mlx: 0,
                target_system: SYSTEM_ID,
                target_component: COMPONENT_ID,
            },
        ))
        .await
    }
}

impl Drop for GroundStation {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Vehicle time (s) of a timestamped telemetry message.
pub fn vehicle_time_s(m: &MavMessage) -> Option<f64> {
    match m {
        MavMessage::ATTITUDE_QUATERNION(d) => Some(f64::from(d.time_boot_ms) / 1e3),
        MavMessage::ATTITUDE(d) => Some(f64::from(d.time_boot_ms) / 1e3),
        MavMessage::LOCAL_POSITION_NED(d) => Some(f64::from(d.time_boot_ms) / 1e3),
        MavMessage::ODOMETRY(d) => Some(d.time_usec as f64 / 1e6),
        MavMessage::ACTUATOR_OUTPUT_STATUS(d) => Some(d.time_usec as f64 / 1e6),
        _ => None,
    }
}

/// The text of a STATUSTEXT (first chunk only).
pub fn status_text(m: &MavMessage) -> Option<(dialect::MavSeverity, String)> {
    match m {
        MavMessage::STATUSTEXT(d) => Some((d.severity, d.text.to_str().unwrap_or("").to_string())),
        _ => None,
    }
}
