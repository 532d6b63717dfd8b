//! The daemon's death while it flies the vehicle, through the real binary,
//! the real MAVLink path and the shipped unit's restart delay, in real time
//! (no lock-step: while the daemon is gone, the SITL's clock runs on, its
//! override timeout expires and its flight controller flies the three or
//! two motors left).
//!
//! - SIGKILL while flying three motors, and while flying two: a new process
//!   started `RestartSec` later (as systemd does) finds the engagement
//!   record, re-engages with the recorded motors, and the vehicle lives;
//! - a corrupted, stale, foreign or contradicted record is refused with a
//!   message and removed, and nothing is taken over.
//!
//! `restart_campaign` (ignored; `scripts/restart-campaign.sh`) flies the
//! issue's 20 kills and 20 healthy restarts and prints JSON.

mod common;
#[path = "common/flight.rs"]
mod flight;
#[path = "common/process.rs"]
mod process;

use std::path::Path;
use std::time::Duration;

use process::{
    engagement_file, event_lines, events, finish, runtime, signal, start_daemon, tempdir, Mission,
};
use propguard_core::detect::VehicleTime;
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::resume::{Engagement, SavedEngagement};
use propguard_sitl::Failure;
use rand::{Rng, SeedableRng};

/// Real time: wall-clock delays are vehicle time.
const SPEED: f64 = 1.0;
const FIRST_LOSS_S: f64 = 10.0;
const SECOND_LOSS_S: f64 = 13.0;
/// Vehicle time flown after the restart.
const AFTER_KILL_S: f64 = 8.0;

/// `RestartSec=` of the shipped unit (s): the tests restart as it does.
fn unit_restart_s() -> f64 {
    let unit =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/propguard.service")).unwrap();
    let value = unit
        .lines()
        .find_map(|l| l.trim().strip_prefix("RestartSec="))
        .expect("the unit sets RestartSec")
        .trim();
    match value.strip_suffix("ms") {
        Some(ms) => ms.parse::<f64>().unwrap() / 1e3,
        None => value.trim_end_matches('s').parse().unwrap(),
    }
}

/// One death while engaged: `motors` (3 or 2) flown when SIGKILL comes at `kill_at_s`.
#[derive(Debug, Clone, Copy)]
struct Kill {
    motors: usize,
    first: Motor,
    kill_at_s: f64,
    /// Sensor noise and gusts from this seed (none: a calm, exact vehicle).
    disturbance_seed: Option<u64>,
}

/// What came of it.
#[derive(Debug)]
struct Outcome {
    kill: Kill,
    survived: bool,
    /// Health mask in the record when the daemon died.
    recorded_mask: Option<u8>,
    /// Health mask the new process re-engaged with.
    resumed_mask: Option<u8>,
    /// The SITL's pause in overrides across the kill: from the dead
    /// daemon's last to the new one's first (ms).
    gap_ms: f64,
    /// Other pauses longer than the override timeout (a daemon descheduled).
    other_handbacks: usize,
    /// The restarted process's faults (each one a verdict that did not happen).
    second_faults: usize,
    /// Largest distance from the recorded target after the kill (m).
    max_error_m: f64,
}

impl Outcome {
    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "motors": self.kill.motors, "first": self.kill.first.number(), "kill_at_s": self.kill.kill_at_s,
            "disturbance_seed": self.kill.disturbance_seed,
            "survived": self.survived, "recorded_mask": self.recorded_mask, "resumed_mask": self.resumed_mask,
            "gap_ms": self.gap_ms, "other_handbacks": self.other_handbacks, "false_faults": self.second_faults, "max_error_m": self.max_error_m,
        })
    }
}

