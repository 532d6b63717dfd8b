//! `eval detection`: how fast and how reliably a detector names a lost
//! motor, and how often it cries wolf, over simulated flights
//! (DESIGN.md "Evaluation protocol"; issue 8).
//!
//! Protocol:
//! 1. Calibration set (seed `--calibration-seed`, by default derived from
//!    `--seed` and never equal to it): healthy FC flights identify the
//!    residual model (`--model identified`, the default; `nominal` uses the
//!    airframe's values); then healthy and failure flights are flown with the
//!    detector's raw evidence recorded, and the debounce (ticks, threshold)
//!    is chosen for zero false alarms there, each tick count's threshold
//!    checked out of sample on the other half of the flights
//!    ([`campaign::choose`]). The identification leaves yaw nominal as the
//!    daemon does (`--experiment identify_yaw=true` fits it too). With
//!    `--model in-flight` nothing is identified offline: every flight, of
//!    calibration and of evaluation, starts from the nominal model and
//!    identifies its own on the daemon's shipped schedule, as the daemon
//!    does on a vehicle's first flight.
//! 2. Evaluation set (`--seed`): `--flights` failure flights (a random motor,
//!    at a random time in flight) and `--healthy-hours` of healthy flights
//!    (60 s each), flown with the online detector. Every flight's residual
//!    detector, in calibration and evaluation, is the daemon's own object
//!    ([`propguard_core::detector::Residual`], which its supervisor steps,
//!    built by [`campaign::ResidualSetup`]). Latency = confirmed
//!    verdict − fault time; a detection later than 1 s (or none before a
//!    crash) is a miss; naming another motor is a wrong motor; every
//!    confirmed verdict in healthy flight (healthy flights and the healthy
//!    part of failure flights) is a false alarm (the detector is reset and
//!    flies on). `window_accuracy` is the fraction of airborne ticks (healthy
//!    flights whole, failure flights up to 0.5 s after the fault) at which
//!    the debounced verdict equals the truth.
//!
//! Output: a human summary, then the JSON of DESIGN.md's contract as the last
//! line of stdout (`{"latency_s": {"median","p95","max"}, "misses",
//! "wrong_motor", "false_alarms", "healthy_hours", "false_alarms_per_hour",
//! "window_accuracy", …}` — more keys follow the contract's, among them
//! `false_alarm_flights`: each false alarm's flight index, time, motor and
//! score, to fly it again), also written to `--out` with a PNG beside it.
//!
//! Scenario switches for the robustness cases: `--loss
//! total|partial|gradual` (partial keeps 50 %; gradual ramps to zero over
//! 0.5 s), `--misalign-ticks N` (command stamps N ticks late; negative
//! early), `--sample-loss P` (gyro and command samples lost, in bursts),
//! `--inertia-scale`, `--lag-s` (the real vehicle differs from the
//! airframe), `--vehicle envelope|FILE` (a vehicle per flight from the
//! envelope, the calibration flights' own drawn from the calibration seed),
//! `--experiment efficiency_spread=F` (±5 % per motor by default). The
//! residual model judges with the daemon's shipped model uncertainty
//! (`--experiment model_uncertainty=false`: without). The daemon's own
//! threshold and debounce, never recalibrated, are `eval system`'s. The other switches of measurements that no default run needs
//! are keys of `--experiment KEY=VALUE` too ([`experiment`]).

pub mod campaign;
pub mod dataset;
pub mod experiment;
pub mod flights;
pub mod fused;
pub mod learned;
mod report;
pub mod tail;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use propguard_core::detect::{AlignConfig, DebounceConfig, ResidualConfig, ResidualModel};
use propguard_core::detector::SHIPPED_IDENTIFY;
use propguard_core::Airframe;
use serde::Serialize;

use campaign::{Choice, ResidualSetup, Scored, Stats};
use experiment::Experiments;
use flights::{LossKind, Pilot, Scenario, StageKind};
use report::{plot, print_summary, write_result};

/// `--stage`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StageArg {
    /// Four motors → three.
    #[value(name = "4to3")]
    FourToThree,
    /// Three motors → two (the opposite of the first failure).
    #[value(name = "3to2")]
    ThreeToTwo,
}

/// `--regime`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RegimeArg {
    /// The built-in flight controller flies until the fault (on-fault mode).
    Fc,
    /// A policy flies from the start (paper mode; stage 3→2: the 3-motor policy).
    Policy,
}

/// `--detector`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DetectorArg {
    /// The LSTM detectors (onnx/detector_4to3.onnx, onnx/detector_3to2.onnx).
    Lstm,
    /// The physics-residual detector.
    Residual,
    /// LSTM and residual fused (needs the LSTMs).
    Fused,
}

