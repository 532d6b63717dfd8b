//! The service loop: link in, decision core, actuator out. All I/O is here;
//! the protocol logic is the sans-IO [`Session`]'s, every decision about
//! the vehicle the core's.
//!
//! Behaviour (of the session):
//! - start: HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER); once the autopilot's
//!   autopilot is known (`link.autopilot`, or its first HEARTBEAT,
//!   [`crate::autopilot`]), MAV_CMD_SET_MESSAGE_INTERVAL for
//!   ATTITUDE_QUATERNION, LOCAL_POSITION_NED and its motor outputs
//!   (ACTUATOR_OUTPUT_STATUS on PX4, SERVO_OUTPUT_RAW on ArduPilot) at
//!   `link.stream_hz`, POSITION_TARGET_LOCAL_NED too (the learned detectors
//!   were trained seeing the autopilot's new target on the tick it starts to
//!   fly to it; at 10 Hz the target lags the move by up to 100 ms, and the
//!   4→3 LSTM took the unexplained start of a big move for a fault), plus
//!   EXTENDED_SYS_STATE at 10 Hz; repeated each second while no attitude
//!   arrives; after each
//!   second of vehicle time the measured rates are checked and the requests
//!   repeated while a stream is below 80 %;
//! - ArduPilot: its motor curve parameters ([`MotorCurve::PARAMS`]) are read
//!   (PARAM_REQUEST_READ, repeated each second until all are in); until then
//!   its motor outputs are not read and a takeover is refused; then the
//!   motors are commanded through its Lua bridge ([`ArduPilotBridge`]);
//! - a tick runs once per attitude sample, after the other streams of the
//!   same vehicle time have arrived (or the next attitude shows they will not);
//! - no telemetry for `link.reclaim_after_ms`: a HEARTBEAT, so that an
//!   autopilot that answers only its last peer streams to us again; none for
//!   `link.link_timeout_ms`, and a receive timed out with nothing waiting:
//!   link lost — the daemon stops overriding (the autopilot's override
//!   timeout gives it the motors) and says so (a daemon descheduled that
//!   long finds the telemetry of that time waiting, and goes on);
//! - systemd (when started with `Type=notify`, see [`crate::notify`]): READY=1
//!   at the first packet accepted from the autopilot (the link is up), STATUS=
//!   on link loss and return, WATCHDOG=1 from this loop every half
//!   `WATCHDOG_USEC` (so a loop that hangs is restarted), STOPPING=1 on the
//!   way out;
//! - shutdown (the token): while engaged, the daemon stops overriding at
//!   once, sends a STATUSTEXT, and returns; the autopilot takes the motors
//!   after its override timeout (there is nothing better to do on a
//!   deliberate stop: the process is going away).

use std::time::Duration;

use propguard_core::detect::{Identified, VehicleTime};
use propguard_core::supervisor::{Event, Supervisor};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::actuator::ActuatorBackend;
use crate::autopilot::Autopilot;
use crate::engagement_file::{unix_ms_now, EngagementFile};
use crate::link::{LinkCounts, MavLink, Transport};
use crate::model_file::ModelFile;
use crate::notify::Notifier;
use crate::px4::bridge::Px4Bridge;
use crate::px4::offboard::ToPx4;
use crate::session::{Notice, Output, Session};

/// What a run did (for tests and the exit summary).
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    /// Every event, in order.
    pub events: Vec<Event>,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks without fresh state.
    pub stale_ticks: u64,
    /// Times a learned detector's window started over on a gap in its rows.
    pub window_restarts: u64,
    /// Override messages sent.
    pub commands_sent: u64,
    /// Link counters.
    pub link: LinkCounts,
    /// The autopilot, once known.
    pub autopilot: Option<Autopilot>,
    /// Measured rate of ATTITUDE_QUATERNION, LOCAL_POSITION_NED and the motor outputs (Hz, last check).
    pub stream_hz: [f64; 3],
    /// Last vehicle time seen.
    pub last_t: VehicleTime,
    /// The last residual model identified in flight and put in use.
    pub identified: Option<Identified>,
}

/// Where the decision record goes.
pub type Record = Option<crate::record::Recorder>;

