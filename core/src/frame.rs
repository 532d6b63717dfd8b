//! Frame conventions: world NED, body FRD (the same as MAVLink, so nothing is
//! converted at the link), rotation `R` maps body → world vectors.
//!
//! Gravity points along +z (down) in the world frame. Thrust points along −z
//! (up) in the body frame.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Standard gravity (m/s²).
pub const GRAVITY_M_S2: f64 = 9.80665;

/// Body → world rotation as a unit quaternion (w, x, y, z), MAVLink's `q`.
pub type AttitudeBodyToWorld = UnitQuaternion<f64>;

/// Angle between the body's down axis and the world's down axis (rad):
/// 0 level, π upside down.
pub fn tilt_rad(r_body_to_world: &Matrix3<f64>) -> f64 {
    // The body z axis in world coordinates is the third column of R.
    r_body_to_world[(2, 2)].clamp(-1.0, 1.0).acos()
}

/// Rotation vector (axis × angle, rad) of `R`, expressed in the world frame.
/// It is also the same vector in the body frame, since the axis is fixed by `R`.
pub fn rotation_vector_rad(r_body_to_world: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_matrix(r_body_to_world);
    q.scaled_axis()
}

/// Yaw (rad, about world down, positive clockwise seen from above) of a body → world rotation.
pub fn yaw_rad(q: &AttitudeBodyToWorld) -> f64 {
    q.euler_angles().2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_is_zero_tilt_and_inverted_is_pi() {
        assert!(tilt_rad(&Matrix3::identity()).abs() < 1e-12);
        let inverted = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        assert!((tilt_rad(inverted.to_rotation_matrix().matrix()) - std::f64::consts::PI).abs() < 1e-9);
    }

    #[test]
    fn rotation_vector_of_pure_roll() {
        let q = UnitQuaternion::from_euler_angles(0.3, 0.0, 0.0);
        let v = rotation_vector_rad(q.to_rotation_matrix().matrix());
        assert!((v - Vector3::new(0.3, 0.0, 0.0)).norm() < 1e-12);
    }
}