/// `--model`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelArg {
    /// Identified from healthy calibration flights, flown as the daemon
    /// flies a saved identification.
    Identified,
    /// The airframe's nominal values, identified in flight on the daemon's
    /// shipped schedule from each flight's start: the daemon's first flight
    /// of a vehicle.
    InFlight,
    /// The airframe's nominal values (`[identify]` off).
    Nominal,
}

/// `--loss`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LossArg {
    /// Total loss at once.
    Total,
    /// Half the thrust lost at once.
    Partial,
    /// All thrust lost over 0.5 s.
    Gradual,
}

/// Arguments of `propguard-train eval detection`.
#[derive(Debug, Clone, clap::Args)]
pub struct DetectionArgs {
    /// Stage: 4to3 or 3to2.
    #[arg(long, value_enum, default_value = "4to3")]
    pub stage: StageArg,
    /// Who flies: fc (built-in autopilot, stage 4to3) or policy.
    #[arg(long, value_enum, default_value = "fc")]
    pub regime: RegimeArg,
    /// Detector: residual (lstm and fused need the LSTM detectors).
    #[arg(long, value_enum, default_value = "residual")]
    pub detector: DetectorArg,
    /// Failure flights evaluated.
    #[arg(long, default_value_t = 1000)]
    pub flights: usize,
    /// Healthy flight hours evaluated (in 60 s flights, besides the healthy part of failure flights).
    #[arg(long, default_value_t = 10.0)]
    pub healthy_hours: f64,
    /// Seed of the evaluation flights (never a calibration seed).
    #[arg(long, default_value_t = 2001)]
    pub seed: u64,
    /// Seed of the identification and calibration flights (default: derived from --seed).
    #[arg(long)]
    pub calibration_seed: Option<u64>,
    /// Calibration failure flights (default: half of --flights, at least 100).
    #[arg(long)]
    pub calibration_flights: Option<usize>,
    /// Calibration healthy hours (default: --healthy-hours).
    #[arg(long)]
    pub calibration_hours: Option<f64>,
    /// Healthy FC flights (60 s) the model is identified from.
    #[arg(long, default_value_t = 10)]
    pub identification_flights: usize,
    /// Residual model: identified (default) or nominal.
    #[arg(long, value_enum, default_value = "identified")]
    pub model: ModelArg,
    /// Residual threshold at least the level a tail fitted to the calibration
    /// flights' healthy maxima exceeds this often per flight-hour (0: off).
    #[arg(long, default_value_t = tail::DEFAULT_RATE_PER_H)]
    pub tail_rate_per_h: f64,
    /// Least-squares window (ticks).
    #[arg(long, default_value_t = 6)]
    pub window: usize,
    /// Failure kind.
    #[arg(long, value_enum, default_value = "total")]
    pub loss: LossArg,
    /// Command stamps this many 10 ms ticks late (negative: early).
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    pub misalign_ticks: i32,
    /// Telemetry loss: each gyro and command sample lost with this probability (bursts of 4 in 10 % of losses).
    #[arg(long, default_value_t = 0.0)]
    pub sample_loss: f64,
    /// The real vehicle's inertia relative to the airframe's.
    #[arg(long, default_value_t = 1.0)]
    pub inertia_scale: f64,
    /// The real vehicle's motor time constant (s) (default: the airframe's).
    #[arg(long)]
    pub lag_s: Option<f64>,
    /// The paper's scenario (FC): take off to 5 m, +1 m step in Y and the fault at t = 10 s.
    #[arg(long)]
    pub paper_step: bool,
    /// The built-in FC's setpoints in flight (--regime fc): single-axis steps, or a ground station's.
    #[arg(long, value_enum, default_value = "steps")]
    pub setpoints: flights::Setpoints,
    #[command(flatten)]
    pub shaping: learned::ShapingArg,
    /// LSTM detector ONNX for --detector lstm (default onnx/detector_4to3.onnx or onnx/detector_3to2.onnx).
    #[arg(long)]
    pub detector_model: Option<PathBuf>,
    /// Policy ONNX for --regime policy (default onnx/policy_4.onnx or onnx/policy_3.onnx).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Airframe preset or TOML file: what the detector, FC and policy believe.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
    /// Vehicle the simulator flies: `nominal` (the airframe), `envelope`
    /// (one drawn per flight; the calibration flights draw theirs from the
    /// calibration seed, so the threshold is never chosen on the vehicles
    /// evaluated) or a preset / TOML file.
    #[arg(long, default_value = "nominal")]
    pub vehicle: String,
    /// Also write the JSON here (and a PNG beside it).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// Experiment switch KEY=VALUE, repeatable (keys: see --help).
    #[arg(
        long = "experiment",
        value_name = "KEY=VALUE",
        value_parser = experiment::parse_setting,
        long_help = experiment::help()
    )]
    pub experiments: Vec<experiment::Setting>,
}

