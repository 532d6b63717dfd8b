//! The agreement rule that fuses the residual and LSTM detectors: one
//! implementation, flown by the daemon (`crate::detector::Fused`) and
//! measured by `propguard-train eval detection --detector fused`, which
//! chooses its parameters.
//!
//! Rule: at each tick, the two detectors *agree* on motor `m` when this
//! tick's evaluation of each leads `m`, the residual's score is at least
//! `residual_agree` and the LSTM's log-odds at least `lstm_agree`. Agreement
//! confirms `m` once it has held for `ticks` consecutive ticks; a tick where
//! either detector did not evaluate, leads another motor or falls below its
//! agreement threshold ends the run. (The residual alone still confirms at
//! its own threshold and debounce; the LSTM alone confirms nothing.)

use crate::motors::Motor;

/// The parameters of the agreement rule.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AgreementRule {
    /// Residual score at or above which the residual counts as agreeing.
    pub residual_agree: f64,
    /// LSTM log-odds at or above which the LSTM counts as agreeing.
    pub lstm_agree: f64,
    /// Consecutive ticks of agreement on one motor that confirm it (at least 1).
    pub ticks: u32,
}

impl AgreementRule {
    /// A rule that never confirms.
    pub const NEVER: AgreementRule = AgreementRule {
        residual_agree: f64::INFINITY,
        lstm_agree: f64::INFINITY,
        ticks: 1,
    };

    /// The metadata keys of a 4→3 LSTM detector model that record the rule
    /// chosen for it (`eval detection --detector fused` on calibration flights).
    pub const METADATA_KEYS: [&'static str; 3] =
        ["fusion_residual_agree", "fusion_lstm_agree", "fusion_agree_ticks"];

    /// As metadata props (key, value).
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let v = [
            self.residual_agree.to_string(),
            self.lstm_agree.to_string(),
            self.ticks.to_string(),
        ];
        Self::METADATA_KEYS
            .iter()
            .zip(v)
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    /// From a model's metadata (`get` reads one key): `None` when it records
    /// no rule, an error naming the key when it records part of one or a
    /// value that is no threshold (thresholds: numbers, not NaN; ticks ≥ 1).
    pub fn from_metadata(
        get: impl Fn(&str) -> Option<String>,
    ) -> Result<Option<AgreementRule>, RuleMetadataError> {
        let found: Vec<Option<String>> = Self::METADATA_KEYS.iter().map(|k| get(k)).collect();
        if found.iter().all(Option::is_none) {
            return Ok(None);
        }
        let text = |i: usize| {
            found[i].clone().ok_or_else(|| RuleMetadataError {
                key: Self::METADATA_KEYS[i],
                found: "missing".into(),
            })
        };
        let number = |i: usize| -> Result<f64, RuleMetadataError> {
            let t = text(i)?;
            t.parse::<f64>()
                .ok()
                .filter(|x| !x.is_nan())
                .ok_or(RuleMetadataError {
                    key: Self::METADATA_KEYS[i],
                    found: t,
                })
        };
        let t = text(2)?;
        let ticks = t
            .parse::<u32>()
            .ok()
            .filter(|n| *n >= 1)
            .ok_or(RuleMetadataError {
                key: Self::METADATA_KEYS[2],
                found: t,
            })?;
        Ok(Some(AgreementRule {
            residual_agree: number(0)?,
            lstm_agree: number(1)?,
            ticks,
        }))
    }

    /// The motor both lead at or above their agreement thresholds this tick, if any.
    pub fn agrees_now(&self, residual: Option<(Motor, f64)>, lstm: Option<(Motor, f64)>) -> Option<Motor> {
        match (residual, lstm) {
            (Some((rm, rs)), Some((lm, ls)))
                if rm == lm && rs >= self.residual_agree && ls >= self.lstm_agree =>
            {
                Some(rm)
            }
            _ => None,
        }
    }
}

/// A model's agreement-rule metadata that is incomplete or not a number.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("metadata `{key}` is `{found}`, expected a threshold (with every fusion_* key)")]
pub struct RuleMetadataError {
    /// The key.
    pub key: &'static str,
    /// What the model says.
    pub found: String,
}

/// The run of consecutive agreement ticks.
#[derive(Debug, Clone)]
pub struct Agreement {
    rule: AgreementRule,
    motor: Option<Motor>,
    held: u32,
}

impl Agreement {
    /// No run yet.
    pub fn new(rule: AgreementRule) -> Agreement {
        Agreement {
            rule,
            motor: None,
            held: 0,
        }
    }

