//! The simulated flights of the detection evaluation, tick by tick.
//!
//! Every flight is its own [`Sim`] (its own seed, wind and per-motor
//! efficiency), 400 Hz physics, 100 Hz telemetry with the default
//! [`SensorNoise`] (attitude 0.5°, gyro 0.02 rad/s, position 2 cm, velocity
//! 3 cm/s), gusts ([`WindConfig`], per flight a mean wind of 0–3 m/s and a
//! gust strength of 0.5–2.5 m/s) and a motor-efficiency mismatch: each
//! motor makes `U(1 − spread, 1 + spread)` of the thrust the airframe says
//! (the airframe's maximum thrust × (1 + spread), then a permanent
//! [`Failure`] with thrust scale `e/(1 + spread)` at t = 0).
//!
//! Who flies:
//! - `fc` (stage 4→3 only): the built-in autopilot takes off from the ground
//!   (to 4–6 m) and flies aggressive manoeuvres every 1.5–4 s from t = 2.5 s:
//!   ±2 m horizontal steps, ±1.5 m vertical steps, ±90° yaw steps and
//!   combinations. The detector sees the autopilot's commands.
//! - `policy`: an ONNX policy ([`PolicyFile`]) flown by the daemon's
//!   decision core ([`crate::fly`]: its target shaping, latency prediction
//!   and policy step, each command acting one control period after the
//!   telemetry it answers) from a hover 5 m up; four motors: ±1 m target steps every 2–4 s; three
//!   motors (stage 3→2): the first motor is lost at t = 0 and the policy
//!   holds the target. The detector sees the policy's commands.
//!
//! The detector's input is the measured body rate and the commands stamped
//! with the measurement's vehicle time, shifted by `misalign_ticks` ticks
//! (positive: commands stamped late), and `airborne` from ground contact;
//! before `detector_on_s` it is fed `airborne = false`. With `sample_loss`,
//! gyro and command samples are lost on their own ([`SampleLoss`]) from a
//! random stream of their own, so a flight is the same flight with and
//! without loss.

use std::sync::Arc;

use nalgebra::Vector3;
use propguard_core::detect::{CommandSample, GyroSample, ResidualInput, VehicleTime};
use propguard_core::motors::{Motor, MotorHealth, MOTOR_COUNT};
use propguard_core::observation::ObservationV1;
use propguard_core::shown_target::TargetShaping;
use propguard_core::supervisor::{AfterFault, SupervisorParams};
use propguard_core::Airframe;
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::fc::{Autopilot, PositionSetpoint};
use propguard_sitl::{BatchSim, BodyState, Contact, Failure, Sim, SimConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::fly::{telemetry_at, CoreFlight, TrainedPolicy};
use crate::onnx::PolicyFile;

/// Stage watched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageKind {
    /// Four motors; one fails.
    FourToThree,
    /// Three motors; the opposite of the first failure fails.
    ThreeToTwo,
}

/// How a motor fails.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LossKind {
    /// All thrust at once.
    Total,
    /// This fraction of the thrust stays.
    Partial(f64),
    /// All thrust, ramped down in 10 steps over this time (s).
    Gradual(f64),
}

/// Who flies the vehicle.
#[derive(Debug, Clone)]
pub enum Pilot {
    /// The built-in flight controller.
    Fc,
    /// An ONNX policy.
    Policy(Arc<PolicyFile>),
}

