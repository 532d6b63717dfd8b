//! A stiffer, better damped horizontal hold for the two-motor policy: the
//! target it is shown is moved so that a small horizontal error looks
//! `gain` times larger, and a velocity looks like an error against it.
//!
//! The two-motor policy (`onnx/policy_2.onnx`) holds its horizontal position
//! loosely: about its steady spin its error circles (≈ 5 s a turn) and decays slowly
//! (0.93 m median final error over the paper's 500 SO(3) starts, shown the
//! target as it is). This is an outer proportional-derivative loop on top
//! of the policy, bounded so that the large errors of a recovery (up to the
//! ±3 m the policy's input is clamped to) are shown as the policy was
//! trained on them:
//!
//! `shown error = e + (gain − 1)·clamp(e, ±ERROR_LIMIT_M) − clamp(lead·v, ±LEAD_LIMIT_M)`
//!
//! per horizontal axis, where `e` is target − position and `v` the
//! velocity. Height is left to the trim. Chosen on seed 3001 and the step flight (which has no random part)
//! (`propguard-train eval failure-rate|tracking --motors 2
//! --two-motor-error-gain G --two-motor-velocity-lead L`, the step flown in
//! each of four directions on both pairs, failure rates over 10 and 60 s):
//! gain 2, lead 0.6 s, lead limit 0.2 m → largest error along the step
//! 0.72–1.39 m, 14.8 / 12.6 % failed (pairs 1+2 / 3+4); gain 3, lead 1 s,
//! lead limit 0.4 m (chosen) → 0.95–1.07 m, 16.4 / 14.4 %; gain 4 or 5
//! (lead 1–2 s) → worst 1.12–1.31 m, 16.6–20.8 % on 1+2. The failure rates
//! are the same over 60 s: the current model (20 s training episodes) holds
//! its spin under this loop. The previous model (5 s episodes) crashed
//! every flight within 60 s with gain 2.
//!
//! A horizontal integral on top (0.1–0.2 /s) took the 60 s error to
//! 0.00–0.06 m but the worst step error to 1.08–1.18 m (0.4 /s: 1.45 m):
//! not used.
//!
//! The numbers above are the previous model's (the paper's PD inner loop).
//! Re-measured for the current one (tilt inner loop, seed 3001, lead 1 s,
//! failure rates over 60 s M1+M2 / M3+M4): gain 2 → 10.0 / 8.2 %, gain 3
//! (kept) → 12.2 / 9.4 %, gain 4 → 14.4 / 12.0 % with an oscillating
//! hold, gain 5 → every flight crashed within 60 s: the loop has a margin
//! of less than 2× in gain. With that lead, a horizontal integral on top makes the
//! long hold oscillate: at 0.3 /s the survivors' median error at 60 s is
//! 0.41 m instead of 0.06 m (M1+M2, seed 3001), so it stays off.
//!
//! The lead is 1.5 s since the same model flew a slow orbit with 1 s: from
//! ≈ 70 s on, ≈ 0.25 m across and ≈ 160 s a turn, so the survivors' median
//! error over the paper's starts was 0.05 m at 60 s and 0.24 m at 120 s.
//! Without the outer loop there is no orbit (a steady 0.12 m offset), so it
//! is the loop's; more lead damps it (seed 3001, M1+M2 / M3+M4, failed of
//! 500 at 10 s and the error at 120 s, then the worst Y of 32 step
//! headings): lead 1 → 61 / 46, 0.24 / 0.22 m, 0.96 / 1.12 m; **1.5 → 61 /
//! 47, 0.04 / 0.04 m, 0.93 / 1.11 m**; 2 → 61 / 47, 0.04 / 0.04 m, 0.93 /
//! 1.10 m; gain 2.5 with lead 1 → 53 / 46, 0.05 / 0.05 m, 0.90 / 1.13 m.

use nalgebra::Vector3;

/// The outer horizontal loop on a two-motor policy's target (world NED).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetBoost {
    /// Gain on the horizontal error within [`Self::ERROR_LIMIT_M`] (1: none).
    pub gain: f64,
    /// Velocity lead (s; 0: none): the velocity times this is shown as an error.
    pub velocity_lead_s: f64,
}

