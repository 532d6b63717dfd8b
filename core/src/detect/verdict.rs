//! What a detector says: stage, debounced fault, leading hypothesis, score,
//! timing. Vehicle time is an integer count of microseconds so that command
//! and gyro stamps compare exactly.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::motors::Motor;

/// Vehicle time (µs since the autopilot booted): MAVLink `time_usec`, or
/// `time_boot_ms × 1000`. Never the companion computer's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
pub struct VehicleTime(pub u64);

impl VehicleTime {
    /// From microseconds.
    pub fn from_us(us: u64) -> VehicleTime {
        VehicleTime(us)
    }

    /// From milliseconds (`time_boot_ms`).
    pub fn from_ms(ms: u64) -> VehicleTime {
        VehicleTime(ms.saturating_mul(1000))
    }

    /// From seconds, rounded to the microsecond; negative or NaN → 0.
    pub fn from_secs_f64(s: f64) -> VehicleTime {
        if s > 0.0 {
            VehicleTime((s * 1e6).round() as u64)
        } else {
            VehicleTime(0)
        }
    }

    /// Microseconds.
    pub fn as_us(self) -> u64 {
        self.0
    }

    /// Seconds.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-6
    }

    /// `self − earlier` in seconds (negative when `earlier` is later).
    pub fn secs_since(self, earlier: VehicleTime) -> f64 {
        (self.0 as i64 - earlier.0 as i64) as f64 * 1e-6
    }
}

impl fmt::Display for VehicleTime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:.4} s", self.as_secs_f64())
    }
}

/// Which failure a detector watches for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Stage {
    /// Four motors work; watch for the loss of any one.
    FourToThree,
    /// `first_failed` is lost; watch for the loss of its opposite (the pair
    /// PropGuard's two-motor policy can still fly).
    ThreeToTwo {
        /// The motor lost first.
        #[serde(with = "motor_number")]
        first_failed: Motor,
    },
}

impl Stage {
    /// Motors assumed to work in this stage.
    pub fn working(self) -> crate::motors::MotorHealth {
        match self {
            Stage::FourToThree => crate::motors::MotorHealth::ALL_WORKING,
            Stage::ThreeToTwo { first_failed } => {
                crate::motors::MotorHealth::ALL_WORKING.with_failed(first_failed)
            }
        }
    }

    /// The fault this stage reports when `motor` is found lost.
    pub fn fault(self, motor: Motor) -> Fault {
        match self {
            Stage::FourToThree => Fault::MotorLost(motor),
            Stage::ThreeToTwo { .. } => Fault::OppositeLost(motor),
        }
    }
}

/// A detector's finding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Fault {
    /// No motor lost.
    #[default]
    Healthy,
    /// Stage 4→3: this motor lost.
    MotorLost(#[serde(with = "motor_number")] Motor),
    /// Stage 3→2: this motor, the opposite of the first failure, lost too.
    OppositeLost(#[serde(with = "motor_number")] Motor),
}

impl Fault {
    /// The motor found lost, if any.
    pub fn motor(self) -> Option<Motor> {
        match self {
            Fault::Healthy => None,
            Fault::MotorLost(m) | Fault::OppositeLost(m) => Some(m),
        }
    }

    /// Whether a motor was found lost.
    pub fn is_fault(self) -> bool {
        self != Fault::Healthy
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Fault::Healthy => write!(f, "healthy"),
            Fault::MotorLost(m) => write!(f, "{m} lost"),
            Fault::OppositeLost(m) => write!(f, "{m} (opposite) lost"),
        }
    }
}

/// One tick's answer of a detector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// The stage watched.
    pub stage: Stage,
    /// The debounced finding: `Healthy` until confirmed, then latched.
    pub fault: Fault,
    /// The leading hypothesis of the latest evaluation (`Healthy` when none leads).
    pub candidate: Fault,
    /// Posterior probability of `candidate` (of "healthy" when it is `Healthy`)
    /// under equal priors and Gaussian residuals, in [0, 1].
    pub probability: f64,
    /// The thresholded score of `candidate` (for the residual detector twice
    /// the log-likelihood ratio against "healthy"; 0 when healthy leads).
    pub score: f64,
    /// The threshold the score is compared with.
    pub threshold: f64,
    /// Vehicle time at which the current run of the candidate above the threshold began.
    pub first_exceeded: Option<VehicleTime>,
    /// Vehicle time at which `fault` was confirmed.
    pub confirmed_at: Option<VehicleTime>,
    /// Consecutive evaluations the candidate has held above the threshold.
    pub held_ticks: u32,
    /// Consecutive evaluations needed to confirm.
    pub required_ticks: u32,
    /// Whether this update evaluated new data (false: waiting for a stream, on the ground, warming up).
    pub evaluated: bool,
}

