//! Fuzzing of the daemon's input paths (issue #9, part 1) on stable Rust:
//! proptest drives each target (cargo-fuzz needs nightly).
//!
//! Targets and invariants (no panic, no hang, no NaN/inf or out-of-range
//! command reaches the actuator backend, bad input is a typed error):
//! - `link_bytes`: random datagrams and byte streams (noise, CRC-valid frames
//!   with random payloads and message ids, corrupted and truncated frames)
//!   → `MavLink` decode → `link::telemetry` → a decision core;
//! - `daemon_loop`: structurally valid but adversarial MAVLink flights
//!   (NaN/inf/huge fields, strangers' sysid/compid, time going backwards,
//!   jumping or wrapping, drops, duplicates, reordering, bit flips) through
//!   the real service loop (`daemon::run_loop`) with the real actuator
//!   backend; every command the backend is given and every
//!   SET_ACTUATOR_CONTROL_TARGET on the wire must be finite and in [0, 1];
//! - `core_telemetry`: any `Telemetry` sample (f64, any time) straight into
//!   `Core::push` / `Core::tick`;
//! - `config`: random, structured and mutated TOML → `Config::from_toml_str`:
//!   a config whose values are in range, or a `ConfigError` naming a field;
//! - `onnx_models`: the committed models bit-flipped, truncated, overwritten,
//!   spliced, and loaded as the wrong kind → `ModelError::{File, Mismatch}`
//!   or a model whose outputs are finite (or an `Inference` error). Needs
//!   ONNX Runtime (ORT_DYLIB_PATH); skipped with a message without it.
//!
//! The cores are built as the daemon builds them (`propguard::build_core`
//! with the committed onnx/ models) when ONNX Runtime is there; without it,
//! with the residual detector and the committed policies evaluated by the
//! trainer's pure-Rust forward pass of the same weights.
//!
//! Budget: the default run is short and deterministic (a fixed seed, a few
//! hundred cases per target). `PROPGUARD_FUZZ_CASES=N` runs N cases of every
//! target with a random seed; `cargo test --test fuzz_inputs -- --ignored
//! --nocapture` runs the fixed long budget (`LONG`) and prints executions and
//! findings per target. A failing case's seed is kept in
//! `tests/fuzz_inputs.regressions` and replayed first; crashes found so far
//! are plain regression tests at the end of this file.

mod common;

use std::collections::VecDeque;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion, Message, MessageData};
use propguard::actuator::{ActuatorBackend, SetActuatorControlTarget};
use propguard::autopilot::{Flavour, OutputDecoder};
use propguard::config::{AfterFault, Config, DetectorKind, EngageMode, SupervisorConfig};
use propguard::daemon::{run_loop, LoopConfig};
use propguard::link::{self, Framing, MavLink, SigningKey, Transport};
use propguard::policy::{ModelError, Policies, PolicyInfo, PolicyModel};
use propguard_core::detect::VehicleTime;
use propguard_core::detector::Residual;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::observation::LAYOUT_V1_LEN;
use propguard_core::state::Telemetry;
use propguard_core::supervisor::{Event, Supervisor};
use propguard_core::Airframe;
use proptest::prelude::*;
use proptest::test_runner::{
    Config as RunnerConfig, FileFailurePersistence, RngAlgorithm, TestCaseError, TestRng, TestRunner,
};
use tokio_util::sync::CancellationToken;

// ================================================================ the runner

/// Cases of each target: (default run, long run).
const LINK_BYTES: (u32, u32) = (512, 100_000);
const DAEMON_LOOP: (u32, u32) = (128, 10_000);
const CORE_TELEMETRY: (u32, u32) = (512, 50_000);
const CONFIG: (u32, u32) = (1024, 200_000);
const ONNX_MODELS: (u32, u32) = (128, 10_000);

/// A case slower than this counts as a hang.
const CASE_LIMIT: Duration = Duration::from_secs(20);

/// What one target did.
#[derive(Debug)]
struct Outcome {
    name: &'static str,
    executions: u64,
    secs: f64,
    failure: Option<String>,
}

