//! One simulated vehicle: the physics step at a fixed rate, driven by motor
//! commands held for one control period, with failures, wind and noisy
//! measurements.
//!
//! Time is counted in physics steps (an integer), so vehicle time never
//! drifts; `time_s()` is `steps × dt`.

use nalgebra::Vector3;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::Airframe;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::disturbance::{gaussian3, noisy_attitude, step_wind, SensorNoise, WindConfig};
use crate::failure::{Failure, FailureSchedule};
use crate::physics::{self, BodyState, Contact, PhysicsParams};

/// How to build a simulation.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// The vehicle.
    pub airframe: Airframe,
    /// Physics rate (Hz), ≥ 400 and a multiple of the control rate.
    pub physics_hz: u32,
    /// Control rate (Hz): commands are held for one control period.
    pub control_hz: u32,
    /// Seed of every random process (wind, noise).
    pub seed: u64,
    /// Measurement noise; `None` = perfect sensors.
    pub noise: Option<SensorNoise>,
    /// Wind; `None` = still air.
    pub wind: Option<WindConfig>,
    /// Failures to inject.
    pub failures: Vec<Failure>,
}

impl SimConfig {
    /// 400 Hz physics, 100 Hz control, no noise, no wind, no failures.
    pub fn new(airframe: Airframe) -> SimConfig {
        SimConfig {
            airframe,
            physics_hz: 400,
            control_hz: 100,
            seed: 0,
            noise: None,
            wind: None,
            failures: vec![],
        }
    }
}

/// A configuration that cannot be simulated.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Bad airframe.
    #[error(transparent)]
    Airframe(#[from] propguard_core::AirframeError),
    /// Bad rates.
    #[error("physics_hz = {physics_hz}, control_hz = {control_hz}: physics must run at ≥ 400 Hz and at a whole multiple of the control rate")]
    Rates {
        /// Physics rate asked for.
        physics_hz: u32,
        /// Control rate asked for.
        control_hz: u32,
    },
    /// Bad wind.
    #[error("wind: gust_time_s must be > 0 and gust_std_m_s ≥ 0")]
    Wind,
}

/// What the vehicle's sensors report (noisy if noise is configured).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Vehicle time (s).
    pub t_s: f64,
    /// Attitude, body → world.
    pub attitude: nalgebra::UnitQuaternion<f64>,
    /// Body rate FRD (rad/s).
    pub rate_body_rad_s: Vector3<f64>,
    /// Position NED (m).
    pub position_ned_m: Vector3<f64>,
    /// Velocity NED (m/s).
    pub velocity_ned_m_s: Vector3<f64>,
}

/// The parts of a simulation every vehicle of a batch shares.
#[derive(Debug, Clone)]
pub(crate) struct Shared {
    pub(crate) params: PhysicsParams,
    pub(crate) physics_hz: f64,
    pub(crate) substeps: u32,
    pub(crate) control_dt_s: f64,
    pub(crate) noise: Option<SensorNoise>,
    pub(crate) wind: Option<WindConfig>,
}

impl Shared {
    pub(crate) fn new(config: &SimConfig) -> Result<Shared, SimError> {
        config.airframe.validate()?;
        let (physics_hz, control_hz) = (config.physics_hz, config.control_hz);
        if control_hz == 0 || physics_hz < 400 || physics_hz % control_hz != 0 {
            return Err(SimError::Rates {
                physics_hz,
                control_hz,
            });
        }
        if let Some(w) = &config.wind {
            if !(w.gust_time_s > 0.0 && w.gust_std_m_s >= 0.0 && w.mean_ned_m_s.iter().all(|v| v.is_finite()))
            {
                return Err(SimError::Wind);
            }
        }
        Ok(Shared {
            params: PhysicsParams::new(&config.airframe, f64::from(physics_hz)),
            physics_hz: f64::from(physics_hz),
            substeps: physics_hz / control_hz,
            control_dt_s: 1.0 / f64::from(control_hz),
            noise: config.noise,
            wind: config.wind,
        })
    }
}

/// Commands on their way to the motors: the command latency, in physics
/// steps. Empty until the first command, which fills it (a vehicle put in a
/// state starts with the motors already at that command).
#[derive(Debug, Clone, Default)]
pub(crate) struct CommandDelay {
    queue: std::collections::VecDeque<[f64; MOTOR_COUNT]>,
}

