//! Scoring a detector on recorded flights: the per-tick evidence of a
//! flight's windows (batched), the online debounce replayed over it, and
//! the hard negatives a trained model mines. The replay is the online
//! [`propguard_core::detect::WindowDetector`]'s rule, so an offline score
//! is what the daemon would have done.

use anyhow::Context;
use propguard_core::detect::window::evidence;
use propguard_core::detect::{DebounceConfig, Debouncer, Stage, VehicleTime, WindowEvidence};
use propguard_core::motors::Motor;
use rayon::prelude::*;

use crate::detection::campaign::{self, Scored};
use crate::detection::dataset::{self, Dataset, WindowRef};
use crate::detection::flights::{StageKind, DETECT_WITHIN_S};
use crate::lstm::LstmClassifier;

/// Ticks after a fault scored for window accuracy.
const ACCURACY_AFTER_TICKS: usize = 50;

fn stage_of(ds: &Dataset, f: usize) -> anyhow::Result<Stage> {
    Ok(match ds.stage()? {
        StageKind::FourToThree => Stage::FourToThree,
        StageKind::ThreeToTwo => Stage::ThreeToTwo {
            first_failed: ds.header.flights[f]
                .first_failed
                .and_then(Motor::from_number)
                .context("3to2 flight without a first failed motor")?,
        },
    })
}

/// Hard negatives: the `n` healthy windows of `flights` that `net` scores
/// most like a fault (highest log-odds of the leading fault class), found
/// on every `stride`-th airborne healthy tick, at most one per window
/// length of a flight so that one long excursion does not fill the list.
/// Returned best first with their scores. The random healthy windows of
/// [`dataset::sample_windows`] rarely land on the rare stretches of healthy
/// flight that look like a loss, and those are what false-alarms.
pub fn mine_hard_negatives(
    net: &LstmClassifier,
    ds: &Dataset,
    flights: &[usize],
    steps: usize,
    n: usize,
    stride: usize,
    quiet: bool,
) -> anyhow::Result<Vec<(WindowRef, f64)>> {
    let bar = campaign::progress(flights.len(), "mining flights", quiet);
    let per_flight: Vec<Vec<(WindowRef, f64)>> = flights
        .par_iter()
        .map(|&f| {
            let meta = &ds.header.flights[f];
            let healthy_end = meta.fault_tick.unwrap_or(meta.ticks);
            let ends: Vec<usize> = (steps.saturating_sub(1)..healthy_end)
                .step_by(stride.max(1))
                .filter(|&e| meta.is_airborne(e))
                .collect();
            let mut scored: Vec<(usize, f64)> = evidence_at(net, ds, f, steps, &ends)?
                .into_iter()
                .map(|(e, ev)| (e, ev.score))
                .collect();
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            let mut kept: Vec<(WindowRef, f64)> = Vec::new();
            for (e, score) in scored {
                if kept.len() == n {
                    break;
                }
                if kept.iter().all(|(w, _)| (w.end as usize).abs_diff(e) >= steps) {
                    kept.push((
                        WindowRef {
                            flight: f as u32,
                            end: e as u32,
                            label: ds.label(f, e),
                        },
                        score,
                    ));
                }
            }
            bar.inc(1);
            Ok(kept)
        })
        .collect::<anyhow::Result<_>>()?;
    bar.finish_and_clear();
    let mut all: Vec<(WindowRef, f64)> = per_flight.into_iter().flatten().collect();
    all.sort_by(|a, b| b.1.total_cmp(&a.1));
    all.truncate(n);
    Ok(all)
}

/// Per-tick evidence of flight `f` (`None` where the detector does not evaluate:
/// window not full, or on the ground).
pub fn flight_evidence(
    net: &LstmClassifier,
    ds: &Dataset,
    f: usize,
    steps: usize,
) -> anyhow::Result<Vec<Option<WindowEvidence>>> {
    let meta = &ds.header.flights[f];
    let ends: Vec<usize> = (0..meta.ticks)
        .filter(|&e| e + 1 >= steps && meta.is_airborne(e))
        .collect();
    let mut out = vec![None; meta.ticks];
    for (e, ev) in evidence_at(net, ds, f, steps, &ends)? {
        out[e] = Some(ev);
    }
    Ok(out)
}