impl DetectionArgs {
    /// The experiment switches of `--experiment` (the default run's without it).
    pub fn experiments(&self) -> anyhow::Result<Experiments> {
        Experiments::from_settings(&self.experiments)
    }
}

/// Latency statistics (s).
#[derive(Debug, Clone, Serialize)]
pub struct LatencyS {
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Largest.
    pub max: f64,
}

/// The JSON of `eval detection` (the contract's keys first).
#[derive(Debug, Clone, Serialize)]
pub struct DetectionResult {
    /// Latency of correct detections (s).
    pub latency_s: LatencyS,
    /// Failures not detected within 1 s.
    pub misses: usize,
    /// Failures attributed to another motor.
    pub wrong_motor: usize,
    /// Confirmed verdicts in healthy flight.
    pub false_alarms: usize,
    /// Healthy airborne time evaluated (h).
    pub healthy_hours: f64,
    /// false_alarms / healthy_hours.
    pub false_alarms_per_hour: f64,
    /// Fraction of scored ticks with the right debounced verdict.
    pub window_accuracy: f64,
    /// Each false alarm: its flight, time, motor and score.
    pub false_alarm_flights: Vec<FalseAlarm>,
    /// Stage, regime, detector, model.
    pub stage: &'static str,
    /// Who flew.
    pub regime: &'static str,
    /// Which detector.
    pub detector: &'static str,
    /// identified | nominal.
    pub model: &'static str,
    /// Failure flights.
    pub flights: usize,
    /// Correct detections.
    pub detected: usize,
    /// Evaluation seed.
    pub seed: u64,
    /// Calibration seed.
    pub calibration_seed: u64,
    /// Debounce chosen.
    pub threshold: f64,
    /// Debounce ticks chosen.
    pub debounce_ticks: u32,
    /// Window (ticks).
    pub window_ticks: usize,
    /// Per lost motor (M1..M4): failures, correct detections and their latency.
    pub per_motor: Vec<MotorResult>,
    /// Flight-level confusion: row = motor lost (M1..M4), column = motor named
    /// (M1..M4), then "none within 1 s".
    pub confusion: Vec<[usize; 5]>,
    /// Latency of failures while the lost motor was commanded below 15 % (the slow tail).
    pub low_command_latency_s: LatencyS,
    /// How many such failures.
    pub low_command_failures: usize,
    /// Scenario.
    pub scenario: serde_json::Value,
    /// Identification and alignment.
    pub identification: serde_json::Value,
    /// Alignment of the streams as the detector saw them.
    pub alignment: serde_json::Value,
    /// Calibration details.
    pub calibration: Choice,
    /// Wall time (s).
    pub wall_s: f64,
}

/// One false alarm of the evaluation: which flight, then when, on which motor
/// and at what score (serialized flat: `{"flight", "t_s", "motor", "score"}`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FalseAlarm {
    /// The flight's index among the evaluated flights (failure flights first,
    /// then healthy ones; the specs follow from the seed and the counts).
    pub flight: usize,
    /// When, on which motor, at what score.
    #[serde(flatten)]
    pub alarm: campaign::AlarmAt,
}

/// One motor's line of the result.
#[derive(Debug, Clone, Serialize)]
pub struct MotorResult {
    /// PX4 number.
    pub motor: u8,
    /// Failures of this motor.
    pub failures: usize,
    /// Detected and named correctly.
    pub detected: usize,
    /// Latency of those (s).
    pub latency_s: LatencyS,
}

fn latency(s: Stats) -> LatencyS {
    LatencyS {
        median: s.median,
        p95: s.p95,
        max: s.max,
    }
}

