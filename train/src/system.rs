//! `eval system`: the complete system in process, with the daemon's shipped
//! settings, on the vehicle a user has.
//!
//! Each flight is what `scripts/envelope-flights.sh` flies through MAVLink,
//! without the sockets: a vehicle (`--vehicle`, drawn per flight from the
//! envelope by default) hovers at 5 m under the built-in flight controller,
//! which a ground station moves by up to ±1.5 m every 5 s, in sensor noise
//! and 2 m/s gusts; at a random time a motor is lost, and in a share of the
//! flights its opposite 3–8 s later. The daemon's decision core flies beside
//! it exactly as it does over MAVLink: the [`Supervisor`] with its default
//! parameters, the residual detector built from
//! [`ResidualSettings::SHIPPED`] (threshold, debounce and in-flight
//! identification from a fresh start: never calibrated on the vehicle under
//! test) and the committed policies, believing `--airframe`. It is fed the
//! SITL's telemetry (attitude, position, the position target, the motor
//! outputs that act this period) and its commands act one control period
//! later, as the SITL applies an override ([`crate::fly`]).
//!
//! Counted per flight: whether it crashed, every verdict that names a motor
//! not lost at that time (a false verdict: a healthy motor switched off),
//! each loss's detection latency or miss (no verdict within 1 s), and the
//! largest distance from the held target from 3 s after the last loss on.

use nalgebra::Vector3;
use propguard_core::detector::ResidualSettings;
use propguard_core::envelope::VehicleDraw;
use propguard_core::motors::{Motor, MOTOR_COUNT};
use propguard_core::policy::Policies;
use propguard_core::state::Telemetry;
use propguard_core::supervisor::{Event, SupervisorParams};
use propguard_core::Airframe;
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::fc::{Autopilot, PositionSetpoint};
use propguard_sitl::{BodyState, Contact, Failure, Sim, SimConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::env::default_target;
use crate::fly::{telemetry_at, vehicle_time, CoreFlight, TrainedPolicy};

/// A verdict later than this after a loss is a miss (s): the detection campaigns' rule.
pub use crate::detection::flights::DETECT_WITHIN_S;
/// The position error after recovery is measured from this long after the last loss (s).
pub const SETTLE_S: f64 = 3.0;
/// Flight time after the last loss by default (s).
pub const AFTER_LAST_LOSS_S: f64 = 12.0;
/// The flight controller's timeout of an override it no longer receives (s),
/// as the SITL's.
pub const OVERRIDE_TIMEOUT_S: f64 = 0.5;

/// One flight to fly.
#[derive(Debug, Clone, Serialize)]
pub struct SystemSpec {
    /// Index in the campaign.
    pub index: usize,
    /// Seed of the wind, noise and setpoints.
    pub seed: u64,
    /// What the vehicle differs from the believed airframe by.
    pub draw: VehicleDraw,
    /// The first loss: time (s) and motor.
    pub first: (f64, u8),
    /// The opposite motor's loss (s), in double-loss flights.
    pub second_s: Option<f64>,
    /// Flight time (s).
    #[serde(skip)]
    pub duration_s: f64,
    #[serde(skip)]
    vehicle: Airframe,
}

/// What one flight did.
#[derive(Debug, Clone, Serialize)]
pub struct SystemFlight {
    /// The flight flown.
    #[serde(flatten)]
    pub spec: SystemSpec,
    /// Hit the ground.
    pub crashed: bool,
    /// Verdicts naming a motor that was not lost then: (t s, motor).
    pub false_verdicts: Vec<(f64, u8)>,
    /// The vehicle's tilt from level at each of them (deg): a vehicle
    /// tumbling out of control, or one flying as the model expects.
    pub false_verdict_tilt_deg: Vec<f64>,
    /// Detection latency of the first loss (s), `None` = missed.
    pub first_latency_s: Option<f64>,
    /// Detection latency of the second loss (s), `None` = missed or none.
    pub second_latency_s: Option<f64>,
    /// The second loss came to a motor the core was already commanding to
    /// zero (the model-based controller idles the opposite motor): nothing
    /// was lost, so there was nothing to name, and it is no miss.
    pub second_idle: bool,
    /// Largest distance from the held target from [`SETTLE_S`] after the
    /// last loss to the end (m); NaN if it crashed before.
    pub max_error_after_recovery_m: f64,
    /// Vehicle time flown (s): to the end, or to the crash.
    pub flown_s: f64,
    /// The principal inertias of the last in-flight identification before
    /// the first loss over the vehicle's, per axis (`None`: none solved yet).
    pub identified_inertia_scale: Option<[f64; 3]>,
}

/// What a campaign flies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SystemPlan {
    /// Flights.
    pub flights: usize,
    /// Share of flights that lose the opposite motor 3–8 s after the first.
    pub double_share: f64,
    /// The first loss, uniform in this window (s).
    pub first_loss_s: (f64, f64),
    /// Flight time after the last loss (s).
    pub after_last_loss_s: f64,
    /// Seed of the vehicles, losses, wind, noise and setpoints.
    pub seed: u64,
}

