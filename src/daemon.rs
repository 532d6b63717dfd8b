//! The service loop: link in, decision core, actuator out. All I/O is here;
//! every decision is the core's.
//!
//! Behaviour:
//! - start: HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER), then MAV_CMD_SET_MESSAGE_INTERVAL
//!   for ATTITUDE_QUATERNION, LOCAL_POSITION_NED and ACTUATOR_OUTPUT_STATUS at
//!   `link.stream_hz` (plus EXTENDED_SYS_STATE and POSITION_TARGET_LOCAL_NED
//!   slower); after each second of vehicle time the measured rates are
//!   checked and the requests repeated while a stream is below 80 %;
//! - a tick runs once per attitude sample, after the other streams of the
//!   same vehicle time have arrived (or the next attitude shows they will not);
//! - no telemetry for `link.reclaim_after_ms`: a HEARTBEAT, so that an
//!   autopilot that answers only its last peer streams to us again; none for
//!   `link.link_timeout_ms`: link lost — the daemon stops overriding (the
//!   autopilot's override timeout gives it the motors) and says so;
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
use propguard_core::detect::VehicleTime;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::actuator::ActuatorBackend;
use crate::core::supervisor::{Core, Event, Mode};
use crate::link::{self, LinkCounts, MavLink, Transport};
use crate::notify::Notifier;

/// What a run did (for tests and the exit summary).
#[derive(Debug, Clone, Default)]
pub struct RunReport {
    /// Every event, in order.
    pub events: Vec<Event>,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks without fresh state.
    pub stale_ticks: u64,
    /// Override messages sent.
    pub commands_sent: u64,
    /// Link counters.
    pub link: LinkCounts,
    /// Measured rate of ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ACTUATOR_OUTPUT_STATUS (Hz, last check).
    pub stream_hz: [f64; 3],
    /// Last vehicle time seen.
    pub last_t: VehicleTime,
}

/// Where the decision record goes.
pub type Record = Option<Box<dyn Write + Send>>;

/// Streams the core needs at full rate.
const FAST_STREAMS: [u32; 3] = [
    dialect::ATTITUDE_QUATERNION_DATA::ID,
    dialect::LOCAL_POSITION_NED_DATA::ID,
    dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID,
];

/// Settings of the loop (from the config's `[link]`).
#[derive(Debug, Clone, Copy)]
pub struct LoopConfig {
    /// Requested fast-stream rate (Hz).
    pub stream_hz: f64,
    /// Wall time without telemetry before a reclaiming HEARTBEAT.
    pub reclaim_after: Duration,
    /// Wall time without telemetry = link lost.
    pub link_timeout: Duration,
}