impl CommandDelay {
    /// Send `command` and return the one that reaches the motors now.
    fn pass(&mut self, command: &[f64; MOTOR_COUNT], steps: usize) -> [f64; MOTOR_COUNT] {
        if steps == 0 {
            return *command;
        }
        if self.queue.is_empty() {
            self.queue.extend(std::iter::repeat_n(*command, steps));
        }
        self.queue.push_back(*command);
        self.queue.pop_front().unwrap_or(*command)
    }
}

/// Everything of one vehicle besides its body state.
#[derive(Debug, Clone)]
pub(crate) struct Extras {
    /// This vehicle's physics (a batch's vehicles may differ).
    pub(crate) params: PhysicsParams,
    pub(crate) delay: CommandDelay,
    pub(crate) health_scale: [f64; MOTOR_COUNT],
    pub(crate) failures: FailureSchedule,
    pub(crate) gust_ned_m_s: Vector3<f64>,
    pub(crate) wind_ned_m_s: Vector3<f64>,
    pub(crate) wind_rng: ChaCha8Rng,
    pub(crate) sensor_rng: ChaCha8Rng,
}

impl Extras {
    pub(crate) fn new(shared: &Shared, seed: u64, failures: Vec<Failure>) -> Extras {
        let mut wind_rng = ChaCha8Rng::seed_from_u64(seed);
        wind_rng.set_stream(1);
        let mut sensor_rng = ChaCha8Rng::seed_from_u64(seed);
        sensor_rng.set_stream(2);
        let mean = shared.wind.map_or(Vector3::zeros(), |w| w.mean_ned_m_s);
        Extras {
            params: shared.params.clone(),
            delay: CommandDelay::default(),
            health_scale: [1.0; MOTOR_COUNT],
            failures: FailureSchedule::new(failures),
            gust_ned_m_s: Vector3::zeros(),
            wind_ned_m_s: mean,
            wind_rng,
            sensor_rng,
        }
    }

    pub(crate) fn health(&self) -> MotorHealth {
        let mask = (0..MOTOR_COUNT)
            .filter(|&i| self.health_scale[i] > 0.0)
            .fold(0u8, |m, i| m | 1 << i);
        MotorHealth::from_mask(mask).unwrap_or_default()
    }
}

/// Advance one vehicle by one physics step, holding `command`. The wind
/// changes at the start of each control period. `steps` is the physics-step
/// counter (vehicle time = steps × dt). Returns a failure applied in this step.
pub(crate) fn substep(
    shared: &Shared,
    body: &mut BodyState,
    contact: &mut Contact,
    extras: &mut Extras,
    steps: &mut u64,
    command: &[f64; MOTOR_COUNT],
) -> Option<Failure> {
    if let Some(w) = &shared.wind {
        if steps.is_multiple_of(u64::from(shared.substeps)) {
            extras.wind_ned_m_s = step_wind(
                w,
                &mut extras.gust_ned_m_s,
                shared.control_dt_s,
                &mut extras.wind_rng,
            );
        }
    }
    *steps += 1;
    let t_s = *steps as f64 * shared.params.dt_s;
    let applied = extras.failures.apply_due(t_s, &mut extras.health_scale);
    let acting = extras.delay.pass(command, extras.params.latency_steps);
    physics::step(
        &extras.params,
        body,
        contact,
        &acting,
        &extras.health_scale,
        &extras.wind_ned_m_s,
        t_s,
    );
    applied
}

/// Advance one vehicle by one control period (all its physics steps).
/// Returns the last failure applied in this period, if any.
pub(crate) fn advance(
    shared: &Shared,
    body: &mut BodyState,
    contact: &mut Contact,
    extras: &mut Extras,
    steps: &mut u64,
    command: &[f64; MOTOR_COUNT],
) -> Option<Failure> {
    let mut applied = None;
    for _ in 0..shared.substeps {
        applied = substep(shared, body, contact, extras, steps, command).or(applied);
    }
    applied
}

/// Sensor readings of `body` at `t_s`, with noise when configured.
pub(crate) fn measure(shared: &Shared, body: &BodyState, extras: &mut Extras, t_s: f64) -> Measurement {
    let exact = Measurement {
        t_s,
        attitude: body.attitude,
        rate_body_rad_s: body.rate_body_rad_s,
        position_ned_m: body.position_ned_m,
        velocity_ned_m_s: body.velocity_ned_m_s,
    };
    let Some(n) = &shared.noise else { return exact };
    let rng = &mut extras.sensor_rng;
    Measurement {
        attitude: noisy_attitude(&exact.attitude, n.attitude_rad, rng),
        rate_body_rad_s: exact.rate_body_rad_s + gaussian3(rng, n.rate_rad_s),
        position_ned_m: exact.position_ned_m + gaussian3(rng, n.position_m),
        velocity_ned_m_s: exact.velocity_ned_m_s + gaussian3(rng, n.velocity_m_s),
        t_s,
    }
}

