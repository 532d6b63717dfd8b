//! The physics benchmark: vehicle-physics-steps per second for one vehicle
//! on one thread, and for the vectorized batch on every core.
//!
//! Prints one JSON object as its last line (DESIGN.md's contract):
//! `{"single_steps_per_s", "batch_steps_per_s", "batch_vehicles", "threads"}`.

use std::time::Instant;

use nalgebra::Vector3;
use propguard_core::Airframe;
use serde::Serialize;

use crate::disturbance::WindConfig;
use crate::{BatchSim, BodyState, Sim, SimConfig};

/// Benchmark options.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Vehicles in the batch.
    #[arg(long, default_value_t = 4096)]
    pub vehicles: usize,
    /// Simulated seconds per measurement.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Airframe preset or TOML file.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
    /// Also write the JSON here.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

/// What the benchmark measured.
#[derive(Debug, Serialize)]
pub struct BenchResult {
    /// One vehicle, one thread.
    pub single_steps_per_s: f64,
    /// The whole batch, all threads: vehicles × physics steps per second.
    pub batch_steps_per_s: f64,
    /// Vehicles in the batch.
    pub batch_vehicles: usize,
    /// Threads of the batch.
    pub threads: usize,
    /// Physics rate (Hz), for the real-time factor.
    #[serde(skip)]
    pub physics_hz: u32,
}

fn hovering(a: &Airframe, i: usize) -> BodyState {
    let mut s = BodyState::hovering(
        Vector3::new(0.0, 0.0, -50.0 - i as f64 * 1e-3),
        a.hover_thrust_per_motor_n(),
    );
    s.rate_body_rad_s = Vector3::new(0.1, -0.1, 0.2);
    s
}

/// Measure both figures.
pub fn measure(args: &BenchArgs) -> anyhow::Result<BenchResult> {
    anyhow::ensure!(args.vehicles > 0, "--vehicles must be > 0");
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be > 0"
    );
    let airframe = Airframe::resolve(&args.airframe)?;
    // Wind on, so the benchmark pays for the gust process too.
    let config = SimConfig {
        wind: Some(WindConfig::default()),
        ..SimConfig::new(airframe.clone())
    };
    let hover = airframe.hover_thrust_per_motor_n() / airframe.motor_max_thrust_n;
    let command = [hover * 1.01, hover * 0.99, hover, hover];
    let control_steps = (args.seconds * f64::from(config.control_hz)).ceil() as usize;

    let mut sim = Sim::new(config.clone())?;
    // One vehicle: 50× more simulated time, so the timing is not noise.
    let single_runs = 50;
    let started = Instant::now();
    for _ in 0..single_runs {
        sim.set_state(hovering(&airframe, 0));
        for _ in 0..control_steps {
            sim.step(&command);
        }
    }
    let single_steps = (single_runs * control_steps) as f64 * f64::from(sim.substeps());
    let single_steps_per_s = single_steps / started.elapsed().as_secs_f64();

    let mut batch = BatchSim::new(&config, args.vehicles)?;
    for i in 0..args.vehicles {
        batch.set_body(i, hovering(&airframe, i));
    }
    let commands = vec![command; args.vehicles];
    batch.step(&commands); // warm the thread pool
    let started = Instant::now();
    for _ in 0..control_steps {
        batch.step(&commands);
    }
    let batch_steps = (control_steps * args.vehicles) as f64 * f64::from(batch.substeps());
    let batch_steps_per_s = batch_steps / started.elapsed().as_secs_f64();
    Ok(BenchResult {
        single_steps_per_s,
        batch_steps_per_s,
        batch_vehicles: args.vehicles,
        threads: rayon::current_num_threads(),
        physics_hz: config.physics_hz,
    })
}

/// Run the benchmark, print a line for people and the JSON last.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let r = measure(args)?;
    println!(
        "physics: {:.2} M steps/s one vehicle; {:.2} M vehicle-steps/s batch of {} on {} threads ({:.0}× real time per vehicle)",
        r.single_steps_per_s / 1e6,
        r.batch_steps_per_s / 1e6,
        r.batch_vehicles,
        r.threads,
        r.single_steps_per_s / f64::from(r.physics_hz)
    );
    let json = serde_json::to_string(&r)?;
    if let Some(path) = &args.out {
        std::fs::write(path, format!("{json}\n"))?;
    }
    println!("{json}");
    Ok(())
}
