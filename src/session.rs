//! The daemon's protocol logic, sans I/O: decoded MAVLink messages and wall
//! time in, messages to send and things to do out ([`Output`]), the shape of
//! the SITL's `Vehicle`. [`crate::daemon::run_loop`] only moves bytes and
//! timers; the behaviour it documents is this module's.
//!
//! Wall time (tokio's [`Instant`], so tests may pause it) drives only the
//! link's own timers: HEARTBEAT each second, the reclaiming HEARTBEAT, link
//! loss and the systemd watchdog. Every decision about the vehicle runs on
//! vehicle time inside the [`Supervisor`].

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::MessageData;
use propguard_core::detect::{Identified, VehicleTime, Verdict};
use propguard_core::resume::Engagement;
use propguard_core::supervisor::{Event, Mode, Supervisor};
use tokio::time::Instant;

use crate::actuator::{ActuatorBackend, ArduPilotBridge};
use crate::autopilot::{self, Autopilot, MotorCurve, OutputDecoder, OutputUnits};
use crate::daemon::{log_event, LoopConfig, RunReport};
use crate::protocol;
use crate::px4::edge::Px4Edge;
use crate::px4::offboard::ToPx4;
use crate::record::Topic;

/// Streams the core needs at full rate (with the autopilot's motor outputs).
const FAST_STREAMS: [u32; 2] = [
    dialect::ATTITUDE_QUATERNION_DATA::ID,
    dialect::LOCAL_POSITION_NED_DATA::ID,
];

/// A systemd notification (`crate::notify`).
#[derive(Debug, Clone, PartialEq)]
pub enum Notice {
    /// READY=1 with a status.
    Ready(String),
    /// STATUS=.
    Status(String),
    /// WATCHDOG=1.
    Watchdog,
    /// STOPPING=1 with a status.
    Stopping(String),
}

/// What the session asks its edges to do.
#[derive(Debug, Clone)]
pub enum Output {
    /// Send this message to the autopilot.
    Send(MavMessage),
    /// Send this motor command (counted in the report when it went out).
    Command(MavMessage),
    /// Tell systemd.
    Notify(Notice),
    /// Write this to the record, on this topic, at this vehicle time (µs).
    Record(Topic, u64, serde_json::Value),
    /// Save this identified residual model (`identify.file`).
    Save(Identified),
    /// Record this engagement (`resume.file`), before anything after it is sent.
    SaveEngagement {
        /// What the core flies.
        engagement: Engagement,
        /// The autopilot, if known.
        autopilot: Option<Autopilot>,
        /// ArduPilot's motor curve, once read.
        motor_curve: Option<MotorCurve>,
    },
    /// Remove the engagement record: the motors are handed back for good.
    ClearEngagement,
    /// Publish this on PX4's DDS bridge (its `ActuatorMotors` counted as a command).
    Px4(ToPx4),
}

/// The record of a motor command `c` sent at `now` through `backend`.
fn command_record(now: VehicleTime, c: &[f32; propguard_core::motors::MOTOR_COUNT], backend: &str) -> Output {
    let line = serde_json::json!({"t_s": now.as_secs_f64(), "cmd": c, "backend": backend});
    Output::Record(Topic::MotorCommand, now.as_us(), line)
}

/// Vehicle time between two writes of the engagement record while engaged (s).
const SAVE_ENGAGEMENT_EVERY_S: f64 = 0.2;

/// The daemon's protocol state between the link and the decision core.
#[derive(Debug)]
pub struct Session {
    core: Supervisor,
    actuator: Box<dyn ActuatorBackend>,
    config: LoopConfig,
    autopilot: (u8, u8),
    watchdog: Option<Duration>,
    report: RunReport,
    ready: bool,
    last_watchdog: Option<Instant>,
    last_heartbeat: Instant,
    last_telemetry: Instant,
    last_reclaim: Instant,
    link_lost: bool,
    drained: bool,
    untick: Option<VehicleTime>,
    counts: [u64; 3],
    window_start: Option<VehicleTime>,
    requested: bool,
    last_attitude: Option<Instant>,
    autopilot_known: Option<Autopilot>,
    outputs: OutputDecoder,
    params: std::collections::BTreeMap<String, f64>,
    curve_error_said: bool,
    /// Vehicle time of the last engagement record written.
    engagement_saved: Option<VehicleTime>,
    /// PX4's actuator edge, with the DDS bridge configured.
    px4: Option<Px4Edge>,
    px4_refusal_said: bool,
}

