//! The supervisor: an explicit state machine over motor health, and the
//! per-tick decision (detector → transition → policy → motor commands).
//!
//! ```text
//! Monitoring(4) ──fault Mk──► Engaged(3, Mk) ──fault opposite──► Engaged(2, pair)
//!      │  (engage = always, airborne)                                │
//!      └────────────► Engaged(4)         any: model error ──► Released(reason)
//! ```
//! Synchronous and deterministic: time is the vehicle time passed to
//! [`Supervisor::tick`]. Promises: stale state never feeds the detector or a
//! policy, and produces no command (the autopilot's override timeout then
//! takes the motors back); every command is finite and in [0, 1] (else the
//! core releases the motors and says why); each transition is one [`Event`].
//!
//! Besides the detector, the autopilot itself may say a motor is gone: a
//! motor it reports stopped ([`Telemetry::MotorOutputs`]`::stopped`, PX4's
//! output below its PWM minimum) for [`STOPPED_REPORTS`] consecutive reports
//! while airborne, with another motor still running, is a fault of detector
//! `autopilot-output`. With `engage = never` faults are only reported. A
//! second fault that no loaded policy serves is reported (`Unserved`) and
//! the 3-motor policy flies on: the autopilot could not fly that vehicle.

use nalgebra::Vector3;

use crate::actuation::ActionMap;
use crate::detect::{CommandSample, GyroSample, Identified, ResidualInput, VehicleTime, Verdict};
use crate::detector::{DetectorInput, FaultDetector};
use crate::model_based::{ModelBased, ModelBasedGains};
use crate::motors::{Motor, MotorHealth, MOTOR_COUNT};
use crate::observation::{ObservationV1, PolicyMemory};
use crate::policy::{self, Policies, StepError};
use crate::resume::{Engagement, ResumeRefusal};
use crate::shown_target::{ShownTarget, TargetShaping};
use crate::state::{Staleness, StateAssembler, Telemetry, VehicleState};
use crate::Airframe;

#[cfg(test)]
mod tests;

/// When the supervisor takes the motors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum EngageMode {
    /// The flight controller flies until a fault is confirmed (default).
    OnFault,
    /// The paper's mode: the 4-motor policy flies from take-off.
    Always,
    /// Detect and alert only; never command the motors and load no policy
    /// (PX4 ≥ 1.14 takes no motor override over MAVLink).
    Never,
}

/// What the supervisor flies towards once it has the motors after a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AfterFault {
    /// Hold the autopilot's last position target (or the position at takeover).
    Hold,
    /// Descend at the landing speed and cut the motors on the ground.
    Land,
    /// Keep following the autopilot's position target as it changes.
    Follow,
}

/// A name that is none of an enum's values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{found}` is not one of {expected:?}")]
pub struct UnknownName {
    /// What was given.
    pub found: String,
    /// The names there are.
    pub expected: &'static [&'static str],
}

macro_rules! named {
    ($t:ty { $($v:ident = $n:literal),+ $(,)? }) => {
        impl $t {
            /// Every value's name, as in the TOML config and on the command line.
            pub const NAMES: &'static [&'static str] = &[$($n),+];
            /// The value's name.
            pub fn name(self) -> &'static str {
                match self { $(Self::$v => $n),+ }
            }
        }
        impl std::str::FromStr for $t {
            type Err = UnknownName;
            fn from_str(s: &str) -> Result<Self, UnknownName> {
                match s {
                    $($n => Ok(Self::$v),)+
                    _ => Err(UnknownName { found: s.into(), expected: Self::NAMES }),
                }
            }
        }
    };
}
named!(EngageMode { OnFault = "on-fault", Always = "always", Never = "never" });
named!(AfterFault { Hold = "hold", Land = "land", Follow = "follow" });
named!(Controller { Ppo = "ppo", ModelBased = "model-based" });

