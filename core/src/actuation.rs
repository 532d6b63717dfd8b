//! From a policy's outputs to motor commands: the control signal that
//! training, evaluation and the daemon share, so that all three fly the same
//! thing.
//!
//! `thrust = base + action_scale · allot(a) + allocate(PD torque)`, clamped to
//! each working motor's range; failed motors get nothing. `base` is the share
//! of the weight each working motor carries in a level hover. A policy
//! trained for a canonical failure flies any symmetric one through
//! [`Symmetry`] (observation in, motor values out).

use nalgebra::{Matrix3, Vector3};

use crate::airframe::Airframe;
use crate::control::{
    allot, compose_motor_commands, pd_torque_body_n_m, AttitudeError, PdGains, TorqueAllocator,
};
use crate::motors::{MotorHealth, MOTOR_COUNT};
use crate::observation::{ObservationV1, LAYOUT_V1_LEN};
use crate::symmetry::Symmetry;

/// Largest per-axis position error a policy is shown (m): the ±3σ bound of
/// its training starts. A far target is approached at the edge of the
/// trained states instead of beyond them (see
/// [`ObservationV1::with_position_error_clamped`]).
pub const POLICY_POSITION_ERROR_CLAMP_M: f64 = 3.0;

/// A motor-health case a policy cannot serve.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ActuationError {
    /// No airframe symmetry maps the real case onto the policy's.
    #[error("no symmetry maps motor health `{health}` onto the policy's `{canonical}`")]
    NoSymmetry {
        /// The real health.
        health: MotorHealth,
        /// The policy's.
        canonical: MotorHealth,
    },
}

/// The PD gains used for a motor health on `airframe`: the paper's for four
/// motors, roll/pitch only once a rotor is lost (the vehicle must then
/// spin); per axis scaled by the airframe's inertia over the paper
/// airframe's, so that the inner loop gives every vehicle the paper's
/// angular response (the same angular acceleration per radian and rad/s of
/// error). On airframe `paper` they are the paper's exactly.
pub fn pd_gains_for(airframe: &Airframe, health: MotorHealth) -> PdGains {
    let paper = Airframe::paper().inertia_kg_m2;
    let scale = |g: [f64; 3]| std::array::from_fn(|i| g[i] * (airframe.inertia_kg_m2[i] / paper[i]));
    let gains = PdGains {
        kp: scale(PdGains::PAPER.kp),
        kd: scale(PdGains::PAPER.kd),
    };
    if health.working_count() == MOTOR_COUNT {
        gains
    } else {
        gains.roll_pitch_only()
    }
}

/// The control signal of a policy action: shared by training, evaluation and
/// (later) the daemon so that all three fly the same thing.
#[derive(Debug, Clone)]
pub struct ActionMap {
    airframe: Airframe,
    health: MotorHealth,
    symmetry: Symmetry,
    allocator: TorqueAllocator,
    gains: PdGains,
    /// Hover share of each working motor (N).
    pub base_thrust_n: f64,
    /// Thrust per unit of action (N).
    pub action_scale_n: f64,
    /// Control periods between the observation and its command acting, that
    /// the policy was trained with (0 = none; 1 = a MAVLink round trip).
    /// Evaluations fly the same delay; a deployment with its own link delay
    /// should not predict ahead for a policy that already expects it.
    pub action_delay_steps: u32,
    /// The attitude error of the PD inner loop the policy was trained with.
    pub attitude_error: AttitudeError,
}

impl ActionMap {
    /// Default thrust per unit of action, as a fraction of a motor's maximum.
    pub const DEFAULT_ACTION_SCALE_FRACTION: f64 = 0.5;

    /// The map for `airframe` flying on the motors of `health`, with the default action scale.
    pub fn new(airframe: &Airframe, health: MotorHealth) -> ActionMap {
        Self::with_scale(
            airframe,
            health,
            Self::DEFAULT_ACTION_SCALE_FRACTION * airframe.motor_max_thrust_n,
        )
    }