impl Session {
    /// A session for the autopilot `(system, component)`, started at wall
    /// time `now`; `watchdog` is systemd's half interval, if it watches.
    pub fn new(
        core: Supervisor,
        actuator: Box<dyn ActuatorBackend>,
        config: LoopConfig,
        autopilot: (u8, u8),
        watchdog: Option<Duration>,
        now: Instant,
    ) -> Session {
        let known = config.autopilot;
        let outputs = OutputDecoder::new(config.pwm_range_us);
        let recorded_curve = config.motor_curve;
        let mut session = Session {
            core,
            actuator,
            autopilot,
            watchdog,
            report: RunReport {
                autopilot: known,
                ..RunReport::default()
            },
            ready: false,
            last_watchdog: None,
            last_heartbeat: now - Duration::from_secs(10),
            last_telemetry: now,
            last_reclaim: now,
            link_lost: false,
            drained: false,
            untick: None,
            counts: [0; 3],
            window_start: None,
            requested: false,
            last_attitude: None,
            autopilot_known: known,
            outputs,
            params: Default::default(),
            curve_error_said: false,
            engagement_saved: None,
            px4: None,
            px4_refusal_said: false,
            config,
        };
        if let Some(curve) = recorded_curve {
            // From the engagement record of the daemon before this one: command at once.
            session.use_motor_curve(curve);
        }
        session
    }

    /// Take a PX4 over through its DDS bridge, as `source` (our system,
    /// component): [`Output::Px4`] carries what to publish.
    pub fn with_px4(mut self, source: (u8, u16)) -> Session {
        self.px4 = Some(Px4Edge::new(self.autopilot, source));
        self
    }

    /// Read ArduPilot's motor outputs and command its motors through `curve`.
    fn use_motor_curve(&mut self, curve: MotorCurve) {
        self.outputs.units = Some(OutputUnits::ArduPilot(curve));
        self.actuator = Box::new(ArduPilotBridge::new(curve));
    }

    /// The decision core.
    pub fn core(&self) -> &Supervisor {
        &self.core
    }

    /// The stream requests for `autopilot`.
    fn requests(&self, autopilot: Autopilot) -> Vec<MavMessage> {
        let hz = self.config.stream_hz;
        let mut msgs: Vec<MavMessage> = FAST_STREAMS
            .iter()
            .chain(&[
                autopilot.output_stream(),
                dialect::POSITION_TARGET_LOCAL_NED_DATA::ID,
            ])
            .map(|&id| protocol::set_message_interval(self.autopilot, id, hz))
            .collect();
        msgs.push(protocol::set_message_interval(
            self.autopilot,
            dialect::EXTENDED_SYS_STATE_DATA::ID,
            10.0,
        ));
        msgs
    }

    /// The timers due at wall time `now`, before the next receive.
    pub fn poll(&mut self, now: Instant, out: &mut Vec<Output>) {
        if let Some(every) = self.watchdog {
            if self.last_watchdog.is_none_or(|t| now - t >= every) {
                out.push(Output::Notify(Notice::Watchdog));
                self.last_watchdog = Some(now);
            }
        }
        if now - self.last_heartbeat >= Duration::from_secs(1) {
            let engaged = matches!(self.core.mode(), Mode::Engaged { .. });
            out.push(Output::Send(protocol::heartbeat(engaged)));
            self.last_heartbeat = now;
            // Ask once the autopilot is known, and again each second while no
            // attitude arrives (a request sent before a relay or the
            // autopilot's link was up is lost).
            let no_attitude = self
                .last_attitude
                .is_none_or(|t: Instant| now - t > Duration::from_secs(2));
            if let (true, Some(f)) = (!self.requested || no_attitude, self.autopilot_known) {
                out.extend(self.requests(f).into_iter().map(Output::Send));
                self.requested = true;
            }
            let curve_known = matches!(self.outputs.units, Some(OutputUnits::ArduPilot(_)));
            if self.autopilot_known == Some(Autopilot::ArduPilot) && !curve_known {
                for name in MotorCurve::PARAMS
                    .iter()
                    .filter(|n| !self.params.contains_key(**n))
                {
                    out.push(Output::Send(autopilot::param_request(self.autopilot, name)));
                }
            }
            if let (Some(edge), Some(Autopilot::Px4)) = (&self.px4, self.autopilot_known) {
                for name in edge.missing_params() {
                    out.push(Output::Send(autopilot::param_request(self.autopilot, name)));
                }
            }
        }
        let since = now - self.last_telemetry;
        if since >= self.config.reclaim_after && now - self.last_reclaim >= self.config.reclaim_after {
            out.push(Output::Send(protocol::heartbeat(false)));
            self.last_reclaim = now;
        }
        // Only a receive that found nothing waiting can show the link is gone:
        // after the daemon itself was descheduled for a while, the socket
        // holds the telemetry of that time, and the link is fine.
        if since >= self.config.link_timeout && !self.link_lost && self.drained {
            self.link_lost = true;
            let t = self.report.last_t;
            let events: Vec<Event> = self.core.release(t, "link lost").into_iter().collect();
            if events.is_empty() {
                tracing::warn!(t_s = t.as_secs_f64(), "link lost: no telemetry");
            }
            let status = if self.ready {
                "link lost: no telemetry from the autopilot"
            } else {
                "waiting for the autopilot's telemetry"
            };
            out.push(Output::Notify(Notice::Status(status.into())));
            self.emit(events, out);
        }
    }

