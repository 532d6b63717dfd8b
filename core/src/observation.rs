//! Model input layouts, versioned. The layout id travels in every ONNX
//! model's metadata and is checked when a model is loaded.
//!
//! Layout v1 is the paper's 18 numbers, all in the world (NED) frame:
//! `R` row-major (9), position error `p − p_target` (3, m), velocity (3, m/s),
//! angular velocity in the world frame `R·ω_body` (3, rad/s).
//!
//! Layout v1h is v1 followed by the policy's own recent past, newest
//! first: for each of the last `history_steps` steps, the angular velocity
//! it was shown then (3, as in v1) and the action it gave (one value per
//! working motor). A memoryless policy cannot tell which vehicle it flies;
//! the response of the body rates to its own recent actions tells it (the
//! inertia ratios, the motor lag and the command latency of the vehicle
//! envelope). Everything is in the policy's own frame (after the airframe
//! symmetry), so one history serves every symmetric case. [`PolicyMemory`]
//! keeps it; training and the daemon fill it by the same rule.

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

/// Identifier of layout v1h (v1 and a history) in model metadata.
pub const LAYOUT_V1H_ID: &str = "v1h";
/// Metadata key of the number of past steps in a v1h input.
pub const HISTORY_STEPS_KEY: &str = "history_steps";
/// Most past steps a v1h input may hold.
pub const MAX_HISTORY_STEPS: usize = 16;

/// Length of a policy input of `history_steps` past steps for `motors` working motors.
pub fn input_len(history_steps: usize, motors: usize) -> usize {
    LAYOUT_V1_LEN + history_steps * (3 + motors)
}

/// The past steps a model's `history_steps` metadata value names: none is
/// 0 (layout v1); a value that is not a count up to [`MAX_HISTORY_STEPS`] is `None`.
pub fn history_steps_from_metadata(value: Option<&str>) -> Option<usize> {
    match value {
        None => Some(0),
        Some(v) => v.parse::<usize>().ok().filter(|h| *h <= MAX_HISTORY_STEPS),
    }
}

/// The layout id of an input with `history_steps` past steps.
pub fn layout_id(history_steps: usize) -> &'static str {
    if history_steps == 0 {
        LAYOUT_V1_ID
    } else {
        LAYOUT_V1H_ID
    }
}

/// A policy's memory of its own recent inputs and actions (layout v1h).
///
/// The first input after [`PolicyMemory::clear`] (an engagement, an
/// episode) shows the past as that input's angular velocity and zero
/// actions: the hover command, which a delayed command path starts with.
/// With `history_steps` 0 it holds nothing and the input is v1.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyMemory {
    steps: usize,
    motors: usize,
    /// Newest first: `steps` × (rate 3, action `motors`).
    past: Vec<f32>,
    filled: bool,
    /// The angular velocity of the input last built, kept until its action is recorded.
    pending_rate: [f32; 3],
}

impl PolicyMemory {
    /// An empty memory of `steps` past steps for `motors` working motors.
    pub fn new(steps: usize, motors: usize) -> PolicyMemory {
        PolicyMemory {
            steps,
            motors,
            past: vec![0.0; steps * (3 + motors)],
            filled: false,
            pending_rate: [0.0; 3],
        }
    }

    /// Length of the inputs it builds.
    pub fn input_len(&self) -> usize {
        input_len(self.steps, self.motors)
    }

    /// Forget the past (a new engagement or episode).
    pub fn clear(&mut self) {
        self.filled = false;
    }

    /// The input for the layout-v1 values `v1` (as the policy sees them):
    /// `v1` then the past, written into `out`.
    ///
    /// # Panics
    /// If `out.len()` is not [`Self::input_len`] (a caller's bug: the policy
    /// step and the training environment size it from the memory itself).
    pub fn input(&mut self, v1: &[f32; LAYOUT_V1_LEN], out: &mut [f32]) {
        let rate = [
            v1[V1_ANGULAR_VELOCITY],
            v1[V1_ANGULAR_VELOCITY + 1],
            v1[V1_ANGULAR_VELOCITY + 2],
        ];
        if !self.filled && self.steps > 0 {
            let width = 3 + self.motors;
            for slot in self.past.chunks_mut(width) {
                slot[..3].copy_from_slice(&rate);
                slot[3..].fill(0.0);
            }
            self.filled = true;
        }
        out[..LAYOUT_V1_LEN].copy_from_slice(v1);
        out[LAYOUT_V1_LEN..].copy_from_slice(&self.past);
        self.pending_rate = rate;
    }

    /// The action given for the input last built: it becomes the newest past step.
    pub fn record(&mut self, action: &[f32]) {
        if self.steps == 0 {
            return;
        }
        let width = 3 + self.motors;
        self.past.copy_within(0..(self.steps - 1) * width, width);
        self.past[..3].copy_from_slice(&self.pending_rate);
        for (dst, src) in self.past[3..width].iter_mut().zip(action) {
            *dst = *src;
        }
    }
}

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

    #[test]
    fn the_memory_shows_the_newest_past_first_and_starts_from_the_first_input() {
        let mut m = PolicyMemory::new(2, 3);
        assert_eq!(m.input_len(), 18 + 2 * 6);
        let v1 = |w: f32| {
            let mut v = [0.5f32; LAYOUT_V1_LEN];
            v[V1_ANGULAR_VELOCITY..V1_ANGULAR_VELOCITY + 3].copy_from_slice(&[w, 2.0 * w, 3.0 * w]);
            v
        };
        let mut out = vec![0.0; m.input_len()];
        m.input(&v1(1.0), &mut out);
        assert_eq!(&out[..18], &v1(1.0));
        assert_eq!(
            &out[18..],
            &[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
        );
        m.record(&[0.1, 0.2, 0.3]);
        m.input(&v1(4.0), &mut out);
        assert_eq!(
            &out[18..],
            &[1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
        );
        m.record(&[0.4, 0.5, 0.6]);
        m.input(&v1(7.0), &mut out);
        assert_eq!(
            &out[18..],
            &[4.0, 8.0, 12.0, 0.4, 0.5, 0.6, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3]
        );
        m.clear();
        m.input(&v1(9.0), &mut out);
        assert_eq!(&out[18..21], &[9.0, 18.0, 27.0]);
        assert_eq!(&out[21..24], &[0.0, 0.0, 0.0]);
        let mut none = PolicyMemory::new(0, 3);
        let mut out = vec![0.0; none.input_len()];
        none.input(&v1(1.0), &mut out);
        none.record(&[1.0, 1.0, 1.0]);
        assert_eq!(out, v1(1.0));
        assert_eq!(history_steps_from_metadata(None), Some(0));
        assert_eq!(history_steps_from_metadata(Some("4")), Some(4));
        assert_eq!(history_steps_from_metadata(Some("17")), None);
        assert_eq!(history_steps_from_metadata(Some("x")), None);
        assert_eq!(layout_id(0), LAYOUT_V1_ID);
        assert_eq!(layout_id(2), LAYOUT_V1H_ID);
    }
}
