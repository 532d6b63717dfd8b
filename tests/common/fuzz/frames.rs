//! MAVLink for the link and daemon-loop fuzz targets: framing (signed or
//! not), the adversarial messages a hostile or broken autopilot could send
//! (NaN/inf/huge fields, any time, strangers' ids), and a scripted
//! transport that plays bytes to a `MavLink` and keeps what it sends — so
//! that both targets drive the real link code without a socket.

use std::collections::VecDeque;
use std::io;
use std::sync::{Arc, Mutex};

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::MavHeader;
use propguard::link::{Framing, Transport};
use propguard::protocol;
use proptest::prelude::*;
use tokio_util::sync::CancellationToken;

use super::{wild_f32, wild_us};

/// The signing key of the signed cases.
pub const KEY: [u8; 32] = [0x3c; 32];
/// The autopilot's (system, component) id.
pub const AUTOPILOT: (u8, u8) = (1, 1);

/// `m` as a MAVLink 2 frame from `header`, signed with `signing` if given.
pub fn frame(header: MavHeader, m: &MavMessage, signing: Option<&mavlink::SigningData>) -> Vec<u8> {
    let mut bytes = Vec::new();
    mavlink::write_v2_msg_signed(&mut bytes, header, m, signing).expect("encode");
    bytes
}

/// A sender's (system, component) id: mostly the autopilot, else any (ids
/// wider than a byte too, as `MavHeader` takes them).
pub fn sender32() -> impl Strategy<Value = (u32, u8)> {
    prop_oneof![
        4 => Just((1u32, 1u8)),
        1 => any::<(u8, u8)>().prop_map(|(s, c)| (u32::from(s), c)),
        1 => (any::<u32>(), any::<u8>()),
    ]
}

/// An adversarial message of a type the daemon reads (or ignores).
pub fn message() -> impl Strategy<Value = MavMessage> {
    let f = wild_f32;
    prop_oneof![
        (any::<u32>(), prop::array::uniform7(f())).prop_map(|(t, v)| {
            MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: t,
                q1: v[0],
                q2: v[1],
                q3: v[2],
                q4: v[3],
                rollspeed: v[4],
                pitchspeed: v[5],
                yawspeed: v[6],
                ..Default::default()
            })
        }),
        (any::<u32>(), prop::array::uniform6(f())).prop_map(|(t, v)| {
            MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
                time_boot_ms: t,
                x: v[0],
                y: v[1],
                z: v[2],
                vx: v[3],
                vy: v[4],
                vz: v[5],
            })
        }),
        (wild_us(), prop::array::uniform10(f()), any::<bool>()).prop_map(|(t, v, frames)| {
            MavMessage::ODOMETRY(dialect::ODOMETRY_DATA {
                time_usec: t,
                x: v[0],
                y: v[1],
                z: v[2],
                q: [v[3], v[4], v[5], v[6]],
                vx: v[7],
                vy: v[8],
                vz: v[9],
                frame_id: if frames {
                    dialect::MavFrame::MAV_FRAME_LOCAL_NED
                } else {
                    dialect::MavFrame::MAV_FRAME_BODY_FRD
                },
                child_frame_id: dialect::MavFrame::MAV_FRAME_BODY_FRD,
                ..Default::default()
            })
        }),
        (wild_us(), any::<u32>(), prop::array::uniform4(f())).prop_map(|(t, active, v)| {
            let mut actuator = [0.0f32; 32];
            actuator[..4].copy_from_slice(&v);
            MavMessage::ACTUATOR_OUTPUT_STATUS(dialect::ACTUATOR_OUTPUT_STATUS_DATA {
                time_usec: t,
                active: active % 40,
                actuator,
            })
        }),
        prop::array::uniform3(f()).prop_map(|v| {
            MavMessage::POSITION_TARGET_LOCAL_NED(dialect::POSITION_TARGET_LOCAL_NED_DATA {
                x: v[0],
                y: v[1],
                z: v[2],
                coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            })
        }),
        any::<u8>().prop_map(|m| {
            MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
                base_mode: dialect::MavModeFlag::from_bits_truncate(m),
                ..Default::default()
            })
        }),
        (0u8..6).prop_map(|l| {
            let landed_state = match l {
                0 => dialect::MavLandedState::MAV_LANDED_STATE_UNDEFINED,
                1 => dialect::MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                2 => dialect::MavLandedState::MAV_LANDED_STATE_IN_AIR,
                3 => dialect::MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                _ => dialect::MavLandedState::MAV_LANDED_STATE_LANDING,
            };
            MavMessage::EXTENDED_SYS_STATE(dialect::EXTENDED_SYS_STATE_DATA {
                landed_state,
                ..Default::default()
            })
        }),
        "[ -~]{0,60}".prop_map(|s| protocol::statustext(6, &s)),
    ]
}

// ================================================================ transports

/// A scripted autopilot end: hands out `incoming` one receive at a time;
/// once it is empty, lets one receive time out (so the loop ticks what is
/// waiting), then cancels `done`. Keeps everything sent.
#[derive(Debug)]
pub struct Script {
    pub incoming: VecDeque<Vec<u8>>,
    pub framing: Framing,
    pub sent: Arc<Mutex<Vec<Vec<u8>>>>,
    pub done: Option<CancellationToken>,
    pub drained: bool,
}

impl Transport for Script {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.sent.lock().unwrap().push(bytes.to_vec());
        Ok(())
    }

    async fn recv(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if let Some(d) = self.incoming.pop_front() {
            let n = d.len().min(buf.len());
            buf[..n].copy_from_slice(&d[..n]);
            return Ok(n);
        }
        match &self.done {
            // Without a loop to stop: the end of the script.
            None => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "script done")),
            Some(done) => {
                if self.drained {
                    done.cancel();
                }
                self.drained = true;
                std::future::pending().await
            }
        }
    }

    fn framing(&self) -> Framing {
        self.framing
    }
}

/// Bytes cut into a stream's receives of the given sizes (cycled).
pub fn chunks(bytes: &[u8], sizes: &[usize]) -> VecDeque<Vec<u8>> {
    let mut out = VecDeque::new();
    let mut at = 0;
    let mut i = 0;
    while at < bytes.len() {
        let n = sizes.get(i % sizes.len().max(1)).copied().unwrap_or(64).max(1);
        out.push_back(bytes[at..(at + n).min(bytes.len())].to_vec());
        at += n;
        i += 1;
    }
    out
}

/// A current-thread runtime for one case.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}
