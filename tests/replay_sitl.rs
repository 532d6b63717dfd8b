//! `propguard replay` against the live daemon: a ground station records the
//! SITL's telemetry as a tlog while the daemon flies (noise, gusts, a motor
//! lost at 10 s); replayed detect-only through the same decision core, the
//! log must give the daemon's live verdict, on the same tick. A healthy
//! flight's log must give none. The live daemon's own record of the same
//! flight (`--record F.mcap`) must open as MCAP with every channel.

mod common;
#[path = "common/flight.rs"]
mod flight;
#[path = "common/ulog.rs"]
mod ulog;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use propguard::config::{DetectorKind, EngageMode, FileConfig};
use propguard::replay::{
    read_mcap_samples, read_tlog, read_ulog_samples, replay, replay_recorded, write_tlog, LoggedMessage,
    Recorded,
};
use propguard_core::motors::Motor;
use propguard_sitl::server::client::vehicle_time_s;
use propguard_sitl::Failure;

/// Fly with the daemon (its record to `record`), record the ground
/// station's link; (tlog, live verdicts).
fn fly_and_record(
    failures: Vec<Failure>,
    until_s: f64,
    seed: u64,
    record: Option<PathBuf>,
) -> (Vec<u8>, Vec<(f64, Motor)>) {
    let lockstep = Some(Duration::from_millis(1000));
    let server = flight::sitl(seed, 4.0, lockstep, until_s + 2.0, failures);
    let (stop, daemon) = flight::daemon_with(server.local_addr(), DetectorKind::Residual, |f| {
        f.log.record = record;
    });
    let start = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64;
    let t0 = std::time::Instant::now();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let logged = rt.block_on(async {
        let mut gcs = flight::take_off(server.local_addrs()[1]).await;
        let mut logged: Vec<(u64, MavMessage)> = Vec::new();
        let mut t_s = 0.0;
        while t_s < until_s {
            let Some(m) = gcs.next(Duration::from_millis(500)).await else {
                let _ = gcs.heartbeat().await;
                continue;
            };
            if let Some(t) = vehicle_time_s(&m) {
                t_s = f64::max(t_s, t);
            }
            logged.push((start + t0.elapsed().as_micros() as u64, m));
        }
        logged
    });
    stop.cancel();
    let report = daemon.join().expect("daemon");
    let _ = server.stop();
    (write_tlog(&logged, (1, 1)), flight::faults(&report))
}

fn config() -> propguard::Config {
    let mut f = FileConfig::default();
    f.supervisor.engage = EngageMode::Never;
    f.models.dir = flight::models_dir();
    f.validate().expect("config")
}

