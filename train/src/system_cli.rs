//! `propguard-train eval system`: see [`propguard_train::system`].

use std::path::PathBuf;
use std::sync::Arc;

use indicatif::{ProgressBar, ProgressStyle};
use propguard_core::Airframe;
use propguard_train::fly::TrainedPolicy;
use propguard_train::onnx::PolicyFile;
use propguard_train::system::{self, SystemFlight};
use propguard_train::vehicle::VehicleSpec;

#[derive(Debug, clap::Args)]
pub(crate) struct SystemArgs {
    /// Flights.
    #[arg(long, default_value_t = 40)]
    flights: usize,
    /// Seed of the vehicles, losses, wind and noise (never a training or calibration seed).
    #[arg(long, default_value_t = 7001)]
    seed: u64,
    /// Share of flights that also lose the opposite motor 3–8 s after the first.
    #[arg(long, default_value_t = 0.5)]
    double_share: f64,
    /// The first loss, uniform in FROM,TO seconds of flight (long: hours on four motors).
    #[arg(long, value_delimiter = ',', default_values_t = [5.0, 40.0])]
    first_loss_s: Vec<f64>,
    /// Flight time after the last loss (s; long: hours on three motors).
    #[arg(long, default_value_t = propguard_train::system::AFTER_LAST_LOSS_S)]
    after_loss_s: f64,
    /// Airframe the decision core believes (the daemon's `airframe`).
    #[arg(long, default_value = "paper")]
    airframe: String,
    /// Vehicle the simulator flies: `nominal`, `envelope` (one per flight) or a preset / TOML file.
    #[arg(long, default_value = "envelope")]
    vehicle: String,
    /// Three-motor policy ONNX.
    #[arg(long, default_value = "onnx/policy_3.onnx")]
    policy_3: PathBuf,
    /// Two-motor policy ONNX.
    #[arg(long, default_value = "onnx/policy_2.onnx")]
    policy_2: PathBuf,
    /// The daemon's `supervisor.residual_threshold` (default: as shipped).
    #[arg(long)]
    residual_threshold: Option<f64>,
    /// The daemon's `supervisor.gyro_noise_rad_s` (default: as shipped).
    #[arg(long)]
    gyro_noise_rad_s: Option<f64>,
    /// The residual model's uncertainty: motor_relative,inertia_relative,timing_s
    /// (default: as shipped, `ModelUncertainty::ENVELOPE`).
    #[arg(long, value_delimiter = ',')]
    uncertainty: Vec<f64>,
    /// The share (0..1) of the residual a lost motor must explain (default:
    /// as shipped, `propguard_core::detect::default_min_explained_share`).
    #[arg(long)]
    min_explained_share: Option<f64>,
    /// Also write every flight (JSON lines) and the summary here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// What flies three and two motors: `ppo` or `model-based` (the daemon's
    /// `supervisor.controller`).
    #[arg(long, default_value = "ppo", value_parser = crate::eval_cli::parse_controller)]
    controller: propguard_core::supervisor::Controller,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

fn policy(path: &std::path::Path) -> anyhow::Result<TrainedPolicy> {
    TrainedPolicy::new(Arc::new(PolicyFile::read(path)?), path)
}

pub(crate) fn eval_system(args: &SystemArgs) -> anyhow::Result<()> {
    use rayon::prelude::*;
    let [from_s, to_s] = args.first_loss_s[..] else {
        anyhow::bail!("--first-loss-s takes two numbers, FROM,TO");
    };
    let plan = system::SystemPlan {
        flights: args.flights,
        double_share: args.double_share,
        first_loss_s: (from_s, to_s),
        after_last_loss_s: args.after_loss_s,
        seed: args.seed,
    };
    plan.validate()?;
    let believed = Airframe::resolve(&args.airframe).map_err(|e| anyhow::anyhow!("--airframe: {e}"))?;
    let vehicle = VehicleSpec::parse(&args.vehicle)?;
    let policies = system::policies(policy(&args.policy_3)?, policy(&args.policy_2)?);
    let shipped = propguard_core::detector::ResidualSettings::SHIPPED;
    let settings = propguard_core::detector::ResidualSettings {
        threshold: args.residual_threshold.unwrap_or(shipped.threshold),
        gyro_noise_rad_s: args.gyro_noise_rad_s.unwrap_or(shipped.gyro_noise_rad_s),
        uncertainty: match args.uncertainty[..] {
            [motor_relative, inertia_relative, timing_s] => propguard_core::detect::ModelUncertainty {
                motor_relative,
                inertia_relative,
                timing_s,
            },
            [] => shipped.uncertainty,
            _ => anyhow::bail!("--uncertainty takes three numbers: motor_relative,inertia_relative,timing_s"),
        },
        min_explained_share: args.min_explained_share.unwrap_or(shipped.min_explained_share),
        ..shipped
    };
    settings
        .uncertainty
        .validate()
        .map_err(|e| anyhow::anyhow!("--uncertainty: {e}"))?;
    anyhow::ensure!(
        settings.threshold.is_finite() && settings.threshold >= 1.0,
        "--residual-threshold must be ≥ 1, as the daemon's config"
    );
    anyhow::ensure!(
        settings.gyro_noise_rad_s.is_finite() && (1e-4..=1.0).contains(&settings.gyro_noise_rad_s),
        "--gyro-noise-rad-s must be in [1e-4, 1], as the daemon's config"
    );
    let params = propguard_core::supervisor::SupervisorParams {
        controller: args.controller,
        ..Default::default()
    };
    let specs = system::specs(&believed, &vehicle, &plan)?;
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(specs.len() as u64)
    };
    bar.set_style(ProgressStyle::with_template(
        "{bar:30} {pos}/{len} flights {elapsed_precise} eta {eta}",
    )?);
    let flights = specs
        .par_iter()
        .map(|s| {
            let f = system::fly(&believed, &settings, &params, s, &policies);
            bar.inc(1);
            f
        })
        .collect::<anyhow::Result<Vec<SystemFlight>>>()?;
    bar.finish_and_clear();
    let summary = system::summarize(&believed, &vehicle, &flights);
    let mut lines = String::new();
    for f in &flights {
        lines.push_str(&serde_json::to_string(f)?);
        lines.push('\n');
    }
    print!("{lines}");
    let json = serde_json::to_string(&summary)?;
    let s = &summary;
    println!(
        "{} flights, vehicle {} (core believes {}): crashed {}/{} single, {}/{} double; {} false verdicts ({} at 4→3) in {} flights ({:.2} h on 4 motors, {:.2} h on 3); \
         first loss named median {:.0} ms (max {:.0}), {} missed; second loss median {:.0} ms, {} missed, {} to a motor already at zero; \
         max error after a single loss median {:.2} m, max {:.2} m",
        s.flights, s.vehicle, s.airframe, s.single_loss_crashes, s.single_loss_flights, s.double_loss_crashes,
        s.double_loss_flights, s.false_verdicts, s.false_verdicts_4to3, s.false_verdict_flights,
        s.hours_4to3,
        s.hours_3to2,
        1e3 * s.first_latency_s.median, 1e3 * s.first_latency_s.max, s.first_misses,
        1e3 * s.second_latency_s.median, s.second_misses, s.second_idle,
        s.max_error_after_single_loss_m.median, s.max_error_after_single_loss_m.max,
    );
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{lines}{json}\n"))?;
        if !s.crashes_by_parameter.is_empty() {
            let title = format!("crash rate, {} flights", s.flights);
            let panels = propguard_train::vehicle::breakdown_panels(
                &title,
                "crashes (%)",
                100.0,
                &s.crashes_by_parameter,
            );
            crate::plot_grid_or_warn(&out.with_extension("by-parameter.png"), &panels, 3);
        }
    }
    println!("{json}");
    Ok(())
}