impl Outcome {
    fn print(&self) {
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

    fn check(self) {
        self.print();
        if let Some(f) = self.failure {
            panic!("fuzz {}: {f}", self.name);
        }
    }
}

/// `cases` cases of `test` on `strategy`: a fixed seed unless `random`.
fn fuzz<S>(
    name: &'static str,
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
        source_file: Some(file!()),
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
fn budget(default: (u32, u32)) -> (u32, bool) {
    match std::env::var("PROPGUARD_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        Some(n) => (n, true),
        None => (default.0, false),
    }
}

// ================================================================ floats and times

/// Any f32 a hostile or broken autopilot could put in a field.
fn wild_f32() -> impl Strategy<Value = f32> {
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
fn wild_f64() -> impl Strategy<Value = f64> {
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
fn wild_us() -> impl Strategy<Value = u64> {
    prop_oneof![
        3 => 0u64..100_000_000,
        1 => prop::sample::select(vec![0, 1, u64::from(u32::MAX) * 1000, 1 << 53, i64::MAX as u64, 1 << 63, u64::MAX - 1, u64::MAX]),
        1 => any::<u64>(),
    ]
}

// ================================================================ cores

/// Whether ONNX Runtime is there (decided once; says so once).
fn ort() -> bool {
    static ORT: OnceLock<bool> = OnceLock::new();
    *ORT.get_or_init(|| {
        if !common::ort_dylib_set() {
            return false;
        }
        propguard::policy::init_runtime(None).expect("ONNX Runtime");
        true
    })
}

fn onnx_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx")
}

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

    fn act(
        &mut self,
        obs: &[f32; LAYOUT_V1_LEN],
        out: &mut [f32],
    ) -> Result<(), propguard::policy::InferenceError> {
        let a = self.file.act(obs);
        if a.len() != out.len() {
            return Err(propguard::policy::InferenceError(format!("{} actions", a.len())));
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
        airframe: meta("airframe").into(),
        commit: None,
    };
    Box::new(ReferencePolicy { info, file })
}

/// How a fuzzed core is configured.
#[derive(Debug, Clone, Copy)]
struct CoreChoice {
    engage: EngageMode,
    after_fault: AfterFault,
    /// With ONNX Runtime: also lstm / fused.
    detector: DetectorKind,
    residual_threshold: f64,
}

fn core_choice() -> impl Strategy<Value = CoreChoice> {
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
fn make_core(c: CoreChoice, onnx: bool) -> Supervisor {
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
    Supervisor::new(airframe, supervisor.params(), Box::new(detector), policies)
}

fn command_ok(c: &[f32; MOTOR_COUNT]) -> bool {
    c.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v))
}

/// What the fuzzed cores did, over all cases (shows the invariants were exercised).
#[derive(Debug, Default)]
struct Coverage {
    ticks: AtomicU64,
    commands: AtomicU64,
    engaged: AtomicU64,
    released: AtomicU64,
    faults: AtomicU64,
    accepted: AtomicU64,
    garbage: AtomicU64,
}

impl Coverage {
    fn events(&self, events: &[Event]) {
        for e in events {
            match e {
                Event::Engaged { .. } => self.engaged.fetch_add(1, Ordering::Relaxed),
                Event::Released { .. } => self.released.fetch_add(1, Ordering::Relaxed),
                Event::Fault { .. } => self.faults.fetch_add(1, Ordering::Relaxed),
                _ => 0,
            };
        }
    }

    fn print(&self, name: &str) {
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
fn tick_checked(core: &mut Supervisor, t: VehicleTime, cov: &Coverage) -> Result<(), TestCaseError> {
    let out = core.tick(t);
    cov.ticks.fetch_add(1, Ordering::Relaxed);
    cov.events(&out.events);
    if let Some(c) = out.command {
        cov.commands.fetch_add(1, Ordering::Relaxed);
        prop_assert!(command_ok(&c), "Core::tick gave the command {c:?}");
        let m = SetActuatorControlTarget.message(&c, (1, 1), t.as_us());
        prop_assert!(
            matches!(m, Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(_))),
            "{m:?}"
        );
    }
    Ok(())
}

// ================================================================ MAVLink frames

const KEY: [u8; 32] = [0x3c; 32];
const AUTOPILOT: (u8, u8) = (1, 1);

fn frame(header: MavHeader, m: &MavMessage, signing: Option<&mavlink::SigningData>) -> Vec<u8> {
    let mut bytes = Vec::new();
    mavlink::write_v2_msg_signed(&mut bytes, header, m, signing).expect("encode");
    bytes
}

/// A MAVLink 2 frame with a correct CRC around any payload and message id
/// (so that decoding gets past the checksum to the message parser).
fn raw_frame(msgid: u32, payload: &[u8], sysid: u8, compid: u8, signature: Option<&[u8; 13]>) -> Vec<u8> {
    let len = payload.len().min(255);
    let mut f = vec![
        0xFD,
        len as u8,
        u8::from(signature.is_some()),
        0,
        0,
        sysid,
        compid,
    ];
    f.extend_from_slice(&msgid.to_le_bytes()[..3]);
    f.extend_from_slice(&payload[..len]);
    let crc = mavlink::calculate_crc(&f[1..], MavMessage::extra_crc(msgid));
    f.extend_from_slice(&crc.to_le_bytes());
    if let Some(s) = signature {
        f.extend_from_slice(s);
    }
    f
}

/// The message ids the daemon reads (and a few it does not).
const TELEMETRY_IDS: [u32; 9] = [
    dialect::ATTITUDE_QUATERNION_DATA::ID,
    dialect::LOCAL_POSITION_NED_DATA::ID,
    dialect::ODOMETRY_DATA::ID,
    dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID,
    dialect::POSITION_TARGET_LOCAL_NED_DATA::ID,
    dialect::HEARTBEAT_DATA::ID,
    dialect::EXTENDED_SYS_STATE_DATA::ID,
    dialect::STATUSTEXT_DATA::ID,
    dialect::COMMAND_LONG_DATA::ID,
];

/// Pieces of a link's input.
#[derive(Debug, Clone)]
enum Piece {
    /// Random bytes.
    Noise(Vec<u8>),
    /// A CRC-valid frame with a random payload.
    Raw {
        msgid: u32,
        payload: Vec<u8>,
        sender: (u8, u8),
        signature: Option<[u8; 13]>,
    },
    /// An adversarial message, framed properly, then maybe cut or bit-flipped.
    Message {
        message: Box<MavMessage>,
        sender: (u32, u8),
        signed: bool,
        cut: Option<usize>,
        flips: Vec<(usize, u8)>,
    },
}

fn sender() -> impl Strategy<Value = (u8, u8)> {
    prop_oneof![4 => Just(AUTOPILOT), 1 => any::<(u8, u8)>()]
}

fn sender32() -> impl Strategy<Value = (u32, u8)> {
    prop_oneof![
        4 => Just((1u32, 1u8)),
        1 => any::<(u8, u8)>().prop_map(|(s, c)| (u32::from(s), c)),
        1 => (any::<u32>(), any::<u8>()),
    ]
}

/// An adversarial message of a type the daemon reads (or ignores).
fn message() -> impl Strategy<Value = MavMessage> {
    let f = wild_f32;
    prop_oneof![
        (any::<u32>(), prop::array::uniform7(f())).prop_map(|(t, v)| {
            MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: t,
                q1: v[0],
                q2: v[1],
                q3: v[2],
                q4: v[3],
                rollspeed: v[4],
                pitchspeed: v[5],
                yawspeed: v[6],
                ..Default::default()
            })
        }),
        (any::<u32>(), prop::array::uniform6(f())).prop_map(|(t, v)| {
            MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
                time_boot_ms: t,
                x: v[0],
                y: v[1],
                z: v[2],
                vx: v[3],
                vy: v[4],
                vz: v[5],
            })
        }),
        (wild_us(), prop::array::uniform10(f()), any::<bool>()).prop_map(|(t, v, frames)| {
            MavMessage::ODOMETRY(dialect::ODOMETRY_DATA {
                time_usec: t,
                x: v[0],
                y: v[1],
                z: v[2],
                q: [v[3], v[4], v[5], v[6]],
                vx: v[7],
                vy: v[8],
                vz: v[9],
                frame_id: if frames {
                    dialect::MavFrame::MAV_FRAME_LOCAL_NED
                } else {
                    dialect::MavFrame::MAV_FRAME_BODY_FRD
                },
                child_frame_id: dialect::MavFrame::MAV_FRAME_BODY_FRD,
                ..Default::default()
            })
        }),
        (wild_us(), any::<u32>(), prop::array::uniform4(f())).prop_map(|(t, active, v)| {
            let mut actuator = [0.0f32; 32];
            actuator[..4].copy_from_slice(&v);
            MavMessage::ACTUATOR_OUTPUT_STATUS(dialect::ACTUATOR_OUTPUT_STATUS_DATA {
                time_usec: t,
                active: active % 40,
                actuator,
            })
        }),
        prop::array::uniform3(f()).prop_map(|v| {
            MavMessage::POSITION_TARGET_LOCAL_NED(dialect::POSITION_TARGET_LOCAL_NED_DATA {
                x: v[0],
                y: v[1],
                z: v[2],
                coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            })
        }),
        any::<u8>().prop_map(|m| {
            MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
                base_mode: dialect::MavModeFlag::from_bits_truncate(m),
                ..Default::default()
            })
        }),
        (0u8..6).prop_map(|l| {
            let landed_state = match l {
                0 => dialect::MavLandedState::MAV_LANDED_STATE_UNDEFINED,
                1 => dialect::MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                2 => dialect::MavLandedState::MAV_LANDED_STATE_IN_AIR,
                3 => dialect::MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                _ => dialect::MavLandedState::MAV_LANDED_STATE_LANDING,
            };
            MavMessage::EXTENDED_SYS_STATE(dialect::EXTENDED_SYS_STATE_DATA {
                landed_state,
                ..Default::default()
            })
        }),
        "[ -~]{0,60}".prop_map(|s| link::statustext(6, &s)),
    ]
}

