//! The detection campaign through its library entry point (the same one
//! `propguard-train eval detection` calls; this is another way to run it):
//!
//! ```text
//! DETECTION_ARGS="--flights 1000 --healthy-hours 10 --seed 2001 --out out/detection_4to3.json" \
//!   cargo test --release -p propguard-train --test detector_eval -- --ignored --nocapture
//! ```
//! The default test run flies a tiny campaign to check that everything fits together.

use clap::Parser;
use propguard_train::detection::{run_detection_eval, DetectionArgs};

#[derive(Debug, Parser)]
struct Cli {
    #[command(flatten)]
    args: DetectionArgs,
}

fn parse(line: &str) -> DetectionArgs {
    let argv = std::iter::once("detection").chain(line.split_whitespace());
    Cli::try_parse_from(argv).expect("arguments").args
}

#[test]
fn a_tiny_campaign_runs_and_writes_its_json() {
    let dir = std::env::temp_dir().join(format!("propguard-detection-{}", std::process::id()));
    let out = dir.join("d.json");
    let args = parse(&format!(
        "--flights 6 --healthy-hours 0.02 --calibration-flights 6 --calibration-hours 0.02 \
         --identification-flights 2 --seed 5 --quiet --out {}",
        out.display()
    ));
    run_detection_eval(&args).unwrap();
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for key in [
        "latency_s",
        "misses",
        "wrong_motor",
        "false_alarms",
        "healthy_hours",
        "false_alarms_per_hour",
        "window_accuracy",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert!(v["healthy_hours"].as_f64().unwrap() > 0.02);
    // Every false alarm is listed with its flight, so it can be flown again.
    let listed = v["false_alarm_flights"].as_array().expect("false_alarm_flights");
    assert_eq!(listed.len() as u64, v["false_alarms"].as_u64().unwrap(), "{v}");
    for alarm in listed {
        assert!(
            alarm["flight"].as_u64().is_some() && alarm["t_s"].as_f64().is_some(),
            "{alarm}"
        );
        assert!((1..=4).contains(&alarm["motor"].as_u64().unwrap()), "{alarm}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unavailable_detectors_and_regimes_are_clear_errors() {
    let err = run_detection_eval(&parse(
        "--detector lstm --detector-model /nonexistent/d.onnx --flights 1",
    ))
    .unwrap_err();
    let err = format!("{err:#}");
    assert!(
        err.contains("needs a detector model") && err.contains("/nonexistent/d.onnx"),
        "{err}"
    );
    let err = run_detection_eval(&parse("--stage 3to2 --regime fc --flights 1"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("cannot fly on three motors"), "{err}");
    for line in [
        "--setpoints gcs --regime policy --flights 1",
        "--setpoints gcs --paper-step --flights 1",
        "--setpoints soak --regime policy --flights 1",
    ] {
        let err = run_detection_eval(&parse(line)).unwrap_err().to_string();
        let name = line.split(' ').nth(1).unwrap();
        assert!(err.contains(&format!("--setpoints {name}")), "{line}: {err}");
    }
    let err = run_detection_eval(&parse("--seed 3 --calibration-seed 3 --flights 1"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("differ"), "{err}");
    let err = run_detection_eval(&parse("--tail-rate-per-h=-0.5 --flights 1"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("--tail-rate-per-h"), "{err}");
}

/// The full campaign; arguments from `DETECTION_ARGS`.
#[test]
#[ignore]
fn campaign_from_env() {
    let line = std::env::var("DETECTION_ARGS").unwrap_or_else(|_| "--flights 1000 --healthy-hours 10".into());
    run_detection_eval(&parse(&line)).unwrap();
}
