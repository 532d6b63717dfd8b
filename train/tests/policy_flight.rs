//! The committed two-motor policy holds its spin: flown for 60 s from the
//! paper's random starts, beyond the paper's 10 s, it fails no more often
//! than over 10 s. The previous model, trained on 5 s episodes, lasted the
//! paper's window but not much longer: every one of these 40 flights
//! crashed within 60 s (4 within 10 s). This test guards against that.

use std::path::Path;

use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::supervisor::SupervisorParams;
use propguard_core::Airframe;
use propguard_train::eval::failure_rate;
use propguard_train::fly::TrainedPolicy;
use propguard_train::onnx::PolicyFile;
use propguard_train::vehicle::VehicleSpec;

/// The committed two-motor policy on the paper airframe, flying with `a` and `b` lost.
fn committed_two_motor(a: Motor, b: Motor) -> (TrainedPolicy, Airframe, MotorHealth) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/policy_2.onnx");
    let file = PolicyFile::read(&path).expect("committed policy");
    let policy = TrainedPolicy::new(std::sync::Arc::new(file), &path).expect("policy metadata");
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING.with_failed(a).with_failed(b);
    (policy, airframe, health)
}

#[test]
fn the_two_motor_policy_flies_a_minute_as_well_as_ten_seconds() {
    let (policy, airframe, health) = committed_two_motor(Motor::M1, Motor::M2);
    let flown = |flight_s: f64| {
        failure_rate(
            &airframe,
            &VehicleSpec::Nominal,
            health,
            &SupervisorParams::default(),
            40,
            1001,
            flight_s,
            &|| Box::new(policy.clone()),
        )
        .expect("campaign")
    };
    let (short, long) = (flown(10.0), flown(60.0));
    eprintln!(
        "policy_2, 40 starts: {} failed within 10 s, {} within 60 s",
        short.failures, long.failures
    );
    assert!(
        long.failures <= short.failures + 1,
        "{} of 40 crashed within 60 s, {} within 10 s",
        long.failures,
        short.failures
    );
    assert!(long.failure_rate <= 0.3, "{:?}", long);
}

/// The step scenario's error along the step starts at the step's length
/// less where the hold had the vehicle when the step came, so a hold error
/// on the far side shows in full. From other take-off headings the flight
/// differs, and every one of them survives.
#[test]
fn the_step_error_starts_from_the_hold_and_every_heading_survives() {
    use propguard_train::eval::{tracking, tracking_spread, StepScenario};

    let (policy, airframe, health) = committed_two_motor(Motor::M3, Motor::M4);
    let params = SupervisorParams::default();
    let spread = tracking_spread(
        &airframe,
        &VehicleSpec::Nominal,
        health,
        &params,
        StepScenario::PAPER.step_ned_m,
        6,
        1001,
        &|| Box::new(policy.clone()),
    )
    .expect("spread");
    assert_eq!((spread.runs, spread.survived), (6, 6), "{spread:?}");
    for f in &spread.flights {
        // One control period of motion lies between the hold and the first error.
        assert!(
            f.max_err_y_m >= 1.0 - f.along_step_at_step_m - 0.01,
            "heading {}: max error {} with a hold of {} along the step",
            f.heading_rad,
            f.max_err_y_m,
            f.along_step_at_step_m
        );
    }
    let holds: Vec<f64> = spread.flights.iter().map(|f| f.along_step_at_step_m).collect();
    assert!(
        spread.along_step_at_step_m.max - spread.along_step_at_step_m.min > 0.01,
        "the heading changed nothing: {holds:?}"
    );
    // A flight of the spread is the single flight from its heading.
    let first = &spread.flights[0];
    let single = tracking(
        &airframe,
        &airframe,
        health,
        &params,
        &StepScenario {
            heading_rad: first.heading_rad,
            ..StepScenario::PAPER
        },
        Box::new(policy.clone()),
        |_, _, _, _| {},
    )
    .expect("flight");
    assert_eq!(single.max_err_y_m, first.max_err_y_m);
    assert_eq!(single.along_step_at_step_m, first.along_step_at_step_m);
}

/// The simulator flies `--vehicle`, the decision core believes `--airframe`:
/// a heavier vehicle flies another flight than the nominal one, and a core
/// that believes the heavier vehicle flies it differently again.
#[test]
fn the_core_believes_the_airframe_while_the_simulator_flies_the_vehicle() {
    use propguard_train::eval::{tracking, StepScenario};

    let (policy, paper, health) = committed_two_motor(Motor::M1, Motor::M2);
    let mut heavy = paper.clone();
    heavy.mass_kg *= 1.15;
    heavy.inertia_kg_m2 = heavy.inertia_kg_m2.map(|i| i * 1.15);
    let params = SupervisorParams::default();
    let fly = |believed: &Airframe, flown: &Airframe| {
        tracking(
            believed,
            flown,
            health,
            &params,
            &StepScenario::PAPER,
            Box::new(policy.clone()),
            |_, _, _, _| {},
        )
        .expect("flight")
    };
    let nominal = fly(&paper, &paper);
    let split = fly(&paper, &heavy);
    let knows = fly(&heavy, &heavy);
    eprintln!(
        "final error: nominal {} m, heavy vehicle believed paper {} m, believed heavy {} m",
        nominal.final_err_m, split.final_err_m, knows.final_err_m
    );
    assert_ne!(
        nominal.max_err_y_m, split.max_err_y_m,
        "the simulator ignored --vehicle"
    );
    assert_ne!(
        split.max_err_y_m, knows.max_err_y_m,
        "the core ignored --airframe"
    );
    // Envelope vehicles differ per run and follow the seed.
    let e = VehicleSpec::Envelope.vehicles(&paper, 1001, 3).expect("draws");
    assert!(e[0].0 != e[1].0 && e[0].0.mass_kg != paper.mass_kg);
}
