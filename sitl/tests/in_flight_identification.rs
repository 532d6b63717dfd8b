//! In-flight identification of the residual model (`propguard_core::identification`)
//! flown on the SITL physics: healthy flights of a vehicle that differs from its preset.
use nalgebra::Vector3;
use propguard_core::detect::{CommandSample, GyroSample};
use propguard_core::Airframe;
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::fc::{Autopilot, PositionSetpoint};
use propguard_sitl::{BodyState, Sim, SimConfig};

use propguard_core::detect::{ResidualInput, ResidualModel, VehicleTime};
use propguard_core::identification::*;

fn nominal() -> ResidualModel {
    ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01)
}

/// Healthy flight of `truth` on the SITL physics (noise, gusts), flown by
/// the built-in FC tuned for the paper airframe, a new setpoint within
/// ±1.5 m every 2 s: the detector's input per 100 Hz tick.
struct Flight {
    sim: Sim,
    ap: Autopilot,
    k: u64,
}

impl Flight {
    fn new(truth: &Airframe, seed: u64) -> Flight {
        let config = SimConfig {
            seed,
            noise: Some(SensorNoise::default()),
            wind: Some(WindConfig {
                mean_ned_m_s: Vector3::new(1.0, 0.5, 0.0),
                gust_std_m_s: 1.0,
                gust_time_s: 1.0,
            }),
            ..SimConfig::new(truth.clone())
        };
        let mut sim = Sim::new(config).unwrap();
        let hover = Vector3::new(0.0, 0.0, -5.0);
        sim.set_state(BodyState::hovering(hover, truth.hover_thrust_per_motor_n()));
        let mut ap = Autopilot::new(&Airframe::paper(), 0.01);
        ap.engage_in_flight(PositionSetpoint {
            position_ned_m: hover,
            yaw_rad: 0.0,
        })
        .unwrap();
        Flight { sim, ap, k: 0 }
    }

    fn tick(&mut self) -> (ResidualInput, VehicleTime) {
        self.k += 1;
        if self.k.is_multiple_of(200) {
            let f = |j: u64| ((self.k / 200 * 7 + j) % 7) as f64 / 2.0 - 1.5;
            let target = Vector3::new(f(0), f(3), -5.0 + f(5) / 2.0);
            let _ = self.ap.set_position_target(PositionSetpoint {
                position_ned_m: target,
                yaw_rad: f(1) / 3.0,
            });
        }
        let m = self.sim.measure();
        let cmd = self.ap.update(&m, false);
        let t = VehicleTime::from_secs_f64(m.t_s);
        let input = ResidualInput {
            gyro: Some(GyroSample {
                t,
                rate_body_rad_s: m.rate_body_rad_s.into(),
            }),
            command: Some(CommandSample { t, command: cmd }),
            attitude: None,
            airborne: true,
        };
        self.sim.step(&cmd);
        (input, t)
    }
}

#[test]
fn a_heavier_slower_vehicle_is_identified_from_held_back_flight() {
    let mut truth = Airframe::paper();
    truth.inertia_kg_m2 = truth.inertia_kg_m2.map(|i| i * 1.15);
    truth.motor_time_constant_s *= 1.5;
    let mut plant = Flight::new(&truth, 3);
    let schedule = IdentifySchedule {
        solve_every_s: 10.0,
        until_s: 90.0,
    };
    let mut id = InFlightIdentification::new(nominal(), schedule, None).unwrap();
    let mut models = vec![];
    for _ in 0..10_000 {
        let (input, now) = plant.tick();
        if let Some(m) = id.push(&input, now) {
            models.push(m);
        }
    }
    assert!(
        id.stopped(),
        "90 s of data should stop it: {} samples",
        id.samples()
    );
    for m in &models {
        eprintln!(
            "{} samples: lag {:.4} s, inertia {:?}",
            m.samples, m.lag_s, m.inertia_kg_m2
        );
    }
    assert!(models.len() >= 3, "solved {} times", models.len());
    assert!(models.windows(2).all(|w| w[1].samples > w[0].samples));
    let last = models.last().unwrap();
    for a in 0..2 {
        let err = last.inertia_kg_m2[a] / truth.inertia_kg_m2[a] - 1.0;
        assert!(err.abs() < 0.08, "axis {a}: {:?}", last.inertia_kg_m2);
    }
    assert_eq!(last.model.axes[2], nominal().axes[2], "yaw stays nominal");
    assert_eq!(last.inertia_kg_m2[2], nominal().inertia_kg_m2()[2]);
    assert!(
        (last.lag_s / truth.motor_time_constant_s - 1.0).abs() < 0.25,
        "lag {}",
        last.lag_s
    );
    let floor = nominal().residual_std_rad_s2;
    assert!((0..3).all(|a| last.model.residual_std_rad_s2[a] >= floor[a]));
}

