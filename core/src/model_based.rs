//! The model-based fault-tolerant controller: the classic reference the PPO
//! policies are measured against, and a controller the daemon can fly in
//! their place (`supervisor.controller = "model-based"`).
//!
//! It flies a quadrotor on two opposing motors, spinning about its thrust
//! axis, after Mueller & D'Andrea (2014, "Stability and control of a
//! quadrocopter despite the complete loss of one, two, or three
//! propellers", ICRA; relaxed hover, primary axis, LQR about the spinning
//! equilibrium) and Sun et al. (2020, "Incremental nonlinear fault-tolerant
//! control of a quadrotor with complete loss of two opposing rotors", IEEE
//! T-RO; the reduced-attitude loop and the incremental correction from the
//! measured angular acceleration). Cascade, each tick:
//!
//! 1. **Position** (NED): `a = −kp·e − kd·v − ki·∫e` (horizontal part
//!    bounded), the specific force wanted `f = m(a − g)`, the primary axis
//!    wanted `n = f/|f|` (world), the collective thrust `T = f·(−R e₃)`.
//! 2. **Reduced attitude**: `h = Rᵀn` in the body, which must become the
//!    thrust axis `(0, 0, −1)`; it moves as `ḣ = −ω × h`.
//! 3. **Rates, LQR**: about the spin `ω = (0, 0, r)`, with
//!    `Λ = (I_z − I_t) r + h_rotors` (the rigid body's and the rotors'
//!    gyroscopic coupling; `I_t` the roll/pitch inertia, `c` the rotational
//!    drag, `τ_m` the motor lag), state `x = (p, q, h₁, h₂, τ_x, τ_y)`:
//!    `I_t ṗ = τ_x − c p − Λ q`, `I_t q̇ = τ_y − c q + Λ p`,
//!    `ḣ₁ = q + r h₂`, `ḣ₂ = −p − r h₁`, `τ̇ = (u d − τ)/τ_m`, where two
//!    opposing motors make torque only along `d` (across the line joining
//!    them) and `u` is their thrust difference's torque. The discrete LQR
//!    gain of this model (zero-order hold at the control period) is found by
//!    Riccati iteration: to convergence at takeover, then a few iterations
//!    per tick warm-started, so it follows `r` and `Λ` as the spin builds up.
//! 4. **Incremental correction (INDI)**: the torque the model does not
//!    explain, `d̂ = I_t(ω̇_measured − ω̇_model)` on the roll/pitch axes,
//!    low-passed, is taken off the command; it carries what the model lacks
//!    (a centre of mass off the middle, unequal motors, another inertia).
//!    Off by default (`indi_alpha = 0`): measured, it did not help
//!    (docs/results.md).
//! 5. **Allocation**: `f_a,b = T/2 ± u/(2|t|)` (`t` one motor's torque per
//!    newton), the difference kept first, each motor within `[0, f_max]`.
//!
//! After a single loss it flies the two motors beside the lost one, the
//! opposite motor commanded to zero: with roll and pitch torque zero and the
//! collective thrust at the weight, the three remaining thrusts solve to
//! exactly that (for M1 lost: `f₂ + f₃ − f₄ = 0` and `−f₂ + f₃ − f₄ = 0`
//! give `f₂ = 0`), so a single-input design serves both stages. Flying the
//! third motor through a tilted relaxed hover (Mueller & D'Andrea) is not
//! done here.
//!
//! Pure and synchronous; no allocation per tick.

use nalgebra::{SMatrix, SVector, Vector2, Vector3};

use crate::airframe::Airframe;
use crate::motors::{Motor, MotorHealth, MOTOR_COUNT};
use crate::state::VehicleState;

const N: usize = 6;
type Mat = SMatrix<f64, N, N>;
type Col = SVector<f64, N>;

/// The largest reduced-attitude error the LQR is shown (rad): beyond it
/// (a vehicle upside down) the error keeps its direction at this size.
const MAX_LINEAR_ERROR_RAD: f64 = 1.5;