fn piece() -> impl Strategy<Value = Piece> {
    prop_oneof![
        2 => prop::collection::vec(any::<u8>(), 0..300).prop_map(Piece::Noise),
        // Noise that looks like frame starts.
        1 => prop::collection::vec(prop::sample::select(vec![0xFDu8, 0xFE, 0x00, 0xFF, 0x01, 0x09]), 0..64).prop_map(Piece::Noise),
        3 => (
            prop_oneof![3 => prop::sample::select(TELEMETRY_IDS.to_vec()), 1 => 0u32..(1 << 24)],
            prop::collection::vec(any::<u8>(), 0..260),
            sender(),
            prop::option::weighted(0.2, any::<[u8; 13]>()),
        )
            .prop_map(|(msgid, payload, sender, signature)| Piece::Raw {
                msgid,
                payload,
                sender,
                signature,
            }),
        4 => (
            message(),
            sender32(),
            any::<bool>(),
            prop::option::weighted(0.15, 0usize..300),
            prop::collection::vec((0usize..300, 1u8..=255), 0..2),
        )
            .prop_map(|(message, sender, signed, cut, flips)| Piece::Message {
                message: Box::new(message),
                sender,
                signed,
                cut,
                flips,
            }),
    ]
}

fn piece_bytes(p: &Piece, signing: &mavlink::SigningData, seq: u8) -> Vec<u8> {
    match p {
        Piece::Noise(b) => b.clone(),
        Piece::Raw {
            msgid,
            payload,
            sender,
            signature,
        } => raw_frame(*msgid, payload, sender.0, sender.1, signature.as_ref()),
        Piece::Message {
            message,
            sender,
            signed,
            cut,
            flips,
        } => {
            let h = MavHeader {
                system_id: sender.0,
                component_id: sender.1,
                sequence: seq,
            };
            let mut b = frame(h, message, signed.then_some(signing));
            if let Some(c) = cut {
                b.truncate(*c);
            }
            for &(at, x) in flips {
                if !b.is_empty() {
                    let n = b.len();
                    b[at % n] ^= x;
                }
            }
            b
        }
    }
}

// ================================================================ transports

/// A scripted autopilot end: hands out `incoming` one receive at a time;
/// once it is empty, lets one receive time out (so the loop ticks what is
/// waiting), then cancels `done`. Keeps everything sent.
#[derive(Debug)]
struct Script {
    incoming: VecDeque<Vec<u8>>,
    framing: Framing,
    sent: Arc<Mutex<Vec<Vec<u8>>>>,
    done: Option<CancellationToken>,
    drained: bool,
}

impl Transport for Script {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.sent.lock().unwrap().push(bytes.to_vec());
        Ok(())
    }

    async fn recv(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if let Some(d) = self.incoming.pop_front() {
            let n = d.len().min(buf.len());
            buf[..n].copy_from_slice(&d[..n]);
            return Ok(n);
        }
        match &self.done {
            // Without a loop to stop: the end of the script.
            None => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "script done")),
            Some(done) => {
                if self.drained {
                    done.cancel();
                }
                self.drained = true;
                std::future::pending().await
            }
        }
    }

    fn framing(&self) -> Framing {
        self.framing
    }
}

/// Bytes cut into a stream's receives of the given sizes (cycled).
fn chunks(bytes: &[u8], sizes: &[usize]) -> VecDeque<Vec<u8>> {
    let mut out = VecDeque::new();
    let mut at = 0;
    let mut i = 0;
    while at < bytes.len() {
        let n = sizes.get(i % sizes.len().max(1)).copied().unwrap_or(64).max(1);
        out.push_back(bytes[at..(at + n).min(bytes.len())].to_vec());
        at += n;
        i += 1;
    }
    out
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

// ================================================================ target: link bytes

#[derive(Debug, Clone)]
struct LinkCase {
    /// Each inner vec is one datagram (or, on a stream, concatenated).
    datagrams: Vec<Vec<Piece>>,
    stream: Option<Vec<usize>>,
    signing: bool,
    core: CoreChoice,
}

fn link_case() -> impl Strategy<Value = LinkCase> {
    (
        prop::collection::vec(prop::collection::vec(piece(), 0..4), 1..24),
        prop::option::of(prop::collection::vec(1usize..300, 1..6)),
        prop::bool::weighted(0.25),
        core_choice(),
    )
        .prop_map(|(datagrams, stream, signing, core)| LinkCase {
            datagrams,
            stream,
            signing,
            core,
        })
}

fn target_link_bytes(cases: u32, random: bool) -> Outcome {
    let cov = Coverage::default();
    let out = fuzz("link_bytes", cases, random, link_case(), |case| {
        let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new(KEY, 0, true, false));
        let datagrams: Vec<Vec<u8>> = case
            .datagrams
            .iter()
            .enumerate()
            .map(|(i, d)| d.iter().flat_map(|p| piece_bytes(p, &signing, i as u8)).collect())
            .collect();
        let (incoming, framing) = match &case.stream {
            Some(sizes) => (chunks(&datagrams.concat(), sizes), Framing::Stream),
            None => (datagrams.into(), Framing::Datagram),
        };
        let n_in = incoming.len() as u64;
        let transport = Script {
            incoming,
            framing,
            sent: Arc::default(),
            done: None,
            drained: false,
        };
        let key = SigningKey::from_bytes(KEY);
        let mut mav = MavLink::new(transport, (1, 191), AUTOPILOT, Duration::from_millis(50))
            .with_signing(case.signing.then_some(&key));
        // The synchronous core is fed as the loop feeds it.
        let mut core = make_core(case.core, false);
        let mut received = 0u64;
        let mut outputs = OutputDecoder::new((1000.0, 2000.0));
        let r: Result<(), TestCaseError> = rt().block_on(async {
            loop {
                let m = tokio::time::timeout(Duration::from_secs(5), mav.recv())
                    .await
                    .map_err(|_| TestCaseError::fail("MavLink::recv hangs"))?;
                let m = match m {
                    Ok(Some(m)) => m,
                    Ok(None) => return Err(TestCaseError::fail("receive timed out on a scripted transport")),
                    Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(()),
                    Err(e) => return Err(TestCaseError::fail(format!("recv: {e}"))),
                };
                received += 1;
                if let Some(sample) = outputs.telemetry(&m) {
                    if let Some(t) = core.push(&sample) {
                        tick_checked(&mut core, t, &cov)?;
                    }
                }
            }
        });
        r?;
        let c = mav.counts;
        prop_assert_eq!(c.accepted, received, "{:?}", c);
        if framing == Framing::Datagram {
            // Every datagram is accounted for: a frame in it was counted, or it was garbage.
            let counted = c.garbage + c.accepted + c.wrong_sender + c.unsigned + c.bad_signature;
            prop_assert!(counted >= n_in, "{n_in} datagrams, {:?}", c);
        }
        cov.accepted.fetch_add(c.accepted, Ordering::Relaxed);
        cov.garbage.fetch_add(c.garbage, Ordering::Relaxed);
        Ok(())
    });
    cov.print("link_bytes");
    out
}

#[test]
fn fuzz_link_bytes() {
    let (cases, random) = budget(LINK_BYTES);
    target_link_bytes(cases, random).check();
}

// ================================================================ target: the daemon loop

/// How a step's vehicle clock misbehaves.
#[derive(Debug, Clone)]
enum Glitch {
    Repeat,
    Back(u32),
    Jump(u32),
    Wrap,
}

