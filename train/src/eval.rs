//! Evaluation campaigns. Failure rate (the paper's protocol): N vehicles
//! start with orientation uniform on SO(3) and position, velocity and body
//! rate uniform in [−1, 1] around a target 5 m above the ground; a run fails
//! when the vehicle touches the ground within the flight time. The built-in
//! flight controller flies the same initial states as the baseline.
//!
//! The policies are flown by the daemon's decision core ([`crate::fly`]):
//! its supervisor, target shaping, latency prediction and policy step, fed
//! the SITL's telemetry and answered one control period later, as over
//! MAVLink. `policy` makes one policy instance per flight.

use nalgebra::Vector3;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::policy::PolicyModel;
use propguard_core::supervisor::{AfterFault, SupervisorParams};
use propguard_core::Airframe;
use propguard_sitl::fc::{Autopilot, PositionSetpoint};
use propguard_sitl::{BatchSim, BodyState, Contact, Failure, SimConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::env::{default_target, initial_state, on_ground_below, touched_down, ActionMap, InitialStates};
use crate::fly::CoreFlight;
use crate::vehicle::{breakdown, ParameterBins, VehicleSpec};

/// Bins per parameter of a breakdown over the envelope.
pub const BREAKDOWN_BINS: usize = 4;

/// Makes one policy instance (one per flight: a policy may keep state).
pub type PolicySource<'a> = dyn Fn() -> Box<dyn PolicyModel> + Sync + 'a;

/// The result of `eval failure-rate` (DESIGN.md's keys).
#[derive(Debug, Clone, Serialize)]
pub struct FailureRate {
    /// Working motors.
    pub motors: usize,
    /// Failed motors (PX4 numbers).
    pub failed: Vec<u8>,
    /// Runs.
    pub runs: usize,
    /// Runs that touched the ground.
    pub failures: usize,
    /// failures / runs.
    pub failure_rate: f64,
    /// The built-in flight controller alone from the same states.
    pub baseline_fc_failure_rate: f64,
    /// Flight time per run (s).
    pub flight_s: f64,
    /// Median final position error of the runs that survived (m).
    pub median_final_error_m: f64,
    /// Median final |yaw rate| of the survivors (rad/s).
    pub median_final_yaw_rate_rad_s: f64,
    /// The simulated vehicle (`--vehicle`); the core believed `airframe`.
    pub vehicle: String,
    /// The airframe the decision core believed.
    pub airframe: String,
    /// Failure rate of the policy in bins of each drawn vehicle parameter
    /// (runs = exposure, failures = events); empty unless drawn per run.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub by_parameter: Vec<ParameterBins>,
    /// Failure rate per 30° bin of initial tilt: (bin centre deg, policy, FC).
    #[serde(skip)]
    pub by_tilt: Vec<(f64, f64, f64)>,
}

/// The initial states of a campaign (a pure function of the seed).
pub fn initial_states(airframe: &Airframe, health: MotorHealth, runs: usize, seed: u64) -> Vec<BodyState> {
    let map = ActionMap::new(airframe, health);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..runs)
        .map(|_| initial_state(InitialStates::Evaluation, &default_target(), &map, &mut rng))
        .collect()
}

/// Fly `starts` for `steps` control periods with `control` choosing every
/// vehicle's commands; returns each vehicle's final state and whether it
/// touched the ground. Vehicle `i` flies `vehicles[i]` (`airframe` where
/// `vehicles` has none).
pub fn fly_batch(
    airframe: &Airframe,
    vehicles: &[Airframe],
    health: MotorHealth,
    starts: &[BodyState],
    steps: usize,
    mut control: impl FnMut(&BatchSim) -> Vec<[f64; MOTOR_COUNT]>,
) -> anyhow::Result<Vec<(BodyState, bool)>> {
    let failures = Failure::lost_from_start(health);
    let config = SimConfig {
        failures,
        ..SimConfig::new(airframe.clone())
    };
    let mut batch = BatchSim::new(&config, starts.len())?;
    for (i, s) in starts.iter().enumerate() {
        if let Some(v) = vehicles.get(i) {
            batch.set_airframe(i, v)?;
        }
        batch.set_body(i, *s);
    }
    let mut touched = vec![false; starts.len()];
    for _ in 0..steps {
        let commands = control(&batch);
        batch.step(&commands);
        for (i, t) in touched.iter_mut().enumerate() {
            *t |= batch.contact[i] != Contact::Airborne;
        }
    }
    Ok((0..starts.len()).map(|i| (batch.body(i), touched[i])).collect())
}

