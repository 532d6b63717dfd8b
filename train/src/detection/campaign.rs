//! Identification, calibration and scoring of the residual detector over
//! simulated flights (all flights in parallel with rayon, results in flight
//! order, so a campaign is a pure function of its seeds).
//!
//! Calibration replays the debounce rule offline ([`Debouncer::held_score`]):
//! each flight is flown once with the detector's raw evidence recorded, and
//! for every tick count `k ∈ 1..=MAX_TICKS` the largest score that held `k`
//! ticks in healthy flight is kept. The threshold for `k` is that maximum
//! times a margin (> 1: zero false alarms on the calibration flights with
//! room to spare), raised where needed to the level that a tail fitted to
//! the flights' maxima ([`super::tail`]) puts at one exceedance per 100
//! flight-hours; `k` is then chosen out of sample (see [`choose`]), for the
//! fewest misses and wrong motors, then the smallest median + p95 latency,
//! on the calibration failures.
//! Scoring flies other flights (another seed) with the online detector.

use propguard_core::detect::{
    AlignmentReport, DebounceConfig, Debouncer, Fault, Identified, Identifier, IdentifyConfig,
    ResidualConfig, ResidualModel, Stage,
};
use propguard_core::detector::{DetectorInput, FaultDetector, Residual};
use propguard_core::identification::IdentifySchedule;
use propguard_core::motors::{Motor, MotorHealth};
use rayon::prelude::*;

use super::flights::{FlightSpec, Pilot, Scenario, StageKind, DETECT_WITHIN_S};
use super::tail::Tail;

/// Largest debounce tick count calibrated.
pub const MAX_TICKS: usize = 6;
/// Ticks after a fault that count as its window for accuracy (s).
const ACCURACY_AFTER_S: f64 = 0.5;

/// The stage a flight of `scenario` watches.
pub(crate) fn stage_of(scenario: &Scenario, spec: &FlightSpec) -> Stage {
    match (scenario.stage, spec.first_failed) {
        (StageKind::ThreeToTwo, Some(first_failed)) => Stage::ThreeToTwo { first_failed },
        _ => Stage::FourToThree,
    }
}

/// How every flight's residual detector is built: the daemon's own
/// [`Residual`] (the object its supervisor steps, in-flight identification
/// included), with the settings under calibration or evaluation.
#[derive(Debug, Clone)]
pub struct ResidualSetup {
    /// The airframe's model (the identification's prior and reference).
    pub nominal: ResidualModel,
    /// Debounce, window and alignment.
    pub config: ResidualConfig,
    /// An earlier identification of the vehicle, flown from the start as the
    /// daemon flies a saved one.
    pub saved: Option<Identified>,
    /// The daemon's in-flight identification (`None`: `[identify]` off).
    pub identify: Option<IdentifySchedule>,
}

impl ResidualSetup {
    /// The model a flight starts with.
    pub fn model(&self) -> &ResidualModel {
        self.saved.as_ref().map_or(&self.nominal, |s| &s.model)
    }

    /// The same setup with another debounce, window and alignment.
    pub fn with_config(&self, config: ResidualConfig) -> ResidualSetup {
        ResidualSetup {
            config,
            ..self.clone()
        }
    }

    /// The detector of one flight of `scenario`, watching its stage.
    pub fn build(&self, scenario: &Scenario, spec: &FlightSpec) -> anyhow::Result<Residual> {
        let mut det = match self.identify {
            Some(schedule) => Residual::with_model(self.nominal.clone(), self.config)?
                .with_identification(schedule, self.saved.clone())?,
            None => Residual::with_model(self.model().clone(), self.config)?,
        };
        if let Stage::ThreeToTwo { first_failed } = stage_of(scenario, spec) {
            det.enter_three_to_two(first_failed);
        }
        Ok(det)
    }
}

/// The detectors' input of one simulated tick.
pub fn detector_input(tick: &super::flights::Tick) -> DetectorInput {
    DetectorInput {
        residual: tick.input,
        observation: Some(tick.observation),
    }
}