impl TargetBoost {
    /// The gain the two-motor policy is evaluated and flown with.
    pub const DEFAULT_GAIN: f64 = 3.0;
    /// The velocity lead it is evaluated and flown with (s; see the module doc).
    pub const DEFAULT_VELOCITY_LEAD_S: f64 = 1.5;
    /// The part of the error that is boosted, per axis (m).
    pub const ERROR_LIMIT_M: f64 = 0.3;
    /// The largest shift the velocity lead makes, per axis (m).
    pub const LEAD_LIMIT_M: f64 = 0.4;
    /// The target as it is.
    pub const NONE: TargetBoost = TargetBoost {
        gain: 1.0,
        velocity_lead_s: 0.0,
    };

    /// The target to show at `position_ned_m` moving at `velocity_ned_m_s`
    /// for `target_ned_m`. Non-finite input shows the target as it is (the
    /// caller's observation check refuses it).
    pub fn target(
        &self,
        position_ned_m: &Vector3<f64>,
        velocity_ned_m_s: &Vector3<f64>,
        target_ned_m: &Vector3<f64>,
    ) -> Vector3<f64> {
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if *self == Self::NONE
            || !(finite(position_ned_m) && finite(velocity_ned_m_s) && finite(target_ned_m))
        {
            return *target_ned_m;
        }
        let shift = |e: f64, v: f64| {
            (self.gain - 1.0) * e.clamp(-Self::ERROR_LIMIT_M, Self::ERROR_LIMIT_M)
                - (self.velocity_lead_s * v).clamp(-Self::LEAD_LIMIT_M, Self::LEAD_LIMIT_M)
        };
        let e = target_ned_m - position_ned_m;
        target_ned_m
            + Vector3::new(
                shift(e.x, velocity_ned_m_s.x),
                shift(e.y, velocity_ned_m_s.y),
                0.0,
            )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOOST: TargetBoost = TargetBoost {
        gain: 2.0,
        velocity_lead_s: 0.5,
    };

    #[test]
    fn a_small_error_is_shown_larger_and_a_large_one_shifted_by_the_limit_only() {
        let target = Vector3::new(0.0, 0.0, -5.0);
        let still = Vector3::zeros();
        // 0.1 m short in x: shown 0.2 m short; height untouched.
        let shown = BOOST.target(&Vector3::new(-0.1, 0.0, -4.0), &still, &target);
        assert!((shown - Vector3::new(0.1, 0.0, -5.0)).norm() < 1e-12, "{shown}");
        // 2 m short in y: shown 2.3 m short, not 4 m.
        let shown = BOOST.target(&Vector3::new(0.0, 2.0, -5.0), &still, &target);
        assert!((shown - Vector3::new(0.0, -0.3, -5.0)).norm() < 1e-12, "{shown}");
    }

    #[test]
    fn a_velocity_is_shown_as_an_error_against_it_up_to_the_limit() {
        let target = Vector3::new(0.0, 0.0, -5.0);
        // On target, moving +x at 0.2 m/s: shown 0.1 m behind; 2 m/s: the limit.
        let slow = BOOST.target(&target, &Vector3::new(0.2, 0.0, 1.0), &target);
        assert!((slow - Vector3::new(-0.1, 0.0, -5.0)).norm() < 1e-12, "{slow}");
        let fast = BOOST.target(&target, &Vector3::new(2.0, -2.0, 0.0), &target);
        let limit = TargetBoost::LEAD_LIMIT_M;
        assert!(limit < 2.0 * BOOST.velocity_lead_s);
        assert!(
            (fast - Vector3::new(-limit, limit, -5.0)).norm() < 1e-12,
            "{fast}"
        );
    }

    #[test]
    fn none_or_non_finite_input_shows_the_target_as_it_is() {
        let target = Vector3::new(1.0, 2.0, -5.0);
        let p = Vector3::new(0.9, 1.9, -5.0);
        let v = Vector3::new(0.5, 0.5, 0.0);
        assert_eq!(TargetBoost::NONE.target(&p, &v, &target), target);
        assert_eq!(
            BOOST.target(&p, &Vector3::new(f64::NAN, 0.0, 0.0), &target),
            target
        );
        assert_eq!(
            BOOST.target(&Vector3::new(0.0, f64::INFINITY, 0.0), &v, &target),
            target
        );
        let bad = Vector3::new(f64::NAN, 0.0, -5.0);
        assert!(BOOST.target(&p, &v, &bad).x.is_nan());
    }
}
