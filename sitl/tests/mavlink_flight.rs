//! Flying the SITL over MAVLink with the mavlink crate as the ground station:
//! arm → take off → hold → MAV_CMD_INJECT_FAILURE → crash reported.

mod mavlink_common;

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use mavlink_common::*;
use propguard_sitl::server::{EndReason, Speed};

#[tokio::test]
async fn arm_takeoff_hold_inject_failure_and_crash_is_reported() {
    let mut cfg = config(Speed::Factor(10.0));
    cfg.vehicle.allow_failure_injection = true;
    cfg.exit_on_crash = true;
    let (server, mut gcs) = start(cfg).await;

    // A PX4 quadrotor, disarmed, in AUTO.LOITER.
    let hb = gcs
        .wait_for(T, |m| match m {
            MavMessage::HEARTBEAT(h) => Some(h.clone()),
            _ => None,
        })
        .await
        .expect("heartbeat");
    assert_eq!(hb.autopilot, dialect::MavAutopilot::MAV_AUTOPILOT_PX4);
    assert_eq!(hb.mavtype, dialect::MavType::MAV_TYPE_QUADROTOR);
    assert!(!hb
        .base_mode
        .contains(dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    assert_eq!(hb.custom_mode, (4 << 16) | (3 << 24));

    take_off(&mut gcs, 5.0).await;
    let armed = gcs
        .wait_for(T, |m| match m {
            MavMessage::HEARTBEAT(h) => Some(
                h.base_mode
                    .contains(dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            ),
            _ => None,
        })
        .await;
    assert_eq!(armed, Some(true));

    // Hold for 2 s of vehicle time within 0.3 m of the target.
    let mut t0 = None;
    let held = gcs
        .wait_for(T, |m| match m {
            MavMessage::LOCAL_POSITION_NED(p) => {
                assert!(
                    (p.z + 5.0).abs() < 0.3 && p.x.abs() < 0.3 && p.y.abs() < 0.3,
                    "drifted: {p:?}"
                );
                let t = f64::from(p.time_boot_ms) / 1e3;
                (t - *t0.get_or_insert(t) >= 2.0).then_some(())
            }
            _ => None,
        })
        .await;
    assert!(held.is_some());
    let in_air = gcs
        .wait_for(T, |m| match m {
            MavMessage::EXTENDED_SYS_STATE(s) => Some(s.landed_state),
            _ => None,
        })
        .await;
    assert_eq!(in_air, Some(dialect::MavLandedState::MAV_LANDED_STATE_IN_AIR));

    // Propeller of motor 1 off.
    let unit = dialect::FailureUnit::FAILURE_UNIT_SYSTEM_MOTOR as i32 as f32;
    let off = dialect::FailureType::FAILURE_TYPE_OFF as i32 as f32;
    let r = command(
        &mut gcs,
        MavCmd::MAV_CMD_INJECT_FAILURE,
        [unit, off, 1.0, 0., 0., 0., 0.],
    )
    .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert!(wait_text(&mut gcs, "motor 1 lost thrust", T).await.is_some());

    // The built-in FC cannot fly on three motors: the crash is reported.
    let severity = wait_text(&mut gcs, "Crashed at", Duration::from_secs(20)).await;
    assert_eq!(severity, Some(dialect::MavSeverity::MAV_SEVERITY_CRITICAL));
    let mut landed = None;
    let mut disarmed = None;
    while landed.is_none() || disarmed.is_none() {
        match gcs.next(T).await.expect("messages after the crash") {
            MavMessage::EXTENDED_SYS_STATE(s) => landed = Some(s.landed_state),
            MavMessage::HEARTBEAT(h) => {
                disarmed = Some(
                    !h.base_mode
                        .contains(dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
                );
                assert_eq!(h.system_status, dialect::MavState::MAV_STATE_EMERGENCY);
            }
            _ => {}
        }
    }
    assert_eq!(landed, Some(dialect::MavLandedState::MAV_LANDED_STATE_ON_GROUND));
    assert_eq!(disarmed, Some(true));

    let summary = server.join_timeout(T).expect("run ends");
    assert_eq!(summary.end, EndReason::Crash);
    assert!(summary.crashed());
    assert_eq!(summary.vehicle.health_mask, 0b1110);
    let json = summary.to_json();
    assert_eq!(json["crashed"], true);
    assert!(json["crash"]["speed_m_s"].as_f64().unwrap() > 1.0);
}

#[tokio::test]
async fn take_off_and_land_again_without_a_crash() {
    let (server, mut gcs) = start(config(Speed::Factor(10.0))).await;
    take_off(&mut gcs, 2.0).await;
    let r = command(&mut gcs, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]).await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert!(
        wait_text(&mut gcs, "Landing detected, disarmed", Duration::from_secs(30))
            .await
            .is_some()
    );
    let summary = server.stop().expect("summary");
    assert!(!summary.crashed());
    assert!(summary.vehicle.position_ned_m[2].abs() < 1e-6, "on the ground");
}
