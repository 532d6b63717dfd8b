//! The position target a recovery policy is shown: the real target, ramped
//! at a speed limit ([`TargetRamp`]), then shifted by the integral trim
//! ([`TargetTrim`]) of the error against that ramped target, and for two
//! motors by the outer horizontal loop ([`TargetBoost`]). The daemon
//! and every evaluation fly a policy through this one type, so what was
//! measured is what flies.

use nalgebra::Vector3;

use crate::motors::MOTOR_COUNT;
use crate::target_boost::TargetBoost;
use crate::target_ramp::TargetRamp;
use crate::target_trim::TargetTrim;

/// How a policy's target is shaped (the daemon's `supervisor` settings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetShaping {
    /// Integral gain of the height trim (1/s; 0: none).
    pub vertical_trim_gain_per_s: f64,
    /// Integral gain of the horizontal trim (1/s; 0: none), applied with
    /// three or four working motors (see [`crate::target_trim`]).
    pub horizontal_trim_gain_per_s: f64,
    /// The same with two working motors, on top of the outer loop.
    pub two_motor_horizontal_trim_gain_per_s: f64,
    /// Speed limit of the shown target (m/s; 0: none), applied once a
    /// motor is lost only.
    pub target_speed_m_s: f64,
    /// The outer horizontal loop, applied with two working motors only.
    pub two_motor_boost: TargetBoost,
}

impl TargetShaping {
    /// What the policies are evaluated and flown with by default.
    pub const DEFAULT: TargetShaping = TargetShaping {
        vertical_trim_gain_per_s: TargetTrim::DEFAULT_GAIN_PER_S,
        horizontal_trim_gain_per_s: TargetTrim::DEFAULT_HORIZONTAL_GAIN_PER_S,
        two_motor_horizontal_trim_gain_per_s: TargetTrim::DEFAULT_TWO_MOTOR_HORIZONTAL_GAIN_PER_S,
        target_speed_m_s: TargetRamp::DEFAULT_SPEED_M_S,
        two_motor_boost: TargetBoost {
            gain: TargetBoost::DEFAULT_GAIN,
            velocity_lead_s: TargetBoost::DEFAULT_VELOCITY_LEAD_S,
        },
    };

    /// The target as it is: no trim, no ramp.
    pub const NONE: TargetShaping = TargetShaping {
        vertical_trim_gain_per_s: 0.0,
        horizontal_trim_gain_per_s: 0.0,
        two_motor_horizontal_trim_gain_per_s: 0.0,
        target_speed_m_s: 0.0,
        two_motor_boost: TargetBoost::NONE,
    };

    /// The metadata keys of a policy model that record the shaping it was
    /// measured with, in the order of [`TargetShaping::values`].
    pub const METADATA_KEYS: [&'static str; 6] = [
        "shaping_vertical_trim_gain_per_s",
        "shaping_horizontal_trim_gain_per_s",
        "shaping_two_motor_horizontal_trim_gain_per_s",
        "shaping_target_speed_m_s",
        "shaping_two_motor_error_gain",
        "shaping_two_motor_velocity_lead_s",
    ];

    /// The six numbers, in the order of [`TargetShaping::METADATA_KEYS`].
    pub fn values(&self) -> [f64; 6] {
        [
            self.vertical_trim_gain_per_s,
            self.horizontal_trim_gain_per_s,
            self.two_motor_horizontal_trim_gain_per_s,
            self.target_speed_m_s,
            self.two_motor_boost.gain,
            self.two_motor_boost.velocity_lead_s,
        ]
    }

    /// The shaping of six numbers in the order of [`TargetShaping::METADATA_KEYS`].
    pub fn from_values(v: [f64; 6]) -> TargetShaping {
        TargetShaping {
            vertical_trim_gain_per_s: v[0],
            horizontal_trim_gain_per_s: v[1],
            two_motor_horizontal_trim_gain_per_s: v[2],
            target_speed_m_s: v[3],
            two_motor_boost: TargetBoost {
                gain: v[4],
                velocity_lead_s: v[5],
            },
        }
    }

    /// As metadata props (key, value).
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        Self::METADATA_KEYS
            .iter()
            .zip(self.values())
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    /// From a model's metadata (`get` reads one key): `None` when the model
    /// records no shaping (none of the keys), an error naming the key when
    /// it records some but not all, or a value that is not a finite number ≥ 0.
    pub fn from_metadata(
        get: impl Fn(&str) -> Option<String>,
    ) -> Result<Option<TargetShaping>, ShapingMetadataError> {
        let found: Vec<Option<String>> = Self::METADATA_KEYS.iter().map(|k| get(k)).collect();
        if found.iter().all(Option::is_none) {
            return Ok(None);
        }
        let mut v = [0.0; 6];
        for (i, (key, value)) in Self::METADATA_KEYS.iter().zip(found).enumerate() {
            let bad = |found: String| ShapingMetadataError { key, found };
            let text = value.ok_or_else(|| bad("missing".into()))?;
            v[i] = text
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or_else(|| bad(text.clone()))?;
        }
        Ok(Some(Self::from_values(v)))
    }
}

/// A model's shaping metadata that is incomplete or not a number.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("metadata `{key}` is `{found}`, expected a finite number >= 0 (with every shaping_* key)")]
pub struct ShapingMetadataError {
    /// The key.
    pub key: &'static str,
    /// What the model says.
    pub found: String,
}

/// The shaping state of one policy flight.
#[derive(Debug, Clone, PartialEq)]
pub struct ShownTarget {
    ramp: TargetRamp,
    trim: TargetTrim,
    boost: TargetBoost,
}

