//! Commands, parameters, missions and signing, as a ground station sees them.

mod mavlink_common;

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use mavlink::MessageData;
use mavlink_common::*;
use propguard_sitl::server::client::GroundStation;
use propguard_sitl::server::{LinkAddress, ServerThread, Speed};

fn inject_motor_off(motor: f32) -> [f32; 7] {
    let unit = dialect::FailureUnit::FAILURE_UNIT_SYSTEM_MOTOR as i32 as f32;
    let off = dialect::FailureType::FAILURE_TYPE_OFF as i32 as f32;
    [unit, off, motor, 0., 0., 0., 0.]
}

#[tokio::test]
async fn failure_injection_is_refused_without_the_flag() {
    let (server, mut gcs) = start(config(Speed::Factor(5.0))).await;
    let r = command(&mut gcs, MavCmd::MAV_CMD_INJECT_FAILURE, inject_motor_off(2.0)).await;
    assert_eq!(r, MavResult::MAV_RESULT_DENIED);
    assert!(wait_text(&mut gcs, "Failure injection disabled", T)
        .await
        .is_some());
    tokio::time::sleep(Duration::from_millis(100)).await;
    let summary = server.stop().unwrap();
    assert_eq!(summary.vehicle.health_mask, 0b1111, "no motor may fail");
}

#[tokio::test]
async fn failure_injection_with_the_flag_takes_the_motor() {
    let mut cfg = config(Speed::Factor(5.0));
    cfg.vehicle.allow_failure_injection = true;
    let (server, mut gcs) = start(cfg).await;
    let r = command(&mut gcs, MavCmd::MAV_CMD_INJECT_FAILURE, inject_motor_off(2.0)).await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert!(wait_text(&mut gcs, "motor 2 lost thrust (0% left)", T)
        .await
        .is_some());
    // Motor 9 does not exist; an unsupported unit (GPS) is refused.
    let r = command(&mut gcs, MavCmd::MAV_CMD_INJECT_FAILURE, inject_motor_off(9.0)).await;
    assert_eq!(r, MavResult::MAV_RESULT_DENIED);
    let gps = [
        dialect::FailureUnit::FAILURE_UNIT_SENSOR_GPS as i32 as f32,
        1.0,
        0.,
        0.,
        0.,
        0.,
        0.,
    ];
    assert_eq!(
        command(&mut gcs, MavCmd::MAV_CMD_INJECT_FAILURE, gps).await,
        MavResult::MAV_RESULT_UNSUPPORTED
    );
    let summary = server.stop().unwrap();
    assert_eq!(summary.vehicle.health_mask, 0b1101);
}