/// Failure rate of `policy` flown by the decision core with `params`
/// (the daemon's supervisor, holding the target), and of the FC baseline.
/// The core believes `airframe`; the simulator flies `vehicle`'s (the FC,
/// an autopilot tuned to its vehicle, is given the vehicle flown).
#[allow(clippy::too_many_arguments)]
pub fn failure_rate(
    airframe: &Airframe,
    vehicle: &VehicleSpec,
    health: MotorHealth,
    params: &SupervisorParams,
    runs: usize,
    seed: u64,
    flight_s: f64,
    policy: &PolicySource<'_>,
) -> anyhow::Result<FailureRate> {
    use rayon::prelude::*;
    let starts = initial_states(airframe, health, runs, seed);
    let steps = (flight_s * 100.0).round() as usize;
    let k = health.working_count();
    let target = default_target();
    let params = SupervisorParams {
        after_fault: AfterFault::Hold,
        ..params.clone()
    };
    let vehicles = vehicle.vehicles(airframe, seed, runs)?;
    let policy_flights = starts
        .par_iter()
        .zip(&vehicles)
        .map(|(start, (truth, _))| {
            let config = SimConfig {
                failures: Failure::lost_from_start(health),
                ..SimConfig::new(truth.clone())
            };
            let mut sim = propguard_sitl::Sim::new(config)?;
            sim.set_state(*start);
            let mut flight = CoreFlight::with_lost(airframe, params.clone(), policy(), health);
            let mut touched = false;
            let mut command = [0.0; MOTOR_COUNT];
            for _ in 0..steps {
                flight.fly_period(&mut sim, &target, &mut command);
                touched |= sim.contact() != Contact::Airborne;
            }
            Ok((*sim.state(), touched))
        })
        .collect::<anyhow::Result<Vec<(BodyState, bool)>>>()?;
    let mut fcs: Vec<Autopilot> = vehicles
        .iter()
        .map(|(truth, _)| {
            let mut ap = Autopilot::new(truth, 0.01);
            // A fresh autopilot is always willing to hold; an error here is a bug in the target.
            let _ = ap.engage_in_flight(PositionSetpoint {
                position_ned_m: target,
                yaw_rad: 0.0,
            });
            ap
        })
        .collect();
    let truths: Vec<Airframe> = vehicles.iter().map(|(a, _)| a.clone()).collect();
    let baseline = fly_batch(airframe, &truths, health, &starts, steps, |batch| {
        (0..batch.len())
            .map(|i| {
                let m = propguard_sitl::sim::Measurement {
                    t_s: batch.time_s(),
                    attitude: batch.attitude[i],
                    rate_body_rad_s: batch.rate_body_rad_s[i],
                    position_ned_m: batch.position_ned_m[i],
                    velocity_ned_m_s: batch.velocity_ned_m_s[i],
                };
                fcs[i].update(&m, batch.contact[i] == Contact::Landed)
            })
            .collect()
    })?;
    let policy = &policy_flights;
    let failures = policy.iter().filter(|(_, t)| *t).count();
    let fc_failures = baseline.iter().filter(|(_, t)| *t).count();
    let mut errors: Vec<f64> = policy
        .iter()
        .filter(|(_, t)| !t)
        .map(|(b, _)| (b.position_ned_m - target).norm())
        .collect();
    let mut yaw: Vec<f64> = policy
        .iter()
        .filter(|(_, t)| !t)
        .map(|(b, _)| b.rate_body_rad_s.z.abs())
        .collect();
    let mut bins = [(0usize, 0usize, 0usize); 6];
    for ((s, (_, p)), (_, f)) in starts.iter().zip(policy).zip(&baseline) {
        let bin = ((propguard_core::frame::tilt_rad(&s.rotation()).to_degrees() / 30.0) as usize).min(5);
        bins[bin].0 += 1;
        bins[bin].1 += usize::from(*p);
        bins[bin].2 += usize::from(*f);
    }
    let by_tilt = bins
        .iter()
        .enumerate()
        .filter(|(_, b)| b.0 > 0)
        .map(|(i, b)| {
            (
                15.0 + 30.0 * i as f64,
                b.1 as f64 / b.0 as f64,
                b.2 as f64 / b.0 as f64,
            )
        })
        .collect();
    let by_parameter = if vehicle.is_drawn() {
        let outcomes: Vec<_> = vehicles
            .iter()
            .zip(policy)
            .map(|((_, draw), (_, failed))| (*draw, 1.0, usize::from(*failed)))
            .collect();
        breakdown(&airframe.envelope(), &outcomes, BREAKDOWN_BINS)
    } else {
        Vec::new()
    };
    Ok(FailureRate {
        vehicle: vehicle.label(),
        airframe: airframe.name.clone(),
        by_parameter,
        by_tilt,
        motors: k,
        failed: health.failed().map(|m| m.number()).collect(),
        runs,
        failures,
        failure_rate: failures as f64 / runs as f64,
        baseline_fc_failure_rate: fc_failures as f64 / runs as f64,
        flight_s,
        median_final_error_m: median(&mut errors),
        median_final_yaw_rate_rad_s: median(&mut yaw),
    })
}

