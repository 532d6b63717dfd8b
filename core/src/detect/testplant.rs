//! Test-only rotational plant: the same rotational physics as the SITL
//! (motor lag at 400 Hz, rotor momentum, drag, rigid-body coupling) under a
//! rate-damping controller with random excitation, so that core's detector
//! tests need no SITL. Deterministic under a seed.

use super::align::{CommandSample, GyroSample};
use super::residual::ResidualInput;
use super::verdict::VehicleTime;
use crate::airframe::Airframe;
use crate::motors::{Motor, MOTOR_COUNT};

/// SplitMix64 with Box–Muller: enough randomness for tests.
#[derive(Debug, Clone)]
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x5DEE_CE66_D1CE_4E5B)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// A scheduled thrust change of one motor.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Loss {
    pub(crate) t_s: f64,
    pub(crate) motor: Motor,
    pub(crate) scale: f64,
}

/// The plant.
#[derive(Debug, Clone)]
pub(crate) struct Plant {
    pub(crate) airframe: Airframe,
    pub(crate) gyro_noise_rad_s: f64,
    /// Excitation torque standard deviation (N·m).
    pub(crate) excitation_n_m: f64,
    /// A torque from outside the motors (N·m, body FRD), from `disturbance_from_s`.
    pub(crate) disturbance_n_m: [f64; 3],
    pub(crate) disturbance_from_s: f64,
    /// Command stamps are shifted by this (µs): a misaligned stream.
    pub(crate) command_stamp_offset_us: i64,
    /// Thrust scale per motor (efficiency × loss).
    pub(crate) scale: [f64; MOTOR_COUNT],
    pub(crate) losses: Vec<Loss>,
    pub(crate) omega: [f64; 3],
    thrust: [f64; MOTOR_COUNT],
    excitation: [f64; 4],
    steps: u64,
    rng: Rng,
}

const SUBSTEPS: u64 = 4;
const PHYSICS_DT_S: f64 = 0.0025;

impl Plant {
    pub(crate) fn new(airframe: Airframe, seed: u64) -> Plant {
        let hover = airframe.hover_thrust_per_motor_n();
        Plant {
            airframe,
            gyro_noise_rad_s: 0.02,
            excitation_n_m: 0.03,
            disturbance_n_m: [0.0; 3],
            disturbance_from_s: 0.0,
            command_stamp_offset_us: 0,
            scale: [1.0; MOTOR_COUNT],
            losses: vec![],
            omega: [0.0; 3],
            thrust: [hover; MOTOR_COUNT],
            excitation: [0.0; 4],
            steps: 0,
            rng: Rng::new(seed),
        }
    }

    pub(crate) fn time_s(&self) -> f64 {
        self.steps as f64 * PHYSICS_DT_S
    }

    pub(crate) fn now(&self) -> VehicleTime {
        VehicleTime::from_us(self.steps * 2500)
    }

    /// Measure, command, advance one 10 ms tick. Returns this tick's input
    /// (gyro and command stamped at the tick's start) and the time stamp.
    pub(crate) fn tick(&mut self) -> (ResidualInput, VehicleTime) {
        let now = self.now();
        let measured: [f64; 3] =
            std::array::from_fn(|a| self.omega[a] + self.gyro_noise_rad_s * self.rng.normal());
        let command = self.controller(&measured);
        let input = ResidualInput {
            gyro: Some(GyroSample {
                t: now,
                rate_body_rad_s: measured,
            }),
            command: Some(CommandSample {
                t: VehicleTime::from_us((now.as_us() as i64 + self.command_stamp_offset_us).max(0) as u64),
                command,
            }),
            attitude: None,
            airborne: true,
        };
        for _ in 0..SUBSTEPS {
            self.physics_step(&command);
        }
        (input, now)
    }

    fn controller(&mut self, omega: &[f64; 3]) -> [f64; MOTOR_COUNT] {
        let a = &self.airframe;
        // Excitation: first-order filtered noise on three torques and the collective.
        let keep = 0.9f64;
        let kick = (1.0 - keep * keep).sqrt();
        for e in &mut self.excitation {
            *e = keep * *e + kick * self.rng.normal();
        }
        let gain = [0.05, 0.05, 0.04];
        let torque: [f64; 3] = std::array::from_fn(|i| {
            let ex = if i == 2 {
                0.5 * self.excitation_n_m
            } else {
                self.excitation_n_m
            };
            -gain[i] * omega[i] + ex * self.excitation[i]
        });
        let collective = 4.0 * a.hover_thrust_per_motor_n() * (1.0 + 0.25 * self.excitation[3]);
        let mut out = [0.0; MOTOR_COUNT];
        for m in Motor::ALL {
            let b = a.torque_per_thrust(m);
            let mut f = collective / 4.0;
            for axis in 0..3 {
                f += torque[axis] / (4.0 * b[axis]);
            }
            out[m.index()] = (f / a.motor_max_thrust_n).clamp(0.0, 1.0);
        }
        out
    }

    fn physics_step(&mut self, command: &[f64; MOTOR_COUNT]) {
        let a = &self.airframe;
        self.steps += 1;
        let t = self.time_s();
        for l in &self.losses {
            if l.t_s <= t + 1e-12 {
                let i = l.motor.index();
                self.scale[i] = self.scale[i].min(l.scale);
            }
        }
        let momentum = |thrust: &[f64; MOTOR_COUNT], scale: &[f64; MOTOR_COUNT]| -> f64 {
            (0..MOTOR_COUNT)
                .map(|i| {
                    let m = Motor::ALL[i];
                    m.spin().z_sign() * (thrust[i] * scale[i] / a.rotor_thrust_coefficient_n_s2).sqrt()
                })
                .sum::<f64>()
                * a.rotor_inertia_kg_m2
        };
        let h_before = momentum(&self.thrust, &self.scale);
        let alpha = 1.0 - (-PHYSICS_DT_S / a.motor_time_constant_s).exp();
        for i in 0..MOTOR_COUNT {
            self.thrust[i] += (command[i] * a.motor_max_thrust_n - self.thrust[i]) * alpha;
        }
        let h = momentum(&self.thrust, &self.scale);
        let h_dot = (h - h_before) / PHYSICS_DT_S;
        let w = self.omega;
        let inertia = a.inertia_kg_m2;
        let mut torque: [f64; 3] = std::array::from_fn(|i| -a.rotational_drag_n_m_s_rad * w[i]);
        if t >= self.disturbance_from_s {
            for (axis, d) in torque.iter_mut().zip(self.disturbance_n_m) {
                *axis += d;
            }
        }
        for m in Motor::ALL {
            let b = a.torque_per_thrust(m);
            for axis in 0..3 {
                torque[axis] += b[axis] * self.thrust[m.index()] * self.scale[m.index()];
            }
        }
        let l = [inertia[0] * w[0], inertia[1] * w[1], inertia[2] * w[2] + h];
        torque[0] -= w[1] * l[2] - w[2] * l[1];
        torque[1] -= w[2] * l[0] - w[0] * l[2];
        torque[2] -= w[0] * l[1] - w[1] * l[0];
        torque[2] -= h_dot;
        for axis in 0..3 {
            self.omega[axis] += torque[axis] / inertia[axis] * PHYSICS_DT_S;
        }
    }
}
