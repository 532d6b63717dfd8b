//! `propguard replay LOG`: the decision core, detect-only, over a recorded
//! flight — would PropGuard have fired on it?
//!
//! The log is a MAVLink telemetry log as MAVProxy, QGroundControl and
//! pymavlink write it (`.tlog`: each packet after its receive time, 8 bytes,
//! big-endian µs since the Unix epoch), a PX4 ULog (`.ulg`, read by
//! [`crate::ulog`]; its topics become the samples the daemon would have read
//! over MAVLink, [`read_ulog_samples`]), or a daemon's own MCAP record
//! (`--record F.mcap`), whose `/propguard/telemetry` channel holds the
//! samples its core took, already decoded. A tlog's packets from the configured
//! autopilot (`link.autopilot_system_id`/`component_id`) go through the
//! daemon's own [`Session`] — the same decoding, tick grouping and decision
//! core as `propguard run` — with wall time taken from the log's stamps and
//! `supervisor.engage = never`, so every verdict is what the live daemon
//! would have said and nothing is commanded. On a log without a failure,
//! each verdict is a false alarm.
//!
//! What a log's rates allow: the residual detector and the policies need the
//! attitude, the position and the motor outputs at `link.stream_hz`
//! (100 Hz). A ground station's tlog holds what the autopilot streamed to
//! it — usually 4–10 Hz, too slow; the summary gives the rates measured and
//! says so. Record the companion's own link (or ask the autopilot for
//! 100 Hz on the ground station's link) for a log replay can judge.
//!
//! The tlog reader is written here: a tlog is a stamp and one MAVLink
//! frame, repeated; the mavlink crate parses the frame.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavlinkReader;
use propguard_core::state::Telemetry;
use propguard_core::supervisor::Event;

use crate::actuator::SetActuatorControlTarget;
use crate::config::EngageMode;
use crate::daemon::{LoopConfig, RunReport};
use crate::session::{Output, Session};
use crate::Config;

/// Why a log could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The log.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not a log this reads.
    #[error("{}: {reason}", path.display())]
    Format {
        /// The log.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The decision core could not be built.
    #[error(transparent)]
    Core(#[from] crate::RunError),
}

/// One MAVLink message of a log, with its receive time and sender.
#[derive(Debug, Clone)]
pub struct LoggedMessage {
    /// Receive time (µs since the Unix epoch).
    pub t_us: u64,
    /// MAVLink system and component id of the sender.
    pub sender: (u8, u8),
    /// The message.
    pub message: MavMessage,
}

/// The messages of a tlog; frames that do not decode are counted in the
/// second value and skipped.
pub fn read_tlog(bytes: &[u8]) -> Result<(Vec<LoggedMessage>, u64), String> {
    let mut out = Vec::new();
    let mut bad = 0u64;
    let mut at = 0usize;
    while at + 8 < bytes.len() {
        let t_us = u64::from_be_bytes(bytes[at..at + 8].try_into().unwrap_or_default());
        let frame = &bytes[at + 8..];
        let len = match frame_len(frame) {
            Some(n) if n <= frame.len() => n,
            Some(_) => break, // cut off at the end
            None => {
                return Err(format!(
                    "byte {}: not a MAVLink frame after a stamp (a .tlog is stamp, frame, stamp, frame, …)",
                    at + 8
                ))
            }
        };
        let mut reader = MavlinkReader::new(&frame[..len]);
        match reader.read_any_message::<MavMessage>() {
            Ok((header, message)) => out.push(LoggedMessage {
                t_us,
                // A 32-bit system id is no autopilot this daemon talks to: 0 (never configured).
                sender: (u8::try_from(header.system_id).unwrap_or(0), header.component_id),
                message,
            }),
            Err(_) => bad += 1,
        }
        at += 8 + len;
    }
    Ok((out, bad))
}

/// Length of the MAVLink 1 or 2 frame at the start of `frame`.
fn frame_len(frame: &[u8]) -> Option<usize> {
    match frame.first()? {
        0xFE => Some(6 + usize::from(*frame.get(1)?) + 2),
        0xFD => {
            let signed = frame.get(2)? & mavlink::consts::v2::IFLAG_SIGNED != 0;
            Some(10 + usize::from(*frame.get(1)?) + 2 + if signed { 13 } else { 0 })
        }
        _ => None,
    }
}

/// Write `messages` as a tlog (what MAVProxy writes), from `sender`.
pub fn write_tlog(messages: &[(u64, MavMessage)], sender: (u8, u8)) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, (t_us, m)) in messages.iter().enumerate() {
        let header = mavlink::MavHeader {
            system_id: u32::from(sender.0),
            component_id: sender.1,
            sequence: i as u8,
        };
        out.extend_from_slice(&t_us.to_be_bytes());
        let _ = mavlink::write_versioned_msg(&mut out, mavlink::MavlinkVersion::V2, header, m);
    }
    out
}

