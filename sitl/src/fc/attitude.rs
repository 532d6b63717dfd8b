//! Attitude controller: attitude setpoint (quaternion) → body-rate setpoint.
//!
//! A port of PX4's `AttitudeControl::update` (Brescianini, Hehn, D'Andrea,
//! "Nonlinear quadrocopter attitude control", ETH 2013): the error is the
//! quaternion `q⁻¹·q_sp`, and the rate setpoint is `2·sign(w)·imag ⊙ kp`.
//! Roll and pitch have priority over yaw: the setpoint is first reduced to the
//! shortest rotation that aligns the thrust axis ("reduced attitude"), and
//! only the fraction [`Gains::yaw_weight`] of the remaining rotation about
//! the thrust axis is added back (the yaw gain is divided by the weight, so
//! that small yaw errors still see `kp_att_yaw_1_s`). A yaw-rate
//! feed-forward (world z) is added, and each axis is limited.
//!
//! Also here: [`attitude_from_thrust`], PX4's `bodyzToAttitude`, which turns
//! a thrust direction and a heading into the attitude setpoint.
//!
//! Quaternions map body (FRD) → world (NED). The controller is stateless.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::gains::Gains;

/// What the attitude loop is asked to track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSetpoint {
    /// Desired attitude, body → world.
    pub attitude: UnitQuaternion<f64>,
    /// Heading rate feed-forward about world down (rad/s).
    pub yaw_rate_ff_rad_s: f64,
}

/// Body-rate setpoint (rad/s, FRD) that turns `attitude` into `sp.attitude`.
pub fn rate_setpoint(g: &Gains, attitude: &UnitQuaternion<f64>, sp: &AttitudeSetpoint) -> Vector3<f64> {
    let q = attitude;
    let qd = sp.attitude;
    let e_z = q * Vector3::z();
    let e_z_d = qd * Vector3::z();

    // Reduced attitude: tilt q's thrust axis onto the desired one by the shortest rotation.
    let yaw_w = g.yaw_weight.clamp(0.0, 1.0);
    let qd = match UnitQuaternion::rotation_between(&e_z, &e_z_d) {
        Some(tilt) => {
            let qd_red = tilt * q;
            // Remaining rotation about the thrust axis, weighted by yaw_w.
            let mut q_mix = (qd_red.inverse() * qd).into_inner();
            if q_mix.w < 0.0 {
                q_mix = -q_mix;
            }
            let w = q_mix.w.clamp(-1.0, 1.0);
            let z = q_mix.k.clamp(-1.0, 1.0);
            let partial = Quaternion::new((yaw_w * w.acos()).cos(), 0.0, 0.0, (yaw_w * z.asin()).sin());
            qd_red * UnitQuaternion::new_normalize(partial)
        }
        // Thrust axes opposite: the full rotation has no yaw part to weigh.
        None => qd,
    };

    let mut qe = (q.inverse() * qd).into_inner();
    if qe.w < 0.0 {
        qe = -qe;
    }
    let eq = qe.imag() * 2.0;
    // The yaw weight shrank the yaw part of the error: undo that in the gain (as PX4).
    let kp_yaw = if yaw_w > 1e-4 {
        g.kp_att_yaw_1_s / yaw_w
    } else {
        g.kp_att_yaw_1_s
    };
    let kp = Vector3::new(g.kp_att_rp_1_s, g.kp_att_rp_1_s, kp_yaw);
    let mut rate = eq.component_mul(&kp);
    // Heading-rate feed-forward: world z expressed in the body frame.
    rate += q.inverse() * Vector3::z() * sp.yaw_rate_ff_rad_s;
    let lim = Vector3::new(g.max_rate_rp_rad_s, g.max_rate_rp_rad_s, g.max_rate_yaw_rad_s);
    Vector3::from_fn(|i, _| {
        if rate[i].is_finite() {
            rate[i].clamp(-lim[i], lim[i])
        } else {
            0.0
        }
    })
}

