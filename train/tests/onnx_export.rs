//! ONNX export: the exported graph computes what the trainer's network
//! computes. This test checks the Rust side (the graph's constants read back
//! and evaluated in the graph's order) and leaves inputs and expected outputs
//! in `target/onnx-check/` for tests/python/test_onnx_models.py, which runs
//! the same files through ONNX Runtime.

use std::path::{Path, PathBuf};

use propguard_core::control::AttitudeError;
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::observation::input_len;
use propguard_core::Airframe;
use propguard_train::onnx::{policy_metadata, policy_model, to_bytes, PolicyFile};
use propguard_train::ppo::{Agent, PpoConfig, Trainer};
use rand::{Rng, SeedableRng};

fn check_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/onnx-check");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `rows` random policy inputs of `width` values.
fn random_observations(rows: usize, width: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..rows * width).map(|_| rng.gen_range(-3.0..3.0)).collect()
}

fn write_reference(dir: &Path, name: &str, file: &PolicyFile, model: &Path, obs: &[f32], expected: &[f32]) {
    let width = file.obs_mean.len();
    let json = serde_json::json!({
        "model": model.canonicalize().unwrap(),
        "obs": obs,
        "rows": obs.len() / width,
        "width": width,
        "history_steps": file.history_steps(),
        "outputs": file.mlp.outputs(),
        "expected": expected,
        "tolerance": 1e-5,
    });
    std::fs::write(dir.join(format!("{name}.json")), json.to_string()).unwrap();
}

/// A run of a few seconds: `epochs` passes over 32 vehicles × 64 steps.
fn small_config(epochs: usize) -> PpoConfig {
    PpoConfig {
        envs: 32,
        rollout_steps: 64,
        minibatch: 1024,
        epochs,
        total_steps: 4096,
        ..PpoConfig::default()
    }
}

#[test]
fn exported_policy_equals_the_trainers_network() {
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(Motor::M3);
    // A few seconds of real training, so the weights and normalization are not trivial.
    let mut trainer = Trainer::new(&airframe, health, small_config(2), 5).unwrap();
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

    let obs = random_observations(64, 18, 9);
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
    write_reference(&dir, "smoke_policy_3", &file, &path, &obs, &want);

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
    // onnx/policy_*.onnx and the per-airframe folders' (onnx/<airframe>/policy_*.onnx).
    let mut paths = Vec::new();
    for entry in std::fs::read_dir(&onnx_dir).unwrap() {
        let path = entry.unwrap().path();
        match path.is_dir() {
            true => paths.extend(std::fs::read_dir(&path).unwrap().map(|e| e.unwrap().path())),
            false => paths.push(path),
        }
    }
    for path in paths {
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        if !stem.starts_with("policy_") || path.extension().is_none_or(|e| e != "onnx") {
            continue;
        }
        let folder = path
            .parent()
            .unwrap()
            .file_name()
            .unwrap()
            .to_string_lossy()
            .to_string();
        let name = match folder.as_str() {
            "onnx" => stem,
            airframe => format!("{airframe}_{stem}"),
        };
        let file = PolicyFile::read(&path).unwrap();
        assert_eq!(file.meta("kind"), Some("policy"), "{name}");
        let motors: usize = file.meta("motors").unwrap().parse().unwrap();
        assert_eq!(file.mlp.outputs(), motors, "{name}");
        let obs = random_observations(32, file.obs_mean.len(), 11);
        let expected = file.act(&obs);
        assert!(expected.iter().all(|v| v.is_finite()), "{name}");
        write_reference(&dir, &name, &file, &path, &obs, &expected);
    }
}

