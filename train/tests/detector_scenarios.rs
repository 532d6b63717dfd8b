//! Closed-loop scenarios of the residual detector on the SITL physics: the
//! built-in flight controller flies, gusts and sensor noise are on, motors
//! differ by ±5 %. The detector uses its default debounce (threshold 40 held
//! 3 ticks, window 6) — a conservative setting; `eval detection` calibrates
//! the real one.

use nalgebra::Vector3;
use propguard_core::detect::{
    Detector, Fault, Identifier, IdentifyConfig, ResidualConfig, ResidualDetector, ResidualModel, Stage,
};
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::Airframe;
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::fc::{Autopilot, PositionSetpoint};
use propguard_sitl::{BodyState, Contact, Failure, Sim, SimConfig};
use propguard_train::detection::flights::{FlightSpec, LossKind, Pilot, Scenario, StageKind};
use propguard_train::detection::learned::default_scenario;

fn nominal_model() -> ResidualModel {
    ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01)
}

fn scenario(loss: LossKind, misalign_ticks: i32) -> Scenario {
    Scenario {
        loss,
        misalign_ticks,
        ..default_scenario(Airframe::paper(), StageKind::FourToThree, Pilot::Fc)
    }
}

/// Fly `spec` with `det`; the first confirmed fault and its latency after the spec's fault (s).
fn detect(s: &Scenario, spec: &FlightSpec, det: &mut ResidualDetector) -> Option<(Fault, f64)> {
    let mut found = None;
    s.fly(spec, &s.pilot, |tick| {
        let v = det.update(&tick.input, tick.t);
        if v.fault.is_fault() {
            let t = v.confirmed_at.unwrap().as_secs_f64();
            found = Some((v.fault, t - spec.fault.map_or(0.0, |f| f.0)));
            return false;
        }
        true
    })
    .unwrap();
    found
}

fn failure_spec(seed: u64, t_s: f64, motor: Motor) -> FlightSpec {
    FlightSpec {
        seed,
        duration_s: t_s + 1.0,
        first_failed: None,
        fault: Some((t_s, motor)),
        detector_on_s: 0.0,
    }
}

#[test]
fn motor_off_at_hover_detected_within_50ms() {
    let airframe = Airframe::paper();
    for motor in Motor::ALL {
        for (k, t_fail) in [2.0, 2.0042, 2.0077].into_iter().enumerate() {
            let config = SimConfig {
                seed: 10 * motor.index() as u64 + k as u64,
                noise: Some(SensorNoise::default()),
                failures: vec![Failure {
                    t_s: t_fail,
                    motor,
                    thrust_scale: 0.0,
                }],
                ..SimConfig::new(airframe.clone())
            };
            let mut sim = Sim::new(config).unwrap();
            let hover = Vector3::new(0.0, 0.0, -5.0);
            sim.set_state(BodyState::hovering(hover, airframe.hover_thrust_per_motor_n()));
            let mut ap = Autopilot::new(&airframe, 0.01);
            ap.engage_in_flight(PositionSetpoint {
                position_ned_m: hover,
                yaw_rad: 0.0,
            })
            .unwrap();
            let mut det =
                ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree)
                    .unwrap();
            let mut found = None;
            for _ in 0..300 {
                let m = sim.measure();
                let cmd = ap.update(&m, false);
                let t = propguard_core::detect::VehicleTime::from_secs_f64(m.t_s);
                let input = propguard_core::detect::ResidualInput {
                    gyro: Some(propguard_core::detect::GyroSample {
                        t,
                        rate_body_rad_s: m.rate_body_rad_s.into(),
                    }),
                    command: Some(propguard_core::detect::CommandSample { t, command: cmd }),
                    attitude: None,
                    airborne: sim.contact() == Contact::Airborne,
                };
                let v = det.update(&input, t);
                if v.fault.is_fault() {
                    found = Some((v.fault, m.t_s - t_fail));
                    break;
                }
                sim.step(&cmd);
            }
            let (fault, latency) = found.expect("detected");
            assert_eq!(fault, Fault::MotorLost(motor));
            assert!(
                (0.0..=0.05).contains(&latency),
                "{motor} at {t_fail}: {latency} s"
            );
        }
    }
}

