//! `detector dataset`: the scenario the detector datasets are flown in
//! (also `eval detection`'s defaults), the vehicle spread and target
//! shaping switches, and the recording of its flights as feature rows —
//! one scenario for training and evaluation, so that they differ only in
//! their seeds.

use std::path::PathBuf;
use std::time::Instant;

use propguard_core::detect::FeatureLayout;

use crate::detection::{campaign, dataset, flights, pilot, RegimeArg, StageArg};

/// Arguments of `propguard-train detector dataset`.
#[derive(Debug, Clone, clap::Args)]
pub struct DatasetArgs {
    /// Stage: 4to3 or 3to2.
    #[arg(long, value_enum, default_value = "4to3")]
    pub stage: StageArg,
    /// Who flies: fc (built-in autopilot, 4to3) or policy (onnx/policy_4 or policy_3).
    #[arg(long, value_enum, default_value = "fc")]
    pub regime: RegimeArg,
    /// Failure flights (a random motor at a random time).
    #[arg(long, default_value_t = 500)]
    pub flights: usize,
    /// Healthy 60 s flights.
    #[arg(long, default_value_t = 100)]
    pub healthy_flights: usize,
    /// Seed (training seeds; evaluations use others).
    #[arg(long, default_value_t = 11)]
    pub seed: u64,
    /// Policy ONNX for --regime policy.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Airframe preset or TOML file.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
    /// Each flight's real inertia drawn from LO,HI times the nominal (with
    /// --lag-range-s: vehicles the detector must not take for a fault).
    #[arg(long, value_delimiter = ',')]
    pub inertia_range: Option<Vec<f64>>,
    /// Each flight's real motor time constant drawn from LO,HI (s).
    #[arg(long, value_delimiter = ',')]
    pub lag_range_s: Option<Vec<f64>>,
    #[command(flatten)]
    pub shaping: ShapingArg,
    /// The built-in FC's setpoints in flight (--regime fc).
    #[arg(long, value_enum, default_value = "steps")]
    pub setpoints: flights::Setpoints,
    /// Dataset file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `--unshaped-targets`, of `detector dataset` and `eval detection`.
#[derive(Debug, Clone, clap::Args)]
pub struct ShapingArg {
    /// A policy pilot shown its target as it is, without the daemon's ramp
    /// and trim (as the datasets of the committed models were flown).
    #[arg(long)]
    pub unshaped_targets: bool,
}

impl ShapingArg {
    /// A policy pilot's target shaping: the daemon's, or none.
    pub fn shaping(&self) -> propguard_core::shown_target::TargetShaping {
        use propguard_core::shown_target::TargetShaping;
        if self.unshaped_targets {
            TargetShaping::NONE
        } else {
            TargetShaping::DEFAULT
        }
    }
}

/// The vehicle spread of `--inertia-range` and `--lag-range-s` (both or neither).
fn vehicle_spread(args: &DatasetArgs, nominal_lag_s: f64) -> anyhow::Result<Option<flights::VehicleSpread>> {
    let range = |v: &Option<Vec<f64>>, name: &str, lo: f64, hi: f64| -> anyhow::Result<Option<(f64, f64)>> {
        let Some(v) = v else { return Ok(None) };
        anyhow::ensure!(
            v.len() == 2 && v.iter().all(|x| x.is_finite() && (lo..=hi).contains(x)) && v[0] <= v[1],
            "{name} wants LO,HI with {lo} ≤ LO ≤ HI ≤ {hi}, not {v:?}"
        );
        Ok(Some((v[0], v[1])))
    };
    let inertia = range(&args.inertia_range, "--inertia-range", 0.2, 5.0)?;
    let lag = range(&args.lag_range_s, "--lag-range-s", 0.001, 0.5)?;
    Ok(match (inertia, lag) {
        (None, None) => None,
        (inertia, lag) => Some(flights::VehicleSpread {
            inertia_scale: inertia.unwrap_or((1.0, 1.0)),
            lag_s: lag.unwrap_or((nominal_lag_s, nominal_lag_s)),
        }),
    })
}

/// The scenario of the detector datasets and of `eval detection` with its defaults.
pub fn default_scenario(
    airframe: propguard_core::Airframe,
    stage: flights::StageKind,
    pilot: flights::Pilot,
) -> flights::Scenario {
    flights::Scenario {
        nominal: airframe,
        stage,
        pilot,
        loss: flights::LossKind::Total,
        misalign_ticks: 0,
        sample_loss: 0.0,
        inertia_scale: 1.0,
        true_lag_s: None,
        efficiency_spread: 0.05,
        healthy_flight_s: 60.0,
        paper_step: false,
        vehicle_spread: None,
        vehicle: crate::vehicle::VehicleSpec::Nominal,
        setpoints: flights::Setpoints::Steps,
        target_shaping: propguard_core::shown_target::TargetShaping::DEFAULT,
    }
}

/// Run `detector dataset`.
pub fn run_dataset(args: &DatasetArgs, command_line: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    anyhow::ensure!(args.flights + args.healthy_flights > 0, "no flights asked for");
    args.setpoints.check(args.regime == RegimeArg::Fc, false)?;
    let stage = match args.stage {
        StageArg::FourToThree => flights::StageKind::FourToThree,
        StageArg::ThreeToTwo => flights::StageKind::ThreeToTwo,
    };
    let airframe = propguard_core::Airframe::resolve(&args.airframe)?;
    let pilot = pilot(args.regime, stage, args.policy.clone())?;
    let spread = vehicle_spread(args, airframe.motor_time_constant_s)?;
    let scenario = flights::Scenario {
        vehicle_spread: spread,
        vehicle: crate::vehicle::VehicleSpec::Nominal,
        setpoints: args.setpoints,
        target_shaping: args.shaping.shaping(),
        ..default_scenario(airframe, stage, pilot)
    };
    let hours = args.healthy_flights as f64 * scenario.healthy_flight_s / 3600.0;
    let specs = scenario.specs(args.seed, args.flights, hours);
    let bar = campaign::progress(specs.len(), "dataset flights", args.quiet);
    let ds = dataset::record(&scenario, &specs, FeatureLayout::V1Commands, command_line, &bar)?;
    bar.finish_and_clear();
    ds.save(&args.out)?;
    let ticks: usize = ds.header.flights.iter().map(|f| f.ticks).sum();
    let faults = ds
        .header
        .flights
        .iter()
        .filter(|f| f.fault_tick.is_some())
        .count();
    println!(
        "dataset {} → {}: {} flights ({} with a fault in flight), {} ticks ({:.2} h), {:.0} s",
        ds.header.stage,
        args.out.display(),
        ds.header.flights.len(),
        faults,
        ticks,
        ticks as f64 / 360_000.0,
        started.elapsed().as_secs_f64()
    );
    println!(
        "{}",
        serde_json::json!({
            "out": args.out.display().to_string(),
            "flights": ds.header.flights.len(),
            "failure_flights": faults,
            "ticks": ticks,
            "wall_s": started.elapsed().as_secs_f64(),
        })
    );
    Ok(())
}
