//! The daemon's ONNX Runtime path for the LSTM detectors against the
//! trainer's network (the same weights evaluated in Rust), the refusals of
//! models that do not fit, and the per-tick inference cost (printed).
//! Skipped with a message when ORT_DYLIB_PATH is unset.

mod common;

use std::path::{Path, PathBuf};
use std::time::Instant;

use propguard::detector_model::OnnxDetector;
use propguard::policy::ModelError;
use propguard_core::detect::WindowClassifier;
use propguard_core::Airframe;
use propguard_train::lstm::{LstmClassifier, LstmShape};
use rand::{Rng, SeedableRng};

fn ort() -> bool {
    if !common::ort_dylib_set() {
        return false;
    }
    propguard::policy::init_runtime(None).expect("ONNX Runtime");
    true
}

fn export(name: &str, stage: &str, net: &LstmClassifier, steps: usize, layout: &str) -> PathBuf {
    export_with(
        name,
        net,
        steps,
        &[("stage", stage), ("observation_layout", layout), ("dt_s", "0.01")],
    )
}

/// A detector file with the common metadata and `fields`.
fn export_with(name: &str, net: &LstmClassifier, steps: usize, fields: &[(&str, &str)]) -> PathBuf {
    let meta: Vec<(String, String)> = [
        ("kind", "detector"),
        ("airframe", "paper"),
        ("debounce_threshold", "3.5"),
        ("debounce_ticks", "2"),
    ]
    .iter()
    .chain(fields)
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .chain([("window_steps".to_string(), steps.to_string())])
    .collect();
    let model = propguard_train::onnx::detector_model(net, steps, &meta);
    let dir = std::env::temp_dir().join(format!("propguard-det-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{name}.onnx"));
    std::fs::write(&path, propguard_train::onnx::to_bytes(&model).unwrap()).unwrap();
    path
}

fn worst_difference(det: &mut OnnxDetector, net: &LstmClassifier, steps: usize, rng: &mut impl Rng) -> f32 {
    let width = net.shape.inputs;
    let mut worst = 0.0f32;
    for _ in 0..20 {
        let window: Vec<f32> = (0..steps * width).map(|_| rng.gen_range(-1.5..1.5)).collect();
        let mut got = vec![0.0; net.shape.classes];
        det.logits(&window, &mut got).unwrap();
        // Batch 1: time-major equals row-major.
        let want = net.logits_batch(&window, 1, steps);
        for (a, b) in got.iter().zip(&want) {
            worst = worst.max((a - b).abs());
        }
    }
    worst
}

#[test]
fn onnx_runtime_matches_the_trainers_lstm() {
    if !ort() {
        return;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for (stage, classes, steps, hidden, layout, inputs) in [
        ("4to3", 5, 100, vec![96, 64], "v1+motor_commands", 22),
        ("3to2", 2, 200, vec![96, 32], "v1", 18),
    ] {
        let shape = LstmShape {
            inputs,
            hidden,
            classes,
        };
        let mut net = LstmClassifier::new(shape, &mut rng);
        net.input_mean = (0..inputs).map(|_| rng.gen_range(-0.5..0.5)).collect();
        net.input_std = (0..inputs).map(|_| rng.gen_range(0.3..2.0)).collect();
        let path = export(&format!("det_{stage}"), stage, &net, steps, layout);
        let mut det = OnnxDetector::load(&path, stage, &Airframe::paper()).expect("load");
        assert_eq!(det.info().steps, steps);
        assert_eq!(det.info().debounce.ticks, 2);
        let worst = worst_difference(&mut det, &net, steps, &mut rng);
        eprintln!("detector {stage}: max |ort − trainer| = {worst:e}");
        assert!(worst <= 1e-5, "{stage}: {worst}");
    }
}

#[test]
fn committed_detectors_match_the_trainer_and_their_inference_cost_is_printed() {
    if !ort() {
        return;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    for stage in ["4to3", "3to2"] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("onnx/detector_{stage}.onnx"));
        if !path.exists() {
            eprintln!("{}: not committed yet", path.display());
            continue;
        }
        let reference = propguard_train::onnx::DetectorFile::read(&path).unwrap();
        let mut det = OnnxDetector::load(&path, stage, &Airframe::paper()).expect("load");
        let worst = worst_difference(&mut det, &reference.net, reference.steps, &mut rng);
        assert!(worst <= 1e-5, "{stage}: {worst}");
        let window: Vec<f32> = (0..reference.steps * reference.net.shape.inputs)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let mut logits = vec![0.0; reference.net.shape.classes];
        let mut us: Vec<f64> = (0..300)
            .map(|_| {
                let t = Instant::now();
                det.logits(&window, &mut logits).unwrap();
                t.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        us.sort_by(f64::total_cmp);
        eprintln!(
            "detector_{stage}: max |ort − trainer| = {worst:e}; inference batch 1, one thread: p50 {:.0} µs, p99 {:.0} µs",
            us[us.len() / 2],
            us[us.len() * 99 / 100]
        );
    }
}

#[test]
fn detectors_that_do_not_fit_are_refused_naming_the_field() {
    if !ort() {
        return;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let net = LstmClassifier::new(
        LstmShape {
            inputs: 22,
            hidden: vec![4, 3],
            classes: 5,
        },
        &mut rng,
    );
    let path = export("small", "4to3", &net, 10, "v1+motor_commands");
    let err = OnnxDetector::load(&path, "3to2", &Airframe::paper()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Mismatch { field, .. } if field == "stage"),
        "{err}"
    );
    let err = OnnxDetector::load(&path, "4to3", &Airframe::mueller2014()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Mismatch { field, .. } if field == "airframe"),
        "{err}"
    );
    let bad = export("bad_layout", "4to3", &net, 10, "v7");
    let err = OnnxDetector::load(&bad, "4to3", &Airframe::paper()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Mismatch { field, .. } if field == "observation_layout"),
        "{err}"
    );
    // The tick period the rows were recorded at is part of the contract.
    for (name, dt) in [("no_dt", None), ("zero_dt", Some("0")), ("word_dt", Some("fast"))] {
        let mut fields = vec![("stage", "4to3"), ("observation_layout", "v1+motor_commands")];
        fields.extend(dt.map(|d| ("dt_s", d)));
        let file = export_with(name, &net, 10, &fields);
        let err = OnnxDetector::load(&file, "4to3", &Airframe::paper()).unwrap_err();
        assert!(
            matches!(&err, ModelError::Mismatch { field, .. } if field == "dt_s"),
            "{err}"
        );
    }
    // A v1 layout on a 22-input graph: the input shape does not fit.
    let wrong = export("wrong_width", "4to3", &net, 10, "v1");
    let err = OnnxDetector::load(&wrong, "4to3", &Airframe::paper()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Mismatch { field, .. } if field == "input"),
        "{err}"
    );
    let err = OnnxDetector::load(
        Path::new("/nonexistent/detector.onnx"),
        "4to3",
        &Airframe::paper(),
    )
    .unwrap_err();
    assert!(matches!(err, ModelError::File { .. }), "{err}");
}

