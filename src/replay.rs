//! `propguard replay LOG`: the decision core, detect-only, over a recorded
//! flight — would PropGuard have fired on it?
//!
//! The log is a MAVLink telemetry log as MAVProxy, QGroundControl and
//! pymavlink write it (`.tlog`: each packet after its receive time, 8 bytes,
//! big-endian µs since the Unix epoch), or a daemon's own MCAP record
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
    let is_mcap = log.extension().is_some_and(|e| e == "mcap");
    let (messages, samples, bad) = if is_mcap {
        let (samples, bad) = read_mcap_samples(&bytes).map_err(format)?;
        (Vec::new(), samples, bad)
    } else {
        let (messages, bad) = read_tlog(&bytes).map_err(format)?;
        (messages, Vec::new(), bad)
    };
    let recorded = if is_mcap {
        Recorded::Samples(&samples)
    } else {
        Recorded::Tlog(&messages)
    };
    let mut r = replay_recorded(config, recorded)?;
    r.bad_frames = bad;
    if is_mcap && samples.is_empty() {
        anyhow::bail!(
            "{}: no /propguard/telemetry samples in this record",
            log.display()
        );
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
