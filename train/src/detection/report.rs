//! What a detection campaign prints and writes: the line for people, the
//! JSON of DESIGN.md's contract (stdout and `--out`) and the latency CDF.

use anyhow::Context;

use super::campaign::Scored;
use super::{DetectionArgs, DetectionResult};

/// The one-line summary of `result` for people.
pub(super) fn print_summary(name: &str, result: &DetectionResult) {
    let latency = if result.flights == 0 {
        "no failure flights".to_string()
    } else {
        format!(
            "latency median {:.1} ms, p95 {:.1} ms, max {:.1} ms over {}/{} failures",
            1e3 * result.latency_s.median,
            1e3 * result.latency_s.p95,
            1e3 * result.latency_s.max,
            result.detected,
            result.flights,
        )
    };
    println!(
        "{name} detector {} ({}): {latency}; {} misses, {} wrong motor; {} false alarms in {:.2} healthy h \
         ({:.3}/h); threshold {:.1} held {} ticks",
        result.stage,
        result.regime,
        result.misses,
        result.wrong_motor,
        result.false_alarms,
        result.healthy_hours,
        result.false_alarms_per_hour,
        result.threshold,
        result.debounce_ticks,
    );
}

/// The JSON on stdout and in `--out`, the latency CDF PNG beside it.
pub(super) fn write_result(
    args: &DetectionArgs,
    result: &DetectionResult,
    scored: &[Scored],
) -> anyhow::Result<()> {
    let json = serde_json::to_string(result)?;
    if let Some(out) = &args.out {
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(out, format!("{json}\n")).with_context(|| format!("{}", out.display()))?;
        plot(&out.with_extension("png"), scored, result.detector);
    }
    println!("{json}");
    Ok(())
}

/// Detected fraction against latency (a CDF), beside the JSON.
pub(super) fn plot(path: &std::path::Path, scored: &[Scored], detector: &str) {
    let mut l: Vec<f64> = scored
        .iter()
        .filter_map(|s| match s.failure {
            Some((m, Some((n, l)))) if m == n => Some(1e3 * l),
            _ => None,
        })
        .collect();
    let failures = scored.iter().filter(|s| s.failure.is_some()).count().max(1);
    l.sort_by(f64::total_cmp);
    let points: Vec<(f64, f64)> = l
        .iter()
        .enumerate()
        .map(|(i, &v)| (v, (i + 1) as f64 / failures as f64))
        .collect();
    let panel = crate::plot::Panel {
        title: format!("{detector} detector: failures detected within a latency"),
        x_label: "latency (ms)".into(),
        y_label: "fraction of failures".into(),
        series: vec![crate::plot::Series {
            name: "detected".into(),
            points,
        }],
    };
    match crate::plot::line_plots(path, &[panel]) {
        Ok(()) => eprintln!("plot: {}", path.display()),
        Err(e) => eprintln!("warning: no plot {}: {e}", path.display()),
    }
}
