//! `propguard bench`: the decision core's tick (state assembly, residual
//! detector, supervisor, policy inference through ONNX Runtime, control
//! map) on synthetic hover telemetry, in `always` mode so that every tick
//! runs the 4-motor policy; `--detector lstm|fused` adds an LSTM window per
//! tick; the in-flight identification runs as in the daemon (`--no-identify`
//! leaves it out). Prints `{"tick_us": {"p50","p99","max"}, "ticks",
//! "rss_mb", "detector", "identify"}`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use propguard_core::detect::VehicleTime;

use crate::config::{DetectorKind, EngageMode, FileConfig};
use crate::core::state::Telemetry;

/// Flags of `propguard bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Ticks to time.
    #[arg(long, default_value_t = 100_000)]
    pub ticks: u64,
    /// Folder of the ONNX policies.
    #[arg(long, default_value = "onnx")]
    pub models: PathBuf,
    /// ONNX Runtime shared library (default ORT_DYLIB_PATH).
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
    let mut file = FileConfig::default();
    file.models.dir = args.models.clone();
    file.models.ort_lib = args.ort_lib.clone();
    file.supervisor.engage = EngageMode::Always;
    file.supervisor.detector = args.detector;
    file.identify.enabled = !args.no_identify;
    let config = file.validate()?;
    let mut core = crate::build_core(&config)?;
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
        matches!(core.mode(), crate::core::supervisor::Mode::Engaged { .. }),
        "bench: the policy never engaged (mode {})",
        core.mode().name()
    );
    times.sort_by(f64::total_cmp);
    let q = |x: f64| times[((times.len() - 1) as f64 * x).round() as usize];
    Ok(serde_json::json!({
        "tick_us": {"p50": q(0.5), "p99": q(0.99), "max": times[times.len() - 1]},
        "ticks": times.len(),
        "detector": format!("{:?}", args.detector).to_lowercase(),
        "identify": !args.no_identify,
        "rss_mb": rss_mb(),
    }))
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
