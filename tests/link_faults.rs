//! A faulty link between the autopilot and the daemon (a seeded UDP proxy,
//! tests/common/proxy.rs): loss, bursts, duplication, reordering, jitter and
//! blackouts, before and during an engagement. Defined behaviour:
//! - monitoring, lossy or jittery telemetry: samples that are missing,
//!   duplicated or out of order are dropped or skipped by the state
//!   assembler and the detector's aligner, never guessed — no takeover;
//! - engaged, lossy telemetry: the daemon answers every attitude it gets;
//!   a lost override leaves the autopilot holding the previous one (its
//!   override timeout is 100 ms), so the vehicle keeps flying;
//! - a blackout: the daemon ticks on telemetry, so without any it commands
//!   nothing, and the autopilot takes the motors at its override timeout
//!   (100 ms); telemetry back within `link.link_timeout_ms` (500 ms wall),
//!   the daemon commands again; after it, the motors are released for good
//!   ("link lost"). A stream that stops while the others go on makes the
//!   state stale after `supervisor.stale_after_ms` (50 ms): no command, a
//!   Stale event. While monitoring, it monitors again with no takeover.
//!
//! The SITL runs at 4x real time; while the daemon has the motors it is in
//! lock-step (30 ms wall at most per control period), so a datagram the
//! proxy drops costs the vehicle one held command, not the test's timing.

mod common;
#[path = "common/flight.rs"]
mod flight;
#[path = "common/proxy.rs"]
mod proxy;

use std::time::Duration;

use flight::{daemon, faults, sitl, take_off, vehicle_time};
use propguard::config::DetectorKind;
use propguard::RunReport;
use propguard_core::motors::Motor;
use propguard_core::supervisor::Event;
use propguard_sitl::server::Summary;
use propguard_sitl::Failure;
use proxy::{Impairment, Proxy};

const SPEED: f64 = 4.0;
const LOCKSTEP: Duration = Duration::from_millis(30);

struct Flown {
    summary: Summary,
    report: RunReport,
    /// Daemon → autopilot and autopilot → daemon counts of the proxy.
    up: [u64; 6],
    down: [u64; 6],
}

/// Take off to 5 m and fly `duration_s` of vehicle time through the proxy.
fn fly(up: Impairment, down: Impairment, failures: Vec<Failure>, duration_s: f64, seed: u64) -> Flown {
    fly_at(SPEED, Some(LOCKSTEP), up, down, failures, duration_s, seed)
}

fn fly_at(
    speed: f64,
    lockstep: Option<Duration>,
    up: Impairment,
    down: Impairment,
    failures: Vec<Failure>,
    duration_s: f64,
    seed: u64,
) -> Flown {
    let server = sitl(seed, speed, lockstep, duration_s, failures);
    let proxy = Proxy::start(server.local_addr(), up, down, seed);
    let (token, handle) = daemon(proxy.addr, DetectorKind::Residual);
    let gcs_addr = server.local_addrs()[1];
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut gcs = take_off(gcs_addr).await;
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(duration_s / speed * 4.0 + 30.0);
        while !server.is_finished() && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let _ = vehicle_time(&mut gcs).await;
        }
    });
    let summary = server.stop().expect("sitl summary");
    token.cancel();
    let report = handle.join().expect("daemon thread");
    let (up, down) = (proxy.up.snapshot(), proxy.down.snapshot());
    Flown {
        summary,
        report,
        up,
        down,
    }
}

fn engaged(report: &RunReport) -> bool {
    report.events.iter().any(|e| matches!(e, Event::Engaged { .. }))
}

fn lossy(loss: f64) -> Impairment {
    Impairment {
        loss,
        burst: (0.1, 3),
        duplicate: 0.02,
        reorder: 0.02,
        jitter: Duration::from_millis(5), // 20 ms of vehicle time at 4x
        blackouts: Vec::new(),
    }
}

fn describe(what: &str, f: &Flown) {
    eprintln!(
        "{what}: crashed={} events {:?}; daemon ticks {} stale {} commands {}; link {:?}; \
         proxy up [recv, fwd, lost, blackout, dup, reorder] {:?} down {:?}; SITL overrides {:?}",
        f.summary.crashed(),
        f.report.events,
        f.report.ticks,
        f.report.stale_ticks,
        f.report.commands_sent,
        f.report.link,
        f.up,
        f.down,
        f.summary.vehicle.overrides
    );
}