    /// A receive finished at wall time `now`: `message`, or `None` when it
    /// timed out with nothing waiting.
    pub fn on_receive(&mut self, message: Option<MavMessage>, now: Instant, out: &mut Vec<Output>) {
        self.drained = message.is_none();
        let Some(message) = message else {
            // Receive timeout: tick what is waiting.
            if let Some(t) = self.untick.take() {
                self.tick(t, out);
            }
            return;
        };
        let was_ready = self.ready;
        if !self.ready {
            self.ready = true;
            tracing::info!("link up: hearing the autopilot");
            out.push(Output::Notify(Notice::Ready(
                "monitoring: hearing the autopilot".into(),
            )));
        }
        self.learn(&message, now);
        let Some(sample) = self.outputs.telemetry(&message) else {
            return;
        };
        self.last_telemetry = now;
        if self.config.record_all_topics {
            let t = sample.time().unwrap_or(self.report.last_t);
            out.push(Output::Record(
                Topic::Telemetry,
                t.as_us(),
                crate::record::telemetry_json(&sample, t),
            ));
        }
        if self.link_lost {
            self.link_lost = false;
            if was_ready {
                tracing::info!("link back");
                out.push(Output::Notify(Notice::Status("link back".into())));
            }
        }
        match &message {
            MavMessage::ATTITUDE_QUATERNION(_) => {
                self.counts[0] += 1;
                self.last_attitude = Some(now);
            }
            MavMessage::LOCAL_POSITION_NED(_) => self.counts[1] += 1,
            MavMessage::ACTUATOR_OUTPUT_STATUS(_) | MavMessage::SERVO_OUTPUT_RAW(_) => self.counts[2] += 1,
            _ => {}
        }
        self.group(sample, out);
    }

    /// A telemetry sample already decoded (a replayed record's), counted
    /// for the stream rates by its kind, then taken as [`Session::on_receive`] takes one.
    pub fn on_sample(&mut self, sample: propguard_core::state::Telemetry, out: &mut Vec<Output>) {
        use propguard_core::state::Telemetry as T;
        match sample {
            T::Attitude { .. } => self.counts[0] += 1,
            T::Position { .. } => self.counts[1] += 1,
            T::MotorOutputs { .. } => self.counts[2] += 1,
            T::PositionTarget { .. } | T::Status { .. } => {}
        }
        self.group(sample, out);
    }

    /// Into the core, ticking once a vehicle time's samples are all in.
    fn group(&mut self, sample: propguard_core::state::Telemetry, out: &mut Vec<Output>) {
        // A new attitude closes the previous tick's set of samples.
        if let propguard_core::state::Telemetry::Attitude { t, .. } = sample {
            if let Some(prev) = self.untick.take() {
                if prev < t {
                    self.tick(prev, out);
                }
            }
            self.check_rates(t, out);
        }
        if let Some(t) = self.core.push(&sample) {
            self.untick = Some(t);
            self.report.last_t = t;
        }
        // Motor outputs come last in a step: tick at once when they match the attitude.
        if let propguard_core::state::Telemetry::MotorOutputs { t, .. } = sample {
            if self.untick == Some(t) {
                self.untick = None;
                self.tick(t, out);
            }
        }
    }

