//! End to end over loopback UDP: propguard-sitl's server in-process (faster
//! than real time), the daemon connected to it as it would be to a real
//! autopilot, and a ground station (mavlink crate) that arms, takes off to
//! 5 m and injects a motor failure with MAV_CMD_INJECT_FAILURE.
//!
//! What is asserted comes from the SITL's truth log (physics, not the
//! daemon's opinion): fault time, survival, position error after recovery.
//! Needs ONNX Runtime: skipped with a message when ORT_DYLIB_PATH is unset.

mod common;
#[path = "common/flight.rs"]
mod flight;

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use flight::{arm_and_take_off, setpoint};
use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use propguard::config::{AfterFault, EngageMode};
use propguard::RunReport;
use propguard_core::motors::Motor;
use propguard_core::supervisor::Event;
use propguard_core::Airframe;
use propguard_sitl::server::client::GroundStation;
use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed, Summary};
use propguard_sitl::truth_log::TruthRow as Row;
use propguard_sitl::SimConfig;
use tokio_util::sync::CancellationToken;

/// One flight at a time: the machine has two cores.
static SERIAL: Mutex<()> = Mutex::new(());

/// Vehicle seconds per wall second (at most: see `LOCKSTEP`).
const SPEED: f64 = 4.0;
/// Longest wall-clock wait of the SITL for the daemon's override.
const LOCKSTEP: Duration = Duration::from_millis(1000);
/// Failure injected at this vehicle time (s).
const FAIL_AT_S: f64 = 10.0;
/// Flight length (vehicle s).
const DURATION_S: f64 = 30.0;
/// Length of each healthy flight (vehicle s).
const HEALTHY_S: f64 = 60.0;

/// ONNX Runtime and the detector model `file` of [`models_dir`] are there
/// (a skip with a message otherwise).
fn detector_available(file: &str) -> bool {
    if !common::ort_dylib_set() {
        return false;
    }
    if !models_dir().join(file).is_file() {
        eprintln!("skipped: no {file} in {}", models_dir().display());
        return false;
    }
    true
}

/// The committed models, or `PROPGUARD_TEST_MODELS` (to try candidate models end to end).
fn models_dir() -> PathBuf {
    std::env::var_os("PROPGUARD_TEST_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx"))
}

fn read_truth(path: &Path) -> Vec<Row> {
    let file = std::fs::File::open(path).expect("truth log");
    propguard_sitl::truth_log::read(std::io::BufReader::new(file)).expect("truth log parses")
}

/// What one flight showed.
#[derive(Debug)]
struct Outcome {
    summary: Summary,
    report: Option<RunReport>,
    /// First physics step with a motor lost (truth).
    fault_t_s: Option<f64>,
    /// Largest and median distance from the take-off target over the last 10 s.
    error_after_m: (f64, f64),
    /// The truth log.
    rows: Vec<Row>,
}

fn start_daemon(
    addr: std::net::SocketAddr,
    flight: &Flight,
) -> (CancellationToken, std::thread::JoinHandle<RunReport>) {
    let mut file = propguard::config::FileConfig::default();
    file.supervisor.engage = flight.daemon.expect("a daemon flight");
    file.supervisor.after_fault = flight.after_fault;
    file.supervisor.detector = flight.detector;
    file.supervisor.controller = flight.controller;
    file.link.connect = format!("udp:{addr}");
    file.link.reclaim_after_ms = 3;
    if let Some(p) = std::env::var("PROPGUARD_E2E_PREDICT_MS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        file.supervisor.predict_ms = p;
    }
    file.models.dir = models_dir();
    let key_file = flight.signing_key.map(|key| {
        use std::os::unix::fs::PermissionsExt;
        let path = std::env::temp_dir().join(format!("propguard-e2e-{}.key", std::process::id()));
        std::fs::write(&path, key).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        path
    });
    file.link.signing_key = key_file.clone();
    let config = file.validate().expect("config");
    if let Some(p) = key_file {
        let _ = std::fs::remove_file(p);
    }
    let token = CancellationToken::new();
    let stop = token.clone();
    let handle = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(propguard::run(config, stop)).expect("daemon run")
    });
    (token, handle)
}

/// Vehicle time and altitude, asked for by speaking (the SITL answers its last peer).
async fn poll(gcs: &mut GroundStation) -> Option<(f64, f64)> {
    gcs.drain();
    gcs.heartbeat().await.ok()?;
    gcs.wait_for(Duration::from_millis(500), |m| match m {
        MavMessage::LOCAL_POSITION_NED(d) => Some((f64::from(d.time_boot_ms) / 1e3, -f64::from(d.z))),
        _ => None,
    })
    .await
}

