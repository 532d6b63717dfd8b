//! The rigid-body step: one fixed physics step of one vehicle.
//!
//! Semi-implicit Euler at the physics rate (≥ 400 Hz) with an exact
//! first-order motor lag and a quaternion exponential for attitude. This one
//! function is the dynamics: the single-vehicle [`crate::Sim`] and the
//! vectorized [`crate::BatchSim`] both call it, so they agree bit for bit.
//!
//! Model, body frame FRD, world NED, `R` body → world:
//! - motor i: `ḟᵢ = (cᵢ·f_max,ᵢ − fᵢ)/τ` (`f_max,ᵢ` with the motor's own
//!   mismatch), produced thrust `Tᵢ = sᵢ·fᵢ` with `sᵢ` the health scale
//!   (0 = propeller lost); the command `cᵢ` reaches the motor after the
//!   airframe's command latency (see [`crate::sim`]);
//! - the rotor positions `(xᵢ, yᵢ)` are taken about the centre of mass;
//! - force `R·(0, 0, −ΣTᵢ) + m·g·ẑ − c_lin·(v − wind)`;
//! - torque `Σ Tᵢ·(−yᵢ, xᵢ, −spinᵢ·κ) − c_rot·ω − ḣ − ω × (I·ω + h)`, where
//!   `h = Σ J_r·Ωᵢ·spinᵢ·ẑ` is the rotors' angular momentum and
//!   `Ωᵢ = √(Tᵢ/k_f)` their speed (a lost propeller carries none).
//! - ground at z = 0: touching it faster than the landing speed, or tilted
//!   past the landing tilt, is a crash; slower, the vehicle rests on it. A
//!   state that is no longer finite is a crash too.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use propguard_core::frame::GRAVITY_M_S2;
use propguard_core::motors::{Motor, MOTOR_COUNT};
use propguard_core::Airframe;

/// Parameters of the step, precomputed from an airframe and a physics rate.
#[derive(Debug, Clone)]
pub struct PhysicsParams {
    /// Physics step (s).
    pub dt_s: f64,
    /// Mass (kg).
    pub mass_kg: f64,
    /// Inertia diagonal (kg·m²).
    pub inertia_kg_m2: Vector3<f64>,
    /// Its inverse.
    pub inertia_inv: Vector3<f64>,
    /// Largest thrust of each motor (N), its mismatch included.
    pub max_thrust_n: [f64; MOTOR_COUNT],
    /// Physics steps a command waits before it reaches the motors
    /// ([`Airframe::command_latency_s`] rounded to the step).
    pub latency_steps: usize,
    /// Motor lag blend per step: `1 − exp(−dt/τ)`.
    pub lag_alpha: f64,
    /// Torque (N·m) per newton of thrust of each motor, body x, y, z.
    pub torque_per_thrust: [Vector3<f64>; MOTOR_COUNT],
    /// Rotor angular momentum sign along body z per motor (CCW −1).
    pub spin_z: [f64; MOTOR_COUNT],
    /// Rotor inertia (kg·m²).
    pub rotor_inertia_kg_m2: f64,
    /// Whether `ω × (Iω + h)` acts ([`Airframe::rigid_body_coupling`]).
    pub rigid_body_coupling: bool,
    /// 1 / thrust coefficient (rad²/(N·s²)).
    pub inv_thrust_coefficient: f64,
    /// Linear drag (N·s/m).
    pub linear_drag_n_s_m: f64,
    /// Rotational drag (N·m·s/rad).
    pub rotational_drag_n_m_s_rad: f64,
    /// Fastest touchdown that is a landing, not a crash (m/s).
    pub max_landing_speed_m_s: f64,
    /// Largest tilt at touchdown that is a landing (rad).
    pub max_landing_tilt_rad: f64,
}

impl PhysicsParams {
    /// Default fastest safe touchdown (m/s): PX4's default landing speed is 0.7 m/s.
    pub const DEFAULT_MAX_LANDING_SPEED_M_S: f64 = 1.0;
    /// Default largest safe touchdown tilt (rad), 30°.
    pub const DEFAULT_MAX_LANDING_TILT_RAD: f64 = std::f64::consts::FRAC_PI_6;