/// Run `eval detection`: prints a summary and the JSON last.
pub fn run_detection_eval(args: &DetectionArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    anyhow::ensure!(
        args.flights > 0 || args.healthy_hours > 0.0,
        "nothing to evaluate: --flights 0 and --healthy-hours 0"
    );
    anyhow::ensure!(
        args.healthy_hours.is_finite() && args.healthy_hours >= 0.0,
        "--healthy-hours must be ≥ 0"
    );
    let x = args.experiments()?;
    args.setpoints
        .check(args.regime == RegimeArg::Fc, args.paper_step)?;
    let tail_rate = tail::rate_arg(args.tail_rate_per_h)?;
    anyhow::ensure!(
        (0.0..0.5).contains(&args.sample_loss),
        "--sample-loss must be in [0, 0.5)"
    );
    anyhow::ensure!(
        args.inertia_scale.is_finite() && args.inertia_scale > 0.0,
        "--inertia-scale must be > 0"
    );
    if let Some(l) = args.lag_s {
        anyhow::ensure!(l.is_finite() && l > 0.0, "--lag-s must be > 0");
    }
    let airframe = Airframe::resolve(&args.airframe)?;
    let stage = match args.stage {
        StageArg::FourToThree => StageKind::FourToThree,
        StageArg::ThreeToTwo => StageKind::ThreeToTwo,
    };
    let pilot = pilot(args.regime, stage, args.policy.clone())?;
    let calibration_seed = args.calibration_seed.unwrap_or(args.seed ^ 0xCA11_B8A7_E5EE_D000);
    anyhow::ensure!(
        calibration_seed != args.seed,
        "--calibration-seed must differ from --seed (evaluation seeds are never calibration seeds)"
    );
    let loss = match args.loss {
        LossArg::Total => LossKind::Total,
        LossArg::Partial => LossKind::Partial(0.5),
        LossArg::Gradual => LossKind::Gradual(0.5),
    };
    let scenario = Scenario {
        nominal: airframe.clone(),
        stage,
        pilot,
        loss,
        misalign_ticks: args.misalign_ticks,
        sample_loss: args.sample_loss,
        inertia_scale: args.inertia_scale,
        true_lag_s: args.lag_s,
        efficiency_spread: x.efficiency_spread,
        healthy_flight_s: 60.0,
        paper_step: args.paper_step,
        vehicle_spread: None,
        vehicle: crate::vehicle::VehicleSpec::parse(&args.vehicle)?,
        setpoints: args.setpoints,
        target_shaping: args.shaping.shaping(),
    };
    let quiet = args.quiet;
    if args.detector == DetectorArg::Lstm {
        return run_lstm_eval(args, &x, &scenario, calibration_seed, started);
    }

    // 1. The model.
    let mut nominal = ResidualModel::from_airframe(&airframe, 0.02, 0.01);
    nominal.rotor_terms = x.rotor_terms;
    if x.model_uncertainty {
        nominal.uncertainty = propguard_core::detector::ResidualSettings::SHIPPED.uncertainty;
    }
    let (saved, identification) = match args.model {
        ModelArg::Nominal => (None, serde_json::json!({"model": "nominal"})),
        ModelArg::InFlight => (
            None,
            serde_json::json!({
                "model": "in-flight",
                "solve_every_s": SHIPPED_IDENTIFY.solve_every_s,
                "until_s": SHIPPED_IDENTIFY.until_s,
            }),
        ),
        ModelArg::Identified => {
            let specs = scenario.identification_specs(calibration_seed, args.identification_flights.max(1));
            let id = campaign::identify(&scenario, &nominal, &specs, x.identify_yaw, quiet)?;
            let true_delay_s = -0.01 * f64::from(args.misalign_ticks);
            let json = serde_json::json!({
                "model": "identified",
                "flights": specs.len(),
                "samples": id.samples,
                "lag_s": id.lag_s,
                "delay_s": id.delay_s,
                "true_delay_s": true_delay_s,
                "alignment_error_s": id.delay_s - true_delay_s,
                "inertia_kg_m2": id.inertia_kg_m2,
                "true_inertia_kg_m2": airframe.inertia_kg_m2.map(|i| i * args.inertia_scale),
                "fit_rms_rad_s2": id.fit_rms_rad_s2,
                "nominal_rms_rad_s2": id.nominal_rms_rad_s2,
                "clamped": id.clamped,
                "at_grid_edge": id.at_grid_edge,
                "at_bounds": id.at_bounds(),
                "identify_yaw": x.identify_yaw,
            });
            (Some(id), json)
        }
    };

    // 2. Calibration.
    let cal_flights = args.calibration_flights.unwrap_or((args.flights / 2).max(100));
    let cal_hours = args.calibration_hours.unwrap_or(args.healthy_hours);
    let cal_specs = scenario.specs(calibration_seed, cal_flights, cal_hours);
    let base = ResidualConfig {
        window_ticks: args.window,
        align: AlignConfig {
            max_bridged_hole_s: x.bridge_ms * 1e-3,
            bridged_std_scale: x.bridged_std_scale,
            ..AlignConfig::default()
        },
        ..ResidualConfig::default()
    };
    // The daemon's detector object with its identification: a saved
    // identification is flown from the start (and replaced only by one from
    // more data); with `in-flight`, each flight identifies its own from takeoff.
    let setup = ResidualSetup {
        nominal,
        config: base,
        saved,
        identify: (args.model != ModelArg::Nominal).then_some(SHIPPED_IDENTIFY),
    };
    let traces = campaign::trace(&scenario, &setup, &cal_specs, quiet)?;
    let margin = x.threshold_margin;
    let choice = campaign::choose(&traces, |m| (m * margin).max(10.0), tail_rate);
    drop(traces);

    // 3. Evaluation.
    let setup = setup.with_config(ResidualConfig {
        debounce: DebounceConfig {
            threshold: choice.threshold,
            ticks: choice.ticks,
        },
        ..base
    });
    let specs = scenario.specs(args.seed, args.flights, args.healthy_hours);
    if args.detector == DetectorArg::Fused {
        let ctx = FusedContext {
            residual: &setup,
            cal_specs: &cal_specs,
            specs: &specs,
            identification,
            calibration_seed,
            choice,
            experiments: x,
        };
        return run_fused_eval(args, &scenario, ctx, started);
    }
    let scored = campaign::score(&scenario, &setup, &specs, quiet)?;
    let result = summarize(
        "residual",
        args,
        &x,
        &scenario,
        &scored,
        choice,
        identification,
        calibration_seed,
        started,
    );

    print_summary("residual", &result);
    write_result(args, &result, &scored)
}