#[test]
fn held_back_ticks_are_dropped_at_a_fault_and_nothing_is_taken_after() {
    let mut plant = Flight::new(&Airframe::paper(), 4);
    let schedule = IdentifySchedule {
        solve_every_s: 10.0,
        until_s: 100.0,
    };
    let mut id = InFlightIdentification::new(nominal(), schedule, None).unwrap();
    for _ in 0..300 {
        let (input, now) = plant.tick();
        id.push(&input, now);
    }
    let before = id.samples();
    id.stop();
    for _ in 0..2000 {
        let (input, now) = plant.tick();
        assert!(id.push(&input, now).is_none());
    }
    assert_eq!(id.samples(), before);
    assert!(before > 0 && before < 300 - HOLD_BACK as u64 + 1);
}

#[test]
fn a_model_from_less_data_than_the_one_in_use_is_not_taken() {
    let mut plant = Flight::new(&Airframe::paper(), 5);
    let schedule = IdentifySchedule {
        solve_every_s: 10.0,
        until_s: 30.0,
    };
    let mut first = InFlightIdentification::new(nominal(), schedule, None).unwrap();
    let mut saved = None;
    for _ in 0..4000 {
        let (input, now) = plant.tick();
        saved = first.push(&input, now).or(saved);
    }
    let saved = saved.expect("identified");
    let mut second = InFlightIdentification::new(nominal(), schedule, Some(&saved)).unwrap();
    let mut taken = vec![];
    for _ in 0..2500 {
        let (input, now) = plant.tick();
        taken.extend(second.push(&input, now));
    }
    assert!(
        taken.is_empty(),
        "{} s of data replaced {} s",
        taken.len(),
        saved.samples
    );
}

#[test]
fn a_saved_model_reads_back_and_one_of_another_airframe_is_refused() {
    let mut plant = Flight::new(&Airframe::paper(), 6);
    let schedule = IdentifySchedule {
        solve_every_s: 10.0,
        until_s: 12.0,
    };
    let mut id = InFlightIdentification::new(nominal(), schedule, None).unwrap();
    let mut identified = None;
    for _ in 0..1500 {
        let (input, now) = plant.tick();
        identified = id.push(&input, now).or(identified);
    }
    let saved = SavedModel {
        format: SAVED_MODEL_FORMAT.into(),
        airframe: "paper".into(),
        nominal: nominal(),
        identified: identified.expect("identified"),
    };
    let text = saved.to_json();
    assert_eq!(SavedModel::parse(&text, &nominal()).unwrap(), saved);
    let other = ResidualModel::from_airframe(&Airframe::paper(), 0.03, 0.01);
    let err = SavedModel::parse(&text, &other).unwrap_err();
    assert!(err.to_string().contains("another nominal model"), "{err}");
    let err = SavedModel::parse("{\"format\": 3}", &nominal()).unwrap_err();
    assert!(err.to_string().contains("not a saved PropGuard model"), "{err}");
    let wrong = text.replace(SAVED_MODEL_FORMAT, "v0");
    assert!(matches!(
        SavedModel::parse(&wrong, &nominal()),
        Err(SavedModelError::Format(_))
    ));
}