/// Everything the flights of one campaign share.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The airframe everyone believes in (FC gains, policy map, nominal model).
    pub nominal: Airframe,
    /// Stage.
    pub stage: StageKind,
    /// Pilot.
    pub pilot: Pilot,
    /// Failure kind.
    pub loss: LossKind,
    /// Command stamps shifted by this many 10 ms ticks.
    pub misalign_ticks: i32,
    /// Telemetry loss: each gyro and each command sample is lost with this
    /// probability, on its own; one loss in ten starts a burst of 3 more
    /// (the lossy link of tests/link_faults.rs).
    pub sample_loss: f64,
    /// The real vehicle's inertia relative to the nominal.
    pub inertia_scale: f64,
    /// The real vehicle's motor time constant (s), if not the nominal.
    pub true_lag_s: Option<f64>,
    /// Half-width of the per-motor efficiency spread.
    pub efficiency_spread: f64,
    /// Length of a healthy flight (s).
    pub healthy_flight_s: f64,
    /// The paper's step scenario instead of random manoeuvres (FC only): take
    /// off to 5 m, +1 m step in Y at t = 10 s, the fault at t = 10 s.
    pub paper_step: bool,
    /// Each flight's own real vehicle, drawn from these ranges on top of
    /// `inertia_scale` and `true_lag_s` (training data for detectors that
    /// must not take an unfamiliar vehicle for a fault).
    pub vehicle_spread: Option<VehicleSpread>,
    /// The vehicle flown before the scalings above (`eval detection
    /// --vehicle`): the nominal airframe, one drawn per flight from its
    /// envelope (calibration flights draw their own from the calibration
    /// seed), or a file.
    pub vehicle: crate::vehicle::VehicleSpec,
    /// The setpoints the built-in FC is given in flight.
    pub setpoints: Setpoints,
    /// How a policy pilot's target is shaped (the daemon's ramp and trim;
    /// [`TargetShaping::NONE`] as the datasets of the committed 4→3 model
    /// were flown). The detector sees the observation against the real
    /// target either way.
    pub target_shaping: TargetShaping,
}

/// [`Setpoints::Soak`] and tests/soak.rs: vehicle time of the first setpoint (s) …
pub const SOAK_FIRST_SETPOINT_S: f64 = 15.0;
/// … and between two (s).
pub const SOAK_SETPOINT_EVERY_S: f64 = 20.0;
/// [`Setpoints::Gcs`], [`Setpoints::Soak`] and tests/soak.rs: the box a
/// ground station's setpoints are drawn from, uniformly per axis (north,
/// east, down; m).
pub const GCS_SETPOINT_BOX_NED_M: [(f64, f64); 3] = [(-3.0, 3.0), (-3.0, 3.0), (-7.0, -3.0)];

/// The manoeuvres of an FC flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Setpoints {
    /// Steps along one axis every 1.5–4 s: 2 m horizontal, 1.5 m vertical,
    /// 90° yaw turns, or a step and a turn (the committed datasets).
    #[default]
    Steps,
    /// What a ground station sends: a new position anywhere in a box (x and
    /// y within ±3 m of home, 3–7 m up), every 4–10 s, so up to 6 m
    /// horizontally and 4 m vertically at once (tests/soak.rs flies these,
    /// over MAVLink).
    Gcs,
    /// The ground station's points on the timing tests/soak.rs flies them:
    /// the first at 15 s, from a settled hover, then one every 20 s.
    Soak,
}

impl Setpoints {
    /// The name `--setpoints` takes (clap's, so the two cannot differ).
    pub fn name(self) -> String {
        use clap::ValueEnum;
        // Every variant is a value (none is skipped), so this is never empty.
        self.to_possible_value()
            .map(|v| v.get_name().to_owned())
            .unwrap_or_default()
    }

    /// Refuse `--setpoints gcs|soak` where nothing would fly them: only the
    /// built-in FC takes setpoints, and the paper's step scenario has its own.
    pub fn check(self, fc: bool, paper_step: bool) -> anyhow::Result<()> {
        if self != Setpoints::Steps {
            let name = self.name();
            anyhow::ensure!(
                fc,
                "--setpoints {name} needs --regime fc (a policy flies its own steps)"
            );
            anyhow::ensure!(
                !paper_step,
                "--setpoints {name} and --paper-step exclude each other"
            );
        }
        Ok(())
    }
}

