//! The recovery environment: a batch of vehicles flying one motor-health
//! case, driven by a policy's per-working-motor outputs through the paper's
//! PD inner loop and the allotment onto working motors.
//!
//! Control signal (honest physics: nothing but motor thrust moves the body):
//! `thrust = base + action_scale · allot(a) + allocate(PD torque)`, clamped
//! to each motor's range; failed motors get nothing. `base` is the share of
//! the weight each working motor carries in a level hover.
//!
//! Reward (the paper's costs, plus what the throwaway prototype of DESIGN.md
//! measured to help): `−(2e-3‖p − p_target‖ + 1e-4‖ω‖ + 5e-4·α) + 0.01`
//! (weights in [`RewardWeights`]; the position weight can be raised)
//! alive bonus per step, −1 when the vehicle touches the ground or leaves a
//! 20 m ball (and the episode ends). Episodes are truncated after
//! `episode_steps` and bootstrapped with the value function.
//!
//! A share of the episodes ([`RecoveryEnv::takeoff_fraction`]) can start
//! on the ground below the target, level and at rest, as the paper's step
//! scenario does (`eval tracking`): the two-motor vehicle's take-off, its
//! spin rising from zero while it climbs 5 m, is far from every airborne
//! start. Another share ([`RecoveryEnv::hover_fraction`]) can start as the
//! daemon's takeovers do: from a hover just after the loss, near level and
//! not yet spinning ([`hover_start`]). Uniform SO(3) starts are rarely
//! within 30° of level, yet there the vehicle has to spin up from nothing,
//! and across the envelope that spin-up is where most flights are lost.
//! A take-off may sit on the ground until it lifts off; touching the
//! ground after that is a failure, as in the evaluation.

use nalgebra::{UnitQuaternion, Vector3};
pub use propguard_core::actuation::{pd_gains_for, ActionMap};
use propguard_core::frame::tilt_rad;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::observation::{ObservationV1, PolicyMemory, LAYOUT_V1_LEN};
use propguard_core::Airframe;
use propguard_sitl::{BatchSim, BodyState, Contact, SimConfig};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Alive bonus per step.
pub const ALIVE_BONUS: f32 = 0.01;
/// Reward of the step that ends in a crash or out of bounds.
pub const CRASH_PENALTY: f32 = -1.0;
/// Distance from the target that ends an episode (m).
pub const OUT_OF_BOUNDS_M: f64 = 20.0;
/// A vehicle spinning faster than this (rad/s) is lost: an episode ends in
/// failure there (the two-motor spin is ≈ 26 rad/s; an unbounded spin-up of
/// an envelope vehicle would otherwise run to a non-finite reward).
pub const MAX_RATE_RAD_S: f64 = 100.0;

/// Weights of the reward's costs (the paper's by default).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardWeights {
    /// Cost per metre of position error (paper 2e-3).
    pub position_per_m: f64,
    /// Cost per rad/s of angular velocity (paper 1e-4).
    pub rate_per_rad_s: f64,
    /// Cost per rad of tilt (paper 5e-4).
    pub tilt_per_rad: f64,
}

impl Default for RewardWeights {
    fn default() -> Self {
        RewardWeights {
            position_per_m: 2e-3,
            rate_per_rad_s: 1e-4,
            tilt_per_rad: 5e-4,
        }
    }
}

/// How vehicles start an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InitialStates {
    /// Training: truncated Gaussians (±3σ) — position σ 1 m, velocity σ 1 m/s,
    /// body rate σ 2 rad/s — and a random rotation of angle ≤ `max_angle_rad`
    /// (uniform on SO(3) once it reaches π). The paper used σ = 5 for the
    /// velocities, which from 5 m above the ground is often unrecoverable.
    Training {
        /// Largest initial rotation from level (the tilt curriculum).
        max_angle_rad: f64,
    },
    /// The paper's evaluation: orientation uniform on SO(3), position,
    /// velocity and body rate uniform in [−1, 1] per axis.
    Evaluation,
}

/// Where the paper's evaluation puts the target: 5 m above the ground.
pub fn default_target() -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -5.0)
}

/// At rest on the ground below `target_ned_m`, level, heading `yaw_rad`:
/// the start of a take-off (the step scenario's, and training's take-off starts).
pub fn on_ground_below(target_ned_m: &Vector3<f64>, yaw_rad: f64) -> BodyState {
    BodyState {
        position_ned_m: Vector3::new(target_ned_m.x, target_ned_m.y, 0.0),
        attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
        ..BodyState::on_ground()
    }
}

