//! Telemetry streams: which messages go out how often, on vehicle time.
//!
//! Default rates follow PX4's `onboard` MAVLink profile (mavlink_main.cpp,
//! MAVLINK_MODE_ONBOARD): HEARTBEAT 1 Hz, SYS_STATUS 5, EXTENDED_SYS_STATE 5,
//! ATTITUDE 100, ATTITUDE_QUATERNION 50, LOCAL_POSITION_NED 30, ODOMETRY 30,
//! SERVO_OUTPUT_RAW 10, POSITION_TARGET_LOCAL_NED 10 Hz. PX4 does not stream
//! ACTUATOR_OUTPUT_STATUS by default; here it runs at 10 Hz like
//! SERVO_OUTPUT_RAW.
//!
//! Promises:
//! - MAV_CMD_SET_MESSAGE_INTERVAL changes any stream: interval in µs, −1
//!   disables, 0 restores the default;
//! - streams are scheduled on vehicle time in whole microseconds (no drift),
//!   at most once per control step: the fastest rate is the control rate
//!   (100 Hz), and a faster request is served at 100 Hz;
//! - a stream at the control rate is emitted on every control step, so its
//!   `time_boot_ms` / `time_usec` advance by exactly 10 ms.

use mavlink::dialects::ardupilotmega as dialect;
use mavlink::MessageData;

/// A message the SITL can stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// HEARTBEAT.
    Heartbeat,
    /// SYS_STATUS.
    SysStatus,
    /// EXTENDED_SYS_STATE (landed state).
    ExtendedSysState,
    /// ATTITUDE (Euler angles).
    Attitude,
    /// ATTITUDE_QUATERNION (with body rates).
    AttitudeQuaternion,
    /// LOCAL_POSITION_NED.
    LocalPositionNed,
    /// ODOMETRY.
    Odometry,
    /// ACTUATOR_OUTPUT_STATUS (normalized motor commands).
    ActuatorOutputStatus,
    /// SERVO_OUTPUT_RAW (PWM 1000–2000).
    ServoOutputRaw,
    /// POSITION_TARGET_LOCAL_NED (the autopilot's position target).
    PositionTargetLocalNed,
}

impl Stream {
    /// Every stream.
    pub const ALL: [Stream; 10] = [
        Stream::Heartbeat,
        Stream::SysStatus,
        Stream::ExtendedSysState,
        Stream::Attitude,
        Stream::AttitudeQuaternion,
        Stream::LocalPositionNed,
        Stream::Odometry,
        Stream::ActuatorOutputStatus,
        Stream::ServoOutputRaw,
        Stream::PositionTargetLocalNed,
    ];

    /// Its MAVLink message id.
    pub fn message_id(self) -> u32 {
        match self {
            Stream::Heartbeat => dialect::HEARTBEAT_DATA::ID,
            Stream::SysStatus => dialect::SYS_STATUS_DATA::ID,
            Stream::ExtendedSysState => dialect::EXTENDED_SYS_STATE_DATA::ID,
            Stream::Attitude => dialect::ATTITUDE_DATA::ID,
            Stream::AttitudeQuaternion => dialect::ATTITUDE_QUATERNION_DATA::ID,
            Stream::LocalPositionNed => dialect::LOCAL_POSITION_NED_DATA::ID,
            Stream::Odometry => dialect::ODOMETRY_DATA::ID,
            Stream::ActuatorOutputStatus => dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID,
            Stream::ServoOutputRaw => dialect::SERVO_OUTPUT_RAW_DATA::ID,
            Stream::PositionTargetLocalNed => dialect::POSITION_TARGET_LOCAL_NED_DATA::ID,
        }
    }

    /// The stream of message id `id`.
    pub fn from_message_id(id: u32) -> Option<Stream> {
        Stream::ALL.into_iter().find(|s| s.message_id() == id)
    }

    /// Default rate (Hz).
    pub fn default_hz(self) -> f64 {
        match self {
            Stream::Heartbeat => 1.0,
            Stream::SysStatus | Stream::ExtendedSysState => 5.0,
            Stream::Attitude => 100.0,
            Stream::AttitudeQuaternion => 50.0,
            Stream::LocalPositionNed | Stream::Odometry => 30.0,
            Stream::ActuatorOutputStatus | Stream::ServoOutputRaw | Stream::PositionTargetLocalNed => 10.0,
        }
    }

    fn default_interval_us(self) -> u64 {
        (1e6 / self.default_hz()).round() as u64
    }

    fn index(self) -> usize {
        Stream::ALL.iter().position(|&s| s == self).unwrap_or(0)
    }
}

