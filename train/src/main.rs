//! propguard-train: thin binary over the library. Trains recovery policies,
//! evaluates them, and exports them to ONNX.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use propguard_core::motors::MotorHealth;
use propguard_core::shown_target::TargetShaping;
use propguard_core::Airframe;
use propguard_train::env::ENVELOPE_PITCH_HEAVY_SHARE;
use propguard_train::plot::{line_plots, Panel, Series};
mod eval_cli;
mod system_cli;

use eval_cli::{eval_failure_rate, eval_tracking, health_from, FailureRateArgs, TrackingArgs};
use propguard_train::ppo::{checkpoint_path, write_curve_csv, Checkpoint, PpoConfig, Trainer};

/// Train and evaluate PropGuard's models.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train a recovery policy with PPO.
    Policy(PolicyArgs),
    /// Write a trained agent (`*.agent.json`) as an ONNX policy with its metadata.
    Export(ExportArgs),
    /// Record metadata in an ONNX model (e.g. what it was evaluated with); the graph is untouched.
    ModelMeta(ModelMetaArgs),
    /// Plot a learning curve CSV (written by `policy`) as PNG.
    Curve(CurveArgs),
    /// Plot a SITL flight (its `--log` truth CSV) as PNG: position, thrusts, body rates.
    FlightPlot(FlightPlotArgs),
    /// Evaluation campaigns; each prints JSON last and writes it to --out.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Write the vehicle of run INDEX of a campaign seeded SEED (`--vehicle
    /// envelope` draws) as an airframe TOML, e.g. for `propguard-sitl --airframe`.
    VehicleDraw(VehicleDrawArgs),
    /// LSTM fault detectors: datasets and training.
    #[command(subcommand)]
    Detector(DetectorCommand),
}

#[derive(Debug, Subcommand)]
enum DetectorCommand {
    /// Fly and record a detection dataset (failure and healthy flights).
    Dataset(propguard_train::detection::learned::DatasetArgs),
    /// Train an LSTM detector on datasets, calibrate its debounce, export ONNX.
    Train(propguard_train::detection::learned::TrainArgs),
    /// Choose a trained detector's debounce again on more calibration flights.
    Calibrate(propguard_train::detection::learned::CalibrateArgs),
}

#[derive(Debug, Subcommand)]
enum EvalCommand {
    /// The paper's failure rate: random SO(3) starts 5 m up, failure = touching the ground.
    FailureRate(FailureRateArgs),
    /// The paper's step scenario: take off to 5 m, +1 m step in Y at t = 10 s.
    Tracking(TrackingArgs),
    /// Detection latency, misses, wrong motor, false alarms per hour.
    Detection(propguard_train::detection::DetectionArgs),
    /// The complete system in process: the daemon's core with its shipped
    /// settings through single and double losses, on `--vehicle`.
    System(system_cli::SystemArgs),
}

