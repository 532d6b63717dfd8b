//! PPO (Schulman et al. 2017) on the recovery environment: clipped
//! surrogate, GAE(λ), a separate value network, running observation
//! normalization, a state-independent log-std with a floor, an entropy
//! bonus, global gradient-norm clipping, a linearly decaying learning rate,
//! and the tilt curriculum DESIGN.md found necessary for full-SO(3) recovery.
//!
//! The Gaussian log-probability and clipped-surrogate gradients are derived
//! by hand (see [`policy_loss_grad`]); the networks are [`crate::nn::Mlp`].

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use propguard_core::motors::MotorHealth;
use propguard_core::observation::{input_len, LAYOUT_V1_LEN, V1_ANGULAR_VELOCITY};
use propguard_core::Airframe;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::env::{InitialStates, RecoveryEnv, StepOutcome};
use crate::nn::{clip_grad_norm, Adam, Cache, Mlp};

/// Hidden layer widths of the policy and the value network (the 96 → 64).
pub const HIDDEN: [usize; 2] = [96, 64];

/// Training hyper-parameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PpoConfig {
    /// Parallel vehicles.
    pub envs: usize,
    /// Steps per vehicle per update.
    pub rollout_steps: usize,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Samples per gradient step.
    pub minibatch: usize,
    /// Initial learning rate (decays linearly to 10 % of it).
    pub lr: f32,
    /// Discount.
    pub gamma: f32,
    /// GAE λ.
    pub lambda: f32,
    /// Surrogate clip ε.
    pub clip: f32,
    /// Entropy bonus coefficient.
    pub entropy_coef: f32,
    /// Value loss coefficient (its own network and optimizer; scales its gradient).
    pub value_coef: f32,
    /// Global gradient-norm limit.
    pub max_grad_norm: f32,
    /// Initial log-std of the actions.
    pub init_log_std: f32,
    /// Smallest log-std.
    pub min_log_std: f32,
    /// Episode length (steps at 100 Hz).
    pub episode_steps: u32,
    /// Total environment steps.
    pub total_steps: u64,
    /// Curriculum: first largest initial rotation (deg).
    pub curriculum_start_deg: f64,
    /// Curriculum: widening per update while survival is high (deg).
    pub curriculum_step_deg: f64,
    /// Curriculum: survival needed to widen.
    pub curriculum_survival: f64,
    /// Reward weights.
    #[serde(default)]
    pub reward: crate::env::RewardWeights,
    /// Thrust per unit of action as a fraction of a motor's maximum. Small
    /// enough that exploration noise rarely hits the thrust clamp: a clamped
    /// Gaussian has a biased mean, which the policy otherwise learns to lean
    /// on and which then shows as a sag when the mean action flies.
    #[serde(default = "default_action_scale_fraction")]
    pub action_scale_fraction: f64,
    /// Extra initial yaw rate spread (rad/s), see [`RecoveryEnv`].
    #[serde(default)]
    pub extra_yaw_rate_rad_s: f64,
    /// Command delay in control periods, see [`RecoveryEnv`].
    #[serde(default)]
    pub action_delay_steps: u32,
    /// Share of episodes that start with a take-off from the ground, see [`RecoveryEnv`].
    #[serde(default)]
    pub takeoff_fraction: f64,
    /// Share of airborne episodes that start from a hover just after the loss, see [`RecoveryEnv`].
    #[serde(default)]
    pub hover_fraction: f64,
    /// The attitude error of the PD inner loop (the paper's by default).
    #[serde(default)]
    pub attitude_error: propguard_core::control::AttitudeError,
    /// Draw each episode's vehicle from this envelope (see [`RecoveryEnv`]).
    #[serde(default)]
    pub vehicle_envelope: Option<propguard_core::envelope::Envelope>,
    /// Past steps in the policy's input (layout v1h; 0 = v1, memoryless).
    #[serde(default)]
    pub history_steps: usize,
    /// Share of envelope vehicles with Iyy ≥ Ixx (see [`RecoveryEnv`]).
    #[serde(default = "envelope_pitch_heavy_share")]
    pub pitch_heavy_share: f64,
}

fn envelope_pitch_heavy_share() -> f64 {
    crate::env::ENVELOPE_PITCH_HEAVY_SHARE
}