    /// What a message says about the autopilot itself: which it is (from
    /// its HEARTBEAT) and, on ArduPilot, its motor curve parameters.
    fn learn(&mut self, message: &MavMessage, now: Instant) {
        match message {
            MavMessage::HEARTBEAT(d) if self.autopilot_known.is_none() => {
                self.autopilot_known = Autopilot::from_heartbeat(d);
                if let Some(f) = self.autopilot_known {
                    tracing::info!(autopilot = f.name(), "autopilot known from its HEARTBEAT");
                    self.report.autopilot = self.autopilot_known;
                    // Ask for the streams now rather than at the next heartbeat.
                    self.last_heartbeat = now - Duration::from_secs(10);
                }
            }
            MavMessage::HEARTBEAT(d) if self.autopilot_known == Some(Autopilot::Px4) => {
                if let Some(edge) = self.px4.as_mut() {
                    let was = edge.px4_in_offboard();
                    edge.on_heartbeat(d.custom_mode);
                    if edge.px4_in_offboard() != was {
                        let t_s = self.report.last_t.as_secs_f64();
                        match edge.px4_in_offboard() {
                            true => tracing::info!(
                                event = "px4_offboard",
                                t_s,
                                "PX4 in offboard mode: the daemon flies its motors"
                            ),
                            false => tracing::warn!(
                                event = "px4_offboard_left",
                                t_s,
                                main_mode = (d.custom_mode >> 16) & 0xFF,
                                "PX4 left offboard mode"
                            ),
                        }
                    }
                }
            }
            MavMessage::PARAM_VALUE(d) if self.autopilot_known == Some(Autopilot::Px4) => {
                let (Some(edge), Some((name, value))) = (self.px4.as_mut(), autopilot::px4_param_value(d))
                else {
                    return;
                };
                match edge.on_param(&name, value) {
                    Some(Ok(map)) => {
                        tracing::info!(?map, "PX4's motor order and failsafes read: it can be taken over")
                    }
                    Some(Err(e)) => {
                        tracing::error!("{e}: PropGuard will not take this PX4 over (it only detects)")
                    }
                    None => {}
                }
            }
            MavMessage::PARAM_VALUE(d) if self.autopilot_known == Some(Autopilot::ArduPilot) => {
                let Some((name, value)) = autopilot::param_value(d) else {
                    return;
                };
                if !MotorCurve::PARAMS.contains(&name.as_str()) || self.outputs.units.is_some() {
                    return;
                }
                self.params.insert(name, value);
                match MotorCurve::from_params(&self.params) {
                    Ok(curve) => {
                        tracing::info!(?curve, "ArduPilot motor curve read from its parameters");
                        self.use_motor_curve(curve);
                    }
                    Err(e) if self.params.len() == MotorCurve::PARAMS.len() && !self.curve_error_said => {
                        tracing::error!("{e}: PropGuard cannot read or command this vehicle's motors");
                        self.curve_error_said = true;
                    }
                    Err(_) => {}
                }
            }
            _ => {}
        }
    }

    /// After each second of vehicle time: the streams' measured rates, and
    /// the requests again while one is below 80 % of the rate asked for.
    fn check_rates(&mut self, t: VehicleTime, out: &mut Vec<Output>) {
        let start = *self.window_start.get_or_insert(t);
        let secs = t.secs_since(start);
        if secs < 1.0 {
            return;
        }
        self.report.stream_hz = self.counts.map(|c| c as f64 / secs);
        let hz = self.report.stream_hz;
        if hz.iter().any(|&h| h < 0.8 * self.config.stream_hz) {
            tracing::warn!(
                attitude_hz = hz[0],
                position_hz = hz[1],
                outputs_hz = hz[2],
                "telemetry below the requested rate: asking again"
            );
            if let Some(f) = self.autopilot_known {
                out.extend(self.requests(f).into_iter().map(Output::Send));
            }
        }
        self.counts = [0; 3];
        self.window_start = Some(t);
    }