/// What a replay found.
#[derive(Debug)]
pub struct Replay {
    /// The daemon's report (its events are the verdicts).
    pub report: RunReport,
    /// Messages in the log, and from the autopilot.
    pub messages: (usize, usize),
    /// Frames that did not decode.
    pub bad_frames: u64,
    /// Log duration (s, receive time).
    pub duration_s: f64,
    /// Each tick's decision record line (as `--record` writes it).
    pub record: Vec<serde_json::Value>,
}

impl Replay {
    /// The verdicts: (vehicle time s, motor number, detector, latency ms).
    pub fn faults(&self) -> Vec<(f64, u8, &'static str, f64)> {
        self.report
            .events
            .iter()
            .filter_map(|e| match e {
                Event::Fault {
                    t,
                    motor,
                    detector,
                    latency_s,
                    ..
                } => Some((t.as_secs_f64(), motor.number(), *detector, latency_s * 1e3)),
                _ => None,
            })
            .collect()
    }
}

/// The telemetry samples of an MCAP record's `/propguard/telemetry`
/// channel, in order; the second value counts messages that are not samples.
pub fn read_mcap_samples(bytes: &[u8]) -> Result<(Vec<Telemetry>, u64), String> {
    let stream = mcap::MessageStream::new(bytes).map_err(|e| format!("not MCAP: {e}"))?;
    let (mut samples, mut bad) = (Vec::new(), 0u64);
    for m in stream {
        let m = m.map_err(|e| format!("a broken MCAP record: {e}"))?;
        if m.channel.topic != crate::record::Topic::Telemetry.name() {
            continue;
        }
        match serde_json::from_slice(&m.data)
            .ok()
            .and_then(|v| crate::record::telemetry_from_json(&v))
        {
            Some(s) => samples.push(s),
            None => bad += 1,
        }
    }
    Ok((samples, bad))
}

/// What a PX4 ULog gave the replay: where each stream came from and how many
/// samples of it, the PWM range read from the log's parameters.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct UlogSource {
    /// `sys_name` and `ver_hw` of the log's information.
    pub system: String,
    /// Samples taken from each topic.
    pub topics: BTreeMap<String, usize>,
    /// Body rates from `vehicle_angular_velocity`, or the attitude's own
    /// `rollspeed`… (PX4 before 1.11); `None`: the log has none.
    pub rates_from: Option<&'static str>,
    /// Motor outputs from `actuator_motors` (normalized) or `actuator_outputs` (PWM).
    pub motors_from: Option<&'static str>,
    /// The PWM range of M1..M4 (µs), from `PWM_MAIN_MINn`/`PWM_MAIN_MIN`/`PWM_MIN`
    /// (and MAX), else `[link]`'s.
    pub pwm_us: Vec<(f64, f64)>,
    /// `SDLOG_PROFILE`, if logged.
    pub sdlog_profile: Option<f64>,
    /// Whether the log was cut inside a message.
    pub truncated: bool,
}