/// Settings of the loop (from the config's `[link]`).
#[derive(Debug, Clone)]
pub struct LoopConfig {
    /// Requested fast-stream rate (Hz).
    pub stream_hz: f64,
    /// Wall time without telemetry before a reclaiming HEARTBEAT.
    pub reclaim_after: Duration,
    /// Wall time without telemetry = link lost.
    pub link_timeout: Duration,
    /// The autopilot if configured (`None`: from its HEARTBEAT).
    pub autopilot: Option<Autopilot>,
    /// PX4's PWM range of its reported motor outputs (µs).
    pub pwm_range_us: (f64, f64),
    /// Where an identified residual model is saved (none: not kept).
    pub model_file: Option<ModelFile>,
    /// Where each engagement is recorded (none: not kept).
    pub engagement_file: Option<EngagementFile>,
    /// ArduPilot's motor curve from the previous process's engagement record.
    pub motor_curve: Option<crate::autopilot::MotorCurve>,
    /// Record telemetry samples and motor commands too (an MCAP record).
    pub record_all_topics: bool,
}

impl LoopConfig {
    /// The loop's settings from the config's `[link]`; nothing kept in files,
    /// no record of telemetry.
    pub fn new(l: &crate::config::LinkConfig) -> LoopConfig {
        LoopConfig {
            stream_hz: l.stream_hz,
            reclaim_after: Duration::from_millis(l.reclaim_after_ms),
            link_timeout: Duration::from_millis(l.link_timeout_ms),
            autopilot: l.autopilot,
            pwm_range_us: (l.pwm_min_us, l.pwm_max_us),
            model_file: None,
            engagement_file: None,
            motor_curve: None,
            record_all_topics: false,
        }
    }
}

/// Run the loop until `shutdown`: the [`Session`] decides, this loop moves
/// bytes and timers.
/// With `px4`, PX4's DDS bridge, the session takes a PX4 over through it
/// ([`Session::with_px4`]).
#[allow(clippy::too_many_arguments)]
pub async fn run_loop<T: Transport>(
    link: MavLink<T>,
    core: Supervisor,
    actuator: Box<dyn ActuatorBackend>,
    px4: Option<Box<dyn Px4Bridge>>,
    config: LoopConfig,
    record: Record,
    notifier: Option<Notifier>,
    shutdown: CancellationToken,
) -> std::io::Result<RunReport> {
    let watchdog = notifier.as_ref().and_then(Notifier::watchdog_interval);
    let model_file = config.model_file.clone();
    let engagement_file = config.engagement_file.clone();
    let mut session = Session::new(core, actuator, config, link.autopilot(), watchdog, Instant::now());
    if px4.is_some() {
        let (system, component) = link.ours();
        session = session.with_px4((system, u16::from(component)));
    }
    let mut io = Io {
        link,
        record,
        notifier,
        model_file,
        engagement_file,
        px4,
        px4_error_said: false,
        commands_sent: 0,
    };
    let mut out = Vec::new();
    loop {
        session.poll(Instant::now(), &mut out);
        io.flush(&mut out).await;
        let message = tokio::select! {
            biased;
            () = shutdown.cancelled() => break,
            m = io.link.recv() => m?,
        };
        session.on_receive(message, Instant::now(), &mut out);
        io.flush(&mut out).await;
    }
    let mut report = session.finish(&mut out);
    io.flush(&mut out).await;
    report.link = io.link.counts;
    report.commands_sent = io.commands_sent;
    if let Some(r) = io.record.as_mut() {
        if let Err(e) = r.finish() {
            tracing::warn!(error = %e, "the record was not finished");
        }
    }
    Ok(report)
}

/// The loop's edges: the link, systemd, the decision record and the model file.
struct Io<T: Transport> {
    link: MavLink<T>,
    record: Record,
    notifier: Option<Notifier>,
    model_file: Option<ModelFile>,
    engagement_file: Option<EngagementFile>,
    px4: Option<Box<dyn Px4Bridge>>,
    px4_error_said: bool,
    commands_sent: u64,
}

