//! The committed two-motor policy holds its spin: flown for 60 s from the
//! paper's random starts, beyond the paper's 10 s, it fails no more often
//! than over 10 s. The previous model, trained on 5 s episodes, lasted the
//! paper's window but not much longer: every one of these 40 flights
//! crashed within 60 s (4 within 10 s). This test guards against that.

use std::path::Path;

use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::shown_target::TargetShaping;
use propguard_core::Airframe;
use propguard_train::eval::failure_rate;
use propguard_train::onnx::PolicyFile;

#[test]
fn the_two_motor_policy_flies_a_minute_as_well_as_ten_seconds() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/policy_2.onnx");
    let policy = PolicyFile::read(&path).expect("committed policy");
    let airframe = Airframe::paper();
    let health = MotorHealth::ALL_WORKING
        .with_failed(Motor::M1)
        .with_failed(Motor::M2);
    let map = policy.action_map(&airframe, health).expect("action map");
    let flown = |flight_s: f64| {
        failure_rate(
            &airframe,
            health,
            &map,
            &TargetShaping::DEFAULT,
            40,
            1001,
            flight_s,
            |obs| policy.act(obs),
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
