//! Residual detector on the test plant (no SITL): detection, attribution,
//! quiet healthy flight, partial loss, alignment, stage 3→2, robustness.

use super::*;
use crate::airframe::Airframe;
use crate::detect::testplant::{Loss, Plant};

fn nominal() -> ResidualModel {
    ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01)
}

fn detector(stage: Stage) -> ResidualDetector {
    ResidualDetector::new(nominal(), ResidualConfig::default(), stage).unwrap()
}

/// Run `plant` with `det` for `seconds`; returns the first confirmed fault and its time.
fn run(plant: &mut Plant, det: &mut ResidualDetector, seconds: f64) -> Option<(Fault, f64)> {
    let ticks = (seconds * 100.0).round() as usize;
    for _ in 0..ticks {
        let (input, now) = plant.tick();
        let v = det.update(&input, now);
        if v.fault.is_fault() {
            return Some((v.fault, v.confirmed_at.unwrap().as_secs_f64()));
        }
    }
    None
}

/// Median and largest of `v`.
fn median_max(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[v.len() - 1])
}

#[test]
fn total_loss_of_each_motor_is_named_within_tens_of_milliseconds() {
    let mut latencies = vec![];
    for (i, motor) in Motor::ALL.into_iter().enumerate() {
        for seed in 0..6u64 {
            let mut plant = Plant::new(Airframe::paper(), 100 * i as u64 + seed);
            let t_fail = 1.0 + 0.0017 * seed as f64;
            plant.losses.push(Loss {
                t_s: t_fail,
                motor,
                scale: 0.0,
            });
            let mut det = detector(Stage::FourToThree);
            assert_eq!(run(&mut plant, &mut det, 0.99), None, "alarm before the loss");
            let (fault, t) = run(&mut plant, &mut det, 0.5).expect("detected");
            assert_eq!(fault, Fault::MotorLost(motor));
            latencies.push(t - t_fail);
        }
    }
    // The plant's excitation drives motors between 40 % and 160 % of hover:
    // a motor lost while at low thrust shows less and takes longer, and
    // longer still under the explained-share check (the slowest of these
    // 24: 58 ms without it, 98 ms with the shipped 0.8; medians 31.5 ms).
    let (median, max) = median_max(latencies);
    assert!(median <= 0.04 && max <= 0.1, "median {median} max {max}");
}

#[test]
fn healthy_excited_flight_raises_no_alarm_and_scores_stay_small() {
    let mut plant = Plant::new(Airframe::paper(), 7);
    let mut det = detector(Stage::FourToThree);
    let mut max_score = 0.0f64;
    for _ in 0..6000 {
        let (input, now) = plant.tick();
        let v = det.update(&input, now);
        assert!(!v.fault.is_fault(), "false alarm at {now}: {v:?}");
        max_score = max_score.max(v.score);
    }
    assert!(max_score < 40.0, "max healthy score {max_score}");
    let r = det.alignment();
    assert!(r.intervals_evaluated > 5900);
    assert!((r.interval_mean_s - 0.01).abs() < 1e-9 && r.interval_jitter_s < 1e-9);
}

#[test]
fn partial_loss_of_half_the_thrust_is_detected_and_its_fraction_estimated() {
    let mut plant = Plant::new(Airframe::paper(), 11);
    plant.losses.push(Loss {
        t_s: 1.0,
        motor: Motor::M3,
        scale: 0.5,
    });
    let mut det = detector(Stage::FourToThree);
    let mut fraction = 0.0;
    for _ in 0..200 {
        let (input, now) = plant.tick();
        let v = det.update(&input, now);
        if v.fault.is_fault() {
            assert_eq!(v.fault, Fault::MotorLost(Motor::M3));
            fraction = det.last_evidence().unwrap().loss_fraction;
            assert!(
                now.as_secs_f64() - 1.0 < 0.1,
                "latency {}",
                now.as_secs_f64() - 1.0
            );
            break;
        }
    }
    assert!((0.3..0.8).contains(&fraction), "fraction {fraction}");
}