    /// One tick of the core at `now`, and what it decided.
    fn tick(&mut self, now: VehicleTime, out: &mut Vec<Output>) {
        let mut tick = self.core.tick(now);
        if let Some(identified) = tick.identified.take() {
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
            out.push(Output::Save(identified.clone()));
            self.report.identified = Some(identified);
        }
        if let Some(engagement) = tick.engagement {
            let new = tick.events.iter().any(|e| matches!(e, Event::Engaged { .. }));
            let due = self
                .engagement_saved
                .is_none_or(|t| now.secs_since(t) >= SAVE_ENGAGEMENT_EVERY_S);
            if new || due {
                out.push(Output::SaveEngagement {
                    engagement,
                    autopilot: self.autopilot_known,
                    motor_curve: match self.outputs.units {
                        Some(OutputUnits::ArduPilot(curve)) => Some(curve),
                        _ => None,
                    },
                });
                self.engagement_saved = Some(now);
            }
        }
        if let (Some(edge), Some(Autopilot::Px4)) = (self.px4.as_mut(), self.autopilot_known) {
            let mut sent = Vec::new();
            match edge.tick(now.as_us(), tick.command.as_ref(), &mut sent) {
                Ok(true) => {
                    if let (Some(c), true) = (tick.command, self.config.record_all_topics) {
                        out.push(command_record(now, &c, "px4_dds"));
                    }
                }
                Ok(false) => tick
                    .events
                    .extend(self.core.release(now, "actuator refused the command")),
                Err(e) => {
                    if !self.px4_refusal_said {
                        tracing::error!(t_s = now.as_secs_f64(), "cannot take PX4 over: {e}");
                        self.px4_refusal_said = true;
                    }
                    tick.events
                        .extend(self.core.release(now, "PX4 cannot be taken over"));
                }
            }
            out.extend(sent.into_iter().map(Output::Px4));
        } else if let Some(c) = tick.command {
            match self.actuator.message(&c, self.autopilot, now.as_us()) {
                Some(m) => {
                    if self.config.record_all_topics {
                        out.push(command_record(now, &c, self.actuator.name()));
                    }
                    out.push(Output::Command(m))
                }
                None => tick
                    .events
                    .extend(self.core.release(now, "actuator refused the command")),
            }
        }
        let v = tick.verdict;
        let mut line = serde_json::json!({
            "t_s": now.as_secs_f64(),
            "mode": self.core.mode().name(),
            "cmd": tick.command,
            "candidate": v.map(|v| v.candidate.to_string()),
            "score": v.map(|v| v.score),
            "p": v.map(|v| v.probability),
        });
        if let Some(v) = v {
            let (name, parts) = self.core.detector_parts();
            let score = |v: &Verdict| {
                serde_json::json!({"candidate": v.candidate.to_string(), "score": v.score,
                    "threshold": v.threshold.is_finite().then_some(v.threshold), "evaluated": v.evaluated})
            };
            let mut detectors = serde_json::Map::new();
            detectors.insert(name.to_string(), score(&v));
            for (part, pv) in parts.iter().flatten() {
                detectors.insert(part.to_string(), score(pv));
            }
            line["detectors"] = detectors.into();
        }
        out.push(Output::Record(Topic::Tick, now.as_us(), line));
        self.emit(tick.events, out);
    }

    /// Log, record, announce (STATUSTEXT) and keep each event.
    fn emit(&mut self, events: Vec<Event>, out: &mut Vec<Output>) {
        for e in events {
            if matches!(e, Event::Released { .. } | Event::ResumeRefused { .. }) {
                out.push(Output::ClearEngagement);
                self.engagement_saved = None;
            }
            log_event(&e);
            let t = self.report.last_t;
            // `vehicle_t_s`, not `t_s`: a JSON-lines reader takes `t_s` lines for ticks.
            let mut line = serde_json::json!({"vehicle_t_s": t.as_secs_f64(), "event": format!("{e:?}")});
            if let Event::Fault {
                t, motor, detector, ..
            } = &e
            {
                line["fault"] = serde_json::json!({"t_s": t.as_secs_f64(), "motor": motor.number(), "detector": detector});
            }
            out.push(Output::Record(Topic::Event, t.as_us(), line));
            let (severity, text) = e.statustext();
            out.push(Output::Send(protocol::statustext(severity, &text)));
            self.report.events.push(e);
        }
    }

    /// The daemon is stopping: release the motors (saying so) and hand back
    /// the report (its link counts and commands sent are the edges' to fill).
    pub fn finish(mut self, out: &mut Vec<Output>) -> RunReport {
        let t = self.report.last_t;
        let events: Vec<Event> = self.core.release(t, "daemon shutting down").into_iter().collect();
        self.emit(events, out);
        self.report.ticks = self.core.ticks;
        self.report.stale_ticks = self.core.stale_ticks;
        self.report.window_restarts = self.core.window_restarts();
        if self.report.window_restarts > 0 {
            tracing::warn!(
                restarts = self.report.window_restarts,
                "the LSTM window started over on gaps in the telemetry (no detection until it refilled)"
            );
        }
        out.push(Output::Notify(Notice::Stopping("shutting down".into())));
        self.report
    }
}