/// Ranges a flight's real vehicle is drawn from, uniformly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSpread {
    /// Inertia relative to the nominal (low, high).
    pub inertia_scale: (f64, f64),
    /// Motor time constant (s) (low, high).
    pub lag_s: (f64, f64),
}

/// Loss of one telemetry stream's samples: independent, and in bursts.
#[derive(Debug, Clone, Copy)]
pub struct SampleLoss {
    probability: f64,
    burst_left: u32,
}

impl SampleLoss {
    /// Probability that a loss starts a burst.
    pub const BURST_PROBABILITY: f64 = 0.1;
    /// Samples more a burst loses.
    pub const BURST: u32 = 3;

    /// Each sample lost with `probability` (clamped to [0, 1]).
    pub fn new(probability: f64) -> SampleLoss {
        SampleLoss {
            probability: probability.clamp(0.0, 1.0),
            burst_left: 0,
        }
    }

    /// Whether the next sample is lost.
    pub fn lost(&mut self, rng: &mut impl Rng) -> bool {
        if self.burst_left > 0 {
            self.burst_left -= 1;
            return true;
        }
        if self.probability > 0.0 && rng.gen_bool(self.probability) {
            if rng.gen_bool(Self::BURST_PROBABILITY) {
                self.burst_left = Self::BURST;
            }
            return true;
        }
        false
    }
}

/// One flight to fly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightSpec {
    /// Seed of everything random in it.
    pub seed: u64,
    /// Flight time (s).
    pub duration_s: f64,
    /// Motor lost first before the flight's own events (stage 3→2).
    pub first_failed: Option<Motor>,
    /// The failure to detect, if any: (time s, motor).
    pub fault: Option<(f64, Motor)>,
    /// The detector is fed from this time on (s).
    pub detector_on_s: f64,
}

/// Step and fault time of the paper's step scenario (s).
pub const PAPER_STEP_S: f64 = 10.0;

/// Time after a fault within which a detection counts (s); later is a miss.
pub const DETECT_WITHIN_S: f64 = 1.0;

/// One telemetry tick.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// Vehicle time.
    pub t: VehicleTime,
    /// The detector's input.
    pub input: ResidualInput,
    /// Commands applied this tick (normalized).
    pub command: [f64; MOTOR_COUNT],
    /// Observation layout v1 against the pilot's current position target.
    pub observation: ObservationV1,
}