/// The result of `eval tracking` (DESIGN.md's keys plus context).
#[derive(Debug, Clone, Serialize)]
pub struct Tracking {
    /// The step at t = 10 s (m, NED).
    pub step_ned_m: [f64; 3],
    /// Heading on the ground before the take-off (rad; the paper's flight: 0).
    pub heading_rad: f64,
    /// Working motors.
    pub motors: usize,
    /// Failed motors.
    pub failed: Vec<u8>,
    /// Largest |error| after the step, per axis (m).
    pub max_err_x_m: f64,
    /// See `max_err_x_m`.
    pub max_err_y_m: f64,
    /// See `max_err_x_m`.
    pub max_err_z_m: f64,
    /// Largest |yaw rate| after the step (rad/s).
    pub max_yaw_rate_rad_s: f64,
    /// No crash, no touch of the ground after lifting off.
    pub survived: bool,
    /// Error 0–10 s after the step has settled: mean |error| over the last 2 s (m).
    pub final_err_m: f64,
    /// Where the vehicle was held when the step came: its offset from the
    /// old target along the step (m; positive: already towards the new
    /// target). The largest error along the step is at least the step's
    /// length minus this, so a hold error on the far side shows in full.
    pub along_step_at_step_m: f64,
}

/// One flight of the step scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepScenario {
    /// The step at t = 10 s (m, NED).
    pub step_ned_m: Vector3<f64>,
    /// Heading on the ground before the take-off (rad).
    pub heading_rad: f64,
    /// Seed of the simulator. Wind and sensor noise are off in this
    /// scenario, so the flight is the same for every seed.
    pub seed: u64,
}

impl StepScenario {
    /// The paper's flight: facing north, +1 m in Y.
    pub const PAPER: StepScenario = StepScenario {
        step_ned_m: PAPER_STEP_NED_M,
        heading_rad: 0.0,
        seed: 1001,
    };
}

/// The paper's step at t = 10 s: +1 m in Y (east).
pub const PAPER_STEP_NED_M: Vector3<f64> = Vector3::new(0.0, 1.0, 0.0);

/// The paper's step scenario: take off from the ground to 5 m, at t = 10 s
/// the target steps by `step_ned_m` (the paper's: +1 m in Y,
/// [`PAPER_STEP_NED_M`]); errors are measured from the step to t = 20 s
/// against the new target. The decision core flies `policy` with `params`,
/// following the autopilot's target (`after_fault = follow`), so the policy
/// is shown it shaped (ramped, trimmed) as the daemon shows it. `trace`
/// receives (t, position, target, yaw rate) each tick. The core believes
/// `airframe`; the simulator flies `vehicle`.
pub fn tracking(
    airframe: &Airframe,
    vehicle: &Airframe,
    health: MotorHealth,
    params: &SupervisorParams,
    scenario: &StepScenario,
    policy: Box<dyn PolicyModel>,
    mut trace: impl FnMut(f64, &Vector3<f64>, &Vector3<f64>, f64),
) -> anyhow::Result<Tracking> {
    let step_ned_m = scenario.step_ned_m;
    let failures = Failure::lost_from_start(health);
    let config = SimConfig {
        seed: scenario.seed,
        failures,
        ..SimConfig::new(vehicle.clone())
    };
    let mut sim = propguard_sitl::Sim::new(config)?;
    sim.set_state(on_ground_below(&default_target(), scenario.heading_rad));
    let (step_s, end_s) = (10.0, 20.0);
    let mut target = default_target();
    let along_step = step_ned_m.try_normalize(0.0).unwrap_or_else(Vector3::zeros);
    let mut along_step_at_step_m: Option<f64> = None;
    let (mut ex, mut ey, mut ez, mut yaw, mut final_sum, mut final_n) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0, 0);
    let mut airborne_once = false;
    let mut survived = true;
    let params = SupervisorParams {
        after_fault: AfterFault::Follow,
        ..params.clone()
    };
    let mut flight = CoreFlight::with_lost(airframe, params, policy, health);
    let mut command = [0.0; MOTOR_COUNT];
    while sim.time_s() < end_s {
        if sim.time_s() >= step_s && along_step_at_step_m.is_none() {
            along_step_at_step_m = Some((sim.state().position_ned_m - target).dot(&along_step));
            target = default_target() + step_ned_m;
        }
        flight.fly_period(&mut sim, &target, &mut command);
        let s = sim.state();
        trace(sim.time_s(), &s.position_ned_m, &target, s.rate_body_rad_s.z);
        if touched_down(sim.contact(), &mut airborne_once) {
            survived = false;
            break;
        }
        if sim.time_s() >= step_s {
            let e = s.position_ned_m - target;
            ex = ex.max(e.x.abs());
            ey = ey.max(e.y.abs());
            ez = ez.max(e.z.abs());
            yaw = yaw.max(s.rate_body_rad_s.z.abs());
            if sim.time_s() >= end_s - 2.0 {
                final_sum += e.norm();
                final_n += 1;
            }
        }
    }
    Ok(Tracking {
        step_ned_m: step_ned_m.into(),
        heading_rad: scenario.heading_rad,
        motors: health.working_count(),
        failed: health.failed().map(|m| m.number()).collect(),
        max_err_x_m: ex,
        max_err_y_m: ey,
        max_err_z_m: ez,
        max_yaw_rate_rad_s: yaw,
        survived,
        final_err_m: if final_n > 0 {
            final_sum / f64::from(final_n)
        } else {
            f64::NAN
        },
        along_step_at_step_m: along_step_at_step_m.unwrap_or(f64::NAN),
    })
}

