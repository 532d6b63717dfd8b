//! Fuzzing the ONNX model loader (issue #9, part 1), target `onnx_models`:
//! the committed models bit-flipped, truncated, overwritten, zeroed,
//! replaced and spliced, and loaded as the wrong kind. Invariants: no
//! panic, no hang, and either `ModelError::{File, Mismatch}` naming the
//! file or a model whose outputs are finite (or an `Inference` error) —
//! a model file is the one input the daemon trusts to fly, so a bad one
//! must be refused at start-up, not in the air. Needs ONNX Runtime
//! (ORT_DYLIB_PATH); skipped with a message without it.
//!
//! Budget and regressions: see `tests/common/fuzz/mod.rs`.

mod common;
#[path = "common/fuzz/mod.rs"]
mod fuzz;

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use fuzz::{budget, fuzz, long_budget, onnx_dir, ort, wild_f32, Outcome};
use propguard::policy::{ModelError, PolicyModel};
use propguard_core::observation::LAYOUT_V1_LEN;
use propguard_core::Airframe;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

/// Cases: (default run, long run).
const ONNX_MODELS: (u32, u32) = (128, 10_000);

// ================================================================ target: the ONNX model loader

const MODEL_FILES: [&str; 5] = [
    "policy_4.onnx",
    "policy_3.onnx",
    "policy_2.onnx",
    "detector_4to3.onnx",
    "detector_3to2.onnx",
];

