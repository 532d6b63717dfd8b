//! `propguard bench`: the decision core's tick (state assembly, residual
//! detector, supervisor, policy inference through ONNX Runtime, control
//! map) on synthetic hover telemetry, in `always` mode so that every tick
//! runs the 4-motor policy; `--detector lstm|fused` adds an LSTM window per
//! tick; the in-flight identification runs as in the daemon (`--no-identify`
//! leaves it out). `--motors 3|2` flies M1 (and M2) lost from the start with
//! `--controller ppo|model-based` instead. Prints `{"tick_us": {"p50","p99","max"}, "ticks",
//! "rss_mb", "detector", "identify"}`. `--per-model` instead times each
//! model of the folder alone — one inference at batch 1 on one thread, as
//! the daemon runs it — and prints `{"inference_us": {"<file>": {"p50",
//! "p99", "max"}}, "runs"}`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use propguard_core::detect::VehicleTime;

use crate::config::{Controller, DetectorKind, EngageMode, FileConfig};
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::state::Telemetry;

/// Flags of `propguard bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Ticks to time.
    #[arg(long, default_value_t = 100_000)]
    pub ticks: u64,
    /// Folder of the ONNX policies.
    #[arg(long, default_value = "onnx")]
    pub models: PathBuf,
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, else next to the binary, the package, the repository venv)
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// Write the JSON here too.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The fault detector to time (lstm and fused run an LSTM window every tick).
    #[arg(long, value_enum, default_value = "residual")]
    pub detector: DetectorKind,
    /// Without the in-flight identification of the residual model (on by default, as in the daemon).
    #[arg(long)]
    pub no_identify: bool,
    /// Working motors flown: 4 (`always`, the 4-motor policy) or 3 / 2 (M1, or
    /// M1 and M2, known lost from the start, flown by `--controller`).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(2..=4))]
    pub motors: u8,
    /// What flies three and two motors: ppo or model-based.
    #[arg(long, default_value = "ppo", value_parser = crate::cli::named::<Controller>(Controller::NAMES))]
    pub controller: Controller,
    /// Time each model of --models alone (batch 1, one thread) instead of the tick: the
    /// paper airframe's policy_4/3/2 and detector_4to3/3to2, each of which must be there.
    #[arg(long)]
    pub per_model: bool,
}

/// p50, p99 and max of `times` (sorted in place).
fn quantiles(times: &mut [f64]) -> serde_json::Value {
    times.sort_by(f64::total_cmp);
    let q = |x: f64| times[((times.len() - 1) as f64 * x).round() as usize];
    serde_json::json!({"p50": q(0.5), "p99": q(0.99), "max": times[times.len() - 1]})
}

/// `--per-model`: the five models the daemon loads for the paper airframe,
/// each timed alone; a missing or unfit file is an error naming it.
fn per_model(args: &BenchArgs) -> anyhow::Result<serde_json::Value> {
    use crate::policy::PolicyModel;
    use propguard_core::detect::WindowClassifier;
    crate::policy::init_runtime(args.ort_lib.as_deref())?;
    let airframe = propguard_core::Airframe::paper();
    let runs = args.ticks.min(20_000) as usize;
    let mut out = serde_json::Map::new();
    let mut time = |name: &str, mut once: Box<dyn FnMut(usize) -> anyhow::Result<()> + '_>| {
        for i in 0..200 {
            once(i)?;
        }
        let mut times = Vec::with_capacity(runs);
        for i in 0..runs {
            let started = Instant::now();
            once(i)?;
            times.push(started.elapsed().as_secs_f64() * 1e6);
        }
        let q = quantiles(&mut times);
        println!(
            "{name}: p50 {:.1} µs, p99 {:.1} µs (batch 1, one thread, {runs} runs)",
            q["p50"].as_f64().unwrap_or(f64::NAN),
            q["p99"].as_f64().unwrap_or(f64::NAN)
        );
        out.insert(name.to_string(), q);
        anyhow::Ok(())
    };
    for motors in [4usize, 3, 2] {
        let path = args.models.join(format!("policy_{motors}.onnx"));
        let mut policy = crate::policy::OnnxPolicy::load(&path, motors, &airframe)?;
        let mut action = vec![0.0f32; motors];
        let mut obs = vec![0.0f32; policy.info().memory().input_len()];
        time(
            &format!("policy_{motors}.onnx"),
            Box::new(move |i| {
                obs.iter_mut()
                    .enumerate()
                    .for_each(|(k, v)| *v = (0.01 * (i + k) as f32).sin());
                policy.act(&obs, &mut action)?;
                Ok(())
            }),
        )?;
    }
    for stage in ["4to3", "3to2"] {
        let path = args.models.join(format!("detector_{stage}.onnx"));
        let mut detector = crate::detector_model::OnnxDetector::load(&path, stage, &airframe)?;
        let info = detector.info().clone();
        let mut window = vec![0.0f32; info.steps * info.layout.width()];
        let mut logits = vec![0.0f32; info.classes];
        time(
            &format!("detector_{stage}.onnx"),
            Box::new(move |i| {
                window
                    .iter_mut()
                    .enumerate()
                    .for_each(|(k, v)| *v = (0.001 * (i + k) as f32).sin());
                detector.logits(&window, &mut logits)?;
                Ok(())
            }),
        )?;
    }
    Ok(serde_json::json!({"inference_us": out, "runs": runs, "onnx_runtime": runtime_json()}))
}