    /// Parameters for `airframe` stepped at `physics_hz`.
    pub fn new(airframe: &Airframe, physics_hz: f64) -> PhysicsParams {
        let dt_s = 1.0 / physics_hz;
        let inertia = Vector3::from(airframe.inertia_kg_m2);
        PhysicsParams {
            dt_s,
            mass_kg: airframe.mass_kg,
            inertia_kg_m2: inertia,
            inertia_inv: inertia.map(|v| 1.0 / v),
            max_thrust_n: airframe.motor_max_thrusts_n(),
            latency_steps: (airframe.command_latency_s * physics_hz).round() as usize,
            lag_alpha: 1.0 - (-dt_s / airframe.motor_time_constant_s).exp(),
            torque_per_thrust: Motor::ALL.map(|m| Vector3::from(airframe.torque_per_thrust(m))),
            spin_z: Motor::ALL.map(|m| m.spin().z_sign()),
            rotor_inertia_kg_m2: airframe.rotor_inertia_kg_m2,
            rigid_body_coupling: airframe.rigid_body_coupling,
            inv_thrust_coefficient: 1.0 / airframe.rotor_thrust_coefficient_n_s2,
            linear_drag_n_s_m: airframe.linear_drag_n_s_m,
            rotational_drag_n_m_s_rad: airframe.rotational_drag_n_m_s_rad,
            max_landing_speed_m_s: Self::DEFAULT_MAX_LANDING_SPEED_M_S,
            max_landing_tilt_rad: Self::DEFAULT_MAX_LANDING_TILT_RAD,
        }
    }
}

/// The continuous state of one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    /// Position NED (m); the ground is z = 0, up is −z.
    pub position_ned_m: Vector3<f64>,
    /// Velocity NED (m/s).
    pub velocity_ned_m_s: Vector3<f64>,
    /// Attitude, body → world.
    pub attitude: UnitQuaternion<f64>,
    /// Body rate FRD (rad/s).
    pub rate_body_rad_s: Vector3<f64>,
    /// Each motor's lagged thrust before the health scale (N).
    pub motor_thrust_n: [f64; MOTOR_COUNT],
}

impl BodyState {
    /// At rest on the ground at the origin, motors stopped.
    pub fn on_ground() -> BodyState {
        BodyState {
            position_ned_m: Vector3::zeros(),
            velocity_ned_m_s: Vector3::zeros(),
            attitude: UnitQuaternion::identity(),
            rate_body_rad_s: Vector3::zeros(),
            motor_thrust_n: [0.0; MOTOR_COUNT],
        }
    }

    /// Hovering level at `position_ned_m` with each motor at `thrust_n`.
    pub fn hovering(position_ned_m: Vector3<f64>, thrust_n: f64) -> BodyState {
        BodyState {
            position_ned_m,
            motor_thrust_n: [thrust_n; MOTOR_COUNT],
            ..BodyState::on_ground()
        }
    }

    /// Body → world rotation matrix.
    pub fn rotation(&self) -> Matrix3<f64> {
        *self.attitude.to_rotation_matrix().matrix()
    }
}

/// Where the vehicle is relative to the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Contact {
    /// Flying.
    Airborne,
    /// Resting on the ground (before take-off or after a landing).
    Landed,
    /// Hit the ground too fast or too tilted; the vehicle no longer moves.
    Crashed {
        /// Vehicle time of the impact (s).
        t_s: f64,
        /// Speed at impact (m/s).
        speed_m_s: f64,
        /// Tilt at impact (rad).
        tilt_rad: f64,
    },
}

impl Contact {
    /// Whether the vehicle has crashed.
    pub fn is_crashed(&self) -> bool {
        matches!(self, Contact::Crashed { .. })
    }
}

/// Clamp a normalized command into [0, 1]; NaN becomes 0 (motor off).
#[inline]
pub fn sanitize_command(c: f64) -> f64 {
    if c >= 0.0 {
        c.min(1.0)
    } else {
        0.0
    }
}

/// Thrust each motor produces (N) after its health scale.
#[inline]
pub fn produced_thrust_n(state: &BodyState, health_scale: &[f64; MOTOR_COUNT]) -> [f64; MOTOR_COUNT] {
    std::array::from_fn(|i| state.motor_thrust_n[i] * health_scale[i])
}

#[inline]
fn rotor_momentum_z(p: &PhysicsParams, produced_n: &[f64; MOTOR_COUNT]) -> f64 {
    let mut h = 0.0;
    for i in 0..MOTOR_COUNT {
        h += p.spin_z[i] * (produced_n[i] * p.inv_thrust_coefficient).sqrt();
    }
    h * p.rotor_inertia_kg_m2
}

