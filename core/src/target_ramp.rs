//! Speed limit on the position target a policy is shown: a jump of the
//! target becomes a straight ramp at a fixed speed, as an autopilot's
//! trajectory generator turns a setpoint step into a bounded-speed path.
//!
//! The recovery policies were trained to hold a target, not to fly a step:
//! shown the paper's +1 m step at once, the previous two-motor policy
//! (5 s training episodes) overshot to ≈ 1.85 m and the manoeuvre swung its
//! height by ±0.43 m for the next 10 s. Ramped at 0.25 m/s the same step
//! costs 0.24 m of height (`propguard-train eval tracking --motors 2
//! --target-speed S`; 0.5 → 0.41, 0.3 → 0.29, 0.2 → 0.19 m). The errors
//! are still measured against the real, stepped target.
//!
//! The first target is shown as it is: a policy takes over from wherever
//! the vehicle is, and it was trained on exactly such an error.

use nalgebra::Vector3;

/// A speed-limited follower of a position target (world NED, m).
#[derive(Debug, Clone, PartialEq)]
pub struct TargetRamp {
    /// Largest speed of the shown target (m/s); 0: no limit.
    pub max_speed_m_s: f64,
    shown_ned_m: Option<Vector3<f64>>,
}

impl TargetRamp {
    /// The speed the policies are evaluated and flown with (m/s).
    pub const DEFAULT_SPEED_M_S: f64 = 0.25;

    /// A ramp at `max_speed_m_s` (0: none).
    pub fn new(max_speed_m_s: f64) -> TargetRamp {
        TargetRamp {
            max_speed_m_s,
            shown_ned_m: None,
        }
    }

    /// Move the shown target one period `dt_s` towards `target_ned_m` and
    /// return it. A non-finite target is passed through and not kept (the
    /// caller's observation check refuses it); a bad `dt_s` moves nothing.
    pub fn update(&mut self, target_ned_m: &Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        if !target_ned_m.iter().all(|v| v.is_finite()) {
            return *target_ned_m;
        }
        let shown = match self.shown_ned_m {
            None => *target_ned_m,
            Some(_) if self.max_speed_m_s <= 0.0 => *target_ned_m,
            Some(last) => {
                let step = if dt_s.is_finite() && dt_s > 0.0 {
                    self.max_speed_m_s * dt_s
                } else {
                    0.0
                };
                let gap = target_ned_m - last;
                let distance = gap.norm();
                if distance <= step {
                    *target_ned_m
                } else {
                    last + gap * (step / distance)
                }
            }
        };
        self.shown_ned_m = Some(shown);
        shown
    }

    /// Forget the shown target: the next one is shown as it is.
    pub fn reset(&mut self) {
        self.shown_ned_m = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_becomes_a_straight_ramp_at_the_speed_limit() {
        let mut ramp = TargetRamp::new(0.25);
        let start = Vector3::new(0.0, 0.0, -5.0);
        assert_eq!(ramp.update(&start, 0.01), start, "the first target as it is");
        let goal = Vector3::new(0.0, 1.0, -5.0);
        let mut shown = start;
        for k in 1..=401 {
            let next = ramp.update(&goal, 0.01);
            assert!((next - shown).norm() <= 0.25 * 0.01 + 1e-12, "tick {k}");
            assert_eq!((next.x, next.z), (0.0, -5.0), "along the line");
            shown = next;
            if k == 200 {
                assert!((shown.y - 0.5).abs() < 1e-9, "halfway after 2 s: {}", shown.y);
            }
        }
        assert_eq!(
            shown, goal,
            "there after 4 s (one tick more for rounding), and it stays"
        );
        assert_eq!(ramp.update(&goal, 0.01), goal);
    }

    #[test]
    fn no_limit_bad_input_and_reset() {
        let mut off = TargetRamp::new(0.0);
        off.update(&Vector3::zeros(), 0.01);
        let far = Vector3::new(3.0, -2.0, -7.0);
        assert_eq!(off.update(&far, 0.01), far);

        let mut ramp = TargetRamp::new(1.0);
        let start = Vector3::new(0.0, 0.0, -5.0);
        ramp.update(&start, 0.01);
        let nan = Vector3::new(f64::NAN, 0.0, -5.0);
        assert!(ramp.update(&nan, 0.01).x.is_nan(), "passed through");
        assert_eq!(
            ramp.update(&far, f64::NAN),
            start,
            "a bad step moves nothing, NaN not kept"
        );
        assert_eq!(ramp.update(&far, -0.01), start);
        ramp.reset();
        assert_eq!(ramp.update(&far, 0.01), far, "after a reset the target as it is");
    }
}