/// One adversarial change to a plausible flight.
#[derive(Debug, Clone)]
enum Mutation {
    Field {
        step: usize,
        msg: usize,
        field: usize,
        value: f32,
    },
    Time {
        step: usize,
        glitch: Glitch,
    },
    Usec {
        step: usize,
        value: u64,
    },
    Sender {
        step: usize,
        msg: usize,
        sender: (u32, u8),
    },
    Drop {
        step: usize,
        msg: usize,
    },
    Duplicate {
        step: usize,
        msg: usize,
    },
    Reverse {
        step: usize,
    },
    Noise {
        step: usize,
        bytes: Vec<u8>,
    },
    Flip {
        step: usize,
        msg: usize,
        at: usize,
        xor: u8,
    },
    Active {
        step: usize,
        value: u32,
    },
    Insert {
        step: usize,
        message: Box<MavMessage>,
        sender: (u32, u8),
    },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let step = || 0usize..400;
    let msg = || 0usize..6;
    prop_oneof![
        6 => (step(), msg(), 0usize..10, wild_f32()).prop_map(|(step, msg, field, value)| Mutation::Field { step, msg, field, value }),
        3 => (step(), prop_oneof![
            Just(Glitch::Repeat),
            Just(Glitch::Wrap),
            (1u32..100_000).prop_map(Glitch::Back),
            any::<u32>().prop_map(Glitch::Back),
            (1u32..10_000).prop_map(Glitch::Jump),
            any::<u32>().prop_map(Glitch::Jump),
        ]).prop_map(|(step, glitch)| Mutation::Time { step, glitch }),
        1 => (step(), wild_us()).prop_map(|(step, value)| Mutation::Usec { step, value }),
        1 => (step(), msg(), sender32()).prop_map(|(step, msg, sender)| Mutation::Sender { step, msg, sender }),
        1 => (step(), msg()).prop_map(|(step, msg)| Mutation::Drop { step, msg }),
        1 => (step(), msg()).prop_map(|(step, msg)| Mutation::Duplicate { step, msg }),
        1 => step().prop_map(|step| Mutation::Reverse { step }),
        1 => (step(), prop::collection::vec(any::<u8>(), 0..64)).prop_map(|(step, bytes)| Mutation::Noise { step, bytes }),
        1 => (step(), msg(), 0usize..300, 1u8..=255).prop_map(|(step, msg, at, xor)| Mutation::Flip { step, msg, at, xor }),
        1 => (step(), any::<u32>()).prop_map(|(step, value)| Mutation::Active { step, value }),
        2 => (step(), message(), sender32()).prop_map(|(step, message, sender)| Mutation::Insert { step, message: Box::new(message), sender }),
    ]
}

/// A plausible hover or wobble (so the core engages and commands), with mutations.
#[derive(Debug, Clone)]
struct Flight {
    start_ms: u32,
    steps: usize,
    height_m: f32,
    tilt_rad: f32,
    rate_rad_s: f32,
    outputs: [f32; 4],
    odometry: bool,
    mutations: Vec<Mutation>,
    signing: bool,
    stream: Option<Vec<usize>>,
    core: CoreChoice,
}

fn flight() -> impl Strategy<Value = Flight> {
    (
        (
            prop_oneof![3 => 0u32..100_000, 1 => Just(u32::MAX - 500), 1 => any::<u32>()],
            20usize..250,
            prop_oneof![3 => 1.0f32..10.0, 1 => -1.0f32..2.0],
            0.0f32..0.8,
            0.0f32..4.0,
            prop::array::uniform4(0.0f32..1.0),
            any::<bool>(),
        ),
        prop::collection::vec(mutation(), 0..24),
        prop::bool::weighted(0.2),
        prop::option::weighted(0.2, prop::collection::vec(1usize..200, 1..5)),
        core_choice(),
    )
        .prop_map(
            |(
                (start_ms, steps, height_m, tilt_rad, rate_rad_s, outputs, odometry),
                mutations,
                signing,
                stream,
                core,
            )| Flight {
                start_ms,
                steps,
                height_m,
                tilt_rad,
                rate_rad_s,
                outputs,
                odometry,
                mutations,
                signing,
                stream,
                core,
            },
        )
}

/// Set float field `field` of `m` (modulo its float fields).
fn set_field(m: &mut MavMessage, field: usize, v: f32) {
    match m {
        MavMessage::ATTITUDE_QUATERNION(d) => {
            let f = [
                &mut d.q1,
                &mut d.q2,
                &mut d.q3,
                &mut d.q4,
                &mut d.rollspeed,
                &mut d.pitchspeed,
                &mut d.yawspeed,
            ];
            *f.into_iter().nth(field % 7).unwrap() = v;
        }
        MavMessage::LOCAL_POSITION_NED(d) => {
            let f = [&mut d.x, &mut d.y, &mut d.z, &mut d.vx, &mut d.vy, &mut d.vz];
            *f.into_iter().nth(field % 6).unwrap() = v;
        }
        MavMessage::ODOMETRY(d) => match field % 10 {
            i @ 0..=3 => d.q[i] = v,
            4 => d.x = v,
            5 => d.y = v,
            6 => d.z = v,
            7 => d.vx = v,
            8 => d.vy = v,
            _ => d.vz = v,
        },
        MavMessage::ACTUATOR_OUTPUT_STATUS(d) => d.actuator[field % 4] = v,
        MavMessage::POSITION_TARGET_LOCAL_NED(d) => {
            let f = [&mut d.x, &mut d.y, &mut d.z];
            *f.into_iter().nth(field % 3).unwrap() = v;
        }
        _ => {}
    }
}