#[allow(clippy::too_many_arguments)]
fn summarize(
    detector: &'static str,
    args: &DetectionArgs,
    experiments: &Experiments,
    scenario: &Scenario,
    scored: &[Scored],
    choice: Choice,
    identification: serde_json::Value,
    calibration_seed: u64,
    started: Instant,
) -> DetectionResult {
    let mut latencies = Vec::new();
    let mut low = Vec::new();
    let (mut misses, mut wrong, mut low_count) = (0, 0, 0);
    for s in scored {
        let Some((motor, found)) = s.failure else { continue };
        let is_low = s.command_at_fault < 0.15;
        low_count += usize::from(is_low);
        match found {
            Some((m, l)) if m == motor => {
                latencies.push(l);
                if is_low {
                    low.push(l);
                }
            }
            Some(_) => wrong += 1,
            None => misses += 1,
        }
    }
    let mut confusion = vec![[0usize; 5]; 4];
    let mut per_motor_latency: Vec<Vec<f64>> = vec![Vec::new(); 4];
    for s in scored {
        let Some((motor, found)) = s.failure else { continue };
        let row = &mut confusion[motor.index()];
        match found {
            Some((m, l)) => {
                row[m.index()] += 1;
                if m == motor {
                    per_motor_latency[motor.index()].push(l);
                }
            }
            None => row[4] += 1,
        }
    }
    let per_motor = per_motor_latency
        .into_iter()
        .enumerate()
        .map(|(i, l)| MotorResult {
            motor: i as u8 + 1,
            failures: confusion[i].iter().sum(),
            detected: l.len(),
            latency_s: latency(Stats::of(l)),
        })
        .collect();
    let false_alarms: usize = scored.iter().map(|s| s.false_alarms()).sum();
    let false_alarm_flights = scored
        .iter()
        .enumerate()
        .flat_map(|(flight, s)| s.alarms.iter().map(move |&alarm| FalseAlarm { flight, alarm }))
        .collect();
    let healthy_hours = scored.iter().map(|s| s.healthy_s).sum::<f64>() / 3600.0;
    let (ticks, right) = scored
        .iter()
        .fold((0, 0), |a, s| (a.0 + s.ticks.0, a.1 + s.ticks.1));
    let sum = |f: fn(&Scored) -> u64| scored.iter().map(f).sum::<u64>();
    let alignment = serde_json::json!({
        "command_delay_s": scored.first().map(|s| s.alignment.command_delay_s),
        "intervals_evaluated": sum(|s| s.alignment.intervals_evaluated),
        "intervals_held": sum(|s| s.alignment.intervals_held),
        "intervals_skipped_gap": sum(|s| s.alignment.intervals_skipped_gap),
        "intervals_skipped_stale": sum(|s| s.alignment.intervals_skipped_stale),
        "samples_dropped": sum(|s| s.alignment.samples_dropped),
        "max_abs_skew_s": scored.iter().map(|s| s.alignment.max_abs_skew_s).fold(0.0, f64::max),
        "interval_max_s": scored.iter().map(|s| s.alignment.interval_max_s).fold(0.0, f64::max),
    });
    let detected = latencies.len();
    DetectionResult {
        latency_s: latency(Stats::of(latencies)),
        misses,
        wrong_motor: wrong,
        false_alarms,
        healthy_hours,
        false_alarms_per_hour: if healthy_hours > 0.0 {
            false_alarms as f64 / healthy_hours
        } else {
            f64::NAN
        },
        window_accuracy: if ticks > 0 {
            right as f64 / ticks as f64
        } else {
            f64::NAN
        },
        false_alarm_flights,
        stage: match args.stage {
            StageArg::FourToThree => "4to3",
            StageArg::ThreeToTwo => "3to2",
        },
        regime: match args.regime {
            RegimeArg::Fc => "fc",
            RegimeArg::Policy => "policy",
        },
        detector,
        model: match args.model {
            ModelArg::Identified => "identified",
            ModelArg::InFlight => "in-flight",
            ModelArg::Nominal => "nominal",
        },
        flights: args.flights,
        detected,
        seed: args.seed,
        calibration_seed,
        threshold: choice.threshold,
        debounce_ticks: choice.ticks,
        window_ticks: args.window,
        per_motor,
        confusion,
        low_command_latency_s: latency(Stats::of(low)),
        low_command_failures: low_count,
        scenario: serde_json::json!({
            "airframe": scenario.nominal.name,
            "paper_step": scenario.paper_step,
            "setpoints": scenario.setpoints.name(),
            "loss": format!("{:?}", scenario.loss),
            "misalign_ticks": scenario.misalign_ticks,
            "sample_loss": scenario.sample_loss,
            "bridge_ms": experiments.bridge_ms,
            "bridged_std_scale": experiments.bridged_std_scale,
            "vehicle": scenario.vehicle.label(),
            "inertia_scale": scenario.inertia_scale,
            "lag_s": scenario.true_lag_s,
            "efficiency_spread": scenario.efficiency_spread,
            "rotor_terms": experiments.rotor_terms,
            "noise": "attitude 0.5°, gyro 0.02 rad/s, position 2 cm, velocity 3 cm/s",
            "wind": "mean 0–3 m/s, gusts 0.5–2.5 m/s (1 s)",
        }),
        identification,
        alignment,
        calibration: choice,
        wall_s: started.elapsed().as_secs_f64(),
    }
}