#[tokio::test]
async fn parameters_missions_version_and_unsupported_commands() {
    let (_server, mut gcs) = start(config(Speed::Factor(5.0))).await;
    gcs.send(&MavMessage::PARAM_REQUEST_LIST(
        dialect::PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        },
    ))
    .await
    .unwrap();
    let mut params = std::collections::BTreeMap::new();
    let mut count = 0;
    gcs.wait_for(T, |m| {
        if let MavMessage::PARAM_VALUE(p) = m {
            count = p.param_count;
            params.insert(
                p.param_id.to_str().unwrap().to_string(),
                (p.param_value, p.param_type),
            );
        }
        (count > 0 && params.len() == usize::from(count)).then_some(())
    })
    .await
    .expect("all parameters");
    // INT32 parameters are encoded bytewise, as PX4 does.
    let (autostart, kind) = params["SYS_AUTOSTART"];
    assert_eq!(
        (autostart.to_bits(), kind),
        (4001, dialect::MavParamType::MAV_PARAM_TYPE_INT32)
    );
    assert_eq!(params["MAV_SYS_ID"].0.to_bits(), 1);
    assert_eq!(
        params["MIS_TAKEOFF_ALT"],
        (2.5, dialect::MavParamType::MAV_PARAM_TYPE_REAL32)
    );
    for name in [
        "MPC_XY_VEL_MAX",
        "MPC_Z_VEL_MAX_UP",
        "COM_RC_IN_MODE",
        "MIS_TAKEOFF_ALT",
    ] {
        assert!(params.contains_key(name), "{name}");
    }

    let set = |name: &str, value: f32| {
        let mut id = [0u8; 16];
        id[..name.len()].copy_from_slice(name.as_bytes());
        MavMessage::PARAM_SET(dialect::PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: 1,
            param_id: id.into(),
            param_type: dialect::MavParamType::MAV_PARAM_TYPE_REAL32,
        })
    };
    let value_of = |name: &'static str| {
        move |m: &MavMessage| match m {
            MavMessage::PARAM_VALUE(p) if p.param_id.to_str() == Ok(name) => Some(p.param_value),
            _ => None,
        }
    };
    gcs.send(&set("MIS_TAKEOFF_ALT", 4.0)).await.unwrap();
    assert_eq!(gcs.wait_for(T, value_of("MIS_TAKEOFF_ALT")).await, Some(4.0));
    gcs.send(&set("MPC_Z_VEL_MAX_UP", 2.0)).await.unwrap();
    assert_eq!(gcs.wait_for(T, value_of("MPC_Z_VEL_MAX_UP")).await, Some(2.0));
    gcs.send(&set("SYS_AUTOSTART", 1.0)).await.unwrap();
    let v = gcs.wait_for(T, value_of("SYS_AUTOSTART")).await.unwrap();
    assert_eq!(v.to_bits(), 4001, "read-only");
    // An INT32 set the way MAVProxy/QGroundControl send it to PX4 (bytewise), and as a plain number.
    let mut rc_mode = set("COM_RC_IN_MODE", f32::from_bits(1));
    if let MavMessage::PARAM_SET(p) = &mut rc_mode {
        p.param_type = dialect::MavParamType::MAV_PARAM_TYPE_INT32;
    }
    gcs.send(&rc_mode).await.unwrap();
    assert_eq!(
        gcs.wait_for(T, value_of("COM_RC_IN_MODE"))
            .await
            .map(f32::to_bits),
        Some(1)
    );
    gcs.send(&set("COM_RC_IN_MODE", 2.0)).await.unwrap();
    assert_eq!(
        gcs.wait_for(T, value_of("COM_RC_IN_MODE"))
            .await
            .map(f32::to_bits),
        Some(2)
    );
    gcs.send(&set("MPC_XY_VEL_MAX", f32::NAN)).await.unwrap();
    let v = gcs.wait_for(T, value_of("MPC_XY_VEL_MAX")).await.unwrap();
    assert!(v.is_finite(), "NaN refused");

    gcs.send(&MavMessage::MISSION_REQUEST_LIST(
        dialect::MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
            mission_type: dialect::MavMissionType::MAV_MISSION_TYPE_MISSION,
        },
    ))
    .await
    .unwrap();
    let n = gcs
        .wait_for(T, |m| match m {
            MavMessage::MISSION_COUNT(c) => Some((c.count, c.target_system)),
            _ => None,
        })
        .await;
    assert_eq!(n, Some((0, GroundStation::SYSTEM_ID)));

    let id = dialect::AUTOPILOT_VERSION_DATA::ID as f32;
    assert_eq!(
        command(
            &mut gcs,
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [id, 0., 0., 0., 0., 0., 0.]
        )
        .await,
        MavResult::MAV_RESULT_ACCEPTED
    );
    let caps = gcs
        .wait_for(T, |m| match m {
            MavMessage::AUTOPILOT_VERSION(v) => Some(v.capabilities),
            _ => None,
        })
        .await
        .expect("AUTOPILOT_VERSION");
    assert!(caps.contains(dialect::MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2));

    assert_eq!(
        command(
            &mut gcs,
            MavCmd::MAV_CMD_DO_SET_SERVO,
            [1., 1500., 0., 0., 0., 0., 0.]
        )
        .await,
        MavResult::MAV_RESULT_UNSUPPORTED
    );
    // Disarmed: take-off is refused, arming twice is fine, disarming on the ground too.
    let takeoff = command(
        &mut gcs,
        MavCmd::MAV_CMD_NAV_TAKEOFF,
        [0., 0., 0., 0., 0., 0., 3.],
    )
    .await;
    assert_ne!(takeoff, MavResult::MAV_RESULT_ACCEPTED);
    // Commands for another system are not ours.
    gcs.send(&MavMessage::COMMAND_LONG(dialect::COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_NAV_LAND,
        target_system: 42,
        ..Default::default()
    }))
    .await
    .unwrap();
    let ack = gcs
        .wait_for(Duration::from_millis(300), |m| match m {
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_NAV_LAND => Some(()),
            _ => None,
        })
        .await;
    assert!(ack.is_none(), "answered a command for system 42");
}