#[test]
fn aggressive_healthy_flight_raises_no_alarm() {
    let s = scenario(LossKind::Total, 0);
    for seed in 0..4 {
        let spec = FlightSpec {
            seed,
            duration_s: 60.0,
            first_failed: None,
            fault: None,
            detector_on_s: 0.0,
        };
        let mut det =
            ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree).unwrap();
        let mut max_score = 0.0f64;
        let mut evaluated = 0;
        s.fly(&spec, &Pilot::Fc, |tick| {
            let v = det.update(&tick.input, tick.t);
            assert!(
                !v.fault.is_fault(),
                "seed {seed}: false alarm at {}: {v:?}",
                tick.t
            );
            max_score = max_score.max(v.score);
            evaluated += usize::from(v.evaluated);
            true
        })
        .unwrap();
        assert!(evaluated > 5000, "seed {seed}: only {evaluated} evaluations");
        assert!(max_score < 40.0, "seed {seed}: max score {max_score}");
    }
}

#[test]
fn partial_loss_50_percent_detected() {
    let s = scenario(LossKind::Partial(0.5), 0);
    let mut latencies = vec![];
    for (i, motor) in Motor::ALL.into_iter().enumerate() {
        for k in 0..2 {
            let spec = failure_spec(100 + 2 * i as u64 + k, 5.0 + 1.3 * k as f64, motor);
            let mut det =
                ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree)
                    .unwrap();
            let (fault, latency) = detect(&s, &spec, &mut det).expect("half a motor lost is found");
            assert_eq!(fault, Fault::MotorLost(motor));
            assert!(latency >= 0.0, "alarm before the loss");
            latencies.push(latency);
        }
    }
    latencies.sort_by(f64::total_cmp);
    assert!(latencies[latencies.len() / 2] < 0.15, "median {:?}", latencies);
}

#[test]
fn wrong_motor_never_named_in_symmetric_cases() {
    // The same flight (same seed: same manoeuvres, wind, noise) with each
    // motor lost in turn at the same moments: the detector names that motor.
    let s = scenario(LossKind::Total, 0);
    for t_fail in [4.0, 6.5, 9.25] {
        for motor in Motor::ALL {
            let spec = failure_spec(7, t_fail, motor);
            let mut det =
                ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree)
                    .unwrap();
            let found = detect(&s, &spec, &mut det);
            let (fault, latency) = found.unwrap_or_else(|| panic!("{motor} at {t_fail} s not detected"));
            assert_eq!(fault, Fault::MotorLost(motor), "at {t_fail} s");
            assert!((0.0..0.5).contains(&latency), "{motor} at {t_fail} s: {latency}");
        }
    }
}

fn identify(s: &Scenario, seeds: std::ops::Range<u64>) -> propguard_core::detect::Identified {
    let mut pooled = Identifier::new(nominal_model(), IdentifyConfig::default()).unwrap();
    for seed in seeds {
        let spec = FlightSpec {
            seed,
            duration_s: 40.0,
            first_failed: None,
            fault: None,
            detector_on_s: 0.0,
        };
        let mut one = Identifier::new(nominal_model(), IdentifyConfig::default()).unwrap();
        one.set_working(MotorHealth::ALL_WORKING);
        s.fly(&spec, &Pilot::Fc, |tick| {
            one.push(&tick.input, tick.t);
            true
        })
        .unwrap();
        pooled.merge(&one).unwrap();
    }
    pooled.solve().unwrap()
}

#[test]
fn one_tick_misalignment_handled() {
    // Commands stamped one tick late: the identification measures the offset,
    // and with it the detector is as quick as with aligned streams.
    let s = scenario(LossKind::Total, 1);
    let id = identify(&s, 0..2);
    assert!(
        (id.delay_s + 0.010).abs() <= 0.0026,
        "identified delay {} s",
        id.delay_s
    );
    let config = ResidualConfig::default();
    let mut latencies = vec![];
    for (i, motor) in Motor::ALL.into_iter().enumerate() {
        let spec = failure_spec(300 + i as u64, 6.0 + 0.37 * i as f64, motor);
        let mut det = ResidualDetector::new(id.model.clone(), config, Stage::FourToThree).unwrap();
        let (fault, latency) = detect(&s, &spec, &mut det).expect("detected");
        assert_eq!(fault, Fault::MotorLost(motor));
        assert!(latency >= 0.0);
        latencies.push(latency);
    }
    latencies.sort_by(f64::total_cmp);
    assert!(latencies[1] <= 0.06 && latencies[3] <= 0.15, "{latencies:?}");
}

