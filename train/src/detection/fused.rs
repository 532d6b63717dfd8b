//! `eval detection --detector fused`: the residual and LSTM detectors over the
//! same flights, and their fusion (issue 8).
//!
//! Fusion rule (the daemon's `Fused`; one implementation,
//! `propguard_core::detect::agreement`): a motor is confirmed lost at the first tick at which
//! 1. the residual detector confirms it alone (its own debounce, calibrated
//!    for zero false alarms), or
//! 2. (not in the rule: the LSTM detector confirming alone — it false-alarmed
//!    56 s into a 10 h healthy soak through MAVLink with gusts and
//!    manoeuvres, tests/soak.rs; `score` can still replay it), or
//! 3. both *agree* for `ticks` consecutive ticks: at each, the residual's
//!    leading motor and the LSTM's leading motor are the same, the residual's
//!    score is at least `residual_agree` and the LSTM's log-odds at least
//!    `lstm_agree` — thresholds below each detector's own, so agreement
//!    confirms sooner than either alone.
//!
//! A disagreement (the two lead different motors) confirms nothing by rule 3
//! and waits for the residual's own, stricter confirmation.
//!
//! Calibration ([`choose`], on calibration flights of other seeds): for each
//! `residual_agree` on a grid of fractions of the residual threshold and each
//! run length `ticks` in 1..=4, `lstm_agree` = the largest LSTM log-odds that
//! a healthy run of `ticks` agreeing ticks held throughout (the smallest
//! threshold that lets none through), plus the margin. That maximum comes from
//! few coincidences (at half the residual threshold about 20 healthy agreeing
//! ticks in 0.7 h), so it is checked out of sample before it is trusted: the
//! calibration flights are split in two, each half's `lstm_agree` is replayed
//! on the other half, and only grid points with no false alarm, miss or wrong
//! motor there are admissible. Among those that beat the residual alone by at
//! least one control period ([`MIN_GAIN_S`]) in median + p95 on the
//! calibration flights, the full calibration set's thresholds with the lowest
//! median + p95 win, ties to the stricter point; with none, agreement never
//! confirms (the fusion is the residual alone: a risk for no gain is not
//! taken). The gain floor is there because every chosen rule so far sat on
//! [`LSTM_AGREE_FLOOR`] — no healthy agreeing run was seen in calibration, so
//! its real false-alarm rate was unmeasured — and bought 0.1–7.6 ms of
//! median plus p95 (4→3 nominal, mismatched, partial, gradual, misaligned;
//! 3→2 seeds 2001 and 2002), a few flights confirming one tick earlier; on
//! 3→2 seed 2002 it then cost one false alarm in 2.99 evaluation hours. One-tick
//! agreement, the earlier rule, let one healthy coincidence through per
//! evaluation flight-hour (seed 2001, nominal and mismatched): a single tick
//! at which both detectors spiked on the same motor.
//!
//! Every flight is flown twice (the simulation is deterministic per seed and
//! the detectors are passive): once recorded for the LSTM's windows, once
//! with the residual detector online and the rule replayed tick by tick.

use propguard_core::detect::{Debouncer, FeatureLayout, VehicleTime, WindowEvidence};
use propguard_core::detector::FaultDetector;
use propguard_core::motors::Motor;
use rayon::prelude::*;
use serde::Serialize;

pub use propguard_core::detect::agreement::{Agreement, AgreementRule};

use super::campaign::{self, ResidualSetup, Scored, Stats};
use super::dataset;
use super::flights::{FlightSpec, Scenario, DETECT_WITHIN_S};
use super::learned;
use crate::lstm::LstmClassifier;

/// One flown flight: its ticks and its fault (time s, motor).
pub type FlownFlight = (Vec<FusedTick>, Option<(f64, Motor)>);

/// Everything known at one tick of one flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedTick {
    /// Vehicle time (s).
    pub t_s: f64,
    /// The residual's raw leading motor and score (this tick's evaluation).
    pub residual: Option<(Motor, f64)>,
    /// The residual's own debounced confirmation so far.
    pub residual_confirmed: Option<Motor>,
    /// The LSTM's evidence.
    pub lstm: Option<WindowEvidence>,
    /// Airborne (detector on).
    pub airborne: bool,
}