/// Run the loop until `shutdown`.
pub async fn run_loop<T: Transport>(
    mut link: MavLink<T>,
    mut core: Core,
    mut actuator: Box<dyn ActuatorBackend>,
    config: LoopConfig,
    mut record: Record,
    notifier: Option<Notifier>,
    shutdown: CancellationToken,
) -> std::io::Result<RunReport> {
    let target = link.autopilot();
    let mut report = RunReport::default();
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
    let mut untick: Option<VehicleTime> = None;
    let mut counts = [0u64; 3];
    let mut window_start: Option<VehicleTime> = None;
    let mut requested = false;
    let request = || {
        let mut msgs: Vec<MavMessage> = FAST_STREAMS
            .iter()
            .map(|&id| link::set_message_interval(target, id, config.stream_hz))
            .collect();
        msgs.push(link::set_message_interval(
            target,
            dialect::EXTENDED_SYS_STATE_DATA::ID,
            10.0,
        ));
        msgs.push(link::set_message_interval(
            target,
            dialect::POSITION_TARGET_LOCAL_NED_DATA::ID,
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
            let _ = link.send(&link::heartbeat(engaged)).await;
            last_heartbeat = Instant::now();
            if !requested {
                for m in request() {
                    let _ = link.send(&m).await;
                }
                requested = true;
            }
        }
        let since = Instant::now() - last_telemetry;
        if since >= config.reclaim_after && Instant::now() - last_reclaim >= config.reclaim_after {
            let _ = link.send(&link::heartbeat(false)).await;
            last_reclaim = Instant::now();
        }
        if since >= config.link_timeout && !link_lost {
            link_lost = true;
            let t = report.last_t;
            let mut events: Vec<Event> = core.release(t, "link lost").into_iter().collect();
            if events.is_empty() {
                tracing::warn!(t_s = t.as_secs_f64(), "link lost: no telemetry");
            }
            if ready {
                say(&|n| n.status("link lost: no telemetry from the autopilot"));
            } else {
                say(&|n| n.status("waiting for the autopilot's telemetry"));
            }
            emit(&mut link, &mut events, &mut report, &mut record).await;
        }
        let message = tokio::select! {
            biased;
            () = shutdown.cancelled() => break,
            m = link.recv() => m?,
        };
        let Some(message) = message else {
            // Receive timeout: tick what is waiting.
            if let Some(t) = untick.take() {
                tick(&mut core, t, &mut link, &mut *actuator, &mut report, &mut record).await;
            }
            continue;
        };
        let was_ready = ready;
        if !ready {
            ready = true;
            tracing::info!("link up: hearing the autopilot");
            say(&|n| n.ready("monitoring: hearing the autopilot"));
        }
        let Some(sample) = link::telemetry(&message) else {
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
            MavMessage::ATTITUDE_QUATERNION(_) => counts[0] += 1,
            MavMessage::LOCAL_POSITION_NED(_) => counts[1] += 1,
            MavMessage::ACTUATOR_OUTPUT_STATUS(_) => counts[2] += 1,
            _ => {}
        }
        // A new attitude closes the previous tick's set of samples.
        if let crate::core::state::Telemetry::Attitude { t, .. } = sample {
            if let Some(prev) = untick.take() {
                if prev < t {
                    tick(
                        &mut core,
                        prev,
                        &mut link,
                        &mut *actuator,
                        &mut report,
                        &mut record,
                    )
                    .await;
                }
            }
            let start = *window_start.get_or_insert(t);
            if t.secs_since(start) >= 1.0 {
                let secs = t.secs_since(start);
                report.stream_hz = counts.map(|c| c as f64 / secs);
                let low = report.stream_hz.iter().any(|&hz| hz < 0.8 * config.stream_hz);
                if low {
                    tracing::warn!(
                        attitude_hz = report.stream_hz[0],
                        position_hz = report.stream_hz[1],
                        outputs_hz = report.stream_hz[2],
                        "telemetry below the requested rate: asking again"
                    );
                    for m in request() {
                        let _ = link.send(&m).await;
                    }
                }
                counts = [0; 3];
                window_start = Some(t);
            }
        }
        if let Some(t) = core.push(&sample) {
            untick = Some(t);
            report.last_t = t;
        }
        // Motor outputs come last in a step: tick at once when they match the attitude.
        if let crate::core::state::Telemetry::MotorOutputs { t, .. } = sample {
            if untick == Some(t) {
                untick = None;
                tick(&mut core, t, &mut link, &mut *actuator, &mut report, &mut record).await;
            }
        }
    }
    let t = report.last_t;
    let mut events: Vec<Event> = core.release(t, "daemon shutting down").into_iter().collect();
    emit(&mut link, &mut events, &mut report, &mut record).await;
    report.ticks = core.ticks;
    report.stale_ticks = core.stale_ticks;
    report.link = link.counts;
    say(&|n| n.stopping("shutting down"));
    if let Some(r) = record.as_mut() {
        let _ = r.flush();
    }
    Ok(report)
}

async fn tick<T: Transport>(
    core: &mut Core,
    now: VehicleTime,
    link: &mut MavLink<T>,
    actuator: &mut dyn ActuatorBackend,
    report: &mut RunReport,
    record: &mut Record,
) {
    let mut out = core.tick(now);
    if let Some(c) = out.command {
        match actuator.message(&c, link.autopilot(), now.as_us()) {
            Some(m) => {
                if link.send(&m).await.is_ok() {
                    report.commands_sent += 1;
                }
            }
            None => out
                .events
                .extend(core.release(now, "actuator refused the command")),
        }
    }
    if let Some(r) = record.as_mut() {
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
    emit(link, &mut out.events, report, record).await;
}

async fn emit<T: Transport>(
    link: &mut MavLink<T>,
    events: &mut Vec<Event>,
    report: &mut RunReport,
    record: &mut Record,
) {
    for e in events.drain(..) {
        log_event(&e);
        if let Some(r) = record.as_mut() {
            let _ = writeln!(r, "{}", serde_json::json!({"event": format!("{e:?}")}));
        }
        let (severity, text) = e.statustext();
        let _ = link.send(&link::statustext(severity, &text)).await;
        report.events.push(e);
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
        Event::Stale { t, what } => tracing::warn!(
            event = "stale",
            t_s = t.as_secs_f64(),
            what = ?what,
            "stale state: not commanding"
        ),
    }
}