/// Whether `contact` ends a flight that may start on the ground: resting
/// there before the first lift-off is no failure, any contact after it is.
/// Marks `airborne_once` while the vehicle flies. The training episodes and
/// `eval tracking` judge take-offs by this one rule.
pub fn touched_down(contact: Contact, airborne_once: &mut bool) -> bool {
    match contact {
        Contact::Airborne => {
            *airborne_once = true;
            false
        }
        Contact::Landed => *airborne_once,
        Contact::Crashed { .. } => true,
    }
}

/// What one step of every vehicle gave.
#[derive(Debug, Clone, Default)]
pub struct StepOutcome {
    /// Reward per vehicle.
    pub reward: Vec<f32>,
    /// The episode ended in failure (terminal: no bootstrap).
    pub failed: Vec<bool>,
    /// The episode ran out of time (bootstrap from `final_obs`).
    pub truncated: Vec<bool>,
    /// Policy input before the automatic reset, for truncated vehicles (`[n][input]`, zeros elsewhere).
    pub final_obs: Vec<f32>,
}

/// A batch of vehicles learning to recover on the motors of one health case.
#[derive(Debug)]
pub struct RecoveryEnv {
    batch: BatchSim,
    map: ActionMap,
    target: Vector3<f64>,
    episode_steps: u32,
    steps: Vec<u32>,
    episodes: u64,
    rng: ChaCha8Rng,
    /// How new episodes start.
    pub initial: InitialStates,
    /// Reward weights.
    pub reward: RewardWeights,
    /// Extra initial yaw rate, uniform in ±this (rad/s): a vehicle that loses
    /// its second motor is already spinning (the 3-motor policy hovers at
    /// ≈ 12.5 rad/s), far outside the σ = 2 rad/s of the plain starts.
    pub extra_yaw_rate_rad_s: f64,
    /// Control periods between an observation and the command it produces
    /// taking effect: 1 models the MAVLink round trip of the daemon (the
    /// override computed from state t acts during the next period).
    pub action_delay_steps: u32,
    /// Share of episodes that start on the ground below the target (a
    /// take-off), the rest in the air as `initial` says.
    pub takeoff_fraction: f64,
    /// Share of the airborne episodes that start from a hover just after
    /// the loss ([`hover_start`]) instead of as `initial` says.
    pub hover_fraction: f64,
    /// Draw each episode's vehicle from this envelope around the airframe
    /// the policy is trained for (`None`: every episode flies that airframe).
    /// The control map keeps believing the nominal airframe, as the daemon does.
    pub vehicle_envelope: Option<propguard_core::envelope::Envelope>,
    /// With a vehicle envelope: the share of training vehicles whose pitch
    /// inertia is at least their roll inertia (the envelope's own: one
    /// half). The three-motor vehicles with Iyy > Ixx are the ones lost
    /// most often (docs/envelope.md); above one half a roll-heavy draw has
    /// its Ixx and Iyy swapped often enough to reach the share.
    pub pitch_heavy_share: f64,
    nominal: Airframe,
    vehicle_rng: ChaCha8Rng,
    pending: Vec<[f64; MOTOR_COUNT]>,
    /// Whether vehicle `i` has been airborne this episode (a take-off start
    /// may rest on the ground until it lifts off; after that, a touch fails).
    airborne_once: Vec<bool>,
    /// Each vehicle's policy memory (layout v1h), cleared at its episode's start.
    memory: Vec<PolicyMemory>,
}

/// The envelope's own share of pitch-heavy vehicles (Iyy ≥ Ixx): draws at
/// this [`RecoveryEnv::pitch_heavy_share`] are left as drawn.
pub const ENVELOPE_PITCH_HEAVY_SHARE: f64 = 0.5;