#[test]
fn healthy_flight_over_a_lossy_jittery_link_takes_nothing_over() {
    if !common::ort_dylib_set() {
        return;
    }
    for (seed, loss) in [(1, 0.01), (2, 0.10), (3, 0.20)] {
        let f = fly(lossy(loss / 2.0), lossy(loss), Vec::new(), 60.0, seed);
        describe(&format!("healthy, {:.0} % loss", loss * 100.0), &f);
        assert!(!f.summary.crashed());
        assert!(
            f.down[2] > 0 && f.down[4] > 0 && f.down[5] > 0,
            "the proxy did not impair: {:?}",
            f.down
        );
        assert!(
            f.report.events.is_empty(),
            "takeover at {:.0} % loss: {:?}",
            loss * 100.0,
            f.report.events
        );
        assert_eq!(f.summary.vehicle.overrides.accepted, 0);
    }
}

#[test]
fn a_failure_over_a_lossy_link_is_named_and_survived() {
    if !common::ort_dylib_set() {
        return;
    }
    let failure = Failure {
        t_s: 12.0,
        motor: Motor::M3,
        thrust_scale: 0.0,
    };
    let f = fly(lossy(0.05), lossy(0.05), vec![failure], 30.0, 4);
    describe("M3 at 12 s, 5 % loss", &f);
    let named = faults(&f.report);
    assert_eq!(named.first().map(|n| n.1), Some(Motor::M3), "{named:?}");
    assert!(named[0].0 - 12.0 < 0.5, "latency {} s", named[0].0 - 12.0);
    assert!(!f.summary.crashed(), "{:?}", f.summary.to_json());
    assert!(f.up[2] > 0, "no override was lost: {:?}", f.up);
}

#[test]
fn a_telemetry_blackout_while_monitoring_is_no_fault() {
    if !common::ort_dylib_set() {
        return;
    }
    // Blackouts of 0.1, 0.5 and 2 s of vehicle time (wall / SPEED) after take-off.
    let wall = |vehicle_s: f64| Duration::from_secs_f64(vehicle_s / SPEED);
    let down = Impairment {
        blackouts: vec![
            (wall(14.0), wall(14.1)),
            (wall(20.0), wall(20.5)),
            (wall(30.0), wall(32.0)),
        ],
        ..Impairment::default()
    };
    let f = fly(Impairment::default(), down, Vec::new(), 45.0, 5);
    describe("healthy, three blackouts", &f);
    assert!(f.down[3] > 100, "nothing blacked out: {:?}", f.down);
    assert!(!f.summary.crashed());
    assert!(
        !engaged(&f.report),
        "takeover after a blackout: {:?}",
        f.report.events
    );
    assert!(
        f.report.ticks as f64 > 0.9 * 100.0 * (45.0 - 2.6 - 2.0),
        "the daemon did not resume monitoring: {} ticks",
        f.report.ticks
    );
}

/// Blackouts while engaged, free-running at 2x (lock-step would stop the
/// vehicle's clock with the telemetry): a short one (0.5 s of vehicle time,
/// under `link.link_timeout_ms` of wall time) leaves the daemon nothing to
/// answer, the autopilot takes the motors at its override timeout, and the
/// daemon commands again once telemetry is back; a long one (3 s of vehicle
/// time) releases the motors for good ("link lost").
#[test]
fn a_blackout_while_engaged_stops_the_commands_and_a_long_one_releases() {
    if !common::ort_dylib_set() {
        return;
    }
    let speed = 2.0;
    let failure = Failure {
        t_s: 10.0,
        motor: Motor::M1,
        thrust_scale: 0.0,
    };
    // The wall clock of the proxy starts about with the SITL's.
    let wall = |vehicle_s: f64| Duration::from_secs_f64(vehicle_s / speed);
    for (seconds, long) in [(0.5, false), (3.0, true)] {
        let down = Impairment {
            blackouts: vec![(wall(14.0), wall(14.0 + seconds))],
            ..Impairment::default()
        };
        let f = fly_at(speed, None, Impairment::default(), down, vec![failure], 24.0, 6);
        describe(&format!("engaged, {seconds} s blackout"), &f);
        let e = &f.report.events;
        assert!(engaged(&f.report), "never engaged: {e:?}");
        assert!(f.down[3] > 50, "nothing blacked out: {:?}", f.down);
        let lost = e
            .iter()
            .any(|e| matches!(e, Event::Released { reason, .. } if reason.contains("link lost")));
        // Nothing was commanded through the blackout: the autopilot took over.
        assert!(
            f.summary.vehicle.overrides.timeouts >= 1,
            "{:?}",
            f.summary.vehicle.overrides
        );
        if long {
            assert!(lost, "a {seconds} s blackout did not release: {e:?}");
        } else {
            assert!(!lost, "a {seconds} s blackout released: {e:?}");
            // Commands resumed: more overrides than the ~4 s before the blackout could give.
            assert!(
                f.summary.vehicle.overrides.accepted > 600,
                "commands did not resume: {:?}",
                f.summary.vehicle.overrides
            );
        }
    }
}
