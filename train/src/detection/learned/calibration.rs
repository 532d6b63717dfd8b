//! The debounce of a trained detector, chosen on calibration flights for
//! zero false alarms (`detector calibrate`, and the end of `detector
//! train`): each flight's trace of held log-odds, the choice over the
//! traces ([`campaign::choose`]), and the calibration report that lets the
//! tail be refitted without scoring again.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use propguard_core::detect::{Debouncer, WindowEvidence};
use propguard_core::motors::Motor;
use rayon::prelude::*;

use super::scoring::{flight_evidence, tick_s};
use crate::detection::campaign::{self, Choice, HeldTick, PostFault, Trace, MAX_TICKS};
use crate::detection::dataset::Dataset;
use crate::detection::flights::DETECT_WITHIN_S;
use crate::detection::tail;
use crate::lstm::LstmClassifier;

/// The calibration trace of one flight from its evidence.
pub fn trace(ds: &Dataset, f: usize, ev: &[Option<WindowEvidence>]) -> Trace {
    let meta = &ds.header.flights[f];
    let mut tr = Trace {
        healthy_max: [f64::NEG_INFINITY; MAX_TICKS],
        healthy_s: 0.0,
        post: meta
            .motor
            .and_then(Motor::from_number)
            .zip(meta.fault_t_s)
            .map(|(motor, fault_t_s)| PostFault {
                motor,
                fault_t_s,
                ticks: Vec::new(),
            }),
    };
    let mut last: Vec<(Option<Motor>, f64)> = Vec::with_capacity(MAX_TICKS);
    for (k, e) in ev.iter().enumerate() {
        let t_s = tick_s(k);
        let healthy = meta.fault_tick.is_none_or(|ft| k < ft);
        if healthy && meta.is_airborne(k) {
            tr.healthy_s += 0.01;
        }
        if meta.fault_t_s.is_some_and(|ft| t_s >= ft + DETECT_WITHIN_S) {
            break;
        }
        let Some(e) = e else {
            last.clear();
            continue;
        };
        if last.len() == MAX_TICKS {
            last.remove(0);
        }
        last.push((Some(e.candidate), e.score));
        let mut held = [f64::NEG_INFINITY; MAX_TICKS];
        for n in 1..=last.len() {
            held[n - 1] = Debouncer::held_score(&last[last.len() - n..]);
        }
        if healthy {
            for n in 0..MAX_TICKS {
                tr.healthy_max[n] = tr.healthy_max[n].max(held[n]);
            }
        } else if let Some(post) = &mut tr.post {
            post.ticks.push(HeldTick {
                t_s,
                candidate: Some(e.candidate),
                held,
            });
        }
    }
    tr
}

/// Calibrate the debounce of `net` on `flights` of `ds` (flights scored in
/// parallel); `tail_rate_per_h` raises the thresholds to that rate of a
/// fitted tail ([`tail::rate_arg`]). Returns the choice and each flight's trace.
pub fn calibrate(
    net: &LstmClassifier,
    ds: &Dataset,
    flights: &[usize],
    steps: usize,
    margin: f64,
    tail_rate_per_h: Option<f64>,
    quiet: bool,
) -> anyhow::Result<(Choice, Vec<Trace>)> {
    let bar = campaign::progress(flights.len(), "calibration flights", quiet);
    let traces: Vec<Trace> = flights
        .par_iter()
        .map(|&f| {
            let ev = flight_evidence(net, ds, f, steps)?;
            bar.inc(1);
            Ok(trace(ds, f, &ev))
        })
        .collect::<anyhow::Result<_>>()?;
    bar.finish_and_clear();
    Ok((
        campaign::choose(&traces, |m| (m + margin).max(0.5), tail_rate_per_h),
        traces,
    ))
}

