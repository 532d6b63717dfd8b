//! The decision core fed by the simulator: every evaluation flies the
//! daemon's [`Supervisor`], not a copy of its policy step.
//!
//! [`telemetry_at`] is what the daemon decodes from the SITL's stream at one
//! control tick (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, the position
//! target, armed and landed state): the same numbers, rounded to the f32 of
//! MAVLink, stamped in whole milliseconds. [`CoreFlight::step`] applies a
//! command one control period after the telemetry it answers, as the SITL
//! applies an override (it measures at `t`, flies the override it holds to
//! `t + dt`, and the answer to `t` arrives before `t + dt`); the daemon's
//! `predict_ms` is there for that period. `tests/core_equivalence.rs` flies
//! the daemon over MAVLink against the SITL and replays the flight through
//! this path, so the two cannot drift apart unnoticed.

use std::sync::Arc;

use nalgebra::Vector3;
use propguard_core::detect::{Stage, VehicleTime, Verdict};
use propguard_core::detector::{DetectorInput, FaultDetector};
use propguard_core::motors::{Motor, MotorHealth, MOTOR_COUNT};
use propguard_core::policy::{InferenceError, Policies, PolicyInfo, PolicyModel};
use propguard_core::state::Telemetry;
use propguard_core::supervisor::{Event, Supervisor, SupervisorParams, TickOutput};
use propguard_core::Airframe;
use propguard_sitl::sim::Measurement;
use propguard_sitl::{Contact, Sim};

use crate::onnx::PolicyFile;

/// A detector that names nothing: for the evaluations whose protocol gives
/// the failure (the paper's failure-rate and step scenarios), where the
/// supervisor is told the lost motors with [`Supervisor::assume_lost`].
#[derive(Debug, Clone, Copy)]
pub struct NoDetector {
    stage: Stage,
}

impl Default for NoDetector {
    fn default() -> Self {
        NoDetector {
            stage: Stage::FourToThree,
        }
    }
}

impl FaultDetector for NoDetector {
    fn name(&self) -> &'static str {
        "none"
    }
    fn stage(&self) -> Stage {
        self.stage
    }
    fn update(&mut self, _input: &DetectorInput, _now: VehicleTime) -> Verdict {
        Verdict::idle(self.stage, f64::INFINITY, 1)
    }
    fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.stage = Stage::ThreeToTwo { first_failed };
    }
}

/// A policy file flown through the core's [`PolicyModel`] trait by the
/// trainer's own MLP (the same weights and normalization as the ONNX graph).
#[derive(Debug, Clone)]
pub struct TrainedPolicy {
    file: Arc<PolicyFile>,
    info: PolicyInfo,
}

impl TrainedPolicy {
    /// `file` (read from `path`) as a policy of the core.
    pub fn new(file: Arc<PolicyFile>, path: &std::path::Path) -> anyhow::Result<TrainedPolicy> {
        let info = file.info(path)?;
        Ok(TrainedPolicy { file, info })
    }
}

impl PolicyModel for TrainedPolicy {
    fn info(&self) -> &PolicyInfo {
        &self.info
    }

    fn act(&mut self, obs: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        let a = self.file.act(obs);
        if a.len() != out.len() {
            return Err(InferenceError(format!(
                "{} actions, expected {}",
                a.len(),
                out.len()
            )));
        }
        out.copy_from_slice(&a);
        Ok(())
    }
}

/// `policy` in the slot of its motor count.
pub fn policies_of(policy: Box<dyn PolicyModel>) -> Policies {
    let mut p = Policies::default();
    match policy.info().motors {
        4 => p.four = Some(policy),
        3 => p.three = Some(policy),
        _ => p.two = Some(policy),
    }
    p
}

/// The vehicle time of a simulated instant, as the SITL stamps it (ms).
pub fn vehicle_time(t_s: f64) -> VehicleTime {
    VehicleTime::from_ms((t_s * 1000.0).round() as u64)
}

/// Through MAVLink's f32, as the daemon receives it.
fn wire(v: f64) -> f64 {
    f64::from(v as f32)
}