fn default_action_scale_fraction() -> f64 {
    crate::env::ActionMap::DEFAULT_ACTION_SCALE_FRACTION
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            envs: 256,
            rollout_steps: 256,
            epochs: 5,
            minibatch: 8192,
            lr: 3e-4,
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.2,
            entropy_coef: 0.0,
            value_coef: 0.5,
            max_grad_norm: 0.5,
            init_log_std: -1.0,
            min_log_std: (0.03f32).ln(),
            episode_steps: 500,
            total_steps: 20_000_000,
            curriculum_start_deg: 30.0,
            curriculum_step_deg: 15.0,
            curriculum_survival: 0.8,
            reward: crate::env::RewardWeights::default(),
            action_scale_fraction: default_action_scale_fraction(),
            extra_yaw_rate_rad_s: 0.0,
            action_delay_steps: 0,
            takeoff_fraction: 0.0,
            hover_fraction: 0.0,
            attitude_error: propguard_core::control::AttitudeError::RotationVector,
            vehicle_envelope: None,
            history_steps: 0,
            pitch_heavy_share: crate::env::ENVELOPE_PITCH_HEAVY_SHARE,
        }
    }
}

/// Running mean and variance of observations (Chan et al. parallel update).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ObsNorm {
    /// Mean per feature.
    pub mean: Vec<f64>,
    /// Variance per feature.
    pub var: Vec<f64>,
    /// Samples seen.
    pub count: f64,
}

impl ObsNorm {
    /// Identity normalization for `n` features.
    pub fn new(n: usize) -> ObsNorm {
        ObsNorm {
            mean: vec![0.0; n],
            var: vec![1.0; n],
            count: 1e-4,
        }
    }

    /// Fold a batch `[rows][n]` in.
    pub fn update(&mut self, batch: &[f32]) {
        let n = self.mean.len();
        let rows = (batch.len() / n) as f64;
        if rows == 0.0 {
            return;
        }
        for j in 0..n {
            let col = batch.iter().skip(j).step_by(n).map(|&v| f64::from(v));
            let m = col.clone().sum::<f64>() / rows;
            let v = col.map(|x| (x - m).powi(2)).sum::<f64>() / rows;
            let delta = m - self.mean[j];
            let total = self.count + rows;
            self.mean[j] += delta * rows / total;
            self.var[j] =
                (self.var[j] * self.count + v * rows + delta * delta * self.count * rows / total) / total;
        }
        self.count += rows;
    }

    /// Standard deviation used to divide (never below 1e-3, so constant features stay finite).
    pub fn std(&self) -> Vec<f64> {
        self.var.iter().map(|v| v.sqrt().max(1e-3)).collect()
    }

    /// Normalize `[rows][n]` in place.
    pub fn apply(&self, batch: &mut [f32]) {
        let std = self.std();
        for row in batch.chunks_exact_mut(self.mean.len()) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = ((f64::from(*v) - self.mean[j]) / std[j]) as f32;
            }
        }
    }
}

/// A trained (or training) Gaussian policy with its value function.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Agent {
    /// Motor health it flies.
    pub health_mask: u8,
    /// Airframe name.
    pub airframe: String,
    /// Mean-action network.
    pub policy: Net,
    /// Log-std per action.
    pub log_std: Vec<f32>,
    /// Value network.
    pub value: Net,
    /// Observation normalization.
    pub norm: ObsNorm,
    /// Thrust per unit of action (N).
    #[serde(default)]
    pub action_scale_n: Option<f64>,
    /// Control periods between an action and the motors in training (the
    /// daemon's round trip); written to the model's metadata at export.
    #[serde(default)]
    pub action_delay_steps: u32,
    /// The attitude error of the PD inner loop in training; written to the
    /// model's metadata at export.
    #[serde(default)]
    pub attitude_error: propguard_core::control::AttitudeError,
    /// Past steps in its input (layout v1h; 0 = v1); written to the model's metadata at export.
    #[serde(default)]
    pub history_steps: usize,
    /// The envelope its training vehicles were drawn from (`None`: the
    /// airframe alone); written to the model's metadata at export.
    #[serde(default)]
    pub vehicle_envelope: Option<propguard_core::envelope::Envelope>,
}

/// Serializable network (sizes + flat parameters).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Net {
    /// Layer widths.
    pub sizes: Vec<usize>,
    /// Parameters.
    pub params: Vec<f32>,
}

impl From<&Mlp> for Net {
    fn from(m: &Mlp) -> Net {
        Net {
            sizes: m.sizes.clone(),
            params: m.params.clone(),
        }
    }
}

