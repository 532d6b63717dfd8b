//! Model input layouts, versioned. The layout id travels in every ONNX
//! model's metadata and is checked when a model is loaded.
//!
//! Layout v1 is the paper's 18 numbers, all in the world (NED) frame:
//! `R` row-major (9), position error `p − p_target` (3, m), velocity (3, m/s),
//! angular velocity in the world frame `R·ω_body` (3, rad/s).

use nalgebra::{Matrix3, Vector3};

/// Identifier of layout v1 in model metadata.
pub const LAYOUT_V1_ID: &str = "v1";
/// Number of values in layout v1.
pub const LAYOUT_V1_LEN: usize = 18;

/// Index of the first element of `R` (row-major) in layout v1.
pub const V1_ROTATION: usize = 0;
/// Index of the first element of the position error in layout v1.
pub const V1_POSITION_ERROR: usize = 9;
/// Index of the first element of the velocity in layout v1.
pub const V1_VELOCITY: usize = 12;
/// Index of the first element of the world-frame angular velocity in layout v1.
pub const V1_ANGULAR_VELOCITY: usize = 15;

/// The paper's 18-number observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationV1(pub [f64; LAYOUT_V1_LEN]);

impl ObservationV1 {
    /// Build from the vehicle state.
    ///
    /// `r_body_to_world` maps body → world; `omega_body_rad_s` is the FRD body rate
    /// (MAVLink's rollspeed, pitchspeed, yawspeed).
    pub fn new(
        r_body_to_world: &Matrix3<f64>,
        position_ned_m: &Vector3<f64>,
        target_ned_m: &Vector3<f64>,
        velocity_ned_m_s: &Vector3<f64>,
        omega_body_rad_s: &Vector3<f64>,
    ) -> ObservationV1 {
        let mut o = [0.0; LAYOUT_V1_LEN];
        for row in 0..3 {
            for col in 0..3 {
                o[V1_ROTATION + 3 * row + col] = r_body_to_world[(row, col)];
            }
        }
        let err = position_ned_m - target_ned_m;
        let omega_world = r_body_to_world * omega_body_rad_s;
        o[V1_POSITION_ERROR..V1_POSITION_ERROR + 3].copy_from_slice(err.as_slice());
        o[V1_VELOCITY..V1_VELOCITY + 3].copy_from_slice(velocity_ned_m_s.as_slice());
        o[V1_ANGULAR_VELOCITY..V1_ANGULAR_VELOCITY + 3].copy_from_slice(omega_world.as_slice());
        ObservationV1(o)
    }

    /// This observation with each axis of the position error clamped to
    /// ±`max_m`: a far target (take-off, a long step) is approached at the edge
    /// of the states a policy was trained on instead of beyond them.
    #[must_use]
    pub fn with_position_error_clamped(mut self, max_m: f64) -> ObservationV1 {
        for v in &mut self.0[V1_POSITION_ERROR..V1_POSITION_ERROR + 3] {
            *v = v.clamp(-max_m, max_m);
        }
        self
    }

    /// `R` (body → world).
    pub fn rotation(&self) -> Matrix3<f64> {
        Matrix3::from_row_slice(&self.0[V1_ROTATION..V1_ROTATION + 9])
    }

    /// Position error `p − p_target` (NED, m).
    pub fn position_error_ned_m(&self) -> Vector3<f64> {
        Vector3::from_column_slice(&self.0[V1_POSITION_ERROR..V1_POSITION_ERROR + 3])
    }

    /// Velocity (NED, m/s).
    pub fn velocity_ned_m_s(&self) -> Vector3<f64> {
        Vector3::from_column_slice(&self.0[V1_VELOCITY..V1_VELOCITY + 3])
    }

    /// Angular velocity in the world frame (rad/s).
    pub fn angular_velocity_world_rad_s(&self) -> Vector3<f64> {
        Vector3::from_column_slice(&self.0[V1_ANGULAR_VELOCITY..V1_ANGULAR_VELOCITY + 3])
    }

    /// Whether every value is finite: a non-finite observation must never reach a model.
    pub fn is_finite(&self) -> bool {
        self.0.iter().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn layout_v1_is_the_papers_order() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3);
        let r = *q.to_rotation_matrix().matrix();
        let p = Vector3::new(1.0, 2.0, -3.0);
        let t = Vector3::new(0.5, 0.5, -5.0);
        let v = Vector3::new(0.1, 0.2, 0.3);
        let w = Vector3::new(0.4, 0.5, 0.6);
        let o = ObservationV1::new(&r, &p, &t, &v, &w);
        assert_eq!(o.0[1], r[(0, 1)]);
        assert_eq!(o.0[3], r[(1, 0)]);
        assert_eq!(o.rotation(), r);
        assert_eq!(o.position_error_ned_m(), p - t);
        assert_eq!(o.velocity_ned_m_s(), v);
        assert!((o.angular_velocity_world_rad_s() - r * w).norm() < 1e-15);
        assert!(o.is_finite());
    }
}