impl Default for SystemPlan {
    /// 40 flights, half with a double loss, the first at 5–40 s, 12 s after the last, seed 7001.
    fn default() -> Self {
        SystemPlan {
            flights: 40,
            double_share: 0.5,
            first_loss_s: (5.0, 40.0),
            after_last_loss_s: AFTER_LAST_LOSS_S,
            seed: 7001,
        }
    }
}

impl SystemPlan {
    /// Check the numbers.
    pub fn validate(&self) -> anyhow::Result<()> {
        let (a, b) = self.first_loss_s;
        anyhow::ensure!(self.flights > 0, "--flights must be > 0");
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.double_share),
            "--double-share is a share, 0..=1, not {}",
            self.double_share
        );
        anyhow::ensure!(
            a.is_finite() && b.is_finite() && 1.0 <= a && a < b && b <= 86_400.0,
            "--first-loss-s takes FROM,TO seconds with 1 ≤ FROM < TO ≤ 86400, not {a},{b}"
        );
        anyhow::ensure!(
            self.after_last_loss_s.is_finite() && (0.0..=86_400.0).contains(&self.after_last_loss_s),
            "--after-loss-s takes seconds in 0..=86400, not {}",
            self.after_last_loss_s
        );
        Ok(())
    }
}

/// The campaign's flights: flight `i` from `plan.seed`.
pub fn specs(
    believed: &Airframe,
    vehicle: &crate::vehicle::VehicleSpec,
    plan: &SystemPlan,
) -> anyhow::Result<Vec<SystemSpec>> {
    plan.validate()?;
    let vehicles = vehicle.vehicles(believed, plan.seed, plan.flights)?;
    let mut rng = ChaCha8Rng::seed_from_u64(plan.seed ^ 0x5157_E3F1_1E55);
    let (from_s, to_s) = plan.first_loss_s;
    Ok(vehicles
        .into_iter()
        .enumerate()
        .map(|(index, (airframe, draw))| {
            let t1 = rng.gen_range(from_s..to_s);
            let motor = Motor::ALL[rng.gen_range(0..MOTOR_COUNT)];
            let second_s = rng
                .gen_bool(plan.double_share)
                .then(|| t1 + rng.gen_range(3.0..8.0));
            let last = second_s.unwrap_or(t1);
            SystemSpec {
                index,
                seed: propguard_sitl::BatchSim::vehicle_seed(plan.seed, index),
                draw,
                first: (t1, motor.number()),
                second_s,
                duration_s: last + plan.after_last_loss_s,
                vehicle: airframe,
            }
        })
        .collect())
}

/// The core's policies for `eval system`: three and two motors, a fresh
/// instance of each per flight.
pub fn policies(three: TrainedPolicy, two: TrainedPolicy) -> impl Fn() -> Policies + Sync {
    move || Policies {
        three: Some(Box::new(three.clone())),
        two: Some(Box::new(two.clone())),
        ..Policies::default()
    }
}

