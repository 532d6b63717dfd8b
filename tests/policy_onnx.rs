//! The daemon's ONNX Runtime path against the trainer's reference
//! (`propguard_train::onnx::PolicyFile::act`, the same weights evaluated in
//! Rust), and the refusals of models that do not fit. Skipped with a message
//! when ORT_DYLIB_PATH is unset.

mod common;

use std::path::{Path, PathBuf};

use propguard::policy::{ModelError, OnnxPolicy, PolicyModel};
use propguard_core::control::AttitudeError;
use propguard_core::motors::MotorHealth;
use propguard_core::Airframe;

fn ort() -> bool {
    if !common::ort_dylib_set() {
        return false;
    }
    propguard::policy::init_runtime(None).expect("ONNX Runtime");
    true
}

fn model(motors: usize) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("onnx/policy_{motors}.onnx"))
}

#[test]
fn onnx_runtime_matches_the_reference_forward_pass() {
    if !ort() {
        return;
    }
    for motors in [4, 3, 2] {
        let path = model(motors);
        let mut policy = OnnxPolicy::load(&path, motors, &Airframe::paper()).expect("load");
        let reference = propguard_train::onnx::PolicyFile::read(&path).expect("reference");
        let mut worst = 0.0f32;
        let mut seed = 12345u64;
        for _ in 0..200 {
            let mut obs = vec![0.0f32; reference.obs_mean.len()];
            for v in obs.iter_mut() {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *v = ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 4.0;
            }
            let mut got = vec![0.0f32; motors];
            policy.act(&obs, &mut got).expect("act");
            let want = reference.act(&obs);
            assert_eq!(want.len(), motors);
            for (a, b) in got.iter().zip(&want) {
                worst = worst.max((a - b).abs());
            }
        }
        eprintln!("policy_{motors}: max |ort − reference| = {worst:e}");
        assert!(worst <= 1e-5, "policy_{motors}: {worst}");
        // The daemon flies the inner loop the policy was trained with.
        let health = MotorHealth::from_mask(reference.meta("health_mask").unwrap().parse().unwrap()).unwrap();
        let trained = reference
            .action_map(&Airframe::paper(), health)
            .unwrap()
            .attitude_error;
        let flown = policy
            .info()
            .action_map(&Airframe::paper(), health)
            .unwrap()
            .attitude_error;
        assert_eq!(flown, trained, "policy_{motors}");
        // The two- and four-motor policies were trained on the tilt alone; the
        // three-motor one on the paper's rotation vector (the cards say why).
        let want = if motors == 3 {
            AttitudeError::RotationVector
        } else {
            AttitudeError::Tilt
        };
        assert_eq!(flown, want, "policy_{motors}");
    }
}

#[test]
fn the_daemon_refuses_a_telemetry_rate_its_policies_were_not_trained_at() {
    if !ort() {
        return;
    }
    let mut config = propguard::config::Config::for_airframe("paper").expect("config");
    config.models.dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx");
    // The daemon runs a policy once per attitude sample: at 50 Hz a policy
    // trained at 100 Hz would fly its PD inner loop and its own feedback at
    // half the rate it learned.
    config.link.stream_hz = 50.0;
    let Err(err) = propguard::build_supervisor(&config) else {
        panic!("a 50 Hz stream was accepted")
    };
    // Every policy present is loaded; the first checked is named.
    let err = err.to_string();
    assert!(
        err.contains("policy_4.onnx")
            && err.contains("`dt_s` is 0.01 s")
            && err.contains("link.stream_hz = 50"),
        "{err}"
    );
    // Detect-only loads no policy, but the residual detector is built for
    // 100 Hz samples and refuses 50 Hz too.
    config.supervisor.engage = propguard::config::EngageMode::Never;
    let err = propguard::build_supervisor(&config).err().map(|e| e.to_string());
    assert!(
        err.as_deref()
            .is_some_and(|e| e.contains("residual detector") && e.contains("link.stream_hz = 50")),
        "{err:?}"
    );
    config.supervisor.engage = propguard::config::EngageMode::OnFault;
    config.link.stream_hz = 100.0;
    assert!(propguard::build_supervisor(&config).is_ok());
}