/// How the failure is caused.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Injection {
    /// MAV_CMD_INJECT_FAILURE from the ground station at about `FAIL_AT_S`.
    Command,
    /// Scheduled in the simulation at exactly `FAIL_AT_S` (no ground traffic then,
    /// so the latency is not disturbed by the SITL switching peers).
    Scheduled,
    /// `motor` at `FAIL_AT_S`, its opposite 5 s later (scheduled).
    Double,
    /// No failure: a healthy flight.
    None,
}

/// What one flight does.
#[derive(Debug, Clone)]
struct Flight {
    /// The daemon's engage mode (None: the flight controller alone).
    daemon: Option<EngageMode>,
    /// The daemon's `--after-fault`.
    after_fault: AfterFault,
    /// The daemon's fault detector.
    detector: propguard::config::DetectorKind,
    /// What flies three and two motors.
    controller: propguard::config::Controller,
    /// The motor that fails.
    motor: Motor,
    /// How.
    injection: Injection,
    /// Stop the daemon at about this vehicle time.
    kill_daemon_at_s: Option<f64>,
    /// MAVLink 2 signing key of the SITL, the daemon and the ground station.
    signing_key: Option<[u8; 32]>,
    /// At this vehicle time the ground station (on its own SITL port) sends
    /// SET_POSITION_TARGET_LOCAL_NED to this NED position (m).
    setpoint: Option<(f64, [f32; 3])>,
    /// Flight length (vehicle s).
    duration_s: f64,
    /// When a scheduled failure happens (vehicle s).
    fail_at_s: f64,
    /// At this vehicle time a ground station without the signing key sends
    /// a forced DISARM to the daemon's SITL port.
    intruder_at_s: Option<f64>,
}

impl Flight {
    fn new(daemon: Option<EngageMode>, motor: Motor, injection: Injection) -> Flight {
        Flight {
            daemon,
            after_fault: AfterFault::Hold,
            detector: propguard::config::DetectorKind::Residual,
            controller: propguard::config::Controller::Ppo,
            motor,
            injection,
            kill_daemon_at_s: None,
            signing_key: None,
            setpoint: None,
            duration_s: DURATION_S,
            fail_at_s: FAIL_AT_S,
            intruder_at_s: None,
        }
    }
}

/// One flight; with `kill_daemon_at_s`, the daemon is stopped at about that vehicle time.
fn fly_engaging(
    daemon: Option<EngageMode>,
    motor: Motor,
    injection: Injection,
    kill_daemon_at_s: Option<f64>,
) -> Outcome {
    fly_flight(&Flight {
        kill_daemon_at_s,
        ..Flight::new(daemon, motor, injection)
    })
}