/// Write the calibration report: the choice, and each flight's healthy maxima
/// and time (for refitting the tail offline), with the flight's index in the
/// datasets as given (in order, flights counted from 0) and its vehicle seed,
/// so that the flight behind a high maximum can be found and flown again.
pub(super) fn write_report(
    path: &Path,
    choice: &Choice,
    traces: &[Trace],
    ds: &Dataset,
    flights: &[usize],
) -> anyhow::Result<()> {
    let mut report = serde_json::to_value(choice)?;
    report["flights"] = traces
        .iter()
        .zip(flights)
        .map(|(t, &f)| {
            serde_json::json!({
                "flight": f,
                "seed": ds.header.flights[f].seed,
                "healthy_s": t.healthy_s,
                "healthy_max": t.healthy_max.iter().map(|m| m.is_finite().then_some(*m)).collect::<Vec<_>>(),
                "failure": t.post.is_some(),
            })
        })
        .collect();
    std::fs::write(path, serde_json::to_vec_pretty(&report)?).with_context(|| format!("{}", path.display()))
}

/// Arguments of `propguard-train detector calibrate`.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// The detector to recalibrate (rewritten in place unless --out).
    #[arg(long)]
    pub model: PathBuf,
    /// Calibration datasets (`detector dataset`, seeds other than the evaluation's), merged.
    #[arg(long = "dataset", required = true)]
    pub datasets: Vec<PathBuf>,
    /// Threshold = largest healthy log-odds held k ticks + this.
    #[arg(long, default_value_t = 1.0)]
    pub margin: f64,
    /// Raise each threshold to the level a tail fitted to the healthy
    /// flights' maxima exceeds this often per flight-hour (0: off).
    #[arg(long, default_value_t = tail::DEFAULT_RATE_PER_H)]
    pub tail_rate_per_h: f64,
    /// Write here instead of over --model.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the calibration JSON here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// Run `detector calibrate`: choose the debounce of a trained detector on
/// every flight of the given datasets and write it into the model's metadata.
pub fn run_calibrate(args: &CalibrateArgs, command_line: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    let tail_rate = tail::rate_arg(args.tail_rate_per_h)?;
    let file = crate::onnx::DetectorFile::read(&args.model)?;
    let ds = Dataset::load_all(&args.datasets)?;
    anyhow::ensure!(
        file.meta("stage") == Some(ds.header.stage.as_str()),
        "{}: a {:?} detector, the dataset is {}",
        args.model.display(),
        file.meta("stage"),
        ds.header.stage
    );
    let flights: Vec<usize> = (0..ds.header.flights.len()).collect();
    let (choice, traces) = calibrate(
        &file.net,
        &ds,
        &flights,
        file.steps,
        args.margin,
        tail_rate,
        args.quiet,
    )?;
    let mut meta = file.metadata.clone();
    let set = |meta: &mut Vec<(String, String)>, k: &str, v: String| match meta
        .iter_mut()
        .find(|(key, _)| key == k)
    {
        Some(e) => e.1 = v,
        None => meta.push((k.into(), v)),
    };
    set(&mut meta, "debounce_threshold", format!("{}", choice.threshold));
    set(&mut meta, "debounce_ticks", choice.ticks.to_string());
    set(&mut meta, "calibration_command", command_line.into());
    set(&mut meta, "calibration", serde_json::to_string(&choice)?);
    let out = args.out.clone().unwrap_or_else(|| args.model.clone());
    let model = crate::onnx::detector_model(&file.net, file.steps, &meta);
    std::fs::write(&out, crate::onnx::to_bytes(&model)?).with_context(|| format!("{}", out.display()))?;
    if let Some(r) = &args.report {
        write_report(r, &choice, &traces, &ds, &flights)?;
    }
    println!(
        "calibrated {} on {} flights ({:.2} healthy h, {} failures): threshold {:.2} held {} ticks, \
         calibration median {:.1} ms, {:.0} s",
        out.display(),
        flights.len(),
        choice.calibration_healthy_hours,
        choice.calibration_failures,
        choice.threshold,
        choice.ticks,
        1e3 * choice.calibration_median_s[choice.ticks as usize - 1],
        started.elapsed().as_secs_f64()
    );
    println!("{}", serde_json::to_string(&choice)?);
    Ok(())
}
