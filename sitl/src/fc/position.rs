//! Position and velocity control: position target → thrust vector (world NED, N).
//!
//! A port of PX4's `PositionControl`, in SI units with the mass known
//! (PX4 estimates a normalized hover thrust; here hover = `m·g`):
//! 1. position P → velocity setpoint, limited to the horizontal speed
//!    (norm) and the climb / descent speeds; while landing the vertical
//!    velocity setpoint is given directly;
//! 2. velocity PI → acceleration setpoint, limited horizontally (norm) and
//!    vertically;
//! 3. acceleration → thrust direction with standard gravity assumed vertical,
//!    tilt limited to [`Gains::max_tilt_rad`], collective `m·(g − a_z)/cos(tilt)`
//!    limited to [`Gains::min_collective_n`, `Gains::max_collective_n`],
//!    the vertical component having priority over the horizontal one;
//! 4. anti-windup: horizontally PX4's tracking anti-windup (Rundqwist 1990,
//!    gain `2/kp`), fed with the difference between the asked and the
//!    produced acceleration; vertically the integrator stops while the
//!    thrust is at a limit in the error's direction; both integrators are
//!    bounded by [`Gains::max_vel_int_m_s2`].
//!
//! No state besides the velocity integrators; deterministic.

use nalgebra::{Vector2, Vector3};
use propguard_core::frame::GRAVITY_M_S2;

use super::gains::Gains;
use crate::sim::Measurement;

/// What the position loop is asked to do this period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionDemand {
    /// Position to hold or fly to (NED, m).
    pub position_ned_m: Vector3<f64>,
    /// Fly this vertical speed (m/s, down positive) instead of the target altitude.
    pub vertical_speed_m_s: Option<f64>,
    /// Largest climb speed (m/s) in this mode.
    pub max_vel_up_m_s: f64,
}

/// What the position loop produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionOutput {
    /// Velocity setpoint (NED, m/s).
    pub velocity_sp_ned_m_s: Vector3<f64>,
    /// Acceleration setpoint after limits (NED, m/s²).
    pub acceleration_sp_ned_m_s2: Vector3<f64>,
    /// Thrust vector to produce (NED, N); points up (−z) in flight.
    pub thrust_ned_n: Vector3<f64>,
}

/// The velocity integrators.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PositionController {
    vel_int_m_s2: Vector3<f64>,
}

impl PositionController {
    /// Zeroed integrators.
    pub fn new() -> PositionController {
        PositionController::default()
    }

    /// Forget the integrators.
    pub fn reset(&mut self) {
        self.vel_int_m_s2 = Vector3::zeros();
    }

    /// The velocity integrators (m/s²).
    pub fn integral_m_s2(&self) -> Vector3<f64> {
        self.vel_int_m_s2
    }