pub(crate) fn progress(n: usize, what: &str, quiet: bool) -> indicatif::ProgressBar {
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(n as u64)
    };
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} {elapsed_precise} eta {eta}")
    {
        bar.set_style(style);
    }
    bar.set_message(what.to_string());
    bar
}

/// Identify the model from healthy FC flights (pooled); yaw too if `identify_yaw`.
pub fn identify(
    scenario: &Scenario,
    nominal: &ResidualModel,
    specs: &[FlightSpec],
    identify_yaw: bool,
    quiet: bool,
) -> anyhow::Result<Identified> {
    let config = IdentifyConfig {
        identify_yaw,
        ..IdentifyConfig::default()
    };
    let bar = progress(specs.len(), "identification flights", quiet);
    let parts: Vec<anyhow::Result<Identifier>> = specs
        .par_iter()
        .map(|spec| {
            let mut id = Identifier::new(nominal.clone(), config)?;
            id.set_working(MotorHealth::ALL_WORKING);
            scenario.fly(spec, &Pilot::Fc, |tick| {
                id.push(&tick.input, tick.t);
                true
            })?;
            bar.inc(1);
            Ok(id)
        })
        .collect();
    bar.finish_and_clear();
    let mut pooled = Identifier::new(nominal.clone(), config)?;
    for p in parts {
        pooled.merge(&p?)?;
    }
    Ok(pooled.solve()?)
}

/// What calibration keeps of one flight.
#[derive(Debug, Clone)]
pub struct Trace {
    /// Largest held score per tick count over healthy ticks.
    pub healthy_max: [f64; MAX_TICKS],
    /// Healthy airborne time observed (s).
    pub healthy_s: f64,
    /// For a failure flight: what followed the fault.
    pub post: Option<PostFault>,
}

/// The evidence after a fault in a calibration flight.
#[derive(Debug, Clone)]
pub struct PostFault {
    /// The motor lost.
    pub motor: Motor,
    /// When (s).
    pub fault_t_s: f64,
    /// Each evaluation within the detection window.
    pub ticks: Vec<HeldTick>,
}

/// One evaluation after a fault.
#[derive(Debug, Clone, Copy)]
pub struct HeldTick {
    /// Vehicle time (s).
    pub t_s: f64,
    /// Leading motor.
    pub candidate: Option<Motor>,
    /// Held score for 1..=MAX_TICKS ticks.
    pub held: [f64; MAX_TICKS],
}

/// `base` with the debounce off: every evaluation's raw evidence.
fn raw_config(base: &ResidualConfig) -> ResidualConfig {
    ResidualConfig {
        debounce: DebounceConfig {
            threshold: f64::MAX,
            ticks: 1,
        },
        ..*base
    }
}