fn fly_kill(kill: Kill, dir: &Path) -> Outcome {
    let mut failures = vec![Failure {
        t_s: FIRST_LOSS_S,
        motor: kill.first,
        thrust_scale: 0.0,
    }];
    if kill.motors == 2 {
        failures.push(Failure {
            t_s: SECOND_LOSS_S,
            motor: kill.first.opposite(),
            thrust_scale: 0.0,
        });
    }
    let duration_s = kill.kill_at_s + AFTER_KILL_S + 1.0;
    let server = process::sitl_disturbed(SPEED, None, failures, duration_s, kill.disturbance_seed);
    let (mut first, _) = start_daemon(server.local_addr(), dir, "first");
    let mut record = None;
    let mut second = None;
    let mission = runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1], SPEED).await;
        m.until(kill.kill_at_s).await;
        record = std::fs::read_to_string(engagement_file(dir)).ok();
        signal(&first, "KILL");
        let _ = first.wait();
        tokio::time::sleep(Duration::from_secs_f64(unit_restart_s())).await;
        second = Some(start_daemon(server.local_addr(), dir, "second"));
        m.until(kill.kill_at_s + AFTER_KILL_S).await;
        m
    });
    let (mut second, second_log) = second.unwrap();
    signal(&second, "TERM");
    let _ = second.wait();
    let summary = finish(server);
    let record = record.and_then(|r| SavedEngagement::parse(&r).ok());
    let lines = event_lines(&second_log);
    let resumed_mask = lines
        .iter()
        .find(|v| v["fields"]["event"] == "resumed")
        .and_then(|v| v["fields"]["health_mask"].as_u64())
        .map(|m| m as u8);
    // The ground station's clock lags the SITL's a little: the pause that
    // starts nearest the kill is the dead daemon's.
    let kill_gap = summary
        .vehicle
        .override_gaps
        .iter()
        .filter(|[t, _]| (t - kill.kill_at_s).abs() < 0.2)
        .copied()
        .max_by(|a, b| a[1].total_cmp(&b[1]));
    let target = record.as_ref().map_or([0.0, 0.0, -5.0], |r| r.target_ned_m);
    eprintln!(
        "{kill:?}: second daemon {:?}; texts {:?}",
        events(&second_log),
        mission.texts
    );
    Outcome {
        kill,
        survived: !summary.crashed(),
        recorded_mask: record.map(|r| r.health_mask),
        resumed_mask,
        gap_ms: kill_gap.map_or(f64::NAN, |[_, gap]| gap * 1e3),
        other_handbacks: summary
            .vehicle
            .override_gaps
            .iter()
            .filter(|g| Some(**g) != kill_gap && g[1] > 0.1)
            .count(),
        second_faults: lines.iter().filter(|v| v["fields"]["event"] == "fault").count(),
        max_error_m: mission.max_error_m(target, kill.kill_at_s),
    }
}

