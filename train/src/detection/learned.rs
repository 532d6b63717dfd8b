//! The LSTM detectors: dataset, training, debounce calibration and scoring
//! (issue 5).
//!
//! - `detector dataset`: flights ([`Scenario::fly`]) recorded as feature rows
//!   (always `v1+motor_commands`; a `v1` model reads the first 18 columns).
//! - `detector train`: the paper's classifiers (4→3: LSTM 96 → LSTM 64 →
//!   linear 5 over 100 ticks; 3→2: LSTM 96 → LSTM 32 → linear 2 over 200),
//!   trained with Adam on windows drawn around and after the faults plus
//!   healthy windows ([`dataset::sample_windows`]); flights are split into
//!   training and validation by index (every `k`-th flight validates).
//!   `--init MODEL --hard-negatives N` fine-tunes a trained model with the N
//!   healthy training windows it scores most like a fault added
//!   ([`mine_hard_negatives`]): random healthy windows seldom land on the
//!   rare stretches of healthy flight that false-alarm. After
//!   training, the debounce is chosen on the validation flights for zero
//!   false alarms: every validation tick is evaluated (a full window each
//!   tick, as in flight), the largest healthy log-odds held `k` ticks plus
//!   `--margin` is the threshold for `k`, and `k` is the one whose threshold
//!   holds out of sample (each half of the flights' threshold replayed on
//!   the other half), then with the fewest misses and wrong motors, then the
//!   lowest median + p95 latency ([`super::campaign::choose`]). Because the
//!   healthy log-odds have a heavy tail, each threshold is first raised to
//!   the level that a tail fitted to the flights' maxima
//!   ([`super::tail::Tail`]) puts at one exceedance per 100 flight-hours
//!   (`--tail-rate-per-h`, 0 for the in-sample maximum alone). Threshold and
//!   ticks go into the model's metadata; the daemon and `eval detection
//!   --detector lstm` use them. The calibration report (`--report`, and
//!   `calibration.json` of a training run) lists every flight's healthy
//!   maxima and time, so the tail can be refitted without scoring again.
//! - Scoring replays the same [`Debouncer`] over the per-tick evidence, so it
//!   equals the online [`propguard_core::detect::WindowDetector`] (a test
//!   checks both on one flight). A false alarm is counted once per episode:
//!   after one the detector is reset and stays mute until its score drops
//!   below the threshold (a real flight would have been taken over at its
//!   first tick).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use propguard_core::detect::window::evidence;
use propguard_core::detect::{DebounceConfig, Debouncer, FeatureLayout, Stage, VehicleTime, WindowEvidence};
use propguard_core::motors::Motor;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::campaign::{self, Choice, HeldTick, PostFault, Scored, Trace, MAX_TICKS};
use super::dataset::{self, Dataset, Sampling, WindowRef};
use super::flights::DETECT_WITHIN_S;
use super::tail;
use crate::lstm::{minibatch_gradient, LstmClassifier, LstmShape, Workspace};
use crate::nn::{clip_grad_norm, Adam};

/// Ticks after a fault scored for window accuracy.
const ACCURACY_AFTER_TICKS: usize = 50;