/// Resident set size of this process (MB), from /proc.
pub fn rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Run the benchmark; returns the JSON.
pub fn run(args: &BenchArgs) -> anyhow::Result<serde_json::Value> {
    if args.per_model {
        return per_model(args);
    }
    let mut file = FileConfig::default();
    file.models.dir = args.models.clone();
    file.models.ort_lib = args.ort_lib.clone();
    anyhow::ensure!(
        args.motors < 4 || args.controller == Controller::Ppo,
        "--controller model-based flies 3 or 2 motors (--motors 3|2)"
    );
    file.supervisor.engage = if args.motors == 4 {
        EngageMode::Always
    } else {
        EngageMode::OnFault
    };
    file.supervisor.controller = args.controller;
    file.supervisor.detector = args.detector;
    file.identify.enabled = !args.no_identify;
    let config = file.validate()?;
    let mut core = crate::build_supervisor(&config)?;
    match args.motors {
        4 => {}
        3 => core.assume_lost(MotorHealth::ALL_WORKING.with_failed(Motor::M1)),
        _ => core.assume_lost(
            MotorHealth::ALL_WORKING
                .with_failed(Motor::M1)
                .with_failed(Motor::M2),
        ),
    }
    core.push(&Telemetry::Status {
        armed: Some(true),
        in_air: Some(true),
    });
    let hover = config.airframe.hover_thrust_per_motor_n() / config.airframe.motor_max_thrust_n;
    let warmup = 1_000u64;
    let mut times = Vec::with_capacity(args.ticks as usize);
    for i in 0..(warmup + args.ticks) {
        let t = VehicleTime::from_ms(10 * (i + 1));
        let s = i as f64 * 0.01;
        let (roll, pitch) = (0.05 * (1.3 * s).sin(), 0.04 * (0.7 * s).cos());
        let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, 0.1 * s);
        let started = Instant::now();
        core.push(&Telemetry::Attitude {
            t,
            q_wxyz: [q.w, q.i, q.j, q.k],
            rate_body_rad_s: [0.065 * (1.3 * s).cos(), -0.028 * (0.7 * s).sin(), 0.1],
        });
        core.push(&Telemetry::Position {
            t,
            position_ned_m: [0.1 * s.sin(), 0.0, -5.0],
            velocity_ned_m_s: [0.1 * s.cos(), 0.0, 0.0],
        });
        core.push(&Telemetry::MotorOutputs {
            t,
            command: [hover; 4],
            stopped: [false; 4],
        });
        let out = core.tick(t);
        let took = started.elapsed();
        std::hint::black_box(&out);
        if i >= warmup {
            times.push(took.as_secs_f64() * 1e6);
        }
    }
    anyhow::ensure!(
        matches!(core.mode(), propguard_core::supervisor::Mode::Engaged { .. }),
        "bench: the policy never engaged (mode {})",
        core.mode().name()
    );
    Ok(serde_json::json!({
        "tick_us": quantiles(&mut times),
        "ticks": times.len(),
        "detector": format!("{:?}", args.detector).to_lowercase(),
        "identify": !args.no_identify,
        "motors": args.motors,
        "controller": args.controller.name(),
        "rss_mb": rss_mb(),
        "onnx_runtime": runtime_json(),
    }))
}

/// The ONNX Runtime library loaded, and which rule found it.
fn runtime_json() -> serde_json::Value {
    crate::ort_runtime::loaded().map_or(
        serde_json::Value::Null,
        |f| serde_json::json!({"path": f.path.display().to_string(), "from": f.source.as_str()}),
    )
}

/// `propguard bench`: run and print the JSON as the last line of stdout.
pub fn main(args: &BenchArgs) -> anyhow::Result<()> {
    let json = run(args)?;
    if let Some(p) = &args.out {
        std::fs::write(p, format!("{json}\n"))?;
    }
    println!("{json}");
    Ok(())
}