/// What flies a vehicle that has lost a motor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Controller {
    /// The PPO policies (ONNX), through their PD inner loop and allotment.
    #[default]
    Ppo,
    /// The model-based controller ([`crate::model_based`]); the 4-motor
    /// case (`engage = always`) is still the 4-motor policy's.
    ModelBased,
}

/// What the supervisor is told at start (the daemon's `[supervisor]`
/// section converts into this; evaluations build it directly).
#[derive(Debug, Clone, PartialEq)]
pub struct SupervisorParams {
    /// When to take the motors.
    pub engage: EngageMode,
    /// What to fly towards after a fault.
    pub after_fault: AfterFault,
    /// A state older than this (vehicle ms) is stale and never used.
    pub stale_after_ms: u64,
    /// `always` mode takes over above this height (m).
    pub always_engage_height_m: f64,
    /// Landing descent speed (m/s).
    pub land_speed_m_s: f64,
    /// Latency compensation (vehicle ms): a command computed from the state
    /// at `t` reaches the motors one control period later, so the policy is
    /// shown the state predicted this far ahead. 0 disables it.
    pub predict_ms: u64,
    /// How a policy's target is shaped (ramp, trim, two-motor boost).
    pub shaping: TargetShaping,
    /// What flies three and two motors.
    pub controller: Controller,
}

impl Default for SupervisorParams {
    /// The daemon's defaults.
    fn default() -> Self {
        SupervisorParams {
            engage: EngageMode::OnFault,
            after_fault: AfterFault::Hold,
            stale_after_ms: 50,
            always_engage_height_m: 1.0,
            land_speed_m_s: 0.5,
            predict_ms: 10,
            shaping: TargetShaping::DEFAULT,
            controller: Controller::Ppo,
        }
    }
}

/// Consecutive motor-output reports of a stopped motor that confirm its loss.
pub const STOPPED_REPORTS: u32 = 2;
/// Height above which the detector runs (m): below it ground contact is not in the model.
const MIN_DETECT_HEIGHT_M: f64 = 0.3;
/// `after_fault = land`: below this height (m) the descent slows down …
const LAND_SLOW_BELOW_M: f64 = 0.6;
/// … to this fraction of `supervisor.land_speed_m_s`.
const LAND_SLOW_FACTOR: f64 = 0.2;
/// `after_fault = land`: the descent slows further this high (m), just above the ground, …
const LAND_FLOOR_M: f64 = 0.025;
/// … to a creep (m/s) …
const LAND_CREEP_M_S: f64 = 0.02;
/// … that ends this far (m) below the ground (z down).
const LAND_CREEP_LIMIT_M: f64 = 0.03;
/// `after_fault = land`: the motors are cut, for good, once the vehicle is
/// below this height (m) …
const LAND_CUT_HEIGHT_M: f64 = 0.05;
/// … would meet the ground slower than this (m/s) in free fall from there
/// (the SITL, like a landing gear, takes 1 m/s) …
const LAND_CUT_IMPACT_M_S: f64 = 0.9;
/// … and is tilted less than this (rad) with the tilt not growing. On three
/// motors it spins at ~12 rad/s and wobbles between ~12° and ~39° of tilt
/// once a turn, a touchdown tilted past 30° tips it over, and the fall takes
/// ~0.1 s (a fifth of a turn): cut on the way down to the turn's least tilt,
/// it touches down within a few degrees of it. (Flown, a cut at 18° with the
/// tilt growing met the ground at 30.2°.)
const LAND_CUT_TILT_RAD: f64 = 0.42;
/// Longest time step the target shaping takes at once (s): a gap in the
/// state (stale ticks) is not integrated as if the error had lasted through
/// it, nor ramped as if the policy had flown it.
const MAX_SHAPING_STEP_S: f64 = 0.05;

/// Supervisor state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// The autopilot flies; detectors watch.
    Monitoring,
    /// The daemon flies the motors of `health`.
    Engaged {
        /// Working motors.
        health: MotorHealth,
        /// Since when.
        since: VehicleTime,
    },
    /// The daemon stopped overriding for good (its own failure); the autopilot has the motors.
    Released,
}