#[cfg(test)]
mod tests {
    use mavlink::dialects::ardupilotmega as dialect;
    use propguard_core::detector::Residual;
    use propguard_core::policy::Policies;
    use propguard_core::supervisor::SupervisorParams;
    use propguard_core::Airframe;

    use super::*;
    use crate::actuator::SetActuatorControlTarget;

    fn session(now: Instant) -> Session {
        let airframe = Airframe::paper();
        let detector = Residual::new(&airframe, 0.02, 40.0, 3).unwrap();
        let core = Supervisor::new(
            airframe,
            SupervisorParams::default(),
            Box::new(detector),
            Policies::default(),
        );
        let config = LoopConfig {
            stream_hz: 100.0,
            reclaim_after: Duration::from_millis(15),
            link_timeout: Duration::from_millis(500),
            autopilot: Some(Autopilot::Px4),
            pwm_range_us: (1000.0, 2000.0),
            model_file: None,
            engagement_file: None,
            motor_curve: None,
            record_all_topics: false,
        };
        Session::new(
            core,
            Box::new(SetActuatorControlTarget),
            config,
            (1, 1),
            None,
            now,
        )
    }

    fn sent(out: &[Output]) -> Vec<u32> {
        use mavlink::Message;
        out.iter()
            .filter_map(|o| match o {
                Output::Send(m) => Some(m.message_id()),
                _ => None,
            })
            .collect()
    }

    fn attitude(ms: u32) -> MavMessage {
        MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
            time_boot_ms: ms,
            q1: 1.0,
            ..Default::default()
        })
    }

    #[test]
    fn a_new_session_says_hello_and_asks_for_its_streams_once_a_second() {
        let t0 = Instant::now();
        let mut s = session(t0);
        let mut out = Vec::new();
        s.poll(t0, &mut out);
        let ids = sent(&out);
        assert_eq!(ids[0], dialect::HEARTBEAT_DATA::ID);
        // Attitude, position, PX4's motor outputs, the target, EXTENDED_SYS_STATE.
        let requests = ids
            .iter()
            .filter(|&&id| id == dialect::COMMAND_LONG_DATA::ID)
            .count();
        assert_eq!(requests, 5, "{ids:?}");
        out.clear();
        // Half a second on: only the HEARTBEAT that reclaims a silent link.
        s.poll(t0 + Duration::from_millis(500), &mut out);
        assert_eq!(sent(&out), [dialect::HEARTBEAT_DATA::ID]);
        out.clear();
        // A second on, still no attitude: asked again.
        s.poll(t0 + Duration::from_millis(1000), &mut out);
        let again = sent(&out)
            .iter()
            .filter(|&&id| id == dialect::COMMAND_LONG_DATA::ID)
            .count();
        assert_eq!(again, 5);
    }

    #[test]
    fn samples_of_one_vehicle_time_tick_once_and_a_silent_link_is_lost() {
        let t0 = Instant::now();
        let mut s = session(t0);
        let mut out = Vec::new();
        s.on_receive(Some(attitude(10)), t0, &mut out);
        assert!(matches!(out[0], Output::Notify(Notice::Ready(_))), "{out:?}");
        assert_eq!(s.core().ticks, 0, "the tick waits for the rest of its samples");
        // The next attitude closes the previous tick.
        s.on_receive(Some(attitude(20)), t0, &mut out);
        assert_eq!(s.core().ticks, 1);
        let records = out.iter().filter(|o| matches!(o, Output::Record(..))).count();
        assert_eq!(records, 1, "one decision line per tick");
        // A receive that timed out ticks what is waiting.
        s.on_receive(None, t0, &mut out);
        assert_eq!(s.core().ticks, 2);
        out.clear();
        // Silence past link_timeout, with nothing waiting: link lost, said once.
        let later = t0 + Duration::from_millis(600);
        s.poll(later, &mut out);
        s.poll(later, &mut out);
        let lost = out
            .iter()
            .filter(|o| matches!(o, Output::Notify(Notice::Status(m)) if m.starts_with("link lost")))
            .count();
        assert_eq!(lost, 1, "{out:?}");
        let report = s.finish(&mut out);
        assert_eq!(report.ticks, 2);
        assert!(matches!(out.last(), Some(Output::Notify(Notice::Stopping(_)))));
    }
}
