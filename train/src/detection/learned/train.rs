//! `detector train`: the paper's LSTM classifiers trained with Adam on
//! windows sampled from the training flights (optionally with mined hard
//! negatives), checkpointed every epoch, then calibrated on the validation
//! flights and written as an ONNX model with its debounce in the metadata
//! — one command from datasets to a model the daemon loads.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use propguard_core::detect::{DebounceConfig, FeatureLayout, Stage};
use propguard_core::motors::Motor;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::calibration::{calibrate, write_report};
use super::curve::{write_curve, CurvePoint};
use super::scoring::mine_hard_negatives;
use crate::detection::campaign;
use crate::detection::dataset::{self, Dataset, Sampling, WindowRef};
use crate::detection::flights::StageKind;
use crate::detection::tail;
use crate::lstm::{minibatch_gradient, LstmClassifier, LstmShape, Workspace};
use crate::nn::{clip_grad_norm, Adam};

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
        StageKind::FourToThree => Stage::FourToThree,
        StageKind::ThreeToTwo => Stage::ThreeToTwo {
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
        StageKind::FourToThree => "healthy,motor1_lost,motor2_lost,motor3_lost,motor4_lost",
        StageKind::ThreeToTwo => "healthy,opposite_lost",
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