impl Scenario {
    /// The real vehicle of the flight with `seed`: nominal with the inertia
    /// and lag mismatch (and the flight's own draw from the vehicle spread)
    /// and the maximum thrust raised by the efficiency spread, all applied to
    /// the `--vehicle` of the seed. An envelope that yields no valid vehicle is an error.
    pub fn true_airframe(&self, seed: u64) -> anyhow::Result<Airframe> {
        let (mut a, _) = self.vehicle.vehicle(&self.nominal, seed, 0)?;
        a.inertia_kg_m2 = a.inertia_kg_m2.map(|i| i * self.inertia_scale);
        if let Some(l) = self.true_lag_s {
            a.motor_time_constant_s = l;
        }
        if let Some(spread) = self.vehicle_spread {
            // Its own stream: the flight's other draws stay as without a spread.
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_EED0_F7E4_1C1E);
            let (lo, hi) = spread.inertia_scale;
            let scale = rng.gen_range(lo..=hi);
            a.inertia_kg_m2 = a.inertia_kg_m2.map(|i| i * scale);
            let (lo, hi) = spread.lag_s;
            a.motor_time_constant_s = rng.gen_range(lo..=hi);
        }
        a.motor_max_thrust_n *= 1.0 + self.efficiency_spread;
        Ok(a)
    }

    /// The flight specs of a set: `failures` failure flights and enough
    /// healthy ones for `healthy_hours`, all from `seed`.
    pub fn specs(&self, seed: u64, failures: usize, healthy_hours: f64) -> Vec<FlightSpec> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x00DE_7EC7);
        let mut out = Vec::new();
        let (fault_from, fault_to, on_s) = match (&self.pilot, self.stage) {
            (Pilot::Fc, _) => (3.0, 12.0, 0.0),
            (Pilot::Policy(_), StageKind::FourToThree) => (2.0, 10.0, 1.0),
            (Pilot::Policy(_), StageKind::ThreeToTwo) => (4.0, 12.0, 3.0),
        };
        let first = |rng: &mut ChaCha8Rng| match self.stage {
            StageKind::FourToThree => None,
            StageKind::ThreeToTwo => Some(Motor::ALL[rng.gen_range(0..MOTOR_COUNT)]),
        };
        for i in 0..failures {
            let first_failed = first(&mut rng);
            let t = rng.gen_range(fault_from..fault_to);
            let t = if self.paper_step { PAPER_STEP_S } else { t };
            let motor =
                first_failed.map_or_else(|| Motor::ALL[rng.gen_range(0..MOTOR_COUNT)], Motor::opposite);
            out.push(FlightSpec {
                seed: BatchSim::vehicle_seed(seed, i),
                duration_s: t + DETECT_WITHIN_S + 0.05,
                first_failed,
                fault: Some((t, motor)),
                detector_on_s: on_s,
            });
        }
        let healthy = (healthy_hours * 3600.0 / self.healthy_flight_s).ceil() as usize;
        for i in 0..healthy {
            out.push(FlightSpec {
                seed: BatchSim::vehicle_seed(seed, failures + i),
                duration_s: self.healthy_flight_s,
                first_failed: first(&mut rng),
                fault: None,
                detector_on_s: on_s,
            });
        }
        out
    }

    /// Healthy four-motor flights under the FC from which the model is identified.
    pub fn identification_specs(&self, seed: u64, flights: usize) -> Vec<FlightSpec> {
        (0..flights)
            .map(|i| FlightSpec {
                seed: BatchSim::vehicle_seed(seed ^ 0x1D, i),
                duration_s: self.healthy_flight_s,
                first_failed: None,
                fault: None,
                detector_on_s: 0.0,
            })
            .collect()
    }

    /// Fly `spec`, calling `observe` every tick until it returns false or the
    /// flight ends (time up, crash). `pilot` overrides the scenario's.
    pub fn fly(
        &self,
        spec: &FlightSpec,
        pilot: &Pilot,
        mut observe: impl FnMut(&Tick) -> bool,
    ) -> anyhow::Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0xF11E);
        let truth = self.true_airframe(spec.seed)?;
        let spread = self.efficiency_spread;
        let mut failures: Vec<Failure> = Motor::ALL
            .iter()
            .map(|&motor| Failure {
                t_s: 0.0,
                motor,
                thrust_scale: rng.gen_range(1.0 - spread..=1.0 + spread) / (1.0 + spread),
            })
            .collect();
        if let Some(m) = spec.first_failed {
            failures.push(Failure {
                t_s: 0.0,
                motor: m,
                thrust_scale: 0.0,
            });
        }
        if let Some((t_s, motor)) = spec.fault {
            match self.loss {
                LossKind::Total => failures.push(Failure {
                    t_s,
                    motor,
                    thrust_scale: 0.0,
                }),
                LossKind::Partial(keep) => failures.push(Failure {
                    t_s,
                    motor,
                    thrust_scale: keep,
                }),
                LossKind::Gradual(over_s) => {
                    for j in 1..=10 {
                        let f = j as f64 / 10.0;
                        failures.push(Failure {
                            t_s: t_s + over_s * (f - 0.1),
                            motor,
                            thrust_scale: 1.0 - f,
                        })
                    }
                }
            }
        }
        let heading = rng.gen_range(0.0..std::f64::consts::TAU);
        let speed = rng.gen_range(0.0..3.0);
        let wind = WindConfig {
            mean_ned_m_s: Vector3::new(speed * heading.cos(), speed * heading.sin(), 0.0),
            gust_std_m_s: rng.gen_range(0.5..2.5),
            gust_time_s: 1.0,
        };
        let config = SimConfig {
            seed: spec.seed,
            noise: Some(SensorNoise::default()),
            wind: Some(wind),
            failures,
            ..SimConfig::new(truth)
        };
        let mut sim = Sim::new(config)?;
        let ticks = (spec.duration_s * 100.0).round() as usize;
        let misalign_us = i64::from(self.misalign_ticks) * 10_000;
        let mut loss_rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x1055);
        let mut gyro_loss = SampleLoss::new(self.sample_loss);
        let mut command_loss = SampleLoss::new(self.sample_loss);
        let mut emit = |sim: &Sim,
                        m: &propguard_sitl::sim::Measurement,
                        target: &Vector3<f64>,
                        command: [f64; MOTOR_COUNT]| {
            let t = VehicleTime::from_us((m.t_s * 1e6).round() as u64);
            let on = m.t_s >= spec.detector_on_s - 1e-9;
            let stamp = (t.as_us() as i64 + misalign_us).max(0) as u64;
            let q = m.attitude.quaternion();
            let gyro_lost = gyro_loss.lost(&mut loss_rng);
            let command_lost = command_loss.lost(&mut loss_rng);
            let input = ResidualInput {
                gyro: (!gyro_lost).then_some(GyroSample {
                    t,
                    rate_body_rad_s: m.rate_body_rad_s.into(),
                }),
                command: (!command_lost).then_some(CommandSample {
                    t: VehicleTime::from_us(stamp),
                    command,
                }),
                attitude: Some([q.w, q.i, q.j, q.k]),
                airborne: on && sim.contact() == Contact::Airborne,
            };
            let observation = ObservationV1::new(
                m.attitude.to_rotation_matrix().matrix(),
                &m.position_ned_m,
                target,
                &m.velocity_ned_m_s,
                &m.rate_body_rad_s,
            );
            observe(&Tick {
                t,
                input,
                command,
                observation,
            })
        };
        match pilot {
            Pilot::Fc => {
                let mut ap = Autopilot::new(&self.nominal, sim.control_dt_s());
                let m0 = sim.measure();
                ap.update(&m0, true);
                ap.arm(&m0).map_err(|e| anyhow::anyhow!("arm: {e}"))?;
                let altitude = if self.paper_step {
                    5.0
                } else {
                    rng.gen_range(4.0..6.0)
                };
                ap.takeoff(altitude)
                    .map_err(|e| anyhow::anyhow!("takeoff: {e}"))?;
                let mut target = Vector3::new(0.0, 0.0, -altitude);
                let mut yaw = ap.position_target().yaw_rad;
                let mut next_s = match (self.paper_step, self.setpoints) {
                    (true, _) => PAPER_STEP_S,
                    (false, Setpoints::Soak) => SOAK_FIRST_SETPOINT_S,
                    (false, _) => rng.gen_range(2.5..4.0),
                };
                let mut m = m0;
                for k in 0..ticks {
                    if k > 0 {
                        m = sim.measure();
                    }
                    if sim.contact().is_crashed() {
                        break;
                    }
                    if m.t_s >= next_s {
                        if self.paper_step {
                            target.y += 1.0;
                            next_s = f64::INFINITY;
                        } else if self.setpoints != Setpoints::Steps {
                            let [n, e, d] = GCS_SETPOINT_BOX_NED_M;
                            target = Vector3::new(
                                rng.gen_range(n.0..n.1),
                                rng.gen_range(e.0..e.1),
                                rng.gen_range(d.0..d.1),
                            );
                        } else {
                            manoeuvre(&mut rng, &mut target, &mut yaw);
                        }
                        // Refused only on the ground or disarmed: then the flight goes on as it is.
                        let _ = ap.set_position_target(PositionSetpoint {
                            position_ned_m: target,
                            yaw_rad: yaw,
                        });
                        next_s += match self.setpoints {
                            Setpoints::Steps => rng.gen_range(1.5..4.0),
                            Setpoints::Gcs => rng.gen_range(4.0..10.0),
                            Setpoints::Soak => SOAK_SETPOINT_EVERY_S,
                        };
                    }
                    let command = ap.update(&m, sim.contact() == Contact::Landed);
                    let target = ap.position_target().position_ned_m;
                    if !emit(&sim, &m, &target, command) {
                        break;
                    }
                    sim.step(&command);
                }
            }
            Pilot::Policy(policy) => {
                let health = spec.first_failed.map_or(MotorHealth::ALL_WORKING, |m| {
                    MotorHealth::ALL_WORKING.with_failed(m)
                });
                // The case must map onto the policy's (an error, not a panic, if not).
                policy.action_map(&self.nominal, health)?;
                let trained = TrainedPolicy::new(policy.clone(), std::path::Path::new("policy"))?;
                let home = Vector3::new(0.0, 0.0, -5.0);
                let start = home + Vector3::new(rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5), 0.0);
                let hover_n = self.nominal.weight_n() / health.working_count() as f64;
                sim.set_state(BodyState::hovering(start, hover_n));
                let mut target = home;
                // The daemon's decision core flies the policy (crate::fly),
                // following the target as a ground station moves it.
                let params = SupervisorParams {
                    after_fault: AfterFault::Follow,
                    shaping: self.target_shaping,
                    ..SupervisorParams::default()
                };
                let mut flight = CoreFlight::with_lost(&self.nominal, params, Box::new(trained), health);
                let mut command = [0.0; MOTOR_COUNT];
                let steps = health.working_count() == MOTOR_COUNT;
                let mut next_s = rng.gen_range(2.0..4.0);
                for _ in 0..ticks {
                    let m = sim.measure();
                    let airborne = sim.contact() == Contact::Airborne;
                    if !airborne {
                        break;
                    }
                    if steps && m.t_s >= next_s {
                        let axis = rng.gen_range(0..3);
                        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                        target = home;
                        target[axis] += sign;
                        next_s += rng.gen_range(2.0..4.0);
                    }
                    let (acting, _) = flight.step(&telemetry_at(&m, true, airborne, &target));
                    command = acting.unwrap_or(command);
                    if !emit(&sim, &m, &target, command) {
                        break;
                    }
                    sim.step(&command);
                }
            }
        }
        Ok(())
    }
}

