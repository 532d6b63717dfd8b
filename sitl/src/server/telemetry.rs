//! Message builders: the vehicle's state as PX4 would put it on the wire.
//!
//! Pure functions from a [`Snapshot`] (vehicle time, the autopilot's
//! measurement, the motor command in force, modes) to MAVLink messages.
//! Conventions, the same as PX4's:
//! - `time_boot_ms` / `time_usec` are vehicle time since the SITL started;
//! - frames: LOCAL_NED positions and velocities, body FRD rates, quaternions
//!   body → NED in MAVLink's (w, x, y, z) order;
//! - ODOMETRY: `frame_id` MAV_FRAME_LOCAL_NED, `child_frame_id`
//!   MAV_FRAME_BODY_FRD, so — as PX4 sends it and as the message definition
//!   says — its *velocity is in the body frame* (NED velocity is in
//!   LOCAL_POSITION_NED);
//! - HEARTBEAT custom mode uses PX4's encoding `main << 16 | sub << 24`:
//!   AUTO.LOITER on the ground and in hold, AUTO.TAKEOFF, AUTO.LAND, and
//!   OFFBOARD once an offboard setpoint was accepted;
//! - ACTUATOR_OUTPUT_STATUS carries the normalized command each motor is
//!   given from this instant on (the override's when one is active), stamped
//!   with the same time as the attitude it was computed from;
//!   SERVO_OUTPUT_RAW the same as PWM, 1000 + 1000 × command µs.

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use propguard_core::motors::MOTOR_COUNT;

use crate::fc::{FlightMode, PositionSetpoint};
use crate::sim::Measurement;

/// PX4 main modes (px4_custom_mode.h).
pub mod px4_mode {
    /// PX4_CUSTOM_MAIN_MODE_POSCTL.
    pub const MAIN_POSCTL: u8 = 3;
    /// PX4_CUSTOM_MAIN_MODE_AUTO.
    pub const MAIN_AUTO: u8 = 4;
    /// PX4_CUSTOM_MAIN_MODE_OFFBOARD.
    pub const MAIN_OFFBOARD: u8 = 6;
    /// PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF.
    pub const SUB_TAKEOFF: u8 = 2;
    /// PX4_CUSTOM_SUB_MODE_AUTO_LOITER.
    pub const SUB_LOITER: u8 = 3;
    /// PX4_CUSTOM_SUB_MODE_AUTO_LAND.
    pub const SUB_LAND: u8 = 6;

    /// HEARTBEAT.custom_mode of a main and sub mode.
    pub const fn encode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }
}

/// Everything the builders need about one instant.
#[derive(Debug, Clone, Copy)]
pub struct Snapshot {
    /// Vehicle time (µs).
    pub t_us: u64,
    /// What the autopilot measures (noisy when noise is on).
    pub measurement: Measurement,
    /// Normalized command per motor in force from now on.
    pub command: [f64; MOTOR_COUNT],
    /// Autopilot mode.
    pub mode: FlightMode,
    /// An offboard setpoint was accepted (and no mode command since).
    pub offboard: bool,
    /// Touching the ground (landed or crashed).
    pub on_ground: bool,
    /// Crashed.
    pub crashed: bool,
    /// The autopilot's position target.
    pub target: PositionSetpoint,
    /// Errors counted on the link (SYS_STATUS.errors_comm).
    pub comm_errors: u16,
}

impl Snapshot {
    /// `time_boot_ms`.
    pub fn time_boot_ms(&self) -> u32 {
        (self.t_us / 1000) as u32
    }

    fn armed(&self) -> bool {
        self.mode != FlightMode::Disarmed
    }

    /// PX4 custom mode of this instant.
    pub fn custom_mode(&self) -> u32 {
        use px4_mode::*;
        match self.mode {
            FlightMode::Takeoff => encode(MAIN_AUTO, SUB_TAKEOFF),
            FlightMode::Land => encode(MAIN_AUTO, SUB_LAND),
            FlightMode::Hold if self.offboard => encode(MAIN_OFFBOARD, 0),
            _ => encode(MAIN_AUTO, SUB_LOITER),
        }
    }

    /// MAV_LANDED_STATE of this instant.
    pub fn landed_state(&self) -> dialect::MavLandedState {
        use dialect::MavLandedState::*;
        if self.crashed || (self.on_ground && self.mode != FlightMode::Takeoff) {
            return MAV_LANDED_STATE_ON_GROUND;
        }
        match self.mode {
            FlightMode::Takeoff => MAV_LANDED_STATE_TAKEOFF,
            FlightMode::Land => MAV_LANDED_STATE_LANDING,
            _ => MAV_LANDED_STATE_IN_AIR,
        }
    }
}

