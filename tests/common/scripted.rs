//! A scripted autopilot over loopback UDP and a decision core with constant
//! stand-in policies: the daemon's loop against a peer that says exactly
//! what a test wants, with no models and no ONNX Runtime.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use propguard::autopilot::Autopilot;
use propguard::config::{EngageMode, SupervisorConfig};
use propguard::daemon::{run_loop, LoopConfig, RunReport};
use propguard::link::{MavLink, SigningKey, UdpTransport};
use propguard::notify::Notifier;
use propguard::policy::{Policies, PolicyInfo, PolicyModel};
use propguard::px4::bridge::Px4Bridge;
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::supervisor::Supervisor;
use propguard_core::Airframe;
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

pub const AUTOPILOT: MavHeader = MavHeader {
    system_id: 1,
    component_id: 1,
    sequence: 0,
};

pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

pub fn frame(header: MavHeader, m: &MavMessage, signing: Option<&mavlink::SigningData>) -> Vec<u8> {
    let mut bytes = Vec::new();
    mavlink::write_v2_msg_signed(&mut bytes, header, m, signing).unwrap();
    bytes
}

pub fn decode_all(bytes: &[u8], signing: Option<&mavlink::SigningData>) -> Vec<(MavHeader, MavMessage)> {
    let mut reader = MavlinkReader::new(bytes);
    let mut out = Vec::new();
    while let Ok(m) = reader.read_message_signed::<MavMessage>(MavlinkVersion::V2, signing) {
        out.push(m);
    }
    out
}

/// A stand-in autopilot on a loopback port: learns the daemon's address from its first datagram.
pub struct RawAutopilot {
    pub socket: UdpSocket,
}

impl RawAutopilot {
    pub async fn bind() -> RawAutopilot {
        RawAutopilot {
            socket: UdpSocket::bind("127.0.0.1:0").await.unwrap(),
        }
    }

    pub fn addr(&self) -> SocketAddr {
        self.socket.local_addr().unwrap()
    }

    /// Wait for the daemon's first datagram and talk only to it from then on.
    pub async fn accept(&self) -> Vec<u8> {
        let mut buf = vec![0u8; 2048];
        let (n, from) = tokio::time::timeout(Duration::from_secs(5), self.socket.recv_from(&mut buf))
            .await
            .expect("the daemon spoke")
            .unwrap();
        self.socket.connect(from).await.unwrap();
        buf.truncate(n);
        buf
    }

    pub async fn send(&self, bytes: &[u8]) {
        self.socket.send(bytes).await.unwrap();
    }

    /// One step of the script: send `messages` as the autopilot, then hear
    /// the daemon until `until`; what it sent, decoded.
    pub async fn step(&self, messages: &[MavMessage], until: tokio::time::Instant) -> Vec<MavMessage> {
        for m in messages {
            self.send(&frame(AUTOPILOT, m, None)).await;
        }
        let mut heard = Vec::new();
        let mut buf = vec![0u8; 2048];
        while let Ok(Ok(n)) = tokio::time::timeout_at(until, self.socket.recv(&mut buf)).await {
            heard.extend(decode_all(&buf[..n], None).into_iter().map(|(_, m)| m));
        }
        heard
    }
}

/// Always the same action.
#[derive(Debug)]
struct Constant(PolicyInfo);

impl PolicyModel for Constant {
    fn info(&self) -> &PolicyInfo {
        &self.0
    }
    fn act(&mut self, _obs: &[f32], out: &mut [f32]) -> Result<(), propguard::policy::InferenceError> {
        out.fill(0.0);
        Ok(())
    }
}

pub fn constant(canonical: MotorHealth) -> Box<dyn PolicyModel> {
    Box::new(Constant(PolicyInfo {
        path: "constant".into(),
        motors: canonical.working_count(),
        canonical,
        action_scale_n: 2.25,
        action_delay_steps: 0,
        attitude_error: propguard_core::control::AttitudeError::RotationVector,
        dt_s: 0.01,
        history_steps: 0,
        airframe: "paper".into(),
        commit: None,
        shaping: None,
    }))
}

