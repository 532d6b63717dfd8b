//! Closed-loop flights of the built-in flight controller through the physics.
//!
//! Every test flies `propguard_sitl::Sim` with `fc::Autopilot` in the loop
//! (measure → update → step, 100 Hz control, 400 Hz physics) and checks
//! behaviour against the true state. Measured numbers are printed
//! (`cargo test -p propguard-sitl --test fc_flight -- --nocapture`).

use std::f64::consts::FRAC_PI_2;

use nalgebra::Vector3;
use propguard_core::{Airframe, Motor};
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::fc::{Autopilot, FcError, FlightMode, PositionSetpoint};
use propguard_sitl::{Contact, Failure, Sim, SimConfig};

/// Seconds after take-off after which the vehicle counts as settled.
const SETTLE_S: f64 = 15.0;

struct Flight {
    sim: Sim,
    ap: Autopilot,
}

impl Flight {
    fn new(config: SimConfig) -> Flight {
        let sim = Sim::new(config).unwrap();
        let ap = Autopilot::new(sim.airframe(), sim.control_dt_s());
        Flight { sim, ap }
    }

    fn paper() -> Flight {
        Flight::new(SimConfig::new(Airframe::paper()))
    }

    /// One control period.
    fn step(&mut self) {
        let m = self.sim.measure();
        let cmd = self.ap.update(&m, self.sim.contact() == Contact::Landed);
        self.sim.step(&cmd);
    }

    /// Fly `seconds`, calling `each` after every control period.
    fn fly(&mut self, seconds: f64, mut each: impl FnMut(&Flight)) {
        let n = (seconds / self.sim.control_dt_s()).round() as usize;
        for _ in 0..n {
            self.step();
            each(self);
        }
    }

    /// Arm on the ground, take off to `altitude_m` and fly until settled.
    fn take_off(&mut self, altitude_m: f64) {
        self.step();
        let m = self.sim.measure();
        self.ap.arm(&m).unwrap();
        self.fly(0.5, |_| {});
        assert_eq!(self.sim.contact(), Contact::Landed, "idle must not lift off");
        self.ap.takeoff(altitude_m).unwrap();
        self.fly(SETTLE_S, |_| {});
        assert_eq!(self.ap.mode(), FlightMode::Hold);
        assert!(!self.sim.contact().is_crashed());
    }

    fn position(&self) -> Vector3<f64> {
        self.sim.state().position_ned_m
    }

    fn yaw_rad(&self) -> f64 {
        propguard_core::frame::yaw_rad(&self.sim.state().attitude)
    }
}

fn hover_target(altitude_m: f64) -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -altitude_m)
}

/// Holds the current target for 10 s within `tolerance_m` per axis, with
/// quiet body rates (no limit cycle in any axis).
fn assert_holds_within(flight: &mut Flight, tolerance_m: f64, label: &str) -> Vector3<f64> {
    let target = flight.ap.position_target().position_ned_m;
    let mut max_rate = Vector3::zeros();
    let mut worst = Vector3::zeros();
    flight.fly(10.0, |f| {
        worst = worst.sup(&(f.position() - target).abs());
        max_rate = max_rate.sup(&f.sim.state().rate_body_rad_s.abs());
    });
    eprintln!(
        "{label}: hold error over 10 s x {:.4} y {:.4} z {:.4} m, max |rate| {:.1e} rad/s",
        worst.x,
        worst.y,
        worst.z,
        max_rate.max()
    );
    assert!(worst.max() < tolerance_m, "{label}: hold error {worst}");
    assert!(max_rate.max() < 0.01, "{label}: body rates {max_rate}");
    worst
}

#[test]
fn takes_off_to_5m_and_holds_within_10cm() {
    let mut f = Flight::paper();
    f.take_off(5.0);
    assert_eq!(f.ap.position_target().position_ned_m, hover_target(5.0));
    assert_holds_within(&mut f, 0.1, "paper");
    let hover_n = f.sim.airframe().hover_thrust_per_motor_n();
    let thrust = f.sim.produced_thrust_n();
    eprintln!("paper: motor thrust {thrust:?} N, m·g/4 = {hover_n:.4} N");
    for t in thrust {
        assert!((t - hover_n).abs() < 0.02 * hover_n, "{thrust:?} vs {hover_n}");
    }
}

