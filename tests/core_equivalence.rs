//! What was measured is what flies: the daemon, over MAVLink against the
//! SITL, and the trainer's evaluation path (`propguard_train::fly`, what
//! `eval failure-rate` and `eval tracking` fly), replayed on the same
//! flight, command the same motors tick for tick.
//!
//! One flight: the SITL (no noise, no wind, lock-step) takes off to 5 m
//! under its own flight controller, loses M3 at t = 8 s, and the daemon (its
//! defaults, the committed models through ONNX Runtime) names the loss and
//! flies three motors. Its decision record gives every tick's command; the
//! SITL's truth log gives the state at every tick. The evaluation path is
//! fed that state as `fly::telemetry_at` turns it into telemetry, told the
//! loss at the tick the daemon engaged, and must answer each tick with the
//! daemon's command: within 2e-6 N of thrust with ONNX Runtime on both
//! sides (not bit for bit: see the ODOMETRY note at the assertion), within
//! 2e-6 N with the trainer's MLP (the same weights; its tanh is a rational
//! approximation). The truth log also shows the plant model of the
//! evaluation: each answer acts from the next control period on.

mod common;
#[path = "common/flight.rs"]
mod flight;

use std::collections::BTreeMap;
use std::time::Duration;

use flight::{arm_and_take_off, daemon_with};
use propguard::config::DetectorKind;
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::supervisor::Event;
use propguard_core::Airframe;
use propguard_sitl::server::client::GroundStation;
use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed};
use propguard_sitl::sim::Measurement;
use propguard_sitl::{Failure, SimConfig};
use propguard_train::fly::{telemetry_at, CoreFlight, NoDetector, TrainedPolicy};

const FAIL_AT_S: f64 = 8.0;
const END_S: f64 = 14.0;

/// The truth log's rows at control ticks: (tick ms, measurement, command, source).
fn truth_ticks(path: &std::path::Path) -> BTreeMap<u64, (Measurement, [f64; 4], String)> {
    let text = std::fs::read_to_string(path).expect("truth log");
    let mut out = BTreeMap::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let n = |i: usize| f[i].parse::<f64>().expect("number");
        let t_us = (n(0) * 1e6).round() as u64;
        let row = (
            Measurement {
                t_s: t_us as f64 * 1e-6,
                attitude: nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                    n(7),
                    n(8),
                    n(9),
                    n(10),
                )),
                rate_body_rad_s: nalgebra::Vector3::new(n(11), n(12), n(13)),
                position_ned_m: nalgebra::Vector3::new(n(1), n(2), n(3)),
                velocity_ned_m_s: nalgebra::Vector3::new(n(4), n(5), n(6)),
            },
            [n(18), n(19), n(20), n(21)],
            f[23].to_string(),
        );
        // Rows at whole control ticks are the state the tick measures; the
        // row after one is the first substep the tick's command flew.
        out.insert(t_us, row);
    }
    out
}