/// The tracking targets of the issue (the model-based reference's errors in
/// the paper's Table 1), per axis X, Y, Z (m), for three and two working motors.
pub fn tracking_target_m(motors: usize) -> Option<[f64; 3]> {
    match motors {
        3 => Some([0.7, 1.5, 0.4]),
        2 => Some([1.0, 1.0, 0.4]),
        _ => None,
    }
}

/// The `q` quantile (0..=1) of sorted, non-empty `v` by nearest rank.
pub fn nearest_rank(v: &[f64], q: f64) -> f64 {
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

/// Smallest, median, 90th percentile and largest of a set of numbers.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Spread {
    /// Smallest.
    pub min: f64,
    /// Median (nearest rank: the lower one of an even count).
    pub median: f64,
    /// 90th percentile (nearest rank).
    pub p90: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    /// The spread of `values` (NaN everywhere when there are none).
    pub fn of(values: impl IntoIterator<Item = f64>) -> Spread {
        let mut v: Vec<f64> = values.into_iter().collect();
        if v.is_empty() {
            return Spread {
                min: f64::NAN,
                median: f64::NAN,
                p90: f64::NAN,
                max: f64::NAN,
            };
        }
        v.sort_by(f64::total_cmp);
        Spread {
            min: v[0],
            median: nearest_rank(&v, 0.5),
            p90: nearest_rank(&v, 0.9),
            max: v[v.len() - 1],
        }
    }
}

/// The result of `eval tracking --runs N`: the step flight flown from N
/// take-off headings, stratified over the circle (flight i at
/// `(i + u)·2π/N`, u uniform from the seed). The paper's flight faces north
/// only; the hold error the step finds depends on where the take-off's
/// swing has left the vehicle, and so on the heading. This is the tracking
/// number that was not tuned on.
#[derive(Debug, Clone, Serialize)]
pub struct TrackingSpread {
    /// The step at t = 10 s (m, NED).
    pub step_ned_m: [f64; 3],
    /// Working motors.
    pub motors: usize,
    /// Failed motors.
    pub failed: Vec<u8>,
    /// Flights.
    pub runs: usize,
    /// Seed of the headings.
    pub seed: u64,
    /// Flights that survived.
    pub survived: usize,
    /// The targets per axis (m), if it has some for this motor count.
    pub target_m: Option<[f64; 3]>,
    /// Survivors within the target on all three axes.
    pub within_target: Option<usize>,
    /// Over the survivors: largest |error| in X after the step (m).
    pub max_err_x_m: Spread,
    /// The same in Y.
    pub max_err_y_m: Spread,
    /// The same in Z.
    pub max_err_z_m: Spread,
    /// The same for the yaw rate (rad/s).
    pub max_yaw_rate_rad_s: Spread,
    /// Over the survivors: the hold at the step, along it (m; see [`Tracking`]).
    pub along_step_at_step_m: Spread,
    /// The simulated vehicle (`--vehicle`).
    pub vehicle: String,
    /// Every flight.
    pub flights: Vec<Tracking>,
}

