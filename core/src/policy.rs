//! The recovery policy as the decision core flies it: a model behind the
//! [`PolicyModel`] trait (ONNX Runtime in the daemon, the trainer's own MLP
//! in evaluations), what its metadata says of it ([`PolicyInfo`]), and the
//! one policy step ([`step`]: state → observation → model → PD inner loop →
//! allotment onto the working motors → clamps) that both of them run.
//!
//! Contract of [`step`]: it never returns a command with a non-finite value
//! or one outside [0, 1]; a non-finite observation or action is an error, not
//! "motors off" (the supervisor then releases the motors and says why).

use std::path::PathBuf;

use nalgebra::Vector3;

use crate::actuation::ActionMap;
use crate::control::AttitudeError;
use crate::motors::{MotorHealth, MOTOR_COUNT};
use crate::observation::{ObservationV1, PolicyMemory};
use crate::shown_target::TargetShaping;
use crate::state::VehicleState;
use crate::Airframe;

/// What a policy is, from its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyInfo {
    /// The file it came from (for messages).
    pub path: PathBuf,
    /// Working motors it flies.
    pub motors: usize,
    /// The failure it was trained for.
    pub canonical: MotorHealth,
    /// Thrust per unit action (N).
    pub action_scale_n: f64,
    /// Command delay (control periods) the policy was trained with; the
    /// supervisor predicts ahead only for policies trained without one.
    pub action_delay_steps: u32,
    /// The attitude error of the PD inner loop it was trained with.
    pub attitude_error: AttitudeError,
    /// The control period it was trained at (s): it must be flown at that rate.
    pub dt_s: f64,
    /// Past steps of its input (layout v1h; 0 = layout v1, no memory).
    pub history_steps: usize,
    /// Airframe name it was trained on.
    pub airframe: String,
    /// Training commit, if recorded.
    pub commit: Option<String>,
    /// The target shaping it was evaluated with (its `shaping_*` metadata),
    /// if recorded: the daemon flies it unless the operator overrides it.
    pub shaping: Option<TargetShaping>,
}

/// A policy cannot fly a case.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("policy {path}: trained for {canonical}, which is not symmetric to {health} ({reason})", path = .path.display())]
pub struct CaseError {
    /// The policy's file.
    pub path: PathBuf,
    /// The case it was trained for.
    pub canonical: MotorHealth,
    /// The case asked for.
    pub health: MotorHealth,
    /// Why.
    pub reason: String,
}

impl PolicyInfo {
    /// The control map of this policy flying the real motor health `health`.
    pub fn action_map(&self, airframe: &Airframe, health: MotorHealth) -> Result<ActionMap, CaseError> {
        let mut map =
            ActionMap::for_case(airframe, health, self.canonical, self.action_scale_n).map_err(|e| {
                CaseError {
                    path: self.path.clone(),
                    canonical: self.canonical,
                    health,
                    reason: e.to_string(),
                }
            })?;
        map.action_delay_steps = self.action_delay_steps;
        map.attitude_error = self.attitude_error;
        Ok(map)
    }

    /// An empty memory of the shape its input needs.
    pub fn memory(&self) -> PolicyMemory {
        PolicyMemory::new(self.history_steps, self.motors)
    }
}

/// Inference failed (the model's runtime said why).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("inference: {0}")]
pub struct InferenceError(pub String);

/// A policy the decision core can evaluate once per tick.
pub trait PolicyModel: Send + std::fmt::Debug {
    /// Its metadata.
    fn info(&self) -> &PolicyInfo;
    /// Mean action for one input (layout v1, or v1h with its memory, as the
    /// policy sees it; `input.len()` = [`PolicyMemory::input_len`]); `out.len()` = motors.
    fn act(&mut self, input: &[f32], out: &mut [f32]) -> Result<(), InferenceError>;
}

/// The policies a supervisor flies: one per motor count.
#[derive(Debug, Default)]
pub struct Policies {
    /// 4-motor policy (needed for `always` mode).
    pub four: Option<Box<dyn PolicyModel>>,
    /// 3-motor policy (serves any single failure).
    pub three: Option<Box<dyn PolicyModel>>,
    /// 2-motor policy (serves either opposing pair).
    pub two: Option<Box<dyn PolicyModel>>,
}