/// The controller's gains. The defaults were chosen on airframe `paper` in
/// the paper's failure-rate protocol with seed 1 (200 starts), never an
/// evaluation seed; docs/results.md has the sweep and what it gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelBasedGains {
    /// Position gain (1/s²).
    pub kp: f64,
    /// Velocity gain (1/s).
    pub kd: f64,
    /// Position integral gain (1/s³).
    pub ki: f64,
    /// Largest horizontal acceleration asked of the position loop (m/s²).
    pub max_horizontal_m_s2: f64,
    /// LQR weight on the reduced-attitude error (per rad²).
    pub q_attitude: f64,
    /// LQR weight on the roll/pitch rates (per (rad/s)²).
    pub q_rate: f64,
    /// LQR weight on the torque input (per (N·m)²).
    pub r_torque: f64,
    /// Low-pass factor per tick of the incremental correction (0: off, the
    /// default: on seed 1 it was no better, nominal or across the envelope).
    pub indi_alpha: f64,
}

impl ModelBasedGains {
    /// The defaults.
    pub const DEFAULT: ModelBasedGains = ModelBasedGains {
        kp: 2.0,
        kd: 2.4,
        ki: 0.4,
        max_horizontal_m_s2: 3.0,
        q_attitude: 200.0,
        q_rate: 8.0,
        r_torque: 10.0,
        indi_alpha: 0.0,
    };
}

impl Default for ModelBasedGains {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// A case the model-based controller does not fly.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the model-based controller flies one lost motor or an opposing pair, not {0}")]
pub struct UnservedCase(pub MotorHealth);

/// The model-based controller for one motor health.
#[derive(Debug, Clone)]
pub struct ModelBased {
    gains: ModelBasedGains,
    dt_s: f64,
    mass_kg: f64,
    /// Gravity as the airframe's weight has it (m/s²).
    gravity_m_s2: f64,
    max_thrust_n: f64,
    inertia_t: f64,
    inertia_z: f64,
    drag: f64,
    lag_s: f64,
    coupled: bool,
    rotor_momentum_per_sqrt_n: f64,
    /// The two motors flown, and the opposite one idle after a single loss.
    pair: (Motor, Motor),
    /// Unit torque direction of the pair (body x, y) and its torque per newton of difference.
    torque_dir: Vector2<f64>,
    torque_per_n: f64,
    /// Spin sign of the pair's rotors along body z (both the same).
    rotor_spin_z: f64,
    p: Mat,
    warm: bool,
    integral_m_s: Vector3<f64>,
    /// Estimated torque the motors now make (N·m, body x, y), and their thrusts (N).
    torque_est: Vector2<f64>,
    thrust_est_n: [f64; 2],
    last_rate: Option<Vector3<f64>>,
    disturbance: Vector2<f64>,
}

impl ModelBased {
    /// The controller for `health` on `airframe` at a control period of `dt_s`.
    pub fn new(
        airframe: &Airframe,
        health: MotorHealth,
        dt_s: f64,
        gains: ModelBasedGains,
    ) -> Result<ModelBased, UnservedCase> {
        let failed: Vec<Motor> = health.failed().collect();
        let lost = match failed.as_slice() {
            [m] => *m,
            [a, b] if a.opposite() == *b => *a,
            _ => return Err(UnservedCase(health)),
        };
        let mut pair = Motor::ALL
            .iter()
            .copied()
            .filter(|m| *m != lost && *m != lost.opposite());
        let (a, b) = (pair.next().expect("two"), pair.next().expect("two"));
        let ta = airframe.torque_per_thrust(a);
        let tb = airframe.torque_per_thrust(b);
        let diff = Vector2::new(ta[0] - tb[0], ta[1] - tb[1]) / 2.0;
        let torque_per_n = diff.norm();
        Ok(ModelBased {
            gains,
            dt_s,
            mass_kg: airframe.mass_kg,
            gravity_m_s2: airframe.weight_n() / airframe.mass_kg,
            max_thrust_n: airframe.motor_max_thrust_n,
            inertia_t: 0.5 * (airframe.inertia_kg_m2[0] + airframe.inertia_kg_m2[1]),
            inertia_z: airframe.inertia_kg_m2[2],
            drag: airframe.rotational_drag_n_m_s_rad,
            lag_s: airframe.motor_time_constant_s.max(1e-3),
            coupled: airframe.rigid_body_coupling,
            rotor_momentum_per_sqrt_n: airframe.rotor_inertia_kg_m2
                / airframe.rotor_thrust_coefficient_n_s2.max(1e-12).sqrt(),
            pair: (a, b),
            torque_dir: diff / torque_per_n,
            torque_per_n,
            rotor_spin_z: a.spin().z_sign(),
            p: Mat::zeros(),
            warm: false,
            integral_m_s: Vector3::zeros(),
            torque_est: Vector2::zeros(),
            thrust_est_n: [0.5 * airframe.weight_n(); 2],
            last_rate: None,
            disturbance: Vector2::zeros(),
        })
    }