/// `runs` headings (rad, in (−π, π]), one in each of `runs` equal sectors
/// of the circle, where in its sector drawn from `seed`.
pub fn stratified_headings_rad(runs: usize, seed: u64) -> Vec<f64> {
    use rand::Rng;
    use std::f64::consts::{PI, TAU};
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..runs)
        .map(|i| {
            let u: f64 = rng.gen();
            let h = (i as f64 + u) * TAU / runs as f64;
            if h > PI {
                h - TAU
            } else {
                h
            }
        })
        .collect()
}

/// Fly the step scenario from `runs` headings (see [`TrackingSpread`]), in
/// parallel; flight `i` flies vehicle `i` of `vehicle` (one drawn per flight
/// for `envelope`).
#[allow(clippy::too_many_arguments)]
pub fn tracking_spread(
    airframe: &Airframe,
    vehicle: &VehicleSpec,
    health: MotorHealth,
    params: &SupervisorParams,
    step_ned_m: Vector3<f64>,
    runs: usize,
    seed: u64,
    policy: &PolicySource<'_>,
) -> anyhow::Result<TrackingSpread> {
    use rayon::prelude::*;
    if runs == 0 {
        anyhow::bail!("a tracking spread needs at least one flight");
    }
    let vehicles = vehicle.vehicles(airframe, seed, runs)?;
    let flights = stratified_headings_rad(runs, seed)
        .par_iter()
        .zip(&vehicles)
        .map(|(&heading_rad, (truth, _))| {
            let scenario = StepScenario {
                step_ned_m,
                heading_rad,
                seed,
            };
            tracking(
                airframe,
                truth,
                health,
                params,
                &scenario,
                policy(),
                |_, _, _, _| {},
            )
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let alive: Vec<&Tracking> = flights.iter().filter(|f| f.survived).collect();
    let spread = |f: fn(&Tracking) -> f64| Spread::of(alive.iter().map(|t| f(t)));
    let target_m = tracking_target_m(health.working_count());
    let within_target = target_m.map(|t| {
        alive
            .iter()
            .filter(|f| f.max_err_x_m <= t[0] && f.max_err_y_m <= t[1] && f.max_err_z_m <= t[2])
            .count()
    });
    Ok(TrackingSpread {
        step_ned_m: step_ned_m.into(),
        motors: health.working_count(),
        failed: health.failed().map(|m| m.number()).collect(),
        runs,
        seed,
        survived: alive.len(),
        target_m,
        within_target,
        max_err_x_m: spread(|t| t.max_err_x_m),
        max_err_y_m: spread(|t| t.max_err_y_m),
        max_err_z_m: spread(|t| t.max_err_z_m),
        max_yaw_rate_rad_s: spread(|t| t.max_yaw_rate_rad_s),
        along_step_at_step_m: spread(|t| t.along_step_at_step_m),
        vehicle: vehicle.label(),
        flights,
    })
}

/// The median by nearest rank (the lower one of an even count, as
/// [`Spread`]'s), NaN when empty.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    nearest_rank(v, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_failure_rate_median_is_the_spread_median() {
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.0);
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert!(median(&mut []).is_nan());
        let mut v = [0.3, 0.1, 0.4, 0.2, 0.9, 0.5];
        let m = median(&mut v);
        assert_eq!(m, Spread::of(v).median);
    }

    #[test]
    fn a_spread_is_min_median_p90_max_and_nan_when_empty() {
        let s = Spread::of((1..=10).rev().map(f64::from));
        assert_eq!(
            s,
            Spread {
                min: 1.0,
                median: 5.0,
                p90: 9.0,
                max: 10.0
            }
        );
        let one = Spread::of([0.5]);
        assert_eq!(
            one,
            Spread {
                min: 0.5,
                median: 0.5,
                p90: 0.5,
                max: 0.5
            }
        );
        let none = Spread::of([]);
        assert!(none.min.is_nan() && none.median.is_nan() && none.p90.is_nan() && none.max.is_nan());
    }

    #[test]
    fn headings_fall_one_in_each_sector_and_follow_the_seed() {
        use std::f64::consts::{PI, TAU};
        let runs = 12;
        let a = stratified_headings_rad(runs, 1001);
        assert_eq!(a.len(), runs);
        for (i, h) in a.iter().enumerate() {
            assert!(*h > -PI && *h <= PI, "{h}");
            let sector = (h.rem_euclid(TAU) / (TAU / runs as f64)).floor() as usize;
            assert_eq!(sector, i, "heading {h} of flight {i}");
        }
        assert_eq!(a, stratified_headings_rad(runs, 1001));
        assert_ne!(a, stratified_headings_rad(runs, 1002));
    }
}
