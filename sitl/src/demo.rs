//! The demo flight: the built-in flight controller takes off to 5 m, holds,
//! and loses a propeller. Without fault-tolerant control the vehicle falls;
//! this is the baseline PropGuard exists to beat.
//!
//! Prints a line per phase for people and one JSON object last; writes the
//! truth log (one row per physics step) when `--log` is given.

use std::fs::File;
use std::io::BufWriter;

use nalgebra::Vector3;
use propguard_core::frame::tilt_rad;
use propguard_core::motors::Motor;
use propguard_core::Airframe;
use serde::Serialize;

use crate::disturbance::{SensorNoise, WindConfig};
use crate::fc::Autopilot;
use crate::truth_log::{CommandSource, TruthLog};
use crate::{Contact, Failure, Sim, SimConfig};

/// Demo options.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Airframe preset or TOML file.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
    /// Motor that fails (1..4).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub motor: u8,
    /// Vehicle time of the failure (s).
    #[arg(long, default_value_t = 10.0)]
    pub fail_at_s: f64,
    /// Simulated seconds in all.
    #[arg(long, default_value_t = 20.0)]
    pub duration_s: f64,
    /// Take-off altitude (m).
    #[arg(long, default_value_t = 5.0)]
    pub altitude_m: f64,
    /// Sensor noise and wind gusts on.
    #[arg(long)]
    pub disturbances: bool,
    /// Seed of wind and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Truth log CSV, one row per physics step.
    #[arg(long)]
    pub log: Option<std::path::PathBuf>,
}

/// What happened.
#[derive(Debug, Serialize)]
pub struct DemoResult {
    /// Airframe flown.
    pub airframe: String,
    /// Motor that failed.
    pub failed_motor: u8,
    /// When (s).
    pub fail_at_s: f64,
    /// Largest position error while hovering before the failure (m).
    pub hover_max_err_m: f64,
    /// Whether the vehicle hit the ground too fast.
    pub crashed: bool,
    /// Time from the failure to the impact (s), if it crashed.
    pub time_to_impact_s: Option<f64>,
    /// Impact speed (m/s), if it crashed.
    pub impact_speed_m_s: Option<f64>,
    /// Largest tilt after the failure (deg).
    pub max_tilt_after_failure_deg: f64,
}

/// Fly the demo and report.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.fail_at_s.is_finite() && args.fail_at_s > 0.0,
        "--fail-at-s must be > 0"
    );
    anyhow::ensure!(
        args.duration_s.is_finite() && args.duration_s > args.fail_at_s,
        "--duration-s must exceed --fail-at-s"
    );
    let airframe = Airframe::resolve(&args.airframe)?;
    let motor = Motor::from_number(args.motor).ok_or_else(|| anyhow::anyhow!("--motor must be 1..4"))?;
    let config = SimConfig {
        seed: args.seed,
        noise: args.disturbances.then(SensorNoise::default),
        wind: args.disturbances.then(WindConfig::default),
        failures: vec![Failure {
            t_s: args.fail_at_s,
            motor,
            thrust_scale: 0.0,
        }],
        ..SimConfig::new(airframe.clone())
    };
    let mut sim = Sim::new(config)?;
    let mut ap = Autopilot::new(&airframe, sim.control_dt_s());
    let mut log = match &args.log {
        Some(path) => Some(TruthLog::new(BufWriter::new(File::create(path)?))?),
        None => None,
    };
    ap.arm(&sim.measure())?;
    ap.takeoff(args.altitude_m)?;
    println!(
        "armed; taking off to {} m on airframe `{}`",
        args.altitude_m, airframe.name
    );
    let target = Vector3::new(0.0, 0.0, -args.altitude_m);
    let mut hover_max_err_m: f64 = 0.0;
    let mut max_tilt_rad: f64 = 0.0;
    let settle_s = (args.fail_at_s - 3.0).max(args.fail_at_s * 0.5);
    while sim.time_s() < args.duration_s && !sim.contact().is_crashed() {
        let m = sim.measure();
        let command = ap.update(&m, sim.contact() == Contact::Landed);
        for _ in 0..sim.substeps() {
            if let Some(f) = sim.physics_step(&command) {
                println!("t = {:.2} s: {} lost its propeller", sim.time_s(), f.motor);
            }
            if let Some(log) = &mut log {
                log.record(&sim, CommandSource::Fc)?;
            }
        }
        let s = sim.state();
        if sim.time_s() > settle_s && sim.time_s() < args.fail_at_s {
            hover_max_err_m = hover_max_err_m.max((s.position_ned_m - target).abs().max());
        }
        if sim.time_s() >= args.fail_at_s {
            max_tilt_rad = max_tilt_rad.max(tilt_rad(&s.rotation()));
        }
    }
    if let Some(log) = log {
        log.finish()?;
    }
    let (crashed, time_to_impact_s, impact_speed_m_s) = match sim.contact() {
        Contact::Crashed { t_s, speed_m_s, .. } => (true, Some(t_s - args.fail_at_s), Some(speed_m_s)),
        _ => (false, None, None),
    };
    let result = DemoResult {
        airframe: airframe.name.clone(),
        failed_motor: motor.number(),
        fail_at_s: args.fail_at_s,
        hover_max_err_m,
        crashed,
        time_to_impact_s,
        impact_speed_m_s,
        max_tilt_after_failure_deg: max_tilt_rad.to_degrees(),
    };
    println!(
        "hover before the failure: max error {:.3} m",
        result.hover_max_err_m
    );
    match (time_to_impact_s, impact_speed_m_s) {
        (Some(t), Some(v)) => println!(
            "without fault-tolerant control the vehicle hit the ground {t:.2} s after losing {motor}, at {v:.1} m/s (max tilt {:.0}°)",
            result.max_tilt_after_failure_deg
        ),
        _ => println!("the vehicle did not crash (max tilt {:.0}°)", result.max_tilt_after_failure_deg),
    }
    println!("{}", serde_json::to_string(&result)?);
    Ok(())
}