/// Fly `specs` recording the detector's raw evidence.
pub fn trace(
    scenario: &Scenario,
    setup: &ResidualSetup,
    specs: &[FlightSpec],
    quiet: bool,
) -> anyhow::Result<Vec<Trace>> {
    let bar = progress(specs.len(), "calibration flights", quiet);
    let raw = setup.with_config(raw_config(&setup.config));
    let out = specs
        .par_iter()
        .map(|spec| {
            let mut det = raw.build(scenario, spec)?;
            let mut last: Vec<(Option<Motor>, f64)> = Vec::with_capacity(MAX_TICKS);
            let mut tr = Trace {
                healthy_max: [0.0; MAX_TICKS],
                healthy_s: 0.0,
                post: spec.fault.map(|(t, m)| PostFault {
                    motor: m,
                    fault_t_s: t,
                    ticks: Vec::new(),
                }),
            };
            let fault_t = spec.fault.map(|f| f.0);
            scenario.fly(spec, &scenario.pilot, |tick| {
                let t_s = tick.t.as_secs_f64();
                let healthy = fault_t.is_none_or(|f| t_s < f);
                if healthy && tick.input.airborne {
                    tr.healthy_s += 0.01;
                }
                det.update(&detector_input(tick), tick.t);
                let Some(ev) = det.last_evidence() else {
                    if !tick.input.airborne {
                        last.clear();
                    }
                    return fault_t.is_none_or(|f| t_s < f + DETECT_WITHIN_S);
                };
                if last.len() == MAX_TICKS {
                    last.remove(0);
                }
                last.push((ev.candidate, ev.score));
                let mut held = [0.0; MAX_TICKS];
                for k in 1..=last.len() {
                    held[k - 1] = Debouncer::held_score(&last[last.len() - k..]);
                }
                if healthy {
                    for k in 0..MAX_TICKS {
                        tr.healthy_max[k] = tr.healthy_max[k].max(held[k]);
                    }
                } else if let Some(post) = &mut tr.post {
                    post.ticks.push(HeldTick {
                        t_s,
                        candidate: ev.candidate,
                        held,
                    });
                }
                fault_t.is_none_or(|f| t_s < f + DETECT_WITHIN_S)
            })?;
            bar.inc(1);
            Ok(tr)
        })
        .collect::<anyhow::Result<Vec<Trace>>>();
    bar.finish_and_clear();
    out
}

/// The debounce chosen by calibration, with what it did there.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Choice {
    /// Consecutive ticks.
    pub ticks: u32,
    /// Threshold on the score.
    pub threshold: f64,
    /// Largest healthy held score per tick count (1..=MAX_TICKS).
    pub healthy_max_score: Vec<f64>,
    /// Calibration latency median per tick count (s; NaN: none detected).
    pub calibration_median_s: Vec<f64>,
    /// Calibration misses + wrong motors per tick count.
    pub calibration_errors: Vec<usize>,
    /// Per tick count: healthy flights of each half (even / odd index) whose
    /// score reached the threshold the other half gave — how far the
    /// calibration set's largest healthy score is from the tail.
    pub calibration_held_out_false_alarms: Vec<usize>,
    /// The false-alarm rate the thresholds were raised to by the tail fit
    /// (per flight-hour; `None`: the in-sample maximum only).
    pub tail_rate_per_h: Option<f64>,
    /// Per tick count: the tail's level at that rate (NaN: no fit, or none asked).
    pub tail_level: Vec<f64>,
    /// Per tick count: the fitted tail.
    pub tails: Vec<Option<Tail>>,
    /// Healthy calibration time (h).
    pub calibration_healthy_hours: f64,
    /// Calibration failure flights.
    pub calibration_failures: usize,
}