/// Advance one vehicle by one physics step.
///
/// `command` is normalized thrust per motor (sanitized here), `health_scale`
/// the fraction of thrust each propeller still makes, `wind_ned_m_s` the air
/// velocity, `t_s` the vehicle time at the end of the step (for crash records).
pub fn step(
    p: &PhysicsParams,
    s: &mut BodyState,
    contact: &mut Contact,
    command: &[f64; MOTOR_COUNT],
    health_scale: &[f64; MOTOR_COUNT],
    wind_ned_m_s: &Vector3<f64>,
    t_s: f64,
) {
    let dt = p.dt_s;
    let before = produced_thrust_n(s, health_scale);
    let h_before = rotor_momentum_z(p, &before);
    for i in 0..MOTOR_COUNT {
        let target = sanitize_command(command[i]) * p.max_thrust_n[i];
        s.motor_thrust_n[i] += (target - s.motor_thrust_n[i]) * p.lag_alpha;
    }
    if contact.is_crashed() {
        return;
    }
    let thrust = produced_thrust_n(s, health_scale);
    let h_z = rotor_momentum_z(p, &thrust);
    let h_dot_z = (h_z - h_before) / dt;

    // Forces (world).
    let total_thrust: f64 = thrust.iter().sum();
    let r = s.attitude.to_rotation_matrix();
    let thrust_world = r * Vector3::new(0.0, 0.0, -total_thrust);
    let drag = (s.velocity_ned_m_s - wind_ned_m_s) * (-p.linear_drag_n_s_m);
    let accel = (thrust_world + drag) / p.mass_kg + Vector3::new(0.0, 0.0, GRAVITY_M_S2);

    // Torques (body).
    let w = s.rate_body_rad_s;
    let mut torque = w * (-p.rotational_drag_n_m_s_rad);
    for i in 0..MOTOR_COUNT {
        torque += p.torque_per_thrust[i] * thrust[i];
    }
    let h = Vector3::new(0.0, 0.0, h_z);
    let momentum = p.inertia_kg_m2.component_mul(&w) + h;
    if p.rigid_body_coupling {
        torque -= w.cross(&momentum);
    }
    torque.z -= h_dot_z;
    let w_dot = p.inertia_inv.component_mul(&torque);

    if *contact == Contact::Landed {
        // The ground carries the vehicle until the thrust lifts it.
        if accel.z >= 0.0 {
            s.velocity_ned_m_s = Vector3::zeros();
            s.rate_body_rad_s = Vector3::zeros();
            return;
        }
        *contact = Contact::Airborne;
    }

    s.velocity_ned_m_s += accel * dt;
    s.position_ned_m += s.velocity_ned_m_s * dt;
    s.rate_body_rad_s += w_dot * dt;
    s.attitude *= UnitQuaternion::from_scaled_axis(s.rate_body_rad_s * dt);

    let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
    if !(finite(&s.rate_body_rad_s) && finite(&s.velocity_ned_m_s) && finite(&s.position_ned_m)) {
        // A state that left the numbers (a spin-up without bound) is a lost
        // vehicle, never one that flies on because NaN touches no ground.
        *contact = Contact::Crashed {
            t_s,
            speed_m_s: f64::INFINITY,
            tilt_rad: f64::NAN,
        };
        return;
    }
    if s.position_ned_m.z >= 0.0 {
        touch_ground(p, s, contact, t_s);
    }
}

fn touch_ground(p: &PhysicsParams, s: &mut BodyState, contact: &mut Contact, t_s: f64) {
    let speed_m_s = s.velocity_ned_m_s.norm();
    let tilt_rad = propguard_core::frame::tilt_rad(&s.rotation());
    s.position_ned_m.z = 0.0;
    if speed_m_s > p.max_landing_speed_m_s || tilt_rad > p.max_landing_tilt_rad {
        *contact = Contact::Crashed {
            t_s,
            speed_m_s,
            tilt_rad,
        };
    } else {
        *contact = Contact::Landed;
        // Settle on the legs: level, keep heading.
        let (_, _, yaw) = s.attitude.euler_angles();
        s.attitude = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
    }
    s.velocity_ned_m_s = Vector3::zeros();
    s.rate_body_rad_s = Vector3::zeros();
}