#[test]
fn mueller2014_takes_off_and_holds() {
    let mut f = Flight::new(SimConfig::new(Airframe::mueller2014()));
    f.take_off(5.0);
    assert_holds_within(&mut f, 0.1, "mueller2014");
    let hover_n = f.sim.airframe().hover_thrust_per_motor_n();
    for t in f.sim.produced_thrust_n() {
        assert!((t - hover_n).abs() < 0.02 * hover_n);
    }
    // Its weak yaw (κ = 2.75 mm, strong rotor reaction) still turns 90°.
    let target = f.ap.position_target().position_ned_m;
    f.ap.set_position_target(PositionSetpoint {
        position_ned_m: target,
        yaw_rad: FRAC_PI_2,
    })
    .unwrap();
    let mut drift = 0.0_f64;
    f.fly(8.0, |f| drift = drift.max((f.position() - target).abs().max()));
    let yaw_err = (f.yaw_rad() - FRAC_PI_2).abs();
    eprintln!(
        "mueller2014 yaw 90°: error after 8 s {:.3}°, drift {drift:.4} m",
        yaw_err.to_degrees()
    );
    assert!(yaw_err < 1f64.to_radians() && drift < 0.1, "{yaw_err} {drift}");
}

#[test]
fn takeoff_climbs_at_the_limited_speed_without_overshoot() {
    let mut f = Flight::paper();
    f.step();
    let m = f.sim.measure();
    f.ap.arm(&m).unwrap();
    f.ap.takeoff(5.0).unwrap();
    let (mut max_climb, mut max_alt) = (0.0_f64, 0.0_f64);
    f.fly(SETTLE_S, |f| {
        max_climb = max_climb.max(-f.sim.state().velocity_ned_m_s.z);
        max_alt = max_alt.max(-f.position().z);
    });
    eprintln!("takeoff: max climb {max_climb:.3} m/s, max altitude {max_alt:.3} m");
    assert!(max_climb <= f.ap.gains().takeoff_speed_m_s * 1.1, "{max_climb}");
    assert!(max_alt < 5.1, "{max_alt}");
}

#[test]
fn follows_a_1m_step_in_y() {
    let mut f = Flight::paper();
    f.take_off(5.0);
    let target = Vector3::new(0.0, 1.0, -5.0);
    f.ap.set_position_target(PositionSetpoint {
        position_ned_m: target,
        yaw_rad: 0.0,
    })
    .unwrap();
    let (mut max_y, mut off_axis, mut max_tilt) = (f64::MIN, 0.0_f64, 0.0_f64);
    let mut t_90 = None;
    let mut t = 0.0;
    f.fly(10.0, |f| {
        t += f.sim.control_dt_s();
        let p = f.position();
        max_y = max_y.max(p.y);
        off_axis = off_axis.max(p.x.abs()).max((p.z + 5.0).abs());
        max_tilt = max_tilt.max(propguard_core::frame::tilt_rad(&f.sim.state().rotation()));
        if t_90.is_none() && p.y >= 0.9 {
            t_90 = Some(t);
        }
    });
    let overshoot = max_y - 1.0;
    let final_err = (f.position() - target).abs().max();
    eprintln!(
        "step y: rise to 90 % {:.2} s, overshoot {:.4} m, off-axis {:.4} m, max tilt {:.1}°, final error {:.4} m",
        t_90.unwrap_or(f64::NAN),
        overshoot,
        off_axis,
        max_tilt.to_degrees(),
        final_err
    );
    assert!(t_90.is_some_and(|t| t < 2.5));
    assert!(overshoot < 0.15, "overshoot {overshoot}");
    assert!(off_axis < 0.1, "off-axis {off_axis}");
    assert!(final_err < 0.02, "final {final_err}");

    // Then a 90° heading change, holding position.
    f.ap.set_position_target(PositionSetpoint {
        position_ned_m: target,
        yaw_rad: FRAC_PI_2,
    })
    .unwrap();
    let mut drift = 0.0_f64;
    let mut max_yaw_rate = 0.0_f64;
    f.fly(6.0, |f| {
        drift = drift.max((f.position() - target).abs().max());
        max_yaw_rate = max_yaw_rate.max(f.sim.state().rate_body_rad_s.z.abs());
    });
    let yaw_err = (f.yaw_rad() - FRAC_PI_2).abs();
    eprintln!(
        "yaw 90°: error after 6 s {:.3}°, max yaw rate {:.2} rad/s, position drift {:.4} m",
        yaw_err.to_degrees(),
        max_yaw_rate,
        drift
    );
    assert!(yaw_err < 1f64.to_radians(), "yaw error {yaw_err}");
    assert!(drift < 0.1, "drift {drift}");
}