/// HEARTBEAT.
pub fn heartbeat(s: &Snapshot) -> MavMessage {
    use dialect::MavModeFlag as F;
    let mut base = F::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | F::MAV_MODE_FLAG_STABILIZE_ENABLED
        | F::MAV_MODE_FLAG_GUIDED_ENABLED
        | F::MAV_MODE_FLAG_AUTO_ENABLED;
    if s.armed() {
        base |= F::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    let system_status = if s.crashed {
        dialect::MavState::MAV_STATE_EMERGENCY
    } else if s.armed() {
        dialect::MavState::MAV_STATE_ACTIVE
    } else {
        dialect::MavState::MAV_STATE_STANDBY
    };
    MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
        custom_mode: s.custom_mode(),
        mavtype: dialect::MavType::MAV_TYPE_QUADROTOR,
        autopilot: dialect::MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: base,
        system_status,
        mavlink_version: 3,
    })
}

/// SYS_STATUS: the sensors and controllers a PX4 multicopter reports, all healthy
/// (a propeller loss is not something PX4 detects), and a full battery.
pub fn sys_status(s: &Snapshot) -> MavMessage {
    use dialect::MavSysStatusSensor as S;
    let sensors = S::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | S::MAV_SYS_STATUS_SENSOR_3D_MAG
        | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | S::MAV_SYS_STATUS_SENSOR_GPS
        | S::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | S::MAV_SYS_STATUS_SENSOR_YAW_POSITION
        | S::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | S::MAV_SYS_STATUS_AHRS
        | S::MAV_SYS_STATUS_PREARM_CHECK;
    MavMessage::SYS_STATUS(dialect::SYS_STATUS_DATA {
        onboard_control_sensors_present: sensors,
        onboard_control_sensors_enabled: sensors,
        // No geofence exists, so none is breached (MAVProxy reads a missing health bit as a breach).
        onboard_control_sensors_health: sensors | S::MAV_SYS_STATUS_GEOFENCE,
        load: 0,
        voltage_battery: 16_200,
        current_battery: -1,
        drop_rate_comm: 0,
        errors_comm: s.comm_errors,
        battery_remaining: 100,
        ..Default::default()
    })
}

/// EXTENDED_SYS_STATE.
pub fn extended_sys_state(s: &Snapshot) -> MavMessage {
    MavMessage::EXTENDED_SYS_STATE(dialect::EXTENDED_SYS_STATE_DATA {
        vtol_state: dialect::MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        landed_state: s.landed_state(),
    })
}

/// ATTITUDE (roll, pitch, yaw of the ZYX convention).
pub fn attitude(s: &Snapshot) -> MavMessage {
    let m = &s.measurement;
    let (roll, pitch, yaw) = m.attitude.euler_angles();
    let w = m.rate_body_rad_s;
    MavMessage::ATTITUDE(dialect::ATTITUDE_DATA {
        time_boot_ms: s.time_boot_ms(),
        roll: roll as f32,
        pitch: pitch as f32,
        yaw: yaw as f32,
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
    })
}

fn quaternion_wxyz(m: &Measurement) -> [f32; 4] {
    let q = m.attitude.quaternion();
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

/// ATTITUDE_QUATERNION with body rates.
pub fn attitude_quaternion(s: &Snapshot) -> MavMessage {
    let m = &s.measurement;
    let [q1, q2, q3, q4] = quaternion_wxyz(m);
    let w = m.rate_body_rad_s;
    MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
        time_boot_ms: s.time_boot_ms(),
        q1,
        q2,
        q3,
        q4,
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
        repr_offset_q: [0.0; 4],
    })
}

/// LOCAL_POSITION_NED.
pub fn local_position_ned(s: &Snapshot) -> MavMessage {
    let p = s.measurement.position_ned_m;
    let v = s.measurement.velocity_ned_m_s;
    MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
        time_boot_ms: s.time_boot_ms(),
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        vx: v.x as f32,
        vy: v.y as f32,
        vz: v.z as f32,
    })
}

/// ODOMETRY: pose in LOCAL_NED, velocity and rates in BODY_FRD.
pub fn odometry(s: &Snapshot) -> MavMessage {
    let m = &s.measurement;
    let p = m.position_ned_m;
    let v_body = m.attitude.inverse_transform_vector(&m.velocity_ned_m_s);
    let w = m.rate_body_rad_s;
    let mut pose_covariance = [0.0f32; 21];
    pose_covariance[0] = f32::NAN; // unknown, per the message definition
    let mut velocity_covariance = [0.0f32; 21];
    velocity_covariance[0] = f32::NAN;
    MavMessage::ODOMETRY(dialect::ODOMETRY_DATA {
        time_usec: s.t_us,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        q: quaternion_wxyz(m),
        vx: v_body.x as f32,
        vy: v_body.y as f32,
        vz: v_body.z as f32,
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
        pose_covariance,
        velocity_covariance,
        frame_id: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: dialect::MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: 0,
        estimator_type: dialect::MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT,
        quality: if s.crashed { -1 } else { 100 },
    })
}

