//! Evaluation campaigns. Failure rate (the paper's protocol): N vehicles
//! start with orientation uniform on SO(3) and position, velocity and body
//! rate uniform in [−1, 1] around a target 5 m above the ground; a run fails
//! when the vehicle touches the ground within the flight time. The built-in
//! flight controller flies the same initial states as the baseline.

use nalgebra::Vector3;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::observation::ObservationV1;
use propguard_core::shown_target::{ShownTarget, TargetShaping};
use propguard_core::Airframe;
use propguard_sitl::fc::{Autopilot, PositionSetpoint};
use propguard_sitl::{BatchSim, BodyState, Contact, Failure, SimConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::env::{default_target, initial_state, touched_down, ActionMap, InitialStates};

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
/// vehicle's commands; returns each vehicle's final state and whether it touched the ground.
pub fn fly_batch(
    airframe: &Airframe,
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

/// Observations `[n][18]` of a batch against each vehicle's shown target,
/// as `map`'s policy sees them.
pub fn batch_observations(batch: &BatchSim, map: &ActionMap, shown: &[Vector3<f64>]) -> Vec<f32> {
    let mut out = Vec::with_capacity(batch.len() * 18);
    for (i, target) in shown.iter().enumerate().take(batch.len()) {
        let b = batch.body(i);
        let o = ObservationV1::new(
            &b.rotation(),
            &b.position_ned_m,
            target,
            &b.velocity_ned_m_s,
            &b.rate_body_rad_s,
        );
        out.extend(map.policy_input(&o));
    }
    out
}

/// Failure rate of a policy (`act`: raw observations → actions), its
/// target shaped by `shaping` (one shaping state per vehicle), and of the
/// FC baseline.
#[allow(clippy::too_many_arguments)]
pub fn failure_rate(
    airframe: &Airframe,
    health: MotorHealth,
    map: &ActionMap,
    shaping: &TargetShaping,
    runs: usize,
    seed: u64,
    flight_s: f64,
    act: impl Fn(&[f32]) -> Vec<f32>,
) -> anyhow::Result<FailureRate> {
    let starts = initial_states(airframe, health, runs, seed);
    let steps = (flight_s * 100.0).round() as usize;
    let k = health.working_count();
    let mut pending: Option<Vec<[f64; MOTOR_COUNT]>> = None;
    let mut shapes = vec![ShownTarget::new(shaping, k); runs];
    let target = default_target();
    let policy = fly_batch(airframe, health, &starts, steps, |batch| {
        let shown: Vec<Vector3<f64>> = shapes
            .iter_mut()
            .enumerate()
            .map(|(i, s)| {
                s.update(
                    &batch.position_ned_m[i],
                    &batch.velocity_ned_m_s[i],
                    &target,
                    0.01,
                )
            })
            .collect();
        let actions = act(&batch_observations(batch, map, &shown));
        let now: Vec<[f64; MOTOR_COUNT]> = (0..batch.len())
            .map(|i| {
                let b = batch.body(i);
                map.commands(&b.rotation(), &b.rate_body_rad_s, &actions[i * k..(i + 1) * k])
            })
            .collect();
        if map.action_delay_steps == 0 {
            return now;
        }
        // One period of delay, starting from the hover command (zero action).
        if pending.is_none() {
            let zero = vec![0.0; k];
            let hover = (0..batch.len())
                .map(|i| {
                    let b = batch.body(i);
                    map.commands(&b.rotation(), &b.rate_body_rad_s, &zero)
                })
                .collect();
            pending = Some(hover);
        }
        pending.replace(now).unwrap_or_default()
    })?;
    let mut fcs: Vec<Autopilot> = starts
        .iter()
        .map(|_| {
            let mut ap = Autopilot::new(airframe, 0.01);
            // A fresh autopilot is always willing to hold; an error here is a bug in the target.
            let _ = ap.engage_in_flight(PositionSetpoint {
                position_ned_m: target,
                yaw_rad: 0.0,
            });
            ap
        })
        .collect();
    let baseline = fly_batch(airframe, health, &starts, steps, |batch| {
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
    for ((s, (_, p)), (_, f)) in starts.iter().zip(&policy).zip(&baseline) {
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
    Ok(FailureRate {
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
}

/// The paper's step at t = 10 s: +1 m in Y (east).
pub const PAPER_STEP_NED_M: Vector3<f64> = Vector3::new(0.0, 1.0, 0.0);

/// The paper's step scenario: take off from the ground to 5 m, at t = 10 s
/// the target steps by `step_ned_m` (the paper's: +1 m in Y,
/// [`PAPER_STEP_NED_M`]); errors are measured from the step to t = 20 s
/// against the new target. The policy is shown the target shaped by
/// `shaping` (ramped, trimmed). `trace` receives (t, position, target, yaw rate) each tick.
#[allow(clippy::too_many_arguments)]
pub fn tracking(
    airframe: &Airframe,
    health: MotorHealth,
    map: &ActionMap,
    shaping: &TargetShaping,
    step_ned_m: Vector3<f64>,
    seed: u64,
    act: impl Fn(&[f32]) -> Vec<f32>,
    mut trace: impl FnMut(f64, &Vector3<f64>, &Vector3<f64>, f64),
) -> anyhow::Result<Tracking> {
    let failures = Failure::lost_from_start(health);
    let config = SimConfig {
        seed,
        failures,
        ..SimConfig::new(airframe.clone())
    };
    let mut sim = propguard_sitl::Sim::new(config)?;
    let (step_s, end_s) = (10.0, 20.0);
    let mut target = default_target();
    let (mut ex, mut ey, mut ez, mut yaw, mut final_sum, mut final_n) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0, 0);
    let mut airborne_once = false;
    let mut held: Option<[f64; MOTOR_COUNT]> = None;
    let mut survived = true;
    let mut shown = ShownTarget::new(shaping, health.working_count());
    while sim.time_s() < end_s {
        if sim.time_s() >= step_s {
            target = default_target() + step_ned_m;
        }
        let b = *sim.state();
        let o = ObservationV1::new(
            &b.rotation(),
            &b.position_ned_m,
            &shown.update(&b.position_ned_m, &b.velocity_ned_m_s, &target, 0.01),
            &b.velocity_ned_m_s,
            &b.rate_body_rad_s,
        );
        let action = act(&map.policy_input(&o));
        let command = map.commands(&b.rotation(), &b.rate_body_rad_s, &action);
        let command = if map.action_delay_steps == 0 {
            command
        } else {
            let zero = vec![0.0; health.working_count()];
            held.replace(command)
                .unwrap_or_else(|| map.commands(&b.rotation(), &b.rate_body_rad_s, &zero))
        };
        sim.step(&command);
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
    })
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