/// A new aggressive setpoint: a ±2 m horizontal step, a ±1.5 m vertical
/// step, a ±90° yaw step, or a horizontal step with a yaw step, inside a
/// ±6 m box between 2.5 m and 8 m of altitude.
fn manoeuvre(rng: &mut ChaCha8Rng, target: &mut Vector3<f64>, yaw: &mut f64) {
    let sign = |rng: &mut ChaCha8Rng| if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
    let roll = rng.gen_range(0.0..1.0);
    let horizontal = |rng: &mut ChaCha8Rng, target: &mut Vector3<f64>| {
        let axis = rng.gen_range(0..2);
        let mut step = 2.0 * sign(rng);
        if (target[axis] + step).abs() > 6.0 {
            step = -step;
        }
        target[axis] += step;
    };
    let turn = |rng: &mut ChaCha8Rng, yaw: &mut f64| {
        *yaw = (*yaw + sign(rng) * std::f64::consts::FRAC_PI_2 + std::f64::consts::PI)
            .rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
    };
    if roll < 0.4 {
        horizontal(rng, target);
    } else if roll < 0.6 {
        let mut step = 1.5 * sign(rng);
        let altitude = -target.z + step;
        if !(2.5..=8.0).contains(&altitude) {
            step = -step;
        }
        target.z -= step;
    } else if roll < 0.85 {
        turn(rng, yaw);
    } else {
        horizontal(rng, target);
        turn(rng, yaw);
    }
}