impl Mode {
    /// Short name for logs.
    pub fn name(&self) -> String {
        match self {
            Mode::Monitoring => "monitoring(4)".into(),
            Mode::Engaged { health, .. } => format!("engaged({}, {health})", health.working_count()),
            Mode::Released => "released".into(),
        }
    }
}

/// Something worth one log event and one STATUSTEXT.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A detector confirmed a motor loss.
    Fault {
        /// When confirmed (vehicle time).
        t: VehicleTime,
        /// The motor.
        motor: Motor,
        /// Posterior probability.
        probability: f64,
        /// Confirmation − first threshold crossing (s).
        latency_s: f64,
        /// Which detector.
        detector: &'static str,
    },
    /// The daemon took (or changed) the motors.
    Engaged {
        /// When.
        t: VehicleTime,
        /// Motors flown.
        health: MotorHealth,
        /// Target flown to (NED m).
        target_ned_m: [f64; 3],
    },
    /// A confirmed case no loaded policy serves.
    Unserved {
        /// When.
        t: VehicleTime,
        /// The health.
        health: MotorHealth,
    },
    /// The daemon stopped overriding for good.
    Released {
        /// When.
        t: VehicleTime,
        /// Why.
        reason: String,
    },
    /// A restarted daemon took the motors back from a previous process's record.
    Resumed {
        /// When.
        t: VehicleTime,
        /// Motors flown.
        health: MotorHealth,
        /// Vehicle time since the record (s).
        gap_s: f64,
    },
    /// A previous process's record was not resumed.
    ResumeRefused {
        /// When.
        t: VehicleTime,
        /// Why.
        reason: ResumeRefusal,
    },
    /// State went stale while engaged: no command until it is fresh again.
    Stale {
        /// When.
        t: VehicleTime,
        /// Which part.
        what: Staleness,
    },
}

impl Event {
    /// Severity (MAV_SEVERITY numbers: 2 critical, 4 warning, 6 info) and text for the ground.
    pub fn statustext(&self) -> (u8, String) {
        match self {
            Event::Fault {
                motor,
                probability,
                latency_s,
                ..
            } => (
                2,
                format!(
                    "PropGuard: {motor} lost (p={probability:.2}, {:.0} ms)",
                    latency_s * 1e3
                ),
            ),
            Event::Engaged { health, .. } => (
                2,
                format!("PropGuard: flying {} motors ({health})", health.working_count()),
            ),
            Event::Unserved { health, .. } => (2, format!("PropGuard: no policy for {health}")),
            Event::Released { reason, .. } => (2, format!("PropGuard: released motors: {reason}")),
            Event::Resumed { health, gap_s, .. } => (
                2,
                format!(
                    "PropGuard: restarted, flying {} motors again ({health}, {:.0} ms)",
                    health.working_count(),
                    gap_s * 1e3
                ),
            ),
            Event::ResumeRefused { reason, .. } => (4, format!("PropGuard: record not resumed: {reason}")),
            Event::Stale { what, .. } => (4, format!("PropGuard: stale {what:?}, not commanding")),
        }
    }
}

/// What one tick decided.
#[derive(Debug, Clone, Default)]
pub struct TickOutput {
    /// Motor commands M1..M4 to send (None: do not override this tick).
    pub command: Option<[f32; MOTOR_COUNT]>,
    /// Transitions and faults.
    pub events: Vec<Event>,
    /// The detector's verdict, if it ran.
    pub verdict: Option<Verdict>,
    /// A residual model identified in flight and now in use (to log and save).
    pub identified: Option<Identified>,
    /// While flying a lost motor: what a restarted daemon needs to fly on.
    pub engagement: Option<Engagement>,
}