#[test]
fn identification_recovers_inertia_and_lag_errors_in_closed_loop() {
    // The real vehicle is 15 % heavier in inertia with a 50 % slower motor.
    let mut s = scenario(LossKind::Total, 0);
    s.inertia_scale = 1.15;
    s.true_lag_s = Some(0.045);
    let id = identify(&s, 10..12);
    let truth = Airframe::paper().inertia_kg_m2.map(|i| i * 1.15);
    for a in 0..2 {
        let err = id.inertia_kg_m2[a] / truth[a] - 1.0;
        assert!(err.abs() < 0.08, "axis {a}: {:?} vs {truth:?}", id.inertia_kg_m2);
    }
    assert!((id.lag_s / 0.045 - 1.0).abs() < 0.25, "lag {}", id.lag_s);
    let nominal = id.nominal_rms_rad_s2.expect("nominal on the grid");
    assert!(
        id.fit_rms_rad_s2[0] < nominal[0] && id.fit_rms_rad_s2[1] < nominal[1],
        "{id:?}"
    );
}

/// `eval detection` flies the daemon's own detector object: with
/// `--model in-flight` it identifies on the shipped schedule from the
/// flight's start. On a vehicle with 15 % more inertia and a slower motor,
/// one healthy 60 s flight replaces the nominal model with one nearer the
/// truth in roll and pitch; a 3→2 flight's detector watches the opposite
/// of the first lost motor.
#[test]
fn the_campaigns_fly_the_daemons_detector_identifying_in_flight() {
    use propguard_core::detector::{FaultDetector, ResidualSettings};
    use propguard_train::detection::campaign::{detector_input, ResidualSetup};
    let mut s = scenario(LossKind::Total, 0);
    s.inertia_scale = 1.15;
    s.true_lag_s = Some(0.045);
    // The shipped detector: threshold 40 held 3 ticks, judged with the
    // envelope's model uncertainty.
    let shipped = ResidualSettings::SHIPPED;
    let mut nominal = nominal_model();
    nominal.uncertainty = shipped.uncertainty;
    let mut config = ResidualConfig::default();
    config.debounce.threshold = shipped.threshold;
    config.debounce.ticks = shipped.ticks;
    let setup = ResidualSetup {
        nominal,
        config,
        saved: None,
        identify: shipped.identify,
    };
    let spec = FlightSpec {
        seed: 11,
        duration_s: 60.0,
        first_failed: None,
        fault: None,
        detector_on_s: 0.0,
    };
    let mut det = setup.build(&s, &spec).unwrap();
    let mut identified = Vec::new();
    s.fly(&spec, &s.pilot, |tick| {
        let v = det.update(&detector_input(tick), tick.t);
        assert!(!v.fault.is_fault(), "{v:?}");
        identified.extend(det.take_identified());
        true
    })
    .unwrap();
    let last = identified.last().expect("a model identified in flight");
    assert_eq!(det.model(), &last.model);
    let nominal = Airframe::paper().inertia_kg_m2;
    for a in 0..2 {
        let truth = nominal[a] * 1.15;
        assert!(
            (last.inertia_kg_m2[a] - truth).abs() < (nominal[a] - truth).abs(),
            "axis {a}: identified {:?}, truth {truth}",
            last.inertia_kg_m2
        );
    }
    let three = Scenario {
        stage: StageKind::ThreeToTwo,
        ..s
    };
    let spec = FlightSpec {
        first_failed: Some(Motor::M1),
        ..spec
    };
    let det = setup.build(&three, &spec).unwrap();
    assert_eq!(
        det.stage(),
        Stage::ThreeToTwo {
            first_failed: Motor::M1
        }
    );
}