    /// The map with `action_scale_n` newtons per unit of action.
    pub fn with_scale(airframe: &Airframe, health: MotorHealth, action_scale_n: f64) -> ActionMap {
        let axes = if health.working_count() == MOTOR_COUNT {
            [true; 3]
        } else {
            [true, true, false]
        };
        ActionMap {
            airframe: airframe.clone(),
            health,
            symmetry: Symmetry::IDENTITY,
            allocator: TorqueAllocator::new(airframe, health, axes),
            gains: pd_gains_for(airframe, health),
            base_thrust_n: airframe.weight_n() / health.working_count() as f64,
            action_scale_n,
            action_delay_steps: 0,
            attitude_error: AttitudeError::RotationVector,
        }
    }

    /// Fly the real motor health `health` with a policy trained for
    /// `canonical`, through the airframe symmetry that maps one onto the other.
    pub fn for_case(
        airframe: &Airframe,
        health: MotorHealth,
        canonical: MotorHealth,
        action_scale_n: f64,
    ) -> Result<ActionMap, ActuationError> {
        let symmetry = Symmetry::to_canonical(health, canonical)
            .ok_or(ActuationError::NoSymmetry { health, canonical })?;
        Ok(ActionMap {
            symmetry,
            ..Self::with_scale(airframe, health, action_scale_n)
        })
    }

    /// Motor health flown (the real one).
    pub fn health(&self) -> MotorHealth {
        self.health
    }

    /// The observation the policy sees: the real one through the symmetry.
    pub fn observe(&self, real: &ObservationV1) -> ObservationV1 {
        self.symmetry.observation(real)
    }

    /// The policy's input for a real observation, as evaluation, the detector
    /// campaigns and the daemon all feed it: position error clamped to
    /// [`POLICY_POSITION_ERROR_CLAMP_M`], seen through the symmetry, in `f32`.
    pub fn policy_input(&self, real: &ObservationV1) -> [f32; LAYOUT_V1_LEN] {
        let seen = self.observe(&real.with_position_error_clamped(POLICY_POSITION_ERROR_CLAMP_M));
        seen.0.map(|v| v as f32)
    }

    /// Normalized motor commands for `action` (one value per working motor).
    /// A non-finite action or state gives all-zero commands (motors off): callers
    /// check their inputs first; nothing non-finite ever reaches a motor.
    pub fn commands(
        &self,
        r_body_to_world: &Matrix3<f64>,
        rate_body_rad_s: &Vector3<f64>,
        action: &[f32],
    ) -> [f64; MOTOR_COUNT] {
        let a: Vec<f64> = action.iter().map(|&v| f64::from(v)).collect();
        let canonical = self.symmetry.virtual_health(self.health);
        let per_motor = self
            .symmetry
            .to_real(&allot(&a, canonical).unwrap_or([0.0; MOTOR_COUNT]));
        let mut base = [0.0; MOTOR_COUNT];
        for m in self.health.working() {
            base[m.index()] = self.base_thrust_n + self.action_scale_n * per_motor[m.index()];
        }
        let r = r_body_to_world;
        let omega_world = r * rate_body_rad_s;
        let torque = pd_torque_body_n_m(r, &omega_world, &self.gains, self.attitude_error);
        compose_motor_commands(&self.airframe, &base, &torque, &self.allocator)
            .map(|c| c.0)
            .unwrap_or([0.0; MOTOR_COUNT])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pd_gains_are_the_papers_on_its_airframe_and_give_any_airframe_its_angular_response() {
        let paper = Airframe::paper();
        assert_eq!(pd_gains_for(&paper, MotorHealth::ALL_WORKING), PdGains::PAPER);
        let one_lost = MotorHealth::ALL_WORKING.with_failed(crate::motors::Motor::M1);
        assert_eq!(pd_gains_for(&paper, one_lost), PdGains::PAPER.roll_pitch_only());
        let mut heavy = Airframe::paper();
        heavy.inertia_kg_m2 = [0.023, 0.023, 0.046];
        let g = pd_gains_for(&heavy, MotorHealth::ALL_WORKING);
        for i in 0..3 {
            // Angular acceleration per radian (and per rad/s) of error is the paper's.
            let want_kp = PdGains::PAPER.kp[i] / paper.inertia_kg_m2[i];
            let want_kd = PdGains::PAPER.kd[i] / paper.inertia_kg_m2[i];
            assert!((g.kp[i] / heavy.inertia_kg_m2[i] - want_kp).abs() < 1e-9 * want_kp.abs());
            assert!((g.kd[i] / heavy.inertia_kg_m2[i] - want_kd).abs() < 1e-9 * want_kd.abs());
        }
    }
}