fn expect_resumed(kill: Kill) {
    if !common::ort_dylib_set() {
        return;
    }
    let dir = tempdir(&format!("kill{}", kill.motors));
    let o = fly_kill(kill, &dir);
    eprintln!("{}", o.json());
    let lost = match kill.motors {
        3 => MotorHealth::ALL_WORKING.with_failed(kill.first),
        _ => MotorHealth::ALL_WORKING
            .with_failed(kill.first)
            .with_failed(kill.first.opposite()),
    };
    assert_eq!(
        o.recorded_mask,
        Some(lost.mask()),
        "the record when it died: {o:?}"
    );
    assert_eq!(
        o.resumed_mask,
        Some(lost.mask()),
        "re-engaged with the recorded motors: {o:?}"
    );
    assert!(o.survived, "crashed: {o:?}");
    assert_eq!(o.second_faults, 0, "a verdict after the restart: {o:?}");
    // Loose here (tests run side by side); the campaign measures it alone.
    assert!(o.gap_ms < 600.0, "gone {} ms: {o:?}", o.gap_ms);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_daemon_killed_while_flying_three_motors_is_restarted_and_flies_on() {
    expect_resumed(Kill {
        motors: 3,
        first: Motor::M2,
        kill_at_s: 11.7,
        disturbance_seed: None,
    });
}

#[test]
fn a_daemon_killed_while_flying_two_motors_is_restarted_and_flies_on() {
    expect_resumed(Kill {
        motors: 2,
        first: Motor::M1,
        kill_at_s: 14.6,
        disturbance_seed: None,
    });
}

/// A record of M3 lost, held at 5 m, last written at `written_unix_ms`
/// when the vehicle (at vehicle time `t_s`) spun at `yaw_rate_rad_s`.
fn record(t_s: f64, yaw_rate_rad_s: f64, autopilot_ids: [u8; 2], written_unix_ms: u64) -> String {
    let e = Engagement {
        health: MotorHealth::ALL_WORKING.with_failed(Motor::M3),
        first_failed: Motor::M3,
        target_ned_m: [0.0, 0.0, -5.0],
        target_since: VehicleTime::from_secs_f64(t_s - 1.0),
        t: VehicleTime::from_secs_f64(t_s),
        rate_body_rad_s: [0.0, 0.0, yaw_rate_rad_s],
        position_ned_m: [0.0, 0.0, -5.0],
    };
    SavedEngagement::new(&e, "paper", autopilot_ids, written_unix_ms).to_json()
}

#[test]
fn a_corrupted_stale_foreign_or_contradicted_record_is_refused_and_nothing_taken_over() {
    if !common::ort_dylib_set() {
        return;
    }
    let dir = tempdir("bad-records");
    let server = process::sitl(2.0, None, Vec::new(), 40.0);
    let now_ms = propguard::engagement_file::unix_ms_now;
    let mut seen = Vec::new();
    let mission = runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1], 2.0).await;
        m.until(8.0).await;
        for kind in ["corrupted", "stale", "foreign", "contradicted"] {
            let t_s = m.t_s - 0.2;
            let text = match kind {
                "corrupted" => "{\"format\": \"propguard-engagement-v1\", \"health_m".to_string(),
                "stale" => record(t_s, -10.0, [1, 1], now_ms() - 60_000),
                "foreign" => record(t_s, -10.0, [7, 1], now_ms()),
                // Fresh and this vehicle's, but it does not spin: no motor is lost.
                _ => record(t_s, -10.0, [1, 1], now_ms()),
            };
            std::fs::write(engagement_file(&dir), text).unwrap();
            let (mut daemon, log) = start_daemon(server.local_addr(), &dir, kind);
            m.until(m.t_s + 3.0).await;
            signal(&daemon, "TERM");
            let _ = daemon.wait();
            seen.push((kind, events(&log), engagement_file(&dir).exists()));
        }
        m
    });
    let summary = finish(server);
    eprintln!("{seen:?}; texts {:?}", mission.texts);
    for (kind, events, left) in &seen {
        assert!(events.iter().any(|e| e == "resume_refused"), "{kind}: {events:?}");
        assert!(
            !events
                .iter()
                .any(|e| e == "resumed" || e == "engaged" || e == "fault"),
            "{kind}: {events:?}"
        );
        assert!(!left, "{kind}: the refused record was left behind");
    }
    assert_eq!(summary.vehicle.overrides.accepted, 0);
    assert!(!summary.crashed());
    let _ = std::fs::remove_dir_all(dir);
}

/// A SIGKILL at a random time of a healthy hover and a restart as the unit
/// does: whether the new process took anything over.
fn fly_healthy_restart(kill_at_s: f64, dir: &Path) -> serde_json::Value {
    let server = process::sitl(SPEED, None, Vec::new(), kill_at_s + 6.0);
    let (mut first, _) = start_daemon(server.local_addr(), dir, "first");
    let mut second = None;
    runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1], SPEED).await;
        m.until(kill_at_s).await;
        signal(&first, "KILL");
        let _ = first.wait();
        tokio::time::sleep(Duration::from_secs_f64(unit_restart_s())).await;
        second = Some(start_daemon(server.local_addr(), dir, "second"));
        m.until(kill_at_s + 5.0).await;
    });
    let (mut second, log) = second.unwrap();
    signal(&second, "TERM");
    let _ = second.wait();
    let summary = finish(server);
    let events = events(&log);
    let took_over =
        summary.vehicle.overrides.accepted > 0 || events.iter().any(|e| e == "engaged" || e == "resumed");
    serde_json::json!({"healthy_restart": true, "kill_at_s": kill_at_s, "took_over": took_over,
        "faults": events.iter().filter(|e| *e == "fault").count(), "crashed": summary.crashed()})
}

