//! Command-line flags and their translation into a validated [`Config`]
//! (flags override the TOML file; every error names the field or flag).

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use tokio_util::sync::CancellationToken;

use crate::config::{AfterFault, ConfigError, Controller, EngageMode, FileConfig, LogFormat};
use crate::Config;

/// PropGuard: propeller-failure detection and recovery for quadrotors.
#[derive(Debug, Parser)]
#[command(version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the daemon next to a flight controller (or propguard-sitl).
    Run(RunArgs),
    /// Measure the decision-core tick (incl. policy inference); prints JSON.
    Bench(crate::bench::BenchArgs),
    /// Run the decision core, detect-only, over a recorded flight (a MAVLink
    /// .tlog, or a daemon's .mcap record) and print every verdict it would have
    /// given; JSON lines, then a line for people. `--record FILE` writes each tick's decision.
    Replay(ReplayArgs),
}

/// Flags of `propguard replay`: the log, and the daemon's own flags (its config).
#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// The flight log: .tlog (as MAVProxy, QGroundControl and pymavlink write it), .ulg (PX4) or .mcap
    /// (propguard run --record).
    pub log: PathBuf,
    /// The daemon's configuration, as `propguard run` takes it.
    #[command(flatten)]
    pub run: RunArgs,
}

/// Flags of `propguard run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Autopilot address, `udp:127.0.0.1:14540` or `serial:/dev/ttyS0:921600` (overrides link.connect).
    #[arg(long, value_name = "udp:HOST:PORT|serial:DEVICE:BAUD")]
    pub connect: Option<String>,
    /// Which autopilot (overrides link.autopilot; default: from its HEARTBEAT).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(crate::config::AUTOPILOT_NAMES))]
    pub autopilot: Option<String>,
    /// Residual detector threshold (overrides supervisor.residual_threshold).
    #[arg(long, value_name = "SCORE")]
    pub residual_threshold: Option<f64>,
    /// MAVLink 2 signing key file: 32 raw bytes or 64 hex digits, mode 0600
    /// (overrides link.signing_key).
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// TOML configuration file.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// When to take the motors (overrides supervisor.engage).
    #[arg(long, value_parser = named::<EngageMode>(EngageMode::NAMES))]
    pub engage: Option<EngageMode>,
    /// What to fly after a fault (overrides supervisor.after_fault).
    #[arg(long, value_parser = named::<AfterFault>(AfterFault::NAMES))]
    pub after_fault: Option<AfterFault>,
    /// What flies three and two motors: the PPO policies or the model-based controller (overrides supervisor.controller).
    #[arg(long, value_parser = named::<Controller>(Controller::NAMES))]
    pub controller: Option<Controller>,
    /// Folder of the ONNX policies (overrides models.dir).
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
    /// ONNX Runtime shared library (overrides models.ort_lib; default: ORT_DYLIB_PATH, else found beside the binary)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
    /// Airframe preset or TOML file (overrides airframe).
    #[arg(long)]
    pub airframe: Option<String>,
    /// Log format (overrides log.format).
    #[arg(long, value_enum)]
    pub log_format: Option<LogFormat>,
    /// Decision record, JSON lines (overrides log.record).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Where this vehicle's identified residual model is kept (overrides identify.file).
    #[arg(long, value_name = "FILE")]
    pub identify_file: Option<PathBuf>,
    /// No in-flight identification of the residual model (identify.enabled = false).
    #[arg(long)]
    pub no_identify: bool,
    /// How PX4's motors are reached (overrides px4.bridge): `dds` takes PX4 over
    /// through its uXRCE-DDS bridge (docs/px4.md).
    #[arg(long, value_enum)]
    pub px4_bridge: Option<crate::config::Px4BridgeKind>,
}

impl RunArgs {
    /// File (if any) overlaid by flags, validated.
    pub fn to_config(&self) -> Result<Config, ConfigError> {
        let mut f = match &self.config {
            Some(p) => FileConfig::read(p)?,
            None => FileConfig::default(),
        };
        if let Some(c) = &self.connect {
            f.link.connect = c.clone();
        }
        if let Some(a) = &self.autopilot {
            f.link.autopilot =
                crate::config::parse_autopilot(a).map_err(|r| ConfigError::new("--autopilot", r))?;
        }
        if let Some(t) = self.residual_threshold {
            f.supervisor.residual_threshold = t;
        }
        if let Some(k) = &self.signing_key {
            f.link.signing_key = Some(k.clone());
        }
        if let Some(e) = self.engage {
            f.supervisor.engage = e;
        }
        if let Some(c) = self.controller {
            f.supervisor.controller = c;
        }
        if let Some(a) = self.after_fault {
            f.supervisor.after_fault = a;
        }
        if let Some(m) = &self.models {
            f.models.dir = m.clone();
        }
        if let Some(l) = &self.ort_lib {
            f.models.ort_lib = Some(l.clone());
        }
        if let Some(a) = &self.airframe {
            f.airframe = Some(a.clone());
        }
        if let Some(l) = self.log_format {
            f.log.format = l;
        }
        if let Some(r) = &self.record {
            f.log.record = Some(r.clone());
        }
        if let Some(p) = &self.identify_file {
            f.identify.file = Some(p.clone());
        }
        if self.no_identify {
            f.identify.enabled = false;
        }
        if let Some(b) = self.px4_bridge {
            f.px4.bridge = b;
        }
        f.validate()
    }
}

/// Install the `tracing` subscriber (RUST_LOG filters; default `info`).
pub fn init_tracing(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Pretty => builder.try_init(),
    };
}

/// A token cancelled on SIGINT or SIGTERM (needs a tokio runtime).
pub fn shutdown_on_signals() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{signal, SignalKind};
            match signal(SignalKind::terminate()) {
                Ok(mut term) => tokio::select! {
                    _ = tokio::signal::ctrl_c() => {},
                    _ = term.recv() => {},
                },
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("shutdown requested");
        t.cancel();
    });
    token
}

/// A flag whose values are the core's names of `T` (listed in `--help`).
pub(crate) fn named<T>(names: &'static [&'static str]) -> impl clap::builder::TypedValueParser<Value = T>
where
    T: std::str::FromStr + Clone + Send + Sync + 'static,
    T::Err: std::error::Error + Send + Sync + 'static,
{
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(names).try_map(|s| s.parse::<T>())
}