    /// The two motors it flies.
    pub fn pair(&self) -> (Motor, Motor) {
        self.pair
    }

    /// The continuous model at spin `r` (rad/s), discretized (zero-order hold).
    fn model(&self, r: f64) -> (Mat, Col) {
        let h_rotors = self.rotor_spin_z
            * self.rotor_momentum_per_sqrt_n
            * (self.thrust_est_n[0].max(0.0).sqrt() + self.thrust_est_n[1].max(0.0).sqrt());
        let lambda = if self.coupled {
            (self.inertia_z - self.inertia_t) * r + h_rotors
        } else {
            0.0
        };
        let (it, c, tm) = (self.inertia_t, self.drag, self.lag_s);
        let mut a = Mat::zeros();
        a[(0, 0)] = -c / it;
        a[(0, 1)] = -lambda / it;
        a[(0, 4)] = 1.0 / it;
        a[(1, 1)] = -c / it;
        a[(1, 0)] = lambda / it;
        a[(1, 5)] = 1.0 / it;
        a[(2, 1)] = 1.0;
        a[(2, 3)] = r;
        a[(3, 0)] = -1.0;
        a[(3, 2)] = -r;
        a[(4, 4)] = -1.0 / tm;
        a[(5, 5)] = -1.0 / tm;
        let mut b = Col::zeros();
        b[4] = self.torque_dir.x / tm;
        b[5] = self.torque_dir.y / tm;
        // exp(A dt) and ∫₀^dt exp(A s) ds · B by their series.
        let ad = a * self.dt_s;
        let (mut term, mut phi, mut gamma) = (Mat::identity(), Mat::identity(), Mat::identity() * self.dt_s);
        for k in 1..12 {
            term = term * ad / k as f64;
            phi += term;
            gamma += term * (self.dt_s / (k + 1) as f64);
        }
        (phi, gamma * b)
    }

    /// `iterations` steps of the discrete Riccati recursion; the gain.
    fn riccati(&mut self, a: &Mat, b: &Col, iterations: usize) -> SMatrix<f64, 1, N> {
        let mut q = Mat::zeros();
        q[(0, 0)] = self.gains.q_rate;
        q[(1, 1)] = self.gains.q_rate;
        q[(2, 2)] = self.gains.q_attitude;
        q[(3, 3)] = self.gains.q_attitude;
        if !self.warm {
            self.p = q;
        }
        let mut k = SMatrix::<f64, 1, N>::zeros();
        for _ in 0..iterations {
            let pb = self.p * b;
            let s = self.gains.r_torque + (b.transpose() * pb)[0];
            k = (pb.transpose() * a) / s;
            let next = q + a.transpose() * self.p * a - a.transpose() * pb * k;
            self.p = (next + next.transpose()) * 0.5;
        }
        self.warm = true;
        k
    }