fn fly_flight(flight: &Flight) -> Outcome {
    let Flight {
        daemon,
        motor,
        injection,
        kill_daemon_at_s,
        ..
    } = flight.clone();
    let with_daemon = daemon.is_some();
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // The wall clock of this flight starts once it has the machine (not while
    // it waited for the lock: then the daemon would be stopped too early).
    let started = std::time::Instant::now();
    let log = std::env::temp_dir().join(format!(
        "propguard-e2e-{}-{}-{}.csv",
        std::process::id(),
        motor.number(),
        with_daemon
    ));
    let mut config = ServerConfig::new(
        LinkAddress::Listen(([127, 0, 0, 1], 0).into()),
        SimConfig::new(Airframe::paper()),
    );
    config.speed = Speed::Factor(SPEED);
    // The vehicle waits for the daemon's answer to each attitude once the
    // daemon has the motors: a loaded test machine cannot make it late.
    config.lockstep = Some(LOCKSTEP);
    config.vehicle.allow_failure_injection = true;
    config.truth_log = Some(log.clone());
    config.duration_s = Some(flight.duration_s);
    config.exit_on_crash = true;
    config.signing_key = flight.signing_key;
    if flight.setpoint.is_some() {
        config
            .extra_links
            .push(LinkAddress::Listen(([127, 0, 0, 1], 0).into()));
    }
    let scheduled: Vec<(f64, Motor)> = match injection {
        Injection::Scheduled => vec![(flight.fail_at_s, motor)],
        Injection::Double => vec![(FAIL_AT_S, motor), (FAIL_AT_S + 5.0, motor.opposite())],
        Injection::Command | Injection::None => vec![],
    };
    for (t_s, motor) in scheduled {
        config.vehicle.sim.failures.push(propguard_sitl::Failure {
            t_s,
            motor,
            thrust_scale: 0.0,
        });
    }
    let server = ServerThread::spawn(config).expect("sitl");
    let addr = server.local_addr();
    let gcs_addr = *server.local_addrs().last().unwrap();
    let daemon = daemon.map(|_| start_daemon(addr, flight));

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut gcs = GroundStation::connect_signed(gcs_addr, flight.signing_key)
            .await
            .expect("gcs");
        arm_and_take_off(&mut gcs).await;
        if let Some((t_s, [x, y, z])) = flight.setpoint {
            // Vehicle time, read from the ground station's own link (lock-step
            // may run it slower than SPEED times the wall clock).
            let wall_deadline = tokio::time::Instant::now() + Duration::from_secs(60);
            while poll(&mut gcs).await.is_none_or(|(t, _)| t < t_s) {
                assert!(
                    tokio::time::Instant::now() < wall_deadline,
                    "never reached t = {t_s} s"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let setpoint = setpoint(x, y, z);
            // A few times over half a second of vehicle time, as a ground station would.
            for _ in 0..5 {
                gcs.send(&setpoint).await.expect("setpoint");
                tokio::time::sleep(Duration::from_secs_f64(0.1 / SPEED)).await;
            }
        }
        if let Some(t_s) = flight.intruder_at_s {
            tokio::time::sleep_until((started + Duration::from_secs_f64(t_s / SPEED)).into()).await;
            let intruder = GroundStation::connect(addr).await.expect("intruder");
            let disarm = MavMessage::COMMAND_LONG(dialect::COMMAND_LONG_DATA {
                param1: 0.0,
                param2: 21196.0, // force, even in flight
                command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                target_system: 1,
                target_component: 1,
                ..Default::default()
            });
            for _ in 0..5 {
                intruder.send(&disarm).await.expect("intruder send");
                tokio::time::sleep(Duration::from_secs_f64(0.05 / SPEED)).await;
            }
        }
        if injection != Injection::Command {
            return;
        }
        let wall_deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        loop {
            tokio::time::sleep(Duration::from_millis(400)).await;
            assert!(
                tokio::time::Instant::now() < wall_deadline,
                "never reached 5 m by t = {FAIL_AT_S} s"
            );
            if let Some((t, alt)) = poll(&mut gcs).await {
                if t >= FAIL_AT_S - 0.5 / SPEED && alt > 4.5 {
                    break;
                }
            }
        }
        // Once: the SITL answers only its last peer, so once the daemon
        // overrides at 100 Hz the ACK may go to the daemon; the truth log
        // says whether the failure happened.
        let inject = gcs
            .command(
                MavCmd::MAV_CMD_INJECT_FAILURE,
                [
                    dialect::FailureUnit::FAILURE_UNIT_SYSTEM_MOTOR as u8 as f32,
                    dialect::FailureType::FAILURE_TYPE_OFF as u8 as f32,
                    f32::from(motor.number()),
                    0.,
                    0.,
                    0.,
                    0.,
                ],
                Duration::from_millis(500),
            )
            .await;
        assert_ne!(
            inject,
            Some(MavResult::MAV_RESULT_DENIED),
            "failure injection refused"
        );
    });
    let mut daemon = daemon;
    let mut early_report = None;
    if let Some(at) = kill_daemon_at_s {
        let wall = Duration::from_secs_f64(at / SPEED);
        std::thread::sleep(wall.saturating_sub(started.elapsed()));
        if let Some((token, handle)) = daemon.take() {
            token.cancel();
            early_report = Some(handle.join().expect("daemon thread"));
        }
    }
    let summary = server
        .join_timeout(Duration::from_secs_f64(flight.duration_s / SPEED * 3.0 + 30.0))
        .expect("sitl summary");
    let report = daemon
        .map(|(token, handle)| {
            token.cancel();
            handle.join().expect("daemon thread")
        })
        .or(early_report);
    let rows = read_truth(&log);
    if let Some(dir) = std::env::var_os("PROPGUARD_E2E_KEEP") {
        let _ = std::fs::copy(&log, Path::new(&dir).join(log.file_name().unwrap()));
    }
    let _ = std::fs::remove_file(&log);
    let fault_t_s = rows.iter().find(|r| r.health_mask != 0b1111).map(|r| r.t_s);
    let end = rows.last().map_or(0.0, |r| r.t_s);
    let mut errors: Vec<f64> = rows
        .iter()
        .filter(|r| r.t_s >= end - 10.0)
        .map(|r| {
            (r.position_ned_m[0].powi(2) + r.position_ned_m[1].powi(2) + (r.position_ned_m[2] + 5.0).powi(2))
                .sqrt()
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let error_after_m = (
        errors.last().copied().unwrap_or(f64::NAN),
        errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN),
    );
    Outcome {
        summary,
        report,
        fault_t_s,
        error_after_m,
        rows,
    }
}

#[test]
fn motor_1_failure_is_detected_and_the_three_motor_policy_keeps_it_flying() {
    if !common::ort_dylib_set() {
        return;
    }
    check_recovery(Motor::M1, Injection::Command);
}

#[test]
fn every_single_motor_failure_is_detected_and_survived() {
    if !common::ort_dylib_set() {
        return;
    }
    // A failure time per motor, uniform in [10, 16) s of vehicle time, from a
    // seed printed here (PROPGUARD_E2E_SEED replays one).
    let seed = std::env::var("PROPGUARD_E2E_SEED")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64)
        });
    eprintln!("failure times from PROPGUARD_E2E_SEED={seed}");
    let mut state = seed;
    for motor in Motor::ALL {
        // splitmix64
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        let fail_at_s = 10.0 + 6.0 * (z >> 11) as f64 / (1u64 << 53) as f64;
        check_detection_at(
            motor,
            Injection::Scheduled,
            propguard::config::DetectorKind::Residual,
            fail_at_s,
        );
    }
}

