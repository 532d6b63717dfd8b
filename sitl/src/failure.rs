//! Failure injection: a motor loses all or part of its thrust at a time.
//!
//! A failure is a propeller that stops producing thrust (scale 0) or
//! produces a fraction of it (scale in (0, 1)). It is applied at the first
//! physics step whose end time reaches `t_s`, and it is permanent.

use std::str::FromStr;

use propguard_core::motors::{Motor, MOTOR_COUNT};

/// One scheduled failure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Failure {
    /// Vehicle time (s) at which it happens.
    pub t_s: f64,
    /// Which motor.
    pub motor: Motor,
    /// Fraction of thrust it keeps (0 = propeller lost).
    pub thrust_scale: f64,
}

/// A bad failure specification.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FailureSpecError {
    /// Text not of the form `t=12.5,motor=3[,thrust=0.3]`.
    #[error("failure `{spec}`: {reason} (expected `t=SECONDS,motor=1..4[,thrust=0..1]`)")]
    Malformed {
        /// The text given.
        spec: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl FromStr for Failure {
    type Err = FailureSpecError;

    /// Parses `t=12.5,motor=3` or `t=12.5,motor=3,thrust=0.3`.
    fn from_str(spec: &str) -> Result<Failure, FailureSpecError> {
        let bad = |reason: String| FailureSpecError::Malformed {
            spec: spec.to_string(),
            reason,
        };
        let (mut t_s, mut motor, mut thrust_scale) = (None, None, 0.0);
        for part in spec.split(',') {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| bad(format!("`{part}` is not key=value")))?;
            let number: f64 = value
                .trim()
                .parse()
                .map_err(|_| bad(format!("`{}` is not a number", value.trim())))?;
            match key.trim() {
                "t" if number.is_finite() && number >= 0.0 => t_s = Some(number),
                "t" => return Err(bad("t must be ≥ 0".into())),
                "motor" => {
                    let m = (number.fract() == 0.0 && (1.0..=MOTOR_COUNT as f64).contains(&number))
                        .then(|| Motor::from_number(number as u8))
                        .flatten()
                        .ok_or_else(|| bad(format!("motor must be 1..{MOTOR_COUNT}")))?;
                    motor = Some(m);
                }
                "thrust" if (0.0..1.0).contains(&number) => thrust_scale = number,
                "thrust" => return Err(bad("thrust must be in [0, 1)".into())),
                other => return Err(bad(format!("unknown key `{other}`"))),
            }
        }
        Ok(Failure {
            t_s: t_s.ok_or_else(|| bad("missing t".into()))?,
            motor: motor.ok_or_else(|| bad("missing motor".into()))?,
            thrust_scale,
        })
    }
}

impl Failure {
    /// Every motor that `health` marks failed, lost from the start (t = 0):
    /// a vehicle that flies on the remaining motors only.
    pub fn lost_from_start(health: propguard_core::motors::MotorHealth) -> Vec<Failure> {
        health
            .failed()
            .map(|motor| Failure {
                t_s: 0.0,
                motor,
                thrust_scale: 0.0,
            })
            .collect()
    }
}

/// Failures not yet applied, in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FailureSchedule {
    pending: Vec<Failure>,
}

impl FailureSchedule {
    /// A schedule of `failures` (any order).
    pub fn new(mut failures: Vec<Failure>) -> FailureSchedule {
        // Latest first, so that the next one is popped from the end.
        failures.sort_by(|a, b| b.t_s.total_cmp(&a.t_s));
        FailureSchedule { pending: failures }
    }

    /// Add one more.
    pub fn push(&mut self, failure: Failure) {
        self.pending.push(failure);
        self.pending.sort_by(|a, b| b.t_s.total_cmp(&a.t_s));
    }

    /// Apply every failure due by `t_s` to `health_scale`; returns those applied.
    pub fn apply_due(&mut self, t_s: f64, health_scale: &mut [f64; MOTOR_COUNT]) -> Option<Failure> {
        let mut last = None;
        while let Some(f) = self.pending.last().copied() {
            if f.t_s > t_s {
                break;
            }
            self.pending.pop();
            let i = f.motor.index();
            health_scale[i] = health_scale[i].min(f.thrust_scale);
            last = Some(f);
        }
        last
    }

    /// Whether nothing is pending.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_cli_forms() {
        let f: Failure = "t=12.5,motor=3".parse().unwrap();
        assert_eq!(
            f,
            Failure {
                t_s: 12.5,
                motor: Motor::M3,
                thrust_scale: 0.0
            }
        );
        let f: Failure = "t=1, motor=1, thrust=0.3".parse().unwrap();
        assert_eq!(f.thrust_scale, 0.3);
        for bad in [
            "t=1",
            "motor=2",
            "t=1,motor=5",
            "t=-1,motor=1",
            "t=1,motor=1,thrust=2",
            "x=1",
            "t=a,motor=1",
        ] {
            assert!(bad.parse::<Failure>().is_err(), "{bad}");
        }
    }

    #[test]
    fn applies_in_time_order_and_keeps_the_worst() {
        let mut s = FailureSchedule::new(vec![
            Failure {
                t_s: 2.0,
                motor: Motor::M1,
                thrust_scale: 0.0,
            },
            Failure {
                t_s: 1.0,
                motor: Motor::M1,
                thrust_scale: 0.5,
            },
        ]);
        let mut h = [1.0; 4];
        assert!(s.apply_due(0.5, &mut h).is_none());
        s.apply_due(1.0, &mut h);
        assert_eq!(h[0], 0.5);
        s.apply_due(3.0, &mut h);
        assert_eq!(h[0], 0.0);
        assert!(s.is_empty());
    }
}
