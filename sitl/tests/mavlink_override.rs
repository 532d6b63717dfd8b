//! Actuator override (SET_ACTUATOR_CONTROL_TARGET group 0 = motor thrust):
//! followed while it arrives, handed back to the FC after the timeout,
//! refused when NaN or while disarmed.

mod mavlink_common;

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink_common::*;
use propguard_sitl::server::client::{status_text, GroundStation};
use propguard_sitl::server::Speed;

/// Motor commands in ACTUATOR_OUTPUT_STATUS, with their vehicle time.
fn outputs(m: &MavMessage) -> Option<(f64, [f32; 4])> {
    match m {
        MavMessage::ACTUATOR_OUTPUT_STATUS(a) => Some((
            a.time_usec as f64 / 1e6,
            [a.actuator[0], a.actuator[1], a.actuator[2], a.actuator[3]],
        )),
        _ => None,
    }
}

async fn fast_outputs(gcs: &mut GroundStation) {
    let id = <dialect::ACTUATOR_OUTPUT_STATUS_DATA as mavlink::MessageData>::ID;
    assert!(gcs.set_message_interval(id, 10_000.0, T).await.is_some());
}

/// Send `motors` every 2 ms of wall time for `wall`, collecting what comes back.
async fn hold_override(gcs: &mut GroundStation, motors: [f32; 4], wall: Duration) -> Vec<MavMessage> {
    let until = tokio::time::Instant::now() + wall;
    let mut seen = Vec::new();
    while tokio::time::Instant::now() < until {
        gcs.actuator_override(motors).await.unwrap();
        tokio::time::sleep(Duration::from_millis(2)).await;
        seen.extend(gcs.drain());
    }
    seen
}

#[tokio::test]
async fn override_is_followed_then_the_fc_takes_the_motors_back() {
    let log = temp_path("override.csv");
    // Real time: the 100 ms timeout is 100 ms of wall time, so a briefly
    // descheduled test client does not let the override lapse early.
    let mut cfg = config(Speed::Factor(1.0));
    cfg.truth_log = Some(log.clone());
    let (server, mut gcs) = start(cfg).await;
    fast_outputs(&mut gcs).await;
    arm(&mut gcs).await;

    // Below hover thrust: the vehicle stays on the ground while the override holds.
    let motors = [0.15, 0.1, 0.15, 0.1];
    let seen = hold_override(&mut gcs, motors, Duration::from_millis(600)).await;
    let followed: Vec<(f64, [f32; 4])> = seen
        .iter()
        .filter_map(outputs)
        .filter(|(_, c)| *c == motors)
        .collect();
    assert!(
        followed.len() > 30,
        "motor outputs followed the override only {} times",
        followed.len()
    );
    assert!(seen
        .iter()
        .filter_map(status_text)
        .any(|(_, t)| t.contains("Actuator override")));
    let last_override_t = followed.last().unwrap().0;

    // Stop sending: after the 100 ms timeout the FC has the motors (idle) again.
    let severity = wait_text(&mut gcs, "Override timed out", T).await;
    assert_eq!(severity, Some(dialect::MavSeverity::MAV_SEVERITY_WARNING));
    let (t_back, back) = gcs
        .wait_for(T, |m| outputs(m).filter(|(_, c)| *c != motors))
        .await
        .unwrap();
    assert!(
        back.iter().all(|&c| c > 0.0 && c < 0.15),
        "FC idle outputs expected, got {back:?}"
    );
    let gap = t_back - last_override_t;
    assert!(
        gap > 0.09 && gap < 0.2,
        "FC took back {gap} s after the last override output"
    );

    let summary = server.stop().unwrap();
    assert!(summary.vehicle.overrides.accepted > 50);
    assert!(summary.vehicle.overrides.timeouts >= 1);
    let csv = std::fs::read_to_string(&log).unwrap();
    let _ = std::fs::remove_file(&log);
    let sources: Vec<&str> = csv.lines().skip(1).filter_map(|l| l.rsplit(',').next()).collect();
    let first_override = sources
        .iter()
        .position(|s| *s == "override")
        .expect("override rows in the truth log");
    assert!(
        sources[first_override..].contains(&"fc"),
        "the log shows the FC taking back"
    );
}

#[tokio::test]
async fn zero_override_in_flight_drops_the_vehicle_and_the_fc_recovers() {
    let (server, mut gcs) = start(config(Speed::Factor(2.0))).await;
    take_off(&mut gcs, 4.0).await;
    let seen = hold_override(&mut gcs, [0.0; 4], Duration::from_millis(150)).await; // 0.3 s of vehicle time
    let fastest_fall = seen
        .iter()
        .filter_map(|m| match m {
            MavMessage::LOCAL_POSITION_NED(p) => Some(p.vz),
            _ => None,
        })
        .fold(f32::MIN, f32::max);
    assert!(
        fastest_fall > 1.5,
        "motors off should drop the vehicle, fastest descent {fastest_fall} m/s"
    );
    assert!(wait_text(&mut gcs, "Override timed out", T).await.is_some());
    let recovered = gcs
        .wait_for(Duration::from_secs(20), |m| match m {
            MavMessage::LOCAL_POSITION_NED(p) if (p.z + 4.0).abs() < 0.3 && p.vz.abs() < 0.3 => Some(()),
            _ => None,
        })
        .await;
    assert!(recovered.is_some(), "FC did not bring the vehicle back to 4 m");
    let summary = server.stop().unwrap();
    assert!(!summary.crashed());
}