impl Net {
    /// As an MLP.
    pub fn mlp(&self) -> Mlp {
        Mlp {
            sizes: self.sizes.clone(),
            params: self.params.clone(),
        }
    }
}

impl Agent {
    /// The deterministic action (mean) for raw inputs `[rows][input]`.
    pub fn act(&self, raw_obs: &[f32]) -> Vec<f32> {
        let mut x = raw_obs.to_vec();
        self.norm.apply(&mut x);
        self.policy.mlp().predict(&x)
    }
}

/// Gradient of the PPO policy loss for one sample, by hand.
///
/// Loss per sample: `−min(ρA, clip(ρ, 1−ε, 1+ε)A) − c_H·H`, with
/// `ρ = exp(log π(a|s) − log π_old)`, `log π = Σ −(a−μ)²/(2σ²) − log σ − ½log 2π`.
/// The min takes the unclipped branch's gradient exactly when that branch is
/// the smaller one; then `∂L/∂log π = −ρA`, `∂log π/∂μ = (a−μ)/σ²`,
/// `∂log π/∂log σ = (a−μ)²/σ² − 1`; the entropy adds `−c_H` per log σ.
/// Returns (loss, ratio) and writes `∂L/∂μ` into `d_mu`, adds into `d_log_std`.
#[allow(clippy::too_many_arguments)]
pub fn policy_loss_grad(
    mu: &[f32],
    log_std: &[f32],
    action: &[f32],
    logp_old: f32,
    advantage: f32,
    clip: f32,
    d_mu: &mut [f32],
    d_log_std: &mut [f32],
) -> (f32, f32) {
    let logp = gaussian_logp(mu, log_std, action);
    let ratio = (logp - logp_old).exp();
    let unclipped = ratio * advantage;
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantage;
    let loss = -unclipped.min(clipped);
    let d_logp = if unclipped <= clipped {
        -ratio * advantage
    } else {
        0.0
    };
    for k in 0..mu.len() {
        let inv_var = (-2.0 * log_std[k]).exp();
        let diff = action[k] - mu[k];
        d_mu[k] = d_logp * diff * inv_var;
        d_log_std[k] += d_logp * (diff * diff * inv_var - 1.0);
    }
    (loss, ratio)
}

/// log N(action; μ, diag σ²).
pub fn gaussian_logp(mu: &[f32], log_std: &[f32], action: &[f32]) -> f32 {
    const HALF_LOG_2PI: f32 = 0.918_938_5;
    mu.iter()
        .zip(log_std)
        .zip(action)
        .map(|((m, ls), a)| {
            let z = (a - m) * (-ls).exp();
            -0.5 * z * z - ls - HALF_LOG_2PI
        })
        .sum()
}

/// One update's numbers, one row of the learning curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Update index (from 1).
    pub update: usize,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Wall time so far (s).
    pub wall_s: f64,
    /// Episodes that ended in this rollout without failing / all that ended.
    pub survival: f64,
    /// Episodes that ended in this rollout.
    pub episodes: usize,
    /// Mean reward per step.
    pub mean_reward: f64,
    /// Curriculum: largest initial rotation (deg).
    pub max_angle_deg: f64,
    /// Mean action standard deviation.
    pub action_std: f64,
    /// Approximate KL(old ‖ new) over the last epoch.
    pub approx_kl: f64,
    /// Value loss (mean squared error).
    pub value_loss: f64,
    /// Seconds in rollouts / updates this round.
    pub rollout_s: f64,
    /// Seconds in the PPO update.
    pub update_s: f64,
}

/// Everything needed to resume training.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The agent.
    pub agent: Agent,
    /// Hyper-parameters.
    pub config: PpoConfig,
    /// Updates done.
    pub updates: usize,
    /// Environment steps done.
    pub env_steps: u64,
    /// Curriculum angle (deg).
    pub max_angle_deg: f64,
    /// Seed.
    pub seed: u64,
    /// Learning curve so far.
    pub curve: Vec<UpdateStats>,
    /// Wall time before this run (s).
    pub wall_s: f64,
}