/// A bad SET_MESSAGE_INTERVAL.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum IntervalError {
    /// Not a message this SITL streams.
    #[error("message {0} is not streamed by this SITL")]
    Unsupported(u32),
    /// Not −1, 0 or a positive whole number of µs.
    #[error("invalid interval")]
    Invalid,
}

#[derive(Debug, Clone, Copy)]
struct Schedule {
    /// `None` = disabled.
    interval_us: Option<u64>,
    next_due_us: u64,
}

/// The rate and next due time of every stream.
#[derive(Debug, Clone)]
pub struct StreamTable {
    schedules: [Schedule; Stream::ALL.len()],
}

impl Default for StreamTable {
    fn default() -> Self {
        StreamTable::new()
    }
}

impl StreamTable {
    /// Every stream at its default rate, all due at time 0.
    pub fn new() -> StreamTable {
        StreamTable {
            schedules: Stream::ALL.map(|s| Schedule {
                interval_us: Some(s.default_interval_us()),
                next_due_us: 0,
            }),
        }
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL: `interval_us` −1 disables, 0 restores the
    /// default, > 0 sets it. The new rate starts at `now_us`.
    pub fn set_interval(
        &mut self,
        message_id: f32,
        interval_us: f32,
        now_us: u64,
    ) -> Result<(), IntervalError> {
        if !(message_id.is_finite() && message_id >= 0.0 && message_id.fract() == 0.0) {
            return Err(IntervalError::Invalid);
        }
        let stream = Stream::from_message_id(message_id as u32)
            .ok_or(IntervalError::Unsupported(message_id as u32))?;
        let interval = if interval_us == -1.0 {
            None
        } else if interval_us == 0.0 {
            Some(stream.default_interval_us())
        } else if interval_us.is_finite() && interval_us >= 1.0 {
            // At least once an hour: longer intervals are kept at an hour.
            Some((interval_us.round() as u64).min(3_600_000_000))
        } else {
            return Err(IntervalError::Invalid);
        };
        let s = &mut self.schedules[stream.index()];
        s.interval_us = interval;
        s.next_due_us = now_us;
        Ok(())
    }

    /// The interval of `stream` in µs, −1 when disabled (MESSAGE_INTERVAL's convention).
    pub fn interval_us(&self, stream: Stream) -> i32 {
        match self.schedules[stream.index()].interval_us {
            Some(i) => i32::try_from(i).unwrap_or(i32::MAX),
            None => -1,
        }
    }

    /// The streams due at `now_us`, each advanced past `now_us` (at most one
    /// emission per call, so the fastest rate is the call rate).
    pub fn due(&mut self, now_us: u64) -> impl Iterator<Item = Stream> + '_ {
        Stream::ALL
            .into_iter()
            .zip(self.schedules.iter_mut())
            .filter_map(move |(stream, s)| {
                let interval = s.interval_us?;
                if now_us < s.next_due_us {
                    return None;
                }
                s.next_due_us = s.next_due_us.saturating_add(interval);
                if s.next_due_us <= now_us {
                    // Faster than the call rate (or a long gap): next call.
                    s.next_due_us = now_us + 1;
                }
                Some(stream)
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(table: &mut StreamTable, stream: Stream, seconds: u64) -> usize {
        (0..seconds * 100)
            .filter(|k| table.due(k * 10_000).any(|s| s == stream))
            .count()
    }

    #[test]
    fn default_rates_and_interval_changes() {
        let mut t = StreamTable::new();
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 10), 500);
        assert_eq!(count(&mut StreamTable::new(), Stream::LocalPositionNed, 10), 300);
        assert_eq!(count(&mut StreamTable::new(), Stream::Heartbeat, 10), 10);
        let aq = Stream::AttitudeQuaternion.message_id() as f32;
        t.set_interval(aq, 10_000.0, 0).unwrap();
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 10), 1000);
        t.set_interval(aq, 1_000.0, 0).unwrap(); // 1 kHz asked: served at the call rate
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 10), 1000);
        t.set_interval(aq, -1.0, 0).unwrap();
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 10), 0);
        assert_eq!(t.interval_us(Stream::AttitudeQuaternion), -1);
        t.set_interval(aq, 0.0, 0).unwrap();
        assert_eq!(t.interval_us(Stream::AttitudeQuaternion), 20_000);
        assert_eq!(
            t.set_interval(7777.0, 10_000.0, 0),
            Err(IntervalError::Unsupported(7777))
        );
        assert_eq!(t.set_interval(aq, f32::NAN, 0), Err(IntervalError::Invalid));
        assert_eq!(t.set_interval(aq, -5.0, 0), Err(IntervalError::Invalid));
        assert_eq!(t.set_interval(f32::NAN, 1.0, 0), Err(IntervalError::Invalid));
    }
}
