//! `eval system` on the nominal vehicle: the daemon's core with its shipped
//! settings names every loss, names no healthy motor and keeps every
//! single-loss vehicle in the air. A change to the core, its defaults or
//! the committed policies that breaks the complete system fails here.

use std::sync::Arc;

use propguard_core::detector::ResidualSettings;
use propguard_core::supervisor::SupervisorParams;
use propguard_core::Airframe;
use propguard_train::fly::TrainedPolicy;
use propguard_train::onnx::PolicyFile;
use propguard_train::system;
use propguard_train::vehicle::VehicleSpec;

fn policy(name: &str) -> TrainedPolicy {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("onnx")
        .join(name);
    TrainedPolicy::new(
        Arc::new(PolicyFile::read(&path).expect("committed policy")),
        &path,
    )
    .expect("metadata")
}

/// Fly every one of `specs` with the core believing `paper`.
fn fly_all(
    specs: &[system::SystemSpec],
    settings: &ResidualSettings,
    params: &SupervisorParams,
    policies: &(dyn Fn() -> propguard_core::policy::Policies + Sync),
) -> Vec<system::SystemFlight> {
    let paper = Airframe::paper();
    specs
        .iter()
        .map(|s| system::fly(&paper, settings, params, s, policies).expect("flight"))
        .collect()
}

#[test]
fn the_shipped_core_flies_single_and_double_losses_on_the_nominal_vehicle() {
    let paper = Airframe::paper();
    let policies = system::policies(policy("policy_3.onnx"), policy("policy_2.onnx"));
    let plan = system::SystemPlan {
        flights: 6,
        seed: 7101,
        ..Default::default()
    };
    let specs = system::specs(&paper, &VehicleSpec::Nominal, &plan).expect("specs");
    let flights = fly_all(
        &specs,
        &ResidualSettings::SHIPPED,
        &SupervisorParams::default(),
        &policies,
    );
    let summary = system::summarize(&paper, &VehicleSpec::Nominal, &flights);
    eprintln!("{}", serde_json::to_string(&summary).unwrap());
    assert!(
        summary.single_loss_flights > 0 && summary.double_loss_flights > 0,
        "{summary:?}"
    );
    assert_eq!(summary.false_verdicts, 0, "{summary:?}");
    assert_eq!(summary.first_misses, 0, "{summary:?}");
    assert_eq!(summary.single_loss_crashes, 0, "{summary:?}");
    assert!(summary.first_latency_s.max < 0.1, "{summary:?}");
    assert!(summary.max_error_after_single_loss_m.max < 2.0, "{summary:?}");
    assert_eq!(
        summary.second_idle, 0,
        "the policies fly the opposite motor: {summary:?}"
    );

    // The same flights with the model-based controller: it commands the
    // opposite motor to zero, so a second loss there is no miss.
    let model_based = SupervisorParams {
        controller: propguard_core::supervisor::Controller::ModelBased,
        ..SupervisorParams::default()
    };
    let flights = fly_all(&specs, &ResidualSettings::SHIPPED, &model_based, &policies);
    let summary = system::summarize(&paper, &VehicleSpec::Nominal, &flights);
    eprintln!("model-based: {}", serde_json::to_string(&summary).unwrap());
    assert_eq!(summary.false_verdicts, 0, "{summary:?}");
    assert_eq!(
        summary.single_loss_crashes + summary.double_loss_crashes,
        0,
        "{summary:?}"
    );
    assert_eq!(summary.second_idle, summary.double_loss_flights, "{summary:?}");
    assert_eq!(summary.second_misses, 0, "{summary:?}");
}

/// The protection against false verdicts on a vehicle that is not the preset:
/// 20 % more mass and inertia and a 10 ms command latency, the core believing
/// `paper`. As shipped it names no healthy motor and keeps every single-loss
/// vehicle up; judged with the gyro noise alone (the detector before the
/// model uncertainty and the explained-share check) it switches healthy
/// motors off in most flights.
#[test]
fn a_heavier_vehicle_with_latency_gets_no_false_verdict_from_the_shipped_detector() {
    let paper = Airframe::paper();
    let mut heavy = paper.clone();
    heavy.mass_kg *= 1.2;
    heavy.inertia_kg_m2 = heavy.inertia_kg_m2.map(|i| i * 1.2);
    heavy.command_latency_s = 0.01;
    let vehicle = VehicleSpec::Fixed {
        name: "heavy".into(),
        airframe: Box::new(heavy),
    };
    let policies = system::policies(policy("policy_3.onnx"), policy("policy_2.onnx"));
    let plan = system::SystemPlan {
        flights: 8,
        double_share: 0.0,
        seed: 7401,
        ..Default::default()
    };
    let specs = system::specs(&paper, &vehicle, &plan).expect("specs");
    let summary_with = |settings: &ResidualSettings| {
        let flights = fly_all(&specs, settings, &SupervisorParams::default(), &policies);
        for f in &flights {
            // Each false verdict comes with the tilt it was named at.
            assert_eq!(f.false_verdict_tilt_deg.len(), f.false_verdicts.len(), "{f:?}");
            assert!(
                f.false_verdict_tilt_deg.iter().all(|t| (0.0..=180.0).contains(t)),
                "{f:?}"
            );
        }
        system::summarize(&paper, &vehicle, &flights)
    };
    let shipped = summary_with(&ResidualSettings::SHIPPED);
    eprintln!("shipped: {}", serde_json::to_string(&shipped).unwrap());
    assert_eq!(shipped.false_verdicts, 0, "{shipped:?}");
    assert_eq!(
        (shipped.first_misses, shipped.single_loss_crashes),
        (0, 0),
        "{shipped:?}"
    );
    let bare = summary_with(&ResidualSettings {
        uncertainty: Default::default(),
        min_explained_share: 0.0,
        ..ResidualSettings::SHIPPED
    });
    eprintln!(
        "without the model uncertainty and the explained share: {}",
        serde_json::to_string(&bare).unwrap()
    );
    assert!(
        bare.false_verdicts >= 4,
        "the case no longer tests the protection: {bare:?}"
    );
}

/// What the identification tells of a vehicle whose pitch inertia exceeds
/// its roll inertia (the vehicles the three-motor policy loses most often,
/// docs/envelope.md): after 20 s of flight it has solved, and its Iyy / Ixx
/// is the vehicle's within 10 %, whatever the common scale it finds.
#[test]
fn the_identification_finds_a_pitch_heavy_vehicle_s_inertia_ratio() {
    let paper = Airframe::paper();
    let mut pitch_heavy = paper.clone();
    pitch_heavy.inertia_kg_m2 = [7e-3 * 0.8, 7e-3 * 1.2, 12e-3];
    let vehicle = VehicleSpec::Fixed {
        name: "pitch-heavy".into(),
        airframe: Box::new(pitch_heavy),
    };
    let policies = system::policies(policy("policy_3.onnx"), policy("policy_2.onnx"));
    let plan = system::SystemPlan {
        flights: 2,
        double_share: 0.0,
        first_loss_s: (25.0, 30.0),
        after_last_loss_s: 1.0,
        seed: 7501,
    };
    let specs = system::specs(&paper, &vehicle, &plan).expect("specs");
    let flights = fly_all(
        &specs,
        &ResidualSettings::SHIPPED,
        &SupervisorParams::default(),
        &policies,
    );
    let summary = system::summarize(&paper, &vehicle, &flights);
    eprintln!("{}", serde_json::to_string(&flights).unwrap());
    assert_eq!(summary.identified_flights, 2, "{summary:?}");
    assert!(summary.identified_pitch_over_roll_error.max < 0.1, "{summary:?}");
}