#[derive(Debug, clap::Args)]
struct VehicleDrawArgs {
    /// The airframe whose envelope is drawn from.
    #[arg(long, default_value = "paper")]
    airframe: String,
    /// The campaign's seed.
    #[arg(long)]
    seed: u64,
    /// The run.
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// Where to write the TOML (default: standard output).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn vehicle_draw(args: &VehicleDrawArgs) -> anyhow::Result<()> {
    let believed = Airframe::resolve(&args.airframe).map_err(|e| anyhow::anyhow!("--airframe: {e}"))?;
    let (vehicle, draw) =
        propguard_train::vehicle::VehicleSpec::Envelope.vehicle(&believed, args.seed, args.index)?;
    let text = format!(
        "# Run {} of a campaign seeded {} over the envelope of `{}` (propguard-train vehicle-draw).\n# Drawn: {}\n{}",
        args.index,
        args.seed,
        args.airframe,
        serde_json::to_string(&draw)?,
        toml::to_string(&vehicle)?
    );
    match &args.out {
        Some(path) => std::fs::write(path, text).with_context(|| format!("--out {}", path.display()))?,
        None => print!("{text}"),
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
struct ModelMetaArgs {
    /// The ONNX model, rewritten in place.
    #[arg(long)]
    model: PathBuf,
    /// `key=value` to record (repeatable).
    #[arg(long)]
    set: Vec<String>,
    /// Record the built-in target shaping (`shaping_*` keys), what `eval
    /// failure-rate` and `eval tracking` fly without shaping flags.
    #[arg(long)]
    default_shaping: bool,
}

#[derive(Debug, clap::Args)]
struct FlightPlotArgs {
    /// The truth log (`propguard-sitl --log FILE.csv`).
    #[arg(long, required_unless_present = "record", conflicts_with = "record")]
    truth: Option<PathBuf>,
    /// Or the daemon's record (`propguard run|replay --record F.mcap|F.jsonl`).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Detector threshold drawn with the record's scores.
    #[arg(long, requires = "record")]
    threshold: Option<f64>,
    /// PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Altitude the vehicle was asked to hold (m), drawn as the target.
    #[arg(long, default_value_t = 5.0)]
    target_altitude_m: f64,
}

#[derive(Debug, clap::Args)]
struct CurveArgs {
    /// The `*.curve.csv`.
    #[arg(long)]
    csv: PathBuf,
    /// Working motors (for the title).
    #[arg(long)]
    motors: usize,
    /// PNG to write.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct ExportArgs {
    /// The trained agent JSON.
    #[arg(long)]
    agent: PathBuf,
    /// The ONNX file to write.
    #[arg(long)]
    out: PathBuf,
    /// The command that trained it (metadata).
    #[arg(long, default_value = "")]
    training_command: String,
    /// Extra metadata `key=value` (e.g. measured metrics), repeatable.
    #[arg(long = "meta")]
    meta: Vec<String>,
    /// Airframe preset or TOML file it was trained for (default: the agent's
    /// airframe name, which must then be a preset).
    #[arg(long)]
    airframe: Option<String>,
}

#[derive(Debug, clap::Args)]
struct PolicyArgs {
    /// Working motors: 4, 3 or 2.
    #[arg(long)]
    motors: u8,
    /// Failed motors (default: 1 for three motors, 1,2 for two).
    #[arg(long, value_delimiter = ',')]
    failed: Vec<u8>,
    /// Airframe preset or TOML file.
    #[arg(long, default_value = "paper")]
    airframe: String,
    /// Seed of everything random in training.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Total environment steps.
    #[arg(long, default_value_t = 20_000_000)]
    steps: u64,
    /// Parallel vehicles.
    #[arg(long, default_value_t = 256)]
    envs: usize,
    /// Output model (the agent JSON is written beside it; ONNX when export lands).
    #[arg(long)]
    out: PathBuf,
    /// Continue from the checkpoint beside `--out`.
    #[arg(long)]
    resume: bool,
    /// Updates between checkpoints.
    #[arg(long, default_value_t = 10)]
    checkpoint_every: usize,
    /// Reward cost per metre of position error (the paper's is 0.002).
    #[arg(long, default_value_t = 2e-3)]
    position_cost: f64,
    /// Extra initial yaw rate, uniform in ±this (rad/s).
    #[arg(long, default_value_t = 0.0)]
    init_yaw_rate: f64,
    /// Command delay in control periods (1 = the daemon's MAVLink round trip).
    #[arg(long, default_value_t = 0)]
    action_delay: u32,
    /// Thrust per unit of action, as a fraction of a motor's maximum thrust.
    #[arg(long, default_value_t = 0.5)]
    action_scale: f64,
    /// Initial log standard deviation of the actions.
    #[arg(long, default_value_t = -1.0, allow_hyphen_values = true)]
    init_log_std: f32,
    /// Start from this exported policy (its network, normalization and action
    /// scale; a fresh value network; the curriculum at 180°) instead of from scratch.
    #[arg(long, conflicts_with = "resume")]
    init_from: Option<PathBuf>,
    /// Episode length (s): long enough for a two-motor vehicle to reach its
    /// steady spin (≈ 26 rad/s after ≈ 10 s) if it is to learn to fly there.
    #[arg(long, default_value_t = 5.0)]
    episode_s: f64,
    /// Share of episodes (0..=1) that start on the ground below the target,
    /// level and at rest: a take-off, as `eval tracking` flies.
    #[arg(long, default_value_t = 0.0)]
    takeoff_starts: f64,
    /// Share (0..=1) of the airborne episodes that start as the daemon's
    /// takeovers do: a hover on four motors just after the loss, near level,
    /// not yet spinning (`train/src/env.rs`, `hover_start`). Default 0;
    /// with `--resume`, changes the checkpoint's share from here on.
    #[arg(long)]
    hover_starts: Option<f64>,
    /// The attitude error of the PD inner loop: `rotation_vector` (the
    /// paper's, towards level and north) or `tilt` (level only, the same
    /// at every heading; see `core/src/control.rs`).
    #[arg(long, default_value = "rotation_vector", value_parser = attitude_error)]
    pd_attitude_error: propguard_core::control::AttitudeError,
    /// Draw each episode's vehicle from the `--airframe`'s envelope (its
    /// `[envelope]`, DESIGN.md's by default): train for the vehicles users
    /// fly, not the preset alone.
    #[arg(long)]
    vehicle_envelope: bool,
    /// With `--vehicle-envelope`: the share (0..=1) of training vehicles
    /// whose pitch inertia is at least their roll inertia, the three-motor
    /// vehicles lost most often (default: the envelope's own, one half;
    /// with `--resume`, changes the checkpoint's from here on).
    #[arg(long)]
    pitch_heavy_share: Option<f64>,
    /// Past steps of its own angular velocity and actions the policy is
    /// shown beside the observation (layout v1h; 0 = layout v1, memoryless):
    /// how the body answers its recent actions tells it which vehicle it
    /// flies. With `--init-from` a memoryless policy, the past starts at
    /// zero weight. Default: the `--init-from` policy's, else 0.
    #[arg(long, value_parser = history_steps)]
    history_steps: Option<usize>,
    /// No progress bar (logs one line per update instead).
    #[arg(long)]
    quiet: bool,
}

/// Control periods (10 ms) of a `--episode-s`.
fn episode_steps(seconds: f64) -> anyhow::Result<u32> {
    anyhow::ensure!(
        seconds.is_finite() && (0.1..=120.0).contains(&seconds),
        "--episode-s must be 0.1..=120 s, not {seconds}"
    );
    Ok((seconds * 100.0).round() as u32)
}

/// A `--pd-attitude-error` by name.
fn attitude_error(name: &str) -> Result<propguard_core::control::AttitudeError, String> {
    propguard_core::control::AttitudeError::from_name(name)
        .ok_or_else(|| format!("`{name}` is not rotation_vector or tilt"))
}

/// A checked `--history-steps`.
fn history_steps(text: &str) -> Result<usize, String> {
    let max = propguard_core::observation::MAX_HISTORY_STEPS;
    text.parse::<usize>()
        .ok()
        .filter(|n| *n <= max)
        .ok_or_else(|| format!("`{text}` is not a number of past steps 0..={max}"))
}

/// A checked share of the episodes (`--takeoff-starts`, `--hover-starts`).
fn episode_share(flag: &str, share: f64) -> anyhow::Result<f64> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&share),
        "{flag} is a share of the episodes, 0..=1, not {share}"
    );
    Ok(share)
}