#[test]
fn three_to_two_stage_names_only_the_opposite_motor() {
    let mut plant = Plant::new(Airframe::paper(), 5);
    plant.scale[0] = 0.0; // M1 lost before the start.
    plant.excitation_n_m = 0.01;
    plant.losses.push(Loss {
        t_s: 1.0,
        motor: Motor::M2,
        scale: 0.0,
    });
    let mut det = detector(Stage::ThreeToTwo {
        first_failed: Motor::M1,
    });
    // The plant's mixer keeps commanding M1; the model must ignore it.
    let found = run(&mut plant, &mut det, 1.5);
    let (fault, t) = found.expect("opposite loss detected");
    assert_eq!(fault, Fault::OppositeLost(Motor::M2));
    assert!(t >= 1.0 && t - 1.0 < 0.1, "at {t}");

    // An adjacent motor's loss is never confirmed as the opposite.
    let mut plant = Plant::new(Airframe::paper(), 6);
    plant.scale[0] = 0.0;
    plant.excitation_n_m = 0.01;
    plant.losses.push(Loss {
        t_s: 1.0,
        motor: Motor::M3,
        scale: 0.0,
    });
    let mut det = detector(Stage::ThreeToTwo {
        first_failed: Motor::M1,
    });
    assert_eq!(run(&mut plant, &mut det, 1.5), None);
}

#[test]
fn a_one_tick_misalignment_is_costly_and_the_right_delay_repairs_it() {
    // Commands stamped one tick (10 ms) late. With the delay the
    // identification finds (−10 ms) the stream is aligned again; assuming 0
    // makes the healthy residual large (false alarms) or the detection slow.
    let trial = |delay_s: f64, seed: u64| -> (bool, Option<f64>) {
        let mut plant = Plant::new(Airframe::paper(), seed);
        plant.command_stamp_offset_us = 10_000;
        plant.losses.push(Loss {
            t_s: 1.0,
            motor: Motor::M4,
            scale: 0.0,
        });
        let mut model = nominal();
        model.command_delay_s = delay_s;
        let mut det = ResidualDetector::new(model, ResidualConfig::default(), Stage::FourToThree).unwrap();
        let early = run(&mut plant, &mut det, 0.99).is_some();
        let found = run(&mut plant, &mut det, 0.6).map(|(f, t)| {
            assert_eq!(f, Fault::MotorLost(Motor::M4));
            t - 1.0
        });
        (early, found)
    };
    let mut repaired = vec![];
    let mut misaligned_cost = 0.0;
    for seed in 0..6 {
        let (early, found) = trial(-0.010, seed);
        assert!(!early, "false alarm with the right delay");
        repaired.push(found.expect("detected with the right delay"));
        let (early, found) = trial(0.0, seed);
        misaligned_cost += if early {
            1.0
        } else {
            found.unwrap_or(0.6) - repaired[repaired.len() - 1]
        };
    }
    let (median, max) = median_max(repaired);
    // The slowest: 60 ms without the explained-share check, 100 ms with it.
    assert!(median <= 0.04 && max <= 0.1, "repaired median {median} max {max}");
    assert!(
        misaligned_cost > 0.05,
        "misalignment cost only {misaligned_cost} s over 6 runs"
    );
}

#[test]
fn jitter_drops_and_late_commands_are_tolerated() {
    let mut plant = Plant::new(Airframe::paper(), 21);
    plant.losses.push(Loss {
        t_s: 2.0,
        motor: Motor::M2,
        scale: 0.0,
    });
    let mut det = detector(Stage::FourToThree);
    let mut rng = crate::detect::testplant::Rng::new(99);
    let mut late: Option<CommandSample> = None;
    let mut confirmed = None;
    for _ in 0..300 {
        let (mut input, now) = plant.tick();
        // 5 % of gyro samples dropped; 20 % of commands arrive one tick late.
        if rng.uniform() < 0.05 {
            input.gyro = None;
        }
        let cmd = input.command.take();
        if let Some(l) = late.take() {
            det.update(
                &ResidualInput {
                    command: Some(l),
                    gyro: None,
                    ..input
                },
                now,
            );
        }
        if rng.uniform() < 0.2 {
            late = cmd;
        } else {
            input.command = cmd;
        }
        let v = det.update(&input, now);
        if v.fault.is_fault() && confirmed.is_none() {
            confirmed = Some((v.fault, now.as_secs_f64()));
        }
    }
    let (fault, t) = confirmed.expect("detected");
    assert_eq!(fault, Fault::MotorLost(Motor::M2));
    assert!((2.0..2.1).contains(&t), "at {t}");
    let r = det.alignment();
    assert!(r.intervals_skipped_gap == 0, "{r:?}");
    assert!(r.interval_max_s > 0.015, "drops make 20 ms intervals: {r:?}");
}

