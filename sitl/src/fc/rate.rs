//! Body-rate controller: rate setpoint (rad/s, FRD) → body torque (N·m).
//!
//! Per axis a PI on the rate error in angular-acceleration units, times the
//! inertia: `τ = I ⊙ (kp ⊙ e + ∫ ki ⊙ e dt)`, like PX4's RateControl without
//! the D and feed-forward terms (the presets' rate loop has ≈ 55° of phase
//! margin without D; sensor noise makes a 100 Hz D-term a liability).
//!
//! Anti-windup, as PX4: the integrator does not grow in a direction the
//! mixer reported as saturated, is weighted down for large errors
//! (`1 − (e / 400°/s)²`, so flips do not wind it up) and is clamped to
//! [`Gains::max_rate_int_rad_s2`]. The controller is split into
//! [`RateController::torque_n_m`] (before mixing) and
//! [`RateController::integrate`] (after mixing, with the mixer's
//! saturation flags).

use nalgebra::Vector3;

use super::gains::Gains;

/// Errors above this (rad/s) stop the integrator (PX4's 400°/s).
const INTEGRATOR_CUTOFF_RAD_S: f64 = 400.0 * std::f64::consts::PI / 180.0;

/// State of the rate loop: the integrators.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RateController {
    integral_rad_s2: Vector3<f64>,
}

impl RateController {
    /// Zeroed integrators.
    pub fn new() -> RateController {
        RateController::default()
    }

    /// Forget the integrators (on the ground, on disarm).
    pub fn reset(&mut self) {
        self.integral_rad_s2 = Vector3::zeros();
    }

    /// The integrator state (rad/s²).
    pub fn integral_rad_s2(&self) -> Vector3<f64> {
        self.integral_rad_s2
    }

    /// Torque (N·m) that drives `rate_rad_s` to `rate_sp_rad_s`.
    pub fn torque_n_m(
        &self,
        g: &Gains,
        rate_sp_rad_s: &Vector3<f64>,
        rate_rad_s: &Vector3<f64>,
    ) -> Vector3<f64> {
        let e = rate_sp_rad_s - rate_rad_s;
        Vector3::from_fn(|i, _| g.inertia_kg_m2[i] * (g.kp_rate_1_s[i] * e[i] + self.integral_rad_s2[i]))
    }

    /// Advance the integrators by `dt_s`, not in directions the mixer could not deliver.
    pub fn integrate(
        &mut self,
        g: &Gains,
        rate_sp_rad_s: &Vector3<f64>,
        rate_rad_s: &Vector3<f64>,
        dt_s: f64,
        saturated_positive: &[bool; 3],
        saturated_negative: &[bool; 3],
    ) {
        let e = rate_sp_rad_s - rate_rad_s;
        for i in 0..3 {
            if (saturated_positive[i] && e[i] > 0.0) || (saturated_negative[i] && e[i] < 0.0) {
                continue;
            }
            let weight = (1.0 - (e[i] / INTEGRATOR_CUTOFF_RAD_S).powi(2)).max(0.0);
            let lim = g.max_rate_int_rad_s2[i];
            let next = self.integral_rad_s2[i] + weight * g.ki_rate_1_s2[i] * e[i] * dt_s;
            if next.is_finite() {
                self.integral_rad_s2[i] = next.clamp(-lim, lim);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use propguard_core::Airframe;

    #[test]
    fn torque_scales_with_inertia_and_opposes_the_error() {
        let mut a = Airframe::paper();
        let g = Gains::for_airframe(&a);
        let r = RateController::new();
        let t = r.torque_n_m(&g, &Vector3::new(1.0, 0.0, -1.0), &Vector3::zeros());
        assert!(t.x > 0.0 && t.y == 0.0 && t.z < 0.0);
        a.inertia_kg_m2[0] *= 2.0;
        let g2 = Gains::for_airframe(&a);
        let t2 = r.torque_n_m(&g2, &Vector3::new(1.0, 0.0, -1.0), &Vector3::zeros());
        assert!((t2.x - 2.0 * t.x).abs() < 1e-12);
    }

    #[test]
    fn integrator_stops_in_the_saturated_direction_and_is_bounded() {
        let g = Gains::for_airframe(&Airframe::paper());
        let mut r = RateController::new();
        let sp = Vector3::new(1.0, 1.0, 1.0);
        r.integrate(
            &g,
            &sp,
            &Vector3::zeros(),
            0.01,
            &[true, false, false],
            &[false; 3],
        );
        assert_eq!(r.integral_rad_s2().x, 0.0);
        assert!(r.integral_rad_s2().y > 0.0);
        // A saturated positive flag does not block unwinding.
        r.integrate(
            &g,
            &-sp,
            &Vector3::zeros(),
            0.01,
            &[false, true, false],
            &[false; 3],
        );
        assert!(r.integral_rad_s2().x < 0.0);
        for _ in 0..100_000 {
            r.integrate(&g, &sp, &Vector3::zeros(), 0.01, &[false; 3], &[false; 3]);
        }
        assert!((r.integral_rad_s2().y - g.max_rate_int_rad_s2[1]).abs() < 1e-12);
    }
}