/// Choose tick count and threshold from calibration traces; `threshold` maps
/// the largest healthy held score of a tick count to its threshold.
///
/// A tick count is judged first out of sample: the traces are split in two
/// halves (even and odd index), each half's threshold is replayed on the
/// other half's healthy flight, and a tick count whose threshold let a
/// held-out healthy flight through is taken only if every tick count did.
/// Then the fewest misses and wrong motors, then the lowest median + p95
/// latency. The in-sample threshold alone cannot tell a thin tail from a
/// heavy one: with one tick, the largest healthy score of a few hours is
/// routinely beaten by the next hours (the gradual-loss campaign chose 3
/// ticks at 20.1 in sample and met a false alarm in 10.4 held-out hours).
///
/// With `tail_rate_per_h`, each threshold is raised to the level a fitted
/// tail ([`Tail`], from the same set's per-flight maxima) puts at that
/// false-alarm rate, where it lies above the in-sample one.
pub fn choose(traces: &[Trace], threshold: impl Fn(f64) -> f64, tail_rate_per_h: Option<f64>) -> Choice {
    let mut halves = [[f64::NEG_INFINITY; MAX_TICKS]; 2];
    for (i, t) in traces.iter().enumerate() {
        for k in 0..MAX_TICKS {
            halves[i % 2][k] = halves[i % 2][k].max(t.healthy_max[k]);
        }
    }
    let healthy_max: [f64; MAX_TICKS] = std::array::from_fn(|k| halves[0][k].max(halves[1][k]));
    // The tail of tick count k fitted on the traces `keep` selects by index.
    let tail = |k: usize, keep: &dyn Fn(usize) -> bool| -> Option<Tail> {
        tail_rate_per_h?;
        let maxima: Vec<(f64, f64)> = traces
            .iter()
            .enumerate()
            .filter(|(i, _)| keep(*i))
            .map(|(_, t)| (t.healthy_max[k], t.healthy_s / 3600.0))
            .collect();
        Tail::fit(&maxima)
    };
    let raised = |thr: f64, tail: Option<Tail>| match (tail, tail_rate_per_h) {
        (Some(t), Some(r)) => thr.max(t.level(r)),
        _ => thr,
    };
    let held_out: Vec<usize> = (0..MAX_TICKS)
        .map(|k| {
            (0..2)
                .map(|h| {
                    let other = raised(threshold(halves[1 - h][k]), tail(k, &|i| i % 2 == 1 - h));
                    traces
                        .iter()
                        .enumerate()
                        .filter(|(i, t)| i % 2 == h && t.healthy_max[k] >= other)
                        .count()
                })
                .sum()
        })
        .collect();
    let tails: Vec<Option<Tail>> = (0..MAX_TICKS).map(|k| tail(k, &|_| true)).collect();
    let thresholds: Vec<f64> = (0..MAX_TICKS)
        .map(|k| raised(threshold(healthy_max[k]), tails[k]))
        .collect();
    let mut medians = Vec::new();
    let mut errors = Vec::new();
    let mut best: Option<(usize, (usize, usize), f64)> = None;
    for k in 0..MAX_TICKS {
        let mut lat = Vec::new();
        let mut err = 0;
        for t in traces {
            let Some(post) = &t.post else { continue };
            match post.ticks.iter().find(|h| h.held[k] >= thresholds[k]) {
                Some(h) if h.candidate == Some(post.motor) => lat.push(h.t_s - post.fault_t_s),
                _ => err += 1,
            }
        }
        let s = Stats::of(lat);
        medians.push(s.median);
        errors.push(err);
        let key = s.median + s.p95;
        let rank = (held_out[k], err);
        let better = match best {
            None => true,
            Some((_, r, v)) => rank < r || (rank == r && key < v),
        };
        if better && key.is_finite() {
            best = Some((k, rank, key));
        }
    }
    let k = best.map_or(2, |b| b.0);
    Choice {
        ticks: k as u32 + 1,
        threshold: thresholds[k],
        healthy_max_score: healthy_max.to_vec(),
        calibration_median_s: medians,
        calibration_errors: errors,
        calibration_held_out_false_alarms: held_out,
        tail_rate_per_h,
        tail_level: tails
            .iter()
            .map(|t| t.zip(tail_rate_per_h).map_or(f64::NAN, |(t, r)| t.level(r)))
            .collect(),
        tails,
        calibration_healthy_hours: traces.iter().map(|t| t.healthy_s).sum::<f64>() / 3600.0,
        calibration_failures: traces.iter().filter(|t| t.post.is_some()).count(),
    }
}

/// Median, p95 and max of a sample (NaN when empty).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Stats {
    /// Median.
    pub median: f64,
    /// 95th percentile (nearest rank).
    pub p95: f64,
    /// Largest.
    pub max: f64,
}

impl Stats {
    /// Of `v`.
    pub fn of(mut v: Vec<f64>) -> Stats {
        if v.is_empty() {
            return Stats {
                median: f64::NAN,
                p95: f64::NAN,
                max: f64::NAN,
            };
        }
        v.sort_by(f64::total_cmp);
        Stats {
            median: crate::eval::nearest_rank(&v, 0.5),
            p95: crate::eval::nearest_rank(&v, 0.95),
            max: v[v.len() - 1],
        }
    }
}