/// Arguments of `propguard-train detector train`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Dataset files (`detector dataset`), merged; same stage.
    #[arg(long = "dataset", required = true)]
    pub datasets: Vec<PathBuf>,
    /// Feature layout the model reads: v1 (the paper's 18) or v1+motor_commands (22).
    #[arg(long, default_value = "v1+motor_commands")]
    pub layout: String,
    /// Window length (ticks; default 100 for 4to3, 200 for 3to2).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Hidden sizes (default 96,64 for 4to3 and 96,32 for 3to2).
    #[arg(long, value_delimiter = ',')]
    pub hidden: Option<Vec<usize>>,
    /// Epochs over the sampled windows.
    #[arg(long, default_value_t = 8)]
    pub epochs: usize,
    /// Minibatch (windows).
    #[arg(long, default_value_t = 128)]
    pub batch: usize,
    /// Adam step size (cosine-decayed to 5 % over the run).
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f32,
    /// Gradient-norm clip.
    #[arg(long, default_value_t = 1.0)]
    pub clip: f32,
    /// Seed of initialization and sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Every k-th flight is a validation flight.
    #[arg(long, default_value_t = 5)]
    pub validate_every: usize,
    /// Windows ending in the first N ticks after a fault.
    #[arg(long, default_value_t = 60)]
    pub post_fault_ticks: usize,
    /// Healthy windows ending in the N ticks before a fault.
    #[arg(long, default_value_t = 20)]
    pub pre_fault_ticks: usize,
    /// Random healthy windows per failure flight.
    #[arg(long, default_value_t = 20)]
    pub healthy_per_failure_flight: usize,
    /// Random windows per healthy flight.
    #[arg(long, default_value_t = 150)]
    pub healthy_per_healthy_flight: usize,
    /// Threshold = largest healthy validation log-odds + this.
    #[arg(long, default_value_t = 1.0)]
    pub margin: f64,
    /// Raise each threshold to the level a tail fitted to the healthy
    /// flights' maxima exceeds this often per flight-hour (0: off).
    #[arg(long, default_value_t = tail::DEFAULT_RATE_PER_H)]
    pub tail_rate_per_h: f64,
    /// The ONNX model to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Checkpoints, learning curve (CSV, JSON, PNG) and calibration go here.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Continue from the checkpoint in --run-dir.
    #[arg(long)]
    pub resume: bool,
    /// Start from this detector model's weights and normalization (fine-tuning;
    /// same stage, layout, window and hidden sizes) instead of a random network.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Add the N healthy training windows that the --init model scores most
    /// like a fault (hard negatives, [`mine_hard_negatives`]) to the training windows.
    #[arg(long, default_value_t = 0)]
    pub hard_negatives: usize,
    /// Mining scores every k-th healthy tick.
    #[arg(long, default_value_t = 8)]
    pub mine_stride: usize,
    /// Skip the debounce calibration (smoke runs): threshold 0.5, 2 ticks.
    #[arg(long)]
    pub no_calibration: bool,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// One epoch of the learning curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f64,
    /// Training window accuracy.
    pub train_accuracy: f64,
    /// Validation loss.
    pub validation_loss: f64,
    /// Validation window accuracy.
    pub validation_accuracy: f64,
    /// Windows per second (forward + backward + Adam).
    pub windows_per_s: f64,
    /// Wall time so far (s).
    pub wall_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Checkpoint {
    net: LstmClassifier,
    adam: Adam,
    epoch: usize,
    curve: Vec<CurvePoint>,
}

/// Default window and hidden sizes of a stage (the paper's).
pub fn defaults(stage: Stage) -> (usize, Vec<usize>) {
    match stage {
        Stage::FourToThree => (100, vec![96, 64]),
        Stage::ThreeToTwo { .. } => (200, vec![96, 32]),
    }
}

fn stage_of(ds: &Dataset, f: usize) -> anyhow::Result<Stage> {
    Ok(match ds.stage()? {
        super::flights::StageKind::FourToThree => Stage::FourToThree,
        super::flights::StageKind::ThreeToTwo => Stage::ThreeToTwo {
            first_failed: ds.header.flights[f]
                .first_failed
                .and_then(Motor::from_number)
                .context("3to2 flight without a first failed motor")?,
        },
    })
}

/// Per-feature mean and std over (a sample of) the ticks of `flights`.
fn normalization(ds: &Dataset, flights: &[usize], width: usize) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0.0f64; width];
    let mut sq = vec![0.0f64; width];
    let mut n = 0.0;
    for &f in flights {
        for row in ds.features[f].chunks_exact(ds.header.width).step_by(7) {
            for i in 0..width {
                let v = f64::from(row[i]);
                sum[i] += v;
                sq[i] += v * v;
            }
            n += 1.0;
        }
    }
    let n = f64::max(n, 1.0);
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let std: Vec<f32> = sum
        .iter()
        .zip(&sq)
        .map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0).sqrt().max(1e-3)) as f32)
        .collect();
    (mean, std)
}

/// Loss and accuracy of `net` over `windows` (no update).
fn validate(
    net: &LstmClassifier,
    ds: &Dataset,
    windows: &[WindowRef],
    steps: usize,
    batch: usize,
) -> (f64, f64) {
    let mut x = Vec::new();
    let (mut loss, mut right) = (0.0f64, 0usize);
    for chunk in windows.chunks(batch.max(1) * 4) {
        dataset::batch(ds, chunk, steps, net.shape.inputs, &mut x);
        let p = net.predict(&x, chunk.len(), steps);
        for (row, r) in p.chunks_exact(net.shape.classes).zip(chunk) {
            loss -= f64::from(row[r.label as usize].max(1e-30)).ln();
            right += usize::from(crate::lstm::argmax(row) == r.label as usize);
        }
    }
    let n = windows.len().max(1) as f64;
    (loss / n, right as f64 / n)
}