#[test]
fn on_the_ground_nothing_is_evaluated_and_bad_samples_are_dropped() {
    let mut plant = Plant::new(Airframe::paper(), 3);
    plant.losses.push(Loss {
        t_s: 0.5,
        motor: Motor::M1,
        scale: 0.0,
    });
    let mut det = detector(Stage::FourToThree);
    for _ in 0..100 {
        let (mut input, now) = plant.tick();
        input.airborne = false;
        let v = det.update(&input, now);
        assert!(!v.evaluated && !v.fault.is_fault());
    }
    let (mut input, now) = plant.tick();
    input.gyro.as_mut().unwrap().rate_body_rad_s[0] = f64::NAN;
    input.command.as_mut().unwrap().command[2] = f64::INFINITY;
    det.update(&input, now);
    assert_eq!(det.alignment().samples_dropped, 2);
    // Back in the air, the loss (already there) is found after the warm-up.
    let found = run(&mut plant, &mut det, 0.5).expect("found in the air");
    assert_eq!(found.0, Fault::MotorLost(Motor::M1));
    det.reset();
    assert_eq!(
        det.update(&ResidualInput::default(), plant.now()).fault,
        Fault::Healthy
    );
}

#[test]
fn bad_settings_are_refused() {
    let bad = ResidualConfig {
        window_ticks: 0,
        ..ResidualConfig::default()
    };
    assert!(ResidualDetector::new(nominal(), bad, Stage::FourToThree).is_err());
    let mut m = nominal();
    m.motor_time_constant_s = -1.0;
    let err = ResidualDetector::new(m, ResidualConfig::default(), Stage::FourToThree).unwrap_err();
    assert!(err.to_string().contains("motor_time_constant_s"), "{err}");
}

#[test]
fn posterior_is_a_probability() {
    let p = ResidualDetector::posterior(&[0.0, 200.0, 0.0, 3.0], Some(Motor::M2));
    assert!(p > 0.999 && p <= 1.0);
    let p = ResidualDetector::posterior(&[0.0; 4], None);
    assert!((p - 0.2).abs() < 1e-12);
}

/// Lost command samples (a lossy link: 20 % lost, some in bursts of three)
/// leave the motors' thrust unknown for a few time constants. Holes of one
/// or two samples are bridged on the line between their neighbours; the
/// intervals longer holes reach are not judged. Judged anyway (the check and
/// the bridge switched off: the old command held), the same healthy flight
/// scores far higher — the false alarm a 20 %-loss link caused through
/// MAVLink (tests/link_faults.rs). Bridged, it scores no higher than guarded
/// alone and judges more of the flight.
#[test]
fn intervals_after_a_lost_command_are_bridged_or_not_judged() {
    let fly = |max_command_gap_s: f64, max_bridged_hole_s: f64| {
        let mut plant = Plant::new(Airframe::paper(), 7);
        let mut config = ResidualConfig {
            // The scores of the alignment alone, not the explained-share check on top.
            min_explained_share: 0.0,
            ..ResidualConfig::default()
        };
        config.align.max_command_gap_s = max_command_gap_s;
        config.align.max_bridged_hole_s = max_bridged_hole_s;
        let mut det = ResidualDetector::new(nominal(), config, Stage::FourToThree).unwrap();
        let mut rng = crate::detect::testplant::Rng::new(5);
        let (mut burst, mut max_score, mut alarms) = (0, 0.0f64, 0);
        for _ in 0..6000 {
            let (mut input, now) = plant.tick();
            if burst > 0 {
                burst -= 1;
                input.command = None;
            } else if rng.uniform() < 0.2 {
                input.command = None;
                if rng.uniform() < 0.1 {
                    burst = 3;
                }
            }
            let v = det.update(&input, now);
            alarms += usize::from(v.fault.is_fault());
            max_score = max_score.max(v.score);
        }
        (max_score, alarms, *det.alignment())
    };
    let gap = ResidualConfig::default().align.max_command_gap_s;
    let (guarded, alarms, report) = fly(gap, 0.0);
    assert_eq!(alarms, 0, "false alarm with the guard: {report:?}");
    assert!(guarded < 40.0, "max score {guarded}");
    assert!(report.intervals_skipped_command_gap > 1000, "{report:?}");
    assert!(report.intervals_evaluated > 2000, "{report:?}");
    let bridge = ResidualConfig::default().align.max_bridged_hole_s;
    let (bridged, bridged_alarms, bridged_report) = fly(gap, bridge);
    assert_eq!(bridged_alarms, 0, "false alarm bridged: {bridged_report:?}");
    assert!(bridged_report.samples_bridged > 500, "{bridged_report:?}");
    let judged = |r: &AlignmentReport| r.intervals_evaluated - r.intervals_skipped_command_gap;
    assert!(
        judged(&bridged_report) > judged(&report) + 1000,
        "bridging should judge more: {bridged_report:?} vs {report:?}"
    );
    let (unguarded, unguarded_alarms, _) = fly(1.0, 0.0);
    eprintln!(
        "20 % commands lost: max score {guarded:.1} guarded ({alarms} alarm ticks, {} intervals not judged), \
         {bridged:.1} bridged ({} not judged, {} samples bridged), {unguarded:.1} unguarded ({unguarded_alarms} alarm ticks)",
        report.intervals_skipped_command_gap,
        bridged_report.intervals_skipped_command_gap,
        bridged_report.samples_bridged,
    );
    assert!(
        bridged < 1.5 * guarded,
        "bridging should not cost: max score {bridged} vs {guarded}"
    );
    assert!(
        unguarded > 2.0 * guarded,
        "judging intervals after lost commands should cost: max score {unguarded} vs {guarded}"
    );
}