/// The LSTM side: network, window and its own debounce.
#[derive(Debug, Clone)]
pub struct LstmSide<'a> {
    /// Network.
    pub net: &'a LstmClassifier,
    /// Window (ticks).
    pub steps: usize,
    /// Its debounce.
    pub debounce: propguard_core::detect::DebounceConfig,
}

/// Fly `spec` twice and return its ticks (the daemon's residual detector
/// online, built by `residual`).
pub fn fly(
    scenario: &Scenario,
    residual: &ResidualSetup,
    lstm: &LstmSide<'_>,
    spec: &FlightSpec,
) -> anyhow::Result<Vec<FusedTick>> {
    let ds = dataset::record(
        scenario,
        std::slice::from_ref(spec),
        FeatureLayout::V1Commands,
        "",
        &indicatif::ProgressBar::hidden(),
    )?;
    let lstm_ev = learned::flight_evidence(lstm.net, &ds, 0, lstm.steps)?;
    let mut det = residual.build(scenario, spec)?;
    let mut out = Vec::with_capacity(lstm_ev.len());
    let mut k = 0;
    scenario.fly(spec, &scenario.pilot, |tick| {
        let v = det.update(&campaign::detector_input(tick), tick.t);
        let residual = if v.evaluated {
            det.last_evidence()
                .and_then(|e| e.candidate.map(|m| (m, e.score)))
        } else {
            None
        };
        out.push(FusedTick {
            t_s: tick.t.as_secs_f64(),
            residual,
            residual_confirmed: v.fault.motor(),
            lstm: lstm_ev.get(k).copied().flatten(),
            airborne: tick.input.airborne,
        });
        k += 1;
        true
    })?;
    Ok(out)
}

/// Replay the fused rule over one flight's ticks; `fault` = (time s, motor).
/// After a false alarm everything restarts from the next tick (the residual's
/// own confirmation included, which was latched in the recording: it is
/// ignored until it clears — it never does — so a residual false alarm counts once).
/// `use_residual` / `use_lstm` switch rules 1 and 2 off to score a detector alone
/// (rule 3 off: `rule` = `None`).
pub fn score(
    ticks: &[FusedTick],
    fault: Option<(f64, Motor)>,
    lstm_debounce: propguard_core::detect::DebounceConfig,
    rule: Option<&AgreementRule>,
    use_residual: bool,
    use_lstm: bool,
) -> Scored {
    score_events(ticks, fault, lstm_debounce, rule, use_residual, use_lstm).0
}

/// One false alarm: when, which motor, which rule fired and both detectors' evidence then.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FalseAlarm {
    /// Vehicle time (s).
    pub t_s: f64,
    /// Motor named.
    pub motor: u8,
    /// "agreement", "residual" or "lstm".
    pub by: &'static str,
    /// The residual's leading motor and score at that tick.
    pub residual: Option<(u8, f64)>,
    /// The LSTM's leading motor and log-odds at that tick.
    pub lstm: Option<(u8, f64)>,
    /// Consecutive agreement ticks then.
    pub agreement_ticks: u32,
}

