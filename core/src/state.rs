//! State assembler: fuses the autopilot's telemetry into one vehicle state
//! on vehicle time, and says when that state is stale.
//!
//! Promises: a [`VehicleState`] is produced only when attitude, body rates and
//! position/velocity are all within `stale_after` of the tick's vehicle
//! time; a position sample older (or newer) than the attitude is carried
//! forward (or back) with its velocity, resampling a slower or jittery
//! stream onto the 100 Hz attitude tick. Newer happens: the daemon ticks an
//! attitude when the next one arrives, and PX4 streams position between
//! the two; refusing those samples made 5–98 % of the ticks stale on PX4
//! SIH, and one failure was named 676 ms late; non-finite samples, and samples stamped later than
//! [`MAX_TIME_US`], are dropped at the door.

use crate::detect::VehicleTime;
use crate::motors::MOTOR_COUNT;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// The latest vehicle time a sample may carry (µs, ≈ 146 000 years): the
/// core computes with signed 64-bit microseconds, and a later stamp
/// (ACTUATOR_OUTPUT_STATUS and ODOMETRY carry any u64) would overflow its
/// sums and differences; this leaves them headroom.
pub const MAX_TIME_US: u64 = 1 << 62;

/// One decoded telemetry sample, link-independent (the link edge builds these).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Telemetry {
    /// ATTITUDE_QUATERNION: body → NED (w, x, y, z) and FRD body rates.
    Attitude {
        /// Vehicle time.
        t: VehicleTime,
        /// Quaternion w, x, y, z.
        q_wxyz: [f64; 4],
        /// Body rates (rad/s).
        rate_body_rad_s: [f64; 3],
    },
    /// LOCAL_POSITION_NED (or ODOMETRY's pose with velocity rotated to NED).
    Position {
        /// Vehicle time.
        t: VehicleTime,
        /// NED position (m).
        position_ned_m: [f64; 3],
        /// NED velocity (m/s).
        velocity_ned_m_s: [f64; 3],
    },
    /// The autopilot's motor outputs M1..M4 (ACTUATOR_OUTPUT_STATUS,
    /// SERVO_OUTPUT_RAW), as thrust fractions (`crate::autopilot` converts).
    MotorOutputs {
        /// Vehicle time.
        t: VehicleTime,
        /// Outputs in [0, 1].
        command: [f64; MOTOR_COUNT],
        /// Motors the autopilot reports stopped (an output below its PWM minimum).
        stopped: [bool; MOTOR_COUNT],
    },
    /// The autopilot's position target (POSITION_TARGET_LOCAL_NED).
    PositionTarget {
        /// NED target (m).
        position_ned_m: [f64; 3],
    },
    /// HEARTBEAT / EXTENDED_SYS_STATE: armed and in the air.
    Status {
        /// Armed.
        armed: Option<bool>,
        /// In the air (landed state), if reported.
        in_air: Option<bool>,
    },
}

impl Telemetry {
    /// The vehicle time it carries, if any.
    pub fn time(&self) -> Option<VehicleTime> {
        match self {
            Telemetry::Attitude { t, .. }
            | Telemetry::Position { t, .. }
            | Telemetry::MotorOutputs { t, .. } => Some(*t),
            Telemetry::PositionTarget { .. } | Telemetry::Status { .. } => None,
        }
    }

    /// Whether every number in it is finite.
    pub fn is_finite(&self) -> bool {
        match self {
            Telemetry::Attitude {
                q_wxyz,
                rate_body_rad_s,
                ..
            } => q_wxyz.iter().chain(rate_body_rad_s).all(|v| v.is_finite()),
            Telemetry::Position {
                position_ned_m,
                velocity_ned_m_s,
                ..
            } => position_ned_m
                .iter()
                .chain(velocity_ned_m_s)
                .all(|v| v.is_finite()),
            Telemetry::MotorOutputs { command, .. } => command.iter().all(|v| v.is_finite()),
            Telemetry::PositionTarget { position_ned_m } => position_ned_m.iter().all(|v| v.is_finite()),
            Telemetry::Status { .. } => true,
        }
    }
}

