//! What the cascade asked for and produced in the last control period:
//! setpoints of every loop, for logs, telemetry and tests. Plain data.

use nalgebra::{UnitQuaternion, Vector3};

/// The setpoints of the last control period, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlStatus {
    /// Velocity setpoint (NED, m/s).
    pub velocity_sp_ned_m_s: Vector3<f64>,
    /// Thrust vector asked of the vehicle (NED, N).
    pub thrust_sp_ned_n: Vector3<f64>,
    /// Attitude setpoint, body → world.
    pub attitude_sp: UnitQuaternion<f64>,
    /// Body-rate setpoint (FRD, rad/s).
    pub rate_sp_rad_s: Vector3<f64>,
    /// Collective thrust asked of the mixer (N).
    pub collective_sp_n: f64,
    /// Torque asked of the mixer (N·m).
    pub torque_sp_n_m: Vector3<f64>,
    /// Collective thrust the commands make with all motors working (N).
    pub collective_n: f64,
    /// Torque the commands make with all motors working (N·m).
    pub torque_n_m: Vector3<f64>,
}

impl Default for ControlStatus {
    fn default() -> Self {
        ControlStatus {
            velocity_sp_ned_m_s: Vector3::zeros(),
            thrust_sp_ned_n: Vector3::zeros(),
            attitude_sp: UnitQuaternion::identity(),
            rate_sp_rad_s: Vector3::zeros(),
            collective_sp_n: 0.0,
            torque_sp_n_m: Vector3::zeros(),
            collective_n: 0.0,
            torque_n_m: Vector3::zeros(),
        }
    }
}