#[test]
fn bench_per_model_times_every_committed_policy_and_detector() {
    if !ort() {
        return;
    }
    let args = propguard::bench::BenchArgs {
        ticks: 30,
        models: Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx"),
        ort_lib: None,
        out: None,
        detector: propguard::config::DetectorKind::Residual,
        no_identify: false,
        per_model: true,
        motors: 4,
        controller: propguard::config::Controller::Ppo,
    };
    let json = propguard::bench::run(&args).unwrap();
    assert_eq!(json["runs"], 30);
    let times = json["inference_us"].as_object().unwrap();
    let names: Vec<&str> = times.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        [
            "detector_3to2.onnx",
            "detector_4to3.onnx",
            "policy_2.onnx",
            "policy_3.onnx",
            "policy_4.onnx"
        ]
    );
    for (name, q) in times {
        let (p50, p99) = (q["p50"].as_f64().unwrap(), q["p99"].as_f64().unwrap());
        assert!(
            p50 > 0.0 && p50 <= p99 && p99 <= q["max"].as_f64().unwrap(),
            "{name}: {q}"
        );
    }
    // A folder without the models is a clear error naming the file.
    let empty = std::env::temp_dir().join(format!("propguard-bench-empty-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let err = propguard::bench::run(&propguard::bench::BenchArgs {
        models: empty.clone(),
        ..args.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("policy_4.onnx"), "{err}");
    let _ = std::fs::remove_dir_all(&empty);
    // The tick flown by each controller on two motors, and a refusal for
    // the model-based controller on four.
    for controller in [
        propguard::config::Controller::Ppo,
        propguard::config::Controller::ModelBased,
    ] {
        let json = propguard::bench::run(&propguard::bench::BenchArgs {
            ticks: 300,
            per_model: false,
            motors: 2,
            controller,
            ..args.clone()
        })
        .unwrap();
        assert_eq!(json["controller"], controller.name());
        assert_eq!(json["ticks"], 300);
        assert!(json["tick_us"]["p99"].as_f64().unwrap() > 0.0, "{json}");
    }
    let err = propguard::bench::run(&propguard::bench::BenchArgs {
        per_model: false,
        controller: propguard::config::Controller::ModelBased,
        ..args
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("--motors 3|2"), "{err}");
}

#[test]
fn the_daemon_refuses_a_telemetry_rate_its_detectors_were_not_trained_at() {
    if !ort() {
        return;
    }
    let mut config = propguard::config::Config::for_airframe("paper").expect("config");
    config.models.dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx");
    config.supervisor.detector = propguard::config::DetectorKind::Lstm;
    // Detect-only: no policy is loaded, so the detector's own check speaks
    // (tests/policy_onnx.rs has the policies').
    config.supervisor.engage = propguard::config::EngageMode::Never;
    // One window row per attitude sample: at 50 Hz a 100-row window would span 2 s, not 1.
    config.link.stream_hz = 50.0;
    let Err(err) = propguard::build_supervisor(&config) else {
        panic!("a 50 Hz stream was accepted")
    };
    let err = err.to_string();
    assert!(
        err.contains("detector_4to3.onnx") && err.contains("link.stream_hz") && err.contains("0.01 s"),
        "{err}"
    );
    config.link.stream_hz = 100.0;
    assert!(propguard::build_supervisor(&config).is_ok());
}