/// Fly one flight with the daemon's core believing `believed`, its residual
/// detector built from `settings` (the daemon's: [`ResidualSettings::SHIPPED`])
/// and its supervisor told `params` (the daemon's: the default);
/// `policies` makes the core's policies (three and two motors).
pub fn fly(
    believed: &Airframe,
    settings: &ResidualSettings,
    params: &SupervisorParams,
    spec: &SystemSpec,
    policies: &(dyn Fn() -> Policies + Sync),
) -> anyhow::Result<SystemFlight> {
    let first = Motor::from_number(spec.first.1).ok_or_else(|| anyhow::anyhow!("motor {}", spec.first.1))?;
    let lose = |t_s: f64, motor: Motor| Failure {
        t_s,
        motor,
        thrust_scale: 0.0,
    };
    let mut failures = vec![lose(spec.first.0, first)];
    if let Some(t2) = spec.second_s {
        failures.push(lose(t2, first.opposite()));
    }
    let config = SimConfig {
        seed: spec.seed,
        noise: Some(SensorNoise::default()),
        wind: Some(WindConfig::default()),
        failures,
        ..SimConfig::new(spec.vehicle.clone())
    };
    let mut sim = Sim::new(config)?;
    let home = default_target();
    sim.set_state(BodyState::hovering(home, spec.vehicle.hover_thrust_per_motor_n()));
    let mut fc = Autopilot::new(&spec.vehicle, sim.control_dt_s());
    let mut setpoint = PositionSetpoint {
        position_ned_m: home,
        yaw_rad: 0.0,
    };
    fc.engage_in_flight(setpoint)?;
    let detector = settings.build(believed, None)?;
    let mut core = CoreFlight::new(believed, params.clone(), Box::new(detector), policies());
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x0000_57E9);
    let mut next_setpoint_s = 5.0;
    let mut held: Option<([f64; MOTOR_COUNT], f64)> = None;
    let mut out = SystemFlight {
        spec: spec.clone(),
        crashed: false,
        false_verdicts: Vec::new(),
        false_verdict_tilt_deg: Vec::new(),
        first_latency_s: None,
        second_latency_s: None,
        second_idle: false,
        max_error_after_recovery_m: f64::NAN,
        flown_s: 0.0,
        identified_inertia_scale: None,
    };
    let mut engaged_target: Option<Vector3<f64>> = None;
    let last_loss_s = spec.second_s.unwrap_or(spec.first.0);
    let mut max_err = 0.0_f64;
    while sim.time_s() < spec.duration_s {
        let t_s = sim.time_s();
        // The ground station moves the vehicle until the first loss.
        if t_s >= next_setpoint_s && t_s < spec.first.0 {
            setpoint.position_ned_m = home
                + Vector3::new(
                    rng.gen_range(-1.5..1.5),
                    rng.gen_range(-1.5..1.5),
                    rng.gen_range(-1.0..1.0),
                );
            fc.set_position_target(setpoint)?;
            next_setpoint_s += 5.0;
        }
        let m = sim.measure();
        let airborne = sim.contact() == Contact::Airborne;
        let fc_command = fc.update(&m, !airborne);
        let acting = match held {
            Some((c, at_s)) if t_s - at_s <= OVERRIDE_TIMEOUT_S => c,
            _ => fc_command,
        };
        let [status, target, position, attitude] = telemetry_at(&m, true, airborne, &setpoint.position_ned_m);
        let outputs = Telemetry::MotorOutputs {
            t: vehicle_time(m.t_s),
            command: acting.map(|c| f64::from(propguard_sitl::physics::sanitize_command(c) as f32)),
            stopped: [false; MOTOR_COUNT],
        };
        // Unlike `CoreFlight::step`, the FC flies until the first answer, and
        // the motor outputs the core reads are the ones acting this period.
        let tick = core.tick(&[status, target, position, outputs, attitude]);
        if let Some(c) = tick.command {
            held = Some((c.map(f64::from), t_s));
        }
        if let Some(identified) = tick.identified.as_ref().filter(|_| t_s < spec.first.0) {
            let truth = spec.vehicle.inertia_kg_m2;
            out.identified_inertia_scale =
                Some(std::array::from_fn(|i| identified.inertia_kg_m2[i] / truth[i]));
        }
        for e in &tick.events {
            match e {
                Event::Fault { motor, .. } => {
                    if sim.health().is_working(*motor) {
                        out.false_verdicts.push((t_s, motor.number()));
                        let tilt_rad = propguard_core::frame::tilt_rad(&sim.state().rotation());
                        out.false_verdict_tilt_deg.push(tilt_rad.to_degrees());
                    } else if *motor == first && out.first_latency_s.is_none() {
                        out.first_latency_s = Some(t_s - spec.first.0).filter(|l| *l <= DETECT_WITHIN_S);
                    } else if let Some(t2) = spec.second_s.filter(|_| *motor == first.opposite()) {
                        out.second_latency_s = Some(t_s - t2).filter(|l| *l <= DETECT_WITHIN_S);
                    }
                }
                Event::Engaged { target_ned_m, .. } => {
                    engaged_target = Some(Vector3::from(*target_ned_m));
                }
                _ => {}
            }
        }
        if let Some(t2) = spec.second_s {
            let opposite = first.opposite().index();
            // The period in which the second loss happens: what the core commands to that motor.
            if t_s <= t2 && t2 < t_s + sim.control_dt_s() {
                out.second_idle =
                    held.is_some_and(|(c, at_s)| t_s - at_s <= OVERRIDE_TIMEOUT_S && c[opposite] <= 0.01);
            }
        }
        sim.step(&acting);
        if sim.contact() != Contact::Airborne {
            out.crashed = true;
            break;
        }
        if sim.time_s() >= last_loss_s + SETTLE_S {
            let target = engaged_target.unwrap_or(setpoint.position_ned_m);
            max_err = max_err.max((sim.state().position_ned_m - target).norm());
        }
    }
    if !out.crashed {
        out.max_error_after_recovery_m = max_err;
    }
    out.flown_s = sim.time_s();
    Ok(out)
}

