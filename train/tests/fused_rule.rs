//! The daemon's fused detector (`propguard_core::detector::Fused`) against
//! the trainer's replay of the agreement rule that `eval detection
//! --detector fused` measures.

use propguard_core::detect::{
    DebounceConfig, FeatureLayout, ResidualConfig, ResidualModel, Stage, WindowDetector,
};
use propguard_core::detector::{AgreementRule, FaultDetector, Fused, Lstm, Residual};
use propguard_core::motors::Motor;
use propguard_core::Airframe;

/// The daemon's `Fused`, fed a simulated flight tick by tick, confirms
/// the same motor at the same tick as the trainer's replay of the rule
/// (`propguard_train::detection::fused`, what `eval detection --detector
/// fused` measures), on flights where agreement, not the residual alone,
/// decides. Model mismatch (inertia +15 %, motor lag 45 ms against the
/// nominal model) slows the residual alone, so agreement matters.
#[test]
fn the_daemon_fused_detector_confirms_where_the_trainers_replay_of_the_rule_does() {
    use propguard_train::detection::campaign::{detector_input, ResidualSetup};
    use propguard_train::detection::flights::{Pilot, Scenario, StageKind};
    use propguard_train::detection::fused;
    use propguard_train::detection::learned::default_scenario;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../onnx/detector_4to3.onnx");
    let file = propguard_train::onnx::DetectorFile::read(&path).unwrap();
    let airframe = Airframe::resolve("paper").unwrap();
    let scenario = Scenario {
        inertia_scale: 1.15,
        true_lag_s: Some(0.045),
        ..default_scenario(airframe.clone(), StageKind::FourToThree, Pilot::Fc)
    };
    let (threshold, ticks) = (400.0, 2);
    let rule = AgreementRule {
        residual_agree: 40.0,
        lstm_agree: 0.5,
        ticks: 2,
    };
    let setup = ResidualSetup {
        nominal: ResidualModel::from_airframe(&airframe, 0.02, 0.01),
        config: ResidualConfig {
            debounce: DebounceConfig { threshold, ticks },
            ..ResidualConfig::default()
        },
        saved: None,
        identify: None,
    };
    let lstm_debounce = DebounceConfig {
        threshold: 9.6,
        ticks: 1,
    };
    let side = fused::LstmSide {
        net: &file.net,
        steps: file.steps,
        debounce: lstm_debounce,
    };
    let trainer_rule = rule;
    let mut by_agreement = 0;
    for spec in scenario.specs(77, 3, 0.0) {
        let fault = spec.fault.unwrap();
        // The trainer: record, replay; its first confirmation (a false alarm or the detection).
        let recorded = fused::fly(&scenario, &setup, &side, &spec).unwrap();
        let (s, alarms) = fused::score_events(
            &recorded,
            Some(fault),
            lstm_debounce,
            Some(&trainer_rule),
            true,
            false,
        );
        let trainer = match alarms.first() {
            Some(a) => Some((Motor::from_number(a.motor).unwrap(), a.t_s)),
            None => s.failure.unwrap().1.map(|(m, l)| (m, fault.0 + l)),
        };
        let alone = fused::score(&recorded, Some(fault), lstm_debounce, None, true, false);
        // The daemon, tick by tick.
        let four = WindowDetector::new(
            propguard_train::lstm::OnlineClassifier::new(file.net.clone(), file.steps),
            FeatureLayout::V1Commands,
            file.steps,
            0.01,
            Stage::FourToThree,
            lstm_debounce,
        )
        .unwrap();
        let residual = Residual::new(&airframe, 0.02, threshold, ticks).unwrap();
        let mut d = Fused::with_rule(residual, Lstm::new(four, None), rule);
        let mut daemon = None;
        scenario
            .fly(&spec, &scenario.pilot, |tick| {
                let v = d.update(&detector_input(tick), tick.t);
                // Each part's own verdict, as the record holds it.
                let parts = d.parts().map(|p| p.expect("fused has two parts"));
                assert_eq!(parts.map(|p| p.0), ["residual", "lstm"]);
                if let (Some(m), None) = (v.fault.motor(), daemon) {
                    daemon = Some((m, tick.t.as_secs_f64()));
                    if parts[0].1.fault.motor().is_none() {
                        // Confirmed by agreement: the LSTM leads that motor too.
                        assert_eq!(parts[1].1.candidate.motor(), Some(m), "{parts:?}");
                    }
                }
                daemon.is_none()
            })
            .unwrap();
        let (tm, tt) = trainer.expect("the trainer's replay confirmed");
        let (dm, dt) = daemon.expect("the daemon confirmed");
        assert_eq!(dm, tm, "seed {}", spec.seed);
        assert!(
            (dt - tt).abs() < 1e-6,
            "seed {}: daemon {dt} s, trainer {tt} s",
            spec.seed
        );
        eprintln!(
            "seed {}: {fault:?}, fused {tm:?} at {tt:.2} s, residual alone {:?}",
            spec.seed,
            alone.failure.unwrap().1
        );
        if alone
            .failure
            .unwrap()
            .1
            .is_none_or(|(_, l)| fault.0 + l > tt + 1e-6)
        {
            by_agreement += 1;
        }
    }
    assert!(by_agreement > 0, "no flight was decided by agreement");
}