impl Policies {
    /// The policy for `motors` working motors.
    pub fn get_mut(&mut self, motors: usize) -> Option<&mut Box<dyn PolicyModel>> {
        match motors {
            4 => self.four.as_mut(),
            3 => self.three.as_mut(),
            2 => self.two.as_mut(),
            _ => None,
        }
    }

    /// Every loaded policy.
    pub fn iter(&self) -> impl Iterator<Item = &dyn PolicyModel> {
        [&self.four, &self.three, &self.two]
            .into_iter()
            .flatten()
            .map(|p| p.as_ref())
    }
}

/// The longest policy input (layout v1h, the most past steps, four motors).
const MAX_INPUT_LEN: usize =
    crate::observation::LAYOUT_V1_LEN + crate::observation::MAX_HISTORY_STEPS * (3 + MOTOR_COUNT);

/// Why a policy step produced no command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    /// The observation had a NaN or an infinity.
    #[error("non-finite observation")]
    NonFiniteObservation,
    /// The model failed.
    #[error("policy: {0}")]
    Inference(#[from] InferenceError),
    /// The model gave a NaN or an infinity.
    #[error("non-finite policy action {0:?}")]
    NonFiniteAction(Vec<f32>),
    /// The policy's memory asks for a longer input than any layout has (a bug upstream).
    #[error("policy input of {0} values is longer than layout v1h allows")]
    InputTooLong(usize),
    /// The allotment gave a command outside [0, 1] (a bug upstream).
    #[error("command out of range {0:?}")]
    OutOfRange([f64; MOTOR_COUNT]),
}

/// One policy step: the policy of `map` flies `state` towards
/// `shown_target_ned_m` (the target as the shaping shows it). The command
/// computed now acts from the next control step, so the policy is shown the
/// state predicted `predict_s` ahead (constant body rate and velocity); a
/// policy trained with a command delay already expects it, and is shown the
/// state as it is. `memory` (the policy's, cleared at engagement) is read
/// into the input and given the action.
pub fn step(
    map: &ActionMap,
    policy: &mut dyn PolicyModel,
    memory: &mut PolicyMemory,
    state: &VehicleState,
    shown_target_ned_m: &Vector3<f64>,
    predict_s: f64,
) -> Result<[f32; MOTOR_COUNT], StepError> {
    let dt = if map.action_delay_steps > 0 {
        0.0
    } else {
        predict_s
    };
    let r = state.r_body_to_world * *nalgebra::Rotation3::new(state.rate_body_rad_s * dt).matrix();
    let p = state.position_ned_m + state.velocity_ned_m_s * dt;
    let obs = ObservationV1::new(
        &r,
        &p,
        shown_target_ned_m,
        &state.velocity_ned_m_s,
        &state.rate_body_rad_s,
    );
    if !obs.is_finite() {
        return Err(StepError::NonFiniteObservation);
    }
    let v1 = map.policy_input(&obs);
    let mut buffer = [0.0f32; MAX_INPUT_LEN];
    let x = buffer
        .get_mut(..memory.input_len())
        .ok_or(StepError::InputTooLong(memory.input_len()))?;
    memory.input(&v1, x);
    let k = map.health().working_count();
    let mut action = [0.0f32; MOTOR_COUNT];
    policy.act(x, &mut action[..k])?;
    // ActionMap turns a non-finite action into "motors off": refuse it here instead.
    if action[..k].iter().any(|a| !a.is_finite()) {
        return Err(StepError::NonFiniteAction(action[..k].to_vec()));
    }
    memory.record(&action[..k]);
    let c = map.commands(&r, &state.rate_body_rad_s, &action[..k]);
    if c.iter().any(|v| !v.is_finite() || !(0.0..=1.0).contains(v)) {
        return Err(StepError::OutOfRange(c));
    }
    Ok(c.map(|v| v as f32))
}