#[test]
fn models_that_do_not_fit_are_refused_naming_the_field() {
    if !ort() {
        return;
    }
    let err = OnnxPolicy::load(&model(4), 3, &Airframe::paper()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Mismatch { field, .. } if field == "motors"),
        "{err}"
    );
    let err = OnnxPolicy::load(&model(3), 3, &Airframe::mueller2014()).unwrap_err();
    assert!(
        matches!(&err, ModelError::Mismatch { field, .. } if field == "airframe"),
        "{err}"
    );
    let err = OnnxPolicy::load(Path::new("/nonexistent/policy_3.onnx"), 3, &Airframe::paper()).unwrap_err();
    assert!(matches!(err, ModelError::File { .. }), "{err}");
    let garbage = std::env::temp_dir().join(format!("propguard-garbage-{}.onnx", std::process::id()));
    std::fs::write(&garbage, b"not a model").unwrap();
    let err = OnnxPolicy::load(&garbage, 3, &Airframe::paper()).unwrap_err();
    let _ = std::fs::remove_file(&garbage);
    assert!(matches!(err, ModelError::File { .. }), "{err}");

    // The control period is required: the committed policy_3, its `dt_s`
    // removed or not a period, is refused naming it.
    use propguard_train::onnx::{policy_metadata, policy_model, to_bytes, PolicyFile};
    use propguard_train::ppo::{PpoConfig, Trainer};
    let health = MotorHealth::ALL_WORKING.with_failed(propguard_core::motors::Motor::M1);
    let warm = PolicyFile::read(&model(3)).unwrap();
    let config = PpoConfig {
        history_steps: warm.history_steps(),
        ..PpoConfig::default()
    };
    let agent = Trainer::warm_start(&Airframe::paper(), health, config, 1, &warm)
        .unwrap()
        .agent;
    let meta = policy_metadata(&agent, &Airframe::paper(), health, "test", "test");
    assert!(meta.iter().any(|(k, v)| k == "dt_s" && v == "0.01"), "{meta:?}");
    let edited = std::env::temp_dir().join(format!("propguard-dt-{}.onnx", std::process::id()));
    for dt in [None, Some("0"), Some("fast")] {
        let meta: Vec<(String, String)> = meta
            .iter()
            .filter_map(|(k, v)| match (k.as_str(), dt) {
                ("dt_s", None) => None,
                ("dt_s", Some(d)) => Some((k.clone(), d.to_string())),
                _ => Some((k.clone(), v.clone())),
            })
            .collect();
        std::fs::write(&edited, to_bytes(&policy_model(&agent, &meta)).unwrap()).unwrap();
        let err = OnnxPolicy::load(&edited, 3, &Airframe::paper()).unwrap_err();
        assert!(
            matches!(&err, ModelError::Mismatch { field, .. } if field == "dt_s"),
            "{dt:?}: {err}"
        );
    }
    // Unedited, the same file loads.
    std::fs::write(&edited, to_bytes(&policy_model(&agent, &meta)).unwrap()).unwrap();
    let loaded = OnnxPolicy::load(&edited, 3, &Airframe::paper());
    let _ = std::fs::remove_file(&edited);
    assert_eq!(loaded.expect("the unedited file").info().dt_s, 0.01);
}

#[test]
fn the_daemon_runs_a_policy_with_memory_and_refuses_one_whose_input_disagrees_with_it() {
    if !ort() {
        return;
    }
    use propguard_train::onnx::{policy_metadata, policy_model, to_bytes, PolicyFile};
    use propguard_train::ppo::{PpoConfig, Trainer};
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(propguard_core::motors::Motor::M1);
    // A model with 2 past steps (from the trainer's export, as a trained one is written).
    let agent = Trainer::new(
        &airframe,
        health,
        PpoConfig {
            history_steps: 2,
            ..PpoConfig::default()
        },
        1,
    )
    .unwrap()
    .agent;
    let meta = policy_metadata(&agent, &airframe, health, "test", "test");
    let path = std::env::temp_dir().join(format!("propguard-memory-{}.onnx", std::process::id()));
    let write = |meta: &[(String, String)]| {
        std::fs::write(&path, to_bytes(&policy_model(&agent, meta)).unwrap()).unwrap()
    };
    write(&meta);
    let loaded = OnnxPolicy::load(&path, 3, &airframe);
    let reference = PolicyFile::read(&path).unwrap();
    let mut policy = loaded.expect("a v1h model loads");
    assert_eq!(policy.info().history_steps, 2);
    let width = policy.info().memory().input_len();
    assert_eq!(width, 18 + 2 * 6);
    let input: Vec<f32> = (0..width).map(|i| (0.37 * i as f32).sin()).collect();
    let mut got = vec![0.0f32; 3];
    policy.act(&input, &mut got).expect("act");
    let want = reference.act(&input);
    assert!(
        got.iter().zip(&want).all(|(a, b)| (a - b).abs() <= 1e-5),
        "{got:?} {want:?}"
    );
    // Its history edited: a count out of range, or one its input does not have.
    for (steps, field) in [
        ("17", "history_steps"),
        ("x", "history_steps"),
        ("3", "input"),
        ("0", "observation_layout"),
    ] {
        let edited: Vec<(String, String)> = meta
            .iter()
            .map(|(k, v)| match k.as_str() {
                "history_steps" => (k.clone(), steps.to_string()),
                _ => (k.clone(), v.clone()),
            })
            .collect();
        write(&edited);
        let err = OnnxPolicy::load(&path, 3, &airframe).unwrap_err();
        assert!(
            matches!(&err, ModelError::Mismatch { field: f, .. } if f == field),
            "history_steps = {steps}: {err}"
        );
    }
    let _ = std::fs::remove_file(&path);
}