#[test]
fn a_warm_start_from_an_exported_policy_flies_that_policy_and_goes_on_training() {
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/policy_3.onnx");
    let warm = PolicyFile::read(&path).unwrap();
    let config = PpoConfig {
        history_steps: warm.history_steps(),
        ..small_config(1)
    };
    let scale = warm.action_map(&airframe, health).unwrap().action_scale_n;
    let mut trainer = Trainer::warm_start(&airframe, health, config, 3, &warm).unwrap();
    let obs = random_observations(32, warm.obs_mean.len(), 4);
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
    let same_history = PpoConfig {
        history_steps: warm.history_steps(),
        ..PpoConfig::default()
    };
    let err = Trainer::warm_start(&airframe, two, same_history, 3, &warm).unwrap_err();
    assert!(err.to_string().contains("layers"), "{err}");
    // A policy with memory does not start a memoryless one.
    if warm.history_steps() > 0 {
        let err = Trainer::warm_start(&airframe, health, PpoConfig::default(), 3, &warm).unwrap_err();
        assert!(err.to_string().contains("past steps"), "{err}");
        // It starts one with a longer memory, which acts as it did whatever the older steps.
        let (short, long) = (warm.history_steps(), warm.history_steps() + 2);
        let longer = PpoConfig {
            history_steps: long,
            ..small_config(1)
        };
        let t = Trainer::warm_start(&airframe, health, longer, 3, &warm).unwrap();
        let (w_short, w_long) = (input_len(short, 3), input_len(long, 3));
        assert_eq!(t.agent.policy.sizes[0], w_long);
        let older = random_observations(32, w_long - w_short, 5);
        let input: Vec<f32> = obs
            .chunks(w_short)
            .zip(older.chunks(w_long - w_short))
            .flat_map(|(a, b)| a.iter().chain(b).copied())
            .collect();
        assert!(
            worst(&t.agent.act(&input), &want) < 1e-4,
            "acts as the shorter memory did"
        );
    }

    // A warm start goes on flying the inner loop its model was trained with.
    let warm_2 =
        PolicyFile::read(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/policy_2.onnx")).unwrap();
    let config_2 = PpoConfig {
        history_steps: warm_2.history_steps(),
        ..PpoConfig::default()
    };
    let t = Trainer::warm_start(&airframe, two, config_2, 3, &warm_2).unwrap();
    assert_eq!(t.agent.attitude_error, AttitudeError::Tilt);
    assert_eq!(t.config.attitude_error, AttitudeError::Tilt);
    assert_eq!(trainer.agent.attitude_error, AttitudeError::RotationVector);
}

#[test]
fn a_memoryless_policy_starts_a_policy_with_memory_that_flies_as_it_did_and_exports_as_v1h() {
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
    let small = small_config(1);
    // A memoryless (layout v1) policy, trained a little so that its weights are not trivial.
    let mut v1 = Trainer::new(&airframe, health, small.clone(), 8).unwrap();
    v1.step(0.0);
    let meta = policy_metadata(&v1.agent, &airframe, health, "test", "test");
    let dir = check_dir();
    let v1_path = dir.join("smoke_policy_3_memoryless.onnx");
    std::fs::write(&v1_path, to_bytes(&policy_model(&v1.agent, &meta)).unwrap()).unwrap();
    let from_v1 = PolicyFile::read(&v1_path).unwrap();
    assert_eq!(from_v1.history_steps(), 0);
    let config = PpoConfig {
        history_steps: 3,
        vehicle_envelope: Some(propguard_core::envelope::Envelope::DESIGN),
        ..small
    };
    let width = propguard_core::observation::input_len(3, 3);
    assert_eq!(width, 18 + 3 * 6);
    let mut trainer = Trainer::warm_start(&airframe, health, config, 3, &from_v1).unwrap();
    assert_eq!(trainer.agent.policy.sizes[0], width);
    // Whatever the past, it acts as the memoryless policy did on the present.
    let present = random_observations(16, 18, 21);
    let past = random_observations(16, width - 18, 22);
    let input: Vec<f32> = present
        .chunks(18)
        .zip(past.chunks(width - 18))
        .flat_map(|(a, b)| a.iter().chain(b).copied())
        .collect();
    let worst = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(worst(&trainer.agent.act(&input), &from_v1.act(&present)) < 1e-5);
    // Training goes on with inputs of the new width (the environment keeps the memory).
    trainer.step(0.0);
    let meta = policy_metadata(&trainer.agent, &airframe, health, "test", "test");
    let path = dir.join("smoke_policy_3_history.onnx");
    std::fs::write(&path, to_bytes(&policy_model(&trainer.agent, &meta)).unwrap()).unwrap();
    let file = PolicyFile::read(&path).unwrap();
    assert_eq!(file.meta("observation_layout"), Some("v1h"));
    assert_eq!(file.history_steps(), 3);
    assert_eq!(file.info(&path).unwrap().history_steps, 3);
    // The envelope it was trained across travels with it.
    let envelope: propguard_core::envelope::Envelope =
        serde_json::from_str(file.meta("vehicle_envelope").expect("vehicle_envelope")).unwrap();
    assert_eq!(envelope, propguard_core::envelope::Envelope::DESIGN);
    assert_eq!(
        from_v1.meta("vehicle_envelope"),
        None,
        "trained on the airframe alone"
    );
    let got = file.act(&input);
    assert!(worst(&got, &trainer.agent.act(&input)) < 1e-5);
    write_reference(&dir, "smoke_policy_3_history", &file, &path, &input, &got);
    // A model whose width disagrees with its history is refused, naming both.
    let mut lying = file.clone();
    lying.metadata.retain(|(k, _)| k != "history_steps");
    lying.metadata.push(("history_steps".into(), "2".into()));
    let err = lying.info(&path).unwrap_err().to_string();
    assert!(err.contains("2 past steps"), "{err}");
}