/// Hard negatives: the `n` healthy windows of `flights` that `net` scores
/// most like a fault (highest log-odds of the leading fault class), found
/// on every `stride`-th airborne healthy tick, at most one per window
/// length of a flight so that one long excursion does not fill the list.
/// Returned best first with their scores. The random healthy windows of
/// [`dataset::sample_windows`] rarely land on the rare stretches of healthy
/// flight that look like a loss, and those are what false-alarms.
pub fn mine_hard_negatives(
    net: &LstmClassifier,
    ds: &Dataset,
    flights: &[usize],
    steps: usize,
    n: usize,
    stride: usize,
    quiet: bool,
) -> anyhow::Result<Vec<(WindowRef, f64)>> {
    let bar = campaign::progress(flights.len(), "mining flights", quiet);
    let per_flight: Vec<Vec<(WindowRef, f64)>> = flights
        .par_iter()
        .map(|&f| {
            let meta = &ds.header.flights[f];
            let healthy_end = meta.fault_tick.unwrap_or(meta.ticks);
            let ends: Vec<usize> = (steps.saturating_sub(1)..healthy_end)
                .step_by(stride.max(1))
                .filter(|&e| meta.is_airborne(e))
                .collect();
            let mut scored: Vec<(usize, f64)> = evidence_at(net, ds, f, steps, &ends)?
                .into_iter()
                .map(|(e, ev)| (e, ev.score))
                .collect();
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            let mut kept: Vec<(WindowRef, f64)> = Vec::new();
            for (e, score) in scored {
                if kept.len() == n {
                    break;
                }
                if kept.iter().all(|(w, _)| (w.end as usize).abs_diff(e) >= steps) {
                    kept.push((
                        WindowRef {
                            flight: f as u32,
                            end: e as u32,
                            label: ds.label(f, e),
                        },
                        score,
                    ));
                }
            }
            bar.inc(1);
            Ok(kept)
        })
        .collect::<anyhow::Result<_>>()?;
    bar.finish_and_clear();
    let mut all: Vec<(WindowRef, f64)> = per_flight.into_iter().flatten().collect();
    all.sort_by(|a, b| b.1.total_cmp(&a.1));
    all.truncate(n);
    Ok(all)
}

/// Per-tick evidence of flight `f` (`None` where the detector does not evaluate:
/// window not full, or on the ground).
pub fn flight_evidence(
    net: &LstmClassifier,
    ds: &Dataset,
    f: usize,
    steps: usize,
) -> anyhow::Result<Vec<Option<WindowEvidence>>> {
    let meta = &ds.header.flights[f];
    let ends: Vec<usize> = (0..meta.ticks)
        .filter(|&e| e + 1 >= steps && meta.is_airborne(e))
        .collect();
    let mut out = vec![None; meta.ticks];
    for (e, ev) in evidence_at(net, ds, f, steps, &ends)? {
        out[e] = Some(ev);
    }
    Ok(out)
}

/// The evidence of the windows of flight `f` ending at `ends` (batched),
/// for the ends where the model gives one.
fn evidence_at(
    net: &LstmClassifier,
    ds: &Dataset,
    f: usize,
    steps: usize,
    ends: &[usize],
) -> anyhow::Result<Vec<(usize, WindowEvidence)>> {
    let stage = stage_of(ds, f)?;
    let mut out = Vec::with_capacity(ends.len());
    let mut x = Vec::new();
    for chunk in ends.chunks(512) {
        dataset::flight_windows(ds, f, chunk, steps, net.shape.inputs, &mut x);
        let logits = net.logits_batch(&x, chunk.len(), steps);
        for (&e, row) in chunk.iter().zip(logits.chunks_exact(net.shape.classes)) {
            out.extend(evidence(stage, row).map(|ev| (e, ev)));
        }
    }
    Ok(out)
}

fn tick_s(k: usize) -> f64 {
    k as f64 * 0.01
}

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