/// PX4's `bodyzToAttitude`: the attitude whose body z axis (down) is `body_z_world`
/// and whose nose points along `yaw_rad` as far as the tilt allows.
/// A zero or non-finite vector gives a level attitude.
pub fn attitude_from_thrust(body_z_world: &Vector3<f64>, yaw_rad: f64) -> UnitQuaternion<f64> {
    let mut z = *body_z_world;
    if z.iter().any(|v| !v.is_finite()) || z.norm_squared() <= f64::EPSILON {
        z = Vector3::z();
    }
    let z = z.normalize();
    let y_c = Vector3::new(-yaw_rad.sin(), yaw_rad.cos(), 0.0);
    let mut x = y_c.cross(&z);
    if z.z < 0.0 {
        x = -x;
    }
    if z.z.abs() < 1e-6 || x.norm_squared() < f64::EPSILON {
        x = Vector3::z();
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use propguard_core::Airframe;

    fn gains() -> Gains {
        Gains::for_airframe(&Airframe::paper())
    }

    fn sp(q: UnitQuaternion<f64>) -> AttitudeSetpoint {
        AttitudeSetpoint {
            attitude: q,
            yaw_rate_ff_rad_s: 0.0,
        }
    }

    #[test]
    fn no_error_no_rate() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 1.0);
        assert!(rate_setpoint(&gains(), &q, &sp(q)).norm() < 1e-12);
    }

    #[test]
    fn small_errors_give_proportional_rates_with_the_right_sign() {
        let g = gains();
        let level = UnitQuaternion::identity();
        let r = rate_setpoint(&g, &level, &sp(UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0)));
        assert!(
            (r.x - g.kp_att_rp_1_s * 0.1).abs() < 1e-3 && r.y.abs() < 1e-9,
            "{r}"
        );
        let r = rate_setpoint(&g, &level, &sp(UnitQuaternion::from_euler_angles(0.0, 0.0, -0.1)));
        assert!(
            (r.z + g.kp_att_yaw_1_s * 0.1).abs() < 1e-3 && r.x.abs() < 1e-9,
            "{r}"
        );
    }

    #[test]
    fn roll_pitch_error_takes_priority_over_yaw() {
        let g = gains();
        let level = UnitQuaternion::identity();
        let target = UnitQuaternion::from_euler_angles(0.3, 0.0, 1.5);
        let r = rate_setpoint(&g, &level, &sp(target));
        // A large heading error does not steal the tilt correction.
        let tilt_only = rate_setpoint(&g, &level, &sp(UnitQuaternion::from_euler_angles(0.3, 0.0, 0.0)));
        let tilt_rate = (r.x.powi(2) + r.y.powi(2)).sqrt();
        assert!(
            (tilt_rate - tilt_only.x).abs() < 0.05 * tilt_only.x,
            "{r} vs {tilt_only}"
        );
    }

    #[test]
    fn upside_down_still_gives_a_bounded_finite_rate() {
        let g = gains();
        let inverted = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let r = rate_setpoint(&g, &inverted, &sp(UnitQuaternion::identity()));
        assert!(r.iter().all(|v| v.is_finite()) && r.x.abs() > 1.0 && r.x.abs() <= g.max_rate_rp_rad_s);
    }

    #[test]
    fn thrust_direction_and_heading_make_the_attitude() {
        let q = attitude_from_thrust(&Vector3::z(), 0.7);
        assert!((q.euler_angles().2 - 0.7).abs() < 1e-12);
        assert!(q.euler_angles().0.abs() < 1e-12 && q.euler_angles().1.abs() < 1e-12);
        // Thrust tilted forward (body z leans back): nose down, pitch negative.
        let z = Vector3::new(-0.2, 0.0, 1.0);
        let q = attitude_from_thrust(&z, 0.0);
        assert!(((q * Vector3::z()) - z.normalize()).norm() < 1e-12);
        assert!(q.euler_angles().1 < 0.0);
        let q = attitude_from_thrust(&Vector3::new(f64::NAN, 0.0, 0.0), 0.0);
        assert!(q.angle() < 1e-12);
    }
}
