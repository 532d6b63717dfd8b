//! `eval detection --detector fused`: the residual and LSTM detectors over the
//! same flights, and their fusion (issue 8).
//!
//! Fusion rule (the supervisor's, [`FusedRule`]): a motor is confirmed lost
//! at the first tick at which
//! 1. the residual detector confirms it alone (its own debounce, calibrated
//!    for zero false alarms), or
//! 2. (not in the rule: the LSTM detector confirming alone — it false-alarmed
//!    56 s into a 10 h healthy soak through MAVLink with gusts and
//!    manoeuvres, tests/soak.rs; `score` can still replay it), or
//! 3. both *agree*: the residual's leading motor and the LSTM's leading motor
//!    are the same, the residual's score is at least `residual_agree` and the
//!    LSTM's log-odds at least `lstm_agree` — thresholds below each
//!    detector's own, so agreement confirms sooner than either alone.
//!
//! A disagreement (the two lead different motors) confirms nothing by rule 3
//! and waits for one detector's own, stricter confirmation. The agreement
//! thresholds are chosen on calibration flights (other seeds) for zero false
//! alarms: for each `residual_agree` on a grid of fractions of the residual
//! threshold, `lstm_agree` = the largest healthy LSTM log-odds at a tick of
//! agreement with the residual above `residual_agree`, plus the margin; the
//! pair with no calibration miss or wrong motor and the lowest median + p95
//! latency wins.
//!
//! Every flight is flown twice (the simulation is deterministic per seed and
//! the detectors are passive): once recorded for the LSTM's windows, once
//! with the residual detector online and the rule replayed tick by tick.

use propguard_core::detect::{
    Debouncer, Detector, FeatureLayout, ResidualConfig, ResidualDetector, ResidualModel, VehicleTime,
    WindowEvidence,
};
use propguard_core::motors::Motor;
use rayon::prelude::*;
use serde::Serialize;

use super::campaign::{self, Scored, Stats};
use super::dataset;
use super::flights::{FlightSpec, Scenario, DETECT_WITHIN_S};
use super::learned;
use crate::lstm::LstmClassifier;

/// One flown flight: its ticks and its fault (time s, motor).
pub type FlownFlight = (Vec<FusedTick>, Option<(f64, Motor)>);

/// The agreement thresholds of rule 3.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FusedRule {
    /// Residual score at or above which the residual counts as agreeing.
    pub residual_agree: f64,
    /// LSTM log-odds at or above which the LSTM counts as agreeing.
    pub lstm_agree: f64,
}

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