    /// One period. With `integrate = false` (on the ground) the integrators hold still.
    pub fn update(
        &mut self,
        g: &Gains,
        demand: &PositionDemand,
        m: &Measurement,
        dt_s: f64,
        integrate: bool,
    ) -> PositionOutput {
        // 1. Position → velocity setpoint.
        let err = demand.position_ned_m - m.position_ned_m;
        let mut vel_sp_xy = Vector2::new(err.x, err.y) * g.kp_pos_xy_1_s;
        limit_norm(&mut vel_sp_xy, g.max_vel_xy_m_s);
        let vel_sp_z = match demand.vertical_speed_m_s {
            Some(v) => v,
            None => (err.z * g.kp_pos_z_1_s).clamp(-demand.max_vel_up_m_s, g.max_vel_down_m_s),
        };
        let vel_sp = Vector3::new(vel_sp_xy.x, vel_sp_xy.y, vel_sp_z);

        // 2. Velocity → acceleration setpoint.
        let vel_err = vel_sp - m.velocity_ned_m_s;
        let kp = Vector3::new(g.kp_vel_xy_1_s, g.kp_vel_xy_1_s, g.kp_vel_z_1_s);
        let acc_wanted = vel_err.component_mul(&kp) + self.vel_int_m_s2;
        let mut acc_xy = Vector2::new(acc_wanted.x, acc_wanted.y);
        limit_norm(&mut acc_xy, g.max_acc_xy_m_s2);
        let acc_z = acc_wanted.z.clamp(-g.max_acc_up_m_s2, g.max_acc_down_m_s2);
        let acc_sp = Vector3::new(acc_xy.x, acc_xy.y, acc_z);

        // 3. Acceleration → thrust vector (PX4 `_accelerationControl`).
        let mut body_z = Vector3::new(-acc_sp.x, -acc_sp.y, GRAVITY_M_S2).normalize();
        limit_tilt(&mut body_z, g.max_tilt_rad);
        let collective_up_n = g.mass_kg * (GRAVITY_M_S2 - acc_sp.z) / body_z.z;
        let at_min_z = collective_up_n <= g.min_collective_n;
        let mut thrust = -body_z * collective_up_n.max(g.min_collective_n);
        // Vertical priority, then what remains horizontally.
        let at_max_z = -thrust.z >= g.max_collective_n;
        thrust.z = thrust.z.max(-g.max_collective_n);
        let max_xy = (g.max_collective_n.powi(2) - thrust.z.powi(2)).max(0.0).sqrt();
        let mut thrust_xy = Vector2::new(thrust.x, thrust.y);
        limit_norm(&mut thrust_xy, max_xy);
        thrust.x = thrust_xy.x;
        thrust.y = thrust_xy.y;

        // 4. Integrators with anti-windup.
        if integrate {
            let acc_asked_xy = Vector2::new(acc_wanted.x, acc_wanted.y);
            let acc_produced_xy = thrust_xy / g.mass_kg;
            let acc_limited_xy = if acc_asked_xy.norm_squared() > acc_produced_xy.norm_squared() {
                acc_produced_xy
            } else {
                acc_asked_xy
            };
            let arw = (acc_asked_xy - acc_limited_xy) * (2.0 / g.kp_vel_xy_1_s);
            let e_xy = Vector2::new(vel_err.x, vel_err.y) - arw;
            let mut int_xy =
                Vector2::new(self.vel_int_m_s2.x, self.vel_int_m_s2.y) + e_xy * g.ki_vel_xy_1_s2 * dt_s;
            limit_norm(&mut int_xy, g.max_vel_int_m_s2);
            // Stop where the thrust cannot follow the error: at its floor or the
            // downward acceleration limit while asked to go down, at its ceiling
            // or the upward limit while asked to go up.
            let limited_down = at_min_z || acc_wanted.z > g.max_acc_down_m_s2;
            let limited_up = at_max_z || acc_wanted.z < -g.max_acc_up_m_s2;
            let stop_z = (limited_down && vel_err.z >= 0.0) || (limited_up && vel_err.z <= 0.0);
            let mut int_z = self.vel_int_m_s2.z;
            if !stop_z {
                int_z += vel_err.z * g.ki_vel_z_1_s2 * dt_s;
            }
            let next = Vector3::new(
                int_xy.x,
                int_xy.y,
                int_z.clamp(-g.max_vel_int_m_s2, g.max_vel_int_m_s2),
            );
            if next.iter().all(|v| v.is_finite()) {
                self.vel_int_m_s2 = next;
            }
        }

        PositionOutput {
            velocity_sp_ned_m_s: vel_sp,
            acceleration_sp_ned_m_s2: acc_sp,
            thrust_ned_n: thrust,
        }
    }
}

/// Scale `v` down to norm `max` if it is longer.
fn limit_norm(v: &mut Vector2<f64>, max: f64) {
    let n = v.norm();
    if n > max && n > 0.0 {
        *v *= max / n;
    }
}

