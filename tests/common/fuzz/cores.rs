//! Decision cores for the fuzz targets, built as the daemon builds them
//! (`propguard::build_core` with the committed onnx/ models) when ONNX
//! Runtime is there; without it, with the residual detector and the
//! committed policies evaluated by the trainer's pure-Rust forward pass of
//! the same weights — so that every target fuzzes a real core either way.
//! Also the invariant every target checks of a core's command (finite, in
//! [0, 1], a SET_ACTUATOR_CONTROL_TARGET the real backend makes) and the
//! coverage counters that show the invariants were exercised.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use mavlink::dialects::ardupilotmega::MavMessage;
use propguard::actuator::{ActuatorBackend, SetActuatorControlTarget};
use propguard::config::{AfterFault, Config, DetectorKind, EngageMode, SupervisorConfig};
use propguard::policy::{InferenceError, Policies, PolicyInfo, PolicyModel};
use propguard_core::detect::VehicleTime;
use propguard_core::detector::Residual;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::supervisor::{Event, Supervisor};
use propguard_core::Airframe;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

use super::onnx_dir;

/// A committed policy evaluated by the trainer's pure-Rust forward pass (no ONNX Runtime).
#[derive(Debug)]
struct ReferencePolicy {
    info: PolicyInfo,
    file: Arc<propguard_train::onnx::PolicyFile>,
}

impl PolicyModel for ReferencePolicy {
    fn info(&self) -> &PolicyInfo {
        &self.info
    }

    fn act(&mut self, obs: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        let a = self.file.act(obs);
        if a.len() != out.len() {
            return Err(InferenceError(format!("{} actions", a.len())));
        }
        out.copy_from_slice(&a);
        Ok(())
    }
}

fn reference_policy(motors: usize) -> Box<dyn PolicyModel> {
    static FILES: OnceLock<Vec<Arc<propguard_train::onnx::PolicyFile>>> = OnceLock::new();
    let files = FILES.get_or_init(|| {
        [2, 3, 4]
            .map(|m| {
                Arc::new(
                    propguard_train::onnx::PolicyFile::read(&onnx_dir().join(format!("policy_{m}.onnx")))
                        .expect("committed policy"),
                )
            })
            .into()
    });
    let file = files[motors - 2].clone();
    let meta = |k: &str| file.meta(k).unwrap_or_else(|| panic!("policy_{motors}: no {k}"));
    let info = PolicyInfo {
        path: format!("policy_{motors}.onnx (reference)").into(),
        motors,
        canonical: MotorHealth::from_mask(meta("health_mask").parse().unwrap()).unwrap(),
        action_scale_n: meta("action_scale_n").parse().unwrap(),
        action_delay_steps: file.meta("action_delay_steps").map_or(0, |v| v.parse().unwrap()),
        attitude_error: propguard_core::control::AttitudeError::from_metadata(
            file.meta(propguard_core::control::AttitudeError::METADATA_KEY),
        )
        .unwrap(),
        dt_s: meta("dt_s").parse().unwrap(),
        history_steps: file.history_steps(),
        airframe: meta("airframe").into(),
        commit: None,
        shaping: None,
    };
    Box::new(ReferencePolicy { info, file })
}

/// How a fuzzed core is configured.
#[derive(Debug, Clone, Copy)]
pub struct CoreChoice {
    pub engage: EngageMode,
    pub after_fault: AfterFault,
    /// With ONNX Runtime: also lstm / fused.
    pub detector: DetectorKind,
    pub residual_threshold: f64,
}

pub fn core_choice() -> impl Strategy<Value = CoreChoice> {
    (
        prop::sample::select(vec![EngageMode::OnFault, EngageMode::Always]),
        prop::sample::select(vec![AfterFault::Hold, AfterFault::Land, AfterFault::Follow]),
        prop::sample::select(vec![
            DetectorKind::Residual,
            DetectorKind::Lstm,
            DetectorKind::Fused,
        ]),
        prop::sample::select(vec![40.0, 2.0]),
    )
        .prop_map(|(engage, after_fault, detector, residual_threshold)| CoreChoice {
            engage,
            after_fault,
            detector,
            residual_threshold,
        })
}

/// A core as the daemon builds it (`build_core` from a config) when ONNX
/// Runtime is there; else the residual detector and the reference policies.
pub fn make_core(c: CoreChoice, onnx: bool) -> Supervisor {
    let supervisor = SupervisorConfig {
        engage: c.engage,
        after_fault: c.after_fault,
        detector: if onnx { c.detector } else { DetectorKind::Residual },
        residual_threshold: c.residual_threshold,
        ..SupervisorConfig::default()
    };
    if onnx {
        let mut config = Config::for_airframe("paper").expect("config");
        config.models.dir = onnx_dir();
        config.supervisor = supervisor;
        return propguard::build_supervisor(&config).expect("build_core");
    }
    let airframe = Airframe::paper();
    let detector = Residual::new(
        &airframe,
        supervisor.gyro_noise_rad_s,
        supervisor.residual_threshold,
        supervisor.residual_ticks,
    )
    .expect("residual");
    let policies = Policies {
        four: Some(reference_policy(4)),
        three: Some(reference_policy(3)),
        two: Some(reference_policy(2)),
    };
    Supervisor::new(airframe, supervisor.params(None), Box::new(detector), policies)
}

pub fn command_ok(c: &[f32; MOTOR_COUNT]) -> bool {
    c.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v))
}

/// What the fuzzed cores did, over all cases (shows the invariants were exercised).
#[derive(Debug, Default)]
pub struct Coverage {
    pub ticks: AtomicU64,
    pub commands: AtomicU64,
    pub engaged: AtomicU64,
    pub released: AtomicU64,
    pub faults: AtomicU64,
    pub accepted: AtomicU64,
    pub garbage: AtomicU64,
}

impl Coverage {
    pub fn events(&self, events: &[Event]) {
        for e in events {
            match e {
                Event::Engaged { .. } => self.engaged.fetch_add(1, Ordering::Relaxed),
                Event::Released { .. } => self.released.fetch_add(1, Ordering::Relaxed),
                Event::Fault { .. } => self.faults.fetch_add(1, Ordering::Relaxed),
                _ => 0,
            };
        }
    }

    pub fn print(&self, name: &str) {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        eprintln!(
            "fuzz {name}: {} ticks, {} commands checked, {} engagements, {} releases, {} faults; link accepted {} packets, {} garbage",
            g(&self.ticks),
            g(&self.commands),
            g(&self.engaged),
            g(&self.released),
            g(&self.faults),
            g(&self.accepted),
            g(&self.garbage),
        );
    }
}

/// One tick through the core and the real backend; the invariants of a command.
pub fn tick_checked(core: &mut Supervisor, t: VehicleTime, cov: &Coverage) -> Result<(), TestCaseError> {
    let out = core.tick(t);
    cov.ticks.fetch_add(1, Ordering::Relaxed);
    cov.events(&out.events);
    if let Some(c) = out.command {
        cov.commands.fetch_add(1, Ordering::Relaxed);
        prop_assert!(command_ok(&c), "Supervisor::tick gave the command {c:?}");
        let m = SetActuatorControlTarget.message(&c, (1, 1), t.as_us());
        prop_assert!(
            matches!(m, Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(_))),
            "{m:?}"
        );
    }
    Ok(())
}