#[test]
fn holds_position_in_gusts_with_sensor_noise() {
    let cases = [
        (Airframe::paper(), 1),
        (Airframe::paper(), 2),
        (Airframe::paper(), 3),
        (Airframe::mueller2014(), 4),
    ];
    for (airframe, seed) in cases {
        let name = airframe.name.clone();
        let config = SimConfig {
            seed,
            noise: Some(SensorNoise::default()),
            wind: Some(WindConfig::default()),
            ..SimConfig::new(airframe)
        };
        let mut f = Flight::new(config);
        f.take_off(5.0);
        let (mut err, mut max_yaw_rate, mut max_tilt) = (Vector3::zeros(), 0.0_f64, 0.0_f64);
        f.fly(20.0, |f| {
            err = err.sup(&(f.position() - hover_target(5.0)).abs());
            max_yaw_rate = max_yaw_rate.max(f.sim.state().rate_body_rad_s.z.abs());
            max_tilt = max_tilt.max(propguard_core::frame::tilt_rad(&f.sim.state().rotation()));
        });
        eprintln!(
            "gusts {name} seed {seed}: max error x {:.3} y {:.3} z {:.3} m over 20 s, \
             max yaw rate {max_yaw_rate:.3} rad/s, max tilt {:.1}°",
            err.x,
            err.y,
            err.z,
            max_tilt.to_degrees()
        );
        assert!(!f.sim.contact().is_crashed());
        assert!(err.max() < 0.5, "{name} seed {seed}: {err}");
        // No yaw limit cycle excited by the noise (the rotor reaction makes one easy).
        assert!(max_yaw_rate < 0.2, "{name} seed {seed}: yaw rate {max_yaw_rate}");
    }
}

#[test]
fn lands_and_disarms() {
    let mut f = Flight::paper();
    f.take_off(5.0);
    f.ap.land().unwrap();
    assert_eq!(f.ap.mode(), FlightMode::Land);
    let (mut t, mut max_descent, mut touchdown_s) = (0.0, 0.0_f64, None);
    let mut disarmed_s = None;
    while t < 15.0 {
        let before = f.sim.state().velocity_ned_m_s.z;
        f.step();
        t += f.sim.control_dt_s();
        max_descent = max_descent.max(f.sim.state().velocity_ned_m_s.z);
        if touchdown_s.is_none() && f.sim.contact() == Contact::Landed {
            touchdown_s = Some((t, before));
        }
        if disarmed_s.is_none() && !f.ap.armed() {
            disarmed_s = Some(t);
        }
    }
    let (touch_t, touch_v) = touchdown_s.expect("no touchdown");
    let disarm_t = disarmed_s.expect("did not disarm");
    eprintln!(
        "land: max descent {max_descent:.3} m/s, touchdown at {touch_t:.2} s at {touch_v:.3} m/s, \
         disarmed {:.2} s after touchdown, horizontal drift {:.4} m",
        disarm_t - touch_t,
        f.position().xy().norm()
    );
    assert_eq!(f.sim.contact(), Contact::Landed);
    assert_eq!(f.ap.mode(), FlightMode::Disarmed);
    assert!(max_descent < 0.8 && touch_v < 0.8);
    assert!((0.9..1.5).contains(&(disarm_t - touch_t)));
    assert!(f.position().xy().norm() < 0.05);
    assert_eq!(f.sim.last_command(), [0.0; 4]);
}

#[test]
fn motor_off_at_hover_crashes_without_fault_tolerance() {
    for motor in Motor::ALL {
        let mut f = Flight::paper();
        f.take_off(5.0);
        let fail_s = f.sim.time_s() + 0.5;
        f.sim.inject(Failure {
            t_s: fail_s,
            motor,
            thrust_scale: 0.0,
        });
        f.fly(6.0, |_| {});
        let Contact::Crashed {
            t_s,
            speed_m_s,
            tilt_rad,
        } = f.sim.contact()
        else {
            panic!(
                "{motor}: the FC alone survived a lost propeller: {:?}",
                f.sim.state()
            );
        };
        eprintln!(
            "{motor} off: crash {:.2} s after the failure at {speed_m_s:.1} m/s, tilt {:.0}°",
            t_s - fail_s,
            tilt_rad.to_degrees()
        );
        assert!(t_s - fail_s < 4.0);
    }
}

#[test]
fn refuses_mode_changes_that_are_unsafe() {
    let mut f = Flight::paper();
    assert!(matches!(f.ap.takeoff(5.0), Err(FcError::Refused { .. })));
    assert!(matches!(f.ap.land(), Err(FcError::Refused { .. })));
    f.take_off(5.0);
    let m = f.sim.measure();
    assert_eq!(
        f.ap.arm(&m),
        Err(FcError::Refused {
            action: "arm",
            mode: FlightMode::Hold
        })
    );
    assert_eq!(
        f.ap.disarm(false),
        Err(FcError::Refused {
            action: "disarm",
            mode: FlightMode::Hold
        })
    );
    assert!(f.ap.armed());
    // Still flying fine after the refusals.
    assert_holds_within(&mut f, 0.1, "after refusals");
    // Forced disarm in the air: motors stop, and it cannot re-arm while falling.
    f.ap.disarm(true).unwrap();
    f.fly(0.3, |_| {});
    assert_eq!(f.sim.last_command(), [0.0; 4]);
    let m = f.sim.measure();
    assert!(matches!(f.ap.arm(&m), Err(FcError::Refused { .. })));
}