/// Score flight `f` from its evidence with `debounce` — the online rule replayed.
pub fn score(
    ds: &Dataset,
    f: usize,
    ev: &[Option<WindowEvidence>],
    debounce: DebounceConfig,
) -> anyhow::Result<Scored> {
    let meta = &ds.header.flights[f];
    let stage = stage_of(ds, f)?;
    let motor = meta.motor.and_then(Motor::from_number);
    let mut s = Scored {
        failure: motor.map(|m| (m, None)),
        command_at_fault: meta.command_at_fault.unwrap_or(f64::NAN),
        alarms: Vec::new(),
        healthy_s: 0.0,
        ticks: (0, 0),
        alignment: Default::default(),
    };
    let mut deb = Debouncer::new(debounce);
    // After a false alarm the detector is reset and stays mute until its
    // score drops below the threshold: one alarm per episode.
    let mut muted = false;
    for (k, e) in ev.iter().enumerate() {
        let t_s = tick_s(k);
        let faulty = meta.fault_tick.is_some_and(|ft| k >= ft);
        if !faulty && meta.is_airborne(k) {
            s.healthy_s += 0.01;
        }
        if muted {
            muted = e.is_some_and(|e| e.score >= debounce.threshold);
            deb.reset();
            if muted {
                continue;
            }
        }
        let confirmed = match e {
            Some(e) => deb.push(Some(e.candidate), e.score, VehicleTime::from_secs_f64(t_s)),
            None => {
                deb.clear_run();
                deb.confirmed()
            }
        };
        let in_window = meta.fault_tick.is_none_or(|ft| k < ft + ACCURACY_AFTER_TICKS);
        if meta.is_airborne(k) && in_window {
            let truth = match motor {
                Some(m) if faulty => Some(m),
                _ => None,
            };
            s.ticks.0 += 1;
            s.ticks.1 += usize::from(confirmed.map(|c| c.0) == truth);
        }
        if let Some((m, at)) = confirmed {
            if let (true, Some(ft)) = (faulty, meta.fault_t_s) {
                if let Some((_, found @ None)) = &mut s.failure {
                    *found = Some((m, at.as_secs_f64() - ft));
                }
                if k >= meta.fault_tick.unwrap_or(0) + ACCURACY_AFTER_TICKS {
                    break;
                }
                continue;
            }
            s.alarms.push(super::campaign::AlarmAt {
                t_s,
                motor: m.number(),
                score: e.map(|e| e.score),
            });
            deb.reset();
            muted = true;
        }
        if meta.fault_t_s.is_some_and(|ft| t_s >= ft + DETECT_WITHIN_S) {
            break;
        }
    }
    let _ = stage;
    Ok(s)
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
fn write_report(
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

/// Run `detector train`.
pub fn run_train(args: &TrainArgs, command_line: &str, commit: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    let tail_rate = tail::rate_arg(args.tail_rate_per_h)?;
    let ds = Dataset::load_all(&args.datasets)?;
    let layout = FeatureLayout::from_id(&args.layout)
        .with_context(|| format!("--layout {:?}: expected v1 or v1+motor_commands", args.layout))?;
    anyhow::ensure!(
        layout.width() <= ds.header.width,
        "--layout {} needs {} features; the dataset has {}",
        layout.id(),
        layout.width(),
        ds.header.width
    );
    let stage_kind = ds.stage()?;
    let stage0 = match stage_kind {
        super::flights::StageKind::FourToThree => Stage::FourToThree,
        super::flights::StageKind::ThreeToTwo => Stage::ThreeToTwo {
            first_failed: Motor::M1,
        },
    };
    let (default_steps, default_hidden) = defaults(stage0);
    let steps = args.steps.unwrap_or(default_steps);
    let hidden = args.hidden.clone().unwrap_or(default_hidden);
    anyhow::ensure!(
        steps >= 1 && !hidden.is_empty() && hidden.iter().all(|&h| h > 0),
        "bad --steps/--hidden"
    );
    anyhow::ensure!(
        args.batch > 0 && args.epochs > 0,
        "--batch and --epochs must be > 0"
    );
    anyhow::ensure!(args.validate_every >= 2, "--validate-every must be ≥ 2");
    let classes = ds.classes()?;
    let n = ds.header.flights.len();
    let validation: Vec<usize> = (0..n).filter(|f| f % args.validate_every == 0).collect();
    let training: Vec<usize> = (0..n).filter(|f| f % args.validate_every != 0).collect();
    anyhow::ensure!(
        !training.is_empty() && !validation.is_empty(),
        "too few flights ({n}) to split"
    );
    let sampling = Sampling {
        steps,
        post_fault_ticks: args.post_fault_ticks,
        pre_fault_ticks: args.pre_fault_ticks,
        healthy_per_failure_flight: args.healthy_per_failure_flight,
        healthy_per_healthy_flight: args.healthy_per_healthy_flight,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut windows = dataset::sample_windows(&ds, &training, &sampling, &mut rng);
    let val_windows = dataset::sample_windows(&ds, &validation, &sampling, &mut rng);
    anyhow::ensure!(
        !windows.is_empty(),
        "no training windows (flights shorter than the window?)"
    );
    let init = match &args.init {
        Some(path) => {
            let file = crate::onnx::DetectorFile::read(path).context("--init")?;
            anyhow::ensure!(
                file.meta("stage") == Some(ds.header.stage.as_str())
                    && file.meta("observation_layout") == Some(layout.id())
                    && file.steps == steps
                    && file.net.shape.hidden == hidden
                    && file.net.shape.classes == classes,
                "--init {}: stage {:?}, layout {:?}, window {}, hidden {:?}, {} classes; this run: {}, {}, {}, {:?}, {}",
                path.display(),
                file.meta("stage"),
                file.meta("observation_layout"),
                file.steps,
                file.net.shape.hidden,
                file.net.shape.classes,
                ds.header.stage,
                layout.id(),
                steps,
                hidden,
                classes
            );
            Some(file.net)
        }
        None => None,
    };
    if args.hard_negatives > 0 {
        let miner = init
            .as_ref()
            .context("--hard-negatives needs --init: the windows are mined with a trained model")?;
        anyhow::ensure!(args.mine_stride > 0, "--mine-stride must be > 0");
        let t0 = Instant::now();
        let hard = mine_hard_negatives(
            miner,
            &ds,
            &training,
            steps,
            args.hard_negatives,
            args.mine_stride,
            args.quiet,
        )?;
        let scores: Vec<f64> = hard.iter().map(|h| h.1).collect();
        let at = |q: f64| scores.get(((scores.len() as f64 - 1.0) * q) as usize).copied();
        let report = serde_json::json!({
            "mined": hard.len(),
            "stride": args.mine_stride,
            "wall_s": t0.elapsed().as_secs_f64(),
            "score_max": at(0.0),
            "score_median": at(0.5),
            "score_min": at(1.0),
            "windows": hard.iter().map(|(w, s)| serde_json::json!([w.flight, w.end, s])).collect::<Vec<_>>(),
        });
        eprintln!(
            "mined {} hard negatives in {:.0} s: log-odds {:.2} (max) / {:.2} (median) / {:.2} (min)",
            hard.len(),
            t0.elapsed().as_secs_f64(),
            at(0.0).unwrap_or(f64::NAN),
            at(0.5).unwrap_or(f64::NAN),
            at(1.0).unwrap_or(f64::NAN)
        );
        std::fs::create_dir_all(&args.run_dir).with_context(|| format!("{}", args.run_dir.display()))?;
        std::fs::write(args.run_dir.join("hard_negatives.json"), report.to_string())?;
        windows.extend(hard.into_iter().map(|(w, _)| w));
    }
    let mut counts = vec![0usize; classes];
    windows.iter().for_each(|w| counts[w.label as usize] += 1);
    eprintln!(
        "{} flights ({} training, {} validation); {} training windows (per class {:?}), {} validation; \
         layout {}, {} steps, hidden {:?}",
        n,
        training.len(),
        validation.len(),
        windows.len(),
        counts,
        val_windows.len(),
        layout.id(),
        steps,
        hidden
    );
    std::fs::create_dir_all(&args.run_dir).with_context(|| format!("{}", args.run_dir.display()))?;
    let ckpt_path = args.run_dir.join("checkpoint.json");
    let (mut net, mut adam, mut curve, first_epoch) = if args.resume {
        let text = std::fs::read_to_string(&ckpt_path)
            .with_context(|| format!("--resume: {}", ckpt_path.display()))?;
        let c: Checkpoint =
            serde_json::from_str(&text).with_context(|| format!("{}", ckpt_path.display()))?;
        anyhow::ensure!(
            c.net.shape.inputs == layout.width()
                && c.net.shape.classes == classes
                && c.net.shape.hidden == hidden,
            "--resume: the checkpoint's shape {:?} differs from this run's",
            c.net.shape
        );
        eprintln!("resuming after epoch {}", c.epoch);
        (c.net, c.adam, c.curve, c.epoch)
    } else if let Some(net) = init {
        let adam = Adam::new(net.params.len(), args.lr);
        (net, adam, Vec::new(), 0)
    } else {
        let mut net = LstmClassifier::new(
            LstmShape {
                inputs: layout.width(),
                hidden: hidden.clone(),
                classes,
            },
            &mut rng,
        );
        let (mean, std) = normalization(&ds, &training, layout.width());
        net.input_mean = mean;
        net.input_std = std;
        let adam = Adam::new(net.params.len(), args.lr);
        (net, adam, Vec::new(), 0)
    };
    let threads = rayon::current_num_threads().max(1);
    let mut pool: Vec<Workspace> = (0..threads).map(|_| Workspace::default()).collect();
    let mut grad = vec![0.0f32; net.params.len()];
    let mut x = Vec::new();
    let batches_per_epoch = windows.len().div_ceil(args.batch);
    let total = (args.epochs * batches_per_epoch) as u64;
    let bar = campaign::progress(total as usize, "training", args.quiet);
    bar.set_position((first_epoch * batches_per_epoch) as u64);
    for epoch in first_epoch..args.epochs {
        let t0 = Instant::now();
        let mut epoch_rng =
            ChaCha8Rng::seed_from_u64(args.seed ^ (epoch as u64 + 1).wrapping_mul(0x9E37_79B9));
        windows.shuffle(&mut epoch_rng);
        let (mut loss_sum, mut right, mut seen) = (0.0f64, 0usize, 0usize);
        for (b, chunk) in windows.chunks(args.batch).enumerate() {
            let progress_frac = (epoch * batches_per_epoch + b) as f32 / total as f32;
            adam.lr = args.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f32::consts::PI * progress_frac).cos()));
            dataset::batch(&ds, chunk, steps, layout.width(), &mut x);
            let labels: Vec<u8> = chunk.iter().map(|w| w.label).collect();
            let weights = vec![1.0f32; chunk.len()];
            let (loss, correct) =
                minibatch_gradient(&net, &x, &labels, &weights, steps, &mut pool, &mut grad);
            anyhow::ensure!(
                loss.is_finite(),
                "training diverged (loss {loss}) at epoch {}",
                epoch + 1
            );
            clip_grad_norm(&mut grad, args.clip);
            adam.step(&mut net.params, &grad);
            loss_sum += f64::from(loss) * chunk.len() as f64;
            right += correct;
            seen += chunk.len();
            bar.inc(1);
            if b % 20 == 0 {
                bar.set_message(format!("epoch {} loss {:.4}", epoch + 1, loss_sum / seen as f64));
            }
        }
        let train_s = t0.elapsed().as_secs_f64();
        let (val_loss, val_acc) = validate(&net, &ds, &val_windows, steps, args.batch);
        let point = CurvePoint {
            epoch: epoch + 1,
            train_loss: loss_sum / seen.max(1) as f64,
            train_accuracy: right as f64 / seen.max(1) as f64,
            validation_loss: val_loss,
            validation_accuracy: val_acc,
            windows_per_s: seen as f64 / train_s,
            wall_s: started.elapsed().as_secs_f64(),
        };
        bar.println(format!(
            "epoch {}: train loss {:.4} acc {:.4}; validation loss {:.4} acc {:.4}; {:.0} windows/s",
            point.epoch,
            point.train_loss,
            point.train_accuracy,
            point.validation_loss,
            point.validation_accuracy,
            point.windows_per_s
        ));
        curve.push(point);
        let ckpt = Checkpoint {
            net: net.clone(),
            adam: adam.clone(),
            epoch: epoch + 1,
            curve: curve.clone(),
        };
        let tmp = ckpt_path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec(&ckpt)?)?;
        std::fs::rename(&tmp, &ckpt_path)?;
        write_curve(&args.run_dir, &curve)?;
    }
    bar.finish_and_clear();
    let train_wall_s = started.elapsed().as_secs_f64();

    let choice = if args.no_calibration {
        None
    } else {
        let (c, traces) = calibrate(&net, &ds, &validation, steps, args.margin, tail_rate, args.quiet)?;
        write_report(
            &args.run_dir.join("calibration.json"),
            &c,
            &traces,
            &ds,
            &validation,
        )?;
        Some(c)
    };
    let debounce = choice.as_ref().map_or(
        DebounceConfig {
            threshold: 0.5,
            ticks: 2,
        },
        |c| DebounceConfig {
            threshold: c.threshold,
            ticks: c.ticks,
        },
    );
    let last = curve.last().cloned();
    let class_labels = match stage_kind {
        super::flights::StageKind::FourToThree => "healthy,motor1_lost,motor2_lost,motor3_lost,motor4_lost",
        super::flights::StageKind::ThreeToTwo => "healthy,opposite_lost",
    };
    let regimes: std::collections::BTreeSet<&str> =
        ds.header.flights.iter().map(|f| f.regime.as_str()).collect();
    let meta: Vec<(String, String)> = vec![
        ("kind".into(), "detector".into()),
        ("stage".into(), ds.header.stage.clone()),
        ("observation_layout".into(), layout.id().into()),
        ("window_steps".into(), steps.to_string()),
        ("dt_s".into(), "0.01".into()),
        ("classes".into(), class_labels.into()),
        (
            "score".into(),
            "logit[class] - logit[healthy] of the leading fault class".into(),
        ),
        ("debounce_threshold".into(), format!("{}", debounce.threshold)),
        ("debounce_ticks".into(), debounce.ticks.to_string()),
        ("hidden".into(), format!("{hidden:?}")),
        ("airframe".into(), ds.header.airframe.clone()),
        (
            "regimes".into(),
            regimes.into_iter().collect::<Vec<_>>().join(","),
        ),
        ("training_command".into(), command_line.into()),
        ("dataset_commands".into(), ds.header.command.clone()),
        ("commit".into(), commit.into()),
        ("training_wall_s".into(), format!("{train_wall_s:.0}")),
        (
            "metrics".into(),
            serde_json::json!({
                "validation_accuracy": last.as_ref().map(|p| p.validation_accuracy),
                "validation_loss": last.as_ref().map(|p| p.validation_loss),
                "calibration": choice,
            })
            .to_string(),
        ),
    ];
    let model = crate::onnx::detector_model(&net, steps, &meta);
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&args.out, crate::onnx::to_bytes(&model)?)
        .with_context(|| format!("{}", args.out.display()))?;
    let summary = serde_json::json!({
        "out": args.out.display().to_string(),
        "stage": ds.header.stage,
        "layout": layout.id(),
        "window_steps": steps,
        "training_windows": windows.len(),
        "epochs": args.epochs,
        "wall_s": started.elapsed().as_secs_f64(),
        "training_wall_s": train_wall_s,
        "windows_per_s": last.as_ref().map(|p| p.windows_per_s),
        "validation_accuracy": last.as_ref().map(|p| p.validation_accuracy),
        "debounce_threshold": debounce.threshold,
        "debounce_ticks": debounce.ticks,
        "calibration_median_s": choice.as_ref().map(|c| c.calibration_median_s.clone()),
    });
    println!(
        "detector {} → {}: validation accuracy {:.4}, debounce {:.2} held {} ticks, {:.0} s",
        ds.header.stage,
        args.out.display(),
        last.as_ref().map_or(f64::NAN, |p| p.validation_accuracy),
        debounce.threshold,
        debounce.ticks,
        started.elapsed().as_secs_f64()
    );
    println!("{summary}");
    Ok(())
}