/// A PPO run.
#[derive(Debug)]
pub struct Trainer {
    /// Agent being trained.
    pub agent: Agent,
    /// Hyper-parameters.
    pub config: PpoConfig,
    env: RecoveryEnv,
    policy_adam: Adam,
    value_adam: Adam,
    rng: ChaCha8Rng,
    /// Updates done.
    pub updates: usize,
    /// Environment steps done.
    pub env_steps: u64,
    /// Curriculum angle (deg).
    pub max_angle_deg: f64,
    /// Learning curve.
    pub curve: Vec<UpdateStats>,
    seed: u64,
    wall_before_s: f64,
}

/// One thread's share of a minibatch: policy grads, log-std grads, value grads, Σ KL, Σ value error².
type ChunkGrads = (Vec<f32>, Vec<f32>, Vec<f32>, f64, f64);

struct Rollout {
    obs: Vec<f32>,     // [T·N][input] normalized
    actions: Vec<f32>, // [T·N][k]
    logp: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
}

/// `warm`'s network and normalization with an input of `history_steps`
/// past steps, at least as many as `warm` has: unchanged if it already has
/// them; else the older steps' weights are zero (the same actions as
/// `warm`) and their normalization is that of `warm`'s newest past step,
/// or for a layout-v1 policy the present's (rates as the v1 rates,
/// actions around 0 with the spread of a hover's corrections).
fn with_history(warm: &crate::onnx::PolicyFile, history_steps: usize, k: usize) -> (Mlp, Vec<f32>, Vec<f32>) {
    let warm_history = warm.history_steps();
    if warm_history == history_steps {
        return (warm.mlp.clone(), warm.obs_mean.clone(), warm.obs_std.clone());
    }
    let (warm_inputs, inputs) = (input_len(warm_history, k), input_len(history_steps, k));
    let (mut mean, mut std) = (warm.obs_mean.clone(), warm.obs_std.clone());
    let (step_mean, step_std): (Vec<f32>, Vec<f32>) = if warm_history > 0 {
        let step = LAYOUT_V1_LEN..LAYOUT_V1_LEN + 3 + k;
        (warm.obs_mean[step.clone()].to_vec(), warm.obs_std[step].to_vec())
    } else {
        let rates = V1_ANGULAR_VELOCITY..V1_ANGULAR_VELOCITY + 3;
        (
            warm.obs_mean[rates.clone()]
                .iter()
                .copied()
                .chain(std::iter::repeat_n(0.0, k))
                .collect(),
            warm.obs_std[rates]
                .iter()
                .copied()
                .chain(std::iter::repeat_n(0.3, k))
                .collect(),
        )
    };
    for _ in warm_history..history_steps {
        mean.extend_from_slice(&step_mean);
        std.extend_from_slice(&step_std);
    }
    let mut sizes = warm.mlp.sizes.clone();
    sizes[0] = inputs;
    let (_, w_end) = warm.mlp.layer_offsets(0);
    let fan_out = warm.mlp.sizes[1];
    let mut params = Vec::with_capacity(warm.mlp.params.len() + fan_out * (inputs - warm_inputs));
    for row in warm.mlp.params[..w_end].chunks(warm_inputs) {
        params.extend_from_slice(row);
        params.extend(std::iter::repeat_n(0.0, inputs - warm_inputs));
    }
    params.extend_from_slice(&warm.mlp.params[w_end..]);
    (Mlp { sizes, params }, mean, std)
}

/// A new agent: random networks from `seed`, identity normalization.
fn fresh_agent(airframe: &Airframe, health: MotorHealth, config: &PpoConfig, seed: u64) -> Agent {
    let k = health.working_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let inputs = input_len(config.history_steps, k);
    let policy = Mlp::new(&[inputs, HIDDEN[0], HIDDEN[1], k], 0.01, &mut rng);
    let value = Mlp::new(&[inputs, HIDDEN[0], HIDDEN[1], 1], 1.0, &mut rng);
    Agent {
        health_mask: health.mask(),
        airframe: airframe.name.clone(),
        log_std: vec![config.init_log_std; k],
        policy: Net::from(&policy),
        value: Net::from(&value),
        norm: ObsNorm::new(inputs),
        action_scale_n: Some(config.action_scale_fraction * airframe.motor_max_thrust_n),
        action_delay_steps: config.action_delay_steps,
        attitude_error: config.attitude_error,
        history_steps: config.history_steps,
        vehicle_envelope: config.vehicle_envelope,
    }
}