/// What a file is loaded as.
#[derive(Debug, Clone, Copy)]
enum Kind {
    Policy(usize),
    Detector(&'static str),
}

const KINDS: [Kind; 5] = [
    Kind::Policy(4),
    Kind::Policy(3),
    Kind::Policy(2),
    Kind::Detector("4to3"),
    Kind::Detector("3to2"),
];

#[derive(Debug, Clone)]
enum Corruption {
    Intact,
    Flips(Vec<(usize, u8)>),
    Truncate(usize),
    Overwrite(usize, Vec<u8>),
    Zero(usize, usize),
    Random(Vec<u8>),
    Splice { other: usize, at: usize, from: usize },
}

#[derive(Debug, Clone)]
struct ModelCase {
    file: usize,
    kind: usize,
    corruption: Corruption,
    input: Vec<f32>,
}

fn model_case() -> impl Strategy<Value = ModelCase> {
    let corruption = prop_oneof![
        1 => Just(Corruption::Intact),
        5 => prop::collection::vec((any::<usize>(), 1u8..=255), 1..8).prop_map(Corruption::Flips),
        2 => any::<usize>().prop_map(Corruption::Truncate),
        2 => (any::<usize>(), prop::collection::vec(any::<u8>(), 1..64)).prop_map(|(a, b)| Corruption::Overwrite(a, b)),
        1 => (any::<usize>(), 1usize..4096).prop_map(|(a, n)| Corruption::Zero(a, n)),
        1 => prop::collection::vec(any::<u8>(), 0..2048).prop_map(Corruption::Random),
        1 => (0usize..5, any::<usize>(), any::<usize>()).prop_map(|(other, at, from)| Corruption::Splice { other, at, from }),
    ];
    // Mostly its own kind (so corruption, not the kind, is what is refused).
    (
        0usize..5,
        prop::option::weighted(0.3, 0usize..5),
        corruption,
        prop::collection::vec(wild_f32(), 18),
    )
        .prop_map(|(file, kind, corruption, input)| ModelCase {
            file,
            kind: kind.unwrap_or(file),
            corruption,
            input,
        })
}

fn corrupt(models: &[Vec<u8>], c: &ModelCase) -> Vec<u8> {
    let mut b = models[c.file].clone();
    let n = b.len();
    match &c.corruption {
        Corruption::Intact => {}
        Corruption::Flips(f) => {
            for &(at, x) in f {
                b[at % n] ^= x;
            }
        }
        Corruption::Truncate(at) => b.truncate(at % n),
        Corruption::Overwrite(at, bytes) => {
            for (i, v) in bytes.iter().enumerate() {
                if let Some(d) = b.get_mut((at % n) + i) {
                    *d = *v;
                }
            }
        }
        Corruption::Zero(at, len) => {
            let a = at % n;
            b[a..(a + len).min(n)].fill(0);
        }
        Corruption::Random(r) => b = r.clone(),
        Corruption::Splice { other, at, from } => {
            let o = &models[*other];
            b.truncate(at % n);
            b.extend_from_slice(&o[from % o.len()..]);
        }
    }
    b
}

/// Load `path` as `kind`; a loaded model is run once on `input`.
fn load_checked(path: &Path, kind: Kind, input: &[f32]) -> Result<bool, TestCaseError> {
    use propguard::detector_model::OnnxDetector;
    use propguard::policy::OnnxPolicy;
    use propguard_core::detect::WindowClassifier;
    let airframe = Airframe::paper();
    let refused = |e: ModelError| -> Result<bool, TestCaseError> {
        prop_assert!(
            matches!(e, ModelError::File { .. } | ModelError::Mismatch { .. }),
            "a load failed with {e:?}"
        );
        prop_assert!(e.to_string().contains(&path.display().to_string()), "{e}");
        Ok(false)
    };
    match kind {
        Kind::Policy(motors) => match OnnxPolicy::load(path, motors, &airframe) {
            Err(e) => refused(e),
            Ok(mut p) => {
                let obs: [f32; LAYOUT_V1_LEN] = std::array::from_fn(|i| input[i % input.len()]);
                let mut out = vec![0.0f32; motors];
                match p.act(&obs, &mut out) {
                    Ok(()) => prop_assert!(out.iter().all(|v| v.is_finite()), "act gave {out:?}"),
                    // An inference error is typed (the core's InferenceError): any is fine.
                    Err(e) => prop_assert!(!e.to_string().is_empty(), "{e:?}"),
                }
                Ok(true)
            }
        },
        Kind::Detector(stage) => match OnnxDetector::load(path, stage, &airframe) {
            Err(e) => refused(e),
            Ok(mut d) => {
                let info = d.info().clone();
                let window: Vec<f32> = (0..info.steps * info.layout.width())
                    .map(|i| input[i % input.len()])
                    .collect();
                let mut logits = vec![0.0f32; d.classes()];
                match d.logits(&window, &mut logits) {
                    Ok(()) => prop_assert!(logits.iter().all(|v| v.is_finite()), "{logits:?}"),
                    Err(e) => prop_assert!(matches!(e, ModelError::Inference(_)), "{e:?}"),
                }
                Ok(true)
            }
        },
    }
}

fn target_onnx_models(cases: u32, random: bool) -> Option<Outcome> {
    if !ort() {
        return None;
    }
    let models: Vec<Vec<u8>> = MODEL_FILES
        .iter()
        .map(|f| std::fs::read(onnx_dir().join(f)).expect("committed model"))
        .collect();
    let dir = std::env::temp_dir().join(format!("propguard-fuzz-onnx-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let loaded = AtomicU64::new(0);
    let counter = AtomicU64::new(0);
    let out = fuzz("onnx_models", file!(), cases, random, model_case(), |case| {
        let path = dir.join(format!("case-{}.onnx", counter.fetch_add(1, Ordering::Relaxed)));
        std::fs::write(&path, corrupt(&models, &case)).unwrap();
        let r = load_checked(&path, KINDS[case.kind], &case.input);
        let _ = std::fs::remove_file(&path);
        if r? {
            loaded.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!(
        "fuzz onnx_models: {} models loaded and ran, the rest refused with File or Mismatch",
        loaded.load(Ordering::Relaxed)
    );
    Some(out)
}

#[test]
fn fuzz_onnx_models() {
    let (cases, random) = budget(ONNX_MODELS);
    if let Some(o) = target_onnx_models(cases, random) {
        o.check();
    }
}

#[test]
fn every_model_loads_only_as_its_own_kind() {
    if !ort() {
        return;
    }
    for (i, f) in MODEL_FILES.iter().enumerate() {
        for (k, kind) in KINDS.iter().enumerate() {
            let loaded = load_checked(&onnx_dir().join(f), *kind, &[0.1; 18]);
            assert_eq!(
                loaded.as_ref().ok(),
                Some(&(i == k)),
                "{f} as {kind:?}: {loaded:?}"
            );
        }
    }
}

/// The fixed long budget, with a random seed (scripts/robustness.sh):
/// `cargo test --test fuzz_models -- --ignored --nocapture`. Without ONNX
/// Runtime there is nothing to run (and nothing reported).
#[test]
#[ignore = "long: minutes; run by hand (see tests/common/fuzz/mod.rs)"]
fn fuzz_long_budget() {
    long_budget(|| target_onnx_models(ONNX_MODELS.1, true).into_iter().collect());
}