/// Who flies for `regime` at `stage`: the FC, or the policy from `policy`
/// (default `onnx/policy_4.onnx` for 4→3, `onnx/policy_3.onnx` for 3→2).
pub fn pilot(regime: RegimeArg, stage: StageKind, policy: Option<PathBuf>) -> anyhow::Result<Pilot> {
    Ok(match (regime, stage) {
        (RegimeArg::Fc, StageKind::FourToThree) => Pilot::Fc,
        (RegimeArg::Fc, StageKind::ThreeToTwo) => anyhow::bail!(
            "--stage 3to2 --regime fc: the built-in flight controller cannot fly on three motors; \
             use --regime policy (the 3-motor policy flies after the first failure)"
        ),
        (RegimeArg::Policy, _) => {
            let motors = if stage == StageKind::FourToThree { 4 } else { 3 };
            let path = policy.unwrap_or_else(|| PathBuf::from(format!("onnx/policy_{motors}.onnx")));
            let file = crate::onnx::PolicyFile::read(&path).with_context(|| {
                format!(
                    "--regime policy needs a {motors}-motor policy (not available yet?); give --policy FILE"
                )
            })?;
            anyhow::ensure!(
                file.mlp.outputs() == motors,
                "{}: {} outputs, not a {motors}-motor policy",
                path.display(),
                file.mlp.outputs()
            );
            Pilot::Policy(Arc::new(file))
        }
    })
}