/// The assembled state at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Tick time (the attitude sample's).
    pub t: VehicleTime,
    /// Body → NED rotation.
    pub r_body_to_world: Matrix3<f64>,
    /// Quaternion w, x, y, z.
    pub q_wxyz: [f64; 4],
    /// Body rates (rad/s).
    pub rate_body_rad_s: Vector3<f64>,
    /// Position (NED, m), resampled to `t`.
    pub position_ned_m: Vector3<f64>,
    /// Velocity (NED, m/s).
    pub velocity_ned_m_s: Vector3<f64>,
}

/// Why no state is available.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Staleness {
    /// No attitude yet, or older than the limit.
    Attitude,
    /// No position yet, or older than the limit.
    Position,
}

/// The assembler.
#[derive(Debug, Clone)]
pub struct StateAssembler {
    stale_after_us: u64,
    attitude: Option<(VehicleTime, [f64; 4], [f64; 3])>,
    position: Option<(VehicleTime, [f64; 3], [f64; 3])>,
    /// Newest motor outputs not yet handed to a detector.
    pub pending_command: Option<(VehicleTime, [f64; MOTOR_COUNT])>,
    /// Per motor: consecutive motor-output reports that said it is stopped …
    pub stopped_reports: [u32; MOTOR_COUNT],
    /// … since the report at this time.
    pub stopped_since: [Option<VehicleTime>; MOTOR_COUNT],
    /// Newest attitude not yet handed to a detector (a new gyro sample).
    pub pending_gyro: Option<(VehicleTime, [f64; 3])>,
    /// The autopilot's latest position target.
    pub position_target: Option<Vector3<f64>>,
    /// Armed, as last reported (None: never reported).
    pub armed: Option<bool>,
    /// In the air, as last reported (None: never reported).
    pub in_air: Option<bool>,
    /// Samples dropped for NaN/inf.
    pub rejected_non_finite: u64,
    /// Samples dropped for a time later than [`MAX_TIME_US`].
    pub rejected_bad_time: u64,
}

impl StateAssembler {
    /// An assembler whose state goes stale after `stale_after_ms` of vehicle time.
    pub fn new(stale_after_ms: u64) -> StateAssembler {
        StateAssembler {
            stale_after_us: stale_after_ms * 1000,
            attitude: None,
            position: None,
            pending_command: None,
            stopped_reports: [0; MOTOR_COUNT],
            stopped_since: [None; MOTOR_COUNT],
            pending_gyro: None,
            position_target: None,
            armed: None,
            in_air: None,
            rejected_non_finite: 0,
            rejected_bad_time: 0,
        }
    }

    /// Take one sample. Returns the new attitude time when the sample is a
    /// new attitude (the tick clock), else `None`.
    pub fn push(&mut self, sample: &Telemetry) -> Option<VehicleTime> {
        if !sample.is_finite() {
            self.rejected_non_finite += 1;
            return None;
        }
        if sample.time().is_some_and(|t| t.as_us() > MAX_TIME_US) {
            self.rejected_bad_time += 1;
            return None;
        }
        match *sample {
            Telemetry::Attitude {
                t,
                q_wxyz,
                rate_body_rad_s,
            } => {
                if self.attitude.is_some_and(|(old, _, _)| t <= old) {
                    return None;
                }
                self.attitude = Some((t, q_wxyz, rate_body_rad_s));
                self.pending_gyro = Some((t, rate_body_rad_s));
                return Some(t);
            }
            Telemetry::Position {
                t,
                position_ned_m,
                velocity_ned_m_s,
            } => {
                if self.position.is_none_or(|(old, _, _)| t >= old) {
                    self.position = Some((t, position_ned_m, velocity_ned_m_s));
                }
            }
            Telemetry::MotorOutputs { t, command, stopped } => {
                for i in 0..MOTOR_COUNT {
                    if !stopped[i] {
                        self.stopped_reports[i] = 0;
                        self.stopped_since[i] = None;
                    } else if self.stopped_since[i].is_none_or(|since| t > since) {
                        self.stopped_reports[i] = self.stopped_reports[i].saturating_add(1);
                        self.stopped_since[i].get_or_insert(t);
                    }
                }
                self.pending_command = Some((t, command));
            }
            Telemetry::PositionTarget { position_ned_m } => {
                self.position_target = Some(Vector3::from(position_ned_m));
            }
            Telemetry::Status { armed, in_air } => {
                if armed.is_some() {
                    self.armed = armed;
                }
                if in_air.is_some() {
                    self.in_air = in_air;
                }
            }
        }
        None
    }