/// The telemetry samples of a PX4 ULog, in time order (what the daemon would
/// have read over MAVLink): `vehicle_attitude` with the latest body rates,
/// `vehicle_local_position`, `actuator_motors` (else `actuator_outputs`
/// instance 0 in PWM), `vehicle_status` (armed) and `vehicle_land_detected`.
/// `pwm_fallback_us` is the PWM range when the log's parameters give none.
pub fn read_ulog_samples(
    bytes: &[u8],
    pwm_fallback_us: (f64, f64),
) -> Result<(Vec<Telemetry>, UlogSource), String> {
    use crate::autopilot::OutputUnits;
    use propguard_core::detect::VehicleTime;
    use propguard_core::motors::MOTOR_COUNT;

    let log = crate::ulog::Ulog::read(bytes).map_err(|e| e.to_string())?;
    let info = |k: &str| log.info.get(k).cloned().unwrap_or_default();
    let param = |names: &[String]| {
        names
            .iter()
            .filter_map(|n| log.parameters.get(n))
            .copied()
            .find(|v| *v > 0.0)
    };
    let pwm_us: Vec<(f64, f64)> = (1..=MOTOR_COUNT)
        .map(|i| {
            let names = |m: &str| {
                [
                    format!("PWM_MAIN_{m}{i}"),
                    format!("PWM_MAIN_{m}"),
                    format!("PWM_{m}"),
                ]
            };
            (
                param(&names("MIN")).unwrap_or(pwm_fallback_us.0),
                param(&names("MAX")).unwrap_or(pwm_fallback_us.1),
            )
        })
        .collect();
    let mut source = UlogSource {
        system: format!("{} {}", info("sys_name"), info("ver_hw"))
            .trim()
            .to_string(),
        pwm_us: pwm_us.clone(),
        sdlog_profile: log.parameters.get("SDLOG_PROFILE").copied(),
        truncated: log.truncated,
        ..UlogSource::default()
    };
    // (time µs, order within the file, sample); rates are kept apart.
    let mut timed: Vec<(u64, usize, Telemetry)> = Vec::new();
    let mut rates: Vec<(u64, [f64; 3])> = Vec::new();
    let mut count = |topic: &str, n: usize| {
        if n > 0 {
            source.topics.insert(topic.to_string(), n);
        }
    };
    let fields = |s: &crate::ulog::Subscription<'_>, r: &[u8], names: &[&str]| -> Option<Vec<f64>> {
        names.iter().map(|n| s.get(r, n)).collect()
    };
    let angular = log.topic("vehicle_angular_velocity", 0);
    if let Some(s) = angular {
        for r in &s.records {
            if let (Some(t), Some(v)) = (s.timestamp_us(r), fields(s, r, &["xyz[0]", "xyz[1]", "xyz[2]"])) {
                rates.push((t, [v[0], v[1], v[2]]));
            }
        }
        count("vehicle_angular_velocity", rates.len());
    }
    if let Some(s) = log.topic("vehicle_attitude", 0) {
        let own_rates = s.layout.has("rollspeed");
        let mut n = 0;
        for r in &s.records {
            let (Some(t), Some(q)) = (s.timestamp_us(r), fields(s, r, &["q[0]", "q[1]", "q[2]", "q[3]"]))
            else {
                continue;
            };
            let w = if rates.is_empty() && own_rates {
                fields(s, r, &["rollspeed", "pitchspeed", "yawspeed"]).map(|w| [w[0], w[1], w[2]])
            } else {
                // The latest body rates at or before the attitude.
                let i = rates.partition_point(|(tr, _)| *tr <= t);
                i.checked_sub(1).map(|i| rates[i].1)
            };
            let Some(w) = w else { continue };
            n += 1;
            timed.push((
                t,
                timed.len(),
                Telemetry::Attitude {
                    t: VehicleTime::from_us(t),
                    q_wxyz: [q[0], q[1], q[2], q[3]],
                    rate_body_rad_s: w,
                },
            ));
        }
        count("vehicle_attitude", n);
        source.rates_from = if !rates.is_empty() {
            Some("vehicle_angular_velocity")
        } else if own_rates {
            Some("vehicle_attitude")
        } else {
            None
        };
    }
    if let Some(s) = log.topic("vehicle_local_position", 0) {
        let mut n = 0;
        for r in &s.records {
            if let (Some(t), Some(v)) = (
                s.timestamp_us(r),
                fields(s, r, &["x", "y", "z", "vx", "vy", "vz"]),
            ) {
                n += 1;
                timed.push((
                    t,
                    timed.len(),
                    Telemetry::Position {
                        t: VehicleTime::from_us(t),
                        position_ned_m: [v[0], v[1], v[2]],
                        velocity_ned_m_s: [v[3], v[4], v[5]],
                    },
                ));
            }
        }
        count("vehicle_local_position", n);
    }
    let normalized = log.topic("actuator_motors", 0).filter(|s| !s.records.is_empty());
    // M1..M4: the first four of either topic's arrays.
    let (motors, names, topic) = match normalized {
        Some(s) => (
            Some(s),
            ["control[0]", "control[1]", "control[2]", "control[3]"],
            "actuator_motors",
        ),
        None => (
            log.topic("actuator_outputs", 0),
            ["output[0]", "output[1]", "output[2]", "output[3]"],
            "actuator_outputs",
        ),
    };
    if let Some(s) = motors {
        let mut n = 0;
        for r in &s.records {
            let (Some(t), Some(raw)) = (s.timestamp_us(r), fields(s, r, &names)) else {
                continue;
            };
            let read: Vec<(f64, bool)> = if normalized.is_some() {
                // NaN: the motor is disarmed (PX4's ActuatorMotors).
                raw.iter()
                    .map(|&v| {
                        if v.is_nan() {
                            (0.0, true)
                        } else {
                            OutputUnits::Normalized.read(v)
                        }
                    })
                    .collect()
            } else if raw.iter().all(|v| (0.0..=2500.0).contains(v)) {
                raw.iter()
                    .zip(&pwm_us)
                    .map(|(&v, &(min_us, max_us))| OutputUnits::Pwm { min_us, max_us }.read(v))
                    .collect()
            } else {
                continue;
            };
            n += 1;
            timed.push((
                t,
                timed.len(),
                Telemetry::MotorOutputs {
                    t: VehicleTime::from_us(t),
                    command: std::array::from_fn(|i| read[i].0),
                    stopped: std::array::from_fn(|i| read[i].1),
                },
            ));
        }
        count(topic, n);
        source.motors_from = (n > 0).then_some(topic);
    }
    for (topic, field) in [
        ("vehicle_status", "arming_state"),
        ("vehicle_land_detected", "landed"),
    ] {
        let Some(s) = log.topic(topic, 0) else { continue };
        let mut n = 0;
        for r in &s.records {
            if let (Some(t), Some(v)) = (s.timestamp_us(r), s.get(r, field)) {
                n += 1;
                // vehicle_status.arming_state: 2 is ARMED.
                let status = if field == "landed" {
                    Telemetry::Status {
                        armed: None,
                        in_air: Some(v == 0.0),
                    }
                } else {
                    Telemetry::Status {
                        armed: Some(v == 2.0),
                        in_air: None,
                    }
                };
                timed.push((t, timed.len(), status));
            }
        }
        count(topic, n);
    }
    timed.sort_by_key(|(t, order, _)| (*t, *order));
    Ok((timed.into_iter().map(|(_, _, s)| s).collect(), source))
}

