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
//!
//! The cascade, one module each:
//! [`position`] (position P → velocity PI → thrust vector) →
//! [`attitude`] (thrust vector + heading → attitude setpoint → rate setpoint) →
//! [`rate`] (rate PI → torque) → [`mixer`] (thrust + torque → motor commands).
//! Gains and limits are in [`gains`], derived from the airframe.
//!
//! The controller sees only the [`Measurement`] (never the true state), is
//! pure and deterministic (no clock: time advances by `control_dt_s` per
//! [`Autopilot::update`]), and assumes all four motors work: it is the
//! baseline without fault tolerance.
//!
//! Modes:
//! - `Disarmed`: commands 0. [`Autopilot::arm`] only on the ground → `Idle`.
//! - `Idle`: every motor at [`Gains::idle_command`]; the targets follow the
//!   vehicle. [`Autopilot::takeoff`] → `Takeoff`.
//! - `Takeoff`: climb at [`Gains::takeoff_speed_m_s`] to the altitude above
//!   the position at take-off time; within 0.15 m of it → `Hold`.
//! - `Hold`: hold the position target; [`Autopilot::set_position_target`]
//!   (offboard) moves it, also during `Takeoff` (which then ends).
//! - `Land`: hold the horizontal position where landing began and descend at
//!   [`Gains::land_speed_m_s`]; on the ground the collective is spooled down
//!   over 0.5 s, and after 1 s on the ground with low thrust → `Disarmed`.

pub mod attitude;
pub mod gains;
pub mod mixer;
pub mod position;
pub mod rate;
pub mod status;

use nalgebra::{UnitQuaternion, Vector3};
use propguard_core::motors::MOTOR_COUNT;
use propguard_core::Airframe;

use crate::sim::Measurement;
pub use attitude::AttitudeSetpoint;
pub use gains::Gains;
pub use mixer::{Mixer, MixerOutput};
use position::{PositionController, PositionDemand};
use rate::RateController;
pub use status::ControlStatus;

/// Continuous time on the ground (s) in `Land` before the autopilot disarms.
pub const LAND_DISARM_DELAY_S: f64 = 1.0;
/// Time (s) over which the collective is spooled down after touchdown.
const LAND_SPOOL_DOWN_S: f64 = 0.5;
/// Collective (fraction of hover) below which the thrust counts as low for the land detector.
const LAND_LOW_THRUST_FRACTION: f64 = 0.3;
/// Take-off ends within this vertical distance (m) of the take-off altitude.
const TAKEOFF_DONE_M: f64 = 0.15;
/// Faster than this (m/s) the vehicle cannot be standing on the ground: arming is refused.
const ARM_MAX_SPEED_M_S: f64 = 1.0;
/// More tilted than this (rad) the vehicle cannot be standing on its legs: arming is refused.
const ARM_MAX_TILT_RAD: f64 = std::f64::consts::FRAC_PI_6;
/// Control period used when `new` is given a non-positive or non-finite one (s).
const DEFAULT_CONTROL_DT_S: f64 = 0.01;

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
    control_dt_s: f64,
    airframe: Airframe,
    gains: Gains,
    mixer: Mixer,
    position: PositionController,
    rate: RateController,
    /// Heading setpoint, slewed towards `target.yaw_rad`.
    yaw_sp_rad: f64,
    /// The last finite measurement (for take-off and landing references).
    last_measurement: Option<Measurement>,
    /// `on_ground` of the last update; `None` before the first.
    on_ground: Option<bool>,
    /// Continuous time on the ground while landing (s).
    ground_s: f64,
    last_command: [f64; MOTOR_COUNT],
    status: ControlStatus,
}

impl Autopilot {
    /// Disarmed autopilot for `airframe`, run every `control_dt_s`
    /// (a non-positive or non-finite period is replaced by 0.01 s).
    pub fn new(airframe: &Airframe, control_dt_s: f64) -> Autopilot {
        Autopilot::with_gains(airframe, control_dt_s, Gains::for_airframe(airframe))
    }