fn write_curve(dir: &Path, curve: &[CurvePoint]) -> anyhow::Result<()> {
    let mut csv = String::from(
        "epoch,train_loss,train_accuracy,validation_loss,validation_accuracy,windows_per_s,wall_s\n",
    );
    for p in curve {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            p.epoch,
            p.train_loss,
            p.train_accuracy,
            p.validation_loss,
            p.validation_accuracy,
            p.windows_per_s,
            p.wall_s
        ));
    }
    std::fs::write(dir.join("curve.csv"), csv)?;
    std::fs::write(dir.join("curve.json"), serde_json::to_vec_pretty(curve)?)?;
    let series = |name: &str, f: fn(&CurvePoint) -> f64| crate::plot::Series {
        name: name.into(),
        points: curve.iter().map(|p| (p.epoch as f64, f(p))).collect(),
    };
    let panels = [
        crate::plot::Panel {
            title: "detector training: loss".into(),
            x_label: "epoch".into(),
            y_label: "cross-entropy".into(),
            series: vec![
                series("train", |p| p.train_loss),
                series("validation", |p| p.validation_loss),
            ],
        },
        crate::plot::Panel {
            title: "window accuracy".into(),
            x_label: "epoch".into(),
            y_label: "accuracy".into(),
            series: vec![
                series("train", |p| p.train_accuracy),
                series("validation", |p| p.validation_accuracy),
            ],
        },
    ];
    if let Err(e) = crate::plot::line_plots(&dir.join("curve.png"), &panels) {
        eprintln!("warning: no plot: {e}");
    }
    Ok(())
}