impl Verdict {
    /// A healthy verdict with nothing evaluated yet.
    pub fn idle(stage: Stage, threshold: f64, required_ticks: u32) -> Verdict {
        Verdict {
            stage,
            fault: Fault::Healthy,
            candidate: Fault::Healthy,
            probability: 1.0,
            score: 0.0,
            threshold,
            first_exceeded: None,
            confirmed_at: None,
            held_ticks: 0,
            required_ticks,
            evaluated: false,
        }
    }
}

/// Serde of a [`Motor`] as its PX4 number (1..4), for JSON logs.
pub mod motor_number {
    use serde::{Deserialize, Deserializer, Serializer};

    use crate::motors::Motor;

    /// Write the PX4 number.
    pub fn serialize<S: Serializer>(m: &Motor, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u8(m.number())
    }

    /// Read a PX4 number.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Motor, D::Error> {
        let n = u8::deserialize(d)?;
        Motor::from_number(n).ok_or_else(|| serde::de::Error::custom(format!("motor {n}: expected 1..4")))
    }

    /// The same for `Option<Motor>` (`null` for none).
    pub mod option {
        use serde::{Deserialize, Deserializer, Serializer};

        use crate::motors::Motor;

        /// Write the PX4 number or null.
        pub fn serialize<S: Serializer>(m: &Option<Motor>, s: S) -> Result<S::Ok, S::Error> {
            match m {
                Some(m) => s.serialize_some(&m.number()),
                None => s.serialize_none(),
            }
        }

        /// Read a PX4 number or null.
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Motor>, D::Error> {
            match Option::<u8>::deserialize(d)? {
                None => Ok(None),
                Some(n) => Motor::from_number(n)
                    .map(Some)
                    .ok_or_else(|| serde::de::Error::custom(format!("motor {n}: expected 1..4"))),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicle_time_converts_exactly() {
        assert_eq!(VehicleTime::from_ms(12).as_us(), 12_000);
        assert_eq!(VehicleTime::from_secs_f64(0.0125).as_us(), 12_500);
        assert_eq!(VehicleTime::from_secs_f64(-1.0).as_us(), 0);
        assert_eq!(VehicleTime::from_secs_f64(f64::NAN).as_us(), 0);
        let a = VehicleTime::from_us(10_000);
        let b = VehicleTime::from_us(12_500);
        assert!((b.secs_since(a) - 0.0025).abs() < 1e-15);
        assert!((a.secs_since(b) + 0.0025).abs() < 1e-15);
    }

    #[test]
    fn stage_names_its_faults() {
        let s = Stage::ThreeToTwo {
            first_failed: Motor::M3,
        };
        assert_eq!(s.working().working_count(), 3);
        assert_eq!(s.fault(Motor::M4), Fault::OppositeLost(Motor::M4));
        assert_eq!(Stage::FourToThree.fault(Motor::M2).motor(), Some(Motor::M2));
        assert!(!Fault::Healthy.is_fault());
    }

    #[test]
    fn verdicts_serialize_with_px4_motor_numbers() {
        let mut v = Verdict::idle(
            Stage::ThreeToTwo {
                first_failed: Motor::M1,
            },
            40.0,
            3,
        );
        v.fault = Fault::OppositeLost(Motor::M2);
        let text = serde_json::to_string(&v).unwrap();
        assert!(
            text.contains(r#""OppositeLost":2"#) && text.contains(r#""first_failed":1"#),
            "{text}"
        );
        let back: Verdict = serde_json::from_str(&text).unwrap();
        assert_eq!(back, v);
    }
}