    /// Like [`Autopilot::new`] with explicit gains.
    pub fn with_gains(airframe: &Airframe, control_dt_s: f64, gains: Gains) -> Autopilot {
        let control_dt_s = if control_dt_s.is_finite() && control_dt_s > 0.0 {
            control_dt_s
        } else {
            DEFAULT_CONTROL_DT_S
        };
        Autopilot {
            mode: FlightMode::Disarmed,
            target: PositionSetpoint {
                position_ned_m: Vector3::zeros(),
                yaw_rad: 0.0,
            },
            control_dt_s,
            airframe: airframe.clone(),
            mixer: Mixer::new(airframe),
            gains,
            position: PositionController::new(),
            rate: RateController::new(),
            yaw_sp_rad: 0.0,
            last_measurement: None,
            on_ground: None,
            ground_s: 0.0,
            last_command: [0.0; MOTOR_COUNT],
            status: ControlStatus::default(),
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

    /// The gains in use.
    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// The airframe the controller was built for.
    pub fn airframe(&self) -> &Airframe {
        &self.airframe
    }

    /// Control period (s).
    pub fn control_dt_s(&self) -> f64 {
        self.control_dt_s
    }

    /// The commands of the last update.
    pub fn last_command(&self) -> [f64; MOTOR_COUNT] {
        self.last_command
    }

    /// Setpoints of the last update in flight.
    pub fn status(&self) -> &ControlStatus {
        &self.status
    }

    /// Arm on the ground (motors to idle). Refused in flight modes, or when the
    /// last update said the vehicle was airborne, or when `m` shows it moving
    /// or tilted; arming while in `Idle` is a no-op.
    pub fn arm(&mut self, m: &Measurement) -> Result<(), FcError> {
        if !measurement_is_finite(m) {
            return Err(FcError::Invalid { what: "measurement" });
        }
        match self.mode {
            FlightMode::Idle => return Ok(()),
            FlightMode::Disarmed => {}
            _ => return Err(self.refused("arm")),
        }
        let tilt = propguard_core::frame::tilt_rad(m.attitude.to_rotation_matrix().matrix());
        if self.on_ground == Some(false)
            || m.velocity_ned_m_s.norm() > ARM_MAX_SPEED_M_S
            || tilt > ARM_MAX_TILT_RAD
        {
            return Err(self.refused("arm"));
        }
        self.last_measurement = Some(*m);
        self.hold_here(m);
        self.reset_controllers();
        self.mode = FlightMode::Idle;
        Ok(())
    }

    /// Disarm; refused in flight unless `force`. On the ground (as the last
    /// update said) or in `Idle` it is always allowed; disarmed it is a no-op.
    pub fn disarm(&mut self, force: bool) -> Result<(), FcError> {
        match self.mode {
            FlightMode::Disarmed | FlightMode::Idle => {}
            _ if force || self.on_ground == Some(true) => {}
            _ => return Err(self.refused("disarm")),
        }
        self.mode = FlightMode::Disarmed;
        self.reset_controllers();
        Ok(())
    }

    /// Climb `altitude_m` above the current position and hold there.
    /// Refused when disarmed; `altitude_m` must be finite and > 0.
    pub fn takeoff(&mut self, altitude_m: f64) -> Result<(), FcError> {
        if !(altitude_m.is_finite() && altitude_m > 0.0) {
            return Err(FcError::Invalid {
                what: "takeoff altitude",
            });
        }
        if self.mode == FlightMode::Disarmed {
            return Err(self.refused("takeoff"));
        }
        let Some(m) = self.last_measurement else {
            return Err(self.refused("takeoff"));
        };
        let here = m.position_ned_m;
        let yaw = if self.mode == FlightMode::Idle {
            yaw_of(&m.attitude)
        } else {
            self.yaw_sp_rad
        };
        self.yaw_sp_rad = yaw;
        self.target = PositionSetpoint {
            position_ned_m: Vector3::new(here.x, here.y, here.z - altitude_m),
            yaw_rad: yaw,
        };
        self.mode = FlightMode::Takeoff;
        Ok(())
    }

    /// Descend and land below the current position. Refused when disarmed.
    pub fn land(&mut self) -> Result<(), FcError> {
        if self.mode == FlightMode::Disarmed {
            return Err(self.refused("land"));
        }
        if let Some(m) = self.last_measurement {
            self.target.position_ned_m = m.position_ned_m;
        }
        self.target.yaw_rad = self.yaw_sp_rad;
        self.ground_s = 0.0;
        self.mode = FlightMode::Land;
        Ok(())
    }

    /// Hold at `setpoint` (offboard position control). Accepted in `Hold` and
    /// `Takeoff` (which then becomes `Hold`), refused otherwise; every number must be finite.
    pub fn set_position_target(&mut self, setpoint: PositionSetpoint) -> Result<(), FcError> {
        if setpoint.position_ned_m.iter().any(|v| !v.is_finite()) {
            return Err(FcError::Invalid {
                what: "position target",
            });
        }
        if !setpoint.yaw_rad.is_finite() {
            return Err(FcError::Invalid { what: "yaw target" });
        }
        match self.mode {
            FlightMode::Hold | FlightMode::Takeoff => {
                self.target = setpoint;
                self.mode = FlightMode::Hold;
                Ok(())
            }
            _ => Err(self.refused("set_position_target")),
        }
    }

    /// Take over a vehicle that is already flying and hold `setpoint`
    /// (evaluations that start in the air, as the paper's do).
    pub fn engage_in_flight(&mut self, setpoint: PositionSetpoint) -> Result<(), FcError> {
        if setpoint.position_ned_m.iter().any(|v| !v.is_finite()) || !setpoint.yaw_rad.is_finite() {
            return Err(FcError::Invalid {
                what: "position target",
            });
        }
        self.mode = FlightMode::Hold;
        self.target = setpoint;
        self.yaw_sp_rad = setpoint.yaw_rad;
        Ok(())
    }

    /// One control period: normalized motor commands M1..M4.
    ///
    /// `on_ground`: the vehicle rests on the ground (the land detector's input).
    /// A measurement with a NaN or infinity is ignored: the previous commands
    /// are repeated (0 when disarmed).
    pub fn update(&mut self, m: &Measurement, on_ground: bool) -> [f64; MOTOR_COUNT] {
        if !measurement_is_finite(m) {
            if self.mode == FlightMode::Disarmed {
                self.last_command = [0.0; MOTOR_COUNT];
            }
            return self.last_command;
        }
        self.last_measurement = Some(*m);
        self.on_ground = Some(on_ground);
        let command = match self.mode {
            FlightMode::Disarmed => {
                self.reset_controllers();
                self.hold_here(m);
                [0.0; MOTOR_COUNT]
            }
            FlightMode::Idle => {
                self.reset_controllers();
                self.hold_here(m);
                [self.gains.idle_command; MOTOR_COUNT]
            }
            FlightMode::Takeoff | FlightMode::Hold | FlightMode::Land => self.fly(m, on_ground),
        };
        self.last_command = command;
        command
    }

    /// The cascade, in the flying modes.
    fn fly(&mut self, m: &Measurement, on_ground: bool) -> [f64; MOTOR_COUNT] {
        let g = &self.gains;
        let dt = self.control_dt_s;

        // Heading setpoint slews towards the target heading.
        let max_step = g.max_yaw_slew_rad_s * dt;
        let yaw_step = wrap_pi(self.target.yaw_rad - self.yaw_sp_rad).clamp(-max_step, max_step);
        self.yaw_sp_rad = wrap_pi(self.yaw_sp_rad + yaw_step);
        let yaw_rate_ff = yaw_step / dt;

        let demand = PositionDemand {
            position_ned_m: self.target.position_ned_m,
            vertical_speed_m_s: (self.mode == FlightMode::Land).then_some(g.land_speed_m_s),
            max_vel_up_m_s: if self.mode == FlightMode::Takeoff {
                g.takeoff_speed_m_s
            } else {
                g.max_vel_up_m_s
            },
        };
        let pos = self.position.update(g, &demand, m, dt, !on_ground);
        let thrust = pos.thrust_ned_n;
        let attitude_sp = attitude::attitude_from_thrust(&-thrust, self.yaw_sp_rad);
        let mut collective_sp_n = thrust.norm();

        // Land detector: spool down on the ground, then disarm.
        if self.mode == FlightMode::Land && on_ground {
            self.ground_s += dt;
            let hover = g.hover_collective_n();
            let spool = (1.0 - self.ground_s / LAND_SPOOL_DOWN_S).max(0.0);
            collective_sp_n = collective_sp_n.min(hover * spool);
            if self.ground_s >= LAND_DISARM_DELAY_S - 1e-9
                && collective_sp_n <= LAND_LOW_THRUST_FRACTION * hover
            {
                self.mode = FlightMode::Disarmed;
                self.reset_controllers();
                return [0.0; MOTOR_COUNT];
            }
        } else {
            self.ground_s = 0.0;
        }
        if self.mode == FlightMode::Takeoff
            && (m.position_ned_m.z - self.target.position_ned_m.z).abs() < TAKEOFF_DONE_M
        {
            self.mode = FlightMode::Hold;
        }

        let sp = AttitudeSetpoint {
            attitude: attitude_sp,
            yaw_rate_ff_rad_s: yaw_rate_ff,
        };
        let rate_sp = attitude::rate_setpoint(g, &m.attitude, &sp);
        let torque_sp = self.rate.torque_n_m(g, &rate_sp, &m.rate_body_rad_s);
        let out = self.mixer.mix(collective_sp_n, &torque_sp, g.idle_command);
        if on_ground {
            self.rate.reset();
        } else {
            self.rate.integrate(
                g,
                &rate_sp,
                &m.rate_body_rad_s,
                dt,
                &out.saturated_positive,
                &out.saturated_negative,
            );
        }
        self.status = ControlStatus {
            velocity_sp_ned_m_s: pos.velocity_sp_ned_m_s,
            thrust_sp_ned_n: thrust,
            attitude_sp,
            rate_sp_rad_s: rate_sp,
            collective_sp_n,
            torque_sp_n_m: torque_sp,
            collective_n: out.collective_n,
            torque_n_m: out.torque_n_m,
        };
        out.commands
    }

    fn hold_here(&mut self, m: &Measurement) {
        let yaw = yaw_of(&m.attitude);
        self.target = PositionSetpoint {
            position_ned_m: m.position_ned_m,
            yaw_rad: yaw,
        };
        self.yaw_sp_rad = yaw;
    }

    /// Forget the integrators and filters: for when the controller takes the
    /// motors back after someone else flew them (an actuator override).
    pub fn reset_integrators(&mut self) {
        self.reset_controllers();
    }

    fn reset_controllers(&mut self) {
        self.position.reset();
        self.rate.reset();
        self.ground_s = 0.0;
    }

    fn refused(&self, action: &'static str) -> FcError {
        FcError::Refused {
            action,
            mode: self.mode,
        }
    }
}

fn measurement_is_finite(m: &Measurement) -> bool {
    m.t_s.is_finite()
        && m.attitude.coords.iter().all(|v| v.is_finite())
        && m.rate_body_rad_s.iter().all(|v| v.is_finite())
        && m.position_ned_m.iter().all(|v| v.is_finite())
        && m.velocity_ned_m_s.iter().all(|v| v.is_finite())
}

/// Heading (rad) of a body → world attitude.
fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    propguard_core::frame::yaw_rad(q)
}

/// Angle wrapped into (−π, π].
fn wrap_pi(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let w = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + two_pi
    } else {
        w
    }
}

#[cfg(test)]
mod tests;