/// The campaign: `KILLS` deaths while engaged (half on three
/// motors, half on two; motor and time drawn from `SEED`) and `HEALTHY`
/// healthy restarts, `PARALLEL` flights at a time; `NOISE=1`: the kills in
/// sensor noise and 2 m/s gusts. One JSON line per flight and a summary on stdout.
#[test]
#[ignore = "about 10 minutes of real-time flights: scripts/restart-campaign.sh"]
fn restart_campaign() {
    if !common::ort_dylib_set() {
        return;
    }
    let env = |k: &str, d: u64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let (kills, healthy, seed, parallel) = (
        env("KILLS", 20),
        env("HEALTHY", 20),
        env("SEED", 3101),
        env("PARALLEL", 2),
    );
    let noise = env("NOISE", 0) != 0;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    enum Flight {
        Kill(Kill),
        Healthy(f64),
    }
    let mut flights: Vec<Flight> = (0..kills)
        .map(|i| {
            let motors = if i % 2 == 0 { 3 } else { 2 };
            let from = if motors == 3 { FIRST_LOSS_S } else { SECOND_LOSS_S };
            Flight::Kill(Kill {
                motors,
                first: Motor::ALL[rng.gen_range(0..4)],
                kill_at_s: from + rng.gen_range(0.3..2.8),
                disturbance_seed: noise.then(|| seed * 1000 + i),
            })
        })
        .collect();
    flights.extend((0..healthy).map(|_| Flight::Healthy(rng.gen_range(6.0..12.0))));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..parallel.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let Some(flight) = flights.get(i) else { break };
                let dir = tempdir(&format!("campaign-{i}"));
                let line = match flight {
                    Flight::Kill(k) => fly_kill(*k, &dir).json(),
                    Flight::Healthy(t) => fly_healthy_restart(*t, &dir),
                };
                let _ = std::fs::remove_dir_all(dir);
                println!("{line}");
                results.lock().unwrap().push(line);
            });
        }
    });
    let results = results.into_inner().unwrap();
    let kills: Vec<&serde_json::Value> = results.iter().filter(|r| r["motors"].is_u64()).collect();
    let survived = kills.iter().filter(|r| r["survived"] == true).count();
    let resumed_right = kills
        .iter()
        .filter(|r| r["resumed_mask"] == r["recorded_mask"] && r["resumed_mask"].is_u64())
        .count();
    let mut gaps: Vec<f64> = kills.iter().filter_map(|r| r["gap_ms"].as_f64()).collect();
    gaps.sort_by(f64::total_cmp);
    let median = gaps.get(gaps.len() / 2).copied().unwrap_or(f64::NAN);
    let max = gaps.last().copied().unwrap_or(f64::NAN);
    let false_faults: u64 = kills.iter().filter_map(|r| r["false_faults"].as_u64()).sum();
    let healthy: Vec<&serde_json::Value> = results.iter().filter(|r| r["healthy_restart"] == true).collect();
    let false_takeovers = healthy.iter().filter(|r| r["took_over"] == true).count();
    let max_error: f64 = kills
        .iter()
        .filter(|r| r["survived"] == true)
        .filter_map(|r| r["max_error_m"].as_f64())
        .fold(0.0, f64::max);
    let summary = serde_json::json!({
        "seed": seed, "noise_and_gusts": noise, "restart_sec": unit_restart_s(), "kills": kills.len(), "survived": survived,
        "resumed_right": resumed_right, "gap_ms_median": median, "gap_ms_max": max,
        "false_faults_after_restart": false_faults, "max_error_after_kill_m": max_error,
        "healthy_restarts": healthy.len(), "false_takeovers": false_takeovers,
    });
    println!("{summary}");
    println!(
        "restart campaign (seed {seed}): {survived}/{} survived, {resumed_right} re-engaged the recorded motors, \
         gap median {median:.0} ms max {max:.0} ms, {false_takeovers} false takeovers in {} healthy restarts",
        kills.len(),
        healthy.len()
    );
}