fn train_policy(args: &PolicyArgs) -> anyhow::Result<()> {
    let airframe = Airframe::resolve(&args.airframe)?;
    let health = health_from(args.motors, &args.failed)?;
    let pitch_heavy_share = args
        .pitch_heavy_share
        .map(|share| episode_share("--pitch-heavy-share", share))
        .transpose()?;
    let ckpt_path = checkpoint_path(&args.out);
    let mut trainer = if args.resume {
        let text = std::fs::read_to_string(&ckpt_path)
            .with_context(|| format!("--resume: {}", ckpt_path.display()))?;
        let mut ckpt: Checkpoint =
            serde_json::from_str(&text).with_context(|| format!("{}", ckpt_path.display()))?;
        anyhow::ensure!(
            ckpt.agent.health_mask == health.mask(),
            "checkpoint is for another motor health"
        );
        if let Some(share) = args.hover_starts {
            ckpt.config.hover_fraction = episode_share("--hover-starts", share)?;
        }
        if let Some(share) = pitch_heavy_share {
            ckpt.config.pitch_heavy_share = share;
        }
        anyhow::ensure!(
            ckpt.config.pitch_heavy_share == ENVELOPE_PITCH_HEAVY_SHARE
                || ckpt.config.vehicle_envelope.is_some(),
            "--pitch-heavy-share draws from the vehicle envelope: the checkpoint was not trained with one"
        );
        let mut t = Trainer::resume(&airframe, ckpt)?;
        t.config.total_steps = args.steps;
        t
    } else {
        let reward = propguard_train::env::RewardWeights {
            position_per_m: args.position_cost,
            ..Default::default()
        };
        let config = PpoConfig {
            envs: args.envs,
            total_steps: args.steps,
            init_log_std: args.init_log_std,
            action_scale_fraction: args.action_scale,
            extra_yaw_rate_rad_s: args.init_yaw_rate,
            action_delay_steps: args.action_delay,
            episode_steps: episode_steps(args.episode_s)?,
            takeoff_fraction: episode_share("--takeoff-starts", args.takeoff_starts)?,
            hover_fraction: episode_share("--hover-starts", args.hover_starts.unwrap_or(0.0))?,
            attitude_error: args.pd_attitude_error,
            vehicle_envelope: args.vehicle_envelope.then(|| airframe.envelope()),
            history_steps: args.history_steps.unwrap_or(0),
            pitch_heavy_share: match pitch_heavy_share {
                Some(share) => {
                    anyhow::ensure!(
                        args.vehicle_envelope,
                        "--pitch-heavy-share needs --vehicle-envelope"
                    );
                    share
                }
                None => ENVELOPE_PITCH_HEAVY_SHARE,
            },
            reward,
            ..PpoConfig::default()
        };
        match &args.init_from {
            Some(path) => {
                let warm = propguard_train::onnx::PolicyFile::read(path)?;
                let config = PpoConfig {
                    history_steps: args.history_steps.unwrap_or(warm.history_steps()),
                    ..config
                };
                Trainer::warm_start(&airframe, health, config, args.seed, &warm)
                    .with_context(|| format!("--init-from {}", path.display()))?
            }
            None => Trainer::new(&airframe, health, config, args.seed)?,
        }
    };
    if let Some(dir) = args.out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let total = trainer.total_updates();
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total as u64)
    };
    bar.set_style(ProgressStyle::with_template(
        "{bar:30} {pos}/{len} updates {elapsed_precise} eta {eta} {msg}",
    )?);
    bar.set_position(trainer.updates as u64);
    let started = Instant::now();
    let curve_path = args.out.with_extension("curve.csv");
    while trainer.updates < total {
        let s = trainer.step(started.elapsed().as_secs_f64());
        let line = format!(
            "survival {:.3} reward {:.4} angle {:.0}° std {:.3} kl {:.4} vloss {:.4} ({:.1}+{:.1} s)",
            s.survival,
            s.mean_reward,
            s.max_angle_deg,
            s.action_std,
            s.approx_kl,
            s.value_loss,
            s.rollout_s,
            s.update_s
        );
        if args.quiet {
            eprintln!("update {}/{} steps {} {line}", s.update, total, s.env_steps);
        }
        bar.set_message(line);
        bar.inc(1);
        if trainer.updates % args.checkpoint_every == 0 || trainer.updates == total {
            let ckpt = trainer.checkpoint(trainer.curve.last().map_or(0.0, |s| s.wall_s));
            let tmp = ckpt_path.with_extension("tmp");
            std::fs::write(&tmp, serde_json::to_vec(&ckpt)?)?;
            std::fs::rename(&tmp, &ckpt_path)?;
            write_curve_csv(&curve_path, &trainer.curve)?;
            if let Err(e) = plot_curve(
                &args.out.with_extension("curve.png"),
                health.working_count(),
                &trainer.curve,
            ) {
                eprintln!("warning: no learning-curve plot: {e}");
            }
        }
    }
    bar.finish();
    let agent_path = args.out.with_extension("agent.json");
    std::fs::write(&agent_path, serde_json::to_vec(&trainer.agent)?)?;
    let last = trainer.curve.last();
    let summary = serde_json::json!({
        "motors": health.working_count(),
        "failed": health.failed().map(|m| m.number()).collect::<Vec<_>>(),
        "updates": trainer.updates,
        "env_steps": trainer.env_steps,
        "wall_s": last.map(|s| s.wall_s),
        "final_survival": last.map(|s| s.survival),
        "final_max_angle_deg": last.map(|s| s.max_angle_deg),
        "agent": agent_path,
    });
    println!("trained {} updates, {} steps", trainer.updates, trainer.env_steps);
    println!("{summary}");
    Ok(())
}

fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.agent).with_context(|| format!("{}", args.agent.display()))?;
    let agent: propguard_train::ppo::Agent = serde_json::from_str(&text)?;
    let health = MotorHealth::from_mask(agent.health_mask).context("agent has a bad health mask")?;
    let commit = git_commit();
    let airframe = Airframe::resolve(args.airframe.as_deref().unwrap_or(&agent.airframe))
        .context("--airframe: the airframe the agent was trained for")?;
    anyhow::ensure!(
        airframe.name == agent.airframe,
        "--airframe {} is `{}`, but the agent was trained for `{}`",
        args.airframe.as_deref().unwrap_or(""),
        airframe.name,
        agent.airframe
    );
    let mut meta =
        propguard_train::onnx::policy_metadata(&agent, &airframe, health, &args.training_command, &commit);
    for kv in &args.meta {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--meta {kv}: expected key=value"))?;
        // A key given again replaces the trainer's value instead of standing twice.
        meta.retain(|(key, _)| key != k);
        meta.push((k.to_string(), v.to_string()));
    }
    let model = propguard_train::onnx::policy_model(&agent, &meta);
    std::fs::write(&args.out, propguard_train::onnx::to_bytes(&model)?)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn model_meta(args: &ModelMetaArgs) -> anyhow::Result<()> {
    let mut set = Vec::new();
    for kv in &args.set {
        let (k, v) = kv
            .split_once('=')
            .filter(|(k, _)| !k.is_empty())
            .with_context(|| format!("--set {kv}: expected key=value"))?;
        set.push((k.to_string(), v.to_string()));
    }
    if args.default_shaping {
        set.extend(TargetShaping::DEFAULT.to_metadata());
    }
    anyhow::ensure!(
        !set.is_empty(),
        "nothing to record: give --set key=value or --default-shaping"
    );
    let bytes = std::fs::read(&args.model).with_context(|| format!("{}", args.model.display()))?;
    let out = propguard_train::onnx::with_metadata(&bytes, &set)
        .with_context(|| format!("{}", args.model.display()))?;
    std::fs::write(&args.model, out).with_context(|| format!("{}", args.model.display()))?;
    println!(
        "{}: recorded {}",
        args.model.display(),
        set.iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

/// Plots are for people: a missing font is a warning, the numbers still come out.
fn plot_or_warn(path: &std::path::Path, panels: &[Panel]) {
    plot_grid_or_warn(path, panels, 1);
}

/// [`plot_or_warn`] with `columns` panels to a row.
fn plot_grid_or_warn(path: &std::path::Path, panels: &[Panel], columns: usize) {
    match propguard_train::plot::grid_plots(path, panels, columns) {
        Ok(()) => eprintln!("plot: {}", path.display()),
        Err(e) => eprintln!("warning: no plot {}: {e}", path.display()),
    }
}

/// The learning curve as a PNG: survival, curriculum angle and action std against steps.
fn plot_curve(
    path: &std::path::Path,
    motors: usize,
    c: &[propguard_train::ppo::UpdateStats],
) -> anyhow::Result<()> {
    let pts = |f: fn(&propguard_train::ppo::UpdateStats) -> f64| -> Vec<(f64, f64)> {
        c.iter().map(|s| (s.env_steps as f64 / 1e6, f(s))).collect()
    };
    let panels = [
        Panel {
            title: format!("PPO, {} motors: episode survival", motors),
            x_label: "environment steps (M)".into(),
            y_label: "fraction".into(),
            series: vec![Series {
                name: "survival".into(),
                points: pts(|s| s.survival),
            }],
        },
        Panel {
            title: "curriculum and exploration".into(),
            x_label: "environment steps (M)".into(),
            y_label: "".into(),
            series: vec![
                Series {
                    name: "max initial angle / 180°".into(),
                    points: pts(|s| s.max_angle_deg / 180.0),
                },
                Series {
                    name: "action std".into(),
                    points: pts(|s| s.action_std),
                },
            ],
        },
    ];
    line_plots(path, &panels)
}

/// Re-plot a learning curve from its CSV.
fn curve(args: &CurveArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.csv).with_context(|| format!("{}", args.csv.display()))?;
    let mut rows = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let v: Vec<f64> = line
            .split(',')
            .map(|x| x.parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("{} line {}: not numbers", args.csv.display(), n + 1))?;
        anyhow::ensure!(
            v.len() >= 12,
            "{} line {}: expected 12 columns",
            args.csv.display(),
            n + 1
        );
        rows.push(propguard_train::ppo::UpdateStats {
            update: v[0] as usize,
            env_steps: v[1] as u64,
            wall_s: v[2],
            survival: v[3],
            episodes: v[4] as usize,
            mean_reward: v[5],
            max_angle_deg: v[6],
            action_std: v[7],
            approx_kl: v[8],
            value_loss: v[9],
            rollout_s: v[10],
            update_s: v[11],
        });
    }
    plot_curve(&args.out, args.motors, &rows)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

/// The short commit hash of the working tree, or "unknown".
fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or_else(
            || "unknown".to_string(),
            |o| String::from_utf8_lossy(&o.stdout).trim().to_string(),
        )
}