/// The LSTM detector (and its fusion with the residual) in the daemon,
/// through MAVLink: the lost motor named and the vehicle kept flying (the
/// first loss, which the 4→3 LSTM watches; see `propguard::build_core`).
#[test]
fn the_lstm_and_the_fused_detectors_name_the_lost_motor_in_flight() {
    if !detector_available("detector_4to3.onnx") {
        return;
    }
    check_detection_at(
        Motor::M3,
        Injection::Scheduled,
        propguard::config::DetectorKind::Lstm,
        FAIL_AT_S,
    );
    check_detection_at(
        Motor::M2,
        Injection::Scheduled,
        propguard::config::DetectorKind::Fused,
        FAIL_AT_S,
    );
}

fn check_recovery(want: Motor, injection: Injection) {
    check_detection_at(
        want,
        injection,
        propguard::config::DetectorKind::Residual,
        FAIL_AT_S,
    );
}

/// `want` fails at `fail_at_s` (scheduled) or about then (command): the
/// daemon names it within 0.5 s, flies the 3-motor policy and the vehicle
/// survives within 3 m of its target.
fn check_detection_at(
    want: Motor,
    injection: Injection,
    detector: propguard::config::DetectorKind,
    fail_at_s: f64,
) {
    let mut flight = Flight::new(Some(EngageMode::OnFault), want, injection);
    flight.detector = detector;
    flight.fail_at_s = fail_at_s;
    let o = fly_flight(&flight);
    let report = o.report.as_ref().expect("daemon report");
    let fault_t = o.fault_t_s.expect("the failure was injected");
    let (t_detect, motor, p) = report
        .events
        .iter()
        .find_map(|e| match e {
            Event::Fault {
                t,
                motor,
                probability,
                ..
            } => Some((t.as_secs_f64(), *motor, *probability)),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no fault detected; events {:?}", report.events));
    let engaged = report.events.iter().any(|e| {
        matches!(e, Event::Engaged { health, .. } if health.working_count() == 3 && !health.is_working(want))
    });
    let latency_s = t_detect - fault_t;
    eprintln!(
        "E2E {want} ({injection:?}): fault at {fault_t:.3} s, detected {motor} at {t_detect:.3} s (latency {:.0} ms, p={p:.3}); \
         crashed={}; error over the last 10 s: max {:.2} m, median {:.2} m; ticks {} stale {} commands {} \
         streams {:?} Hz; link {:?}",
        latency_s * 1e3,
        o.summary.crashed(),
        o.error_after_m.0,
        o.error_after_m.1,
        report.ticks,
        report.stale_ticks,
        report.commands_sent,
        report.stream_hz,
        report.link,
    );
    assert_eq!(motor, want, "wrong motor");
    assert!((0.0..0.5).contains(&latency_s), "latency {latency_s} s");
    assert!(engaged, "3-motor policy not engaged: {:?}", report.events);
    assert!(!o.summary.crashed(), "crashed: {:?}", o.summary.to_json());
    assert!(
        o.error_after_m.0 < 3.0,
        "position error after recovery {:?}",
        o.error_after_m
    );
    assert!(
        report.commands_sent > 100,
        "few overrides: {}",
        report.commands_sent
    );
}

#[test]
fn without_the_daemon_the_same_failure_crashes() {
    let o = fly_engaging(None, Motor::M1, Injection::Command, None);
    eprintln!(
        "control (FC alone): fault at {:?} s, crashed={} {:?}",
        o.fault_t_s,
        o.summary.crashed(),
        o.summary.vehicle.crash
    );
    assert!(o.fault_t_s.is_some());
    assert!(
        o.summary.crashed(),
        "the FC alone survived a motor loss: the scenario proves nothing"
    );
}

#[test]
fn a_healthy_flight_is_never_taken_over() {
    if !common::ort_dylib_set() {
        return;
    }
    let mut detectors = vec![propguard::config::DetectorKind::Residual];
    if models_dir().join("detector_4to3.onnx").is_file() {
        detectors.extend([
            propguard::config::DetectorKind::Lstm,
            propguard::config::DetectorKind::Fused,
        ]);
    }
    for detector in detectors {
        healthy_flight_by(detector);
    }
}

fn healthy_flight_by(detector: propguard::config::DetectorKind) {
    let mut flight = Flight::new(Some(EngageMode::OnFault), Motor::M1, Injection::None);
    flight.detector = detector;
    flight.duration_s = HEALTHY_S;
    let o = fly_flight(&flight);
    let report = o.report.expect("daemon report");
    eprintln!(
        "healthy ({detector:?}): crashed={} events {:?} ticks {} commands {}",
        o.summary.crashed(),
        report.events,
        report.ticks,
        report.commands_sent
    );
    assert!(o.fault_t_s.is_none());
    assert!(!o.summary.crashed());
    assert!(
        report.events.is_empty(),
        "takeover in healthy flight: {:?}",
        report.events
    );
    assert_eq!(report.commands_sent, 0);
    assert_eq!(o.summary.vehicle.overrides.accepted, 0);
    assert!(
        report.ticks as f64 > 0.9 * 100.0 * (HEALTHY_S - 1.0),
        "ticks {}",
        report.ticks
    );
}

/// M1 at 10 s, M2 at 15 s: both detected (30 ms each) and flown on the two
/// remaining motors to the end. Free-running, this flight crashed 3.7–11 s
/// after the second failure: the SITL ran ahead of a descheduled daemon, so
/// the command acted one *or more* periods late, and the daemon's state
/// prediction (`supervisor.predict_ms`, one period) was then wrong. With the
/// SITL in lock-step (exactly one period, as predicted) it survived 6 of 6
/// runs, four of them with two busy loops beside it on the 2-core machine.
#[test]
fn opposing_double_failure_is_flown_on_two_motors() {
    if !common::ort_dylib_set() {
        return;
    }
    check_opposing_double_failure(propguard::config::DetectorKind::Residual);
}

/// `detector = "lstm"` flies both LSTMs: M1 at 10 s, M2 at 15 s, each named
/// by its own model (the 3→2 window fills from 3 s after the first loss, so
/// it watches from 15 s on), and nothing in between.
#[test]
fn the_lstm_detectors_name_both_losses_of_an_opposing_pair() {
    if !detector_available("detector_3to2.onnx") {
        return;
    }
    check_opposing_double_failure(propguard::config::DetectorKind::Lstm);
}

/// M1 lost at 10 s, M2 at 15 s under `detector`: both named in order, the
/// second no earlier than its loss and within 1 s, flown on two motors to
/// the end.
fn check_opposing_double_failure(detector: propguard::config::DetectorKind) {
    let mut flight = Flight::new(Some(EngageMode::OnFault), Motor::M1, Injection::Double);
    flight.detector = detector;
    let o = fly_flight(&flight);
    let report = o.report.expect("daemon report");
    let faults = flight::faults(&report);
    eprintln!(
        "E2E {detector:?}, double M1+M2: faults {faults:?}; crashed={} {:?}; error over the last 10 s: max {:.2} m, \
         median {:.2} m",
        o.summary.crashed(),
        o.summary.vehicle.crash,
        o.error_after_m.0,
        o.error_after_m.1
    );
    assert_eq!(
        faults.iter().map(|f| f.1).collect::<Vec<_>>(),
        [Motor::M1, Motor::M2],
        "{faults:?}"
    );
    let second_at = FAIL_AT_S + 5.0;
    assert!(
        faults[0].0 - FAIL_AT_S < 0.5 && faults[1].0 >= second_at && faults[1].0 - second_at < 1.0,
        "{faults:?}"
    );
    assert!(report
        .events
        .iter()
        .any(|e| matches!(e, Event::Engaged { health, .. } if health.working_count() == 2)));
    assert!(
        !o.summary.crashed(),
        "crashed on two motors: {:?}",
        o.summary.vehicle.crash
    );
}

/// `supervisor.controller = "model-based"` through MAVLink: M1 lost at 10 s
/// and its opposite at 15 s. The model-based controller flies the two motors
/// beside the first loss and commands the opposite one to zero, so the
/// second loss takes nothing away and need not be named.
#[test]
fn the_model_based_controller_flies_a_single_then_an_opposing_double_loss() {
    check_model_based(Motor::M1, Injection::Double);
}

/// The model-based controller through MAVLink after a single loss (M3).
#[test]
fn the_model_based_controller_flies_a_single_loss() {
    check_model_based(Motor::M3, Injection::Scheduled);
}

/// `motor` lost (and with [`Injection::Double`] its opposite 5 s later) under
/// the model-based controller: the first loss named within 0.5 s, only lost
/// motors named (a single loss exactly once), the vehicle flying within 3 m
/// of its target to the end on the controller's overrides.
fn check_model_based(motor: Motor, injection: Injection) {
    if !common::ort_dylib_set() {
        return;
    }
    let mut flight = Flight::new(Some(EngageMode::OnFault), motor, injection);
    flight.controller = propguard::config::Controller::ModelBased;
    let o = fly_flight(&flight);
    let report = o.report.expect("daemon report");
    let faults = flight::faults(&report);
    eprintln!(
        "E2E model-based, {motor} ({injection:?}): faults {faults:?}; crashed={} {:?}; error over the last 10 s: \
         max {:.2} m, median {:.2} m; commands {}",
        o.summary.crashed(),
        o.summary.vehicle.crash,
        o.error_after_m.0,
        o.error_after_m.1,
        report.commands_sent
    );
    let lost = match injection {
        Injection::Double => vec![motor, motor.opposite()],
        _ => vec![motor],
    };
    assert_eq!(faults.first().map(|f| f.1), Some(motor), "{faults:?}");
    assert!(faults[0].0 - FAIL_AT_S < 0.5, "{faults:?}");
    assert!(
        faults.iter().all(|f| lost.contains(&f.1)),
        "a healthy motor named: {faults:?}"
    );
    if injection != Injection::Double {
        assert_eq!(faults.len(), 1, "{faults:?}");
    }
    assert!(!o.summary.crashed(), "crashed: {:?}", o.summary.vehicle.crash);
    assert!(o.error_after_m.0 < 3.0, "position error {:?}", o.error_after_m);
    assert!(
        report.commands_sent > 1000,
        "few overrides: {}",
        report.commands_sent
    );
}

#[test]
fn always_mode_flies_the_four_motor_policy_from_take_off_then_three() {
    if !common::ort_dylib_set() {
        return;
    }
    let o = fly_engaging(Some(EngageMode::Always), Motor::M2, Injection::Scheduled, None);
    let report = o.report.expect("daemon report");
    let engaged: Vec<(f64, usize)> = report
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Engaged { t, health, .. } => Some((t.as_secs_f64(), health.working_count())),
            _ => None,
        })
        .collect();
    eprintln!(
        "E2E always mode, M2 at {FAIL_AT_S} s: engaged {engaged:?}; events {:?}; crashed={}; error over the last \
         10 s: max {:.2} m, median {:.2} m",
        report.events,
        o.summary.crashed(),
        o.error_after_m.0,
        o.error_after_m.1
    );
    assert_eq!(engaged.first().map(|e| e.1), Some(4), "4-motor policy first");
    assert!(
        engaged[0].0 < FAIL_AT_S - 2.0,
        "4-motor policy engaged late: {engaged:?}"
    );
    assert!(
        engaged.iter().any(|e| e.1 == 3),
        "no 3-motor takeover: {engaged:?}"
    );
    assert!(!o.summary.crashed(), "crashed: {:?}", o.summary.vehicle.crash);
}

