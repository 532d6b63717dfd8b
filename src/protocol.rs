//! The MAVLink messages the daemon reads and writes, and what they mean:
//! the autopilot's messages as [`Telemetry`] samples, and the daemon's own
//! HEARTBEAT, stream-rate requests and STATUSTEXT. (The motor-output
//! messages, whose units depend on the autopilot, are `crate::autopilot`'s.)

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use propguard_core::detect::VehicleTime;
use propguard_core::state::Telemetry;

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
