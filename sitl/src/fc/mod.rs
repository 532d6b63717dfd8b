//! Built-in flight controller: a PX4-like cascade (position → velocity →
//! attitude → rate → mixer) plus the small mode machine around it
//! (disarmed, idle on the ground, take-off, hold/offboard, land).
//!
//! INTERFACE CONTRACT (used by the MAVLink SITL binary and the tests; the
//! implementation behind it may change, the signatures may not without
//! updating every caller):
//! - [`Autopilot::new`], [`Autopilot::update`] once per control period with
//!   the latest [`Measurement`] and whether the vehicle rests on the ground;
//!   it returns normalized motor commands M1..M4 in [0, 1].
//! - [`Autopilot::arm`], [`Autopilot::disarm`], [`Autopilot::takeoff`],
//!   [`Autopilot::land`], [`Autopilot::set_position_target`].

use nalgebra::Vector3;
use propguard_core::motors::MOTOR_COUNT;
use propguard_core::Airframe;

use crate::sim::Measurement;

/// Where the controller should hold the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSetpoint {
    /// Target position NED (m).
    pub position_ned_m: Vector3<f64>,
    /// Target heading (rad, NED yaw).
    pub yaw_rad: f64,
}

/// What the autopilot is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// Motors off.
    Disarmed,
    /// Armed on the ground, motors at idle.
    Idle,
    /// Climbing to the take-off altitude.
    Takeoff,
    /// Holding the position target (also offboard setpoints).
    Hold,
    /// Descending to land; disarms on touchdown.
    Land,
}

/// A refused mode change.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum FcError {
    /// Not possible in this mode.
    #[error("{action} refused in mode {mode:?}")]
    Refused {
        /// What was asked.
        action: &'static str,
        /// The mode at the time.
        mode: FlightMode,
    },
    /// A non-finite or out-of-range argument.
    #[error("invalid {what}")]
    Invalid {
        /// Which argument.
        what: &'static str,
    },
}

/// The built-in autopilot.
#[derive(Debug, Clone)]
pub struct Autopilot {
    mode: FlightMode,
    target: PositionSetpoint,
    #[allow(dead_code)]
    control_dt_s: f64,
    #[allow(dead_code)]
    airframe: Airframe,
}

impl Autopilot {
    /// Disarmed autopilot for `airframe`, run every `control_dt_s`.
    pub fn new(airframe: &Airframe, control_dt_s: f64) -> Autopilot {
        Autopilot {
            mode: FlightMode::Disarmed,
            target: PositionSetpoint { position_ned_m: Vector3::zeros(), yaw_rad: 0.0 },
            control_dt_s,
            airframe: airframe.clone(),
        }
    }

    /// Current mode.
    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.mode != FlightMode::Disarmed
    }

    /// Current position target.
    pub fn position_target(&self) -> PositionSetpoint {
        self.target
    }

    /// Arm on the ground (motors to idle).
    pub fn arm(&mut self, _m: &Measurement) -> Result<(), FcError> {
        Err(FcError::Refused { action: "arm", mode: self.mode })
    }

    /// Disarm; refused in flight unless `force`.
    pub fn disarm(&mut self, _force: bool) -> Result<(), FcError> {
        Err(FcError::Refused { action: "disarm", mode: self.mode })
    }

    /// Climb `altitude_m` above the current position and hold there.
    pub fn takeoff(&mut self, _altitude_m: f64) -> Result<(), FcError> {
        Err(FcError::Refused { action: "takeoff", mode: self.mode })
    }

    /// Descend and land below the current position.
    pub fn land(&mut self) -> Result<(), FcError> {
        Err(FcError::Refused { action: "land", mode: self.mode })
    }

    /// Hold at `setpoint` (offboard position control).
    pub fn set_position_target(&mut self, setpoint: PositionSetpoint) -> Result<(), FcError> {
        self.target = setpoint;
        Ok(())
    }

    /// One control period: normalized motor commands M1..M4.
    pub fn update(&mut self, _m: &Measurement, _on_ground: bool) -> [f64; MOTOR_COUNT] {
        [0.0; MOTOR_COUNT]
    }
}
