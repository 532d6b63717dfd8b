//! Process faults of the daemon, with the real `propguard` binary as a child
//! process next to an in-process SITL (2x real time):
//! - SIGKILL while engaged: the daemon cannot say anything; the autopilot
//!   takes its motors back when its override timeout (100 ms of vehicle
//!   time) runs out — measured from the SITL's own "Override timed out"
//!   message;
//! - a restart after a SIGKILL while monitoring (what systemd's
//!   `Restart=on-failure` does): the new process hears the autopilot again
//!   and monitors, without a takeover;
//! - SIGTERM while engaged: the daemon stops overriding at once, logs and
//!   sends "released motors: daemon shutting down" (STATUSTEXT to the
//!   autopilot, which forwards it to the ground station on PX4/ArduPilot;
//!   the SITL does not route) and exits 0; the autopilot has the motors
//!   after its override timeout.

mod common;
#[path = "common/flight.rs"]
mod flight;
#[path = "common/process.rs"]
mod process;

use std::path::PathBuf;

use process::{events, finish, runtime, signal, start_daemon, tempdir, Mission};
use propguard_core::motors::Motor;
use propguard_sitl::server::Summary;
use propguard_sitl::Failure;

const SPEED: f64 = 2.0;

fn sitl(failures: Vec<Failure>, duration_s: f64) -> propguard_sitl::server::ServerThread {
    process::sitl(
        SPEED,
        Some(std::time::Duration::from_millis(50)),
        failures,
        duration_s,
    )
}

fn override_timeout_ms(text: &str) -> Option<f64> {
    let inner = text.split('(').nth(1)?.split(" ms").next()?;
    inner.trim().parse().ok()
}

/// `motor` fails at 10 s, the daemon takes over, and gets `sig` at 12 s:
/// what the ground station saw, the daemon's exit, the SITL's summary.
struct Signalled {
    mission: Mission,
    status: std::process::ExitStatus,
    summary: Summary,
    log: PathBuf,
    dir: PathBuf,
}

fn signal_while_engaged(motor: Motor, sig: &str) -> Signalled {
    let dir = tempdir(sig);
    let failure = Failure {
        t_s: 10.0,
        motor,
        thrust_scale: 0.0,
    };
    let server = sitl(vec![failure], 30.0);
    let (mut daemon, log) = start_daemon(server.local_addr(), &dir, "daemon");
    let mission = runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1], SPEED).await;
        m.until(12.0).await;
        signal(&daemon, sig);
        m.until(14.0).await;
        m
    });
    let status = daemon.wait().expect("daemon exits");
    Signalled {
        mission,
        status,
        summary: finish(server),
        log,
        dir,
    }
}

#[test]
fn sigkill_while_engaged_hands_the_motors_back_within_the_override_timeout() {
    if !common::ort_dylib_set() {
        return;
    }
    let Signalled {
        mission,
        status,
        summary,
        log,
        dir,
    } = signal_while_engaged(Motor::M2, "KILL");
    let takeover = mission.text("Actuator override");
    let timed_out = mission.text("Override timed out");
    eprintln!(
        "SIGKILL while engaged: exit {status:?}; takeover {takeover:?}; handback {timed_out:?}; events {:?}; overrides {:?}",
        events(&log),
        summary.vehicle.overrides
    );
    assert!(!status.success(), "killed, yet exit {status:?}");
    assert!(
        takeover.is_some_and(|t| t.0 < 11.0),
        "no takeover: {:?}",
        mission.texts
    );
    let age_ms = timed_out
        .and_then(|t| override_timeout_ms(&t.1))
        .expect("the autopilot took the motors back");
    assert!(
        age_ms <= 110.0 + 1e-9,
        "handback after {age_ms} ms (timeout 100 ms)"
    );
    assert_eq!(summary.vehicle.overrides.timeouts, 1);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_daemon_restarted_after_sigkill_monitors_again_without_a_takeover() {
    if !common::ort_dylib_set() {
        return;
    }
    let dir = tempdir("restart");
    let server = sitl(Vec::new(), 30.0);
    let (mut first, first_log) = start_daemon(server.local_addr(), &dir, "first");
    let mut second = None;
    let mission = runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1], SPEED).await;
        m.until(10.0).await;
        signal(&first, "KILL");
        m.until(12.0).await;
        second = Some(start_daemon(server.local_addr(), &dir, "second"));
        m.until(25.0).await;
        m
    });
    let _ = first.wait();
    let (mut second, second_log) = second.unwrap();
    signal(&second, "TERM");
    let status = second.wait().expect("second exits");
    let summary = finish(server);
    let (a, b) = (events(&first_log), events(&second_log));
    let b_text = std::fs::read_to_string(&second_log).unwrap_or_default();
    eprintln!("restart: first {a:?}; second {b:?}; texts {:?}", mission.texts);
    assert!(status.success(), "SIGTERM exit {status:?}");
    assert!(
        b_text.contains("link up"),
        "the restarted daemon never heard the autopilot"
    );
    assert!(
        !a.iter().chain(&b).any(|e| e == "fault" || e == "engaged"),
        "spurious takeover: {a:?} {b:?}"
    );
    assert_eq!(summary.vehicle.overrides.accepted, 0);
    assert!(!summary.crashed());
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn sigterm_while_engaged_releases_says_so_and_exits_cleanly() {
    if !common::ort_dylib_set() {
        return;
    }
    let Signalled {
        mission,
        status,
        summary,
        log,
        dir,
    } = signal_while_engaged(Motor::M4, "TERM");
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    let released = log_text
        .lines()
        .find(|l| l.contains("\"released\"") && l.contains("daemon shutting down"));
    let timed_out = mission.text("Override timed out");
    eprintln!(
        "SIGTERM while engaged: exit {status:?}; released {released:?}; handback {timed_out:?}; events {:?}",
        events(&log)
    );
    assert!(status.success(), "exit {status:?}");
    assert!(released.is_some(), "no release logged: {log_text}");
    let age_ms = timed_out
        .and_then(|t| override_timeout_ms(&t.1))
        .expect("the autopilot took the motors back");
    assert!(age_ms <= 110.0 + 1e-9, "handback after {age_ms} ms");
    assert_eq!(summary.vehicle.overrides.timeouts, 1);
    let _ = std::fs::remove_dir_all(dir);
}