#[test]
fn wind_alone_makes_no_torque_the_model_misses() {
    // Sanity of the premise: a hovering vehicle in strong gusts keeps healthy residuals small.
    let airframe = Airframe::paper();
    let config = SimConfig {
        seed: 3,
        noise: Some(SensorNoise::default()),
        wind: Some(WindConfig {
            gust_std_m_s: 4.0,
            ..WindConfig::default()
        }),
        ..SimConfig::new(airframe.clone())
    };
    let mut sim = Sim::new(config).unwrap();
    let hover = Vector3::new(0.0, 0.0, -5.0);
    sim.set_state(BodyState::hovering(hover, airframe.hover_thrust_per_motor_n()));
    let mut ap = Autopilot::new(&airframe, 0.01);
    ap.engage_in_flight(PositionSetpoint {
        position_ned_m: hover,
        yaw_rad: 0.0,
    })
    .unwrap();
    let mut det =
        ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree).unwrap();
    let mut sum_sq = [0.0; 3];
    let mut n = 0.0;
    for _ in 0..2000 {
        let m = sim.measure();
        let cmd = ap.update(&m, false);
        let t = propguard_core::detect::VehicleTime::from_secs_f64(m.t_s);
        let input = propguard_core::detect::ResidualInput {
            gyro: Some(propguard_core::detect::GyroSample {
                t,
                rate_body_rad_s: m.rate_body_rad_s.into(),
            }),
            command: Some(propguard_core::detect::CommandSample { t, command: cmd }),
            attitude: None,
            airborne: true,
        };
        assert!(!det.update(&input, t).fault.is_fault());
        if let Some(ev) = det.last_evidence() {
            for a in 0..3 {
                sum_sq[a] += ev.residual_sigma[a] * ev.residual_sigma[a];
            }
            n += 1.0;
        }
        sim.step(&cmd);
    }
    for a in 0..3 {
        let rms = (sum_sq[a] / n).sqrt();
        assert!(rms < 1.3, "axis {a}: healthy residual {rms} σ");
    }
}

#[test]
fn a_lossy_link_costs_little_latency_and_raises_no_alarm() {
    // 10 % of the gyro and of the command samples lost, some in bursts of
    // four: every failure still named, the slowest within 150 ms; a healthy
    // aggressive minute stays quiet at the default debounce.
    let mut s = scenario(LossKind::Total, 0);
    s.sample_loss = 0.1;
    let mut latencies = vec![];
    for (i, motor) in Motor::ALL.into_iter().enumerate() {
        let spec = failure_spec(400 + i as u64, 5.0 + 0.41 * i as f64, motor);
        let mut det =
            ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree).unwrap();
        let (fault, latency) = detect(&s, &spec, &mut det).expect("detected");
        assert_eq!(fault, Fault::MotorLost(motor));
        assert!(latency >= 0.0);
        latencies.push(latency);
        let report = det.alignment();
        assert!(
            report.samples_bridged > 0 && report.intervals_skipped_gap > 0,
            "{report:?}"
        );
    }
    latencies.sort_by(f64::total_cmp);
    eprintln!("10 % loss: latencies {latencies:?} s");
    assert!(latencies[3] <= 0.15, "{latencies:?}");
    let healthy = FlightSpec {
        seed: 410,
        duration_s: 60.0,
        first_failed: None,
        fault: None,
        detector_on_s: 0.0,
    };
    let mut det =
        ResidualDetector::new(nominal_model(), ResidualConfig::default(), Stage::FourToThree).unwrap();
    assert_eq!(detect(&s, &healthy, &mut det), None, "{:?}", det.alignment());
}