/// One training vehicle drawn from `envelope` around `nominal`, with Iyy ≥
/// Ixx in `pitch_heavy_share` of the draws ([`RecoveryEnv::pitch_heavy_share`]):
/// a draw on the side the share has too many of has its Ixx and Iyy swapped
/// with the probability that brings it to the share. No extra random
/// number at one half (older runs replay exactly), nor at 0 or 1. `None`
/// if the envelope gives no valid vehicle.
fn training_vehicle(
    envelope: &propguard_core::envelope::Envelope,
    nominal: &Airframe,
    pitch_heavy_share: f64,
    rng: &mut ChaCha8Rng,
) -> Option<Airframe> {
    let (mut vehicle, _) = envelope.draw(nominal, &mut || rng.gen::<f64>()).ok()?;
    let [ixx, iyy, _] = vehicle.inertia_kg_m2;
    let swap = if iyy < ixx {
        2.0 * pitch_heavy_share - 1.0
    } else {
        1.0 - 2.0 * pitch_heavy_share
    };
    if swap >= 1.0 || (swap > 0.0 && rng.gen_bool(swap)) {
        vehicle.inertia_kg_m2.swap(0, 1);
    }
    Some(vehicle)
}

fn truncated_normal(rng: &mut ChaCha8Rng, std: f64) -> f64 {
    loop {
        let v: f64 = rng.sample(StandardNormal);
        if v.abs() <= 3.0 {
            return v * std;
        }
    }
}

fn uniform_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    loop {
        let q: [f64; 4] = std::array::from_fn(|_| rng.sample(StandardNormal));
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if n > 1e-6 {
            return UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        }
    }
}

/// A random initial body state around `target`.
pub fn initial_state(
    initial: InitialStates,
    target: &Vector3<f64>,
    map: &ActionMap,
    rng: &mut ChaCha8Rng,
) -> BodyState {
    let (p, v, w, q) = match initial {
        InitialStates::Evaluation => {
            let mut u = || Vector3::from_fn(|_, _| rng.gen_range(-1.0..=1.0));
            let (p, v, w) = (u(), u(), u());
            (p, v, w, uniform_rotation(rng))
        }
        InitialStates::Training { max_angle_rad } => {
            let p = Vector3::from_fn(|_, _| truncated_normal(rng, 1.0));
            let v = Vector3::from_fn(|_, _| truncated_normal(rng, 1.0));
            let w = Vector3::from_fn(|_, _| truncated_normal(rng, 2.0));
            let q = if max_angle_rad >= std::f64::consts::PI {
                uniform_rotation(rng)
            } else {
                let axis = Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal));
                let angle = rng.gen_range(0.0..=max_angle_rad.max(0.0));
                UnitQuaternion::from_scaled_axis(axis.normalize() * angle)
            };
            (p, v, w, q)
        }
    };
    let mut thrust = [0.0; MOTOR_COUNT];
    for m in map.health().working() {
        thrust[m.index()] = map.base_thrust_n;
    }
    BodyState {
        position_ned_m: target + p,
        velocity_ned_m_s: v,
        attitude: q,
        rate_body_rad_s: w,
        motor_thrust_n: thrust,
    }
}

/// The state a takeover meets: the vehicle hovered on four motors near
/// `target` and has just lost one (its thrust gone, the others still at a
/// four-motor hover), tilted up to 10° and turning as the flight controller
/// left it in the tens of milliseconds before the verdict: position error
/// σ 0.3 m, velocity σ 0.3 m/s, body rates σ 0.5 rad/s (truncated at 3σ).
pub fn hover_start(target: &Vector3<f64>, airframe: &Airframe, rng: &mut ChaCha8Rng) -> BodyState {
    let p = Vector3::from_fn(|_, _| truncated_normal(rng, 0.3));
    let v = Vector3::from_fn(|_, _| truncated_normal(rng, 0.3));
    let w = Vector3::from_fn(|_, _| truncated_normal(rng, 0.5));
    let axis = Vector3::new(rng.sample(StandardNormal), rng.sample(StandardNormal), 0.0);
    let tilt = rng.gen_range(0.0..=10f64.to_radians());
    let yaw = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
    let q = UnitQuaternion::from_scaled_axis(axis.try_normalize(1e-9).unwrap_or(Vector3::x()) * tilt)
        * UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
    BodyState {
        position_ned_m: target + p,
        velocity_ned_m_s: v,
        attitude: q,
        rate_body_rad_s: w,
        motor_thrust_n: [airframe.weight_n() / MOTOR_COUNT as f64; MOTOR_COUNT],
    }
}

