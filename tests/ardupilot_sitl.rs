//! PropGuard against ArduCopter SITL (quadrotor X): runs
//! `scripts/ardupilot-sitl.sh` when `ARDUPILOT_DIR` names an ArduPilot tree
//! with `build/sitl/bin/arducopter` built (see docs/ardupilot.md); skipped,
//! with a message, when it does not, so that CI on a bare machine stays green.
//!
//! `ardupilot_baseline_crashes`: ArduPilot alone (`BASELINE=1`), one hidden
//! motor failure in hover: the vehicle must hit the ground (this is what
//! PropGuard is there to prevent), and the report must carry the failure
//! time and impact time.
//!
//! `ardupilot_lua_bridge`: ardupilot/propguard_bridge.lua on the autopilot
//! takes SET_ACTUATOR_CONTROL_TARGET from the companion link: the motor
//! outputs follow it, bad messages are ignored, and ArduPilot gets its
//! motors back after the timeout.
//!
//! `ardupilot_daemon_detects`: the same failure with the daemon attached
//! (detect only, `--engage never`, unless `DAEMON_ARGS` is set): its
//! STATUSTEXT must name the failed motor, with no false alarm before.

use std::path::{Path, PathBuf};
use std::process::Command;

fn ardupilot_dir() -> Option<PathBuf> {
    let Some(dir) = std::env::var_os("ARDUPILOT_DIR") else {
        eprintln!("skipped: ARDUPILOT_DIR is not set (an ArduPilot tree with build/sitl built)");
        return None;
    };
    let dir = PathBuf::from(dir);
    if !dir.join("build/sitl/bin/arducopter").exists() {
        eprintln!("skipped: no build/sitl/bin/arducopter under ARDUPILOT_DIR");
        return None;
    }
    Some(dir)
}

/// Runs the script (the SITL ports are fixed: one run at a time) and returns its JSON lines.
fn run_script(name: &str, args: &[&str], envs: &[(&str, &str)]) -> Vec<serde_json::Value> {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::env::temp_dir().join(format!("propguard-ardupilot-{name}-{}", std::process::id()));
    let run = Command::new(root.join("scripts/ardupilot-sitl.sh"))
        .args(args)
        .env("OUT", &out)
        .env("PROPGUARD", env!("CARGO_BIN_EXE_propguard"))
        .envs(envs.iter().copied())
        .output()
        .expect("run scripts/ardupilot-sitl.sh");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "ardupilot-sitl.sh failed: {}\n{stdout}\n{}",
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    assert_eq!(
        lines.len(),
        args.len() + 1,
        "one line per run and a summary:\n{stdout}"
    );
    eprintln!("summary: {}", lines[args.len()]);
    lines
}

#[test]
fn ardupilot_baseline_crashes() {
    if ardupilot_dir().is_none() {
        return;
    }
    let lines = run_script("baseline", &["fail:1:5"], &[("BASELINE", "1"), ("POST_S", "8")]);
    let run = &lines[0];
    assert!(run.get("error").is_none(), "mission failed: {run}");
    assert_eq!(run["FRAME_TYPE"].as_f64(), Some(1.0), "Quad-X frame: {run}");
    assert!(run["fail_t_s"].as_f64().is_some(), "no failure time: {run}");
    let tti = run["time_to_impact_s"].as_f64();
    assert!(
        tti.is_some_and(|t| t > 0.3 && t < 5.0),
        "ArduPilot alone should crash within seconds of losing a motor: {run}"
    );
    assert_eq!(run["survived"].as_bool(), Some(false), "{run}");
}

#[test]
fn ardupilot_lua_bridge() {
    if ardupilot_dir().is_none() {
        return;
    }
    let lines = run_script("bridge", &["bridge"], &[]);
    let bridge = &lines[0]["bridge"];
    assert_eq!(bridge["pass"].as_bool(), Some(true), "bridge checks: {bridge}");
}

#[test]
fn ardupilot_daemon_detects() {
    if ardupilot_dir().is_none() {
        return;
    }
    // Detect only unless DAEMON_ARGS says otherwise: no recovery policy is
    // trained for the ardupilot_quadx airframe yet.
    let args = std::env::var("DAEMON_ARGS").unwrap_or_else(|_| "--engage never".into());
    let lines = run_script("daemon", &["fail:1:10"], &[("DAEMON_ARGS", &args)]);
    let run = &lines[0];
    assert!(run.get("error").is_none(), "mission failed: {run}");
    assert!(
        run["false_alarms"].as_array().is_some_and(|a| a.is_empty()),
        "{run}"
    );
    assert!(
        run["detect_t_s"].as_f64().is_some(),
        "the daemon did not report the lost motor: {run}"
    );
    assert_eq!(run["detect_correct_motor"].as_bool(), Some(true), "{run}");
    let latency = run["detect_latency_ms"].as_f64().unwrap_or(f64::MAX);
    assert!(latency < 500.0, "detected {latency} ms after the failure: {run}");
}
