//! Thin binary: parse flags, build the configuration, hand over to the library.

use clap::Parser;

/// PropGuard daemon (skeleton: validates its configuration and exits).
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Airframe preset (`paper`, `mueller2014`) or TOML file.
    #[arg(long, default_value = "paper")]
    airframe: String,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .init();
    let cli = Cli::parse();
    let config = propguard::Config::for_airframe(&cli.airframe)?;
    tracing::info!(airframe = %config.airframe.name, "configuration valid");
    Ok(())
}