#[test]
fn when_the_daemon_stops_while_engaged_the_autopilot_takes_the_motors_back() {
    if !common::ort_dylib_set() {
        return;
    }
    let o = fly_engaging(
        Some(EngageMode::OnFault),
        Motor::M1,
        Injection::Scheduled,
        Some(15.0),
    );
    let report = o.report.expect("daemon report");
    let overrides = o.summary.vehicle.overrides;
    eprintln!(
        "daemon stopped at ~15 s: events {:?}; override timeouts {}; crashed={} {:?}",
        report.events,
        overrides.timeouts,
        o.summary.crashed(),
        o.summary.vehicle.crash
    );
    assert!(
        report.events.iter().any(|e| matches!(e, Event::Released { .. })),
        "release not said"
    );
    assert!(overrides.accepted > 100, "never overrode");
    assert_eq!(
        overrides.timeouts, 1,
        "the override must time out once the daemon is gone"
    );
    // The autopilot alone cannot fly three motors: the stop is visible as a crash.
    assert!(o.summary.crashed());
}

/// The first Fault event's (vehicle time, motor), and the latency from the truth's failure time.
fn detection(o: &Outcome) -> (f64, Motor, f64) {
    let report = o.report.as_ref().expect("daemon report");
    let fault_t = o.fault_t_s.expect("the failure was injected");
    let (t, motor) = *flight::faults(report)
        .first()
        .unwrap_or_else(|| panic!("no fault detected; events {:?}", report.events));
    (t, motor, t - fault_t)
}