impl Trainer {
    /// A fresh run for `airframe` flying on `health`.
    pub fn new(
        airframe: &Airframe,
        health: MotorHealth,
        config: PpoConfig,
        seed: u64,
    ) -> anyhow::Result<Trainer> {
        let agent = fresh_agent(airframe, health, &config, seed);
        Self::with_agent(airframe, agent, config, seed, 0, 0, None, Vec::new(), 0.0)
    }

    /// A run that starts from an exported policy (`warm`: its network, its
    /// normalization, frozen by a large sample count, and its action scale)
    /// with a fresh value network and `config.init_log_std`, the curriculum
    /// at its end (the policy already flies every attitude). A memoryless
    /// (layout v1) policy may start a policy with memory
    /// (`config.history_steps` > 0): the past enters through zero weights,
    /// so it starts out flying exactly as `warm` does, and learns to use it.
    pub fn warm_start(
        airframe: &Airframe,
        health: MotorHealth,
        mut config: PpoConfig,
        seed: u64,
        warm: &crate::onnx::PolicyFile,
    ) -> anyhow::Result<Trainer> {
        let k = health.working_count();
        let warm_history = warm.history_steps();
        let warm_inputs = input_len(warm_history, k);
        anyhow::ensure!(
            warm.mlp.sizes == [warm_inputs, HIDDEN[0], HIDDEN[1], k],
            "the warm-start policy has layers {:?}, not {:?}",
            warm.mlp.sizes,
            [warm_inputs, HIDDEN[0], HIDDEN[1], k]
        );
        anyhow::ensure!(
            warm_history <= config.history_steps,
            "the warm-start policy has {warm_history} past steps in its input, more than {}",
            config.history_steps
        );
        let warm_map = warm.action_map(airframe, health)?;
        let action_scale_n = warm_map.action_scale_n;
        // It goes on flying the inner loop it was trained with.
        config.attitude_error = warm_map.attitude_error;
        let fresh = fresh_agent(airframe, health, &config, seed);
        let (mlp, mean, std) = with_history(warm, config.history_steps, k);
        let agent = Agent {
            policy: Net::from(&mlp),
            norm: ObsNorm {
                mean: mean.iter().map(|&v| f64::from(v)).collect(),
                var: std.iter().map(|&v| f64::from(v).powi(2)).collect(),
                count: 1e9,
            },
            action_scale_n: Some(action_scale_n),
            ..fresh
        };
        config.curriculum_start_deg = 180.0;
        Self::with_agent(airframe, agent, config, seed, 0, 0, None, Vec::new(), 0.0)
    }

    #[allow(clippy::too_many_arguments)]
    fn with_agent(
        airframe: &Airframe,
        agent: Agent,
        config: PpoConfig,
        seed: u64,
        updates: usize,
        env_steps: u64,
        max_angle_deg: Option<f64>,
        curve: Vec<UpdateStats>,
        wall_before_s: f64,
    ) -> anyhow::Result<Trainer> {
        anyhow::ensure!(
            config.envs > 0 && config.rollout_steps > 0 && config.minibatch > 0,
            "empty batch"
        );
        let health =
            MotorHealth::from_mask(agent.health_mask).ok_or_else(|| anyhow::anyhow!("bad health mask"))?;
        let max_angle_deg = max_angle_deg.unwrap_or(config.curriculum_start_deg);
        let initial = InitialStates::Training {
            max_angle_rad: max_angle_deg.to_radians(),
        };
        // The environment's random streams continue from where a resumed run stopped.
        let env_seed = seed.wrapping_add(updates as u64 * 0x9E37);
        let scale = agent
            .action_scale_n
            .unwrap_or(default_action_scale_fraction() * airframe.motor_max_thrust_n);
        let mut env = RecoveryEnv::new(
            airframe,
            health,
            scale,
            config.envs,
            config.episode_steps,
            initial,
            env_seed,
        )?;
        env.reward = config.reward;
        env.extra_yaw_rate_rad_s = config.extra_yaw_rate_rad_s;
        env.action_delay_steps = config.action_delay_steps;
        env.takeoff_fraction = config.takeoff_fraction;
        env.hover_fraction = config.hover_fraction;
        if let Some(e) = &config.vehicle_envelope {
            e.validate()?;
        }
        env.vehicle_envelope = config.vehicle_envelope;
        env.pitch_heavy_share = config.pitch_heavy_share;
        env.set_attitude_error(agent.attitude_error);
        env.set_history_steps(agent.history_steps);
        env.restart_keeping_clocks();
        let policy_adam = Adam::new(agent.policy.params.len() + agent.log_std.len(), config.lr);
        let value_adam = Adam::new(agent.value.params.len(), config.lr);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(updates as u64 + 11);
        Ok(Trainer {
            agent,
            config,
            env,
            policy_adam,
            value_adam,
            rng,
            updates,
            env_steps,
            max_angle_deg,
            curve,
            seed,
            wall_before_s,
        })
    }

