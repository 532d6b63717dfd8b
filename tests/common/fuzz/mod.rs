//! The fuzzing kit shared by the `fuzz_*` integration tests (issue #9, part
//! 1): a proptest runner with a per-case hang limit and a budget, the wild
//! floats and times every target draws from, and ONNX Runtime's set-up.
//! Shared so that each target's file holds only its own strategy and
//! invariants (issue 26: one file per concern).
//!
//! Budget: the default run is short and deterministic (a fixed seed, a few
//! hundred cases per target). `PROPGUARD_FUZZ_CASES=N` runs N cases of every
//! target with a random seed; `cargo test --test fuzz_NAME -- --ignored
//! --nocapture` runs that target's fixed long budget and prints its
//! executions and findings (scripts/robustness.sh runs every target's). A
//! failing case's seed is kept in `tests/fuzz_NAME.regressions` beside the
//! target's file and replayed first.
//!
//! Included with `#[path = "common/fuzz/mod.rs"] mod fuzz;` (after `mod
//! common;`); no target uses all of it.

#![allow(dead_code)]

pub mod cores;
pub mod frames;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{
    Config as RunnerConfig, FileFailurePersistence, RngAlgorithm, TestCaseError, TestRng, TestRunner,
};

// ================================================================ the runner

/// A case slower than this counts as a hang.
const CASE_LIMIT: Duration = Duration::from_secs(20);

/// What one target did.
#[derive(Debug)]
pub struct Outcome {
    pub name: &'static str,
    pub executions: u64,
    pub secs: f64,
    pub failure: Option<String>,
}

impl Outcome {
    pub fn print(&self) {
        eprintln!(
            "fuzz {}: {} executions in {:.2} s, {} finding(s){}",
            self.name,
            self.executions,
            self.secs,
            usize::from(self.failure.is_some()),
            self.failure
                .as_deref()
                .map(|f| format!(": {f}"))
                .unwrap_or_default()
        );
    }

    pub fn check(self) {
        self.print();
        if let Some(f) = self.failure {
            panic!("fuzz {}: {f}", self.name);
        }
    }
}

/// `cases` cases of `test` on `strategy`: a fixed seed unless `random`.
/// `source_file` (the target's `file!()`) names its regressions file.
pub fn fuzz<S>(
    name: &'static str,
    source_file: &'static str,
    cases: u32,
    random: bool,
    strategy: S,
    test: impl Fn(S::Value) -> Result<(), TestCaseError>,
) -> Outcome
where
    S: Strategy,
    S::Value: std::fmt::Debug,
{
    let config = RunnerConfig {
        cases,
        source_file: Some(source_file),
        failure_persistence: Some(Box::new(FileFailurePersistence::WithSource("regressions"))),
        max_shrink_iters: 256,
        ..RunnerConfig::default()
    };
    let mut runner = if random {
        TestRunner::new(config)
    } else {
        TestRunner::new_with_rng(config, TestRng::deterministic_rng(RngAlgorithm::ChaCha))
    };
    let executions = std::cell::Cell::new(0u64);
    let started = Instant::now();
    let result = runner.run(&strategy, |value| {
        executions.set(executions.get() + 1);
        let t0 = Instant::now();
        let r = test(value);
        let took = t0.elapsed();
        prop_assert!(took < CASE_LIMIT, "one case took {took:?}: a hang");
        r
    });
    Outcome {
        name,
        executions: executions.get(),
        secs: started.elapsed().as_secs_f64(),
        failure: result.err().map(|e| e.to_string()),
    }
}

/// Cases for the default run: PROPGUARD_FUZZ_CASES (then a random seed), else `default`.
pub fn budget(default: (u32, u32)) -> (u32, bool) {
    match std::env::var("PROPGUARD_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        Some(n) => (n, true),
        None => (default.0, false),
    }
}

/// A target file's long budget: runs `targets` (each target's fixed long
/// budget, a random seed), prints every outcome, and fails on any finding.
pub fn long_budget(targets: impl FnOnce() -> Vec<Outcome>) {
    let started = Instant::now();
    let outcomes = targets();
    eprintln!(
        "---- long budget, {:.0} s in all",
        started.elapsed().as_secs_f64()
    );
    for o in &outcomes {
        o.print();
    }
    let failed: Vec<_> = outcomes
        .iter()
        .filter(|o| o.failure.is_some())
        .map(|o| o.name)
        .collect();
    assert!(failed.is_empty(), "findings in {failed:?}");
}

// ================================================================ floats and times

/// Any f32 a hostile or broken autopilot could put in a field.
pub fn wild_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -10.0f32..10.0,
        2 => prop::sample::select(vec![
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-42,
            0.0,
            -0.0,
            1.0,
            -1.0,
            1e20,
            -1e20,
            3.4e38,
        ]),
        1 => any::<u32>().prop_map(f32::from_bits),
    ]
}

/// Any f64 (the core's own input type, wider than MAVLink's f32).
pub fn wild_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -10.0f64..10.0,
        2 => prop::sample::select(vec![
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            5e-324,
            0.0,
            -0.0,
            1e300,
            -1e300,
            1e10,
        ]),
        1 => any::<u64>().prop_map(f64::from_bits),
    ]
}

/// Any vehicle time in µs, with the edges.
pub fn wild_us() -> impl Strategy<Value = u64> {
    prop_oneof![
        3 => 0u64..100_000_000,
        1 => prop::sample::select(vec![0, 1, u64::from(u32::MAX) * 1000, 1 << 53, i64::MAX as u64, 1 << 63, u64::MAX - 1, u64::MAX]),
        1 => any::<u64>(),
    ]
}

// ================================================================ ONNX Runtime

/// Whether ONNX Runtime is there (decided once; says so once).
pub fn ort() -> bool {
    static ORT: OnceLock<bool> = OnceLock::new();
    *ORT.get_or_init(|| {
        if !crate::common::ort_dylib_set() {
            return false;
        }
        propguard::policy::init_runtime(None).expect("ONNX Runtime");
        true
    })
}

/// The committed models.
pub fn onnx_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx")
}
