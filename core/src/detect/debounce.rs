//! Debounce: a fault is confirmed when the same motor leads with a score at
//! or above the threshold for `ticks` consecutive evaluations.
//!
//! The rule is deliberately simple so that a calibration can replay it
//! offline over recorded `(candidate, score)` streams and pick the threshold
//! and tick count for zero false alarms: "confirmed at evaluation `t`" is
//! exactly "the last `ticks` evaluations all had this candidate and a score
//! ≥ threshold" ([`Debouncer::held_score`] gives that minimum score).
//! Once confirmed the result is latched until [`Debouncer::reset`].

use serde::{Deserialize, Serialize};

use super::verdict::VehicleTime;
use crate::motors::Motor;

/// Threshold and tick count of a debounce.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DebounceConfig {
    /// Score at or above which an evaluation counts.
    pub threshold: f64,
    /// Consecutive counting evaluations (same motor) that confirm a fault; ≥ 1.
    pub ticks: u32,
}

/// The debounce state machine of one detector stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Debouncer {
    config: DebounceConfig,
    candidate: Option<Motor>,
    held: u32,
    exceeded_since: Option<VehicleTime>,
    confirmed: Option<(Motor, VehicleTime)>,
}

impl Debouncer {
    /// A debouncer with `config` (`ticks` 0 is taken as 1).
    pub fn new(config: DebounceConfig) -> Debouncer {
        let config = DebounceConfig {
            ticks: config.ticks.max(1),
            ..config
        };
        Debouncer {
            config,
            candidate: None,
            held: 0,
            exceeded_since: None,
            confirmed: None,
        }
    }

    /// The configuration in use.
    pub fn config(&self) -> DebounceConfig {
        self.config
    }

    /// One evaluation: `candidate` leads with `score` at vehicle time `t`.
    /// Returns the confirmed motor and time once confirmed (latched).
    pub fn push(
        &mut self,
        candidate: Option<Motor>,
        score: f64,
        t: VehicleTime,
    ) -> Option<(Motor, VehicleTime)> {
        if self.confirmed.is_some() {
            return self.confirmed;
        }
        match candidate {
            Some(m) if score >= self.config.threshold => {
                if self.candidate == Some(m) && self.held > 0 {
                    self.held += 1;
                } else {
                    self.candidate = Some(m);
                    self.held = 1;
                    self.exceeded_since = Some(t);
                }
                if self.held >= self.config.ticks {
                    self.confirmed = Some((m, t));
                }
            }
            _ => self.clear_run(),
        }
        self.confirmed
    }

    /// End the current run (a gap in the data, the vehicle on the ground).
    pub fn clear_run(&mut self) {
        self.candidate = None;
        self.held = 0;
        self.exceeded_since = None;
    }

    /// Forget the run and any confirmed fault.
    pub fn reset(&mut self) {
        self.clear_run();
        self.confirmed = None;
    }

    /// Consecutive counting evaluations of the current candidate.
    pub fn held_ticks(&self) -> u32 {
        self.held
    }

    /// Start of the current run above the threshold.
    pub fn exceeded_since(&self) -> Option<VehicleTime> {
        self.exceeded_since
    }

    /// The confirmed motor and time, if any.
    pub fn confirmed(&self) -> Option<(Motor, VehicleTime)> {
        self.confirmed
    }

    /// The offline form of the rule: for the last `ticks` evaluations
    /// `(candidate, score)` (oldest first), the score that a threshold must not
    /// exceed for them to confirm: the minimum score if every one names the
    /// same motor, else −∞ (below every threshold, also a negative one, such
    /// as a learned detector's log-odds). `push` confirms at an evaluation iff
    /// this is ≥ the threshold.
    pub fn held_score(last: &[(Option<Motor>, f64)]) -> f64 {
        let Some((Some(first), _)) = last.first() else {
            return f64::NEG_INFINITY;
        };
        let mut min = f64::INFINITY;
        for (c, s) in last {
            if *c != Some(*first) {
                return f64::NEG_INFINITY;
            }
            min = min.min(*s);
        }
        if min.is_finite() {
            min
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ms: u64) -> VehicleTime {
        VehicleTime::from_ms(ms)
    }

    #[test]
    fn confirms_after_consecutive_ticks_of_the_same_motor() {
        let mut d = Debouncer::new(DebounceConfig {
            threshold: 10.0,
            ticks: 3,
        });
        assert_eq!(d.push(Some(Motor::M1), 12.0, t(10)), None);
        assert_eq!(d.push(Some(Motor::M1), 11.0, t(20)), None);
        assert_eq!(d.exceeded_since(), Some(t(10)));
        assert_eq!(d.push(Some(Motor::M1), 30.0, t(30)), Some((Motor::M1, t(30))));
        // Latched.
        assert_eq!(d.push(None, 0.0, t(40)), Some((Motor::M1, t(30))));
        d.reset();
        assert_eq!(d.confirmed(), None);
    }

    #[test]
    fn a_change_of_motor_or_a_low_score_restarts_the_run() {
        let mut d = Debouncer::new(DebounceConfig {
            threshold: 10.0,
            ticks: 2,
        });
        d.push(Some(Motor::M1), 12.0, t(10));
        d.push(Some(Motor::M3), 12.0, t(20));
        assert_eq!(d.held_ticks(), 1);
        assert_eq!(d.exceeded_since(), Some(t(20)));
        d.push(Some(Motor::M3), 9.0, t(30));
        assert_eq!(d.held_ticks(), 0);
        assert_eq!(d.push(Some(Motor::M3), 10.0, t(40)), None);
        assert_eq!(d.push(Some(Motor::M3), 10.0, t(50)), Some((Motor::M3, t(50))));
    }

    #[test]
    fn offline_rule_matches_the_state_machine() {
        let stream = [
            (Some(Motor::M2), 5.0),
            (Some(Motor::M2), 15.0),
            (None, 0.0),
            (Some(Motor::M2), 14.0),
            (Some(Motor::M2), 13.0),
            (Some(Motor::M4), 40.0),
            (Some(Motor::M4), 20.0),
            (Some(Motor::M4), 18.0),
        ];
        for ticks in 1..=3u32 {
            for threshold in [-1.0, 4.0, 10.0, 13.5, 19.0, 50.0] {
                let mut d = Debouncer::new(DebounceConfig { threshold, ticks });
                let k = ticks as usize;
                let mut online = None;
                let mut offline = None;
                for (i, (c, s)) in stream.iter().enumerate() {
                    if online.is_none() {
                        online = d.push(*c, *s, t(i as u64)).map(|(m, _)| (m, i));
                    }
                    if offline.is_none()
                        && i + 1 >= k
                        && Debouncer::held_score(&stream[i + 1 - k..=i]) >= threshold
                    {
                        offline = Some((stream[i].0.unwrap(), i));
                    }
                }
                assert_eq!(online, offline, "ticks {ticks} threshold {threshold}");
            }
        }
    }
}