    /// The state at vehicle time `now`, or why there is none.
    pub fn state(&self, now: VehicleTime) -> Result<VehicleState, Staleness> {
        let fresh = |t: VehicleTime| now.as_us().abs_diff(t.as_us()) <= self.stale_after_us;
        let (ta, q, w) = self.attitude.filter(|a| fresh(a.0)).ok_or(Staleness::Attitude)?;
        let (tp, p, v) = self.position.filter(|p| fresh(p.0)).ok_or(Staleness::Position)?;
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        let v = Vector3::from(v);
        // Signed: a position stamped after the tick is carried back.
        let dt = now.secs_since(tp);
        Ok(VehicleState {
            t: ta.max(now),
            r_body_to_world: *q.to_rotation_matrix().matrix(),
            q_wxyz: [q.w, q.i, q.j, q.k],
            rate_body_rad_s: Vector3::from(w),
            position_ned_m: Vector3::from(p) + v * dt,
            velocity_ned_m_s: v,
        })
    }

    /// Whether the vehicle is in the air: armed, reported in the air (when
    /// the autopilot reports it), and above `min_height_m`.
    pub fn airborne(&self, state: &VehicleState, min_height_m: f64) -> bool {
        self.armed == Some(true) && self.in_air.unwrap_or(true) && -state.position_ned_m.z > min_height_m
    }

    /// Whether the vehicle may be in the air: above `min_height_m` and not
    /// reported disarmed or landed (a daemon just started has heard neither).
    pub fn not_known_landed(&self, state: &VehicleState, min_height_m: f64) -> bool {
        self.armed != Some(false) && self.in_air != Some(false) && -state.position_ned_m.z > min_height_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn att(ms: u64) -> Telemetry {
        Telemetry::Attitude {
            t: VehicleTime::from_ms(ms),
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
            rate_body_rad_s: [0.0; 3],
        }
    }

    fn pos(ms: u64, z: f64, vz: f64) -> Telemetry {
        Telemetry::Position {
            t: VehicleTime::from_ms(ms),
            position_ned_m: [0.0, 0.0, z],
            velocity_ned_m_s: [0.0, 0.0, vz],
        }
    }

    #[test]
    fn state_needs_fresh_attitude_and_position() {
        let mut a = StateAssembler::new(50);
        assert_eq!(a.push(&att(1000)), Some(VehicleTime::from_ms(1000)));
        assert_eq!(a.state(VehicleTime::from_ms(1000)), Err(Staleness::Position));
        a.push(&pos(990, -5.0, -1.0));
        let s = a.state(VehicleTime::from_ms(1000)).unwrap();
        // Carried forward 10 ms at −1 m/s.
        assert!((s.position_ned_m.z + 5.01).abs() < 1e-9);
        assert_eq!(a.state(VehicleTime::from_ms(1100)), Err(Staleness::Attitude));
        a.push(&att(1100));
        assert_eq!(a.state(VehicleTime::from_ms(1100)), Err(Staleness::Position));
    }

    #[test]
    fn a_position_stamped_after_the_tick_is_carried_back_not_stale() {
        let mut a = StateAssembler::new(50);
        a.push(&att(1000));
        a.push(&pos(1004, -5.0, -1.0));
        let s = a.state(VehicleTime::from_ms(1000)).unwrap();
        // Carried back 4 ms at −1 m/s.
        assert!(
            (s.position_ned_m.z + 4.996).abs() < 1e-9,
            "{}",
            s.position_ned_m.z
        );
        a.push(&pos(1060, -5.0, -1.0));
        assert_eq!(a.state(VehicleTime::from_ms(1000)), Err(Staleness::Position));
    }

    #[test]
    fn non_finite_and_old_samples_are_dropped() {
        let mut a = StateAssembler::new(50);
        a.push(&att(1000));
        assert_eq!(a.push(&att(990)), None, "older attitude ignored");
        let bad = Telemetry::Attitude {
            t: VehicleTime::from_ms(1010),
            q_wxyz: [f64::NAN, 0.0, 0.0, 0.0],
            rate_body_rad_s: [0.0; 3],
        };
        assert_eq!(a.push(&bad), None);
        assert_eq!(a.rejected_non_finite, 1);
    }
}