/// Fly `spec` twice and return its ticks (the residual online with `config`).
pub fn fly(
    scenario: &Scenario,
    model: &ResidualModel,
    config: ResidualConfig,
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
    let mut det = ResidualDetector::new(model.clone(), config, campaign::stage_of(scenario, spec))?;
    let mut out = Vec::with_capacity(lstm_ev.len());
    let mut k = 0;
    scenario.fly(spec, &scenario.pilot, |tick| {
        let v = det.update(&tick.input, tick.t);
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
    rule: Option<&FusedRule>,
    use_residual: bool,
    use_lstm: bool,
) -> Scored {
    let mut s = Scored {
        failure: fault.map(|(_, m)| (m, None)),
        command_at_fault: f64::NAN,
        false_alarms: 0,
        healthy_s: 0.0,
        ticks: (0, 0),
        alignment: Default::default(),
    };
    let mut lstm_deb = Debouncer::new(lstm_debounce);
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
        let agreed = match (rule, tick.residual, tick.lstm) {
            (Some(rule), Some((rm, rs)), Some(l))
                if rm == l.candidate && rs >= rule.residual_agree && l.score >= rule.lstm_agree =>
            {
                Some(rm)
            }
            _ => None,
        };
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
        s.false_alarms += 1;
        lstm_deb.reset();
        muted = true;
        if residual.is_some() {
            residual_alarm_counted = true;
        }
    }
    s
}

/// The grid of `residual_agree` as fractions of the residual's own threshold.
const AGREE_FRACTIONS: [f64; 6] = [0.1, 0.2, 0.3, 0.5, 0.7, 1.0];

/// What calibration chose, with its evidence.
#[derive(Debug, Clone, Serialize)]
pub struct FusedChoice {
    /// The rule.
    pub rule: FusedRule,
    /// Per grid point: (residual_agree, lstm_agree, errors, median s).
    pub grid: Vec<(f64, f64, usize, f64)>,
}

/// Choose the agreement thresholds on calibration flights.
pub fn choose(
    flights: &[FlownFlight],
    residual_threshold: f64,
    lstm_debounce: propguard_core::detect::DebounceConfig,
    margin: f64,
) -> FusedChoice {
    let mut grid = Vec::new();
    let mut best: Option<(usize, f64, FusedRule)> = None;
    for f in AGREE_FRACTIONS {
        let residual_agree = f * residual_threshold;
        let mut healthy_max = f64::NEG_INFINITY;
        for (ticks, fault) in flights {
            for t in ticks {
                if fault.is_some_and(|(ft, _)| t.t_s >= ft) {
                    break;
                }
                if let (Some((rm, rs)), Some(l)) = (t.residual, t.lstm) {
                    if rm == l.candidate && rs >= residual_agree {
                        healthy_max = healthy_max.max(l.score);
                    }
                }
            }
        }
        let rule = FusedRule {
            residual_agree,
            lstm_agree: (healthy_max + margin).max(0.5),
        };
        let scored: Vec<Scored> = flights
            .iter()
            .map(|(ticks, fault)| score(ticks, *fault, lstm_debounce, Some(&rule), true, false))
            .collect();
        let mut lat = Vec::new();
        let mut errors = 0;
        for s in &scored {
            match s.failure {
                Some((m, Some((n, l)))) if m == n => lat.push(l),
                Some(_) => errors += 1,
                None => {}
            }
        }
        errors += scored.iter().map(|s| s.false_alarms).sum::<usize>();
        let st = Stats::of(lat);
        grid.push((rule.residual_agree, rule.lstm_agree, errors, st.median));
        let key = st.median + st.p95;
        if key.is_finite()
            && best
                .as_ref()
                .is_none_or(|b| errors < b.0 || (errors == b.0 && key < b.1))
        {
            best = Some((errors, key, rule));
        }
    }
    FusedChoice {
        rule: best.map_or(
            FusedRule {
                residual_agree: f64::INFINITY,
                lstm_agree: f64::INFINITY,
            },
            |b| b.2,
        ),
        grid,
    }
}

/// Fly every spec (in parallel) and return its ticks and fault.
pub fn fly_all(
    scenario: &Scenario,
    model: &ResidualModel,
    config: ResidualConfig,
    lstm: &LstmSide<'_>,
    specs: &[FlightSpec],
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<Vec<FlownFlight>> {
    specs
        .par_iter()
        .map(|spec| {
            let ticks = fly(scenario, model, config, lstm, spec)?;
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
    const RULE: FusedRule = FusedRule {
        residual_agree: 5.0,
        lstm_agree: 2.0,
    };

    #[test]
    fn agreement_confirms_before_either_alone_and_disagreement_waits() {
        let fault = Some((0.1, Motor::M2));
        let mut ticks: Vec<FusedTick> = (0..10).map(|k| tick(k, None, Some((Motor::M1, -3.0)))).collect();
        ticks.push(tick(10, Some((Motor::M2, 6.0)), Some((Motor::M3, 3.0)))); // disagree
        ticks.push(tick(11, Some((Motor::M2, 6.0)), Some((Motor::M2, 2.5)))); // agree
        let s = score(&ticks, fault, STRICT, Some(&RULE), true, true);
        let (m, l) = s.failure.unwrap().1.unwrap();
        assert_eq!(m, Motor::M2);
        assert!((l - 0.01).abs() < 1e-9, "{l}");
        // Without rule 3 nothing confirms within these ticks.
        let alone = score(&ticks, fault, STRICT, None, true, true);
        assert_eq!(alone.failure.unwrap().1, None);
    }

    #[test]
    fn a_healthy_agreement_is_a_false_alarm_and_calibration_raises_the_lstm_threshold_above_it() {
        let healthy: Vec<FusedTick> = (0..50)
            .map(|k| tick(k, Some((Motor::M4, 6.0)), Some((Motor::M4, 2.5))))
            .collect();
        // 50 ticks of agreement: one episode, one false alarm.
        assert_eq!(
            score(&healthy, None, STRICT, Some(&RULE), true, true).false_alarms,
            1
        );
        let mut failure: Vec<FusedTick> = (0..20).map(|k| tick(k, None, None)).collect();
        failure.extend((20..30).map(|k| tick(k, Some((Motor::M1, 50.0)), Some((Motor::M1, 8.0)))));
        let flights = vec![(healthy, None), (failure, Some((0.2, Motor::M1)))];
        let c = choose(&flights, 40.0, STRICT, 1.0);
        assert!(
            c.rule.lstm_agree >= 3.5 || c.rule.residual_agree > 6.0,
            "{:?}",
            c.rule
        );
        let again: usize = flights
            .iter()
            .map(|(t, f)| score(t, *f, STRICT, Some(&c.rule), true, true).false_alarms)
            .sum();
        assert_eq!(again, 0);
    }
}
