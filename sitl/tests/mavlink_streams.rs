//! Telemetry rates on vehicle time: PX4 onboard defaults, and
//! MAV_CMD_SET_MESSAGE_INTERVAL up to the 100 Hz control rate.

mod mavlink_common;

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use mavlink::{Message, MessageData};
use mavlink_common::*;
use propguard_sitl::server::client::{vehicle_time_s, GroundStation};
use propguard_sitl::server::Speed;

/// Vehicle times of messages with id `id` over `span_s` seconds of vehicle time.
async fn collect(gcs: &mut GroundStation, id: u32, span_s: f64) -> Vec<f64> {
    let mut times: Vec<f64> = Vec::new();
    let mut t0 = None;
    gcs.wait_for(T, |m| {
        let t = vehicle_time_s(m)?;
        let start = *t0.get_or_insert(t);
        if m.message_id() == id {
            times.push(t);
        }
        (t - start >= span_s).then_some(())
    })
    .await
    .expect("telemetry keeps coming");
    times
}

/// Rate (Hz) and share of 10 ms steps of a series of vehicle times.
fn rate(times: &[f64]) -> (f64, f64) {
    let span = times.last().unwrap() - times.first().unwrap();
    let steps = times
        .windows(2)
        .filter(|w| ((w[1] - w[0]) * 1e3 - 10.0).abs() < 0.5)
        .count();
    (
        (times.len() - 1) as f64 / span,
        steps as f64 / (times.len() - 1) as f64,
    )
}

#[tokio::test]
async fn set_message_interval_gives_100_hz_in_vehicle_time() {
    let (server, mut gcs) = start(config(Speed::Factor(5.0))).await;
    let aq = dialect::ATTITUDE_QUATERNION_DATA::ID;
    let odom = dialect::ODOMETRY_DATA::ID;

    let before = collect(&mut gcs, aq, 1.0).await;
    let (hz, _) = rate(&before);
    assert!(
        (hz - 50.0).abs() < 3.0,
        "default ATTITUDE_QUATERNION {hz} Hz, PX4 onboard sends 50"
    );

    for id in [aq, odom] {
        assert_eq!(
            gcs.set_message_interval(id, 10_000.0, T).await,
            Some(MavResult::MAV_RESULT_ACCEPTED)
        );
    }
    let after = collect(&mut gcs, aq, 2.0).await;
    let (hz, ten_ms) = rate(&after);
    assert!(
        (hz - 100.0).abs() < 2.0,
        "ATTITUDE_QUATERNION at {hz} Hz of vehicle time"
    );
    assert!(ten_ms > 0.97, "only {ten_ms} of the intervals are 10 ms");
    let (hz, _) = rate(&collect(&mut gcs, odom, 2.0).await);
    assert!((hz - 100.0).abs() < 2.0, "ODOMETRY at {hz} Hz");

    // Off, then back to the default.
    assert_eq!(
        gcs.set_message_interval(aq, -1.0, T).await,
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    gcs.drain();
    let off = collect(&mut gcs, aq, 1.0).await;
    assert!(
        off.len() <= 1,
        "{} ATTITUDE_QUATERNION after disabling it",
        off.len()
    );
    assert_eq!(
        gcs.set_message_interval(aq, 0.0, T).await,
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    let (hz, _) = rate(&collect(&mut gcs, aq, 1.0).await);
    assert!((hz - 50.0).abs() < 3.0, "default restored: {hz} Hz");
    drop(server);
}

#[tokio::test]
async fn message_interval_is_reported_and_bad_requests_refused() {
    let (_server, mut gcs) = start(config(Speed::Factor(5.0))).await;
    let lpn = dialect::LOCAL_POSITION_NED_DATA::ID as f32;
    #[allow(deprecated)] // superseded by REQUEST_MESSAGE(MESSAGE_INTERVAL), still sent by ground stations
    let r = command(
        &mut gcs,
        MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL,
        [lpn, 0., 0., 0., 0., 0., 0.],
    )
    .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    let interval = gcs
        .wait_for(T, |m| match m {
            MavMessage::MESSAGE_INTERVAL(i) => Some(i.interval_us),
            _ => None,
        })
        .await;
    assert_eq!(interval, Some(33_333), "LOCAL_POSITION_NED at 30 Hz by default");
    // A message the SITL does not stream, and a NaN interval.
    let gps = dialect::GPS_RAW_INT_DATA::ID;
    assert_eq!(
        gcs.set_message_interval(gps, 10_000.0, T).await,
        Some(MavResult::MAV_RESULT_UNSUPPORTED)
    );
    let aq = dialect::ATTITUDE_QUATERNION_DATA::ID;
    assert_eq!(
        gcs.set_message_interval(aq, f32::NAN, T).await,
        Some(MavResult::MAV_RESULT_DENIED)
    );
}

#[tokio::test]
async fn every_stream_carries_vehicle_time_and_sane_values() {
    let (_server, mut gcs) = start(config(Speed::Max)).await;
    let mut seen = std::collections::BTreeSet::new();
    gcs.wait_for(Duration::from_secs(20), |m| {
        match m {
            MavMessage::ATTITUDE_QUATERNION(q) => {
                let n = q.q1 * q.q1 + q.q2 * q.q2 + q.q3 * q.q3 + q.q4 * q.q4;
                assert!((n - 1.0).abs() < 1e-5);
            }
            MavMessage::SERVO_OUTPUT_RAW(s) => assert_eq!(s.servo1_raw, 1000, "disarmed: motors off"),
            MavMessage::ACTUATOR_OUTPUT_STATUS(a) => {
                assert_eq!(a.active, 4);
                assert!(a.actuator[..4].iter().all(|&c| c == 0.0));
            }
            MavMessage::EXTENDED_SYS_STATE(s) => {
                assert_eq!(
                    s.landed_state,
                    dialect::MavLandedState::MAV_LANDED_STATE_ON_GROUND
                )
            }
            MavMessage::ODOMETRY(o) => {
                assert_eq!(o.frame_id, dialect::MavFrame::MAV_FRAME_LOCAL_NED);
                assert_eq!(o.child_frame_id, dialect::MavFrame::MAV_FRAME_BODY_FRD);
            }
            _ => {}
        }
        seen.insert(m.message_name());
        (seen.len() >= 10).then_some(())
    })
    .await
    .unwrap_or_else(|| panic!("streams seen: {seen:?}"));
}
