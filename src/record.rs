//! The flight record (`log.record`, `--record FILE`): what the daemon
//! decided, for people and tools after the flight.
//!
//! The file's extension picks the format:
//! - `.mcap`: MCAP (the `mcap` crate; uncompressed chunks, so no C library
//!   is built), one channel per [`Topic`], JSON messages with a JSON Schema
//!   each, stamped with vehicle time, so Foxglove opens it as it is: every
//!   telemetry sample the core used, each tick's decision (mode, motor
//!   command, the detector's candidate, score and probability, and each
//!   detector's score and threshold by name: `fused` also the residual's
//!   and the LSTM's), every
//!   event (verdicts, engagements, releases, resumes), every motor command
//!   sent;
//! - anything else: JSON lines, one per tick and one per event (as before
//!   MCAP: `{"t_s", "mode", "cmd", "candidate", "score", "p"}` and
//!   `{"event"}`).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use propguard_core::detect::VehicleTime;
use propguard_core::state::Telemetry;

/// A channel of the record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// One decision per tick.
    Tick,
    /// A fault, engagement, release, resume or stale state.
    Event,
    /// A telemetry sample as the core took it.
    Telemetry,
    /// A motor command sent to the autopilot.
    MotorCommand,
}

impl Topic {
    /// Every topic, in channel order.
    pub const ALL: [Topic; 4] = [Topic::Tick, Topic::Event, Topic::Telemetry, Topic::MotorCommand];

    /// The MCAP topic.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Tick => "/propguard/tick",
            Topic::Event => "/propguard/event",
            Topic::Telemetry => "/propguard/telemetry",
            Topic::MotorCommand => "/propguard/motor_command",
        }
    }

    /// Its JSON Schema.
    fn schema(self) -> &'static str {
        match self {
            Topic::Tick => {
                r#"{"type":"object","title":"propguard.Tick","properties":{
                "t_s":{"type":"number","description":"vehicle time (s)"},
                "mode":{"type":"string"},
                "cmd":{"type":["array","null"],"items":{"type":"number"},"description":"M1..M4 normalized thrust, null: the autopilot flies"},
                "candidate":{"type":["string","null"]},
                "score":{"type":["number","null"],"description":"the detector's score"},
                "p":{"type":["number","null"],"description":"the detector's probability"},
                "detectors":{"type":"object","description":"each detector's evaluation this tick, by name (fused: also residual and lstm)",
                "additionalProperties":{"type":"object","properties":{"candidate":{"type":"string"},"score":{"type":"number"},
                "threshold":{"type":["number","null"]},"evaluated":{"type":"boolean"}}}}}}"#
            }
            Topic::Event => {
                r#"{"type":"object","title":"propguard.Event","properties":{
                "vehicle_t_s":{"type":"number"},"event":{"type":"string"},
                "fault":{"type":"object","description":"a verdict: the motor named lost","properties":{
                "t_s":{"type":"number"},"motor":{"type":"integer"},"detector":{"type":"string"}}}}}"#
            }
            Topic::Telemetry => {
                r#"{"type":"object","title":"propguard.Telemetry","properties":{
                "t_s":{"type":"number"},
                "kind":{"type":"string","enum":["attitude","position","motor_outputs","position_target","status"]},
                "q_wxyz":{"type":"array","items":{"type":"number"}},
                "rate_body_rad_s":{"type":"array","items":{"type":"number"}},
                "position_ned_m":{"type":"array","items":{"type":"number"}},
                "velocity_ned_m_s":{"type":"array","items":{"type":"number"}},
                "command":{"type":"array","items":{"type":"number"}},
                "stopped":{"type":"array","items":{"type":"boolean"}},
                "armed":{"type":["boolean","null"]},"in_air":{"type":["boolean","null"]}}}"#
            }
            Topic::MotorCommand => {
                r#"{"type":"object","title":"propguard.MotorCommand","properties":{
                "t_s":{"type":"number"},"cmd":{"type":"array","items":{"type":"number"}},
                "backend":{"type":"string"}}}"#
            }
        }
    }
}