/// The flight's datagrams (one per message, noise as its own datagram).
fn flight_datagrams(f: &Flight) -> Vec<Vec<u8>> {
    let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new(KEY, 0, true, false));
    let at = |step: usize| step % f.steps;
    let mut clock = f.start_ms;
    let mut out = Vec::new();
    let mut seq = 0u8;
    for i in 0..f.steps {
        let mut usec: Option<u64> = None;
        clock = clock.wrapping_add(10);
        for m in &f.mutations {
            match m {
                Mutation::Time { step, glitch } if at(*step) == i => match glitch {
                    Glitch::Repeat => clock = clock.wrapping_sub(10),
                    Glitch::Back(d) => clock = clock.wrapping_sub(*d),
                    Glitch::Jump(d) => clock = clock.wrapping_add(*d),
                    Glitch::Wrap => clock = u32::MAX - 15,
                },
                Mutation::Usec { step, value } if at(*step) == i => usec = Some(*value),
                _ => {}
            }
        }
        let s = i as f32;
        let (roll, pitch, yaw) = (
            f.tilt_rad * (0.05 * s).sin(),
            f.tilt_rad * (0.07 * s).cos(),
            0.01 * s,
        );
        let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let w = [0.3, 0.5, 0.7].map(|k: f32| f.rate_rad_s * (k * s).sin());
        let usec = usec.unwrap_or(u64::from(clock) * 1000);
        let mut msgs: Vec<(u32, u8, MavMessage)> = Vec::new();
        let ap = |m| (1u32, 1u8, m);
        if i % 10 == 0 {
            msgs.push(ap(MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
                base_mode: dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                ..Default::default()
            })));
            msgs.push(ap(MavMessage::EXTENDED_SYS_STATE(
                dialect::EXTENDED_SYS_STATE_DATA {
                    landed_state: dialect::MavLandedState::MAV_LANDED_STATE_IN_AIR,
                    ..Default::default()
                },
            )));
            msgs.push(ap(MavMessage::POSITION_TARGET_LOCAL_NED(
                dialect::POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms: clock,
                    z: -f.height_m,
                    coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                    ..Default::default()
                },
            )));
        }
        msgs.push(ap(MavMessage::ATTITUDE_QUATERNION(
            dialect::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: clock,
                q1: q.w,
                q2: q.i,
                q3: q.j,
                q4: q.k,
                rollspeed: w[0],
                pitchspeed: w[1],
                yawspeed: w[2],
                ..Default::default()
            },
        )));
        let (x, vx) = (0.5 * (0.01 * s).sin(), 0.005 * (0.01 * s).cos());
        msgs.push(ap(if f.odometry {
            MavMessage::ODOMETRY(dialect::ODOMETRY_DATA {
                time_usec: usec,
                x,
                z: -f.height_m,
                q: [q.w, q.i, q.j, q.k],
                vx,
                frame_id: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: dialect::MavFrame::MAV_FRAME_BODY_FRD,
                ..Default::default()
            })
        } else {
            MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
                time_boot_ms: clock,
                x,
                z: -f.height_m,
                vx,
                ..Default::default()
            })
        }));
        let mut actuator = [0.0f32; 32];
        for k in 0..4 {
            actuator[k] = (f.outputs[k] + 0.05 * (0.1 * s + k as f32).sin()).clamp(0.0, 1.0);
        }
        msgs.push(ap(MavMessage::ACTUATOR_OUTPUT_STATUS(
            dialect::ACTUATOR_OUTPUT_STATUS_DATA {
                time_usec: usec,
                active: 4,
                actuator,
            },
        )));
        let mut noise = Vec::new();
        let mut flips = Vec::new();
        for m in &f.mutations {
            let n = msgs.len();
            match m {
                Mutation::Field {
                    step,
                    msg,
                    field,
                    value,
                } if at(*step) == i => set_field(&mut msgs[msg % n].2, *field, *value),
                Mutation::Sender { step, msg, sender } if at(*step) == i => {
                    (msgs[msg % n].0, msgs[msg % n].1) = *sender
                }
                Mutation::Drop { step, msg } if at(*step) == i && n > 1 => {
                    msgs.remove(msg % n);
                }
                Mutation::Duplicate { step, msg } if at(*step) == i => {
                    let d = msgs[msg % n].clone();
                    msgs.insert(msg % n, d);
                }
                Mutation::Reverse { step } if at(*step) == i => msgs.reverse(),
                Mutation::Noise { step, bytes } if at(*step) == i => noise.push(bytes.clone()),
                Mutation::Flip {
                    step,
                    msg,
                    at: b,
                    xor,
                } if at(*step) == i => flips.push((msg % n, *b, *xor)),
                Mutation::Active { step, value } if at(*step) == i => {
                    for (_, _, m) in msgs.iter_mut() {
                        if let MavMessage::ACTUATOR_OUTPUT_STATUS(d) = m {
                            d.active = *value;
                        }
                    }
                }
                Mutation::Insert {
                    step,
                    message,
                    sender,
                } if at(*step) == i => msgs.insert(0, (sender.0, sender.1, (**message).clone())),
                _ => {}
            }
        }
        for (k, (sys, comp, m)) in msgs.iter().enumerate() {
            let h = MavHeader {
                system_id: *sys,
                component_id: *comp,
                sequence: seq,
            };
            seq = seq.wrapping_add(1);
            let mut b = frame(h, m, f.signing.then_some(&signing));
            for &(_, at, xor) in flips.iter().filter(|(j, _, _)| *j == k) {
                let n = b.len();
                b[at % n] ^= xor;
            }
            out.push(b);
        }
        out.extend(noise);
    }
    out
}

/// Each command the backend was given, and the message it made of it.
type BackendLog = Arc<Mutex<Vec<([f32; MOTOR_COUNT], Option<MavMessage>)>>>;

/// The real backend, checked: what it is given and what it emits.
#[derive(Debug)]
struct Checked {
    log: BackendLog,
}

impl ActuatorBackend for Checked {
    fn name(&self) -> &'static str {
        "checked set_actuator_control_target"
    }

    fn message(&mut self, command: &[f32; MOTOR_COUNT], target: (u8, u8), t_us: u64) -> Option<MavMessage> {
        let m = SetActuatorControlTarget.message(command, target, t_us);
        self.log.lock().unwrap().push((*command, m.clone()));
        m
    }
}

fn controls_ok(d: &dialect::SET_ACTUATOR_CONTROL_TARGET_DATA) -> bool {
    d.controls.iter().all(|v| v.is_finite())
        && d.controls[..MOTOR_COUNT].iter().all(|v| (0.0..=1.0).contains(v))
        && d.controls[MOTOR_COUNT..].iter().all(|v| *v == 0.0)
        && d.group_mlx == 0
}

fn target_daemon_loop(cases: u32, random: bool) -> Outcome {
    let cov = Coverage::default();
    let onnx = ort();
    let out = fuzz("daemon_loop", cases, random, flight(), |f| {
        let datagrams = flight_datagrams(&f);
        let (incoming, framing) = match &f.stream {
            Some(sizes) => (chunks(&datagrams.concat(), sizes), Framing::Stream),
            None => (datagrams.into(), Framing::Datagram),
        };
        let done = CancellationToken::new();
        let sent = Arc::new(Mutex::new(Vec::new()));
        let transport = Script {
            incoming,
            framing,
            sent: sent.clone(),
            done: Some(done.clone()),
            drained: false,
        };
        let key = SigningKey::from_bytes(KEY);
        let mav = MavLink::new(transport, (1, 191), AUTOPILOT, Duration::from_millis(2))
            .with_signing(f.signing.then_some(&key));
        let core = make_core(f.core, onnx);
        let log = Arc::new(Mutex::new(Vec::new()));
        let backend = Box::new(Checked { log: log.clone() });
        let config = LoopConfig {
            stream_hz: 100.0,
            reclaim_after: Duration::from_millis(15),
            link_timeout: Duration::from_millis(500),
            flavour: Some(Flavour::Px4),
            pwm_range_us: (1000.0, 2000.0),
            model_file: None,
        };
        let report = rt().block_on(async {
            tokio::time::timeout(
                Duration::from_secs(15),
                run_loop(mav, core, backend, config, None, None, done),
            )
            .await
        });
        let report = report
            .map_err(|_| TestCaseError::fail("run_loop hangs"))?
            .map_err(|e| TestCaseError::fail(format!("run_loop: {e}")))?;
        let log = log.lock().unwrap();
        for (c, m) in log.iter() {
            prop_assert!(command_ok(c), "the backend was given {c:?}");
            match m {
                Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(d)) => {
                    prop_assert!(controls_ok(d), "emitted {d:?}");
                    prop_assert_eq!(&d.controls[..MOTOR_COUNT], &c[..]);
                    prop_assert_eq!((d.target_system, d.target_component), AUTOPILOT);
                }
                other => prop_assert!(false, "the backend refused {c:?}: {other:?}"),
            }
        }
        let mut on_wire = 0u64;
        for d in sent.lock().unwrap().iter() {
            let mut reader = MavlinkReader::new(&d[..]);
            while let Ok((_, m)) = reader.read_message_signed::<MavMessage>(MavlinkVersion::V2, None) {
                if let MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) = m {
                    on_wire += 1;
                    prop_assert!(controls_ok(&d), "on the wire: {d:?}");
                }
            }
        }
        prop_assert_eq!(on_wire, report.commands_sent);
        prop_assert_eq!(on_wire, log.len() as u64);
        cov.ticks.fetch_add(report.ticks, Ordering::Relaxed);
        cov.commands.fetch_add(on_wire, Ordering::Relaxed);
        cov.accepted.fetch_add(report.link.accepted, Ordering::Relaxed);
        cov.garbage.fetch_add(report.link.garbage, Ordering::Relaxed);
        cov.events(&report.events);
        Ok(())
    });
    cov.print("daemon_loop");
    out
}