/// The decision core: the one object the daemon and every evaluation step.
#[derive(Debug)]
pub struct Supervisor {
    airframe: Airframe,
    config: SupervisorParams,
    /// The state assembler (fed by [`Supervisor::push`]).
    pub assembler: StateAssembler,
    detector: Box<dyn FaultDetector>,
    policies: Policies,
    mode: Mode,
    /// Motors not (yet) confirmed lost, whether or not the daemon flies them.
    health: MotorHealth,
    /// What flies the motors while engaged.
    flying: Option<Flying>,
    target: Option<(Vector3<f64>, VehicleTime)>,
    /// The policy's target shaping (ramp and trim) and when it last ran.
    shown: (ShownTarget, Option<VehicleTime>),
    stale_reported: bool,
    /// `after_fault = land`: the motors were cut on the ground (they stay off).
    landed: bool,
    /// [`Supervisor::assume_lost`]: engage at the next fresh tick.
    engage_pending: bool,
    /// [`Supervisor::resume`]: checked and flown at the next fresh tick.
    resume_pending: Option<Engagement>,
    /// The first motor confirmed lost.
    first_failed: Option<Motor>,
    /// Confirmed faults so far.
    pub faults: Vec<Event>,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks skipped for stale state.
    pub stale_ticks: u64,
}

impl Supervisor {
    /// A core in Monitoring.
    pub fn new(
        airframe: Airframe,
        config: SupervisorParams,
        detector: Box<dyn FaultDetector>,
        policies: Policies,
    ) -> Supervisor {
        Supervisor {
            airframe,
            assembler: StateAssembler::new(config.stale_after_ms),
            shown: (ShownTarget::new(&config.shaping, MOTOR_COUNT), None),
            config,
            detector,
            policies,
            mode: Mode::Monitoring,
            health: MotorHealth::ALL_WORKING,
            flying: None,
            target: None,
            stale_reported: false,
            landed: false,
            engage_pending: false,
            resume_pending: None,
            first_failed: None,
            faults: Vec::new(),
            ticks: 0,
            stale_ticks: 0,
        }
    }