/// `eval detection --detector lstm`: the detector's own debounce (from its
/// metadata, chosen on its validation flights) over the evaluation flights.
fn run_lstm_eval(
    args: &DetectionArgs,
    experiments: &Experiments,
    scenario: &Scenario,
    calibration_seed: u64,
    started: Instant,
) -> anyhow::Result<()> {
    let (path, file, layout, debounce) = load_lstm(args, scenario)?;
    let specs = scenario.specs(args.seed, args.flights, args.healthy_hours);
    let bar = campaign::progress(specs.len(), "evaluation flights", args.quiet);
    let mut scored = Vec::with_capacity(specs.len());
    let hidden = indicatif::ProgressBar::hidden();
    for chunk in specs.chunks(16) {
        let ds = dataset::record(
            scenario,
            chunk,
            propguard_core::detect::FeatureLayout::V1Commands,
            "",
            &hidden,
        )?;
        scored.extend(learned::score_all(&file.net, &ds, file.steps, debounce)?);
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let choice = Choice {
        ticks: debounce.ticks,
        threshold: debounce.threshold,
        healthy_max_score: Vec::new(),
        calibration_median_s: Vec::new(),
        calibration_errors: Vec::new(),
        calibration_held_out_false_alarms: Vec::new(),
        tail_rate_per_h: None,
        tail_level: Vec::new(),
        tails: Vec::new(),
        calibration_healthy_hours: f64::NAN,
        calibration_failures: 0,
    };
    let identification = serde_json::json!({
        "model": path.display().to_string(),
        "layout": layout.id(),
        "window_steps": file.steps,
        "hidden": file.net.shape.hidden,
        "debounce": "from the model's metadata (chosen on its validation flights)",
    });
    let mut result = summarize(
        "lstm",
        args,
        experiments,
        scenario,
        &scored,
        choice,
        identification,
        calibration_seed,
        started,
    );
    result.model = "lstm";
    result.window_ticks = file.steps;
    print_summary("lstm", &result);
    write_result(args, &result, &scored)
}

/// The LSTM detector of `--detector-model` (default onnx/detector_<stage>.onnx):
/// path, file, layout and its debounce from the metadata.
#[allow(clippy::type_complexity)]
fn load_lstm(
    args: &DetectionArgs,
    scenario: &Scenario,
) -> anyhow::Result<(
    PathBuf,
    crate::onnx::DetectorFile,
    propguard_core::detect::FeatureLayout,
    DebounceConfig,
)> {
    let stage_name = dataset::stage_name(scenario.stage);
    let path = args
        .detector_model
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("onnx/detector_{stage_name}.onnx")));
    let file = crate::onnx::DetectorFile::read(&path).context("--detector lstm needs a detector model")?;
    anyhow::ensure!(
        file.meta("stage") == Some(stage_name),
        "{}: a {:?} detector, not {stage_name}",
        path.display(),
        file.meta("stage")
    );
    let layout = file
        .meta("observation_layout")
        .and_then(propguard_core::detect::FeatureLayout::from_id)
        .with_context(|| format!("{}: unknown observation_layout", path.display()))?;
    anyhow::ensure!(
        layout.width() == file.net.shape.inputs,
        "{}: layout width vs model inputs",
        path.display()
    );
    let number = |k: &str| -> anyhow::Result<f64> {
        file.meta(k)
            .and_then(|v| v.parse().ok())
            .with_context(|| format!("{}: metadata {k} missing or not a number", path.display()))
    };
    let debounce = DebounceConfig {
        threshold: number("debounce_threshold")?,
        ticks: (number("debounce_ticks")? as u32).max(1),
    };
    Ok((path, file, layout, debounce))
}

struct FusedContext<'a> {
    residual: &'a ResidualSetup,
    cal_specs: &'a [flights::FlightSpec],
    specs: &'a [flights::FlightSpec],
    identification: serde_json::Value,
    calibration_seed: u64,
    choice: Choice,
    experiments: Experiments,
}