/// ACTUATOR_OUTPUT_STATUS: normalized commands M1..M4.
pub fn actuator_output_status(s: &Snapshot) -> MavMessage {
    let mut actuator = [0.0f32; 32];
    for (a, c) in actuator.iter_mut().zip(s.command) {
        *a = c as f32;
    }
    MavMessage::ACTUATOR_OUTPUT_STATUS(dialect::ACTUATOR_OUTPUT_STATUS_DATA {
        time_usec: s.t_us,
        active: MOTOR_COUNT as u32,
        actuator,
    })
}

/// PWM of a normalized command (1000 µs = off, 2000 µs = full).
pub fn pwm_us(command: f64) -> u16 {
    (1000.0 + 1000.0 * crate::physics::sanitize_command(command)).round() as u16
}

/// SERVO_OUTPUT_RAW: the same commands as PWM.
pub fn servo_output_raw(s: &Snapshot) -> MavMessage {
    let p = s.command.map(pwm_us);
    MavMessage::SERVO_OUTPUT_RAW(dialect::SERVO_OUTPUT_RAW_DATA {
        time_usec: s.t_us as u32,
        servo1_raw: p[0],
        servo2_raw: p[1],
        servo3_raw: p[2],
        servo4_raw: p[3],
        port: 0,
        ..Default::default()
    })
}

/// POSITION_TARGET_LOCAL_NED: the position target (velocity, acceleration, yaw rate ignored).
pub fn position_target_local_ned(s: &Snapshot) -> MavMessage {
    use dialect::PositionTargetTypemask as T;
    let p = s.target.position_ned_m;
    MavMessage::POSITION_TARGET_LOCAL_NED(dialect::POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: s.time_boot_ms(),
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        yaw: s.target.yaw_rad as f32,
        type_mask: T::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    })
}

/// STATUSTEXT messages for `text`: one when it fits in 50 bytes (id 0),
/// else chunks sharing `id` (non-zero), the last one NUL-terminated.
pub fn statustext(severity: dialect::MavSeverity, text: &str, id: u16) -> Vec<MavMessage> {
    const N: usize = 50;
    let bytes = text.as_bytes();
    let chunk = |data: &[u8], id: u16, seq: u8| {
        let mut t = [0u8; N];
        t[..data.len()].copy_from_slice(data);
        MavMessage::STATUSTEXT(dialect::STATUSTEXT_DATA {
            severity,
            text: t.into(),
            id,
            chunk_seq: seq,
        })
    };
    if bytes.len() <= N {
        return vec![chunk(bytes, 0, 0)];
    }
    let id = id.max(1);
    let mut out = Vec::new();
    let mut start = 0;
    while start < bytes.len() && out.len() < 255 {
        // Split on a character boundary.
        let mut end = (start + N).min(bytes.len());
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        out.push(chunk(&bytes[start..end], id, out.len() as u8));
        start = end;
    }
    if bytes.len().is_multiple_of(N) && out.len() < 256 {
        out.push(chunk(&[], id, out.len() as u8));
    }
    out
}

/// All the builders by stream.
pub fn build(stream: super::streams::Stream, s: &Snapshot) -> MavMessage {
    use super::streams::Stream::*;
    match stream {
        Heartbeat => heartbeat(s),
        SysStatus => sys_status(s),
        ExtendedSysState => extended_sys_state(s),
        Attitude => attitude(s),
        AttitudeQuaternion => attitude_quaternion(s),
        LocalPositionNed => local_position_ned(s),
        Odometry => odometry(s),
        ActuatorOutputStatus => actuator_output_status(s),
        ServoOutputRaw => servo_output_raw(s),
        PositionTargetLocalNed => position_target_local_ned(s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statustext_chunks() {
        use dialect::MavSeverity::MAV_SEVERITY_INFO as I;
        assert_eq!(statustext(I, "short", 9).len(), 1);
        let long = "x".repeat(120);
        let parts = statustext(I, &long, 0);
        assert_eq!(parts.len(), 3);
        let exact = "y".repeat(100);
        assert_eq!(statustext(I, &exact, 3).len(), 3); // two full chunks + terminator
        if let MavMessage::STATUSTEXT(d) = &parts[2] {
            assert_eq!(d.id, 1);
            assert_eq!(d.chunk_seq, 2);
            assert_eq!(d.text.to_str().unwrap(), "x".repeat(20));
        } else {
            panic!("not a STATUSTEXT");
        }
        let utf = "é".repeat(40); // 80 bytes, split on a boundary
        assert_eq!(statustext(I, &utf, 1).len(), 2);
    }

    #[test]
    fn pwm_and_modes() {
        assert_eq!(pwm_us(0.0), 1000);
        assert_eq!(pwm_us(0.5), 1500);
        assert_eq!(pwm_us(2.0), 2000);
        assert_eq!(pwm_us(f64::NAN), 1000);
        assert_eq!(px4_mode::encode(4, 3), 0x0304_0000);
    }
}
