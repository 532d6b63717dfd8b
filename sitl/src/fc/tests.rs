//! Unit tests of the mode machine (no physics: hand-made measurements).

use super::*;

fn at(position_ned_m: Vector3<f64>) -> Measurement {
    Measurement {
        t_s: 0.0,
        attitude: UnitQuaternion::identity(),
        rate_body_rad_s: Vector3::zeros(),
        position_ned_m,
        velocity_ned_m_s: Vector3::zeros(),
    }
}

fn autopilot() -> Autopilot {
    Autopilot::new(&Airframe::paper(), 0.01)
}

#[test]
fn disarmed_commands_nothing_and_idle_spins_the_motors_slowly() {
    let mut ap = autopilot();
    let m = at(Vector3::zeros());
    assert_eq!(ap.update(&m, true), [0.0; 4]);
    ap.arm(&m).unwrap();
    assert_eq!(ap.mode(), FlightMode::Idle);
    assert_eq!(ap.update(&m, true), [ap.gains().idle_command; 4]);
    ap.disarm(false).unwrap();
    assert_eq!(ap.update(&m, true), [0.0; 4]);
}

#[test]
fn arming_is_refused_in_the_air_or_when_moving() {
    let mut ap = autopilot();
    let m = at(Vector3::new(0.0, 0.0, -5.0));
    ap.update(&m, false);
    assert_eq!(
        ap.arm(&m),
        Err(FcError::Refused {
            action: "arm",
            mode: FlightMode::Disarmed
        })
    );
    let mut ap = autopilot();
    let moving = Measurement {
        velocity_ned_m_s: Vector3::new(3.0, 0.0, 0.0),
        ..at(Vector3::zeros())
    };
    assert!(ap.arm(&moving).is_err());
    let nan = Measurement {
        velocity_ned_m_s: Vector3::new(f64::NAN, 0.0, 0.0),
        ..at(Vector3::zeros())
    };
    assert_eq!(ap.arm(&nan), Err(FcError::Invalid { what: "measurement" }));
}

#[test]
fn takeoff_and_land_need_an_armed_vehicle_and_a_valid_altitude() {
    let mut ap = autopilot();
    let m = at(Vector3::new(1.0, 2.0, 0.0));
    assert_eq!(
        ap.takeoff(5.0),
        Err(FcError::Refused {
            action: "takeoff",
            mode: FlightMode::Disarmed
        })
    );
    assert_eq!(
        ap.land(),
        Err(FcError::Refused {
            action: "land",
            mode: FlightMode::Disarmed
        })
    );
    ap.update(&m, true);
    ap.arm(&m).unwrap();
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert_eq!(
            ap.takeoff(bad),
            Err(FcError::Invalid {
                what: "takeoff altitude"
            })
        );
    }
    ap.takeoff(5.0).unwrap();
    assert_eq!(ap.mode(), FlightMode::Takeoff);
    assert_eq!(ap.position_target().position_ned_m, Vector3::new(1.0, 2.0, -5.0));
}

#[test]
fn offboard_targets_are_validated_and_accepted_only_in_flight_modes() {
    let mut ap = autopilot();
    let m = at(Vector3::zeros());
    let sp = PositionSetpoint {
        position_ned_m: Vector3::new(0.0, 1.0, -5.0),
        yaw_rad: 0.0,
    };
    assert!(matches!(ap.set_position_target(sp), Err(FcError::Refused { .. })));
    ap.update(&m, true);
    ap.arm(&m).unwrap();
    assert!(matches!(ap.set_position_target(sp), Err(FcError::Refused { .. })));
    ap.takeoff(5.0).unwrap();
    let bad = PositionSetpoint {
        position_ned_m: Vector3::new(f64::NAN, 0.0, 0.0),
        ..sp
    };
    assert_eq!(
        ap.set_position_target(bad),
        Err(FcError::Invalid {
            what: "position target"
        })
    );
    let bad = PositionSetpoint {
        yaw_rad: f64::INFINITY,
        ..sp
    };
    assert_eq!(
        ap.set_position_target(bad),
        Err(FcError::Invalid { what: "yaw target" })
    );
    ap.set_position_target(sp).unwrap();
    assert_eq!(ap.mode(), FlightMode::Hold);
    assert_eq!(ap.position_target(), sp);
}

#[test]
fn disarm_in_flight_needs_force() {
    let mut ap = autopilot();
    let ground = at(Vector3::zeros());
    ap.update(&ground, true);
    ap.arm(&ground).unwrap();
    ap.takeoff(5.0).unwrap();
    ap.update(&at(Vector3::new(0.0, 0.0, -2.0)), false);
    assert_eq!(
        ap.disarm(false),
        Err(FcError::Refused {
            action: "disarm",
            mode: FlightMode::Takeoff
        })
    );
    assert!(ap.armed());
    ap.disarm(true).unwrap();
    assert!(!ap.armed());
    assert_eq!(ap.update(&at(Vector3::new(0.0, 0.0, -2.0)), false), [0.0; 4]);
}

#[test]
fn non_finite_measurements_never_reach_the_motors() {
    let mut ap = autopilot();
    let ground = at(Vector3::zeros());
    ap.update(&ground, true);
    ap.arm(&ground).unwrap();
    ap.takeoff(5.0).unwrap();
    let good = ap.update(&ground, true);
    let nan = Measurement {
        rate_body_rad_s: Vector3::new(f64::NAN, 0.0, 0.0),
        ..ground
    };
    assert_eq!(ap.update(&nan, true), good);
    assert!(good.iter().all(|c| c.is_finite() && (0.0..=1.0).contains(c)));
}

#[test]
fn landing_on_the_ground_spools_down_and_disarms_after_a_second() {
    let mut ap = autopilot();
    let ground = at(Vector3::zeros());
    ap.update(&ground, true);
    ap.arm(&ground).unwrap();
    ap.land().unwrap();
    let mut steps = 0;
    while ap.armed() {
        let c = ap.update(&ground, true);
        assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
        steps += 1;
        assert!(steps < 200, "did not disarm");
    }
    assert!((99..=101).contains(&steps), "{steps}");
}

#[test]
fn heading_wraps_the_short_way() {
    assert!((wrap_pi(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    assert!((wrap_pi(-0.5) + 0.5).abs() < 1e-12);
    assert!((wrap_pi(2.0 * std::f64::consts::PI - 0.1) + 0.1).abs() < 1e-12);
}