/// [`score`], with every false alarm described.
pub fn score_events(
    ticks: &[FusedTick],
    fault: Option<(f64, Motor)>,
    lstm_debounce: propguard_core::detect::DebounceConfig,
    rule: Option<&AgreementRule>,
    use_residual: bool,
    use_lstm: bool,
) -> (Scored, Vec<FalseAlarm>) {
    let mut events = Vec::new();
    let mut s = Scored {
        failure: fault.map(|(_, m)| (m, None)),
        command_at_fault: f64::NAN,
        alarms: Vec::new(),
        healthy_s: 0.0,
        ticks: (0, 0),
        alignment: Default::default(),
    };
    let mut lstm_deb = Debouncer::new(lstm_debounce);
    let mut agreement = rule.map(|r| Agreement::new(*r));
    let mut residual_alarm_counted = false;
    // After a false alarm: mute until no rule fires (one alarm per episode).
    let mut muted = false;
    for tick in ticks {
        let faulty = fault.is_some_and(|(ft, _)| tick.t_s >= ft);
        if !faulty && tick.airborne {
            s.healthy_s += 0.01;
        }
        let lstm_confirmed = match tick.lstm {
            Some(e) => lstm_deb.push(Some(e.candidate), e.score, VehicleTime::from_secs_f64(tick.t_s)),
            None => {
                lstm_deb.clear_run();
                lstm_deb.confirmed()
            }
        }
        .map(|c| c.0)
        .filter(|_| use_lstm);
        let agreed = agreement
            .as_mut()
            .and_then(|a| a.push(tick.residual, tick.lstm.map(|l| (l.candidate, l.score))));
        let residual = tick
            .residual_confirmed
            .filter(|_| use_residual && !residual_alarm_counted);
        if muted {
            muted = agreed.is_some()
                || tick
                    .lstm
                    .is_some_and(|e| use_lstm && e.score >= lstm_debounce.threshold);
            lstm_deb.reset();
            if muted {
                continue;
            }
        }
        let confirmed = agreed.or(residual).or(lstm_confirmed);
        let Some(m) = confirmed else {
            if fault.is_some_and(|(ft, _)| tick.t_s >= ft + DETECT_WITHIN_S) {
                break;
            }
            continue;
        };
        if let (true, Some((ft, _))) = (faulty, fault) {
            if let Some((_, found @ None)) = &mut s.failure {
                *found = Some((m, tick.t_s - ft));
            }
            break;
        }
        s.alarms.push(super::campaign::AlarmAt {
            t_s: tick.t_s,
            motor: m.number(),
            score: None,
        });
        events.push(FalseAlarm {
            t_s: tick.t_s,
            motor: m.number(),
            by: if agreed.is_some() {
                "agreement"
            } else if residual.is_some() {
                "residual"
            } else {
                "lstm"
            },
            residual: tick.residual.map(|(m, s)| (m.number(), s)),
            lstm: tick.lstm.map(|l| (l.candidate.number(), l.score)),
            agreement_ticks: agreement.as_ref().map_or(0, Agreement::held),
        });
        lstm_deb.reset();
        muted = true;
        if residual.is_some() {
            residual_alarm_counted = true;
        }
    }
    (s, events)
}

/// The grid of `residual_agree` as fractions of the residual's own threshold.
const AGREE_FRACTIONS: [f64; 6] = [0.1, 0.2, 0.3, 0.5, 0.7, 1.0];

/// The grid of agreement run lengths (ticks).
const AGREE_TICKS: [u32; 4] = [1, 2, 3, 4];

/// The lowest `lstm_agree` there is: agreement needs the LSTM to lean to the motor.
pub const LSTM_AGREE_FLOOR: f64 = 0.5;

/// The least gain in calibration median + p95 latency (s) for which agreement's
/// risk is taken: one control period at 100 Hz. Per flight, agreement confirms
/// a whole number of ticks earlier; less than one period in aggregate means
/// only a few flights gained (see the module docs).
pub const MIN_GAIN_S: f64 = 0.01;

/// One point of the calibration grid.
#[derive(Debug, Clone, Serialize)]
pub struct GridPoint {
    /// The rule from the whole calibration set.
    pub rule: AgreementRule,
    /// Errors (false alarms, misses, wrong motors) on the calibration set.
    pub errors: usize,
    /// Errors on each half when its thresholds came from the other half.
    pub held_out_errors: usize,
    /// Calibration latency median and p95 (s).
    pub median_s: f64,
    /// p95 (s).
    pub p95_s: f64,
}

/// What calibration chose, with its evidence.
#[derive(Debug, Clone, Serialize)]
pub struct FusedChoice {
    /// The rule.
    pub rule: AgreementRule,
    /// Every grid point.
    pub grid: Vec<GridPoint>,
    /// The residual alone on the calibration flights: latency median and p95 (s),
    /// what a grid point must beat by [`MIN_GAIN_S`].
    pub residual_alone_median_s: f64,
    /// p95 (s).
    pub residual_alone_p95_s: f64,
}