/// This process's command line, for model metadata (program name shortened).
fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    args.insert(0, "propguard-train".into());
    args.join(" ")
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Policy(args) => train_policy(&args),
        Command::Export(args) => export(&args),
        Command::ModelMeta(args) => model_meta(&args),
        Command::Curve(args) => curve(&args),
        Command::FlightPlot(args) => {
            match (&args.truth, &args.record) {
                (Some(truth), _) => {
                    let target = [0.0, 0.0, -args.target_altitude_m];
                    propguard_train::flight_plot::plot_flight(truth, &args.out, target)?;
                }
                (None, Some(record)) => {
                    let verdicts =
                        propguard_train::record_plot::plot_record(record, &args.out, args.threshold)?;
                    println!(
                        "verdicts: {}",
                        if verdicts.is_empty() {
                            "none".into()
                        } else {
                            verdicts.join(", ")
                        }
                    );
                }
                (None, None) => anyhow::bail!("flight-plot needs --truth or --record"),
            }
            println!("wrote {}", args.out.display());
            Ok(())
        }
        Command::VehicleDraw(args) => vehicle_draw(&args),
        Command::Eval(EvalCommand::FailureRate(args)) => eval_failure_rate(&args),
        Command::Eval(EvalCommand::Tracking(args)) => eval_tracking(&args),
        Command::Eval(EvalCommand::System(args)) => system_cli::eval_system(&args),
        Command::Eval(EvalCommand::Detection(args)) => propguard_train::detection::run_detection_eval(&args),
        Command::Detector(DetectorCommand::Dataset(args)) => {
            propguard_train::detection::learned::run_dataset(&args, &command_line())
        }
        Command::Detector(DetectorCommand::Calibrate(args)) => {
            propguard_train::detection::learned::run_calibrate(&args, &command_line())
        }
        Command::Detector(DetectorCommand::Train(args)) => {
            propguard_train::detection::learned::run_train(&args, &command_line(), &git_commit())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval_cli::{heading_rad, step_ned_m};

    #[test]
    fn a_takeoff_share_outside_0_to_1_is_refused_by_name() {
        assert_eq!(episode_share("--takeoff-starts", 0.25).unwrap(), 0.25);
        for bad in [-0.1, 1.5, f64::NAN] {
            let e = episode_share("--takeoff-starts", bad).unwrap_err().to_string();
            assert!(e.contains("--takeoff-starts"), "{e}");
        }
    }

    #[test]
    fn a_step_is_north_east_and_bounded() {
        assert_eq!(
            step_ned_m(&[0.0, 1.0]).unwrap(),
            propguard_train::eval::PAPER_STEP_NED_M
        );
        assert_eq!(
            step_ned_m(&[-1.0, 0.0]).unwrap(),
            nalgebra::Vector3::new(-1.0, 0.0, 0.0)
        );
        for bad in [&[4.0, 0.0][..], &[f64::NAN, 0.0], &[1.0]] {
            let e = step_ned_m(bad).unwrap_err().to_string();
            assert!(e.contains("--step-ne-m"), "{e}");
        }
    }

    #[test]
    fn a_heading_is_bounded_and_one_flight_only() {
        assert_eq!(heading_rad(-90.0).unwrap(), -std::f64::consts::FRAC_PI_2);
        for bad in [361.0, f64::NAN, f64::NEG_INFINITY] {
            let e = heading_rad(bad).unwrap_err().to_string();
            assert!(e.contains("--heading-deg"), "{e}");
        }
        let parse = |extra: &[&str]| {
            let base = ["propguard-train", "eval", "tracking", "--motors", "2"];
            Cli::try_parse_from(base.iter().chain(extra))
        };
        assert!(parse(&["--runs", "8"]).is_ok());
        assert!(parse(&["--heading-deg", "-45"]).is_ok());
        let e = parse(&["--runs", "8", "--heading-deg", "30"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--heading-deg") && e.contains("--runs"), "{e}");
        let e = parse(&["--runs", "0"]).unwrap_err().to_string();
        assert!(e.contains("--runs"), "{e}");
    }

    #[test]
    fn an_episode_length_outside_its_range_is_refused_by_name() {
        assert_eq!(episode_steps(20.0).unwrap(), 2000);
        for bad in [0.0, 121.0, f64::INFINITY] {
            let e = episode_steps(bad).unwrap_err().to_string();
            assert!(e.contains("--episode-s"), "{e}");
        }
    }
}