/// SITL, daemon and ground station all sign (MAVLink 2 signing, one key): the
/// SITL ignores unsigned packets and the daemon only hears signed ones, so this
/// flight only survives if the daemon's signed requests and overrides arrive.
/// A stranger without the key sending a forced DISARM to the daemon's port 3 s
/// after the takeover is ignored (a disarmed vehicle would fall).
/// Free-running, 2 of 5 clean-clone CI runs crashed after a 30 ms detection:
/// the SITL briefly sends its replies to any datagram's sender, the
/// stranger's included, so the daemon lost its telemetry while engaged and
/// the vehicle flew on without it. Lock-step, the vehicle waits for the
/// daemon meanwhile; 6 of 6 runs passed, four under load.
#[test]
fn a_signed_flight_detects_and_survives_and_an_unsigned_sender_is_ignored() {
    if !common::ort_dylib_set() {
        return;
    }
    let key = [0x3c; 32];
    let o = fly_flight(&Flight {
        signing_key: Some(key),
        intruder_at_s: Some(FAIL_AT_S + 3.0),
        ..Flight::new(Some(EngageMode::OnFault), Motor::M3, Injection::Scheduled)
    });
    let report = o.report.as_ref().expect("daemon report");
    let (t, motor, latency_s) = detection(&o);
    eprintln!(
        "E2E signed M3: detected {motor} at {t:.3} s (latency {:.0} ms); crashed={}; error over the last 10 s: \
         max {:.2} m, median {:.2} m; link {:?}; SITL overrides {:?}",
        latency_s * 1e3,
        o.summary.crashed(),
        o.error_after_m.0,
        o.error_after_m.1,
        report.link,
        o.summary.vehicle.overrides
    );
    assert_eq!(motor, Motor::M3);
    assert!((0.0..0.5).contains(&latency_s), "latency {latency_s} s");
    assert!(!o.summary.crashed(), "crashed: {:?}", o.summary.vehicle.crash);
    assert!(o.error_after_m.0 < 3.0, "{:?}", o.error_after_m);
    assert!(
        o.summary.vehicle.overrides.accepted > 100,
        "signed overrides not taken"
    );
    assert_eq!((report.link.unsigned, report.link.bad_signature), (0, 0));
    assert!(report.link.accepted > 2000, "{:?}", report.link);
}

