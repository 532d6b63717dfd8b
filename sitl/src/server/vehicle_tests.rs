//! Unit tests of [`super::Vehicle`]: robustness against any message of the dialect and
//! extreme parameters, and vehicle-time stamps.
use super::*;
use mavlink::Message;
use propguard_core::Airframe;

fn vehicle() -> Vehicle {
    Vehicle::new(VehicleConfig {
        sim: SimConfig::new(Airframe::paper()),
        override_timeout_s: 0.1,
        allow_failure_injection: true,
    })
    .unwrap()
}

const FROM: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

#[test]
fn no_message_of_the_dialect_makes_it_panic() {
    let mut v = vehicle();
    let mut out = Vec::new();
    for id in 0..=u32::from(u16::MAX) {
        if let Some(m) = MavMessage::default_message_from_id(id) {
            v.handle(&FROM, &m, &mut out);
        }
    }
    v.tick::<Vec<u8>>(None, &mut out).unwrap();
    assert!(!out.is_empty());
}

#[test]
fn extreme_command_parameters_are_answered_not_panicked_on() {
    use dialect::MavCmd::*;
    let values = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        -1.0,
        0.0,
        1.0,
        3.0,
        5.0,
        101.0,
        21196.0,
        1e30,
        -1e30,
    ];
    let commands = [
        MAV_CMD_COMPONENT_ARM_DISARM,
        MAV_CMD_NAV_TAKEOFF,
        MAV_CMD_NAV_LAND,
        MAV_CMD_DO_SET_MODE,
        MAV_CMD_SET_MESSAGE_INTERVAL,
        MAV_CMD_REQUEST_MESSAGE,
        MAV_CMD_INJECT_FAILURE,
    ];
    let mut v = vehicle();
    let mut out = Vec::new();
    let mut k = 0usize;
    for cmd in commands {
        for _ in 0..300 {
            let p: [f32; 7] = std::array::from_fn(|i| values[(k * 7 + i * 5 + k / 3) % values.len()]);
            k += 1;
            out.clear();
            v.command(&FROM, cmd, p, &mut out);
            assert!(
                matches!(out.first(), Some(MavMessage::COMMAND_ACK(_))),
                "{cmd:?} {p:?}"
            );
            v.tick::<Vec<u8>>(None, &mut out).unwrap();
        }
    }
    for x in values {
        let mut controls = [x; 8];
        controls[0] = 0.5;
        v.handle(
            &FROM,
            &MavMessage::SET_ACTUATOR_CONTROL_TARGET(dialect::SET_ACTUATOR_CONTROL_TARGET_DATA {
                controls,
                ..Default::default()
            }),
            &mut out,
        );
        v.handle(
            &FROM,
            &MavMessage::SET_POSITION_TARGET_LOCAL_NED(dialect::SET_POSITION_TARGET_LOCAL_NED_DATA {
                x,
                y: x,
                z: x,
                yaw: x,
                coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            }),
            &mut out,
        );
        v.tick::<Vec<u8>>(None, &mut out).unwrap();
    }
    assert!(v.sim().state().position_ned_m.iter().all(|c| c.is_finite()));
}

#[test]
fn telemetry_is_stamped_with_vehicle_time() {
    let mut v = vehicle();
    let mut out = Vec::new();
    for _ in 0..100 {
        v.tick::<Vec<u8>>(None, &mut out).unwrap();
    }
    let last_aq = out
        .iter()
        .rev()
        .find_map(|m| match m {
            MavMessage::ATTITUDE_QUATERNION(q) => Some(q.time_boot_ms),
            _ => None,
        })
        .unwrap();
    assert_eq!(last_aq, 980, "50 Hz stream, last emission at 0.98 s");
    assert!((v.time_s() - 1.0).abs() < 1e-9);
    assert_eq!(
        out.iter().filter(|m| m.message_id() == 0).count(),
        1,
        "one HEARTBEAT per second"
    );
}