    /// Continue from a checkpoint (optimizer moments restart; the rest is exact).
    pub fn resume(airframe: &Airframe, ckpt: Checkpoint) -> anyhow::Result<Trainer> {
        Self::with_agent(
            airframe,
            ckpt.agent,
            ckpt.config,
            ckpt.seed,
            ckpt.updates,
            ckpt.env_steps,
            Some(ckpt.max_angle_deg),
            ckpt.curve,
            ckpt.wall_s,
        )
    }

    /// A checkpoint of now.
    pub fn checkpoint(&self, wall_s: f64) -> Checkpoint {
        Checkpoint {
            agent: self.agent.clone(),
            config: self.config.clone(),
            updates: self.updates,
            env_steps: self.env_steps,
            max_angle_deg: self.max_angle_deg,
            seed: self.seed,
            curve: self.curve.clone(),
            wall_s,
        }
    }

    /// Updates a run of `total_steps` takes.
    pub fn total_updates(&self) -> usize {
        let per = (self.config.envs * self.config.rollout_steps) as u64;
        self.config.total_steps.div_ceil(per) as usize
    }

    fn collect(&mut self, stats: &mut UpdateStats) -> Rollout {
        let (n, t_len) = (self.config.envs, self.config.rollout_steps);
        let k = self.agent.log_std.len();
        let policy = self.agent.policy.mlp();
        let value = self.agent.value.mlp();
        let std: Vec<f32> = self.agent.log_std.iter().map(|l| l.exp()).collect();
        let width = self.agent.norm.mean.len();
        let mut obs = Vec::with_capacity(t_len * n * width);
        let mut raw_all = Vec::with_capacity(t_len * n * width);
        let mut actions = Vec::with_capacity(t_len * n * k);
        let mut logp = Vec::with_capacity(t_len * n);
        let mut values = Vec::with_capacity((t_len + 1) * n);
        let mut rewards = Vec::with_capacity(t_len * n);
        let mut ends = Vec::with_capacity(t_len * n);
        let mut raw = Vec::new();
        let mut outcome = StepOutcome::default();
        let (mut survived, mut failed) = (0usize, 0usize);
        let mut reward_sum = 0.0f64;
        for _ in 0..t_len {
            self.env.observe_into(&mut raw);
            raw_all.extend_from_slice(&raw);
            let mut x = raw.clone();
            self.agent.norm.apply(&mut x);
            let mu = policy.predict(&x);
            let v = value.predict(&x);
            let mut a = vec![0.0f32; n * k];
            for i in 0..n {
                for j in 0..k {
                    let noise: f32 = self.rng.sample(StandardNormal);
                    a[i * k + j] = mu[i * k + j] + std[j] * noise;
                }
                logp.push(gaussian_logp(
                    &mu[i * k..(i + 1) * k],
                    &self.agent.log_std,
                    &a[i * k..(i + 1) * k],
                ));
            }
            self.env.step(&a, &mut outcome);
            // Bootstrap truncated episodes from the value of their last state.
            let mut boot = vec![0.0f32; n];
            if outcome.truncated.iter().any(|&t| t) {
                let mut fo = outcome.final_obs.clone();
                self.agent.norm.apply(&mut fo);
                let vf = value.predict(&fo);
                for i in 0..n {
                    if outcome.truncated[i] {
                        boot[i] = self.config.gamma * vf[i];
                    }
                }
            }
            for i in 0..n {
                rewards.push(outcome.reward[i] + boot[i]);
                reward_sum += f64::from(outcome.reward[i]);
                ends.push(outcome.failed[i] || outcome.truncated[i]);
                survived += usize::from(outcome.truncated[i]);
                failed += usize::from(outcome.failed[i]);
            }
            obs.extend_from_slice(&x);
            actions.extend_from_slice(&a);
            values.extend_from_slice(&v);
        }
        self.env.observe_into(&mut raw);
        let mut x = raw.clone();
        self.agent.norm.apply(&mut x);
        values.extend_from_slice(&value.predict(&x));
        self.agent.norm.update(&raw_all);

        // GAE(λ) backwards in time.
        let (gamma, lambda) = (self.config.gamma, self.config.lambda);
        let mut advantages = vec![0.0f32; t_len * n];
        let mut gae = vec![0.0f32; n];
        for t in (0..t_len).rev() {
            for i in 0..n {
                let idx = t * n + i;
                let cont = if ends[idx] { 0.0 } else { 1.0 };
                let delta = rewards[idx] + gamma * values[idx + n] * cont - values[idx];
                gae[i] = delta + gamma * lambda * cont * gae[i];
                advantages[idx] = gae[i];
            }
        }
        let returns: Vec<f32> = advantages.iter().zip(&values).map(|(a, v)| a + v).collect();
        stats.episodes = survived + failed;
        stats.survival = if survived + failed > 0 {
            survived as f64 / (survived + failed) as f64
        } else {
            1.0
        };
        stats.mean_reward = reward_sum / (t_len * n) as f64;
        Rollout {
            obs,
            actions,
            logp,
            advantages,
            returns,
        }
    }