/// An unsigned ground station cannot command a signed SITL (checked from the
/// SITL's side; the daemon's side is in daemon_link.rs).
#[test]
fn a_signed_sitl_ignores_an_unsigned_ground_station() {
    let mut config = ServerConfig::new(
        LinkAddress::Listen(([127, 0, 0, 1], 0).into()),
        SimConfig::new(Airframe::paper()),
    );
    config.speed = Speed::Factor(SPEED);
    config.duration_s = Some(4.0);
    config.signing_key = Some([0x3c; 32]);
    let server = ServerThread::spawn(config).expect("sitl");
    let addr = server.local_addr();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut unsigned = GroundStation::connect(addr).await.expect("gcs");
        let arm = unsigned
            .command(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0., 0., 0., 0., 0., 0.],
                Duration::from_millis(300),
            )
            .await;
        assert_eq!(arm, None, "an unsigned ARM was answered");
    });
    let summary = server.join_timeout(Duration::from_secs(20)).expect("summary");
    assert_eq!(summary.vehicle.counts.gcs_heartbeats, 0);
    assert!(!summary.to_json()["armed"].as_bool().unwrap_or(false));
}

/// `--after-fault land`: after the takeover on three motors the daemon
/// descends at `supervisor.land_speed_m_s` (0.5 m/s), touches down without a
/// crash (the SITL calls a touchdown faster than 1 m/s or tilted past 30° a
/// crash) and cuts the motors on the ground. With the supervisor's landing
/// rules as committed, 29 of 29 landings over the four motors were clean
/// (the first version crashed 2 of 2, touching down tilted). Free-running,
/// in one clean-clone CI run (other tests beside it) the M3 landing tipped
/// over at touchdown (4.1 m/s, 37°) — a late daemon; lock-step, 6 of 6
/// runs landed both motors cleanly, four under load.
#[test]
fn after_fault_land_descends_and_ends_on_the_ground() {
    if !common::ort_dylib_set() {
        return;
    }
    for motor in [Motor::M2, Motor::M3] {
        check_landing(motor);
    }
}