#[tokio::test]
async fn nan_override_is_rejected_whole() {
    let (server, mut gcs) = start(config(Speed::Factor(2.0))).await;
    fast_outputs(&mut gcs).await;
    arm(&mut gcs).await;
    let seen = hold_override(&mut gcs, [0.5, f32::NAN, 0.5, 0.5], Duration::from_millis(200)).await;
    assert!(
        seen.iter().filter_map(outputs).all(|(_, c)| c[0] != 0.5),
        "part of a NaN override was applied"
    );
    assert!(!seen
        .iter()
        .filter_map(status_text)
        .any(|(_, t)| t.contains("Actuator override")));
    let summary = server.stop().unwrap();
    let o = summary.vehicle.overrides;
    assert!(o.rejected_non_finite > 10);
    assert_eq!(o.accepted, 0);
}

#[tokio::test]
async fn override_is_refused_while_disarmed() {
    let (server, mut gcs) = start(config(Speed::Factor(2.0))).await;
    fast_outputs(&mut gcs).await;
    let seen = hold_override(&mut gcs, [0.9; 4], Duration::from_millis(200)).await;
    assert!(
        seen.iter().filter_map(outputs).all(|(_, c)| c == [0.0; 4]),
        "disarmed motors moved"
    );
    let summary = server.stop().unwrap();
    assert!(summary.vehicle.overrides.rejected_not_armed > 10);
    assert_eq!(summary.vehicle.overrides.accepted, 0);
    assert_eq!(summary.vehicle.position_ned_m[2], 0.0, "still on the ground");
}

/// A controller that answers each attitude 15 ms of wall time late, against a
/// SITL at ten times real time (1 ms of wall time per control period, an
/// override timeout of 10 ms of wall time): without lock-step the vehicle runs ahead
/// and the override lapses again and again; with it, the vehicle waits, every
/// answer lands in the next control period and the override never lapses.
/// Returns (override timeouts, lock-step timeouts, answers applied in the
/// control period right after the attitude they answer).
async fn late_controller(lockstep: Option<Duration>) -> (u64, u64, usize) {
    let mut cfg = config(Speed::Factor(10.0));
    cfg.lockstep = lockstep;
    let (server, mut gcs) = start(cfg).await;
    fast_outputs(&mut gcs).await;
    let id = <dialect::ATTITUDE_QUATERNION_DATA as mavlink::MessageData>::ID;
    assert!(gcs.set_message_interval(id, 10_000.0, T).await.is_some());
    arm(&mut gcs).await;
    let motors = [0.15, 0.1, 0.15, 0.1];
    let attitude_us = |m: &MavMessage| match m {
        MavMessage::ATTITUDE_QUATERNION(q) => Some(u64::from(q.time_boot_ms) * 1000),
        _ => None,
    };
    let mut seen: Vec<MavMessage> = Vec::new();
    let mut answered: Vec<u64> = Vec::new();
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(15)).await;
        // Answer the newest attitude not answered yet, as a controller that reads all it got would.
        let after = answered.last().copied().unwrap_or(0);
        let t_us = loop {
            seen.extend(gcs.drain());
            if let Some(t) = seen.iter().filter_map(attitude_us).filter(|&t| t > after).max() {
                break t;
            }
            let m = gcs.wait_for(T, |m| Some(m.clone())).await.expect("telemetry");
            seen.push(m);
        };
        gcs.actuator_override_at(motors, t_us).await.unwrap();
        answered.push(t_us);
    }
    tokio::time::sleep(Duration::from_millis(50)).await;
    seen.extend(gcs.drain());
    let in_time = answered
        .iter()
        .filter(|&&t_us| {
            let next_us = (t_us + 10_000) as f64;
            seen.iter()
                .filter_map(outputs)
                .any(|(t, c)| (t * 1e6 - next_us).abs() < 1.0 && c == motors)
        })
        .count();
    let summary = server.stop().unwrap();
    eprintln!(
        "lockstep {lockstep:?}: override timeouts {}, lockstep timeouts {}, {in_time}/40 answers in the next period",
        summary.vehicle.overrides.timeouts, summary.lockstep_timeouts
    );
    (
        summary.vehicle.overrides.timeouts,
        summary.lockstep_timeouts,
        in_time,
    )
}

#[tokio::test]
async fn lockstep_waits_for_a_late_controller() {
    let (timeouts, lockstep_timeouts, in_time) = late_controller(Some(Duration::from_secs(2))).await;
    assert_eq!((timeouts, lockstep_timeouts), (0, 0), "the vehicle did not wait");
    // The first answer or two catch up with a vehicle that ran free until
    // then; every later one is in time.
    assert!(
        in_time >= 38,
        "only {in_time} of 40 answers applied in the next period"
    );

    let (timeouts, _, in_time) = late_controller(None).await;
    assert!(
        timeouts > 10,
        "free-running: the override lapsed only {timeouts} times"
    );
    assert!(in_time < 5, "free-running: {in_time} answers in time");
}