    /// The rule.
    pub fn rule(&self) -> AgreementRule {
        self.rule
    }

    /// One tick: each detector's leading motor and score of this tick's
    /// evaluation (`None` where it did not evaluate). The motor confirmed by
    /// agreement, once the run on it has held `ticks` ticks (and on every
    /// further tick it holds).
    pub fn push(&mut self, residual: Option<(Motor, f64)>, lstm: Option<(Motor, f64)>) -> Option<Motor> {
        match self.rule.agrees_now(residual, lstm) {
            Some(m) if self.motor == Some(m) => self.held = self.held.saturating_add(1),
            Some(m) => {
                self.motor = Some(m);
                self.held = 1;
            }
            None => self.reset(),
        }
        self.motor.filter(|_| self.held >= self.rule.ticks.max(1))
    }

    /// Consecutive ticks of the current run.
    pub fn held(&self) -> u32 {
        self.held
    }

    /// End the run.
    pub fn reset(&mut self) {
        self.motor = None;
        self.held = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rule_reads_back_from_metadata_and_a_partial_one_names_the_key() {
        let rule = AgreementRule {
            residual_agree: 12.0,
            lstm_agree: 3.0,
            ticks: 2,
        };
        let meta = rule.to_metadata();
        let get = |m: &Vec<(String, String)>, k: &str| m.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        assert_eq!(AgreementRule::from_metadata(|k| get(&meta, k)), Ok(Some(rule)));
        assert_eq!(AgreementRule::from_metadata(|_| None), Ok(None));
        let partial = meta[..2].to_vec();
        let e = AgreementRule::from_metadata(|k| get(&partial, k)).unwrap_err();
        assert_eq!(e.key, "fusion_agree_ticks");
    }

    const RULE: AgreementRule = AgreementRule {
        residual_agree: 5.0,
        lstm_agree: 2.0,
        ticks: 3,
    };

    #[test]
    fn agreement_confirms_only_after_the_required_consecutive_ticks_on_one_motor() {
        let mut a = Agreement::new(RULE);
        let both = |m: Motor| (Some((m, 6.0)), Some((m, 2.5)));
        let (r, l) = both(Motor::M2);
        assert_eq!(a.push(r, l), None);
        assert_eq!(a.push(r, l), None);
        assert_eq!(a.push(r, l), Some(Motor::M2));
        assert_eq!(a.held(), 3);
        // Another motor starts a new run.
        let (r, l) = both(Motor::M3);
        assert_eq!(a.push(r, l), None);
        assert_eq!(a.held(), 1);
    }

    #[test]
    fn a_gap_a_disagreement_or_a_score_below_its_threshold_ends_the_run() {
        let two = (Some((Motor::M1, 6.0)), Some((Motor::M1, 2.5)));
        let breaks = [
            (None, Some((Motor::M1, 9.0))),                   // residual not evaluated
            (Some((Motor::M1, 9.0)), None),                   // LSTM not evaluated
            (Some((Motor::M1, 9.0)), Some((Motor::M4, 9.0))), // disagreement
            (Some((Motor::M1, 4.9)), Some((Motor::M1, 9.0))), // residual below
            (Some((Motor::M1, 9.0)), Some((Motor::M1, 1.9))), // LSTM below
        ];
        for (r, l) in breaks {
            let mut a = Agreement::new(RULE);
            a.push(two.0, two.1);
            a.push(two.0, two.1);
            assert_eq!(a.push(r, l), None, "{r:?} {l:?}");
            assert_eq!(a.held(), 0);
            assert_eq!(a.push(two.0, two.1), None, "the run restarts");
        }
    }

    #[test]
    fn one_tick_rule_confirms_at_once_and_never_confirms_nothing() {
        let mut a = Agreement::new(AgreementRule { ticks: 1, ..RULE });
        assert_eq!(
            a.push(Some((Motor::M4, 5.0)), Some((Motor::M4, 2.0))),
            Some(Motor::M4)
        );
        let mut n = Agreement::new(AgreementRule::NEVER);
        assert_eq!(n.push(Some((Motor::M4, 1e9)), Some((Motor::M4, 1e9))), None);
    }
}