impl<T: Transport> Io<T> {
    /// Carry out what the session asked, in order.
    async fn flush(&mut self, out: &mut Vec<Output>) {
        for o in out.drain(..) {
            match o {
                Output::Send(m) => {
                    let _ = self.link.send(&m).await;
                }
                Output::Command(m) => {
                    if self.link.send(&m).await.is_ok() {
                        self.commands_sent += 1;
                    }
                }
                // A notification that cannot be delivered is not the daemon's failure: ignored.
                Output::Notify(n) => {
                    if let Some(notifier) = self.notifier.as_ref() {
                        let _ = match &n {
                            Notice::Ready(s) => notifier.ready(s),
                            Notice::Status(s) => notifier.status(s),
                            Notice::Watchdog => notifier.watchdog(),
                            Notice::Stopping(s) => notifier.stopping(s),
                        };
                    }
                }
                // A record that cannot be written is not the daemon's failure: ignored.
                Output::Record(topic, t_us, line) => {
                    if let Some(r) = self.record.as_mut() {
                        let _ = r.write(topic, t_us, &line);
                    }
                }
                Output::SaveEngagement {
                    engagement,
                    autopilot,
                    motor_curve,
                } => {
                    if let Some(f) = self.engagement_file.as_ref() {
                        if let Err(e) = f.save(&engagement, autopilot, motor_curve, unix_ms_now()) {
                            tracing::warn!(path = %f.path.display(), error = %e, "engagement record not written");
                        }
                    }
                }
                Output::Px4(m) => {
                    let sent = match self.px4.as_mut() {
                        Some(bridge) => bridge.send(&m),
                        None => Err(std::io::Error::other("no bridge is open")),
                    };
                    match sent {
                        Ok(()) if matches!(m, ToPx4::Motors(_)) => self.commands_sent += 1,
                        Ok(()) => {}
                        Err(e) if !self.px4_error_said => {
                            tracing::error!(error = %e, "PX4's DDS bridge did not take a message");
                            self.px4_error_said = true;
                        }
                        Err(_) => {}
                    }
                }
                Output::ClearEngagement => {
                    if let Some(f) = self.engagement_file.as_ref() {
                        if let Err(e) = f.clear() {
                            tracing::warn!(path = %f.path.display(), error = %e, "engagement record not removed");
                        }
                    }
                }
                Output::Save(identified) => {
                    if let Some(f) = self.model_file.as_ref() {
                        match f.save(&identified) {
                            Ok(()) => tracing::info!(path = %f.path.display(), "identified model saved"),
                            Err(e) => {
                                tracing::warn!(path = %f.path.display(), error = %e, "identified model not saved")
                            }
                        }
                    }
                }
            }
        }
    }
}

/// One structured `tracing` event per fault or transition.
pub fn log_event(e: &Event) {
    match e {
        Event::Fault {
            t,
            motor,
            probability,
            latency_s,
            detector,
        } => tracing::error!(
            event = "fault",
            t_s = t.as_secs_f64(),
            motor = motor.number(),
            probability,
            latency_ms = latency_s * 1e3,
            detector,
            "motor {motor} lost"
        ),
        Event::Engaged {
            t,
            health,
            target_ned_m,
        } => tracing::warn!(
            event = "engaged",
            t_s = t.as_secs_f64(),
            motors = health.working_count(),
            health_mask = health.mask(),
            target = ?target_ned_m,
            "flying {} motors",
            health.working_count()
        ),
        Event::Unserved { t, health } => tracing::error!(
            event = "unserved",
            t_s = t.as_secs_f64(),
            health_mask = health.mask(),
            "no policy for {health}"
        ),
        Event::Released { t, reason } => tracing::error!(
            event = "released",
            t_s = t.as_secs_f64(),
            reason = reason.as_str(),
            "stopped overriding: the autopilot has the motors"
        ),
        Event::Resumed { t, health, gap_s } => tracing::warn!(
            event = "resumed",
            t_s = t.as_secs_f64(),
            motors = health.working_count(),
            health_mask = health.mask(),
            gap_ms = gap_s * 1e3,
            "restarted while engaged: flying {} motors again",
            health.working_count()
        ),
        Event::ResumeRefused { t, reason } => tracing::warn!(
            event = "resume_refused",
            t_s = t.as_secs_f64(),
            reason = %reason,
            "engagement record not resumed: {reason}"
        ),
        Event::Stale { t, what } => tracing::warn!(
            event = "stale",
            t_s = t.as_secs_f64(),
            what = ?what,
            "stale state: not commanding"
        ),
    }
}