/// The outcome of one scored flight.
#[derive(Debug, Clone)]
pub struct Scored {
    /// Failure flights: the motor lost and the detection (motor named, latency s).
    pub failure: Option<(Motor, Option<(Motor, f64)>)>,
    /// Command of the lost motor at the fault.
    pub command_at_fault: f64,
    /// False alarms (confirmed faults before any fault): when each came, on
    /// which motor, at what score.
    pub alarms: Vec<AlarmAt>,
    /// Healthy airborne time (s).
    pub healthy_s: f64,
    /// Ticks scored for accuracy, and those right.
    pub ticks: (usize, usize),
    /// The alignment report at the end.
    pub alignment: AlignmentReport,
}

impl Scored {
    /// How many false alarms the flight had.
    pub fn false_alarms(&self) -> usize {
        self.alarms.len()
    }
}

/// One false alarm of a flight, for finding it again (`eval detection`'s
/// `false_alarm_flights`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AlarmAt {
    /// Vehicle time (s).
    pub t_s: f64,
    /// Motor named.
    pub motor: u8,
    /// The detector's score at that tick, where it has one.
    pub score: Option<f64>,
}

/// Fly `specs` with the online detector.
pub fn score(
    scenario: &Scenario,
    setup: &ResidualSetup,
    specs: &[FlightSpec],
    quiet: bool,
) -> anyhow::Result<Vec<Scored>> {
    let bar = progress(specs.len(), "evaluation flights", quiet);
    let out = specs
        .par_iter()
        .map(|spec| {
            let mut det = setup.build(scenario, spec)?;
            let fault_t = spec.fault.map(|f| f.0);
            let mut s = Scored {
                failure: spec.fault.map(|(_, m)| (m, None)),
                command_at_fault: f64::NAN,
                alarms: Vec::new(),
                healthy_s: 0.0,
                ticks: (0, 0),
                alignment: AlignmentReport::default(),
            };
            scenario.fly(spec, &scenario.pilot, |tick| {
                let t_s = tick.t.as_secs_f64();
                let faulty = fault_t.is_some_and(|f| t_s >= f);
                if let Some((f, m)) = spec.fault {
                    if s.command_at_fault.is_nan() && t_s + 0.01 > f {
                        s.command_at_fault = tick.command[m.index()];
                    }
                }
                if !faulty && tick.input.airborne {
                    s.healthy_s += 0.01;
                }
                let v = det.update(&detector_input(tick), tick.t);
                let in_window = fault_t.is_none_or(|f| t_s < f + ACCURACY_AFTER_S);
                if tick.input.airborne && in_window {
                    let truth = match spec.fault {
                        Some((_, m)) if faulty => v.stage.fault(m),
                        _ => Fault::Healthy,
                    };
                    s.ticks.0 += 1;
                    s.ticks.1 += usize::from(v.fault == truth);
                }
                if let Some(m) = v.fault.motor() {
                    if let (true, Some(f)) = (faulty, fault_t) {
                        if let Some((_, found @ None)) = &mut s.failure {
                            let at = v.confirmed_at.map_or(t_s, |c| c.as_secs_f64());
                            *found = Some((m, at - f));
                        }
                        // Latched: fly on only to the end of the accuracy window.
                        return t_s < f + ACCURACY_AFTER_S;
                    }
                    s.alarms.push(AlarmAt {
                        t_s,
                        motor: m.number(),
                        score: Some(v.score),
                    });
                    det.reset_verdict();
                }
                fault_t.is_none_or(|f| t_s < f + DETECT_WITHIN_S)
            })?;
            s.alignment = *det.alignment();
            bar.inc(1);
            Ok(s)
        })
        .collect::<anyhow::Result<Vec<Scored>>>();
    bar.finish_and_clear();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A healthy trace whose held scores fall by `drop` a tick, and a failure
    /// trace detected `lag` ticks after the fault at `score` (held alike).
    fn healthy(max1: f64, drop: f64) -> Trace {
        Trace {
            healthy_max: std::array::from_fn(|k| max1 - drop * k as f64),
            healthy_s: 60.0,
            post: None,
        }
    }

    fn failure(score: f64) -> Trace {
        Trace {
            healthy_max: [0.0; MAX_TICKS],
            healthy_s: 10.0,
            post: Some(PostFault {
                motor: Motor::M1,
                fault_t_s: 10.0,
                ticks: (1..=10)
                    .map(|i| HeldTick {
                        t_s: 10.0 + 0.01 * i as f64,
                        candidate: Some(Motor::M1),
                        held: std::array::from_fn(|k| if i > k { score } else { 0.0 }),
                    })
                    .collect(),
            }),
        }
    }

    /// `healthy` followed by four failure flights detected at a score of 100.
    fn with_failures(mut healthy: Vec<Trace>) -> Vec<Trace> {
        healthy.extend((0..4).map(|_| failure(100.0)));
        healthy
    }

    #[test]
    fn a_tick_count_whose_threshold_fails_out_of_sample_loses_to_a_slower_one() {
        // One tick: a heavy tail, one healthy flight far above the rest; held
        // two ticks the scores fall fast and the halves agree.
        let traces = with_failures(vec![
            healthy(10.0, 6.0),
            healthy(30.0, 27.0),
            healthy(11.0, 7.0),
            healthy(9.0, 5.0),
        ]);
        let c = choose(&traces, |m| m * 1.25, None);
        assert!(
            c.calibration_held_out_false_alarms[0] > 0,
            "{:?}",
            c.calibration_held_out_false_alarms
        );
        assert_eq!(
            c.calibration_held_out_false_alarms[1], 0,
            "{:?}",
            c.calibration_held_out_false_alarms
        );
        assert_eq!(c.ticks, 2, "{c:?}");
        assert_eq!(c.calibration_errors[0], 0);
        // With a thin tail one tick wins: it is faster.
        let thin = with_failures(vec![
            healthy(10.0, 1.0),
            healthy(10.5, 1.0),
            healthy(9.5, 1.0),
            healthy(10.2, 1.0),
        ]);
        let c = choose(&thin, |m| m * 1.25, None);
        assert_eq!(c.calibration_held_out_false_alarms[0], 0);
        assert_eq!(c.ticks, 1, "{c:?}");
        assert!((c.threshold - 10.5 * 1.25).abs() < 1e-12);
    }

    #[test]
    fn a_fitted_tail_raises_the_threshold_to_a_rate_the_calibration_hours_cannot_show() {
        // 200 one-minute healthy flights (3.3 h) whose maxima spread like an
        // exponential tail: 1 + 0.5·ln(flight index + 1), so the largest is 3.65.
        let traces = with_failures(
            (0..200)
                .map(|i| healthy(1.0 + 0.5 * ((i * 37 % 200) as f64 + 1.0).ln(), 0.5))
                .collect(),
        );
        let plain = choose(&traces, |m| m + 0.1, None);
        let pk = plain.ticks as usize - 1;
        assert!((plain.threshold - (plain.healthy_max_score[pk] + 0.1)).abs() < 1e-9);
        assert!((plain.healthy_max_score[0] - (1.0 + 0.5 * 200f64.ln())).abs() < 1e-9);
        assert!(plain.tail_level.iter().all(|l| l.is_nan()));
        let tailed = choose(&traces, |m| m + 0.1, Some(0.01));
        let k = tailed.ticks as usize - 1;
        let t = tailed.tails[k].expect("a fit");
        // One per 100 h is 30× rarer than once in these 3.3 h: above the largest seen.
        assert!(
            tailed.tail_level[k] > tailed.healthy_max_score[k] + 0.1,
            "{tailed:?}"
        );
        assert!((tailed.threshold - t.level(0.01)).abs() < 1e-9);
        assert_eq!(tailed.tail_rate_per_h, Some(0.01));
        // The failures, at 100, are still found.
        assert_eq!(tailed.calibration_errors[k], 0);
    }
}