#[test]
fn fuzz_daemon_loop() {
    let (cases, random) = budget(DAEMON_LOOP);
    target_daemon_loop(cases, random).check();
}

// ================================================================ target: telemetry straight into the core

/// A sample's vehicle time: mostly a few ms after the previous one (so the
/// state is fresh and the core engages), sometimes back, a jump, or anything.
#[derive(Debug, Clone, Copy)]
enum When {
    After(u64),
    Back(u64),
    At(u64),
}

fn when() -> impl Strategy<Value = When> {
    prop_oneof![
        12 => (0u64..15_000).prop_map(When::After),
        1 => (0u64..200_000).prop_map(When::Back),
        1 => (0u64..10_000_000).prop_map(When::After),
        1 => wild_us().prop_map(When::At),
    ]
}

/// A sample (its time filled in from `When`), or a tick at a time (the
/// daemon ticks on attitude; a tick at any time must be safe too).
#[derive(Debug, Clone)]
enum CoreInput {
    Sample(When, Telemetry),
    Tick(When),
}

fn telemetry() -> impl Strategy<Value = Telemetry> {
    let t = VehicleTime::from_us(0);
    let v3 = || prop::array::uniform3(wild_f64());
    prop_oneof![
        3 => (prop::array::uniform4(wild_f64()), v3()).prop_map(move |(q_wxyz, rate_body_rad_s)| Telemetry::Attitude { t, q_wxyz, rate_body_rad_s }),
        3 => (v3(), v3()).prop_map(move |(position_ned_m, velocity_ned_m_s)| Telemetry::Position { t, position_ned_m, velocity_ned_m_s }),
        3 => prop::array::uniform4(prop_oneof![3 => 0.0f64..1.0, 1 => wild_f64()]).prop_flat_map(move |command| prop::array::uniform4(prop::bool::weighted(0.05)).prop_map(move |stopped| Telemetry::MotorOutputs { t, command, stopped })),
        1 => v3().prop_map(|position_ned_m| Telemetry::PositionTarget { position_ned_m }),
        1 => (prop::option::weighted(0.5, prop::bool::weighted(0.9)), any::<Option<bool>>()).prop_map(|(armed, in_air)| Telemetry::Status { armed, in_air }),
    ]
}

/// `sample` stamped at `t`.
fn stamped(sample: Telemetry, t: VehicleTime) -> Telemetry {
    match sample {
        Telemetry::Attitude {
            q_wxyz,
            rate_body_rad_s,
            ..
        } => Telemetry::Attitude {
            t,
            q_wxyz,
            rate_body_rad_s,
        },
        Telemetry::Position {
            position_ned_m,
            velocity_ned_m_s,
            ..
        } => Telemetry::Position {
            t,
            position_ned_m,
            velocity_ned_m_s,
        },
        Telemetry::MotorOutputs { command, stopped, .. } => Telemetry::MotorOutputs { t, command, stopped },
        other => other,
    }
}

fn target_core_telemetry(cases: u32, random: bool) -> Outcome {
    let cov = Coverage::default();
    let strategy = (
        core_choice(),
        prop::collection::vec(
            prop_oneof![
                12 => (when(), telemetry()).prop_map(|(w, s)| CoreInput::Sample(w, s)),
                1 => when().prop_map(CoreInput::Tick),
            ],
            1..300,
        ),
    );
    let out = fuzz("core_telemetry", cases, random, strategy, |(choice, inputs)| {
        let mut core = make_core(choice, false);
        core.push(&Telemetry::Status {
            armed: Some(true),
            in_air: Some(true),
        });
        let mut clock = 1_000_000u64;
        let mut advance = |w: When| {
            clock = match w {
                When::After(d) => clock.saturating_add(d),
                When::Back(d) => clock.saturating_sub(d),
                When::At(t) => t,
            };
            VehicleTime::from_us(clock)
        };
        for input in inputs {
            match input {
                CoreInput::Sample(w, s) => {
                    if let Some(t) = core.push(&stamped(s, advance(w))) {
                        tick_checked(&mut core, t, &cov)?;
                    }
                }
                // The daemon ticks only at times the assembler took (≤ MAX_TIME_US).
                CoreInput::Tick(w) => {
                    let t = advance(w);
                    if t.as_us() <= propguard_core::state::MAX_TIME_US {
                        tick_checked(&mut core, t, &cov)?;
                    }
                }
            }
        }
        Ok(())
    });
    cov.print("core_telemetry");
    out
}

#[test]
fn fuzz_core_telemetry() {
    let (cases, random) = budget(CORE_TELEMETRY);
    target_core_telemetry(cases, random).check();
}

// ================================================================ target: the TOML config loader

/// Every key of the config file, by section ("" is the top level).
const CONFIG_KEYS: [(&str, &[&str]); 6] = [
    ("", &["airframe"]),
    (
        "link",
        &[
            "connect",
            "signing_key",
            "autopilot_system_id",
            "autopilot_component_id",
            "system_id",
            "component_id",
            "recv_timeout_ms",
            "link_timeout_ms",
            "reclaim_after_ms",
            "stream_hz",
            "autopilot",
            "pwm_min_us",
            "pwm_max_us",
            "max_inbound_per_s",
            "require_signing",
        ],
    ),
    ("models", &["dir", "policy_4", "policy_3", "policy_2", "ort_lib"]),
    (
        "supervisor",
        &[
            "engage",
            "after_fault",
            "stale_after_ms",
            "always_engage_height_m",
            "land_speed_m_s",
            "detector",
            "fused_residual_agree",
            "fused_lstm_agree",
            "residual_threshold",
            "residual_ticks",
            "gyro_noise_rad_s",
            "predict_ms",
        ],
    ),
    ("identify", &["enabled", "file", "solve_every_s", "until_s"]),
    ("log", &["format", "record"]),
];