/// An open record.
pub enum Recorder {
    /// JSON lines of ticks and events.
    JsonLines(BufWriter<File>),
    /// MCAP, every topic.
    Mcap {
        /// The writer.
        writer: Box<mcap::Writer<BufWriter<File>>>,
        /// Channel id per topic (in [`Topic::ALL`] order).
        channels: [u16; 4],
        /// Messages written.
        sequence: u32,
    },
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Recorder::JsonLines(_) => "Recorder::JsonLines",
            Recorder::Mcap { .. } => "Recorder::Mcap",
        })
    }
}

impl Recorder {
    /// Create `path` (MCAP if it ends in `.mcap`).
    pub fn create(path: &Path) -> std::io::Result<Recorder> {
        let file = BufWriter::new(File::create(path)?);
        if path.extension().is_none_or(|e| e != "mcap") {
            return Ok(Recorder::JsonLines(file));
        }
        let io = |e: mcap::McapError| std::io::Error::other(e.to_string());
        let mut writer = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library(concat!("propguard ", env!("CARGO_PKG_VERSION")))
            .create(file)
            .map_err(io)?;
        let mut channels = [0u16; 4];
        for (i, topic) in Topic::ALL.iter().enumerate() {
            let schema = writer
                .add_schema(
                    topic.name().trim_start_matches('/'),
                    "jsonschema",
                    topic.schema().as_bytes(),
                )
                .map_err(io)?;
            channels[i] = writer
                .add_channel(schema, topic.name(), "json", &BTreeMap::new())
                .map_err(io)?;
        }
        Ok(Recorder::Mcap {
            writer: Box::new(writer),
            channels,
            sequence: 0,
        })
    }

    /// Whether telemetry samples and motor commands are kept (MCAP only).
    pub fn wants_all_topics(&self) -> bool {
        matches!(self, Recorder::Mcap { .. })
    }

    /// Write `value` on `topic` at vehicle time `t_us`.
    pub fn write(&mut self, topic: Topic, t_us: u64, value: &serde_json::Value) -> std::io::Result<()> {
        match self {
            Recorder::JsonLines(w) => match topic {
                Topic::Tick | Topic::Event => writeln!(w, "{value}"),
                Topic::Telemetry | Topic::MotorCommand => Ok(()),
            },
            Recorder::Mcap {
                writer,
                channels,
                sequence,
            } => {
                let i = Topic::ALL.iter().position(|t| *t == topic).unwrap_or(0);
                *sequence += 1;
                let header = mcap::records::MessageHeader {
                    channel_id: channels[i],
                    sequence: *sequence,
                    log_time: t_us * 1000,
                    publish_time: t_us * 1000,
                };
                writer
                    .write_to_known_channel(&header, value.to_string().as_bytes())
                    .map_err(|e| std::io::Error::other(e.to_string()))
            }
        }
    }

    /// Flush (JSON lines) or write the summary and index (MCAP).
    pub fn finish(&mut self) -> std::io::Result<()> {
        match self {
            Recorder::JsonLines(w) => w.flush(),
            Recorder::Mcap { writer, .. } => writer
                .finish()
                .map(|_| ())
                .map_err(|e| std::io::Error::other(e.to_string())),
        }
    }
}

/// A telemetry sample as the record's `/propguard/telemetry` message.
pub fn telemetry_json(sample: &Telemetry, t: VehicleTime) -> serde_json::Value {
    use Telemetry as T;
    let t_s = t.as_secs_f64();
    match sample {
        T::Attitude {
            q_wxyz,
            rate_body_rad_s,
            ..
        } => {
            serde_json::json!({"t_s": t_s, "kind": "attitude", "q_wxyz": q_wxyz, "rate_body_rad_s": rate_body_rad_s})
        }
        T::Position {
            position_ned_m,
            velocity_ned_m_s,
            ..
        } => serde_json::json!({"t_s": t_s, "kind": "position", "position_ned_m": position_ned_m,
            "velocity_ned_m_s": velocity_ned_m_s}),
        T::MotorOutputs { command, stopped, .. } => {
            serde_json::json!({"t_s": t_s, "kind": "motor_outputs", "command": command, "stopped": stopped})
        }
        T::PositionTarget { position_ned_m } => {
            serde_json::json!({"t_s": t_s, "kind": "position_target", "position_ned_m": position_ned_m})
        }
        T::Status { armed, in_air } => {
            serde_json::json!({"t_s": t_s, "kind": "status", "armed": armed, "in_air": in_air})
        }
    }
}