/// Lost gyro samples: a single one makes a 20 ms interval; a burst makes a
/// gap, skipped. After the gap the motor state must be brought to the next
/// interval's start — it once stayed at the gap's start, the thrust was the
/// mean over gap and interval together, and 20 % gyro loss made healthy
/// scores of 130 here (1200 in the FC campaigns) where the threshold is 40.
#[test]
fn lost_gyro_samples_raise_no_healthy_score() {
    let fly = |p: f64| {
        let mut plant = Plant::new(Airframe::paper(), 7);
        let mut det =
            ResidualDetector::new(nominal(), ResidualConfig::default(), Stage::FourToThree).unwrap();
        let mut rng = crate::detect::testplant::Rng::new(5);
        let mut max_score = 0.0f64;
        for _ in 0..6000 {
            let (mut input, now) = plant.tick();
            if rng.uniform() < p {
                input.gyro = None;
            }
            det.update(&input, now);
            max_score = max_score.max(det.last_evidence().map_or(0.0, |e| e.score));
        }
        (max_score, *det.alignment())
    };
    let (clean, _) = fly(0.0);
    let (lossy, report) = fly(0.2);
    eprintln!("max healthy score: {clean:.1} clean, {lossy:.1} with 20 % gyro loss; {report:?}");
    assert!(report.intervals_skipped_gap > 10, "no gap was made: {report:?}");
    assert!(report.interval_max_s > 0.025, "no long interval: {report:?}");
    assert!(lossy < 1.5 * clean.max(10.0), "{lossy} vs {clean}");
}

/// A torque from outside the motors about one body axis (a tether, a
/// knock, a blade strike on the frame) leaves a residual on that axis alone.
/// Every motor's signature has all three axes, so some motor's hypothesis
/// scores against it, but none explains it: with the explained-share check
/// no motor is named; without it the same flight names one.
#[test]
fn a_residual_no_motor_explains_names_no_motor() {
    let plant_with = |roll_n_m: f64| {
        let mut plant = Plant::new(Airframe::paper(), 11);
        plant.disturbance_n_m = [roll_n_m, 0.0, 0.0];
        plant.disturbance_from_s = 5.0;
        plant
    };
    let fly = |roll_n_m: f64, min_explained_share: f64| {
        let mut plant = plant_with(roll_n_m);
        let config = ResidualConfig {
            min_explained_share,
            ..ResidualConfig::default()
        };
        let mut det = ResidualDetector::new(nominal(), config, Stage::FourToThree).unwrap();
        run(&mut plant, &mut det, 10.0)
    };
    let unchecked = fly(0.1, 0.0);
    assert!(unchecked.is_some(), "the torque no longer tests the check");
    let checked = fly(0.1, ResidualConfig::default().min_explained_share);
    assert_eq!(checked, None, "unchecked: {unchecked:?}");
    // A real loss under the same torque is still named.
    let mut plant = plant_with(0.1);
    plant.losses.push(Loss {
        t_s: 8.0,
        motor: Motor::M2,
        scale: 0.0,
    });
    let named = run(&mut plant, &mut detector(Stage::FourToThree), 8.5);
    assert!(
        named.is_some_and(|(f, t)| f == Fault::MotorLost(Motor::M2) && t >= 8.0),
        "{named:?}"
    );
}
