//! Soak: long healthy flights through the real MAVLink path — propguard-sitl
//! (wind gusts, sensor noise, a new random position setpoint every 20 s)
//! and the daemon monitoring it over loopback UDP, faster than real time —
//! with zero takeovers and flat memory; and a run of flights with a motor
//! failure at a random time each, counting recoveries.
//!
//! The default run flies a 3-minute smoke version of each. The long ones
//! are ignored; `scripts/soak.sh` runs them (PROPGUARD_SOAK_HOURS, default
//! 10; PROPGUARD_SOAK_FLIGHTS, default 12) and prints one JSON line each.
//! Other knobs: PROPGUARD_SOAK_DETECTOR (residual|lstm|fused),
//! PROPGUARD_SOAK_SPEED (vehicle seconds per wall second, default 30),
//! PROPGUARD_SOAK_SEED.
//!
//! RSS is the whole test process (SITL, daemon and ground station).

mod common;
#[path = "common/flight.rs"]
mod flight;

use std::time::{Duration, Instant};

use flight::{daemon, faults, rss_mb, setpoint, sitl, take_off, vehicle_time};
use propguard::config::DetectorKind;
use propguard::RunReport;
use propguard_core::motors::Motor;
use propguard_core::supervisor::Event;
use propguard_sitl::server::Summary;
use propguard_sitl::Failure;
// Vehicle seconds of the first position setpoint and between two, and the
// box they are drawn from: the trainer's `--setpoints soak` flies the same.
use propguard_train::detection::flights::{
    GCS_SETPOINT_BOX_NED_M, SOAK_FIRST_SETPOINT_S as FIRST_MANOEUVRE_S,
    SOAK_SETPOINT_EVERY_S as MANOEUVRE_EVERY_S,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v}: not a valid value")),
        Err(_) => default,
    }
}

fn detector() -> DetectorKind {
    match std::env::var("PROPGUARD_SOAK_DETECTOR").as_deref() {
        Err(_) | Ok("residual") => DetectorKind::Residual,
        Ok("lstm") => DetectorKind::Lstm,
        Ok("fused") => DetectorKind::Fused,
        Ok(other) => panic!("PROPGUARD_SOAK_DETECTOR={other}: expected residual, lstm or fused"),
    }
}

/// What one soak flight showed.
#[derive(Debug)]
struct Flown {
    summary: Summary,
    report: RunReport,
    /// (vehicle s, RSS MB) samples.
    rss: Vec<(f64, f64)>,
    manoeuvres: u32,
    wall_s: f64,
}

/// Arm, take off to 5 m and fly to `duration_s`, a random setpoint every
/// `MANOEUVRE_EVERY_S` while the flight controller has the motors.
fn fly(seed: u64, duration_s: f64, failures: Vec<Failure>, detector: DetectorKind) -> Flown {
    let speed: f64 = env_or("PROPGUARD_SOAK_SPEED", 30.0);
    let started = Instant::now();
    let server = sitl(
        seed,
        speed,
        Some(Duration::from_millis(200)),
        duration_s,
        failures.clone(),
    );
    let gcs_addr = server.local_addrs()[1];
    let (token, handle) = daemon(server.local_addr(), detector);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let first_failure_s = failures.iter().map(|f| f.t_s).fold(f64::INFINITY, f64::min);
    let (rss, manoeuvres) = rt.block_on(async {
        let mut gcs = take_off(gcs_addr).await;
        let mut rss = vec![(0.0, rss_mb())];
        let mut next_manoeuvre_s = FIRST_MANOEUVRE_S;
        let mut next_rss_s = 300.0;
        let mut manoeuvres = 0;
        while !server.is_finished() {
            tokio::time::sleep(Duration::from_millis(50)).await;
            let Some(t) = vehicle_time(&mut gcs).await else {
                continue;
            };
            if t >= next_rss_s {
                rss.push((t, rss_mb()));
                next_rss_s += 300.0;
            }
            // Manoeuvres only while the flight controller flies (the daemon holds its own target).
            if t >= next_manoeuvre_s && t + 1.0 < first_failure_s {
                // Drawn in f32, as the setpoint message carries them.
                let [n, e, d] = GCS_SETPOINT_BOX_NED_M.map(|(lo, hi)| lo as f32..hi as f32);
                let (x, y, z) = (rng.gen_range(n), rng.gen_range(e), rng.gen_range(d));
                for _ in 0..3 {
                    gcs.send(&setpoint(x, y, z)).await.expect("setpoint");
                }
                manoeuvres += 1;
                next_manoeuvre_s += MANOEUVRE_EVERY_S;
            }
        }
        (rss, manoeuvres)
    });
    let summary = server.stop().expect("sitl summary");
    token.cancel();
    let report = handle.join().expect("daemon thread");
    Flown {
        summary,
        report,
        rss,
        manoeuvres,
        wall_s: started.elapsed().as_secs_f64(),
    }
}

