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
