//! propguard: the companion-computer daemon that detects propeller failures
//! and takes over the motors with the matching recovery policy.
//!
//! Shape (DESIGN.md "daemon"): [`config`] (typed, validated at start-up) →
//! [`policy`] (ONNX models, checked before any MAVLink traffic) → [`core`]
//! (pure decision core: state assembler, detector, supervisor) between two
//! edges, [`link`] (MAVLink over a transport trait) and [`actuator`]
//! (motor-command backend), wired by [`daemon`]. [`run`] is the whole service.

pub mod actuator;
pub mod bench;
pub mod cli;
pub mod config;
pub mod core;
pub mod daemon;
pub mod link;
pub mod policy;

use std::time::Duration;

pub use config::{Config, ConfigError};
pub use daemon::RunReport;
use tokio_util::sync::CancellationToken;

/// Build the decision core of `config`: loads and checks every model.
pub fn build_core(config: &Config) -> anyhow::Result<core::supervisor::Core> {
    let policies = policy::Policies::load(
        &config.models,
        &config.airframe,
        config.supervisor.engage == config::EngageMode::Always,
    )?;
    let s = &config.supervisor;
    let detector = core::detector::Residual::new(
        &config.airframe,
        s.gyro_noise_rad_s,
        s.residual_threshold,
        s.residual_ticks,
    )?;
    Ok(core::supervisor::Core::new(
        config.airframe.clone(),
        s.clone(),
        Box::new(detector),
        policies,
    ))
}

/// Run the daemon until `shutdown` is cancelled: models are loaded and
/// checked first (an error here means no MAVLink traffic at all), then the
/// UDP link to `config.connect` is opened and the loop runs.
pub async fn run(config: Config, shutdown: CancellationToken) -> anyhow::Result<RunReport> {
    let core = build_core(&config)?;
    let transport = link::UdpTransport::connect(config.connect).await?;
    tracing::info!(
        autopilot = %config.connect,
        local = %transport.local_addr()?,
        engage = ?config.supervisor.engage,
        after_fault = ?config.supervisor.after_fault,
        "propguard running"
    );
    let l = &config.link;
    let mav = link::MavLink::new(
        transport,
        (l.system_id, l.component_id),
        (l.autopilot_system_id, l.autopilot_component_id),
        Duration::from_millis(l.recv_timeout_ms),
    );
    let record: Option<Box<dyn std::io::Write + Send>> = match &config.log.record {
        Some(p) => Some(Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).map_err(|e| anyhow::anyhow!("--record {}: {e}", p.display()))?,
        ))),
        None => None,
    };
    let loop_config = daemon::LoopConfig {
        stream_hz: l.stream_hz,
        reclaim_after: Duration::from_millis(l.reclaim_after_ms),
        link_timeout: Duration::from_millis(l.link_timeout_ms),
    };
    let report = daemon::run_loop(
        mav,
        core,
        Box::new(actuator::SetActuatorControlTarget),
        loop_config,
        record,
        shutdown,
    )
    .await?;
    Ok(report)
}
