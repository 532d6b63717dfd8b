//! Integral trim of a policy's position target: removes the steady offset a
//! proportional policy leaves where its equilibrium is not the target.
//!
//! The two-motor policy sits up to 0.95 m below its target in the step
//! scenario (the previous, 5 s-episode model 0.6 m once the vehicle spun
//! up; `eval tracking --motors 2 --trim-gain 0`): the rotors' thrust limits bias
//! its mean action, and a feed-forward policy has no integral to take that
//! out. The trim shifts the target the policy is shown by the integral of
//! the real error, so the policy's own equilibrium (target + its offset)
//! lands on the real target. Every force still comes from the motors
//! through the same action map; only the target moves.
//!
//! The three-motor policy also sits ≈ 0.5 m off its target horizontally;
//! a horizontal gain takes that out too. The two-motor policy's horizontal
//! error is mostly a slow (≈ 5 s) orbit; a horizontal integral takes out
//! its 60 s offset but makes the step scenario worse (measured in
//! [`crate::target_boost`]): [`crate::shown_target`] leaves it off there.
//!
//! The integral runs only while every axis of the error is inside
//! [`TargetTrim::integrate_within_m`] (no wind-up through a take-off or a
//! recovery from a tumble) and the target is still (no faster than
//! [`TargetTrim::max_target_speed_m_s`]: a policy's lag behind a moving
//! target is not an offset to trim), and the shift is limited to
//! [`TargetTrim::max_offset_m`] per axis.

use nalgebra::Vector3;

/// Integral shift of a position target (world NED, m).
#[derive(Debug, Clone, PartialEq)]
pub struct TargetTrim {
    /// Integral gain per axis (1/s): the shift's rate per metre of error.
    pub gain_per_s: [f64; 3],
    /// The integral runs only while every axis of the error is within this (m).
    pub integrate_within_m: f64,
    /// Largest shift per axis (m).
    pub max_offset_m: f64,
    /// The integral runs only while the target moves slower than this (m/s).
    pub max_target_speed_m_s: f64,
    offset_ned_m: Vector3<f64>,
    last_target_ned_m: Option<Vector3<f64>>,
}

impl TargetTrim {
    /// The vertical gain the policies are evaluated and flown with (1/s): a
    /// time constant of about 3 s against the ≈ 1 s of the policies' own
    /// vertical response. Measured on the step scenario (`eval tracking`,
    /// two motors): 0.2 → 0.44 m, 0.3 → 0.43 m, 0.4 → 0.47 m, 0.8 → 0.94 m
    /// of largest Z error (1.06 m without); a horizontal trim made every
    /// axis worse there (0.1 /s: X 0.61 → 0.97 m).
    pub const DEFAULT_GAIN_PER_S: f64 = 0.3;

    /// The horizontal gain of the three- and four-motor policies (1/s).
    /// Measured on the step scenario with the target ramp: the three-motor
    /// policy's final error 0.51 → 0.03–0.09 m and its largest Y error
    /// 1.53 → 1.20 m when the failure puts the offset against the step
    /// (motors 2 and 3); the failure rate unchanged (2.0 / 1.0 %).
    pub const DEFAULT_HORIZONTAL_GAIN_PER_S: f64 = 0.2;

    /// The horizontal gain with two motors, on top of the outer loop of
    /// [`crate::target_boost`] (measured there).
    pub const DEFAULT_TWO_MOTOR_HORIZONTAL_GAIN_PER_S: f64 = 0.0;

    /// A trim with `horizontal_gain_per_s` on north and east and
    /// `vertical_gain_per_s` on down (0: none).
    pub fn new(horizontal_gain_per_s: f64, vertical_gain_per_s: f64) -> TargetTrim {
        TargetTrim {
            gain_per_s: [horizontal_gain_per_s, horizontal_gain_per_s, vertical_gain_per_s],
            integrate_within_m: 1.5,
            max_offset_m: 1.5,
            max_target_speed_m_s: 0.1,
            offset_ned_m: Vector3::zeros(),
            last_target_ned_m: None,
        }
    }

    /// The target to show the policy for the real `target_ned_m`.
    pub fn target(&self, target_ned_m: &Vector3<f64>) -> Vector3<f64> {
        target_ned_m + self.offset_ned_m
    }

    /// The current shift (m, NED).
    pub fn offset_ned_m(&self) -> Vector3<f64> {
        self.offset_ned_m
    }

