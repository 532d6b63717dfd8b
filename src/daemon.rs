//! The service loop: link in, decision core, actuator out. All I/O is here;
//! every decision is the core's.
//!
//! Behaviour:
//! - start: HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER); once the autopilot's
//!   flavour is known (`link.autopilot`, or its first HEARTBEAT,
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

use std::io::Write;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::MessageData;
use propguard_core::detect::{Identified, VehicleTime};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::actuator::{ActuatorBackend, ArduPilotBridge};
use crate::autopilot::{self, Flavour, MotorCurve, OutputDecoder, OutputUnits};
use crate::link::{LinkCounts, MavLink, Transport};
use crate::model_file::ModelFile;
use crate::notify::Notifier;
use crate::protocol;
use propguard_core::supervisor::{Event, Mode, Supervisor};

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
    /// The autopilot's flavour, once known.
    pub flavour: Option<Flavour>,
    /// Measured rate of ATTITUDE_QUATERNION, LOCAL_POSITION_NED and the motor outputs (Hz, last check).
    pub stream_hz: [f64; 3],
    /// Last vehicle time seen.
    pub last_t: VehicleTime,
    /// The last residual model identified in flight and put in use.
    pub identified: Option<Identified>,
}

/// Where the decision record goes.
pub type Record = Option<Box<dyn Write + Send>>;

/// Streams the core needs at full rate (with the flavour's motor outputs).
const FAST_STREAMS: [u32; 2] = [
    dialect::ATTITUDE_QUATERNION_DATA::ID,
    dialect::LOCAL_POSITION_NED_DATA::ID,
];

/// Settings of the loop (from the config's `[link]`).
#[derive(Debug, Clone)]
pub struct LoopConfig {
    /// Requested fast-stream rate (Hz).
    pub stream_hz: f64,
    /// Wall time without telemetry before a reclaiming HEARTBEAT.
    pub reclaim_after: Duration,
    /// Wall time without telemetry = link lost.
    pub link_timeout: Duration,
    /// The autopilot's flavour if configured (`None`: from its HEARTBEAT).
    pub flavour: Option<Flavour>,
    /// PX4's PWM range of its reported motor outputs (µs).
    pub pwm_range_us: (f64, f64),
    /// Where an identified residual model is saved (none: not kept).
    pub model_file: Option<ModelFile>,
}