/// The largest LSTM log-odds held throughout a run of `ticks` consecutive
/// ticks at which both lead one motor and the residual scores at least
/// `residual_agree`, over the healthy part of `flights` (−∞ if there is no
/// such run): `lstm_agree` above it lets no healthy run through.
pub fn healthy_run_max<'a>(
    flights: impl IntoIterator<Item = &'a FlownFlight>,
    residual_agree: f64,
    ticks: u32,
) -> f64 {
    let k = ticks.max(1) as usize;
    let mut worst = f64::NEG_INFINITY;
    let mut run: std::collections::VecDeque<f64> = std::collections::VecDeque::with_capacity(k);
    for (flight, fault) in flights {
        let mut motor = None;
        run.clear();
        for t in flight {
            if fault.is_some_and(|(ft, _)| t.t_s >= ft) {
                break;
            }
            match (t.residual, t.lstm) {
                (Some((rm, rs)), Some(l)) if rm == l.candidate && rs >= residual_agree => {
                    if motor != Some(rm) {
                        run.clear();
                        motor = Some(rm);
                    }
                    if run.len() == k {
                        run.pop_front();
                    }
                    run.push_back(l.score);
                    if run.len() == k {
                        worst = worst.max(run.iter().copied().fold(f64::INFINITY, f64::min));
                    }
                }
                _ => {
                    run.clear();
                    motor = None;
                }
            }
        }
    }
    worst
}

/// The rule for (`residual_agree`, `ticks`) from `flights`.
fn rule_from<'a>(
    flights: impl IntoIterator<Item = &'a FlownFlight>,
    residual_agree: f64,
    ticks: u32,
    margin: f64,
) -> AgreementRule {
    AgreementRule {
        residual_agree,
        lstm_agree: (healthy_run_max(flights, residual_agree, ticks) + margin).max(LSTM_AGREE_FLOOR),
        ticks,
    }
}

/// Errors (false alarms, misses, wrong motors) and the correct detections' latencies of `rule`.
fn replay<'a>(
    flights: impl IntoIterator<Item = &'a FlownFlight>,
    lstm_debounce: propguard_core::detect::DebounceConfig,
    rule: &AgreementRule,
) -> (usize, Vec<f64>) {
    let mut errors = 0;
    let mut lat = Vec::new();
    for (ticks, fault) in flights {
        let s = score(ticks, *fault, lstm_debounce, Some(rule), true, false);
        errors += s.false_alarms();
        match s.failure {
            Some((m, Some((n, l)))) if m == n => lat.push(l),
            Some(_) => errors += 1,
            None => {}
        }
    }
    (errors, lat)
}

/// Choose the agreement rule on calibration flights (see the module docs).
pub fn choose(
    flights: &[FlownFlight],
    residual_threshold: f64,
    lstm_debounce: propguard_core::detect::DebounceConfig,
    margin: f64,
) -> FusedChoice {
    let half = |h: usize| {
        flights
            .iter()
            .enumerate()
            .filter(move |(i, _)| i % 2 == h)
            .map(|(_, f)| f)
    };
    // The residual alone: agreement is worth its risk only where it is faster.
    let alone = Stats::of(replay(flights, lstm_debounce, &AgreementRule::NEVER).1);
    let alone_key = alone.median + alone.p95;
    let mut grid = Vec::new();
    let mut best: Option<(f64, AgreementRule)> = None;
    for ticks in AGREE_TICKS {
        for f in AGREE_FRACTIONS {
            let residual_agree = f * residual_threshold;
            let held_out_errors: usize = (0..2)
                .map(|h| {
                    let rule = rule_from(half(1 - h), residual_agree, ticks, margin);
                    replay(half(h), lstm_debounce, &rule).0
                })
                .sum();
            let rule = rule_from(flights, residual_agree, ticks, margin);
            let (errors, lat) = replay(flights, lstm_debounce, &rule);
            let st = Stats::of(lat);
            grid.push(GridPoint {
                rule,
                errors,
                held_out_errors,
                median_s: st.median,
                p95_s: st.p95,
            });
            let key = st.median + st.p95;
            // Ties go to the later, stricter grid point (longer run, higher residual threshold).
            let faster = key.is_finite() && (alone_key.is_nan() || key <= alone_key - MIN_GAIN_S + 1e-9);
            if errors == 0 && held_out_errors == 0 && faster && best.is_none_or(|b| key <= b.0) {
                best = Some((key, rule));
            }
        }
    }
    FusedChoice {
        rule: best.map_or(AgreementRule::NEVER, |b| b.1),
        grid,
        residual_alone_median_s: alone.median,
        residual_alone_p95_s: alone.p95,
    }
}