    /// Motor commands M1..M4 in [0, 1] flying `state` to `target_ned_m`; the
    /// state is predicted `predict_s` ahead (the command acts from the next
    /// control step). Never a non-finite value: a non-finite state (or gain) gives `None`.
    pub fn step(
        &mut self,
        state: &VehicleState,
        target_ned_m: &Vector3<f64>,
        predict_s: f64,
    ) -> Option<[f64; MOTOR_COUNT]> {
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if !(finite(&state.rate_body_rad_s)
            && finite(&state.position_ned_m)
            && finite(&state.velocity_ned_m_s)
            && finite(target_ned_m)
            && predict_s.is_finite()
            && state.r_body_to_world.iter().all(|x| x.is_finite()))
        {
            return None;
        }
        let dt = self.dt_s;
        let w = state.rate_body_rad_s;
        let r_body = state.r_body_to_world * *nalgebra::Rotation3::new(w * predict_s).matrix();
        let position = state.position_ned_m + state.velocity_ned_m_s * predict_s;
        let v = state.velocity_ned_m_s;
        // 1. Position.
        let g = self.gains;
        let e = (position - target_ned_m).map(|x| x.clamp(-3.0, 3.0));
        self.integral_m_s = (self.integral_m_s + e * dt).map(|x| x.clamp(-2.0, 2.0));
        let mut a = -e * g.kp - v * g.kd - self.integral_m_s * g.ki;
        let horizontal = a.xy().norm();
        if horizontal > g.max_horizontal_m_s2 {
            let s = g.max_horizontal_m_s2 / horizontal;
            a.x *= s;
            a.y *= s;
        }
        let g0 = self.gravity_m_s2;
        a.z = a.z.clamp(-0.6 * g0, 0.6 * g0);
        let f = (a - Vector3::new(0.0, 0.0, g0)) * self.mass_kg;
        let n = f.normalize();
        let thrust_axis = -r_body.column(2);
        let collective_n = f
            .dot(&thrust_axis)
            .clamp(0.3 * self.mass_kg * g0, 2.0 * self.max_thrust_n);
        // 2. Reduced attitude: the error as (h₁, h₂) near the goal, and far
        // from it (upside down) along the same direction with the angle's
        // size, bounded where the linear model still holds.
        let h = r_body.transpose() * n;
        let angle = h.xy().norm().atan2(-h.z);
        let error = match h.xy().try_normalize(1e-9) {
            Some(dir) => dir * angle.min(MAX_LINEAR_ERROR_RAD),
            None if angle > 1.0 => Vector2::new(MAX_LINEAR_ERROR_RAD, 0.0),
            None => Vector2::zeros(),
        };
        // 3. LQR about the spin at the measured rate.
        let (ad, bd) = self.model(w.z);
        let iterations = if self.warm { 3 } else { 400 };
        let k = self.riccati(&ad, &bd, iterations);
        let x = Col::from_column_slice(&[w.x, w.y, error.x, error.y, self.torque_est.x, self.torque_est.y]);
        let mut u = -(k * x)[0];
        // 4. Incremental correction from the measured angular acceleration.
        if let Some(last) = self.last_rate.replace(w) {
            let measured = (w - last) / dt;
            let lambda_w = if self.coupled {
                Vector2::new(-w.y, w.x) * ((self.inertia_z - self.inertia_t) * w.z)
            } else {
                Vector2::zeros()
            };
            let model = (self.torque_est - w.xy() * self.drag + lambda_w) / self.inertia_t;
            let d = (measured.xy() - model) * self.inertia_t;
            if d.iter().all(|x| x.is_finite()) {
                self.disturbance += (d - self.disturbance) * g.indi_alpha;
            }
        }
        u -= self.disturbance.dot(&self.torque_dir);
        if !u.is_finite() {
            // A gain that left the numbers (a model no Riccati step converges
            // on): no command, never a NaN bound in the allocation below.
            return None;
        }
        // 5. Allocation: the difference first, then the collective within range.
        let fmax = self.max_thrust_n;
        let diff = (u / self.torque_per_n).clamp(-fmax, fmax);
        let collective = collective_n.clamp(diff.abs(), 2.0 * fmax - diff.abs());
        let fa = 0.5 * (collective + diff);
        let fb = 0.5 * (collective - diff);
        // What the motors will make: their lag, on the commands sent.
        let alpha = (dt / self.lag_s).min(1.0);
        for (est, cmd) in self.thrust_est_n.iter_mut().zip([fa, fb]) {
            *est += (cmd - *est) * alpha;
        }
        let torque_now = (self.thrust_est_n[0] - self.thrust_est_n[1]) * self.torque_per_n;
        self.torque_est = self.torque_dir * torque_now;
        let mut out = [0.0; MOTOR_COUNT];
        out[self.pair.0.index()] = fa / fmax;
        out[self.pair.1.index()] = fb / fmax;
        out.iter()
            .all(|c| c.is_finite())
            .then_some(out.map(|c| c.clamp(0.0, 1.0)))
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Matrix3, UnitQuaternion};