/// One simulated vehicle.
#[derive(Debug, Clone)]
pub struct Sim {
    shared: Shared,
    airframe: Airframe,
    body: BodyState,
    contact: Contact,
    extras: Extras,
    steps: u64,
    last_command: [f64; MOTOR_COUNT],
}

impl Sim {
    /// A vehicle resting on the ground at the origin.
    pub fn new(config: SimConfig) -> Result<Sim, SimError> {
        let shared = Shared::new(&config)?;
        let extras = Extras::new(&shared, config.seed, config.failures);
        Ok(Sim {
            shared,
            airframe: config.airframe,
            body: BodyState::on_ground(),
            contact: Contact::Landed,
            extras,
            steps: 0,
            last_command: [0.0; MOTOR_COUNT],
        })
    }

    /// Put the vehicle in `body`, airborne unless it is on the ground.
    pub fn set_state(&mut self, body: BodyState) {
        self.contact = if body.position_ned_m.z >= 0.0 {
            Contact::Landed
        } else {
            Contact::Airborne
        };
        self.body = body;
        self.extras.delay = CommandDelay::default();
    }

    /// Schedule a failure (e.g. from MAV_CMD_INJECT_FAILURE).
    pub fn inject(&mut self, failure: Failure) {
        self.extras.failures.push(failure);
    }

    /// Advance one control period with `command` (normalized thrust per motor,
    /// clamped into [0, 1]; NaN is treated as 0). Returns a failure that happened.
    pub fn step(&mut self, command: &[f64; MOTOR_COUNT]) -> Option<Failure> {
        self.last_command = command.map(physics::sanitize_command);
        advance(
            &self.shared,
            &mut self.body,
            &mut self.contact,
            &mut self.extras,
            &mut self.steps,
            command,
        )
    }

    /// Advance one physics step only (for per-step truth logs); `step` is
    /// the same as `substeps` of these.
    pub fn physics_step(&mut self, command: &[f64; MOTOR_COUNT]) -> Option<Failure> {
        self.last_command = command.map(physics::sanitize_command);
        substep(
            &self.shared,
            &mut self.body,
            &mut self.contact,
            &mut self.extras,
            &mut self.steps,
            command,
        )
    }

    /// Physics steps per control period.
    pub fn substeps(&self) -> u32 {
        self.shared.substeps
    }

    /// Sensor readings now (noisy when configured; draws from the sensor stream).
    pub fn measure(&mut self) -> Measurement {
        let t_s = self.time_s();
        measure(&self.shared, &self.body, &mut self.extras, t_s)
    }

    /// True state.
    pub fn state(&self) -> &BodyState {
        &self.body
    }

    /// Ground contact.
    pub fn contact(&self) -> Contact {
        self.contact
    }

    /// Vehicle time (s).
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.shared.params.dt_s
    }

    /// Physics steps taken.
    pub fn physics_steps(&self) -> u64 {
        self.steps
    }

    /// Control period (s).
    pub fn control_dt_s(&self) -> f64 {
        self.shared.control_dt_s
    }

    /// The airframe simulated.
    pub fn airframe(&self) -> &Airframe {
        &self.airframe
    }

    /// Which motors still make thrust.
    pub fn health(&self) -> MotorHealth {
        self.extras.health()
    }

    /// Fraction of thrust each motor still makes.
    pub fn health_scale(&self) -> [f64; MOTOR_COUNT] {
        self.extras.health_scale
    }

    /// Thrust each motor makes now (N), after failures.
    pub fn produced_thrust_n(&self) -> [f64; MOTOR_COUNT] {
        physics::produced_thrust_n(&self.body, &self.extras.health_scale)
    }

    /// The last command applied (sanitized).
    pub fn last_command(&self) -> [f64; MOTOR_COUNT] {
        self.last_command
    }

    /// The wind now (NED, m/s).
    pub fn wind_ned_m_s(&self) -> Vector3<f64> {
        self.extras.wind_ned_m_s
    }
}