#[test]
fn the_evaluation_path_commands_what_the_daemon_commands_tick_for_tick() {
    if !common::ort_dylib_set() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("propguard-equivalence-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (truth_path, record_path) = (dir.join("truth.csv"), dir.join("record.jsonl"));
    let airframe = Airframe::paper();
    let mut sim = SimConfig::new(airframe.clone());
    sim.failures.push(Failure {
        t_s: FAIL_AT_S,
        motor: Motor::M3,
        thrust_scale: 0.0,
    });
    let mut config = ServerConfig::new(LinkAddress::Listen(([127, 0, 0, 1], 0).into()), sim);
    // Real time: the daemon (ONNX Runtime, three models) must be up and
    // hearing the vehicle before the loss at 8 s, also on a loaded machine
    // running the other tests beside it (at 4x it once was not).
    config.speed = Speed::Factor(1.0);
    config.lockstep = Some(Duration::from_millis(500));
    config.truth_log = Some(truth_path.clone());
    config.duration_s = Some(END_S);
    config.exit_on_crash = true;
    config
        .extra_links
        .push(LinkAddress::Listen(([127, 0, 0, 1], 0).into()));
    let server = ServerThread::spawn(config).expect("sitl");
    let gcs_addr = *server.local_addrs().last().unwrap();
    let record = record_path.clone();
    let (token, handle) = daemon_with(server.local_addr(), DetectorKind::Residual, move |f| {
        f.log.record = Some(record);
    });
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            let mut gcs = GroundStation::connect(gcs_addr).await.expect("gcs");
            arm_and_take_off(&mut gcs).await;
        });
    let summary = server
        .join_timeout(Duration::from_secs(120))
        .expect("sitl summary");
    token.cancel();
    let report = handle.join().expect("daemon");
    assert!(summary.vehicle.crash.is_none(), "{summary:?}");

    // The daemon's one takeover, and its command at every tick.
    let engaged: Vec<(f64, MotorHealth, [f64; 3])> = report
        .events
        .iter()
        .filter_map(|e| match e {
            &Event::Engaged {
                t,
                health,
                target_ned_m,
            } => Some((t.as_secs_f64(), health, target_ned_m)),
            _ => None,
        })
        .collect();
    let want = MotorHealth::ALL_WORKING.with_failed(Motor::M3);
    assert_eq!(engaged.len(), 1, "one takeover: {:?}", report.events);
    let (engaged_s, health, target) = engaged[0];
    assert_eq!(health, want);
    let mut daemon: BTreeMap<u64, Option<[f32; 4]>> = BTreeMap::new();
    for line in std::fs::read_to_string(&record_path).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let Some(t_s) = v["t_s"].as_f64() else { continue };
        let cmd = serde_json::from_value::<Option<[f32; 4]>>(v["cmd"].clone()).unwrap();
        daemon.insert((t_s * 1e6).round() as u64, cmd);
    }
    let truth = truth_ticks(&truth_path);
    let _ = std::fs::remove_dir_all(&dir);

    // The evaluation path, fed the same states: once with the daemon's own
    // inference (ONNX Runtime), where it must agree bit for bit, and once
    // with the trainer's MLP, what `eval` flies.
    let max_thrust_n = airframe.motor_max_thrust_n;
    let onnx = |motors: usize| {
        let path = flight::models_dir().join(format!("policy_{motors}.onnx"));
        Box::new(propguard::policy::OnnxPolicy::load(&path, motors, &airframe).unwrap())
            as Box<dyn propguard_core::policy::PolicyModel>
    };
    let trained = |motors: usize| {
        let path = flight::models_dir().join(format!("policy_{motors}.onnx"));
        let file = propguard_train::onnx::PolicyFile::read(&path).unwrap();
        Box::new(TrainedPolicy::new(std::sync::Arc::new(file), &path).unwrap())
            as Box<dyn propguard_core::policy::PolicyModel>
    };
    let replay = |policy: &dyn Fn(usize) -> Box<dyn propguard_core::policy::PolicyModel>| {
        let three = policy(3);
        // The shaping the daemon flies: what the policy file records.
        let measured = three.info().shaping;
        let policies = propguard_core::policy::Policies {
            four: None,
            three: Some(three),
            two: Some(policy(2)),
        };
        let params = propguard::Config::for_airframe("paper")
            .unwrap()
            .supervisor
            .params(measured.as_ref());
        let mut eval = CoreFlight::new(&airframe, params, Box::<NoDetector>::default(), policies);
        let engaged_us = (engaged_s * 1e6).round() as u64;
        let target = nalgebra::Vector3::from(target);
        let (mut compared, mut worst_n, mut unequal) = (0, 0.0f64, 0);
        let mut answers: BTreeMap<u64, [f32; 4]> = BTreeMap::new();
        let (mut delayed, mut late) = (0, Vec::new());
        for (&t_us, (m, applied, source)) in truth.range(engaged_us - 200_000..) {
            // The first substep after a tick flies that tick's acting command:
            // the answer to the tick before.
            if let Some(c) = t_us.checked_sub(12_500).and_then(|k| answers.get(&k)) {
                if source == "override" {
                    let acting: [f64; 4] = c.map(f64::from);
                    if *applied == acting {
                        delayed += 1;
                    } else {
                        late.push(t_us as f64 * 1e-6);
                    }
                }
            }
            if t_us % 10_000 != 0 {
                continue;
            }
            if t_us == engaged_us {
                eval.supervisor.assume_lost(want);
            }
            let (_, out) = eval.step(&telemetry_at(m, true, true, &target));
            if t_us < engaged_us {
                assert_eq!(
                    out.command,
                    None,
                    "t = {} s: commanded before the takeover",
                    t_us as f64 * 1e-6
                );
                continue;
            }
            let Some(&theirs) = daemon.get(&t_us) else {
                continue;
            };
            let theirs =
                theirs.unwrap_or_else(|| panic!("t = {} s: the daemon sent nothing", t_us as f64 * 1e-6));
            let ours = out.command.expect("the evaluation path commanded");
            for (a, b) in ours.iter().zip(&theirs) {
                worst_n = worst_n.max(f64::from((a - b).abs()) * max_thrust_n);
            }
            unequal += usize::from(ours != theirs);
            compared += 1;
            answers.insert(t_us, theirs);
        }
        (compared, worst_n, unequal, delayed, late)
    };
    let (compared, worst_onnx_n, unequal, delayed, late) = replay(&onnx);
    let (_, worst_n, _, _, _) = replay(&trained);
    eprintln!(
        "engaged at {engaged_s:.2} s; {compared} ticks compared: {unequal} differ with ONNX Runtime on both \
         sides, by at most {worst_onnx_n:.2e} N; at most {worst_n:.2e} N with the trainer's MLP; {delayed} periods flew the previous tick's \
         answer, {} another ({} lock-step timeouts)",
        late.len(),
        summary.lockstep_timeouts
    );
    assert!(compared > 400, "only {compared} ticks compared");
    // Not bit for bit even with the same inference: the SITL also streams
    // ODOMETRY (30 Hz), whose velocity the daemon rotates from the body frame
    // and takes in place of LOCAL_POSITION_NED's when it arrives second at the
    // same time stamp; the replay feeds LOCAL_POSITION_NED's alone.
    // Measured 6.7e-7 N; the bound leaves room for other flights.
    assert!(
        worst_onnx_n <= 2e-6,
        "with the same inference the paths differ by {worst_onnx_n} N ({unequal} ticks)"
    );
    assert!(delayed > 400, "only {delayed} delayed periods checked");
    // A period flies an older answer when the lock-step gave up waiting for
    // the new one (a starved daemon; the SITL counts those) and, seen once
    // in a few runs, right after the takeover without a timeout: at most
    // one period in a hundred besides the timeouts.
    assert!(
        late.len() as u64 <= summary.lockstep_timeouts + delayed as u64 / 100,
        "periods that flew another command at {late:?} s, {} lock-step timeouts",
        summary.lockstep_timeouts
    );
    // The trainer's MLP computes tanh by a rational approximation (max error
    // 3.6e-7, train/src/nn.rs): measured 0.8–1.1e-6 N over these flights.
    assert!(worst_n <= 2e-6, "the trainer's MLP differs by {worst_n} N");
}