/// A decision core with the real residual detector and constant policies.
pub fn stand_in_core(engage: EngageMode) -> Supervisor {
    let airframe = Airframe::paper();
    let config = SupervisorConfig {
        engage,
        ..SupervisorConfig::default()
    };
    let detector = propguard_core::detector::Residual::new(
        &airframe,
        config.gyro_noise_rad_s,
        config.residual_threshold,
        config.residual_ticks,
    )
    .unwrap();
    let m1 = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
    let policies = Policies {
        four: Some(constant(MotorHealth::ALL_WORKING)),
        three: Some(constant(m1)),
        two: Some(constant(m1.with_failed(Motor::M2))),
    };
    Supervisor::new(airframe, config.params(None), Box::new(detector), policies)
}

/// One 10 ms step of a PX4 hovering at 5 m (vehicle time `ms`) at 45 %
/// thrust: attitude, position (if `with_position`), its motor outputs, and
/// every 100 ms HEARTBEAT and EXTENDED_SYS_STATE.
pub fn hover_step(ms: u32, with_position: bool) -> Vec<MavMessage> {
    let mut out = vec![MavMessage::ATTITUDE_QUATERNION(
        dialect::ATTITUDE_QUATERNION_DATA {
            time_boot_ms: ms,
            q1: 1.0,
            ..Default::default()
        },
    )];
    if with_position {
        out.push(MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
            time_boot_ms: ms,
            z: -5.0,
            ..Default::default()
        }));
    }
    let mut actuator = [0.0f32; 32];
    actuator[..4].fill(0.45);
    out.push(MavMessage::ACTUATOR_OUTPUT_STATUS(
        dialect::ACTUATOR_OUTPUT_STATUS_DATA {
            time_usec: u64::from(ms) * 1000,
            active: 4,
            actuator,
        },
    ));
    if ms.is_multiple_of(100) {
        out.push(MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
            mavtype: dialect::MavType::MAV_TYPE_QUADROTOR,
            autopilot: dialect::MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: dialect::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
            custom_mode: 0,
        }));
        out.push(MavMessage::EXTENDED_SYS_STATE(dialect::EXTENDED_SYS_STATE_DATA {
            vtol_state: dialect::MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: dialect::MavLandedState::MAV_LANDED_STATE_IN_AIR,
        }));
    }
    out
}

/// The loop's settings against a scripted autopilot: 100 Hz streams, the
/// motors reclaimed 15 ms after an override stops, the link lost after
/// 500 ms; `autopilot` as the config would name it (`None`: the loop tells
/// from the HEARTBEAT).
pub fn loop_config(autopilot: Option<Autopilot>) -> LoopConfig {
    LoopConfig {
        stream_hz: 100.0,
        reclaim_after: Duration::from_millis(15),
        link_timeout: Duration::from_millis(500),
        autopilot,
        pwm_range_us: (1000.0, 2000.0),
        model_file: None,
        engagement_file: None,
        motor_curve: None,
        record_all_topics: false,
    }
}

/// The daemon's loop (`daemon::run_loop`, as `main` runs it) over loopback
/// UDP to `autopilot`, overriding through MAVLink and, with `bridge`,
/// publishing to PX4's DDS side there; returns its stop token and result.
pub fn spawn_loop(
    autopilot: SocketAddr,
    core: Supervisor,
    key: Option<SigningKey>,
    notifier: Option<Notifier>,
    bridge: Option<Box<dyn Px4Bridge>>,
    config: LoopConfig,
) -> (CancellationToken, tokio::task::JoinHandle<RunReport>) {
    let token = CancellationToken::new();
    let stop = token.clone();
    let handle = tokio::spawn(async move {
        let transport = UdpTransport::connect(autopilot).await.unwrap();
        let mav =
            MavLink::new(transport, (1, 191), (1, 1), Duration::from_millis(20)).with_signing(key.as_ref());
        run_loop(
            mav,
            core,
            Box::new(propguard::actuator::SetActuatorControlTarget),
            bridge,
            config,
            None,
            notifier,
            stop,
        )
        .await
        .expect("loop")
    });
    (token, handle)
}