#[test]
fn a_replayed_tlog_names_the_motor_on_the_tick_the_live_daemon_did() {
    if !common::ort_dylib_set() {
        return;
    }
    let failure = Failure {
        t_s: 10.0,
        motor: Motor::M3,
        thrust_scale: 0.0,
    };
    let dir = std::env::temp_dir().join(format!("propguard-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mcap_path = dir.join("flight.mcap");
    let (tlog, live) = fly_and_record(vec![failure], 16.0, 11, Some(mcap_path.clone()));
    let (messages, bad) = read_tlog(&tlog).unwrap();
    assert_eq!(bad, 0);
    let r = replay(&config(), &messages).expect("replay");
    let replayed: Vec<(f64, u8)> = r.faults().iter().map(|f| (f.0, f.1)).collect();
    eprintln!(
        "live {live:?}; replayed {replayed:?}; stream {:?} Hz, {} ticks",
        r.report.stream_hz, r.report.ticks
    );
    let (live_t, live_motor) = *live.first().expect("the live daemon named the loss");
    assert_eq!(live_motor, Motor::M3);
    let (t, motor) = *replayed.first().expect("the replay named the loss");
    assert_eq!(motor, 3, "{replayed:?}");
    assert!((t - live_t).abs() <= 0.01 + 1e-9, "replay {t} s, live {live_t} s");
    assert_eq!(replayed.len(), live.len(), "live {live:?}, replayed {replayed:?}");
    check_mcap_record(&mcap_path, &dir);
    // The same flight as PX4 would log it (ULog): the same verdict.
    let ulog = dir.join("flight.ulg");
    std::fs::write(&ulog, ulog::write_ulog(&decoded(&messages))).unwrap();
    let (samples, source) = read_ulog_samples(&std::fs::read(&ulog).unwrap(), (1000.0, 2000.0)).unwrap();
    assert_eq!(source.motors_from, Some("actuator_motors"));
    assert_eq!(source.rates_from, Some("vehicle_angular_velocity"));
    let as_ulog = replay_recorded(&config(), Recorded::Samples(&samples)).expect("replay of the ULog");
    let as_ulog: Vec<(f64, u8)> = as_ulog.faults().iter().map(|f| (f.0, f.1)).collect();
    eprintln!("ULog replayed {as_ulog:?} ({:?})", source.topics);
    assert_eq!(as_ulog.first().map(|f| f.1), Some(3), "{as_ulog:?}");
    assert!(
        (as_ulog[0].0 - live_t).abs() <= 0.01 + 1e-9,
        "ULog replay {as_ulog:?}, live {live_t} s"
    );
    assert_eq!(as_ulog.len(), live.len(), "live {live:?}, ULog {as_ulog:?}");
    // The record replayed: the samples the live core took give its verdict again.
    let (samples, bad) = read_mcap_samples(&std::fs::read(&mcap_path).unwrap()).unwrap();
    assert_eq!(bad, 0);
    let again = replay_recorded(&config(), Recorded::Samples(&samples)).expect("replay of the record");
    let again: Vec<(f64, u8)> = again.faults().iter().map(|f| (f.0, f.1)).collect();
    assert_eq!(again.first().map(|f| f.1), Some(3), "{again:?}");
    assert!(
        (again[0].0 - live_t).abs() <= 0.01 + 1e-9,
        "record replay {again:?}, live {live_t} s"
    );
    let _ = std::fs::remove_dir_all(dir);
}

/// The autopilot's telemetry in a tlog, decoded as the daemon decodes it.
fn decoded(messages: &[LoggedMessage]) -> Vec<propguard_core::state::Telemetry> {
    let mut decoder = propguard::autopilot::OutputDecoder::new((1000.0, 2000.0));
    messages
        .iter()
        .filter(|m| m.sender == (1, 1))
        .filter_map(|m| decoder.telemetry(&m.message))
        .collect()
}

/// The live daemon's record: MCAP with a schema on every channel, the
/// telemetry the core used, each tick, the verdict and the commands; and
/// `flight-plot --record` draws it.
fn check_mcap_record(path: &Path, dir: &Path) {
    let bytes = std::fs::read(path).expect("the record was written");
    let mut count: BTreeMap<String, usize> = BTreeMap::new();
    let mut kinds = BTreeMap::new();
    let mut events = Vec::new();
    let mut residual_scored = 0;
    for m in mcap::MessageStream::new(&bytes).expect("MCAP") {
        let m = m.expect("a whole MCAP message");
        assert_eq!(m.channel.message_encoding, "json");
        assert_eq!(
            m.channel.schema.as_ref().map(|s| s.encoding.as_str()),
            Some("jsonschema")
        );
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        *count.entry(m.channel.topic.clone()).or_default() += 1;
        match m.channel.topic.as_str() {
            "/propguard/telemetry" => *kinds.entry(v["kind"].as_str().unwrap().to_string()).or_insert(0) += 1,
            "/propguard/event" => events.push(v["event"].as_str().unwrap().to_string()),
            "/propguard/tick" => {
                let r = &v["detectors"]["residual"];
                if r["score"].is_number() && r["threshold"].as_f64() == Some(40.0) {
                    residual_scored += 1;
                }
            }
            _ => {}
        }
    }
    eprintln!("record: {count:?}; telemetry {kinds:?}; events {events:?}");
    for topic in [
        "/propguard/tick",
        "/propguard/event",
        "/propguard/telemetry",
        "/propguard/motor_command",
    ] {
        assert!(count.get(topic).is_some_and(|&n| n > 0), "no {topic}: {count:?}");
    }
    for kind in ["attitude", "position", "motor_outputs", "status"] {
        assert!(
            kinds.get(kind).is_some_and(|&n| n > 0),
            "no {kind} telemetry: {kinds:?}"
        );
    }
    assert!(count["/propguard/tick"] > 1000, "{count:?}");
    assert!(
        residual_scored > 1000,
        "{residual_scored} ticks with the residual's score and threshold"
    );
    assert!(
        events
            .iter()
            .any(|e| e.starts_with("Fault") && e.contains("motor: M3")),
        "{events:?}"
    );
    assert!(events.iter().any(|e| e.starts_with("Engaged")), "{events:?}");
    let png = dir.join("flight.png");
    let verdicts =
        propguard_train::record_plot::plot_record(path, &png, Some(40.0)).expect("flight-plot --record");
    assert_eq!(verdicts.len(), 1, "{verdicts:?}");
    assert!(verdicts[0].starts_with("M3 lost at 10.0"), "{verdicts:?}");
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
}

#[test]
fn a_replayed_healthy_tlog_gives_no_verdict() {
    if !common::ort_dylib_set() {
        return;
    }
    let (tlog, live) = fly_and_record(Vec::new(), 40.0, 12, None);
    let (messages, _) = read_tlog(&tlog).unwrap();
    let r = replay(&config(), &messages).expect("replay");
    eprintln!(
        "live {live:?}; replayed {:?}; {} ticks",
        r.faults(),
        r.report.ticks
    );
    assert!(live.is_empty());
    assert!(
        r.report.ticks > 3000,
        "{} ticks: the log did not hold the 100 Hz streams",
        r.report.ticks
    );
    assert!(r.faults().is_empty(), "false alarms: {:?}", r.faults());
}
