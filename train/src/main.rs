//! propguard-train: PPO controllers, LSTM fault detectors, ONNX export and
//! evaluation campaigns. This is the skeleton of the foundation issue; the
//! trainers arrive with the PPO and detector issues.

use clap::Parser;

/// Train and evaluate PropGuard's models.
#[derive(Debug, Parser)]
#[command(version, about)]
enum Cli {
    /// Print the airframes and motor layouts the trainer knows.
    Info,
}

fn main() -> anyhow::Result<()> {
    match Cli::parse() {
        Cli::Info => {
            for name in propguard_core::Airframe::PRESETS {
                let a = propguard_core::Airframe::resolve(name)?;
                println!("{name}: {:.3} kg, hover {:.3} N per motor", a.mass_kg, a.hover_thrust_per_motor_n());
            }
        }
    }
    Ok(())
}