/// Fly every spec (in parallel) and return its ticks and fault.
pub fn fly_all(
    scenario: &Scenario,
    residual: &ResidualSetup,
    lstm: &LstmSide<'_>,
    specs: &[FlightSpec],
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<Vec<FlownFlight>> {
    specs
        .par_iter()
        .map(|spec| {
            let ticks = fly(scenario, residual, lstm, spec)?;
            bar.inc(1);
            Ok((ticks, spec.fault))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use propguard_core::detect::DebounceConfig;

    fn tick(k: usize, residual: Option<(Motor, f64)>, lstm: Option<(Motor, f64)>) -> FusedTick {
        FusedTick {
            t_s: k as f64 * 0.01,
            residual,
            residual_confirmed: None,
            lstm: lstm.map(|(m, s)| WindowEvidence {
                candidate: m,
                score: s,
                probability: 0.5,
            }),
            airborne: true,
        }
    }

    const STRICT: DebounceConfig = DebounceConfig {
        threshold: 10.0,
        ticks: 3,
    };
    const RULE: AgreementRule = AgreementRule {
        residual_agree: 5.0,
        lstm_agree: 2.0,
        ticks: 1,
    };

    #[test]
    fn agreement_confirms_before_either_alone_and_disagreement_waits() {
        let fault = Some((0.1, Motor::M2));
        let mut ticks: Vec<FusedTick> = (0..10).map(|k| tick(k, None, Some((Motor::M1, -3.0)))).collect();
        ticks.push(tick(10, Some((Motor::M2, 6.0)), Some((Motor::M3, 3.0)))); // disagree
        ticks.push(tick(11, Some((Motor::M2, 6.0)), Some((Motor::M2, 2.5)))); // agree
        ticks.push(tick(12, Some((Motor::M2, 7.0)), Some((Motor::M2, 3.0)))); // agree again
        let s = score(&ticks, fault, STRICT, Some(&RULE), true, true);
        let (m, l) = s.failure.unwrap().1.unwrap();
        assert_eq!(m, Motor::M2);
        assert!((l - 0.01).abs() < 1e-9, "{l}");
        // Two ticks of agreement: one tick later; three: not within these ticks.
        let two = AgreementRule { ticks: 2, ..RULE };
        let (_, l2) = score(&ticks, fault, STRICT, Some(&two), true, true)
            .failure
            .unwrap()
            .1
            .unwrap();
        assert!((l2 - 0.02).abs() < 1e-9, "{l2}");
        let three = AgreementRule { ticks: 3, ..RULE };
        assert_eq!(
            score(&ticks, fault, STRICT, Some(&three), true, true)
                .failure
                .unwrap()
                .1,
            None
        );
        // Without rule 3 nothing confirms within these ticks.
        let alone = score(&ticks, fault, STRICT, None, true, true);
        assert_eq!(alone.failure.unwrap().1, None);
    }

    #[test]
    fn a_healthy_agreement_is_a_false_alarm_and_calibration_raises_the_lstm_threshold_above_it() {
        let healthy: Vec<FusedTick> = (0..50)
            .map(|k| tick(k, Some((Motor::M4, 6.0)), Some((Motor::M4, 2.5))))
            .collect();
        // 50 ticks of agreement: one episode, one false alarm, described.
        let (s, events) = score_events(&healthy, None, STRICT, Some(&RULE), true, true);
        assert_eq!(s.false_alarms(), 1);
        assert_eq!(events.len(), 1);
        assert_eq!(
            s.alarms,
            vec![crate::detection::campaign::AlarmAt {
                t_s: events[0].t_s,
                motor: 4,
                score: None
            }]
        );
        assert_eq!(
            (events[0].by, events[0].motor, events[0].agreement_ticks),
            ("agreement", 4, 1)
        );
        let mut failure: Vec<FusedTick> = (0..20).map(|k| tick(k, None, None)).collect();
        failure.extend((20..30).map(|k| tick(k, Some((Motor::M1, 50.0)), Some((Motor::M1, 8.0)))));
        // The same healthy flight in both halves of the calibration set.
        let flights = vec![
            (healthy.clone(), None),
            (healthy, None),
            (failure.clone(), Some((0.2, Motor::M1))),
            (failure, Some((0.2, Motor::M1))),
        ];
        let c = choose(&flights, 40.0, STRICT, 1.0);
        assert!(
            c.rule.lstm_agree >= 3.5 || c.rule.residual_agree > 6.0,
            "{:?}",
            c.rule
        );
        let again: usize = flights
            .iter()
            .map(|(t, f)| score(t, *f, STRICT, Some(&c.rule), true, true).false_alarms())
            .sum();
        assert_eq!(again, 0);
    }

    #[test]
    fn the_healthy_run_maximum_is_the_largest_lstm_score_a_whole_run_held() {
        // Agreement on M2 with LSTM scores 1, 5, 3, then M3 at 9 (a new run), then a gap.
        let ticks = vec![
            tick(0, Some((Motor::M2, 20.0)), Some((Motor::M2, 1.0))),
            tick(1, Some((Motor::M2, 20.0)), Some((Motor::M2, 5.0))),
            tick(2, Some((Motor::M2, 20.0)), Some((Motor::M2, 3.0))),
            tick(3, Some((Motor::M3, 20.0)), Some((Motor::M3, 9.0))),
            tick(4, None, Some((Motor::M3, 9.0))),
            tick(5, Some((Motor::M3, 2.0)), Some((Motor::M3, 9.0))), // residual below 10
        ];
        let flights = vec![(ticks, None)];
        assert_eq!(healthy_run_max(&flights, 10.0, 1), 9.0);
        assert_eq!(healthy_run_max(&flights, 10.0, 2), 3.0);
        assert_eq!(healthy_run_max(&flights, 10.0, 3), 1.0);
        assert_eq!(healthy_run_max(&flights, 10.0, 4), f64::NEG_INFINITY);
        assert_eq!(healthy_run_max(&flights, 1.0, 1), 9.0);
        // The healthy part of a failure flight only.
        let fail = vec![(flights[0].0.clone(), Some((0.015, Motor::M2)))];
        assert_eq!(healthy_run_max(&fail, 10.0, 1), 5.0);
    }

    /// The false alarms of the one-tick rule (seed 2001, nominal and
    /// mismatched): both detectors spiked on the same motor for one tick.
    /// Calibration with such a spike in one half only finds the one-tick rule
    /// wrong out of sample and chooses a longer run, which the spike cannot
    /// fool, while a failure is still confirmed by agreement.
    #[test]
    fn calibration_rejects_a_one_tick_rule_that_fails_out_of_sample_and_picks_a_run() {
        let healthy = |spike: f64| -> Vec<FusedTick> {
            let mut t: Vec<FusedTick> = (0..100).map(|k| tick(k, None, Some((Motor::M1, -6.0)))).collect();
            t[50] = tick(50, Some((Motor::M2, 35.0)), Some((Motor::M2, spike)));
            t[51] = tick(51, Some((Motor::M3, 15.0)), Some((Motor::M2, spike)));
            t
        };
        // The residual's own threshold (40) is never reached: only agreement detects.
        let failure = || -> Vec<FusedTick> {
            let mut t: Vec<FusedTick> = (0..20).map(|k| tick(k, None, Some((Motor::M1, -6.0)))).collect();
            t.extend((20..40).map(|k| tick(k, Some((Motor::M4, 30.0)), Some((Motor::M4, 6.0)))));
            t
        };
        let fault = Some((0.2, Motor::M4));
        let flights = vec![
            (healthy(4.0), None),
            (healthy(-1.0), None),
            (failure(), fault),
            (failure(), fault),
        ];
        let c = choose(&flights, 40.0, STRICT, 1.0);
        let one_tick_at_half = c
            .grid
            .iter()
            .find(|g| g.rule.ticks == 1 && g.rule.residual_agree == 20.0)
            .unwrap();
        assert_eq!(
            one_tick_at_half.errors, 0,
            "in sample the one-tick rule looks clean"
        );
        assert!(one_tick_at_half.held_out_errors > 0, "{one_tick_at_half:?}");
        assert!(c.rule.ticks >= 2, "{:?}", c.rule);
        // A new healthy flight with a bigger spike: no false alarm; the failure is found.
        let fresh = healthy(12.0);
        assert_eq!(
            score(&fresh, None, STRICT, Some(&c.rule), true, false).false_alarms(),
            0
        );
        let (m, l) = score(&failure(), fault, STRICT, Some(&c.rule), true, false)
            .failure
            .unwrap()
            .1
            .unwrap();
        assert_eq!(m, Motor::M4);
        assert!(l < 0.05, "{l}");
        // With no failure to find, agreement never confirms.
        let never = choose(&flights[..2], 40.0, STRICT, 1.0);
        assert_eq!(never.rule, AgreementRule::NEVER);
        // Nor where the residual alone confirms as soon as agreement could.
        let mut quick = failure();
        quick[20..]
            .iter_mut()
            .for_each(|t| t.residual_confirmed = Some(Motor::M4));
        let flights = vec![
            (healthy(-1.0), None),
            (healthy(-1.0), None),
            (quick.clone(), fault),
            (quick, fault),
        ];
        assert_eq!(choose(&flights, 40.0, STRICT, 1.0).rule, AgreementRule::NEVER);
    }

    /// The 3→2 false alarm of seed 2002 came from a rule that gained 7.6 ms of
    /// calibration median + p95: agreement is not worth an unmeasured tail for
    /// less than a control period.
    #[test]
    fn agreement_that_gains_less_than_a_control_period_is_not_taken() {
        let quiet =
            || -> Vec<FusedTick> { (0..60).map(|k| tick(k, None, Some((Motor::M1, -6.0)))).collect() };
        // `agree_from`: first tick both lean to M4; `confirm_at`: the residual's own confirmation.
        let failure = |agree_from: usize, confirm_at: usize| -> Vec<FusedTick> {
            let mut t = quiet();
            for (k, x) in t.iter_mut().enumerate().skip(20) {
                let lstm = if k >= agree_from { 6.0 } else { -6.0 };
                *x = tick(k, Some((Motor::M4, 30.0)), Some((Motor::M4, lstm)));
                x.residual_confirmed = (k >= confirm_at).then_some(Motor::M4);
            }
            t
        };
        // Agreement is a tick earlier on the residual's slowest flight, and on the others if `everywhere`.
        let flights = |everywhere: bool| -> Vec<FlownFlight> {
            let mut v = vec![(quiet(), None), (quiet(), None)];
            v.push((failure(21, 22), Some((0.2, Motor::M4))));
            for _ in 0..3 {
                v.push((
                    failure(if everywhere { 20 } else { 99 }, 21),
                    Some((0.195, Motor::M4)),
                ));
            }
            v
        };
        // Alone: latencies 15, 15, 15, 20 ms; agreement on the slowest: 10, 15, 15, 15.
        let c = choose(&flights(false), 40.0, STRICT, 1.0);
        assert!((c.residual_alone_median_s + c.residual_alone_p95_s - 0.035).abs() < 1e-9);
        let gained = c
            .grid
            .iter()
            .find(|g| g.rule.ticks == 1 && g.errors == 0 && g.held_out_errors == 0)
            .unwrap();
        assert!(
            (gained.median_s + gained.p95_s - 0.030).abs() < 1e-9,
            "{gained:?}"
        );
        assert_eq!(c.rule, AgreementRule::NEVER);
        // A tick earlier everywhere: 5, 5, 5, 10 ms, 20 ms off median + p95 — taken.
        let c = choose(&flights(true), 40.0, STRICT, 1.0);
        assert_ne!(c.rule, AgreementRule::NEVER);
    }
}