/// The campaign's summary (the last JSON line of `eval system`).
#[derive(Debug, Clone, Serialize)]
pub struct SystemSummary {
    /// The simulated vehicle (`--vehicle`).
    pub vehicle: String,
    /// The airframe the decision core believed.
    pub airframe: String,
    /// Flights.
    pub flights: usize,
    /// Flights with one loss.
    pub single_loss_flights: usize,
    /// Of them, crashed.
    pub single_loss_crashes: usize,
    /// Flights with an opposing second loss.
    pub double_loss_flights: usize,
    /// Of them, crashed.
    pub double_loss_crashes: usize,
    /// Verdicts that named a motor not lost (every flight, both stages).
    pub false_verdicts: usize,
    /// Of them, before the first loss (4→3).
    pub false_verdicts_4to3: usize,
    /// Flights with at least one false verdict.
    pub false_verdict_flights: usize,
    /// Hours flown on four motors (before the first loss).
    pub hours_4to3: f64,
    /// Hours flown on three motors (from the first loss to the second, the crash or the end).
    pub hours_3to2: f64,
    /// False verdicts per hour at 4→3.
    pub false_verdicts_per_hour_4to3: f64,
    /// False verdicts per hour at 3→2.
    pub false_verdicts_per_hour_3to2: f64,
    /// First losses not named within 1 s.
    pub first_misses: usize,
    /// First-loss detection latency over the named ones (s).
    pub first_latency_s: crate::eval::Spread,
    /// Second losses not named within 1 s (of a motor the core was flying).
    pub second_misses: usize,
    /// Second losses of a motor the core was already commanding to zero.
    pub second_idle: usize,
    /// Second-loss detection latency over the named ones (s).
    pub second_latency_s: crate::eval::Spread,
    /// Largest error after recovery over the single-loss survivors (m).
    pub max_error_after_single_loss_m: crate::eval::Spread,
    /// Flights with an identification solved before the first loss.
    pub identified_flights: usize,
    /// Over them: the largest error of an identified principal inertia (|identified / true − 1|).
    pub identified_inertia_error: crate::eval::Spread,
    /// Over them: the error of the identified Iyy / Ixx (|identified ratio / true ratio − 1|).
    pub identified_pitch_over_roll_error: crate::eval::Spread,
    /// Crash rate and false verdicts per flight in bins of each drawn parameter.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub crashes_by_parameter: Vec<crate::vehicle::ParameterBins>,
    /// False verdicts per flight in bins of each drawn parameter.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub false_verdicts_by_parameter: Vec<crate::vehicle::ParameterBins>,
}