/// Evidence and scores of every flight of `ds` under `net` with `debounce`, in parallel over flights.
pub fn score_all(
    net: &LstmClassifier,
    ds: &Dataset,
    steps: usize,
    debounce: DebounceConfig,
) -> anyhow::Result<Vec<Scored>> {
    (0..ds.header.flights.len())
        .into_par_iter()
        .map(|f| {
            let ev = flight_evidence(net, ds, f, steps)?;
            score(ds, f, &ev, debounce)
        })
        .collect()
}

/// Arguments of `propguard-train detector dataset`.
#[derive(Debug, Clone, clap::Args)]
pub struct DatasetArgs {
    /// Stage: 4to3 or 3to2.
    #[arg(long, value_enum, default_value = "4to3")]
    pub stage: super::StageArg,
    /// Who flies: fc (built-in autopilot, 4to3) or policy (onnx/policy_4 or policy_3).
    #[arg(long, value_enum, default_value = "fc")]
    pub regime: super::RegimeArg,
    /// Failure flights (a random motor at a random time).
    #[arg(long, default_value_t = 500)]
    pub flights: usize,
    /// Healthy 60 s flights.
    #[arg(long, default_value_t = 100)]
    pub healthy_flights: usize,
    /// Seed (training seeds; evaluations use others).
    #[arg(long, default_value_t = 11)]
    pub seed: u64,
    /// Policy ONNX for --regime policy.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Airframe preset or TOML file.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
    /// Each flight's real inertia drawn from LO,HI times the nominal (with
    /// --lag-range-s: vehicles the detector must not take for a fault).
    #[arg(long, value_delimiter = ',')]
    pub inertia_range: Option<Vec<f64>>,
    /// Each flight's real motor time constant drawn from LO,HI (s).
    #[arg(long, value_delimiter = ',')]
    pub lag_range_s: Option<Vec<f64>>,
    #[command(flatten)]
    pub shaping: ShapingArg,
    /// The built-in FC's setpoints in flight (--regime fc).
    #[arg(long, value_enum, default_value = "steps")]
    pub setpoints: super::flights::Setpoints,
    /// Dataset file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `--unshaped-targets`, of `detector dataset` and `eval detection`.
#[derive(Debug, Clone, clap::Args)]
pub struct ShapingArg {
    /// A policy pilot shown its target as it is, without the daemon's ramp
    /// and trim (as the datasets of the committed models were flown).
    #[arg(long)]
    pub unshaped_targets: bool,
}

impl ShapingArg {
    /// A policy pilot's target shaping: the daemon's, or none.
    pub fn shaping(&self) -> propguard_core::shown_target::TargetShaping {
        use propguard_core::shown_target::TargetShaping;
        if self.unshaped_targets {
            TargetShaping::NONE
        } else {
            TargetShaping::DEFAULT
        }
    }
}

/// The vehicle spread of `--inertia-range` and `--lag-range-s` (both or neither).
fn vehicle_spread(
    args: &DatasetArgs,
    nominal_lag_s: f64,
) -> anyhow::Result<Option<super::flights::VehicleSpread>> {
    let range = |v: &Option<Vec<f64>>, name: &str, lo: f64, hi: f64| -> anyhow::Result<Option<(f64, f64)>> {
        let Some(v) = v else { return Ok(None) };
        anyhow::ensure!(
            v.len() == 2 && v.iter().all(|x| x.is_finite() && (lo..=hi).contains(x)) && v[0] <= v[1],
            "{name} wants LO,HI with {lo} ≤ LO ≤ HI ≤ {hi}, not {v:?}"
        );
        Ok(Some((v[0], v[1])))
    };
    let inertia = range(&args.inertia_range, "--inertia-range", 0.2, 5.0)?;
    let lag = range(&args.lag_range_s, "--lag-range-s", 0.001, 0.5)?;
    Ok(match (inertia, lag) {
        (None, None) => None,
        (inertia, lag) => Some(super::flights::VehicleSpread {
            inertia_scale: inertia.unwrap_or((1.0, 1.0)),
            lag_s: lag.unwrap_or((nominal_lag_s, nominal_lag_s)),
        }),
    })
}

/// The scenario of the detector datasets and of `eval detection` with its defaults.
pub fn default_scenario(
    airframe: propguard_core::Airframe,
    stage: super::flights::StageKind,
    pilot: super::flights::Pilot,
) -> super::flights::Scenario {
    super::flights::Scenario {
        nominal: airframe,
        stage,
        pilot,
        loss: super::flights::LossKind::Total,
        misalign_ticks: 0,
        sample_loss: 0.0,
        inertia_scale: 1.0,
        true_lag_s: None,
        efficiency_spread: 0.05,
        healthy_flight_s: 60.0,
        paper_step: false,
        vehicle_spread: None,
        setpoints: super::flights::Setpoints::Steps,
        target_shaping: propguard_core::shown_target::TargetShaping::DEFAULT,
    }
}

/// Run `detector dataset`.
pub fn run_dataset(args: &DatasetArgs, command_line: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    anyhow::ensure!(args.flights + args.healthy_flights > 0, "no flights asked for");
    args.setpoints.check(args.regime == super::RegimeArg::Fc, false)?;
    let stage = match args.stage {
        super::StageArg::FourToThree => super::flights::StageKind::FourToThree,
        super::StageArg::ThreeToTwo => super::flights::StageKind::ThreeToTwo,
    };
    let airframe = propguard_core::Airframe::resolve(&args.airframe)?;
    let pilot = super::pilot(args.regime, stage, args.policy.clone())?;
    let spread = vehicle_spread(args, airframe.motor_time_constant_s)?;
    let scenario = super::flights::Scenario {
        vehicle_spread: spread,
        setpoints: args.setpoints,
        target_shaping: args.shaping.shaping(),
        ..default_scenario(airframe, stage, pilot)
    };
    let hours = args.healthy_flights as f64 * scenario.healthy_flight_s / 3600.0;
    let specs = scenario.specs(args.seed, args.flights, hours);
    let bar = campaign::progress(specs.len(), "dataset flights", args.quiet);
    let ds = dataset::record(&scenario, &specs, FeatureLayout::V1Commands, command_line, &bar)?;
    bar.finish_and_clear();
    ds.save(&args.out)?;
    let ticks: usize = ds.header.flights.iter().map(|f| f.ticks).sum();
    let faults = ds
        .header
        .flights
        .iter()
        .filter(|f| f.fault_tick.is_some())
        .count();
    println!(
        "dataset {} → {}: {} flights ({} with a fault in flight), {} ticks ({:.2} h), {:.0} s",
        ds.header.stage,
        args.out.display(),
        ds.header.flights.len(),
        faults,
        ticks,
        ticks as f64 / 360_000.0,
        started.elapsed().as_secs_f64()
    );
    println!(
        "{}",
        serde_json::json!({
            "out": args.out.display().to_string(),
            "flights": ds.header.flights.len(),
            "failure_flights": faults,
            "ticks": ticks,
            "wall_s": started.elapsed().as_secs_f64(),
        })
    );
    Ok(())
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
