//! ONNX export: the exported graph computes what the trainer's network
//! computes. This test checks the Rust side (the graph's constants read back
//! and evaluated in the graph's order) and leaves inputs and expected outputs
//! in `target/onnx-check/` for tests/python/test_onnx_models.py, which runs
//! the same files through ONNX Runtime.

use std::path::{Path, PathBuf};

use propguard_core::control::AttitudeError;
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::Airframe;
use propguard_train::onnx::{policy_metadata, policy_model, to_bytes, PolicyFile};
use propguard_train::ppo::{Agent, PpoConfig, Trainer};
use rand::{Rng, SeedableRng};

fn check_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/onnx-check");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn random_observations(rows: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..rows * 18).map(|_| rng.gen_range(-3.0..3.0)).collect()
}

fn write_reference(dir: &Path, name: &str, model: &Path, obs: &[f32], expected: &[f32], outputs: usize) {
    let json = serde_json::json!({
        "model": model.canonicalize().unwrap(),
        "obs": obs,
        "rows": obs.len() / 18,
        "outputs": outputs,
        "expected": expected,
        "tolerance": 1e-5,
    });
    std::fs::write(dir.join(format!("{name}.json")), json.to_string()).unwrap();
}

#[test]
fn exported_policy_equals_the_trainers_network() {
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(Motor::M3);
    // A few seconds of real training, so the weights and normalization are not trivial.
    let config = PpoConfig {
        envs: 32,
        rollout_steps: 64,
        minibatch: 1024,
        epochs: 2,
        total_steps: 4096,
        ..PpoConfig::default()
    };
    let mut trainer = Trainer::new(&airframe, health, config, 5).unwrap();
    for _ in 0..2 {
        trainer.step(0.0);
    }
    let agent = &trainer.agent;
    assert!(agent.norm.count > 1.0, "normalization was fitted");
    let meta = policy_metadata(agent, &airframe, health, "test", "test");
    let model = policy_model(agent, &meta);
    let dir = check_dir();
    let path = dir.join("smoke_policy_3.onnx");
    std::fs::write(&path, to_bytes(&model).unwrap()).unwrap();

    let obs = random_observations(64, 9);
    let want = agent.act(&obs);
    let file = PolicyFile::read(&path).unwrap();
    assert_eq!(file.meta("kind"), Some("policy"));
    assert_eq!(file.meta("observation_layout"), Some("v1"));
    assert_eq!(file.meta("motors"), Some("3"));
    assert_eq!(file.meta("failed_motors"), Some("3"));
    let got = file.act(&obs);
    assert_eq!(got.len(), 64 * 3);
    let worst = want
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "worst difference {worst}");
    write_reference(&dir, "smoke_policy_3", &path, &obs, &want, 3);

    // The paper's inner loop is the default and is not written; another is,
    // and the model flies it wherever it is loaded.
    assert_eq!(file.meta("pd_attitude_error"), None);
    let flown = |file: &PolicyFile| file.action_map(&airframe, health).unwrap().attitude_error;
    assert_eq!(flown(&file), AttitudeError::RotationVector);
    let tilt = Agent {
        attitude_error: AttitudeError::Tilt,
        ..agent.clone()
    };
    let meta = policy_metadata(&tilt, &airframe, health, "test", "test");
    let tilt_path = dir.join("smoke_policy_3_tilt.onnx");
    std::fs::write(&tilt_path, to_bytes(&policy_model(&tilt, &meta)).unwrap()).unwrap();
    let tilt_file = PolicyFile::read(&tilt_path).unwrap();
    assert_eq!(tilt_file.meta("pd_attitude_error"), Some("tilt"));
    assert_eq!(flown(&tilt_file), AttitudeError::Tilt);
}

#[test]
fn committed_policies_parse_and_leave_references_for_onnx_runtime() {
    let onnx_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx");
    let dir = check_dir();
    for entry in std::fs::read_dir(&onnx_dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().to_string();
        if !name.starts_with("policy_") || path.extension().is_none_or(|e| e != "onnx") {
            continue;
        }
        let file = PolicyFile::read(&path).unwrap();
        assert_eq!(file.meta("kind"), Some("policy"), "{name}");
        let motors: usize = file.meta("motors").unwrap().parse().unwrap();
        assert_eq!(file.mlp.outputs(), motors, "{name}");
        let obs = random_observations(32, 11);
        let expected = file.act(&obs);
        assert!(expected.iter().all(|v| v.is_finite()), "{name}");
        write_reference(&dir, &name, &path, &obs, &expected, motors);
    }
}

#[test]
fn a_warm_start_from_an_exported_policy_flies_that_policy_and_goes_on_training() {
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/policy_3.onnx");
    let warm = PolicyFile::read(&path).unwrap();
    let config = PpoConfig {
        envs: 32,
        rollout_steps: 64,
        minibatch: 1024,
        epochs: 1,
        total_steps: 4096,
        ..PpoConfig::default()
    };
    let scale = warm.action_map(&airframe, health).unwrap().action_scale_n;
    let mut trainer = Trainer::warm_start(&airframe, health, config, 3, &warm).unwrap();
    let obs = random_observations(32, 4);
    let want = warm.act(&obs);
    let worst = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(
        worst(&trainer.agent.act(&obs), &want) < 1e-4,
        "starts as the exported policy"
    );
    assert_eq!(trainer.agent.action_scale_n, Some(scale));
    assert_eq!(trainer.max_angle_deg, 180.0, "the curriculum starts at its end");
    trainer.step(0.0);
    let moved = worst(&trainer.agent.act(&obs), &want);
    assert!(
        moved > 0.0 && moved < 0.5,
        "one update moves it a little: {moved}"
    );
    // A policy for another motor count is refused, not truncated.
    let two = MotorHealth::ALL_WORKING
        .with_failed(Motor::M1)
        .with_failed(Motor::M2);
    assert!(Trainer::warm_start(&airframe, two, PpoConfig::default(), 3, &warm).is_err());

    // A warm start goes on flying the inner loop its model was trained with.
    let warm_2 =
        PolicyFile::read(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/policy_2.onnx")).unwrap();
    let t = Trainer::warm_start(&airframe, two, PpoConfig::default(), 3, &warm_2).unwrap();
    assert_eq!(t.agent.attitude_error, AttitudeError::Tilt);
    assert_eq!(t.config.attitude_error, AttitudeError::Tilt);
    assert_eq!(trainer.agent.attitude_error, AttitudeError::RotationVector);
}