fn takeovers(report: &RunReport) -> usize {
    report
        .events
        .iter()
        .filter(|e| matches!(e, Event::Engaged { .. } | Event::Fault { .. }))
        .count()
}

/// `hours` of healthy flight: prints the JSON line, asserts zero takeovers,
/// zero overrides, no crash and flat memory.
fn healthy_soak(hours: f64) {
    let seed: u64 = env_or("PROPGUARD_SOAK_SEED", 7);
    let detector = detector();
    let duration_s = hours * 3600.0;
    let f = fly(seed, duration_s, Vec::new(), detector);
    let rss: Vec<f64> = f.rss.iter().map(|r| r.1).collect();
    // Growth after the first fifth (allocators and caches settle first).
    let settled = f
        .rss
        .iter()
        .find(|r| r.0 >= duration_s / 5.0)
        .map_or(rss[0], |r| r.1);
    let last = *rss.last().unwrap();
    let json = serde_json::json!({
        "soak": "healthy",
        "detector": format!("{detector:?}").to_lowercase(),
        "seed": seed,
        "vehicle_hours": f.summary.vehicle.t_s / 3600.0,
        "wall_s": f.wall_s,
        "real_time_factor": f.summary.vehicle.t_s / f.wall_s,
        "manoeuvres": f.manoeuvres,
        "takeovers": takeovers(&f.report),
        "commands_sent": f.report.commands_sent,
        "overrides_accepted": f.summary.vehicle.overrides.accepted,
        "crashed": f.summary.crashed(),
        "ticks": f.report.ticks,
        "stale_ticks": f.report.stale_ticks,
        "window_restarts": f.report.window_restarts,
        "rss_mb": {"first": rss[0], "settled": settled, "last": last,
                   "max": rss.iter().copied().fold(f64::MIN, f64::max), "samples": rss.len()},
        "link": format!("{:?}", f.report.link),
        "events": f.report.events.iter().take(8).map(|e| format!("{e:?}")).collect::<Vec<_>>(),
    });
    println!("{json}");
    eprintln!(
        "soak: {:.2} h of healthy flight ({} setpoints, gusts, noise) at {:.0}x: {} takeovers, {} commands, \
         RSS {:.1} → {:.1} MB",
        f.summary.vehicle.t_s / 3600.0,
        f.manoeuvres,
        f.summary.vehicle.t_s / f.wall_s,
        takeovers(&f.report),
        f.report.commands_sent,
        settled,
        last
    );
    assert!(!f.summary.crashed(), "crashed: {:?}", f.summary.to_json());
    assert!(
        f.summary.vehicle.t_s >= duration_s - 1.0,
        "ended early at {} s",
        f.summary.vehicle.t_s
    );
    assert_eq!(takeovers(&f.report), 0, "events {:?}", f.report.events);
    assert_eq!(
        (f.report.commands_sent, f.summary.vehicle.overrides.accepted),
        (0, 0)
    );
    assert!(
        f.manoeuvres as f64 >= duration_s / MANOEUVRE_EVERY_S * 0.8,
        "manoeuvres {}",
        f.manoeuvres
    );
    assert!(
        f.report.ticks as f64 > 0.9 * 100.0 * duration_s,
        "the daemon ticked {} times",
        f.report.ticks
    );
    assert!(last - settled < 8.0, "RSS grew {settled:.1} → {last:.1} MB");
}