/// The evidence of the windows of flight `f` ending at `ends` (batched),
/// for the ends where the model gives one.
fn evidence_at(
    net: &LstmClassifier,
    ds: &Dataset,
    f: usize,
    steps: usize,
    ends: &[usize],
) -> anyhow::Result<Vec<(usize, WindowEvidence)>> {
    let stage = stage_of(ds, f)?;
    let mut out = Vec::with_capacity(ends.len());
    let mut x = Vec::new();
    for chunk in ends.chunks(512) {
        dataset::flight_windows(ds, f, chunk, steps, net.shape.inputs, &mut x);
        let logits = net.logits_batch(&x, chunk.len(), steps);
        for (&e, row) in chunk.iter().zip(logits.chunks_exact(net.shape.classes)) {
            out.extend(evidence(stage, row).map(|ev| (e, ev)));
        }
    }
    Ok(out)
}

pub(super) fn tick_s(k: usize) -> f64 {
    k as f64 * 0.01
}

/// Score flight `f` from its evidence with `debounce` — the online rule replayed.
pub fn score(
    ds: &Dataset,
    f: usize,
    ev: &[Option<WindowEvidence>],
    debounce: DebounceConfig,
) -> anyhow::Result<Scored> {
    let meta = &ds.header.flights[f];
    let stage = stage_of(ds, f)?;
    let motor = meta.motor.and_then(Motor::from_number);
    let mut s = Scored {
        failure: motor.map(|m| (m, None)),
        command_at_fault: meta.command_at_fault.unwrap_or(f64::NAN),
        alarms: Vec::new(),
        healthy_s: 0.0,
        ticks: (0, 0),
        alignment: Default::default(),
    };
    let mut deb = Debouncer::new(debounce);
    // After a false alarm the detector is reset and stays mute until its
    // score drops below the threshold: one alarm per episode.
    let mut muted = false;
    for (k, e) in ev.iter().enumerate() {
        let t_s = tick_s(k);
        let faulty = meta.fault_tick.is_some_and(|ft| k >= ft);
        if !faulty && meta.is_airborne(k) {
            s.healthy_s += 0.01;
        }
        if muted {
            muted = e.is_some_and(|e| e.score >= debounce.threshold);
            deb.reset();
            if muted {
                continue;
            }
        }
        let confirmed = match e {
            Some(e) => deb.push(Some(e.candidate), e.score, VehicleTime::from_secs_f64(t_s)),
            None => {
                deb.clear_run();
                deb.confirmed()
            }
        };
        let in_window = meta.fault_tick.is_none_or(|ft| k < ft + ACCURACY_AFTER_TICKS);
        if meta.is_airborne(k) && in_window {
            let truth = match motor {
                Some(m) if faulty => Some(m),
                _ => None,
            };
            s.ticks.0 += 1;
            s.ticks.1 += usize::from(confirmed.map(|c| c.0) == truth);
        }
        if let Some((m, at)) = confirmed {
            if let (true, Some(ft)) = (faulty, meta.fault_t_s) {
                if let Some((_, found @ None)) = &mut s.failure {
                    *found = Some((m, at.as_secs_f64() - ft));
                }
                if k >= meta.fault_tick.unwrap_or(0) + ACCURACY_AFTER_TICKS {
                    break;
                }
                continue;
            }
            s.alarms.push(campaign::AlarmAt {
                t_s,
                motor: m.number(),
                score: e.map(|e| e.score),
            });
            deb.reset();
            muted = true;
        }
        if meta.fault_t_s.is_some_and(|ft| t_s >= ft + DETECT_WITHIN_S) {
            break;
        }
    }
    let _ = stage;
    Ok(s)
}

/// Evidence and scores of every flight of `ds` under `net` with `debounce`, in parallel over flights.
pub fn score_all(
    net: &LstmClassifier,
    ds: &Dataset,
    steps: usize,
    debounce: DebounceConfig,
) -> anyhow::Result<Vec<Scored>> {
    (0..ds.header.flights.len())
        .into_par_iter()
        .map(|f| {
            let ev = flight_evidence(net, ds, f, steps)?;
            score(ds, f, &ev, debounce)
        })
        .collect()
}