fn check_landing(want: Motor) {
    let o = fly_flight(&Flight {
        after_fault: AfterFault::Land,
        duration_s: 50.0,
        ..Flight::new(Some(EngageMode::OnFault), want, Injection::Scheduled)
    });
    let (t, motor, latency_s) = detection(&o);
    let alt_at = |t_s: f64| {
        o.rows
            .iter()
            .find(|r| r.t_s >= t_s)
            .map_or(f64::NAN, |r| -r.position_ned_m[2])
    };
    let touchdown = o
        .rows
        .iter()
        .find(|r| r.t_s > FAIL_AT_S && -r.position_ned_m[2] < 0.001)
        .map(|r| r.t_s);
    let last = o.rows.last().expect("truth rows");
    let tail: Vec<&Row> = o.rows.iter().filter(|r| r.t_s >= last.t_s - 5.0).collect();
    eprintln!(
        "E2E land {want}: detected {motor} at {t:.3} s ({:.0} ms); altitude at fail+1 s {:.2} m, +5 s {:.2} m; \
         touchdown {touchdown:?} s; final {:?}; crashed={} {:?}; events {:?}",
        latency_s * 1e3,
        alt_at(FAIL_AT_S + 1.0),
        alt_at(FAIL_AT_S + 5.0),
        last.position_ned_m,
        o.summary.crashed(),
        o.summary.vehicle.crash,
        o.report.as_ref().map(|r| &r.events)
    );
    assert_eq!(motor, want);
    assert!(!o.summary.crashed(), "crashed: {:?}", o.summary.vehicle.crash);
    // It came down under control: still flying a second after the failure, lower 5 s after it.
    assert!(
        alt_at(FAIL_AT_S + 1.0) > 3.5,
        "fell: {:.2} m",
        alt_at(FAIL_AT_S + 1.0)
    );
    assert!(
        alt_at(FAIL_AT_S + 5.0) < alt_at(FAIL_AT_S + 1.0) - 1.0,
        "not descending"
    );
    let touchdown = touchdown.expect("never touched down");
    // 4.4 m at 0.5 m/s, the last 0.6 m at 0.1 m/s, then waiting for a level moment
    // (flown: 13–30 s).
    assert!(touchdown - FAIL_AT_S < 35.0, "touchdown at {touchdown:.1} s");
    // On the ground, motors off, for the last 5 s, near where it failed.
    assert!(
        tail.iter().all(|r| -r.position_ned_m[2] < 0.001),
        "not on the ground at the end"
    );
    assert!(
        tail.iter().all(|r| r.command == [0.0; 4]),
        "motors still running on the ground"
    );
    let drift = (last.position_ned_m[0].powi(2) + last.position_ned_m[1].powi(2)).sqrt();
    assert!(drift < 3.0, "landed {drift:.2} m from the take-off point");
}

/// `--after-fault follow`: after the takeover the ground station sends a new
/// position target to the autopilot (SET_POSITION_TARGET_LOCAL_NED); the
/// daemon follows the autopilot's POSITION_TARGET_LOCAL_NED there on three
/// motors. Stated error: median distance to the new target over the last
/// 5 s under 1 m, largest under 2 m.
#[test]
fn after_fault_follow_flies_to_a_target_sent_after_the_takeover() {
    if !common::ort_dylib_set() {
        return;
    }
    let target = [2.0f32, -1.5, -6.0];
    let sent_at = FAIL_AT_S + 4.0;
    let o = fly_flight(&Flight {
        after_fault: AfterFault::Follow,
        setpoint: Some((sent_at, target)),
        ..Flight::new(Some(EngageMode::OnFault), Motor::M4, Injection::Scheduled)
    });
    let report = o.report.as_ref().expect("daemon report");
    let (t, motor, latency_s) = detection(&o);
    let dist = |r: &Row| {
        ((r.position_ned_m[0] - f64::from(target[0])).powi(2)
            + (r.position_ned_m[1] - f64::from(target[1])).powi(2)
            + (r.position_ned_m[2] - f64::from(target[2])).powi(2))
        .sqrt()
    };
    let end = o.rows.last().map_or(0.0, |r| r.t_s);
    let mut last5: Vec<f64> = o.rows.iter().filter(|r| r.t_s >= end - 5.0).map(dist).collect();
    last5.sort_by(f64::total_cmp);
    let (median, max) = (last5[last5.len() / 2], *last5.last().unwrap());
    let before = o.rows.iter().find(|r| r.t_s >= sent_at).map_or(f64::NAN, dist);
    eprintln!(
        "E2E follow M4: detected {motor} at {t:.3} s ({:.0} ms); distance to the new target when sent {before:.2} m, \
         over the last 5 s median {median:.2} m, max {max:.2} m; final {:?}; crashed={}; events {:?}",
        latency_s * 1e3,
        o.rows.last().map(|r| r.position_ned_m),
        o.summary.crashed(),
        report.events
    );
    assert_eq!(motor, Motor::M4);
    assert!(!o.summary.crashed(), "crashed: {:?}", o.summary.vehicle.crash);
    assert!(before > 2.5, "the target was not new: {before:.2} m");
    assert!(
        median < 1.0 && max < 2.0,
        "median {median:.2} m, max {max:.2} m from the new target"
    );
}
