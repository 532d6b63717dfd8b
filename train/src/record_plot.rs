//! A picture of one flight from the daemon's record (`propguard run
//! --record F.mcap|F.jsonl`, or `propguard replay LOG --record F`): the
//! position the core saw, the motor commands (the autopilot's reported
//! outputs and the daemon's own), and the detector's score against its
//! threshold, with each verdict in the titles. An MCAP record has all of
//! it; a JSON-lines one only the ticks (commands and scores).

use std::path::Path;

use anyhow::Context;

use crate::plot::{line_plots, Panel, Series};

/// Points kept per series.
const MAX_POINTS: usize = 4000;

/// The messages of a record: (topic, JSON), in order.
pub fn read_record(path: &Path) -> anyhow::Result<Vec<(String, serde_json::Value)>> {
    let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    if path.extension().is_some_and(|e| e == "mcap") {
        let mut out = Vec::new();
        for m in mcap::MessageStream::new(&bytes).with_context(|| format!("{}: not MCAP", path.display()))? {
            let m = m.with_context(|| format!("{}: a broken MCAP record", path.display()))?;
            let v: serde_json::Value = serde_json::from_slice(&m.data).with_context(|| {
                format!("{}: a message on {} is not JSON", path.display(), m.channel.topic)
            })?;
            out.push((m.channel.topic.clone(), v));
        }
        return Ok(out);
    }
    let text = String::from_utf8(bytes).with_context(|| format!("{}: not text", path.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            let v: serde_json::Value = serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
            let topic = if v.get("event").is_some() {
                "/propguard/event"
            } else {
                "/propguard/tick"
            };
            Ok((topic.to_string(), v))
        })
        .collect()
}

/// Draw `record` into `out`; `threshold` is drawn on the score panel.
/// Returns the verdicts found (the events that name a lost motor).
pub fn plot_record(record: &Path, out: &Path, threshold: Option<f64>) -> anyhow::Result<Vec<String>> {
    let messages = read_record(record)?;
    anyhow::ensure!(!messages.is_empty(), "{}: no messages", record.display());
    let on = |topic: &'static str| messages.iter().filter(move |(t, _)| t == topic).map(|(_, v)| v);
    let thin = |points: Vec<(f64, f64)>| -> Vec<(f64, f64)> {
        let step = points.len().div_ceil(MAX_POINTS).max(1);
        points.into_iter().step_by(step).collect()
    };
    let series = |name: &str, points: Vec<(f64, f64)>| Series {
        name: name.to_string(),
        points: thin(points),
    };
    let num = |v: &serde_json::Value, key: &str, i: Option<usize>| -> Option<f64> {
        match i {
            Some(i) => v.get(key)?.get(i)?.as_f64(),
            None => v.get(key)?.as_f64(),
        }
    };
    let of_kind = |kind: &'static str| on("/propguard/telemetry").filter(move |v| v["kind"] == kind);
    let verdicts: Vec<String> = on("/propguard/event")
        .filter_map(|v| {
            let f = v.get("fault")?;
            Some(format!(
                "M{} lost at {:.2} s",
                f["motor"].as_u64()?,
                f["t_s"].as_f64()?
            ))
        })
        .collect();
    let headline = if verdicts.is_empty() {
        "no verdict".to_string()
    } else {
        verdicts.join(", ")
    };
    let ticks: Vec<&serde_json::Value> = on("/propguard/tick").collect();
    let mut panels = Vec::new();
    let position: Vec<&serde_json::Value> = of_kind("position").collect();
    if !position.is_empty() {
        let axis = |i: usize, sign: f64| -> Vec<(f64, f64)> {
            position
                .iter()
                .filter_map(|v| Some((num(v, "t_s", None)?, sign * num(v, "position_ned_m", Some(i))?)))
                .collect()
        };
        panels.push(Panel {
            title: format!("Position (NED) as the core saw it — {headline}"),
            x_label: "vehicle time (s)".into(),
            y_label: "m".into(),
            series: vec![
                series("north x", axis(0, 1.0)),
                series("east y", axis(1, 1.0)),
                series("altitude −z", axis(2, -1.0)),
            ],
        });
    }
    let outputs: Vec<&serde_json::Value> = of_kind("motor_outputs").collect();
    let mut commands: Vec<Series> = (0..4)
        .map(|i| {
            let points = ticks
                .iter()
                .filter_map(|v| Some((num(v, "t_s", None)?, num(v, "cmd", Some(i))?)))
                .collect();
            series(&format!("PropGuard M{}", i + 1), points)
        })
        .collect();
    commands.extend((0..4).map(|i| {
        let points = outputs
            .iter()
            .filter_map(|v| Some((num(v, "t_s", None)?, num(v, "command", Some(i))?)))
            .collect();
        series(&format!("autopilot's M{}", i + 1), points)
    }));
    commands.retain(|s| !s.points.is_empty());
    if !commands.is_empty() {
        panels.push(Panel {
            title: "Motor commands (normalized thrust)".into(),
            x_label: "vehicle time (s)".into(),
            y_label: "0..1".into(),
            series: commands,
        });
    }
    // One panel per detector the record scores (`detectors`: the fused
    // detector's residual and LSTM each), against its own threshold; a
    // record without them: the tick's score against `threshold`.
    let mut names: Vec<String> = Vec::new();
    for v in &ticks {
        for name in v
            .get("detectors")
            .and_then(|d| d.as_object())
            .into_iter()
            .flat_map(|d| d.keys())
        {
            if !names.contains(name) {
                names.push(name.clone());
            }
        }
    }
    let panel_of = |name: &str, scores: Vec<(f64, f64)>, threshold: Option<f64>| -> Option<Panel> {
        let (t0, t1) = (scores.first()?.0, scores.last()?.0);
        let mut s = vec![series(&format!("{name} score"), scores)];
        if let Some(th) = threshold {
            s.push(series("threshold", vec![(t0, th), (t1, th)]));
        }
        Some(Panel {
            title: format!("Detector score: {name} — {headline}"),
            x_label: "vehicle time (s)".into(),
            y_label: "score".into(),
            series: s,
        })
    };
    if names.is_empty() {
        let score: Vec<(f64, f64)> = ticks
            .iter()
            .filter_map(|v| Some((num(v, "t_s", None)?, num(v, "score", None)?)))
            .collect();
        panels.extend(panel_of("detector", score, threshold));
    }
    for name in &names {
        let of = |v: &&serde_json::Value| v.get("detectors")?.get(name.as_str()).cloned();
        let scores: Vec<(f64, f64)> = ticks
            .iter()
            .filter_map(|v| Some((num(v, "t_s", None)?, of(v)?.get("score")?.as_f64()?)))
            .collect();
        // The threshold recorded last (it changes with the stage), unless given.
        let recorded = ticks.iter().rev().find_map(|v| of(v)?.get("threshold")?.as_f64());
        let th = if names.len() == 1 {
            threshold.or(recorded)
        } else {
            recorded
        };
        panels.extend(panel_of(name, scores, th));
    }
    anyhow::ensure!(
        !panels.is_empty(),
        "{}: nothing to draw (no ticks or telemetry)",
        record.display()
    );
    line_plots(out, &panels)?;
    Ok(verdicts)
}