/// PX4's `limitTilt` with world down as the reference: rotate the unit
/// vector `body_z` towards down until its angle from down is ≤ `max_tilt_rad`.
pub fn limit_tilt(body_z: &mut Vector3<f64>, max_tilt_rad: f64) {
    let down = Vector3::z();
    let cos = body_z.dot(&down).clamp(-1.0, 1.0);
    let angle = cos.acos();
    if angle <= max_tilt_rad {
        return;
    }
    let rejection = *body_z - down * cos;
    if rejection.norm_squared() < f64::EPSILON {
        *body_z = down;
        return;
    }
    *body_z = down * max_tilt_rad.cos() + rejection.normalize() * max_tilt_rad.sin();
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use propguard_core::Airframe;

    fn measurement(p: Vector3<f64>, v: Vector3<f64>) -> Measurement {
        Measurement {
            t_s: 0.0,
            attitude: UnitQuaternion::identity(),
            rate_body_rad_s: Vector3::zeros(),
            position_ned_m: p,
            velocity_ned_m_s: v,
        }
    }

    fn demand(p: Vector3<f64>) -> PositionDemand {
        PositionDemand {
            position_ned_m: p,
            vertical_speed_m_s: None,
            max_vel_up_m_s: 2.0,
        }
    }

    #[test]
    fn on_target_and_still_asks_for_the_weight_straight_up() {
        let g = Gains::for_airframe(&Airframe::paper());
        let mut c = PositionController::new();
        let p = Vector3::new(1.0, 2.0, -5.0);
        let out = c.update(&g, &demand(p), &measurement(p, Vector3::zeros()), 0.01, true);
        assert!((out.thrust_ned_n - Vector3::new(0.0, 0.0, -g.hover_collective_n())).norm() < 1e-12);
    }

    #[test]
    fn far_targets_are_flown_at_the_speed_and_tilt_limits() {
        let g = Gains::for_airframe(&Airframe::paper());
        let mut c = PositionController::new();
        let out = c.update(
            &g,
            &demand(Vector3::new(100.0, 100.0, -100.0)),
            &measurement(Vector3::zeros(), Vector3::zeros()),
            0.01,
            true,
        );
        let v = out.velocity_sp_ned_m_s;
        assert!((v.xy().norm() - g.max_vel_xy_m_s).abs() < 1e-12);
        assert!((v.z + 2.0).abs() < 1e-12);
        let t = out.thrust_ned_n;
        let tilt = (t.xy().norm() / -t.z).atan();
        assert!(tilt <= g.max_tilt_rad + 1e-9, "tilt {tilt}");
        assert!(t.norm() <= g.max_collective_n + 1e-9);
        // Landing: the vertical speed is given.
        let d = PositionDemand {
            vertical_speed_m_s: Some(0.7),
            ..demand(Vector3::zeros())
        };
        let out = c.update(
            &g,
            &d,
            &measurement(Vector3::new(0.0, 0.0, -50.0), Vector3::zeros()),
            0.01,
            true,
        );
        assert_eq!(out.velocity_sp_ned_m_s.z, 0.7);
    }

    #[test]
    fn integrators_stay_bounded_under_a_persistent_error() {
        let g = Gains::for_airframe(&Airframe::paper());
        let mut c = PositionController::new();
        let m = measurement(Vector3::zeros(), Vector3::zeros());
        for _ in 0..100_000 {
            c.update(&g, &demand(Vector3::new(1000.0, 0.0, 1000.0)), &m, 0.01, true);
        }
        let i = c.integral_m_s2();
        assert!(
            i.xy().norm() <= g.max_vel_int_m_s2 + 1e-9 && i.z.abs() <= g.max_vel_int_m_s2 + 1e-9,
            "{i}"
        );
        c.reset();
        c.update(&g, &demand(Vector3::new(1.0, 0.0, 0.0)), &m, 0.01, false);
        assert_eq!(c.integral_m_s2(), Vector3::zeros());
    }

    #[test]
    fn tilt_limit_keeps_the_direction() {
        let mut z = Vector3::new(1.0, 1.0, 0.1).normalize();
        limit_tilt(&mut z, 0.5);
        assert!((z.z.acos() - 0.5).abs() < 1e-12 && (z.x - z.y).abs() < 1e-12);
    }
}