    fn update(&mut self, ro: &Rollout, lr: f32, stats: &mut UpdateStats) {
        let k = self.agent.log_std.len();
        let width = self.agent.norm.mean.len();
        let samples = ro.logp.len();
        let mb = self.config.minibatch.min(samples);
        let mut policy = self.agent.policy.mlp();
        let mut value = self.agent.value.mlp();
        self.policy_adam.lr = lr;
        self.value_adam.lr = lr;
        let mut order: Vec<usize> = (0..samples).collect();
        let threads = rayon::current_num_threads().max(1);
        let (mut kl_sum, mut kl_n, mut vloss_sum, mut vloss_n) = (0.0f64, 0usize, 0.0f64, 0usize);
        for epoch in 0..self.config.epochs {
            for i in (1..samples).rev() {
                order.swap(i, self.rng.gen_range(0..=i));
            }
            for batch in order.chunks(mb) {
                // Advantage normalization per minibatch.
                let adv: Vec<f32> = batch.iter().map(|&i| ro.advantages[i]).collect();
                let mean = adv.iter().sum::<f32>() / adv.len() as f32;
                let std =
                    (adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / adv.len() as f32).sqrt() + 1e-8;
                let chunk = batch.len().div_ceil(threads);
                let scale = 1.0 / batch.len() as f32;
                let parts: Vec<ChunkGrads> = batch
                    .par_chunks(chunk)
                    .map(|ids| {
                        let x: Vec<f32> = ids
                            .iter()
                            .flat_map(|&i| ro.obs[i * width..(i + 1) * width].iter().copied())
                            .collect();
                        let mut pc = Cache::default();
                        policy.forward(&x, &mut pc);
                        let mu = pc.output();
                        let mut d_mu = vec![0.0f32; ids.len() * k];
                        let mut g_log_std = vec![0.0f32; k];
                        let mut kl = 0.0f64;
                        for (r, &i) in ids.iter().enumerate() {
                            let a_norm = (ro.advantages[i] - mean) / std;
                            let (_, ratio) = policy_loss_grad(
                                &mu[r * k..(r + 1) * k],
                                &self.agent.log_std,
                                &ro.actions[i * k..(i + 1) * k],
                                ro.logp[i],
                                a_norm,
                                self.config.clip,
                                &mut d_mu[r * k..(r + 1) * k],
                                &mut g_log_std,
                            );
                            kl += f64::from((ratio - 1.0) - ratio.ln());
                        }
                        d_mu.iter_mut().for_each(|g| *g *= scale);
                        g_log_std.iter_mut().for_each(|g| *g *= scale);
                        let mut gp = vec![0.0f32; policy.params.len()];
                        policy.backward(&pc, &d_mu, &mut gp);
                        // Value: ½(V − R)², scaled.
                        let mut vc = Cache::default();
                        value.forward(&x, &mut vc);
                        let mut vloss = 0.0f64;
                        let d_v: Vec<f32> = vc
                            .output()
                            .iter()
                            .zip(ids)
                            .map(|(v, &i)| {
                                let e = v - ro.returns[i];
                                vloss += f64::from(e * e);
                                self.config.value_coef * e * scale
                            })
                            .collect();
                        let mut gv = vec![0.0f32; value.params.len()];
                        value.backward(&vc, &d_v, &mut gv);
                        (gp, g_log_std, gv, kl, vloss)
                    })
                    .collect();
                let mut gp = vec![0.0f32; policy.params.len() + k];
                let mut gv = vec![0.0f32; value.params.len()];
                for (p, ls, v, kl, vl) in parts {
                    for (a, b) in gp.iter_mut().zip(p.iter().chain(ls.iter())) {
                        *a += b;
                    }
                    for (a, b) in gv.iter_mut().zip(&v) {
                        *a += b;
                    }
                    if epoch + 1 == self.config.epochs {
                        kl_sum += kl;
                    }
                    vloss_sum += vl;
                }
                if epoch + 1 == self.config.epochs {
                    kl_n += batch.len();
                }
                vloss_n += batch.len();
                // Entropy bonus: −c_H per log σ (mean over the batch is the same).
                for j in 0..k {
                    gp[policy.params.len() + j] -= self.config.entropy_coef;
                }
                clip_grad_norm(&mut gp, self.config.max_grad_norm);
                clip_grad_norm(&mut gv, self.config.max_grad_norm);
                let mut theta: Vec<f32> = policy
                    .params
                    .iter()
                    .chain(self.agent.log_std.iter())
                    .copied()
                    .collect();
                self.policy_adam.step(&mut theta, &gp);
                let np = policy.params.len();
                policy.params.copy_from_slice(&theta[..np]);
                for (dst, src) in self.agent.log_std.iter_mut().zip(&theta[np..]) {
                    *dst = src.max(self.config.min_log_std);
                }
                self.value_adam.step(&mut value.params, &gv);
            }
        }
        self.agent.policy = Net::from(&policy);
        self.agent.value = Net::from(&value);
        stats.approx_kl = kl_sum / kl_n.max(1) as f64;
        stats.value_loss = vloss_sum / vloss_n.max(1) as f64;
        stats.action_std = self.agent.log_std.iter().map(|l| f64::from(l.exp())).sum::<f64>() / k as f64;
    }