    /// Integrate one control period of the real error `position − target`.
    /// A non-finite input leaves the shift unchanged.
    pub fn update(&mut self, position_ned_m: &Vector3<f64>, target_ned_m: &Vector3<f64>, dt_s: f64) {
        let error = position_ned_m - target_ned_m;
        if !error.iter().all(|e| e.is_finite()) || !dt_s.is_finite() || dt_s <= 0.0 {
            return;
        }
        // Unknown (the first tick) counts as moving.
        let moved = self
            .last_target_ned_m
            .replace(*target_ned_m)
            .is_none_or(|last| (target_ned_m - last).amax() > self.max_target_speed_m_s * dt_s);
        if moved || error.iter().any(|e| e.abs() > self.integrate_within_m) {
            return;
        }
        for i in 0..3 {
            let shifted = self.offset_ned_m[i] - self.gain_per_s[i] * error[i] * dt_s;
            self.offset_ned_m[i] = shifted.clamp(-self.max_offset_m, self.max_offset_m);
        }
    }

    /// Forget the shift (a new target or a new controller).
    pub fn reset(&mut self) {
        self.offset_ned_m = Vector3::zeros();
        self.last_target_ned_m = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plant that settles at `target + sag` for whatever target it is shown.
    fn settle(trim: &mut TargetTrim, target: Vector3<f64>, sag: Vector3<f64>, seconds: f64) -> Vector3<f64> {
        let mut p = target + sag;
        for _ in 0..(seconds * 100.0) as usize {
            let shown = trim.target(&target);
            // First-order response with a 1 s time constant towards the shown target + sag.
            p += (shown + sag - p) * 0.01;
            trim.update(&p, &target, 0.01);
        }
        p
    }

    #[test]
    fn a_steady_sag_is_trimmed_out_on_the_trimmed_axis_only() {
        let mut trim = TargetTrim::new(0.0, 0.3);
        let target = Vector3::new(0.0, 0.0, -5.0);
        let sag = Vector3::new(0.4, 0.0, 0.6);
        let p = settle(&mut trim, target, sag, 40.0);
        assert!((p.z - target.z).abs() < 0.02, "z {}", p.z);
        assert!((p.x - (target.x + sag.x)).abs() < 1e-6, "x untouched: {}", p.x);
        assert!((trim.offset_ned_m().z + 0.6).abs() < 0.02);
    }

    #[test]
    fn no_wind_up_outside_the_window_and_the_shift_is_bounded() {
        let mut trim = TargetTrim::new(0.0, 0.3);
        let target = Vector3::new(0.0, 0.0, -5.0);
        // On the ground, 5 m below the target: nothing integrates.
        for _ in 0..1000 {
            trim.update(&Vector3::zeros(), &target, 0.01);
        }
        assert_eq!(trim.offset_ned_m(), Vector3::zeros());
        // A sag the bound cannot cover: the shift stops at the bound.
        trim.max_offset_m = 1.0;
        let p = settle(&mut trim, target, Vector3::new(0.0, 0.0, 1.4), 200.0);
        assert_eq!(trim.offset_ned_m().z, -trim.max_offset_m);
        assert!(p.z > target.z);
        trim.update(&Vector3::new(f64::NAN, 0.0, 0.0), &target, 0.01);
        assert_eq!(trim.offset_ned_m().z, -trim.max_offset_m);
        trim.reset();
        assert_eq!(trim.target(&target), target);
    }

    #[test]
    fn a_moving_target_is_not_integrated() {
        let mut trim = TargetTrim::new(0.0, 0.3);
        // Climbing at 0.5 m/s, 0.3 m behind the target: a lag, not a sag.
        for k in 0..500 {
            let target = Vector3::new(0.0, 0.0, -1.0 - 0.005 * k as f64);
            trim.update(&(target + Vector3::new(0.0, 0.0, 0.3)), &target, 0.01);
        }
        assert_eq!(trim.offset_ned_m(), Vector3::zeros());
        // Still again: it integrates from the second tick on.
        let target = Vector3::new(0.0, 0.0, -3.5);
        for _ in 0..100 {
            trim.update(&(target + Vector3::new(0.0, 0.0, 0.3)), &target, 0.01);
        }
        assert!(
            (trim.offset_ned_m().z + 0.3 * 0.3 * 0.99).abs() < 1e-9,
            "{}",
            trim.offset_ned_m().z
        );
    }

    #[test]
    fn zero_gain_shows_the_target_as_it_is() {
        let mut trim = TargetTrim::new(0.0, 0.0);
        let target = Vector3::new(1.0, 2.0, -5.0);
        settle(&mut trim, target, Vector3::new(0.3, 0.3, 0.3), 10.0);
        assert_eq!(trim.target(&target), target);
    }
}
