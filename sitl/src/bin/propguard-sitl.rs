//! propguard-sitl: the MAVLink SITL (default), the physics benchmark, and the demo flight.

use clap::{Parser, Subcommand};

/// A PX4-like quadrotor simulator with honest motor-failure physics.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Time the physics step: one vehicle, and the vectorized batch on all cores. Prints JSON.
    Bench(propguard_sitl::bench::BenchArgs),
    /// Fly the built-in flight controller through a motor failure and report what happened.
    Demo(propguard_sitl::demo::DemoArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Some(Command::Bench(args)) => propguard_sitl::bench::run(&args),
        Some(Command::Demo(args)) => propguard_sitl::demo::run(&args),
        None => anyhow::bail!("the MAVLink SITL server is not built yet; try `bench` or `demo`"),
    }
}