/// Run the loop until `shutdown`.
pub async fn run_loop<T: Transport>(
    link: MavLink<T>,
    mut core: Supervisor,
    actuator: Box<dyn ActuatorBackend>,
    config: LoopConfig,
    record: Record,
    notifier: Option<Notifier>,
    shutdown: CancellationToken,
) -> std::io::Result<RunReport> {
    let target = link.autopilot();
    let mut io = Io {
        link,
        actuator,
        report: RunReport::default(),
        record,
        model_file: config.model_file.clone(),
    };
    let mut ready = false;
    let watchdog = notifier.as_ref().and_then(Notifier::watchdog_interval);
    let mut last_watchdog: Option<Instant> = None;
    // A notification that cannot be delivered is not the daemon's failure: ignored.
    let say = |f: &dyn Fn(&Notifier) -> std::io::Result<()>| {
        if let Some(n) = notifier.as_ref() {
            let _ = f(n);
        }
    };
    let mut last_heartbeat = Instant::now() - Duration::from_secs(10);
    let mut last_telemetry = Instant::now();
    let mut last_reclaim = Instant::now();
    let mut link_lost = false;
    let mut drained = false;
    let mut untick: Option<VehicleTime> = None;
    let mut counts = [0u64; 3];
    let mut window_start: Option<VehicleTime> = None;
    let mut requested = false;
    let mut last_attitude: Option<Instant> = None;
    let mut flavour = config.flavour;
    io.report.flavour = flavour;
    let mut outputs = OutputDecoder::new(config.pwm_range_us);
    let mut params: std::collections::BTreeMap<String, f64> = Default::default();
    let mut curve_error_said = false;
    let request = |flavour: Flavour| {
        let mut msgs: Vec<MavMessage> = FAST_STREAMS
            .iter()
            .chain(&[
                flavour.output_stream(),
                dialect::POSITION_TARGET_LOCAL_NED_DATA::ID,
            ])
            .map(|&id| protocol::set_message_interval(target, id, config.stream_hz))
            .collect();
        msgs.push(protocol::set_message_interval(
            target,
            dialect::EXTENDED_SYS_STATE_DATA::ID,
            10.0,
        ));
        msgs
    };
    loop {
        if let Some(every) = watchdog {
            if last_watchdog.is_none_or(|t| Instant::now() - t >= every) {
                say(&|n| n.watchdog());
                last_watchdog = Some(Instant::now());
            }
        }
        if Instant::now() - last_heartbeat >= Duration::from_secs(1) {
            let engaged = matches!(core.mode(), Mode::Engaged { .. });
            let _ = io.link.send(&protocol::heartbeat(engaged)).await;
            last_heartbeat = Instant::now();
            // Ask once the flavour is known, and again each second while no
            // attitude arrives (a request sent before a relay or the
            // autopilot's link was up is lost).
            let no_attitude =
                last_attitude.is_none_or(|t: Instant| Instant::now() - t > Duration::from_secs(2));
            if let (true, Some(f)) = (!requested || no_attitude, flavour) {
                for m in request(f) {
                    let _ = io.link.send(&m).await;
                }
                requested = true;
            }
            let curve_known = matches!(outputs.units, Some(OutputUnits::ArduPilot(_)));
            if flavour == Some(Flavour::ArduPilot) && !curve_known {
                for name in MotorCurve::PARAMS.iter().filter(|n| !params.contains_key(**n)) {
                    let _ = io.link.send(&autopilot::param_request(target, name)).await;
                }
            }
        }
        let since = Instant::now() - last_telemetry;
        if since >= config.reclaim_after && Instant::now() - last_reclaim >= config.reclaim_after {
            let _ = io.link.send(&protocol::heartbeat(false)).await;
            last_reclaim = Instant::now();
        }
        // Only a receive that found nothing waiting can show the link is gone:
        // after the daemon itself was descheduled for a while, the socket
        // holds the telemetry of that time, and the link is fine.
        if since >= config.link_timeout && !link_lost && drained {
            link_lost = true;
            let t = io.report.last_t;
            let mut events: Vec<Event> = core.release(t, "link lost").into_iter().collect();
            if events.is_empty() {
                tracing::warn!(t_s = t.as_secs_f64(), "link lost: no telemetry");
            }
            if ready {
                say(&|n| n.status("link lost: no telemetry from the autopilot"));
            } else {
                say(&|n| n.status("waiting for the autopilot's telemetry"));
            }
            io.emit(&mut events).await;
        }
        let message = tokio::select! {
            biased;
            () = shutdown.cancelled() => break,
            m = io.link.recv() => m?,
        };
        drained = message.is_none();
        let Some(message) = message else {
            // Receive timeout: tick what is waiting.
            if let Some(t) = untick.take() {
                tick(&mut core, &mut io, t).await;
            }
            continue;
        };
        let was_ready = ready;
        if !ready {
            ready = true;
            tracing::info!("link up: hearing the autopilot");
            say(&|n| n.ready("monitoring: hearing the autopilot"));
        }
        match &message {
            MavMessage::HEARTBEAT(d) if flavour.is_none() => {
                flavour = Flavour::from_heartbeat(d);
                if let Some(f) = flavour {
                    tracing::info!(autopilot = f.name(), "autopilot flavour from its HEARTBEAT");
                    io.report.flavour = flavour;
                    // Ask for the streams now rather than at the next heartbeat.
                    last_heartbeat = Instant::now() - Duration::from_secs(10);
                }
            }
            MavMessage::PARAM_VALUE(d) if flavour == Some(Flavour::ArduPilot) => {
                if let Some((name, value)) = autopilot::param_value(d) {
                    if MotorCurve::PARAMS.contains(&name.as_str()) && outputs.units.is_none() {
                        params.insert(name, value);
                        match MotorCurve::from_params(&params) {
                            Ok(curve) => {
                                tracing::info!(?curve, "ArduPilot motor curve read from its parameters");
                                outputs.units = Some(OutputUnits::ArduPilot(curve));
                                io.actuator = Box::new(ArduPilotBridge::new(curve));
                            }
                            Err(e) if params.len() == MotorCurve::PARAMS.len() && !curve_error_said => {
                                tracing::error!(
                                    "{e}: PropGuard cannot read or command this vehicle's motors"
                                );
                                curve_error_said = true;
                            }
                            Err(_) => {}
                        }
                    }
                }
            }
            _ => {}
        }
        let Some(sample) = outputs.telemetry(&message) else {
            continue;
        };
        last_telemetry = Instant::now();
        if link_lost {
            link_lost = false;
            if was_ready {
                tracing::info!("link back");
                say(&|n| n.status("link back"));
            }
        }
        match &message {
            MavMessage::ATTITUDE_QUATERNION(_) => {
                counts[0] += 1;
                last_attitude = Some(Instant::now());
            }
            MavMessage::LOCAL_POSITION_NED(_) => counts[1] += 1,
            MavMessage::ACTUATOR_OUTPUT_STATUS(_) | MavMessage::SERVO_OUTPUT_RAW(_) => counts[2] += 1,
            _ => {}
        }
        // A new attitude closes the previous tick's set of samples.
        if let propguard_core::state::Telemetry::Attitude { t, .. } = sample {
            if let Some(prev) = untick.take() {
                if prev < t {
                    tick(&mut core, &mut io, prev).await;
                }
            }
            let start = *window_start.get_or_insert(t);
            if t.secs_since(start) >= 1.0 {
                let secs = t.secs_since(start);
                io.report.stream_hz = counts.map(|c| c as f64 / secs);
                let low = io.report.stream_hz.iter().any(|&hz| hz < 0.8 * config.stream_hz);
                if low {
                    tracing::warn!(
                        attitude_hz = io.report.stream_hz[0],
                        position_hz = io.report.stream_hz[1],
                        outputs_hz = io.report.stream_hz[2],
                        "telemetry below the requested rate: asking again"
                    );
                    if let Some(f) = flavour {
                        for m in request(f) {
                            let _ = io.link.send(&m).await;
                        }
                    }
                }
                counts = [0; 3];
                window_start = Some(t);
            }
        }
        if let Some(t) = core.push(&sample) {
            untick = Some(t);
            io.report.last_t = t;
        }
        // Motor outputs come last in a step: tick at once when they match the attitude.
        if let propguard_core::state::Telemetry::MotorOutputs { t, .. } = sample {
            if untick == Some(t) {
                untick = None;
                tick(&mut core, &mut io, t).await;
            }
        }
    }
    let t = io.report.last_t;
    let mut events: Vec<Event> = core.release(t, "daemon shutting down").into_iter().collect();
    io.emit(&mut events).await;
    io.report.ticks = core.ticks;
    io.report.stale_ticks = core.stale_ticks;
    io.report.window_restarts = core.window_restarts();
    if io.report.window_restarts > 0 {
        tracing::warn!(
            restarts = io.report.window_restarts,
            "the LSTM window started over on gaps in the telemetry (no detection until it refilled)"
        );
    }
    io.report.link = io.link.counts;
    say(&|n| n.stopping("shutting down"));
    if let Some(r) = io.record.as_mut() {
        let _ = r.flush();
    }
    Ok(io.report)
}