    use super::*;
    use crate::detect::VehicleTime;

    fn hover(r: Matrix3<f64>, rate: Vector3<f64>) -> VehicleState {
        VehicleState {
            t: VehicleTime::from_ms(1000),
            r_body_to_world: r,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
            rate_body_rad_s: rate,
            position_ned_m: Vector3::new(0.0, 0.0, -5.0),
            velocity_ned_m_s: Vector3::zeros(),
        }
    }

    #[test]
    fn it_flies_one_lost_motor_or_an_opposing_pair_and_nothing_else() {
        let a = Airframe::paper();
        let all = MotorHealth::ALL_WORKING;
        let one = all.with_failed(Motor::M1);
        let pair = one.with_failed(Motor::M2);
        let adjacent = one.with_failed(Motor::M3);
        for h in [all, adjacent, adjacent.with_failed(Motor::M2)] {
            assert_eq!(
                ModelBased::new(&a, h, 0.01, ModelBasedGains::DEFAULT).unwrap_err(),
                UnservedCase(h)
            );
        }
        for h in [one, pair] {
            let c = ModelBased::new(&a, h, 0.01, ModelBasedGains::DEFAULT).unwrap();
            assert_eq!(c.pair(), (Motor::M3, Motor::M4), "{h}");
        }
    }

    #[test]
    fn level_at_the_target_the_pair_carries_the_weight_and_the_rest_is_off() {
        let a = Airframe::paper();
        let health = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
        let mut c = ModelBased::new(&a, health, 0.01, ModelBasedGains::DEFAULT).unwrap();
        let s = hover(Matrix3::identity(), Vector3::zeros());
        let cmd = c.step(&s, &s.position_ned_m, 0.0).unwrap();
        let half = a.weight_n() / 2.0 / a.motor_max_thrust_n;
        assert_eq!(
            (cmd[0], cmd[1]),
            (0.0, 0.0),
            "the lost motor and its opposite: {cmd:?}"
        );
        for i in [2, 3] {
            assert!((cmd[i] - half).abs() < 1e-6, "{cmd:?}, want {half}");
        }
    }

    #[test]
    fn a_tilt_across_the_pair_is_pushed_back_and_a_broken_state_commands_nothing() {
        let a = Airframe::paper();
        let health = MotorHealth::ALL_WORKING
            .with_failed(Motor::M1)
            .with_failed(Motor::M2);
        let mut c = ModelBased::new(&a, health, 0.01, ModelBasedGains::DEFAULT).unwrap();
        // Tilted about the axis the pair can torque (body (1, 1)/√2).
        let axis = nalgebra::Unit::new_normalize(Vector3::new(1.0, 1.0, 0.0));
        let r = *UnitQuaternion::from_axis_angle(&axis, 0.3)
            .to_rotation_matrix()
            .matrix();
        let s = hover(r, Vector3::zeros());
        let cmd = c.step(&s, &s.position_ned_m, 0.0).unwrap();
        let torque: Vector3<f64> = Motor::ALL
            .iter()
            .map(|m| Vector3::from(a.torque_per_thrust(*m)) * cmd[m.index()] * a.motor_max_thrust_n)
            .sum();
        assert!(
            torque.dot(&axis) < -0.01,
            "torque {torque} must undo the tilt about {axis:?}"
        );
        assert!(cmd.iter().all(|v| (0.0..=1.0).contains(v)));
        let mut broken = s;
        broken.rate_body_rad_s.x = f64::NAN;
        assert_eq!(c.step(&broken, &s.position_ned_m, 0.0), None);
    }
}