/// Strings that mean something to some field (no file here is endless: see
/// the regression tests for /dev/zero).
const CONFIG_STRINGS: &[&str] = &[
    "udp:127.0.0.1:14540",
    "udpout:127.0.0.1:14550",
    "udp:[::1]:5760",
    "udp:127.0.0.1:0",
    "udp:127.0.0.1:65536",
    "udp::1",
    "serial:/dev/ttyS0:921600",
    "serial:/dev/ttyS0:0",
    "serial::57600",
    "serial:",
    "tcp:127.0.0.1:5760",
    "paper",
    "mueller2014",
    "nope",
    "Cargo.toml",
    "missing.toml",
    "onnx",
    "src",
    "/nonexistent",
    "/dev/null",
    "/",
    "",
    "on-fault",
    "always",
    "hold",
    "land",
    "follow",
    "residual",
    "lstm",
    "fused",
    "json",
    "pretty",
    "policy_3.onnx",
    "detector_4to3.onnx",
];

fn toml_value() -> impl Strategy<Value = String> {
    let float = wild_f64().prop_map(|v| {
        if v.is_nan() {
            "nan".to_string()
        } else if v.is_infinite() {
            if v > 0.0 { "inf" } else { "-inf" }.to_string()
        } else {
            format!("{v:?}")
        }
    });
    prop_oneof![
        3 => prop::sample::select(CONFIG_STRINGS.to_vec()).prop_map(|s| toml::Value::String(s.into()).to_string()),
        1 => "\\PC{0,24}".prop_map(|s| toml::Value::String(s).to_string()),
        2 => prop_oneof![
            -5i64..2000,
            prop::sample::select(vec![0i64, 1, 255, 256, 65535, 65536, u32::MAX as i64, i64::MAX, i64::MIN, -1]),
            any::<i64>(),
        ].prop_map(|v| v.to_string()),
        2 => float,
        1 => any::<bool>().prop_map(|b| b.to_string()),
        1 => prop::sample::select(vec!["[]", "[1, 2]", "{ a = 1 }", "1979-05-27T07:32:00Z", "'''x'''", "0x10", "1_000", "+inf", "-nan"])
            .prop_map(String::from),
    ]
}

#[derive(Debug, Clone)]
struct Entry {
    section: usize,
    key: String,
    value: String,
}

fn entry() -> impl Strategy<Value = Entry> {
    (
        0usize..CONFIG_KEYS.len(),
        any::<prop::sample::Index>(),
        prop::bool::weighted(0.05),
        "[a-z_]{1,8}",
        toml_value(),
    )
        .prop_map(|(section, key, unknown, junk, value)| {
            let keys = CONFIG_KEYS[section].1;
            let key = if unknown {
                junk
            } else {
                keys[key.index(keys.len())].to_string()
            };
            Entry { section, key, value }
        })
}

/// A config file from entries (most with the committed models folder).
fn render(entries: &[Entry], models_dir: bool) -> String {
    let mut text = String::new();
    for e in entries.iter().filter(|e| e.section == 0) {
        text += &format!("{} = {}\n", e.key, e.value);
    }
    for (s, (name, _)) in CONFIG_KEYS.iter().enumerate().skip(1) {
        text += &format!("[{name}]\n");
        if s == 2 && models_dir && !entries.iter().any(|e| e.section == 2 && e.key == "dir") {
            text += "dir = \"onnx\"\n";
        }
        for e in entries.iter().filter(|e| e.section == s) {
            text += &format!("{} = {}\n", e.key, e.value);
        }
    }
    text
}