/// The loop's edges: the link, the motors' backend and what is written down.
struct Io<T: Transport> {
    link: MavLink<T>,
    actuator: Box<dyn ActuatorBackend>,
    report: RunReport,
    record: Record,
    model_file: Option<ModelFile>,
}

impl<T: Transport> Io<T> {
    /// Log, record, announce (STATUSTEXT) and keep each event.
    async fn emit(&mut self, events: &mut Vec<Event>) {
        for e in events.drain(..) {
            log_event(&e);
            if let Some(r) = self.record.as_mut() {
                let _ = writeln!(r, "{}", serde_json::json!({"event": format!("{e:?}")}));
            }
            let (severity, text) = e.statustext();
            let _ = self.link.send(&protocol::statustext(severity, &text)).await;
            self.report.events.push(e);
        }
    }
}

/// One tick of the core at `now`, and what it decided sent out.
async fn tick<T: Transport>(core: &mut Supervisor, io: &mut Io<T>, now: VehicleTime) {
    let mut out = core.tick(now);
    if let Some(identified) = out.identified.take() {
        let nominal_rms = identified.nominal_rms_rad_s2;
        tracing::info!(event = "identified", t_s = now.as_secs_f64(), samples = identified.samples,
            lag_s = identified.lag_s, delay_s = identified.delay_s,
            inertia_kg_m2 = ?identified.inertia_kg_m2, fit_rms_rad_s2 = ?identified.fit_rms_rad_s2,
            nominal_rms_rad_s2 = ?nominal_rms, clamped = ?identified.clamped,
            at_grid_edge = identified.at_grid_edge, "residual model identified in flight, now in use");
        if identified.at_bounds() {
            // Still used: its measured residual spread is real (PX4 SIH: roll residual 10 rad/s²).
            tracing::warn!(event = "identified_at_bounds", lag_s = identified.lag_s,
                clamped = ?identified.clamped, at_grid_edge = identified.at_grid_edge,
                "identified residual model sits on its bounds: the model's structure may not fit this vehicle");
        }
        if let Some(f) = io.model_file.as_ref() {
            match f.save(&identified) {
                Ok(()) => tracing::info!(path = %f.path.display(), "identified model saved"),
                Err(e) => tracing::warn!(path = %f.path.display(), error = %e, "identified model not saved"),
            }
        }
        io.report.identified = Some(identified);
    }
    if let Some(c) = out.command {
        match io.actuator.message(&c, io.link.autopilot(), now.as_us()) {
            Some(m) => {
                if io.link.send(&m).await.is_ok() {
                    io.report.commands_sent += 1;
                }
            }
            None => out
                .events
                .extend(core.release(now, "actuator refused the command")),
        }
    }
    if let Some(r) = io.record.as_mut() {
        let v = out.verdict;
        let line = serde_json::json!({
            "t_s": now.as_secs_f64(),
            "mode": core.mode().name(),
            "cmd": out.command,
            "candidate": v.map(|v| v.candidate.to_string()),
            "score": v.map(|v| v.score),
            "p": v.map(|v| v.probability),
        });
        let _ = writeln!(r, "{line}");
    }
    io.emit(&mut out.events).await;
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
        Event::Stale { t, what } => tracing::warn!(
            event = "stale",
            t_s = t.as_secs_f64(),
            what = ?what,
            "stale state: not commanding"
        ),
    }
}