/// What a replay flies through the core.
#[derive(Debug, Clone, Copy)]
pub enum Recorded<'a> {
    /// A tlog's messages (decoded by the session as the daemon decodes them).
    Tlog(&'a [LoggedMessage]),
    /// A record's samples (as the daemon's core took them).
    Samples(&'a [Telemetry]),
}

/// Replay `messages` through the decision core of `config`, detect-only.
pub fn replay(config: &Config, messages: &[LoggedMessage]) -> Result<Replay, crate::RunError> {
    replay_recorded(config, Recorded::Tlog(messages))
}

/// Replay `recorded` through the decision core of `config`, detect-only.
pub fn replay_recorded(config: &Config, recorded: Recorded<'_>) -> Result<Replay, crate::RunError> {
    let mut config = config.clone();
    config.supervisor.engage = EngageMode::Never;
    // A saved identification is read as the daemon would; a replay writes
    // nothing into the vehicle's files (no model or engagement file below).
    let core = crate::build_supervisor(&config)?;
    let l = &config.link;
    let autopilot = (l.autopilot_system_id, l.autopilot_component_id);
    let loop_config = LoopConfig {
        // No link loss in a log: a gap is a gap in the recording.
        link_timeout: Duration::from_secs(86_400),
        ..LoopConfig::new(l)
    };
    let start = tokio::time::Instant::now();
    let mut session = Session::new(
        core,
        Box::new(SetActuatorControlTarget),
        loop_config,
        autopilot,
        None,
        start,
    );
    let mut out = Vec::new();
    let mut record = Vec::new();
    let mut keep = |out: &mut Vec<Output>| {
        record.extend(out.drain(..).filter_map(|o| match o {
            Output::Record(crate::record::Topic::Tick, _, line) => Some(line),
            _ => None,
        }))
    };
    let (messages, taken, duration_s, end) = match recorded {
        Recorded::Tlog(messages) => {
            let t0 = messages.first().map_or(0, |m| m.t_us);
            let at = |t_us: u64| start + Duration::from_micros(t_us.saturating_sub(t0));
            let mut taken = 0;
            for m in messages.iter().filter(|m| m.sender == autopilot) {
                taken += 1;
                session.on_receive(Some(m.message.clone()), at(m.t_us), &mut out);
                keep(&mut out);
            }
            let end_us = messages.last().map_or(t0, |m| m.t_us);
            (messages.len(), taken, (end_us - t0) as f64 * 1e-6, at(end_us))
        }
        Recorded::Samples(samples) => {
            for s in samples {
                session.on_sample(*s, &mut out);
                keep(&mut out);
            }
            let times = || samples.iter().filter_map(Telemetry::time);
            let duration_s = match (times().min(), times().max()) {
                (Some(a), Some(b)) => b.secs_since(a),
                _ => 0.0,
            };
            (samples.len(), samples.len(), duration_s, start)
        }
    };
    // The end of the log, as a receive that found nothing: what waits is ticked.
    session.on_receive(None, end, &mut out);
    keep(&mut out);
    let report = session.finish(&mut out);
    Ok(Replay {
        report,
        messages: (messages, taken),
        bad_frames: 0,
        duration_s,
        record,
    })
}

/// `propguard replay`: read `log`, replay it, print the verdicts (one JSON
/// line each), a summary line (JSON) and one for people; write the decision
/// record to `record` if given.
pub fn main(config: &Config, log: &Path, record: Option<&Path>) -> anyhow::Result<()> {
    let io = |source| ReplayError::Io {
        path: log.to_path_buf(),
        source,
    };
    let bytes = std::fs::read(log).map_err(io)?;
    let format = |reason| ReplayError::Format {
        path: log.to_path_buf(),
        reason,
    };
    let extension = log.extension().and_then(|e| e.to_str()).unwrap_or("");
    let is_samples = matches!(extension, "mcap" | "ulg");
    let (mut messages, mut samples, mut bad, mut ulog) = (Vec::new(), Vec::new(), 0, None);
    match extension {
        "mcap" => (samples, bad) = read_mcap_samples(&bytes).map_err(format)?,
        "ulg" => {
            let l = &config.link;
            let (s, source) = read_ulog_samples(&bytes, (l.pwm_min_us, l.pwm_max_us)).map_err(format)?;
            (samples, ulog) = (s, Some(source));
        }
        _ => (messages, bad) = read_tlog(&bytes).map_err(format)?,
    }
    let recorded = if is_samples {
        Recorded::Samples(&samples)
    } else {
        Recorded::Tlog(&messages)
    };
    let mut r = replay_recorded(config, recorded)?;
    r.bad_frames = bad;
    if is_samples && samples.is_empty() {
        match &ulog {
            Some(u) => anyhow::bail!(
                "{}: no vehicle_attitude, vehicle_local_position or actuator outputs in this ULog (topics read: {:?})",
                log.display(),
                u.topics
            ),
            None => anyhow::bail!("{}: no /propguard/telemetry samples in this record", log.display()),
        }
    }
    if r.messages.1 == 0 {
        let senders: std::collections::BTreeSet<(u8, u8)> = messages.iter().map(|m| m.sender).collect();
        anyhow::bail!(
            "{}: no message from the autopilot (system {}, component {}; link.autopilot_system_id/component_id); \
             senders in the log: {senders:?}",
            log.display(),
            config.link.autopilot_system_id,
            config.link.autopilot_component_id
        );
    }
    if let Some(p) = record {
        let text: String = r.record.iter().map(|l| format!("{l}\n")).collect();
        std::fs::write(p, text).map_err(|source| ReplayError::Io {
            path: p.to_path_buf(),
            source,
        })?;
    }
    for (t_s, motor, detector, latency_ms) in r.faults() {
        println!(
            "{}",
            serde_json::json!({"verdict": format!("motor M{motor} lost"), "t_s": t_s, "motor": motor, "detector": detector, "latency_ms": latency_ms})
        );
    }
    let hz = r.report.stream_hz;
    let needed = config.link.stream_hz;
    let rates_ok = hz.iter().all(|&h| h >= 0.8 * needed);
    let summary = serde_json::json!({
        "log": log.display().to_string(), "messages": r.messages.0, "from_autopilot": r.messages.1,
        "bad_frames": r.bad_frames, "duration_s": r.duration_s, "ticks": r.report.ticks,
        "stream_hz": {"attitude": hz[0], "position": hz[1], "motor_outputs": hz[2]},
        "rates_enough": rates_ok, "verdicts": r.faults().len(), "detector": format!("{:?}", config.supervisor.detector).to_lowercase(),
        "autopilot": r.report.autopilot.map(|a| a.name()),
        "ulog": ulog,
    });
    println!("{summary}");
    let verdicts: Vec<String> = r
        .faults()
        .iter()
        .map(|f| format!("M{} at {:.2} s", f.1, f.0))
        .collect();
    println!(
        "replay of {}: {:.1} s, {} ticks, {} verdict(s){}{}",
        log.display(),
        r.duration_s,
        r.report.ticks,
        verdicts.len(),
        if verdicts.is_empty() {
            String::new()
        } else {
            format!(": {}", verdicts.join(", "))
        },
        if rates_ok {
            String::new()
        } else {
            format!(
                "; the log's streams ({:.0}/{:.0}/{:.0} Hz attitude/position/motor outputs) are below the \
                 {needed} Hz the detector needs: its verdicts here mean little",
                hz[0], hz[1], hz[2]
            )
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use mavlink::dialects::ardupilotmega as dialect;
    use mavlink::{Message, MessageData};

    use super::*;

    fn fixture(name: &str) -> Vec<u8> {
        std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/data/px4")
                .join(name),
        )
        .unwrap()
    }

    /// Two real PX4 logs (from pyulog's tests): what is read of them is
    /// what pyulog reads (its counts and values, taken with pyulog 1.3.0).
    #[test]
    fn a_real_ulog_reads_as_pyulog_reads_it() {
        let (samples, source) =
            read_ulog_samples(&fixture("sample_log_small.ulg"), (1000.0, 2000.0)).unwrap();
        let want: BTreeMap<String, usize> = [
            ("actuator_outputs", 65),
            ("vehicle_angular_velocity", 1812),
            // 1298 logged; the first comes before the first body rates.
            ("vehicle_attitude", 1297),
            ("vehicle_land_detected", 11),
            ("vehicle_local_position", 636),
            ("vehicle_status", 14),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        assert_eq!(source.topics, want);
        assert_eq!(source.system, "PX4 CUBEPILOT_CUBEORANGE");
        assert_eq!(
            source.pwm_us,
            vec![(950.0, 2000.0); 4],
            "PWM_MIN/PWM_MAX of the log"
        );
        assert_eq!(source.sdlog_profile, Some(11.0));
        let position = samples.iter().find_map(|s| match s {
            Telemetry::Position {
                t, position_ned_m, ..
            } => Some((t.as_us(), position_ned_m[2])),
            _ => None,
        });
        let (t_us, z) = position.unwrap();
        assert_eq!(t_us, 20_321_827);
        assert!((z - -1.167656).abs() < 1e-6, "{z}");
        // actuator_outputs[10]: 1596, 1491, 950, 1508 µs over 950..2000.
        let outputs: Vec<_> = samples
            .iter()
            .filter_map(|s| match s {
                Telemetry::MotorOutputs { t, command, stopped } => Some((t.as_us(), *command, *stopped)),
                _ => None,
            })
            .collect();
        assert_eq!(outputs[10].0, 21_328_963);
        for (got, pwm) in outputs[10].1.iter().zip([1596.0, 1491.0, 950.0, 1508.0]) {
            assert!((got - (pwm - 950.0) / 1050.0).abs() < 1e-12, "{:?}", outputs[10]);
        }
        assert_eq!(outputs[10].2, [false; 4]);
        let times: Vec<u64> = samples
            .iter()
            .filter_map(|s| s.time())
            .map(|t| t.as_us())
            .collect();
        assert!(times.windows(2).all(|w| w[0] <= w[1]), "samples in time order");

        // Appended data (the B message's offsets), never armed.
        let (_, source) =
            read_ulog_samples(&fixture("sample_appended_multiple.ulg"), (1000.0, 2000.0)).unwrap();
        let counts: Vec<usize> = source.topics.values().copied().collect();
        assert_eq!(counts, vec![95, 306, 1, 95, 43], "{:?}", source.topics);
        assert_eq!(source.rates_from, Some("vehicle_attitude"));
    }

    #[test]
    fn a_file_that_is_not_a_ulog_is_refused() {
        let e = read_ulog_samples(b"ULog but not really", (1000.0, 2000.0)).unwrap_err();
        assert!(e.contains("not a ULog"), "{e}");
    }

    #[test]
    fn a_tlog_reads_back_and_a_file_that_is_not_one_is_refused() {
        let att = |ms| {
            MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: ms,
                q1: 1.0,
                ..Default::default()
            })
        };
        let bytes = write_tlog(&[(1_000_000, att(10)), (1_010_000, att(20))], (1, 1));
        let (messages, bad) = read_tlog(&bytes).unwrap();
        assert_eq!((messages.len(), bad), (2, 0));
        assert_eq!((messages[1].t_us, messages[1].sender), (1_010_000, (1, 1)));
        assert_eq!(
            messages[0].message.message_id(),
            dialect::ATTITUDE_QUATERNION_DATA::ID
        );
        // Cut in the middle of the last frame: the whole ones are kept.
        let (messages, _) = read_tlog(&bytes[..bytes.len() - 3]).unwrap();
        assert_eq!(messages.len(), 1);
        let e = read_tlog(b"this is a text file, not a tlog at all").unwrap_err();
        assert!(e.contains("not a MAVLink frame"), "{e}");
    }
}