/// `flights` flights of `duration_s`, each with one motor lost at a random
/// time: prints the JSON line; asserts no fault named before the loss (a
/// false alarm), every loss named right, no second fault named in the
/// three-motor flight after it (a 3→2 false alarm), and every flight
/// survived.
fn failure_soak(flights: u32, duration_s: f64) {
    let seed: u64 = env_or("PROPGUARD_SOAK_SEED", 7);
    let detector = detector();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut detected, mut wrong, mut survived) = (0u32, 0u32, 0u32);
    let (mut before_loss, mut second) = (0u32, 0u32);
    // Vehicle time flown on three motors after the first named fault (the 3→2 detector's watch).
    let mut after_first_fault_s = 0.0;
    let mut latencies_ms = Vec::new();
    let mut lines = Vec::new();
    let started = Instant::now();
    for k in 0..flights {
        let motor = Motor::ALL[rng.gen_range(0..4usize)];
        // After the take-off (the ground station arms 0.3 s of wall time in,
        // 30 s of vehicle time at 100x) and at least 30 s before the end.
        let t_s = rng.gen_range(45.0..duration_s - 30.0);
        let failure = Failure {
            t_s,
            motor,
            thrust_scale: 0.0,
        };
        let f = fly(seed + u64::from(k), duration_s, vec![failure], detector);
        let named_all = faults(&f.report);
        if let Some((t, _)) = named_all.first() {
            after_first_fault_s += (f.summary.vehicle.t_s - t).max(0.0);
        }
        let (early, late): (Vec<_>, Vec<_>) = named_all.iter().partition(|(t, _)| *t < t_s);
        let named = late.first().copied();
        let named_after = late.get(1..).unwrap_or(&[]);
        before_loss += early.len() as u32;
        second += named_after.len() as u32;
        match named {
            Some((t, m)) if m == motor => {
                detected += 1;
                latencies_ms.push((t - t_s) * 1e3);
            }
            Some(_) => wrong += 1,
            None => {}
        }
        let ok = !f.summary.crashed();
        survived += u32::from(ok);
        let line = format!(
            "{motor} at {t_s:.1} s: before it {early:?}, named {named:?}, then {named_after:?}, survived {ok}"
        );
        eprintln!("soak flight {}: {line}", k + 1);
        lines.push(line);
    }
    latencies_ms.sort_by(f64::total_cmp);
    let json = serde_json::json!({
        "soak": "failures",
        "detector": format!("{detector:?}").to_lowercase(),
        "seed": seed,
        "flights": flights,
        "flight_s": duration_s,
        "detected": detected,
        "wrong_motor": wrong,
        "false_alarms_before_loss": before_loss,
        "second_faults_named": second,
        "after_first_fault_s": after_first_fault_s,
        "survived": survived,
        "latency_ms": {"median": latencies_ms.get(latencies_ms.len() / 2), "max": latencies_ms.last()},
        "wall_s": started.elapsed().as_secs_f64(),
    });
    println!("{json}");
    assert_eq!(
        (before_loss, detected, wrong, second),
        (0, flights, 0, 0),
        "{lines:#?}"
    );
    assert_eq!(survived, flights, "{lines:#?}");
}

/// Smoke version in the default run: 3 minutes of healthy flight.
#[test]
fn three_minutes_of_healthy_manoeuvring_flight_take_nothing_over() {
    if !common::ort_dylib_set() {
        return;
    }
    healthy_soak(0.05);
}

/// Smoke version in the default run: one flight with a failure.
#[test]
fn a_failure_at_a_random_time_in_a_gusty_flight_is_recovered() {
    if !common::ort_dylib_set() {
        return;
    }
    failure_soak(1, 90.0);
}

#[test]
#[ignore = "long: scripts/soak.sh (PROPGUARD_SOAK_HOURS, default 10)"]
fn soak_healthy_hours() {
    if !common::ort_dylib_set() {
        return;
    }
    healthy_soak(env_or("PROPGUARD_SOAK_HOURS", 10.0));
}

#[test]
#[ignore = "long: scripts/soak.sh (PROPGUARD_SOAK_FLIGHTS, default 12)"]
fn soak_failure_every_few_minutes() {
    if !common::ort_dylib_set() {
        return;
    }
    failure_soak(env_or("PROPGUARD_SOAK_FLIGHTS", 12), 180.0);
}
