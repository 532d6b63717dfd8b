//! propguard: the companion-computer daemon that detects propeller failures
//! and takes over the motors with the matching recovery policy.
//!
//! Shape (DESIGN.md "daemon"): [`config`] (typed, validated at start-up) →
//! [`policy`] (ONNX models, checked before any MAVLink traffic) → [`core`]
//! (pure decision core: state assembler, detector, supervisor) between two
//! edges, [`link`] (MAVLink over a transport trait) and [`actuator`]
//! (motor-command backend), wired by [`daemon`]. [`run`] is the whole service.

pub mod actuator;
pub mod autopilot;
pub mod bench;
pub mod cli;
pub mod config;
pub mod daemon;
pub mod detector_model;
pub mod engagement_file;
pub mod link;
pub mod model_file;
pub mod notify;
pub mod ort_runtime;
pub mod policy;
pub mod protocol;
pub mod px4;
pub mod record;
pub mod replay;
pub mod session;
pub mod ulog;

use std::time::Duration;

pub use config::{Config, ConfigError};
pub use daemon::RunReport;
use propguard_core::detector;
use propguard_core::supervisor::Supervisor;
use tokio_util::sync::CancellationToken;

/// Why the daemon could not start (or stopped on an I/O error).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A model could not be loaded or does not match the configuration.
    #[error(transparent)]
    Model(#[from] policy::ModelError),
    /// The residual detector could not be built for the airframe.
    #[error("residual detector: {0}")]
    Residual(#[from] propguard_core::detector::ResidualSetupError),
    /// The residual detector cannot judge samples at this rate.
    #[error(
        "link.stream_hz = {stream_hz}: the residual detector (supervisor.detector = residual or fused) \
         is built for one sample every {period_s} s; set link.stream_hz = {}",
        1.0 / period_s
    )]
    ResidualRate {
        /// The configured rate (Hz).
        stream_hz: f64,
        /// The period it needs (s).
        period_s: f64,
    },
    /// A learned detector's window could not be built.
    #[error("detector {}: {source}", path.display())]
    Window {
        /// The model file.
        path: std::path::PathBuf,
        /// Why.
        source: propguard_core::detect::window::WindowDetectorError,
    },
    /// The link could not be opened.
    #[error(transparent)]
    Link(#[from] link::LinkError),
    /// PX4's DDS bridge could not be opened.
    #[error("px4.bridge = dds: the DDS participant could not be created: {0}")]
    Px4Bridge(std::io::Error),
    /// The decision record file.
    #[error("--record {}: {source}", path.display())]
    Record {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// systemd's notification socket.
    #[error(transparent)]
    Notify(#[from] notify::NotifyError),
    /// The link failed while running.
    #[error("link: {0}")]
    Io(#[from] std::io::Error),
}

/// A model trained on one row (or one control step) per `dt_s` must be
/// flown at that rate: the daemon ticks once per attitude sample, so its
/// period is the stream's.
fn check_stream_period(path: &std::path::Path, dt_s: f64, stream_hz: f64) -> Result<(), RunError> {
    let period_s = 1.0 / stream_hz;
    if (period_s - dt_s).abs() > 1e-6 {
        return Err(policy::mismatch(
            path,
            "dt_s",
            format!("{dt_s} s"),
            format!("{period_s} s, one tick per sample at link.stream_hz = {stream_hz}"),
        )
        .into());
    }
    Ok(())
}

/// Build the decision core of `config`: loads and checks every model.
pub fn build_supervisor(config: &Config) -> Result<Supervisor, RunError> {
    let s = &config.supervisor;
    let policies = match s.engage {
        // Detect-only: the motors are never commanded, no policy is needed.
        config::EngageMode::Never => policy::Policies::default(),
        e => policy::load_policies(
            &config.models,
            &config.airframe,
            e == config::EngageMode::Always,
            // The model-based controller flies three and two motors itself.
            s.controller == config::Controller::Ppo,
        )?,
    };
    for policy in policies.iter() {
        let info = policy.info();
        check_stream_period(&info.path, info.dt_s, config.link.stream_hz)?;
    }
    let period_s = detector::RESIDUAL_PERIOD_S;
    let uses_residual = matches!(
        s.detector,
        config::DetectorKind::Residual | config::DetectorKind::Fused
    );
    if uses_residual && (1.0 / config.link.stream_hz - period_s).abs() > 1e-9 {
        return Err(RunError::ResidualRate {
            stream_hz: config.link.stream_hz,
            period_s,
        });
    }
    let residual = || -> Result<detector::Residual, RunError> {
        let settings = detector::ResidualSettings {
            threshold: s.residual_threshold,
            ticks: s.residual_ticks,
            gyro_noise_rad_s: s.gyro_noise_rad_s,
            identify: config
                .identify
                .enabled
                .then_some(propguard_core::identification::IdentifySchedule {
                    solve_every_s: config.identify.solve_every_s,
                    until_s: config.identify.until_s,
                }),
            ..detector::ResidualSettings::SHIPPED
        };
        let saved = if config.identify.enabled {
            match model_file(config).map(|f| f.load()) {
                Some(Ok(Some(identified))) => {
                    tracing::info!(samples = identified.samples, lag_s = identified.lag_s,
                        delay_s = identified.delay_s, inertia_kg_m2 = ?identified.inertia_kg_m2,
                        "residual model: the saved identification of this vehicle");
                    Some(identified)
                }
                Some(Err(e)) => {
                    tracing::error!(error = %e, "saved residual model not used: starting from the nominal model");
                    None
                }
                _ => None,
            }
        } else {
            None
        };
        Ok(settings.build(&config.airframe, saved)?)
    };
    let detector: Box<dyn detector::FaultDetector> = match s.detector {
        config::DetectorKind::Residual => Box::new(residual()?),
        config::DetectorKind::Lstm => Box::new(load_lstm(config, true)?.0),
        config::DetectorKind::Fused => {
            let (lstm, measured) = load_lstm(config, false)?;
            let (rule, overridden) = s.fusion_rule(measured.as_ref());
            for field in overridden {
                tracing::warn!(
                    field,
                    "the config overrides the agreement rule chosen for detector_4to3.onnx"
                );
            }
            if measured.is_none() {
                tracing::warn!(
                    ?rule,
                    "detector_4to3.onnx records no agreement rule (fusion_*): flying the built-in one"
                );
            }
            Box::new(detector::Fused::with_rule(residual()?, lstm, rule))
        }
    };
    let measured = measured_shaping(&policies)?;
    let (shaping, overridden) = s.target_shaping(measured.as_ref());
    for field in overridden {
        tracing::warn!(
            field,
            "the config overrides the target shaping the policies were evaluated with"
        );
    }
    if measured.is_none() && policies.iter().next().is_some() {
        tracing::warn!(
            "no policy records the target shaping it was evaluated with: flying the built-in default"
        );
    }
    let params = propguard_core::supervisor::SupervisorParams {
        shaping,
        ..s.params(None)
    };
    Ok(Supervisor::new(
        config.airframe.clone(),
        params,
        detector,
        policies,
    ))
}

/// The target shaping the loaded policies were evaluated with (their
/// `shaping_*` metadata): one for all of them, or none recorded.
fn measured_shaping(
    policies: &policy::Policies,
) -> Result<Option<propguard_core::shown_target::TargetShaping>, RunError> {
    let mut found: Option<(&std::path::Path, propguard_core::shown_target::TargetShaping)> = None;
    for p in policies.iter() {
        let info = p.info();
        let Some(shaping) = info.shaping else { continue };
        match found {
            Some((first, f)) if f != shaping => {
                return Err(policy::mismatch(
                    &info.path,
                    "shaping_*",
                    format!("{shaping:?}"),
                    format!(
                        "the shaping of {}: {f:?} (the supervisor flies one)",
                        first.display()
                    ),
                )
                .into())
            }
            Some(_) => {}
            None => found = Some((&info.path, shaping)),
        }
    }
    Ok(found.map(|f| f.1))
}

/// Where this vehicle's identified residual model is kept, if anywhere.
pub fn model_file(config: &Config) -> Option<model_file::ModelFile> {
    let path = config.identify.file.clone().filter(|_| config.identify.enabled)?;
    Some(model_file::ModelFile {
        path,
        airframe: config.airframe.name.clone(),
        nominal: detector::nominal_model(&config.airframe, config.supervisor.gyro_noise_rad_s),
    })
}

/// PX4's DDS bridge, if `px4.bridge` asks for it (validation has refused
/// `dds` in a build without the `px4-dds` feature).
fn px4_bridge(config: &Config) -> Result<Option<Box<dyn px4::bridge::Px4Bridge>>, RunError> {
    match config.px4.bridge {
        config::Px4BridgeKind::None => Ok(None),
        #[cfg(feature = "px4-dds")]
        config::Px4BridgeKind::Dds => {
            let dds = px4::bridge::Dds::new(config.px4.dds_domain).map_err(RunError::Px4Bridge)?;
            tracing::info!(
                domain = config.px4.dds_domain,
                "PX4's DDS bridge: participant created"
            );
            Ok(Some(Box::new(dds)))
        }
        #[cfg(not(feature = "px4-dds"))]
        config::Px4BridgeKind::Dds => Err(RunError::Px4Bridge(std::io::Error::other(
            "this build has no DDS bridge (the px4-dds feature)",
        ))),
    }
}

/// Where this daemon records its engagements, if anywhere.
pub fn engagement_file(config: &Config) -> Option<engagement_file::EngagementFile> {
    let l = &config.link;
    Some(engagement_file::EngagementFile {
        path: config.resume.file.clone()?,
        airframe: config.airframe.name.clone(),
        autopilot_ids: [l.autopilot_system_id, l.autopilot_component_id],
        max_age: Duration::from_millis(config.resume.max_age_ms),
    })
}

/// The engagement a previous process recorded in `file`, if this daemon
/// may fly on it; a record it may not is reported and removed.
fn resume_from(file: &engagement_file::EngagementFile) -> Option<engagement_file::Resumable> {
    match file.load(engagement_file::unix_ms_now()) {
        Ok(Some(r)) => {
            tracing::warn!(event = "resume_pending", path = %file.path.display(),
                health_mask = r.engagement.health.mask(), recorded_t_s = r.engagement.t.as_secs_f64(),
                age_ms = r.age_ms, "a previous process was flying this vehicle: resuming at the first fresh telemetry");
            Some(r)
        }
        Ok(None) => None,
        Err(e) => {
            tracing::warn!(event = "resume_refused", reason = %e, "engagement record not resumed: {e}");
            if let Err(e) = file.clear() {
                tracing::warn!(path = %file.path.display(), error = %e, "engagement record not removed");
            }
            None
        }
    }
}

/// The LSTM detectors of `models.dir`: 4→3, and with `three_to_two` the
/// 3→2 one (`detector = "lstm"` is refused at config validation without
/// `detector_3to2.onnx`: it would fly with no 3→2 detection at all).
///
/// `fused` leaves 3→2 to the residual detector: its agreement thresholds
/// were chosen on 4→3 flights. `lstm` flies the 3→2 LSTM. The previous 3→2
/// model cried wolf on the daemon's three-motor flight over MAVLink and
/// handed a healthy vehicle to the 2-motor policy. The current one, trained
/// on randomized vehicles and shaped flights and fine-tuned on hard
/// negatives, did not false-alarm in 9.77 simulated healthy hours
/// (onnx/detector_3to2.md). Over MAVLink it named the opposite loss in 50 ms
/// (tests/daemon_sitl.rs).
fn load_lstm(
    config: &Config,
    three_to_two: bool,
) -> Result<
    (
        detector::Lstm<detector_model::OnnxDetector>,
        Option<propguard_core::detect::agreement::AgreementRule>,
    ),
    RunError,
> {
    use propguard_core::detect::{Stage, WindowDetector};
    let window = |stage: &str, watch: Stage| -> Result<_, RunError> {
        let path = config.models.detector_path(stage);
        let model = detector_model::OnnxDetector::load(&path, stage, &config.airframe)?;
        let info = model.info().clone();
        check_stream_period(&path, info.dt_s, config.link.stream_hz)?;
        tracing::info!(path = %path.display(), stage, steps = info.steps, layout = info.layout.id(),
            threshold = info.debounce.threshold, ticks = info.debounce.ticks, "LSTM detector loaded");
        let detector = WindowDetector::new(model, info.layout, info.steps, info.dt_s, watch, info.debounce)
            .map_err(|source| RunError::Window { path, source })?;
        Ok((detector, info.fusion))
    };
    let (four, fusion) = window("4to3", Stage::FourToThree)?;
    // Config validation has checked that `lstm` has its 3→2 model.
    let three = if three_to_two {
        // Built for any first failure; its stage is set at the first loss.
        let watch = Stage::ThreeToTwo {
            first_failed: propguard_core::motors::Motor::M1,
        };
        Some(window("3to2", watch)?.0)
    } else {
        None
    };
    Ok((detector::Lstm::new(four, three), fusion))
}

/// The effective user id (from /proc; `None` where there is no /proc).
fn effective_uid() -> Option<u32> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let uid = status.lines().find_map(|l| l.strip_prefix("Uid:"))?;
    uid.split_whitespace().nth(1)?.parse().ok()
}

/// Run the daemon until `shutdown` is cancelled: models are loaded and
/// checked first (an error here means no MAVLink traffic at all), then the
/// link to `config.connect` (UDP or serial) is opened and the loop runs.
pub async fn run(config: Config, shutdown: CancellationToken) -> Result<RunReport, RunError> {
    if effective_uid() == Some(0) {
        tracing::warn!(
            "running as root: PropGuard needs no privileges; run it as its own user \
             (systemd/propguard.service does: User=propguard, no capabilities)"
        );
    }
    let core = build_supervisor(&config)?;
    let notifier = notify::Notifier::from_env()?;
    match &config.connect {
        link::Endpoint::Udp(address) => {
            let address = *address;
            let udp_err = |source| link::LinkError::Udp { address, source };
            let transport = link::UdpTransport::connect(address).await.map_err(udp_err)?;
            let local = transport.local_addr().map_err(udp_err)?;
            tracing::info!(local = %local, "udp socket open");
            serve_supervisor(&config, core, transport, notifier, shutdown).await
        }
        link::Endpoint::Serial { path, baud } => {
            let transport = link::SerialTransport::open(path, *baud)?;
            tracing::info!(device = %path.display(), baud, "serial port open");
            serve_supervisor(&config, core, transport, notifier, shutdown).await
        }
    }
}

/// The daemon over an already open `transport` (what [`run`] does once it
/// has opened `config.connect`): models loaded and checked, then the loop
/// until `shutdown`. Tests reach the real wiring through this.
pub async fn serve<T: link::Transport>(
    transport: T,
    config: &Config,
    shutdown: CancellationToken,
) -> Result<RunReport, RunError> {
    let core = build_supervisor(config)?;
    let notifier = notify::Notifier::from_env()?;
    serve_supervisor(config, core, transport, notifier, shutdown).await
}

/// The loop of [`run`] and [`serve`] with its supervisor built.
async fn serve_supervisor<T: link::Transport>(
    config: &Config,
    mut core: Supervisor,
    transport: T,
    notifier: Option<notify::Notifier>,
    shutdown: CancellationToken,
) -> Result<RunReport, RunError> {
    let l = &config.link;
    tracing::info!(
        autopilot = %config.connect,
        signing = config.signing_key.is_some(),
        engage = ?config.supervisor.engage,
        after_fault = ?config.supervisor.after_fault,
        "propguard running"
    );
    let mav = link::MavLink::new(
        transport,
        (l.system_id, l.component_id),
        (l.autopilot_system_id, l.autopilot_component_id),
        Duration::from_millis(l.recv_timeout_ms),
    )
    .with_signing(config.signing_key.as_ref())
    .with_rate_limit(l.max_inbound_per_s);
    let record: daemon::Record = match &config.log.record {
        Some(p) => Some(record::Recorder::create(p).map_err(|source| RunError::Record {
            path: p.clone(),
            source,
        })?),
        None => None,
    };
    let engagement_file = engagement_file(config);
    let resumed = engagement_file.as_ref().and_then(resume_from);
    if let Some(r) = &resumed {
        core.resume(r.engagement);
    }
    let (recorded_autopilot, motor_curve) = resumed.map_or((None, None), |r| (r.autopilot, r.motor_curve));
    let loop_config = daemon::LoopConfig {
        autopilot: l.autopilot.or(recorded_autopilot),
        model_file: model_file(config),
        engagement_file,
        motor_curve,
        record_all_topics: record.as_ref().is_some_and(record::Recorder::wants_all_topics),
        ..daemon::LoopConfig::new(l)
    };
    let px4_bridge = px4_bridge(config)?;
    let report = daemon::run_loop(
        mav,
        core,
        Box::new(actuator::SetActuatorControlTarget),
        px4_bridge,
        loop_config,
        record,
        notifier,
        shutdown,
    )
    .await?;
    let c = &report.link;
    tracing::info!(
        ticks = report.ticks,
        stale_ticks = report.stale_ticks,
        commands = report.commands_sent,
        accepted = c.accepted,
        wrong_sender = c.wrong_sender,
        garbage = c.garbage,
        unsigned = c.unsigned,
        bad_signature = c.bad_signature,
        sent = c.sent,
        "propguard stopped"
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_residual_detector_refuses_a_stream_rate_it_was_not_built_for() {
        let mut config = Config::for_airframe("paper").expect("config");
        // Detect-only: no policy (and no ONNX Runtime) is needed.
        config.supervisor.engage = config::EngageMode::Never;
        config.link.stream_hz = 50.0;
        let err = build_supervisor(&config).expect_err("50 Hz accepted").to_string();
        assert!(
            err.contains("link.stream_hz = 50") && err.contains("0.01 s"),
            "{err}"
        );
        config.link.stream_hz = 100.0;
        assert!(build_supervisor(&config).is_ok());
    }

    #[test]
    fn the_model_based_controller_engages_without_a_policy_of_another_airframe() {
        // The shipped policies are `paper`'s; the model-based controller flies
        // three and two motors of any airframe, so on a fault it needs none.
        let airframe = concat!(env!("CARGO_MANIFEST_DIR"), "/airframes/px4_sih_quadx.toml");
        let mut config = Config::for_airframe(airframe).expect("config");
        config.models.dir = concat!(env!("CARGO_MANIFEST_DIR"), "/onnx").into();
        config.supervisor.controller = config::Controller::ModelBased;
        assert!(build_supervisor(&config).is_ok());
        // The PPO controller would fly `paper`'s policy on it: refused (before
        // any runtime is needed, or for the lack of one).
        config.supervisor.controller = config::Controller::Ppo;
        assert!(build_supervisor(&config).is_err());
    }
}