#[test]
fn a_vehicle_spread_gives_each_flight_its_own_vehicle_within_the_ranges() {
    use propguard_train::detection::flights::VehicleSpread;
    let plain = scenario(LossKind::Total, 0);
    let spread = Scenario {
        vehicle_spread: Some(VehicleSpread {
            inertia_scale: (0.85, 1.2),
            lag_s: (0.025, 0.05),
        }),
        ..plain.clone()
    };
    let nominal = Airframe::paper();
    assert_eq!(
        plain.true_airframe(7).unwrap().inertia_kg_m2,
        nominal.inertia_kg_m2,
        "no spread: the nominal inertia"
    );
    let vehicles: Vec<Airframe> = (0..200).map(|seed| spread.true_airframe(seed).unwrap()).collect();
    let scales: Vec<f64> = vehicles
        .iter()
        .map(|a| a.inertia_kg_m2[0] / nominal.inertia_kg_m2[0])
        .collect();
    for (a, s) in vehicles.iter().zip(&scales) {
        assert!((0.85..=1.2).contains(s), "inertia scale {s}");
        assert!(
            (a.inertia_kg_m2[2] / nominal.inertia_kg_m2[2] - s).abs() < 1e-12,
            "one scale for all axes"
        );
        assert!((0.025..=0.05).contains(&a.motor_time_constant_s));
    }
    let (lo, hi) = scales
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), &s| (l.min(s), h.max(s)));
    assert!(lo < 0.9 && hi > 1.15, "the range is covered: {lo}..{hi}");
    assert_eq!(
        spread.true_airframe(3).unwrap().inertia_kg_m2,
        vehicles[3].inertia_kg_m2,
        "a flight's vehicle is its seed's"
    );
}

/// The ground station's setpoints (tests/soak.rs over MAVLink) reach farther
/// and in several axes at once; the single-axis steps stay within the steps.
#[test]
fn ground_station_setpoints_ask_for_bigger_moves_than_the_steps() {
    use propguard_train::detection::flights::Setpoints;
    let errors = |setpoints| {
        let s = Scenario {
            setpoints,
            ..default_scenario(Airframe::paper(), StageKind::FourToThree, Pilot::Fc)
        };
        // Three healthy flights of 60 s: the largest horizontal and vertical
        // position errors after the take-off (the first 10 s).
        let mut worst = (0.0f64, 0.0f64);
        for spec in &s.specs(9, 0, 3.0 * 60.0 / 3600.0) {
            s.fly(spec, &s.pilot, |tick| {
                if tick.t.as_secs_f64() < 10.0 {
                    return true;
                }
                let e = &tick.observation.0[9..12];
                worst.0 = worst.0.max(e[0].hypot(e[1]));
                worst.1 = worst.1.max(e[2].abs());
                true
            })
            .unwrap();
        }
        worst
    };
    let steps = errors(Setpoints::Steps);
    let gcs = errors(Setpoints::Gcs);
    eprintln!("largest position error (horizontal, vertical): steps {steps:?} m, gcs {gcs:?} m");
    assert!(
        gcs.0 > 1.5 * steps.0 && gcs.1 > 1.5 * steps.1,
        "steps {steps:?}, gcs {gcs:?}"
    );
}

/// The soak's profile: the target moves only at 15 s (from a settled
/// hover) and then every 20 s.
#[test]
fn soak_setpoints_come_at_15_s_and_then_every_20_s() {
    use propguard_train::detection::flights::Setpoints;
    let s = Scenario {
        setpoints: Setpoints::Soak,
        ..default_scenario(Airframe::paper(), StageKind::FourToThree, Pilot::Fc)
    };
    let spec = &s.specs(5, 0, 60.0 / 3600.0)[0];
    // A jump of the position error between two 10 ms ticks is the target moving.
    let mut jumps = Vec::new();
    let mut last: Option<nalgebra::Vector3<f64>> = None;
    s.fly(spec, &s.pilot, |tick| {
        let e = nalgebra::Vector3::from_column_slice(&tick.observation.0[9..12]);
        if last.is_some_and(|l| (e - l).norm() > 0.2) && tick.t.as_secs_f64() > 10.0 {
            jumps.push(tick.t.as_secs_f64());
        }
        last = Some(e);
        true
    })
    .unwrap();
    assert_eq!(jumps.len(), 3, "{jumps:?}");
    for (t, want) in jumps.iter().zip([15.0, 35.0, 55.0]) {
        assert!((t - want).abs() < 0.02, "{jumps:?}");
    }
}