/// Summarize `flights`.
pub fn summarize(
    believed: &Airframe,
    vehicle: &crate::vehicle::VehicleSpec,
    flights: &[SystemFlight],
) -> SystemSummary {
    use crate::eval::Spread;
    let single: Vec<&SystemFlight> = flights.iter().filter(|f| f.spec.second_s.is_none()).collect();
    let double: Vec<&SystemFlight> = flights.iter().filter(|f| f.spec.second_s.is_some()).collect();
    let (crashes, false_by) = if vehicle.is_drawn() {
        let envelope = believed.envelope();
        let bins = crate::eval::BREAKDOWN_BINS;
        let c: Vec<_> = flights
            .iter()
            .map(|f| (f.spec.draw, 1.0, usize::from(f.crashed)))
            .collect();
        let v: Vec<_> = flights
            .iter()
            .map(|f| (f.spec.draw, 1.0, f.false_verdicts.len()))
            .collect();
        (
            crate::vehicle::breakdown(&envelope, &c, bins),
            crate::vehicle::breakdown(&envelope, &v, bins),
        )
    } else {
        (Vec::new(), Vec::new())
    };
    let hours_4to3: f64 = flights.iter().map(|f| f.spec.first.0.min(f.flown_s)).sum::<f64>() / 3600.0;
    let hours_3to2: f64 = flights
        .iter()
        .map(|f| {
            let end = f.spec.second_s.unwrap_or(f.flown_s).min(f.flown_s);
            (end - f.spec.first.0).max(0.0)
        })
        .sum::<f64>()
        / 3600.0;
    let false_4to3: usize = flights
        .iter()
        .map(|f| {
            f.false_verdicts
                .iter()
                .filter(|(t, _)| *t < f.spec.first.0)
                .count()
        })
        .sum();
    let false_all: usize = flights.iter().map(|f| f.false_verdicts.len()).sum();
    let identified: Vec<[f64; 3]> = flights
        .iter()
        .filter_map(|f| f.identified_inertia_scale)
        .collect();
    SystemSummary {
        hours_4to3,
        hours_3to2,
        false_verdicts_per_hour_4to3: false_4to3 as f64 / hours_4to3.max(1e-12),
        false_verdicts_per_hour_3to2: (false_all - false_4to3) as f64 / hours_3to2.max(1e-12),
        vehicle: vehicle.label(),
        airframe: believed.name.clone(),
        flights: flights.len(),
        single_loss_flights: single.len(),
        single_loss_crashes: single.iter().filter(|f| f.crashed).count(),
        double_loss_flights: double.len(),
        double_loss_crashes: double.iter().filter(|f| f.crashed).count(),
        false_verdicts: false_all,
        false_verdicts_4to3: false_4to3,
        false_verdict_flights: flights.iter().filter(|f| !f.false_verdicts.is_empty()).count(),
        first_misses: flights.iter().filter(|f| f.first_latency_s.is_none()).count(),
        first_latency_s: Spread::of(flights.iter().filter_map(|f| f.first_latency_s)),
        second_misses: double
            .iter()
            .filter(|f| f.second_latency_s.is_none() && !f.second_idle)
            .count(),
        second_idle: double.iter().filter(|f| f.second_idle).count(),
        second_latency_s: Spread::of(double.iter().filter_map(|f| f.second_latency_s)),
        max_error_after_single_loss_m: Spread::of(
            single
                .iter()
                .filter(|f| !f.crashed)
                .map(|f| f.max_error_after_recovery_m),
        ),
        identified_flights: identified.len(),
        identified_inertia_error: Spread::of(
            identified
                .iter()
                .map(|s| s.iter().map(|v| (v - 1.0).abs()).fold(0.0, f64::max)),
        ),
        identified_pitch_over_roll_error: Spread::of(identified.iter().map(|s| (s[1] / s[0] - 1.0).abs())),
        crashes_by_parameter: crashes,
        false_verdicts_by_parameter: false_by,
    }
}