impl RecoveryEnv {
    /// `count` vehicles of `airframe` flying on the motors of `health`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        airframe: &Airframe,
        health: MotorHealth,
        action_scale_n: f64,
        count: usize,
        episode_steps: u32,
        initial: InitialStates,
        seed: u64,
    ) -> anyhow::Result<RecoveryEnv> {
        anyhow::ensure!(health.working_count() >= 2, "at least two motors must work");
        let config = SimConfig {
            seed,
            failures: propguard_sitl::Failure::lost_from_start(health),
            ..SimConfig::new(airframe.clone())
        };
        let batch = BatchSim::new(&config, count)?;
        let map = ActionMap::with_scale(airframe, health, action_scale_n);
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
        rng.set_stream(7);
        // Its own stream: runs without an envelope replay exactly as before.
        let mut vehicle_rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
        vehicle_rng.set_stream(8);
        let mut env = RecoveryEnv {
            batch,
            map,
            target: default_target(),
            episode_steps,
            steps: vec![0; count],
            episodes: 0,
            rng,
            initial,
            reward: RewardWeights::default(),
            extra_yaw_rate_rad_s: 0.0,
            action_delay_steps: 0,
            takeoff_fraction: 0.0,
            hover_fraction: 0.0,
            vehicle_envelope: None,
            pitch_heavy_share: ENVELOPE_PITCH_HEAVY_SHARE,
            nominal: airframe.clone(),
            vehicle_rng,
            pending: vec![[0.0; MOTOR_COUNT]; count],
            airborne_once: vec![true; count],
            memory: vec![PolicyMemory::new(0, health.working_count()); count],
        };
        for i in 0..count {
            env.reset(i);
            // Stagger episode clocks so that resets spread over time.
            env.steps[i] = env.rng.gen_range(0..episode_steps.max(1));
        }
        Ok(env)
    }

    /// Start a new episode for vehicle `i` (public so that settings changed
    /// after construction, like the yaw-rate spread, apply from the start).
    pub fn reset(&mut self, i: usize) {
        // No draw at all without take-off starts, so older runs replay exactly.
        let takeoff = self.takeoff_fraction > 0.0 && self.rng.gen_bool(self.takeoff_fraction.min(1.0));
        let mut body = if takeoff {
            let yaw = self.rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
            on_ground_below(&self.target, yaw)
        } else if self.hover_fraction > 0.0 && self.rng.gen_bool(self.hover_fraction.min(1.0)) {
            hover_start(&self.target, &self.nominal, &mut self.rng)
        } else {
            initial_state(self.initial, &self.target, &self.map, &mut self.rng)
        };
        self.airborne_once[i] = !takeoff;
        if self.extra_yaw_rate_rad_s > 0.0 && !takeoff {
            body.rate_body_rad_s.z += self
                .rng
                .gen_range(-self.extra_yaw_rate_rad_s..=self.extra_yaw_rate_rad_s);
        }
        // A delayed command path starts out holding the hover command.
        self.pending[i] = self.map.commands(
            &body.rotation(),
            &body.rate_body_rad_s,
            &vec![0.0; self.map.health().working_count()],
        );
        self.episodes += 1;
        self.memory[i].clear();
        if let Some(envelope) = &self.vehicle_envelope {
            let rng = &mut self.vehicle_rng;
            // The envelope was validated when it was set; a draw that fails
            // keeps the vehicle it had, and the nominal airframe is valid.
            if let Some(vehicle) = training_vehicle(envelope, &self.nominal, self.pitch_heavy_share, rng) {
                let _ = self.batch.set_airframe(i, &vehicle);
            }
        }
        let failures = propguard_sitl::Failure::lost_from_start(self.map.health());
        self.batch.reset_vehicle(i, body, self.episodes, failures);
        // Apply the failures now (t = 0 is due), so the first step already flies without them.
        self.steps[i] = 0;
    }

    /// Restart every episode under the current settings, keeping the
    /// staggered episode clocks (so that resets stay spread over time).
    pub fn restart_keeping_clocks(&mut self) {
        for i in 0..self.len() {
            let clock = self.steps[i];
            self.reset(i);
            self.steps[i] = clock;
        }
    }

    /// Number of vehicles.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether there are no vehicles.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The action map flown.
    pub fn action_map(&self) -> &ActionMap {
        &self.map
    }

    /// Fly the PD inner loop on `error`.
    pub fn set_attitude_error(&mut self, error: propguard_core::control::AttitudeError) {
        self.map.attitude_error = error;
    }

    /// Show the policy `steps` past steps beside the observation (layout v1h;
    /// 0 = layout v1). Takes effect from the next observation; call before training.
    pub fn set_history_steps(&mut self, steps: usize) {
        let k = self.map.health().working_count();
        self.memory.fill(PolicyMemory::new(steps, k));
    }

    /// Length of a policy input.
    pub fn input_len(&self) -> usize {
        self.memory.first().map_or(LAYOUT_V1_LEN, PolicyMemory::input_len)
    }

    /// Episodes started so far.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Layout-v1 observation of vehicle `i` (true state).
    pub fn observation(&self, i: usize) -> ObservationV1 {
        let b = self.batch.body(i);
        ObservationV1::new(
            &b.rotation(),
            &b.position_ned_m,
            &self.target,
            &b.velocity_ned_m_s,
            &b.rate_body_rad_s,
        )
    }

    /// Every vehicle's policy input, `[n][input]` as f32: its observation
    /// (layout v1) and, with a history, its memory. The next [`Self::step`]'s
    /// actions become the memory's newest past step.
    pub fn observe_into(&mut self, out: &mut Vec<f32>) {
        let width = self.input_len();
        out.clear();
        out.resize(self.len() * width, 0.0);
        for (i, row) in out.chunks_exact_mut(width).enumerate() {
            let v1 = self.observation(i).0.map(|v| v as f32);
            self.memory[i].input(&v1, row);
        }
    }

    /// Step every vehicle with `actions` (`[n][working motors]`); resets ended episodes.
    pub fn step(&mut self, actions: &[f32], out: &mut StepOutcome) {
        let n = self.len();
        let k = self.map.health().working_count();
        let commands: Vec<[f64; MOTOR_COUNT]> = (0..n)
            .map(|i| {
                let b = self.batch.body(i);
                self.map
                    .commands(&b.rotation(), &b.rate_body_rad_s, &actions[i * k..(i + 1) * k])
            })
            .collect();
        if self.action_delay_steps > 0 {
            let applied = std::mem::replace(&mut self.pending, commands);
            self.batch.step(&applied);
        } else {
            self.batch.step(&commands);
        }
        out.reward.clear();
        out.failed.clear();
        out.truncated.clear();
        let width = self.input_len();
        out.final_obs.clear();
        out.final_obs.resize(n * width, 0.0);
        for (i, memory) in self.memory.iter_mut().enumerate() {
            memory.record(&actions[i * k..(i + 1) * k]);
        }
        for i in 0..n {
            self.steps[i] += 1;
            let b = self.batch.body(i);
            let err = b.position_ned_m - self.target;
            let failed = touched_down(self.batch.contact[i], &mut self.airborne_once[i])
                || err.norm() > OUT_OF_BOUNDS_M
                || b.rate_body_rad_s.norm() > MAX_RATE_RAD_S;
            let reward = if failed {
                CRASH_PENALTY
            } else {
                let omega = b.rate_body_rad_s.norm();
                let w = &self.reward;
                let cost = w.position_per_m * err.norm()
                    + w.rate_per_rad_s * omega
                    + w.tilt_per_rad * tilt_rad(&b.rotation());
                ALIVE_BONUS - cost as f32
            };
            let truncated = !failed && self.steps[i] >= self.episode_steps;
            if truncated {
                let v1 = self.observation(i).0.map(|v| v as f32);
                self.memory[i].input(&v1, &mut out.final_obs[i * width..(i + 1) * width]);
            }
            out.reward.push(reward);
            out.failed.push(failed);
            out.truncated.push(truncated);
            if failed || truncated {
                self.reset(i);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env_with_takeoffs(fraction: f64) -> RecoveryEnv {
        let airframe = Airframe::resolve("paper").unwrap();
        use propguard_core::motors::Motor;
        let health = MotorHealth::ALL_WORKING
            .with_failed(Motor::M1)
            .with_failed(Motor::M2);
        let scale = 0.5 * airframe.motor_max_thrust_n;
        let initial = InitialStates::Training { max_angle_rad: 0.5 };
        let mut env = RecoveryEnv::new(&airframe, health, scale, 64, 1000, initial, 3).unwrap();
        env.takeoff_fraction = fraction;
        env.restart_keeping_clocks();
        // Every episode at its start, so none is truncated within a test.
        env.steps.fill(0);
        env
    }

    #[test]
    fn training_vehicles_are_pitch_heavy_in_the_share_asked_for() {
        use rand::SeedableRng;
        let paper = Airframe::paper();
        let envelope = propguard_core::envelope::Envelope::DESIGN;
        let share_of = |share: f64| {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let n = 4000;
            let heavy = (0..n)
                .map(|_| training_vehicle(&envelope, &paper, share, &mut rng).unwrap())
                .filter(|v| v.inertia_kg_m2[1] >= v.inertia_kg_m2[0])
                .count();
            heavy as f64 / n as f64
        };
        assert_eq!(share_of(1.0), 1.0);
        assert_eq!(share_of(0.0), 0.0);
        for share in [0.5, 0.8, 0.3] {
            let got = share_of(share);
            assert!((got - share).abs() < 0.03, "asked {share}, drew {got}");
        }
        // At one half the draws are the envelope's own, untouched.
        let mut a = ChaCha8Rng::seed_from_u64(6);
        let mut b = ChaCha8Rng::seed_from_u64(6);
        for _ in 0..100 {
            let drawn = training_vehicle(&envelope, &paper, ENVELOPE_PITCH_HEAVY_SHARE, &mut a).unwrap();
            let plain = envelope.draw(&paper, &mut || b.gen::<f64>()).unwrap().0;
            assert_eq!(drawn, plain);
        }
    }

    #[test]
    fn takeoff_starts_rest_on_the_ground_below_the_target_and_are_not_failures() {
        let mut env = env_with_takeoffs(1.0);
        let mut out = StepOutcome::default();
        for i in 0..env.len() {
            let b = env.batch.body(i);
            assert_eq!(env.batch.contact[i], Contact::Landed);
            assert_eq!(b.position_ned_m, Vector3::new(0.0, 0.0, 0.0));
            assert!(tilt_rad(&b.rotation()) < 1e-6);
        }
        // Least thrust (the weight less 4.5 N): the vehicles stay on the ground, and that is no failure.
        let actions = vec![-1.0f32; env.len() * 2];
        for _ in 0..50 {
            env.step(&actions, &mut out);
            assert!(out.failed.iter().all(|f| !f), "{:?}", out.failed);
        }
        assert!(env.batch.contact.iter().all(|c| *c == Contact::Landed));
    }

    #[test]
    fn a_takeoff_that_comes_back_down_fails() {
        let mut env = env_with_takeoffs(1.0);
        let mut out = StepOutcome::default();
        // Most thrust lifts every vehicle off; least brings them down.
        let up = vec![1.0f32; env.len() * 2];
        for _ in 0..30 {
            env.step(&up, &mut out);
        }
        assert!(env.batch.contact.iter().all(|c| *c == Contact::Airborne));
        let down = vec![-1.0f32; env.len() * 2];
        let mut failed = vec![false; env.len()];
        for _ in 0..300 {
            env.step(&down, &mut out);
            for (seen, now) in failed.iter_mut().zip(&out.failed) {
                *seen |= *now;
            }
        }
        let n = failed.iter().filter(|f| **f).count();
        assert_eq!(n, env.len(), "only {n} of {} came down as failures", env.len());
    }

    #[test]
    fn hover_starts_are_near_level_near_the_target_and_not_yet_spinning() {
        let mut env = env_with_takeoffs(0.0);
        env.hover_fraction = 1.0;
        env.restart_keeping_clocks();
        for i in 0..env.len() {
            let b = env.batch.body(i);
            assert!(tilt_rad(&b.rotation()) <= 10f64.to_radians() + 1e-9);
            assert!((b.position_ned_m - env.target).amax() <= 0.9 + 1e-9);
            assert!(b.rate_body_rad_s.amax() <= 1.5 + 1e-9);
            assert_eq!(env.batch.contact[i], Contact::Airborne);
        }
        // Seen as a policy input: not spinning, a yaw rate well below the 3-motor spin.
        let mut inputs = Vec::new();
        env.observe_into(&mut inputs);
        let w = propguard_core::observation::V1_ANGULAR_VELOCITY;
        assert!(inputs.chunks(18).all(|x| x[w + 2].abs() <= 2.0));
    }

    #[test]
    fn without_takeoff_starts_every_episode_starts_in_the_air() {
        let env = env_with_takeoffs(0.0);
        assert!(env.batch.contact.iter().all(|c| *c == Contact::Airborne));
        let half = env_with_takeoffs(0.5);
        let landed = half
            .batch
            .contact
            .iter()
            .filter(|c| **c == Contact::Landed)
            .count();
        assert!((16..=48).contains(&landed), "{landed} of 64 on the ground");
    }
}