/// A text edit.
#[derive(Debug, Clone)]
enum Edit {
    Delete(usize, usize),
    Insert(usize, String),
    Truncate(usize),
    DuplicateLine(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    let snippet = prop_oneof![
        prop::sample::select(vec![
            "=", "[", "]", "[[link]]", "\"", "'", "\n", "[link]", "nan", "1e999", "\u{0}", "\\u", "'''", "#",
            ".", "x.y = 1", "= =", "\u{feff}", "\r"
        ])
        .prop_map(String::from),
        "\\PC{1,8}",
    ];
    prop_oneof![
        (any::<usize>(), 1usize..20).prop_map(|(a, n)| Edit::Delete(a, n)),
        (any::<usize>(), snippet).prop_map(|(a, s)| Edit::Insert(a, s)),
        any::<usize>().prop_map(Edit::Truncate),
        any::<usize>().prop_map(Edit::DuplicateLine),
    ]
}

fn apply(text: &str, edits: &[Edit]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for e in edits {
        let n = chars.len().max(1);
        match e {
            Edit::Delete(a, len) => {
                let a = a % n;
                let b = (a + len).min(chars.len());
                if a < b {
                    chars.drain(a..b);
                }
            }
            Edit::Insert(a, s) => {
                let a = a % (chars.len() + 1);
                chars.splice(a..a, s.chars());
            }
            Edit::Truncate(a) => chars.truncate(a % n),
            Edit::DuplicateLine(a) => {
                let s: String = chars.iter().collect();
                let lines: Vec<&str> = s.lines().collect();
                if !lines.is_empty() {
                    let k = a % lines.len();
                    let mut out: Vec<&str> = lines.clone();
                    out.insert(k, lines[k]);
                    chars = (out.join("\n") + "\n").chars().collect();
                }
            }
        }
    }
    chars.into_iter().collect()
}

/// The committed example, pointed at the committed models, without its
/// deployment's signing key (a file on the companion computer).
fn example_config() -> String {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/propguard.toml"))
        .expect("systemd/propguard.toml");
    let text = text.replace("\"/opt/propguard/onnx\"", "\"onnx\"").replace(
        "\"/var/lib/propguard/identified-model.json\"",
        "\"identified-model.json\"",
    );
    assert!(text.contains("\nsigning_key = ") && text.contains("\nrequire_signing = true"));
    text.replace("\nsigning_key = ", "\n# signing_key = ")
        .replace("\nrequire_signing = true", "\nrequire_signing = false")
}

/// Every field an error may name.
fn known_field(field: &str) -> bool {
    CONFIG_KEYS
        .iter()
        .flat_map(|(s, keys)| {
            keys.iter().map(move |k| {
                if s.is_empty() {
                    k.to_string()
                } else {
                    format!("{s}.{k}")
                }
            })
        })
        .any(|f| f == field)
        || field == "file"
}

fn check_config(text: &str) -> Result<bool, TestCaseError> {
    match Config::from_toml_str(text) {
        Ok(c) => {
            let l = &c.link;
            let s = &c.supervisor;
            prop_assert!(l.autopilot_system_id != 0 && l.system_id != 0);
            prop_assert!((1..=1000).contains(&l.recv_timeout_ms));
            prop_assert!((10..=60_000).contains(&l.link_timeout_ms));
            prop_assert!((1..=10_000).contains(&l.reclaim_after_ms));
            prop_assert!(l.stream_hz.is_finite() && (10.0..=400.0).contains(&l.stream_hz));
            prop_assert!((10..=1000).contains(&s.stale_after_ms) && s.predict_ms <= 100);
            prop_assert!((1..=100).contains(&s.residual_ticks));
            for v in [
                s.always_engage_height_m,
                s.land_speed_m_s,
                s.residual_threshold,
                s.fused_residual_agree,
                s.fused_lstm_agree,
                s.gyro_noise_rad_s,
            ] {
                prop_assert!(v.is_finite(), "{s:?}");
            }
            prop_assert!(c.models.dir.is_dir());
            let back = link::Endpoint::parse(&c.connect.to_string());
            prop_assert_eq!(back, Ok(c.connect.clone()), "the endpoint does not read back");
            Ok(true)
        }
        Err(e) => {
            prop_assert!(!e.reason.trim().is_empty(), "{e:?}");
            let at_byte = e
                .field
                .strip_prefix("at byte ")
                .and_then(|n| n.parse::<usize>().ok())
                .is_some_and(|n| n <= text.len());
            prop_assert!(known_field(&e.field) || at_byte, "unclear field: {e:?}");
            prop_assert!(e.to_string().contains(&e.field));
            Ok(false)
        }
    }
}

#[derive(Debug, Clone)]
enum ConfigCase {
    Arbitrary(String),
    Bytes(Vec<u8>),
    Structured(Vec<Entry>, bool),
    MutatedExample(Vec<Edit>),
    MutatedStructured(Vec<Entry>, Vec<Edit>),
}

fn target_config(cases: u32, random: bool) -> Outcome {
    let example = example_config();
    assert!(
        Config::from_toml_str(&example).is_ok(),
        "the example config validates"
    );
    let strategy = prop_oneof![
        1 => "\\PC{0,200}".prop_map(ConfigCase::Arbitrary),
        1 => prop::collection::vec(any::<u8>(), 0..200).prop_map(ConfigCase::Bytes),
        4 => (prop::collection::vec(entry(), 0..14), prop::bool::weighted(0.9)).prop_map(|(e, d)| ConfigCase::Structured(e, d)),
        3 => prop::collection::vec(edit(), 1..6).prop_map(ConfigCase::MutatedExample),
        2 => (prop::collection::vec(entry(), 0..8), prop::collection::vec(edit(), 1..4)).prop_map(|(e, x)| ConfigCase::MutatedStructured(e, x)),
    ];
    let oks = AtomicU64::new(0);
    let out = fuzz("config", cases, random, strategy, |case| {
        let text = match &case {
            ConfigCase::Arbitrary(s) => s.clone(),
            ConfigCase::Bytes(b) => String::from_utf8_lossy(b).into_owned(),
            ConfigCase::Structured(e, d) => render(e, *d),
            ConfigCase::MutatedExample(x) => apply(&example, x),
            ConfigCase::MutatedStructured(e, x) => apply(&render(e, true), x),
        };
        if check_config(&text)? {
            oks.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    eprintln!(
        "fuzz config: {} texts validated, the rest refused with a field",
        oks.load(Ordering::Relaxed)
    );
    out
}

#[test]
fn fuzz_config() {
    let (cases, random) = budget(CONFIG);
    target_config(cases, random).check();
}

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
                    Err(e) => prop_assert!(!e.0.is_empty(), "{e:?}"),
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
    let out = fuzz("onnx_models", cases, random, model_case(), |case| {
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

// ================================================================ the long budget

/// The fixed long budget of every target, with a random seed:
/// `cargo test --test fuzz_inputs -- --ignored --nocapture`.
#[test]
#[ignore = "long: minutes; run by hand (see the module docs)"]
fn fuzz_long_budget() {
    let started = Instant::now();
    let mut outcomes = vec![
        target_link_bytes(LINK_BYTES.1, true),
        target_daemon_loop(DAEMON_LOOP.1, true),
        target_core_telemetry(CORE_TELEMETRY.1, true),
        target_config(CONFIG.1, true),
    ];
    outcomes.extend(target_onnx_models(ONNX_MODELS.1, true));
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

// ================================================================ reproducers of what the fuzzing found

/// `key =` with nothing after it: toml's error has an empty message, and
/// the config error said only "config `at byte 591`: " (found by `config`,
/// truncating the example config).
#[test]
fn a_missing_value_is_an_error_that_says_so() {
    let text = "[link]\nautopilot_system_id =";
    let e = Config::from_toml_str(text).unwrap_err();
    assert!(e.field.starts_with("at byte"), "{e:?}");
    assert!(!e.reason.trim().is_empty(), "{e:?}");
    check_config(&example_config()[..591]).unwrap();
}

/// A motor-output sample stamped past i64::MAX µs (ACTUATOR_OUTPUT_STATUS
/// carries any u64) made the residual detector's skew `g − c` overflow — a
/// panic with overflow checks, a wrapped time without (found by
/// `core_telemetry`). Samples stamped past `MAX_TIME_US` are now dropped at
/// the state assembler.
#[test]
fn a_time_beyond_i64_is_dropped_not_an_overflow() {
    for choice in [false, true] {
        let mut core = make_core(
            CoreChoice {
                engage: if choice {
                    EngageMode::Always
                } else {
                    EngageMode::OnFault
                },
                after_fault: AfterFault::Hold,
                detector: DetectorKind::Residual,
                residual_threshold: 40.0,
            },
            false,
        );
        core.push(&Telemetry::Status {
            armed: Some(true),
            in_air: Some(true),
        });
        let t_max = VehicleTime::from_us(propguard_core::state::MAX_TIME_US);
        core.push(&Telemetry::Position {
            t: t_max,
            position_ned_m: [0.0, 0.0, -2.0],
            velocity_ned_m_s: [0.0; 3],
        });
        let beyond = Telemetry::MotorOutputs {
            t: VehicleTime::from_us(1 << 63),
            command: [0.5; 4],
            stopped: [false; 4],
        };
        assert_eq!(core.push(&beyond), None);
        assert_eq!(core.assembler.rejected_bad_time, 1);
        let t = core
            .push(&Telemetry::Attitude {
                t: t_max,
                q_wxyz: [1.0, 0.0, 0.0, 0.0],
                rate_body_rad_s: [0.0; 3],
            })
            .expect("a new attitude");
        tick_checked(&mut core, t, &Coverage::default()).unwrap();
        // The same through the link: the sample never becomes telemetry the core takes.
        let m = MavMessage::ACTUATOR_OUTPUT_STATUS(dialect::ACTUATOR_OUTPUT_STATUS_DATA {
            time_usec: u64::MAX,
            active: 4,
            actuator: [0.5; 32],
        });
        let sample = OutputDecoder::new((1000.0, 2000.0))
            .telemetry(&m)
            .expect("telemetry");
        assert_eq!(core.push(&sample), None);
        assert_eq!(core.assembler.rejected_bad_time, 2);
    }
}

/// A key file or airframe file that never ends (`/dev/zero`, a FIFO) was
/// read to the end before anything was checked: start-up ate memory until
/// killed. Only regular files are read now.
#[test]
#[cfg(unix)]
fn an_endless_file_is_refused_not_read() {
    let e = Config::from_toml_str("[link]\nsigning_key = \"/dev/zero\"\n").unwrap_err();
    assert_eq!(e.field, "link.signing_key", "{e}");
    assert!(e.reason.contains("not a regular file"), "{e}");
    let e = Config::from_toml_str("airframe = \"/dev/zero\"\n").unwrap_err();
    assert_eq!(e.field, "airframe", "{e}");
    assert!(e.reason.contains("not a regular file"), "{e}");
}