/// A `/propguard/telemetry` message as the sample it records ([`telemetry_json`] read back).
pub fn telemetry_from_json(v: &serde_json::Value) -> Option<Telemetry> {
    let t = VehicleTime::from_secs_f64(v["t_s"].as_f64()?);
    let arr = |key: &str| -> Option<Vec<f64>> { v[key].as_array()?.iter().map(|x| x.as_f64()).collect() };
    let fixed = |key: &str| -> Option<[f64; 3]> { arr(key)?.try_into().ok() };
    Some(match v["kind"].as_str()? {
        "attitude" => Telemetry::Attitude {
            t,
            q_wxyz: arr("q_wxyz")?.try_into().ok()?,
            rate_body_rad_s: fixed("rate_body_rad_s")?,
        },
        "position" => Telemetry::Position {
            t,
            position_ned_m: fixed("position_ned_m")?,
            velocity_ned_m_s: fixed("velocity_ned_m_s")?,
        },
        "motor_outputs" => Telemetry::MotorOutputs {
            t,
            command: arr("command")?.try_into().ok()?,
            stopped: v["stopped"]
                .as_array()?
                .iter()
                .map(|x| x.as_bool())
                .collect::<Option<Vec<bool>>>()?
                .try_into()
                .ok()?,
        },
        "position_target" => Telemetry::PositionTarget {
            position_ned_m: fixed("position_ned_m")?,
        },
        "status" => Telemetry::Status {
            armed: v["armed"].as_bool(),
            in_air: v["in_air"].as_bool(),
        },
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_of_telemetry_sample_reads_back_as_it_was_written() {
        let t = VehicleTime::from_ms(12_340);
        for sample in [
            Telemetry::Attitude {
                t,
                q_wxyz: [1.0, 0.0, 0.0, 0.0],
                rate_body_rad_s: [0.1, -0.2, 9.5],
            },
            Telemetry::Position {
                t,
                position_ned_m: [1.0, 2.0, -5.0],
                velocity_ned_m_s: [0.1, 0.0, -0.2],
            },
            Telemetry::MotorOutputs {
                t,
                command: [0.5, 0.0, 0.25, 1.0],
                stopped: [false, true, false, false],
            },
            Telemetry::PositionTarget {
                position_ned_m: [0.0, 0.0, -5.0],
            },
            Telemetry::Status {
                armed: Some(true),
                in_air: None,
            },
        ] {
            assert_eq!(telemetry_from_json(&telemetry_json(&sample, t)), Some(sample));
        }
    }

    #[test]
    fn an_mcap_record_holds_every_topic_with_its_schema_and_json_lines_only_ticks_and_events() {
        let dir = std::env::temp_dir().join(format!("propguard-record-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (mcap_path, jsonl) = (dir.join("r.mcap"), dir.join("r.jsonl"));
        for path in [&mcap_path, &jsonl] {
            let mut r = Recorder::create(path).unwrap();
            for (i, topic) in Topic::ALL.iter().enumerate() {
                r.write(
                    *topic,
                    10_000 * (i as u64 + 1),
                    &serde_json::json!({"t_s": 0.01 * (i as f64 + 1.0)}),
                )
                .unwrap();
            }
            r.finish().unwrap();
        }
        let bytes = std::fs::read(&mcap_path).unwrap();
        let messages: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(Result::unwrap)
            .collect();
        let topics: Vec<&str> = messages.iter().map(|m| m.channel.topic.as_str()).collect();
        assert_eq!(topics, Topic::ALL.map(Topic::name));
        for m in &messages {
            assert_eq!(m.channel.message_encoding, "json");
            let schema = m.channel.schema.as_ref().expect("a schema");
            assert_eq!(schema.encoding, "jsonschema");
            serde_json::from_slice::<serde_json::Value>(&schema.data).expect("the schema is JSON");
        }
        assert_eq!(messages[1].log_time, 20_000_000, "vehicle time in ns");
        let lines = std::fs::read_to_string(&jsonl).unwrap();
        assert_eq!(lines.lines().count(), 2, "{lines}");
        let _ = std::fs::remove_dir_all(dir);
    }
}