    /// One PPO update (rollout + optimization); returns its stats.
    pub fn step(&mut self, wall_s: f64) -> UpdateStats {
        let total = self.total_updates().max(1);
        let progress = self.updates as f32 / total as f32;
        let lr = self.config.lr * (1.0 - 0.9 * progress.min(1.0));
        let mut stats = UpdateStats {
            update: self.updates + 1,
            env_steps: 0,
            wall_s: 0.0,
            survival: 0.0,
            episodes: 0,
            mean_reward: 0.0,
            max_angle_deg: self.max_angle_deg,
            action_std: 0.0,
            approx_kl: 0.0,
            value_loss: 0.0,
            rollout_s: 0.0,
            update_s: 0.0,
        };
        let t0 = Instant::now();
        let ro = self.collect(&mut stats);
        stats.rollout_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        self.update(&ro, lr, &mut stats);
        stats.update_s = t1.elapsed().as_secs_f64();
        self.updates += 1;
        self.env_steps += (self.config.envs * self.config.rollout_steps) as u64;
        stats.env_steps = self.env_steps;
        stats.wall_s = self.wall_before_s + wall_s;
        // Curriculum: widen the initial rotations while the policy copes.
        if stats.survival > self.config.curriculum_survival && self.max_angle_deg < 180.0 {
            self.max_angle_deg = (self.max_angle_deg + self.config.curriculum_step_deg).min(180.0);
            self.env.initial = InitialStates::Training {
                max_angle_rad: self.max_angle_deg.to_radians(),
            };
        }
        self.curve.push(stats.clone());
        stats
    }
}

/// Write the learning curve as CSV.
pub fn write_curve_csv(path: &Path, curve: &[UpdateStats]) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(f, "update,env_steps,wall_s,survival,episodes,mean_reward,max_angle_deg,action_std,approx_kl,value_loss,rollout_s,update_s")?;
    for s in curve {
        writeln!(
            f,
            "{},{},{:.2},{:.4},{},{:.6},{:.1},{:.4},{:.5},{:.6},{:.3},{:.3}",
            s.update,
            s.env_steps,
            s.wall_s,
            s.survival,
            s.episodes,
            s.mean_reward,
            s.max_angle_deg,
            s.action_std,
            s.approx_kl,
            s.value_loss,
            s.rollout_s,
            s.update_s
        )?;
    }
    f.flush()
}

/// Path of the checkpoint beside an output model.
pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.json")
}