/// The telemetry the daemon decodes from the SITL's stream for measurement
/// `m`, with the autopilot's position target `target_ned_m`.
pub fn telemetry_at(
    m: &Measurement,
    armed: bool,
    in_air: bool,
    target_ned_m: &Vector3<f64>,
) -> [Telemetry; 4] {
    let t = vehicle_time(m.t_s);
    let q = m.attitude.quaternion();
    let w = &m.rate_body_rad_s;
    let p = &m.position_ned_m;
    let v = &m.velocity_ned_m_s;
    [
        Telemetry::Status {
            armed: Some(armed),
            in_air: Some(in_air),
        },
        Telemetry::PositionTarget {
            position_ned_m: [target_ned_m.x, target_ned_m.y, target_ned_m.z].map(wire),
        },
        Telemetry::Position {
            t,
            position_ned_m: [p.x, p.y, p.z].map(wire),
            velocity_ned_m_s: [v.x, v.y, v.z].map(wire),
        },
        Telemetry::Attitude {
            t,
            q_wxyz: [q.w, q.i, q.j, q.k].map(wire),
            rate_body_rad_s: [w.x, w.y, w.z].map(wire),
        },
    ]
}

/// A supervisor flying a simulated vehicle, one control period a step.
#[derive(Debug)]
pub struct CoreFlight {
    /// The decision core.
    pub supervisor: Supervisor,
    held: Option<[f64; MOTOR_COUNT]>,
    /// Every event the supervisor raised.
    pub events: Vec<Event>,
}

impl CoreFlight {
    /// Fly `policy` on `airframe` with `params`; `detector` judges faults.
    pub fn new(
        airframe: &Airframe,
        params: SupervisorParams,
        detector: Box<dyn FaultDetector>,
        policies: Policies,
    ) -> CoreFlight {
        CoreFlight {
            supervisor: Supervisor::new(airframe.clone(), params, detector, policies),
            held: None,
            events: Vec::new(),
        }
    }

    /// A flight that starts with the failed motors of `health` known lost.
    pub fn with_lost(
        airframe: &Airframe,
        params: SupervisorParams,
        policy: Box<dyn PolicyModel>,
        health: MotorHealth,
    ) -> CoreFlight {
        let mut f = CoreFlight::new(
            airframe,
            params,
            Box::<NoDetector>::default(),
            policies_of(policy),
        );
        f.supervisor.assume_lost(health);
        f
    }

    /// Feed `telemetry` (one tick's samples, attitude last) and tick: the
    /// supervisor's answer, its events kept in [`CoreFlight::events`]. No
    /// tick (and an empty answer) while the samples carry no vehicle time.
    pub fn tick(&mut self, telemetry: &[Telemetry]) -> TickOutput {
        let mut now = None;
        for s in telemetry {
            now = self.supervisor.push(s).or(now);
        }
        let out = match now {
            Some(t) => self.supervisor.tick(t),
            None => TickOutput::default(),
        };
        self.events.extend(out.events.iter().cloned());
        out
    }

    /// One control period: feed `telemetry` (one tick's samples, attitude
    /// last), tick, and return the command that acts from now to the next
    /// tick: the answer to the previous tick (the first tick's own answer at
    /// the very start), or `None` while the supervisor has commanded nothing.
    /// A tick without a command (stale state) leaves the last one held, as
    /// the SITL holds an override until its timeout.
    pub fn step(&mut self, telemetry: &[Telemetry]) -> (Option<[f64; MOTOR_COUNT]>, TickOutput) {
        let out = self.tick(telemetry);
        let answer = out.command.map(|c| c.map(f64::from));
        let acting = self.held.or(answer);
        if answer.is_some() {
            self.held = answer;
        }
        (acting, out)
    }

    /// One control period of `sim`, the autopilot's target `target_ned_m`:
    /// measure, [`CoreFlight::step`] on its telemetry, and fly the physics
    /// with the command acting now (`held`, the last one, while none comes).
    pub fn fly_period(&mut self, sim: &mut Sim, target_ned_m: &Vector3<f64>, held: &mut [f64; MOTOR_COUNT]) {
        let m = sim.measure();
        let airborne = sim.contact() == Contact::Airborne;
        let (acting, _) = self.step(&telemetry_at(&m, true, airborne, target_ned_m));
        *held = acting.unwrap_or(*held);
        sim.step(held);
    }
}