/// `eval detection --detector fused`: residual, LSTM and their fusion over
/// the same flights ([`fused`]); the JSON is the fusion's, with each
/// detector alone under `residual_alone` and `lstm_alone`.
fn run_fused_eval(
    args: &DetectionArgs,
    scenario: &Scenario,
    ctx: FusedContext<'_>,
    started: Instant,
) -> anyhow::Result<()> {
    let (path, file, _, lstm_debounce) = load_lstm(args, scenario)?;
    let lstm = fused::LstmSide {
        net: &file.net,
        steps: file.steps,
        debounce: lstm_debounce,
    };
    let bar = campaign::progress(ctx.cal_specs.len(), "fusion calibration flights", args.quiet);
    let cal = fused::fly_all(scenario, ctx.residual, &lstm, ctx.cal_specs, &bar)?;
    bar.finish_and_clear();
    let fchoice = fused::choose(
        &cal,
        ctx.residual.config.debounce.threshold,
        lstm_debounce,
        ctx.experiments.lstm_margin,
    );
    drop(cal);
    let bar = campaign::progress(ctx.specs.len(), "evaluation flights", args.quiet);
    let flights = fused::fly_all(scenario, ctx.residual, &lstm, ctx.specs, &bar)?;
    bar.finish_and_clear();
    // Each flight scored once per detector: its outcome, and every false alarm
    // with the flight (index into the evaluation specs and its seed).
    let run = |rule: Option<&fused::AgreementRule>, r: bool, l: bool| -> (Vec<Scored>, serde_json::Value) {
        let mut scored = Vec::with_capacity(flights.len());
        let mut events = Vec::new();
        for (i, ((ticks, fault), spec)) in flights.iter().zip(ctx.specs).enumerate() {
            let (s, e) = fused::score_events(ticks, *fault, lstm_debounce, rule, r, l);
            scored.push(s);
            events.extend(
                e.into_iter()
                    .map(|e| serde_json::json!({"flight": i, "seed": spec.seed, "event": e})),
            );
        }
        (scored, serde_json::Value::Array(events))
    };
    // The fused rule: residual alone or agreement (never the LSTM alone; see fused.rs).
    let (fused_scored, fused_events) = run(Some(&fchoice.rule), true, false);
    let (residual_scored, residual_events) = run(None, true, false);
    let (lstm_scored, lstm_events) = run(None, false, true);
    let mut results = Vec::new();
    for (name, scored) in [
        ("fused", &fused_scored),
        ("residual", &residual_scored),
        ("lstm", &lstm_scored),
    ] {
        let mut identification = ctx.identification.clone();
        identification["lstm_model"] = serde_json::json!(path.display().to_string());
        identification["fusion"] = serde_json::to_value(&fchoice)?;
        let r = summarize(
            name,
            args,
            &ctx.experiments,
            scenario,
            scored,
            ctx.choice.clone(),
            identification,
            ctx.calibration_seed,
            started,
        );
        let mut r = r;
        if name == "lstm" {
            r.threshold = lstm_debounce.threshold;
            r.debounce_ticks = lstm_debounce.ticks;
            r.window_ticks = file.steps;
        }
        print_summary(name, &r);
        results.push(r);
    }
    let mut json = serde_json::to_value(&results[0])?;
    json["residual_alone"] = serde_json::to_value(&results[1])?;
    json["residual_alone"]["false_alarm_events"] = residual_events;
    json["lstm_alone"] = serde_json::to_value(&results[2])?;
    json["lstm_alone"]["false_alarm_events"] = lstm_events;
    json["fusion_rule"] = serde_json::to_value(fchoice.rule)?;
    json["false_alarm_events"] = fused_events;
    let text = serde_json::to_string(&json)?;
    if let Some(out) = &args.out {
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(out, format!("{text}\n")).with_context(|| format!("{}", out.display()))?;
        plot(&out.with_extension("png"), &fused_scored, "fused");
    }
    println!("{text}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: DetectionArgs,
    }

    fn parse(line: &str) -> Result<DetectionArgs, clap::Error> {
        use clap::Parser as _;
        let argv = std::iter::once("detection").chain(line.split_whitespace());
        Cli::try_parse_from(argv).map(|c| c.args)
    }

    #[test]
    fn experiment_switches_are_one_repeatable_flag() {
        assert_eq!(parse("").unwrap().experiments().unwrap(), Experiments::default());
        let x = parse("--experiment bridge_ms=0 --experiment identify_yaw=true")
            .unwrap()
            .experiments()
            .unwrap();
        assert_eq!((x.bridge_ms, x.identify_yaw), (0.0, true));
        assert_eq!(x.bridged_std_scale, Experiments::default().bridged_std_scale);
        let e = parse("--experiment lstm_ticks=3").unwrap_err().to_string();
        assert!(
            e.contains("unknown key `lstm_ticks`") && e.contains("bridge_ms"),
            "{e}"
        );
        let e = parse("--experiment bridge_ms=500").unwrap_err().to_string();
        assert!(e.contains("bridge_ms takes"), "{e}");
        let e = parse("--experiment rotor_terms=false --experiment rotor_terms=true")
            .unwrap()
            .experiments()
            .unwrap_err()
            .to_string();
        assert!(e.contains("rotor_terms given twice"), "{e}");
        // The retired flags are gone, not silently accepted.
        for old in [
            "--bridge-ms 0",
            "--no-rotor-terms",
            "--lstm-ticks 2",
            "--dump-ticks t.csv",
        ] {
            assert!(parse(old).is_err(), "{old}");
        }
    }

    #[test]
    fn a_false_alarm_serializes_flat_with_its_flight() {
        let alarm = FalseAlarm {
            flight: 310,
            alarm: campaign::AlarmAt {
                t_s: 41.79,
                motor: 2,
                score: Some(6.47),
            },
        };
        assert_eq!(
            serde_json::to_value(alarm).unwrap(),
            serde_json::json!({"flight": 310, "t_s": 41.79, "motor": 2, "score": 6.47})
        );
    }
}