    /// Current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The configured detector's name and, for one that fuses others, their
    /// verdicts at the last tick ([`FaultDetector::parts`]).
    pub fn detector_parts(&self) -> (&'static str, [Option<(&'static str, Verdict)>; 2]) {
        (self.detector.name(), self.detector.parts())
    }

    /// Times the learned detectors' windows started over on a gap in their rows.
    pub fn window_restarts(&self) -> u64 {
        self.detector.window_restarts()
    }

    /// Forget the `motors`-motor policy (tests: a case no policy serves).
    #[cfg(test)]
    fn drop_policy(&mut self, motors: usize) {
        match motors {
            4 => self.policies.four = None,
            3 => self.policies.three = None,
            _ => self.policies.two = None,
        }
    }

    /// Start with the failed motors of `health` known lost, as if their
    /// verdicts had come: the next fresh tick engages (unless `engage =
    /// never`). For evaluations that fly a vehicle from a failure it already
    /// has (the paper's failure-rate and step scenarios), where no detector
    /// is part of the protocol.
    pub fn assume_lost(&mut self, health: MotorHealth) {
        if let Some(first) = health.failed().next() {
            if self.health == MotorHealth::ALL_WORKING {
                self.detector.enter_three_to_two(first);
                self.first_failed = Some(first);
            }
        }
        self.health = health;
        self.engage_pending = true;
    }

    /// Fly on from `engagement`, a previous process's record: at the next
    /// fresh tick the state is checked against it ([`Engagement::check`])
    /// and the core engages at once with its lost motors and target
    /// ([`Event::Resumed`]), or goes on monitoring ([`Event::ResumeRefused`]).
    pub fn resume(&mut self, engagement: Engagement) {
        self.resume_pending = Some(engagement);
    }

    /// The record's checks, and the engagement if they pass.
    fn try_resume(&mut self, e: Engagement, state: &VehicleState, airborne: bool, events: &mut Vec<Event>) {
        let checked = if self.config.engage == EngageMode::Never {
            Err(ResumeRefusal::EngageNever)
        } else {
            e.check(state, airborne)
        };
        if let Err(reason) = checked {
            events.push(Event::ResumeRefused { t: state.t, reason });
            return;
        }
        self.detector.enter_three_to_two(e.first_failed);
        self.first_failed = Some(e.first_failed);
        self.health = e.health;
        events.push(Event::Resumed {
            t: state.t,
            health: e.health,
            gap_s: state.t.secs_since(e.t),
        });
        let target = (Vector3::from(e.target_ned_m), e.target_since);
        self.engage_with(e.health, state, Some(target), events);
    }

    /// Take one telemetry sample; returns the vehicle time of a new attitude (time to tick).
    pub fn push(&mut self, sample: &Telemetry) -> Option<VehicleTime> {
        self.assembler.push(sample)
    }

    /// Stop overriding for good (link lost, shutdown) and say why.
    pub fn release(&mut self, now: VehicleTime, reason: &str) -> Option<Event> {
        if matches!(self.mode, Mode::Engaged { .. }) {
            self.mode = Mode::Released;
            self.flying = None;
            return Some(Event::Released {
                t: now,
                reason: reason.into(),
            });
        }
        None
    }

    /// One decision at vehicle time `now`.
    pub fn tick(&mut self, now: VehicleTime) -> TickOutput {
        self.ticks += 1;
        let mut out = TickOutput::default();
        let state = match self.assembler.state(now) {
            Ok(s) => s,
            Err(what) => {
                self.stale_ticks += 1;
                self.assembler.pending_gyro = None;
                self.assembler.pending_command = None;
                if matches!(self.mode, Mode::Engaged { .. }) && !self.stale_reported {
                    self.stale_reported = true;
                    out.events.push(Event::Stale { t: now, what });
                }
                return out;
            }
        };
        self.stale_reported = false;
        let airborne = self.assembler.airborne(&state, MIN_DETECT_HEIGHT_M);
        let gyro = self.assembler.pending_gyro.take();
        let command = self.assembler.pending_command.take();
        let input = DetectorInput {
            residual: ResidualInput {
                gyro: gyro.map(|(t, r)| GyroSample {
                    t,
                    rate_body_rad_s: r,
                }),
                command: command.map(|(t, c)| CommandSample { t, command: c }),
                attitude: Some(state.q_wxyz),
                airborne,
            },
            observation: Some(ObservationV1::new(
                &state.r_body_to_world,
                &state.position_ned_m,
                &self.detector_target(&state),
                &state.velocity_ned_m_s,
                &state.rate_body_rad_s,
            ))
            .filter(ObservationV1::is_finite),
        };
        if let Some(e) = self.resume_pending.take() {
            // A process just started has not heard the autopilot's armed and landed state yet.
            let may_fly = self.assembler.not_known_landed(&state, MIN_DETECT_HEIGHT_M);
            self.try_resume(e, &state, may_fly, &mut out.events);
        }
        let verdict = self.detector.update(&input, now);
        out.verdict = Some(verdict);
        out.identified = self.detector.take_identified();
        self.on_verdict(&verdict, &state, &mut out.events);
        if let Some((motor, since)) = self.reported_stop(airborne) {
            let latency_s = now.secs_since(since);
            self.on_fault(
                motor,
                now,
                1.0,
                latency_s,
                "autopilot-output",
                &state,
                &mut out.events,
            );
        }
        if self.engage_pending && self.mode == Mode::Monitoring && self.config.engage != EngageMode::Never {
            self.engage_pending = false;
            self.engage(self.health, &state, &mut out.events);
        }
        if self.mode == Mode::Monitoring
            && self.config.engage == EngageMode::Always
            && airborne
            && -state.position_ned_m.z >= self.config.always_engage_height_m
        {
            self.engage(MotorHealth::ALL_WORKING, &state, &mut out.events);
        }
        if let Mode::Engaged { .. } = self.mode {
            match self.command(&state) {
                Ok(c) => out.command = Some(c),
                Err(reason) => out.events.extend(self.release(now, &reason.to_string())),
            }
        }
        out.engagement = self.engagement(&state).filter(|_| out.command.is_some());
        self.faults.extend(
            out.events
                .iter()
                .filter(|e| matches!(e, Event::Fault { .. }))
                .cloned(),
        );
        out
    }

    fn on_verdict(&mut self, v: &Verdict, state: &VehicleState, events: &mut Vec<Event>) {
        let Some(motor) = v.fault.motor() else { return };
        let latency_s = match (v.confirmed_at, v.first_exceeded) {
            (Some(c), Some(f)) => c.secs_since(f),
            _ => 0.0,
        };
        let t = v.confirmed_at.unwrap_or(state.t);
        let name = self.detector.name();
        self.on_fault(motor, t, v.probability, latency_s, name, state, events);
    }

    /// A working motor the autopilot has reported stopped long enough, and
    /// since when (only while airborne with another motor running).
    fn reported_stop(&self, airborne: bool) -> Option<(Motor, VehicleTime)> {
        let a = &self.assembler;
        let stopped = |i: usize| a.stopped_reports[i] >= STOPPED_REPORTS;
        let running = (0..MOTOR_COUNT).any(|i| a.stopped_reports[i] == 0);
        if !airborne || !running || self.mode == Mode::Released {
            return None;
        }
        (0..MOTOR_COUNT).find_map(|i| {
            let m = Motor::ALL[i];
            (stopped(i) && self.health.is_working(m)).then_some(())?;
            a.stopped_since[i].map(|since| (m, since))
        })
    }

    /// `motor` is lost: say so, watch the next stage, and take over (unless `engage = never`).
    #[allow(clippy::too_many_arguments)]
    fn on_fault(
        &mut self,
        motor: Motor,
        t: VehicleTime,
        probability: f64,
        latency_s: f64,
        detector: &'static str,
        state: &VehicleState,
        events: &mut Vec<Event>,
    ) {
        if self.mode == Mode::Released || !self.health.is_working(motor) {
            return; // released for good, or already known
        }
        events.push(Event::Fault {
            t,
            motor,
            probability,
            latency_s,
            detector,
        });
        if self.health == MotorHealth::ALL_WORKING {
            self.detector.enter_three_to_two(motor);
            self.first_failed = Some(motor);
        }
        self.health = self.health.with_failed(motor);
        if self.config.engage != EngageMode::Never {
            self.engage(self.health, state, events);
        }
    }

    /// What a restarted daemon needs to fly on from `state`, while flying a lost motor.
    fn engagement(&self, state: &VehicleState) -> Option<Engagement> {
        let Mode::Engaged { health, .. } = self.mode else {
            return None;
        };
        let (first_failed, (target, since)) = (self.first_failed?, self.target?);
        (health != MotorHealth::ALL_WORKING).then_some(Engagement {
            health,
            first_failed,
            target_ned_m: target.into(),
            target_since: since,
            t: state.t,
            rate_body_rad_s: state.rate_body_rad_s.into(),
            position_ned_m: state.position_ned_m.into(),
        })
    }

    fn engage(&mut self, health: MotorHealth, state: &VehicleState, events: &mut Vec<Event>) {
        self.engage_with(health, state, None, events);
    }

    /// Engage `health`, holding `target` (NED m, since when) if given, else a new one.
    fn engage_with(
        &mut self,
        health: MotorHealth,
        state: &VehicleState,
        target: Option<(Vector3<f64>, VehicleTime)>,
        events: &mut Vec<Event>,
    ) {
        let flying = match self.config.controller {
            Controller::ModelBased if health.working_count() < MOTOR_COUNT => {
                let dt_s = self
                    .policies
                    .iter()
                    .next()
                    .map_or(DEFAULT_CONTROL_PERIOD_S, |p| p.info().dt_s);
                ModelBased::new(&self.airframe, health, dt_s, ModelBasedGains::DEFAULT)
                    .ok()
                    .map(|c| Flying::ModelBased(Box::new(c)))
            }
            _ => self.policies.get_mut(health.working_count()).and_then(|p| {
                let info = p.info();
                let map = info.action_map(&self.airframe, health).ok()?;
                Some(Flying::Policy(Box::new(map), info.memory()))
            }),
        };
        match flying {
            Some(flying) => {
                let (target, since) = target.unwrap_or((self.choose_target(state, true), state.t));
                self.target = Some((target, since));
                // A new policy: a new sag to trim, and its target as it is.
                self.shown = (
                    ShownTarget::new(&self.config.shaping, health.working_count()),
                    None,
                );
                self.flying = Some(flying);
                self.mode = Mode::Engaged {
                    health,
                    since: state.t,
                };
                events.push(Event::Engaged {
                    t: state.t,
                    health,
                    target_ned_m: target.into(),
                });
            }
            _ => {
                events.push(Event::Unserved { t: state.t, health });
                if matches!(self.mode, Mode::Engaged { .. }) && self.flying.is_some() {
                    // Already flying a lost motor: handing the vehicle back
                    // to the autopilot would crash it for sure, so the
                    // current policy flies on (it may still hold, and the
                    // second verdict may be wrong).
                    return;
                }
                let reason = format!("no policy serves {health}");
                events.extend(self.release(state.t, &reason));
            }
        }
    }

    /// The position target of the learned detectors' observation: what the
    /// vehicle is flying to — the autopilot's target while it flies (the
    /// detectors were trained on its setpoints), the policy's once engaged.
    fn detector_target(&self, state: &VehicleState) -> Vector3<f64> {
        match self.mode {
            Mode::Engaged { .. } => self.choose_target(state, false),
            Mode::Monitoring | Mode::Released => {
                self.assembler.position_target.unwrap_or(state.position_ned_m)
            }
        }
    }

    fn choose_target(&self, state: &VehicleState, engaging: bool) -> Vector3<f64> {
        let autopilot = self.assembler.position_target;
        let follow = self.config.engage == EngageMode::Always
            && matches!(self.mode, Mode::Engaged { health, .. } if health == MotorHealth::ALL_WORKING);
        match (self.config.after_fault, engaging) {
            _ if follow && !engaging => autopilot.unwrap_or(state.position_ned_m),
            (AfterFault::Follow, false) => autopilot
                .or(self.target.map(|t| t.0))
                .unwrap_or(state.position_ned_m),
            (_, true) => autopilot.unwrap_or(state.position_ned_m),
            (AfterFault::Hold, false) => self.target.map_or(state.position_ned_m, |t| t.0),
            (AfterFault::Land, false) => {
                let (t0, since) = self.target.unwrap_or((state.position_ned_m, state.t));
                // Down at the landing speed to LAND_SLOW_BELOW_M, then slower.
                let v = self.config.land_speed_m_s;
                let dt = state.t.secs_since(since);
                let fast_s = ((-LAND_SLOW_BELOW_M - t0.z) / v).max(0.0);
                let slow = v * LAND_SLOW_FACTOR;
                let z = t0.z + v * dt.min(fast_s) + slow * (dt - fast_s).max(0.0);
                // At the floor, creep on down until the motors are cut (the
                // policy may hover a few cm above its target).
                let z = if z < -LAND_FLOOR_M {
                    z
                } else {
                    let at_floor_s = (z + LAND_FLOOR_M) / slow;
                    (-LAND_FLOOR_M + LAND_CREEP_M_S * at_floor_s).min(LAND_CREEP_LIMIT_M)
                };
                Vector3::new(t0.x, t0.y, z)
            }
        }
    }

    fn command(&mut self, state: &VehicleState) -> Result<[f32; MOTOR_COUNT], CommandError> {
        let mut target = self.choose_target(state, false);
        if self.flying.is_none() {
            return Err(CommandError::NoControlMap);
        }
        // Landing after a fault: the descent ends at the floor; near the
        // ground the motors are cut once the vehicle is level enough, or at
        // contact whatever its attitude (on the ground there is nothing to fly).
        let landing = self.config.after_fault == AfterFault::Land
            && matches!(self.mode, Mode::Engaged { health, .. } if health != MotorHealth::ALL_WORKING);
        if landing && !self.landed {
            const G: f64 = 9.81;
            let height = (-state.position_ned_m.z).max(0.0);
            // A free fall from here: how fast it meets the ground.
            let impact = (state.velocity_ned_m_s.norm_squared() + 2.0 * G * height).sqrt();
            // cos(tilt) = R₂₂ and its rate (Ṙ = R·[ω]×): ≥ 0 while the tilt is not growing.
            let (r, w) = (&state.r_body_to_world, &state.rate_body_rad_s);
            let cos_tilt = r[(2, 2)];
            let cos_rate = r[(2, 0)] * w.y - r[(2, 1)] * w.x;
            let level = cos_tilt > LAND_CUT_TILT_RAD.cos() && cos_rate >= 0.0;
            self.landed =
                height < 0.005 || (height < LAND_CUT_HEIGHT_M && level && impact < LAND_CUT_IMPACT_M_S);
            if !self.landed && !level && height < LAND_CUT_HEIGHT_M {
                // Tilted this close to the ground: a powered touchdown now
                // would tip it over; hold it up until a level moment.
                target.z = target.z.min(-LAND_CUT_HEIGHT_M);
            }
        }
        if self.landed {
            return Ok([0.0; MOTOR_COUNT]); // on the ground: motors off
        }
        // Holding or following: the policy is shown the target ramped at
        // its speed limit and trimmed of its steady offset. Not while
        // landing (the descent is its own ramp, its lag would wind the trim
        // up, and a sag there only slows the descent).
        // The model-based controller takes the target as it is: its position
        // loop bounds its own acceleration and integrates its own offset.
        let policy = matches!(self.flying, Some(Flying::Policy(..)));
        if !landing && policy {
            let (shown, last) = &mut self.shown;
            let dt = last.map_or(0.0, |t| state.t.secs_since(t).clamp(0.0, MAX_SHAPING_STEP_S));
            target = shown.update(&state.position_ned_m, &state.velocity_ned_m_s, &target, dt);
            *last = Some(state.t);
        }
        let predict_s = self.config.predict_ms as f64 * 1e-3;
        match self.flying.as_mut().ok_or(CommandError::NoControlMap)? {
            Flying::Policy(map, memory) => {
                let k = map.health().working_count();
                let policy = self.policies.get_mut(k).ok_or(CommandError::NoPolicy(k))?;
                Ok(policy::step(
                    map,
                    policy.as_mut(),
                    memory,
                    state,
                    &target,
                    predict_s,
                )?)
            }
            Flying::ModelBased(c) => c
                .step(state, &target, predict_s)
                .map(|c| c.map(|v| v as f32))
                .ok_or(CommandError::ModelBased),
        }
    }
}

/// The control period assumed when no policy says its own (s).
const DEFAULT_CONTROL_PERIOD_S: f64 = 0.01;

/// What flies the motors while engaged.
#[derive(Debug)]
enum Flying {
    /// A policy through its control map, with its memory of this engagement.
    Policy(Box<ActionMap>, PolicyMemory),
    /// The model-based controller.
    ModelBased(Box<ModelBased>),
}

/// Why an engaged supervisor could not command the motors (it then releases them).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// Engaged without a control map (a bug).
    #[error("no control map")]
    NoControlMap,
    /// No policy for this many working motors.
    #[error("no {0}-motor policy")]
    NoPolicy(usize),
    /// The policy step failed.
    #[error(transparent)]
    Step(#[from] StepError),
    /// The model-based controller gave no finite command (a non-finite
    /// state, or a gain that left the numbers).
    #[error("model-based controller: no finite command")]
    ModelBased,
}