impl ShownTarget {
    /// The shaping for a policy flying `working_motors` motors.
    pub fn new(shaping: &TargetShaping, working_motors: usize) -> ShownTarget {
        let horizontal = if working_motors >= 3 {
            shaping.horizontal_trim_gain_per_s
        } else {
            shaping.two_motor_horizontal_trim_gain_per_s
        };
        // A healthy vehicle (`engage = always`) follows its autopilot's
        // setpoints at their own speed; the ramp is for a crippled one.
        let speed = if working_motors < MOTOR_COUNT {
            shaping.target_speed_m_s
        } else {
            0.0
        };
        // The two-motor policy's horizontal hold is loose; the three- and
        // four-motor policies' is not (their offset is the trim's).
        let boost = if working_motors == 2 {
            shaping.two_motor_boost
        } else {
            TargetBoost::NONE
        };
        ShownTarget {
            ramp: TargetRamp::new(speed),
            trim: TargetTrim::new(horizontal, shaping.vertical_trim_gain_per_s),
            boost,
        }
    }

    /// One control period `dt_s` at `position_ned_m`, moving at
    /// `velocity_ned_m_s`, towards `target_ned_m`: the target to show the
    /// policy now.
    pub fn update(
        &mut self,
        position_ned_m: &Vector3<f64>,
        velocity_ned_m_s: &Vector3<f64>,
        target_ned_m: &Vector3<f64>,
        dt_s: f64,
    ) -> Vector3<f64> {
        let ramped = self.ramp.update(target_ned_m, dt_s);
        self.trim.update(position_ned_m, &ramped, dt_s);
        self.boost
            .target(position_ned_m, velocity_ned_m_s, &self.trim.target(&ramped))
    }

    /// Forget the ramp and the trim (a new controller).
    pub fn reset(&mut self) {
        self.ramp.reset();
        self.trim.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_motors_get_the_boost_not_the_horizontal_trim_and_the_trim_follows_the_ramp() {
        let shaping = TargetShaping::DEFAULT;
        let target = Vector3::new(0.0, 0.0, -5.0);
        let off = Vector3::new(0.5, 0.5, 0.5);
        let still = Vector3::zeros();
        let mut three = ShownTarget::new(&shaping, 3);
        let mut two = ShownTarget::new(&shaping, 2);
        let (mut s3, mut s2) = (target, target);
        for _ in 0..100 {
            s3 = three.update(&(target + off), &still, &target, 0.01);
            s2 = two.update(&(target + off), &still, &target, 0.01);
        }
        // The still target is shown shifted by the trim alone (three
        // motors), or by the trim on height and the bounded boost
        // horizontally (two).
        let (t3, t2) = (s3 - target, s2 - target);
        assert!(t3.x < 0.0 && t3.y < 0.0 && t3.z < 0.0, "{t3}");
        let boosted = -(shaping.two_motor_boost.gain - 1.0) * TargetBoost::ERROR_LIMIT_M;
        assert!(
            (t2.x - boosted).abs() < 1e-12 && (t2.y - boosted).abs() < 1e-12,
            "{t2}"
        );
        assert_eq!(t2.z, t3.z);

        // A step: the shown target ramps, and the trim holds while it moves.
        let step = target + Vector3::new(0.0, 1.0, 0.0);
        let shown = three.update(&(target + off), &still, &step, 0.01);
        assert!(
            (shown - s3 - Vector3::new(0.0, 0.0025, 0.0)).norm() < 1e-12,
            "{shown}"
        );

        three.reset();
        assert_eq!(three.update(&(target + off), &still, &step, 0.01), step);
        // Four motors: the step is shown at once.
        let mut four = ShownTarget::new(&shaping, 4);
        four.update(&target, &still, &target, 0.01);
        assert_eq!(four.update(&target, &still, &step, 0.01), step);
        // Two motors with their own horizontal trim: it adds to the boost.
        let trimmed = TargetShaping {
            two_motor_horizontal_trim_gain_per_s: 0.2,
            ..shaping
        };
        let mut two_trimmed = ShownTarget::new(&trimmed, 2);
        let mut s2t = target;
        for _ in 0..100 {
            s2t = two_trimmed.update(&(target + off), &still, &target, 0.01);
        }
        let t2t = s2t - target;
        assert!(t2t.x < t2.x && t2t.y < t2.y && t2t.z == t2.z, "{t2t} vs {t2}");
        for motors in [2, 3] {
            let mut none = ShownTarget::new(&TargetShaping::NONE, motors);
            for _ in 0..100 {
                assert_eq!(none.update(&(target + off), &off, &step, 0.01), step);
            }
        }
    }
}

#[cfg(test)]
mod metadata_tests {
    use super::*;

    #[test]
    fn shaping_metadata_reads_back_and_partial_or_bad_metadata_names_the_key() {
        let meta = TargetShaping::DEFAULT.to_metadata();
        let get = |m: &Vec<(String, String)>, k: &str| m.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        assert_eq!(
            TargetShaping::from_metadata(|k| get(&meta, k)),
            Ok(Some(TargetShaping::DEFAULT))
        );
        assert_eq!(TargetShaping::from_metadata(|_| None), Ok(None));
        let partial: Vec<_> = meta[1..].to_vec();
        let e = TargetShaping::from_metadata(|k| get(&partial, k)).unwrap_err();
        assert_eq!(e.key, TargetShaping::METADATA_KEYS[0]);
        let mut bad = meta.clone();
        bad[3].1 = "-1".into();
        let e = TargetShaping::from_metadata(|k| get(&bad, k)).unwrap_err();
        assert_eq!((e.key, e.found.as_str()), (TargetShaping::METADATA_KEYS[3], "-1"));
    }
}