#[tokio::test]
async fn signed_link_ignores_unsigned_packets() {
    let key = [0x5a; 32];
    let mut cfg = config(Speed::Factor(5.0));
    cfg.signing_key = Some(key);
    let server = propguard_sitl::server::ServerThread::spawn(cfg).unwrap();

    let mut unsigned = GroundStation::connect(server.local_addr()).await.unwrap();
    let r = unsigned
        .command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [148., 0., 0., 0., 0., 0., 0.],
            Duration::from_millis(500),
        )
        .await;
    assert_eq!(r, None, "an unsigned command was answered");

    let mut wrong = GroundStation::connect_signed(server.local_addr(), Some([0x11; 32]))
        .await
        .unwrap();
    let r = wrong
        .command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [148., 0., 0., 0., 0., 0., 0.],
            Duration::from_millis(500),
        )
        .await;
    assert_eq!(r, None, "a command signed with another key was answered");

    let mut signed = GroundStation::connect_signed(server.local_addr(), Some(key))
        .await
        .unwrap();
    let r = signed
        .command(MavCmd::MAV_CMD_REQUEST_MESSAGE, [148., 0., 0., 0., 0., 0., 0.], T)
        .await;
    assert_eq!(r, Some(MavResult::MAV_RESULT_ACCEPTED));
    let summary = server.stop().unwrap();
    assert_eq!(summary.vehicle.counts.commands, 1);
}

/// An unsigned stranger's datagrams do not turn a signed link's telemetry
/// towards the stranger: the reply address follows validly signed packets only.
#[tokio::test]
async fn an_unsigned_stranger_does_not_take_a_signed_links_telemetry() {
    let key = [0x5a; 32];
    let mut cfg = config(Speed::Factor(5.0));
    cfg.signing_key = Some(key);
    let server = propguard_sitl::server::ServerThread::spawn(cfg).unwrap();
    let mut signed = GroundStation::connect_signed(server.local_addr(), Some(key))
        .await
        .unwrap();
    signed.heartbeat().await.unwrap();
    let first = signed
        .wait_for(T, |m| {
            matches!(m, MavMessage::ATTITUDE_QUATERNION(_)).then_some(())
        })
        .await;
    assert!(first.is_some(), "the signed station got no telemetry");
    let mut stranger = GroundStation::connect(server.local_addr()).await.unwrap();
    for _ in 0..20 {
        stranger.heartbeat().await.unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // The signed station says nothing more, and still hears the vehicle.
    signed.drain();
    let mut heard = 0;
    let until = tokio::time::Instant::now() + Duration::from_millis(300);
    while tokio::time::Instant::now() < until {
        if let Some(MavMessage::ATTITUDE_QUATERNION(_)) = signed.next(Duration::from_millis(50)).await {
            heard += 1;
        }
    }
    assert!(
        heard >= 20,
        "the signed station heard {heard} attitudes in 300 ms"
    );
    let stolen =
        stranger.drain().len() + usize::from(stranger.next(Duration::from_millis(50)).await.is_some());
    assert_eq!(stolen, 0, "the stranger got telemetry");
    server.stop().unwrap();
}

#[tokio::test]
async fn a_ground_station_and_a_companion_on_separate_ports_both_get_the_vehicle() {
    let mut config = config(Speed::Factor(4.0));
    config.extra_links = vec![LinkAddress::Listen(([127, 0, 0, 1], 0).into())];
    let server = ServerThread::spawn(config).expect("server starts");
    let addrs = server.local_addrs().to_vec();
    assert_eq!(addrs.len(), 2);
    assert_ne!(addrs[0].port(), addrs[1].port());
    let mut companion = GroundStation::connect(addrs[0]).await.unwrap();
    let mut gcs = GroundStation::connect(addrs[1]).await.unwrap();
    // Both keep receiving while both talk: neither link steals the other's stream.
    for _ in 0..3 {
        companion.heartbeat().await.unwrap();
        gcs.heartbeat().await.unwrap();
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    for station in [&mut companion, &mut gcs] {
        station.drain();
        let got = station
            .wait_for(T, |m| {
                matches!(m, MavMessage::ATTITUDE_QUATERNION(_)).then_some(())
            })
            .await;
        assert!(got.is_some(), "a link got no telemetry");
    }
    // A command from the second link is obeyed and acknowledged there.
    assert_eq!(
        command(
            &mut gcs,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        )
        .await,
        MavResult::MAV_RESULT_ACCEPTED
    );
    server.stop().unwrap();
}
