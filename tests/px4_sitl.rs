//! PropGuard against PX4 SITL (SIH quadrotor X): runs `scripts/px4-sitl.sh`
//! when `PX4_DIR` names a PX4 tree with `build/px4_sitl_default` built
//! (docs/px4.md); skipped, with a message, when it does not, so that CI on a
//! bare machine stays green.
//!
//! Detect-only: one healthy hover and one injected motor failure; both
//! flights ran, PX4 streamed the three messages the daemon asks for, the
//! failure was named (the right motor, within 0.5 s of PX4's first stopped
//! report) and the healthy hover raised no alarm.
//!
//! The takeover (`AGENT` = a MicroXRCEAgent, a `--features px4-dds` build):
//! one failure with the daemon engaged through the DDS bridge; named right,
//! no second verdict, PX4 in offboard soon after the verdict (its own log).
//! Measured numbers: docs/px4.md.

use std::ffi::OsString;
use std::path::Path;
use std::process::Command;

/// Run `scripts/px4-sitl.sh RUNS` with this build's daemon and `env`, in an
/// output folder of its own; it must succeed. Its stdout and JSON lines.
fn px4_sitl(runs: &[&str], env: &[(&str, OsString)]) -> (String, Vec<serde_json::Value>) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::env::temp_dir().join(format!("propguard-px4-{}-{}", runs.join("-"), std::process::id()));
    let run = Command::new(root.join("scripts/px4-sitl.sh"))
        .args(runs)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("OUT", &out)
        .env("PROPGUARD", env!("CARGO_BIN_EXE_propguard"))
        .output()
        .expect("run scripts/px4-sitl.sh");
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(
        run.status.success(),
        "px4-sitl.sh failed: {}\n{stdout}\n{}",
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );
    let lines = stdout
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    (stdout, lines)
}

#[test]
fn px4_sih_detect_only() {
    let Some(px4) = std::env::var_os("PX4_DIR") else {
        eprintln!("skipped: PX4_DIR is not set (a PX4 tree with build/px4_sitl_default built)");
        return;
    };
    if !Path::new(&px4).join("build/px4_sitl_default/bin/px4").exists() {
        eprintln!("skipped: no build/px4_sitl_default/bin/px4 under PX4_DIR");
        return;
    }
    let (stdout, lines) = px4_sitl(&["healthy:20", "fail:1:10"], &[]);
    assert_eq!(lines.len(), 3, "two runs and a summary:\n{stdout}");
    for run in &lines[..2] {
        let rates = &run["onboard_link_rates_hz_during_hover"];
        for name in [
            "ATTITUDE_QUATERNION",
            "LOCAL_POSITION_NED",
            "ACTUATOR_OUTPUT_STATUS",
        ] {
            let hz = rates[name].as_f64().unwrap_or(0.0);
            assert!(hz > 10.0, "{name} at {hz} Hz on the onboard link: {run}");
        }
    }
    let summary = &lines[2];
    eprintln!("summary: {summary}");
    assert_eq!(summary["false_alarms"], 0, "{summary}");
    assert_eq!(
        (summary["detected"].as_u64(), summary["correct_motor"].as_u64()),
        (Some(1), Some(1)),
        "{summary}"
    );
    let latency_ms = summary["latencies_ms"][0].as_f64().unwrap_or(f64::INFINITY);
    assert!(
        latency_ms < 500.0,
        "named {latency_ms} ms after the stop: {summary}"
    );
}

#[test]
fn px4_sih_takeover_through_the_dds_bridge() {
    let (Some(px4), Some(agent)) = (std::env::var_os("PX4_DIR"), std::env::var_os("AGENT")) else {
        eprintln!("skipped: PX4_DIR or AGENT (a MicroXRCEAgent binary) is not set");
        return;
    };
    if !cfg!(feature = "px4-dds") {
        eprintln!("skipped: the daemon has no DDS bridge (cargo test --features px4-dds)");
        return;
    }
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx/px4_sih_quadx");
    let (_, lines) = px4_sitl(
        &["fail:1:10"],
        &[
            ("PX4_DIR", px4),
            ("AGENT", agent),
            ("CONTROLLER", "ppo".into()),
            ("DAEMON_ARGS", format!("--models {}", models.display()).into()),
            ("IDENTIFY_FILE", "".into()),
        ],
    );
    let flight = lines.first().expect("one flight's line");
    eprintln!("flight: {flight}");
    assert_eq!(flight["detect_correct_motor"], true, "{flight}");
    assert_eq!(
        flight["false_alarms"].as_array().map(Vec::len),
        Some(0),
        "{flight}"
    );
    assert_eq!(
        flight["daemon_faults"].as_array().map(Vec::len),
        Some(1),
        "a second verdict: {flight}"
    );
    // 32–48 ms measured; the bound leaves room for a loaded machine.
    let takeover_ms = flight["takeover_latency_ms"].as_f64().unwrap_or(f64::INFINITY);
    assert!(
        takeover_ms < 100.0,
        "PX4 in offboard {takeover_ms} ms after the verdict: {flight}"
    );
}
