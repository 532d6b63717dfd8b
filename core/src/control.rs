//! The paper's PD inner loop, its allocation onto the working motors, and the
//! cyclic output allotment of a policy's outputs.
//!
//! Physics is honest: the PD torque is turned into thrust changes of working
//! motors (minimum-norm least squares over their torque effectiveness) and
//! then clamped to each motor's thrust range, so a failed motor contributes
//! nothing and a saturated motor cannot deliver more. The paper's simulator
//! applied the PD torque directly to the body; we do not.

use nalgebra::{Matrix3, SMatrix, Vector3};

use crate::airframe::Airframe;
use crate::frame::rotation_vector_rad;
use crate::motors::{Motor, MotorHealth, MOTOR_COUNT};

/// Gains of the PD inner loop `τ_b = kp ⊙ Rᵀq + kd ⊙ Rᵀω` (per body axis x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PdGains {
    /// Attitude gain (N·m/rad).
    pub kp: [f64; 3],
    /// Rate gain (N·m·s/rad).
    pub kd: [f64; 3],
}

impl PdGains {
    /// The paper's gains: −0.2 / −0.06 on x and y, one sixth of those on z.
    pub const PAPER: PdGains = PdGains {
        kp: [-0.2, -0.2, -0.033],
        kd: [-0.06, -0.06, -0.01],
    };

    /// These gains with the yaw terms removed: once a rotor is lost the vehicle
    /// must spin about its vertical axis, and a yaw PD term fights that.
    #[must_use]
    pub fn roll_pitch_only(self) -> PdGains {
        PdGains {
            kp: [self.kp[0], self.kp[1], 0.0],
            kd: [self.kd[0], self.kd[1], 0.0],
        }
    }
}

/// The attitude error the PD inner loop acts on.
///
/// The paper's is the rotation vector `q` of `R`: the way back to level
/// *and facing north*. Its roll/pitch part depends on the heading: a tilt
/// of 0.1 rad about the body x axis reads (0.10, 0, ·) facing north,
/// (0.08, 0.08, ·) facing east and (0.00, 0.16, ·) facing south, rotated by
/// up to 90° and scaled by up to π/2, and it flips sign where the heading
/// crosses 180°. A vehicle on three or two motors spins (12–32 rad/s), so it
/// sweeps every heading several times a second and its tilt correction
/// turns with it. [`AttitudeError::Tilt`] is the tilt alone — the smallest
/// rotation that levels the body — the same at every heading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeError {
    /// The paper's: the rotation vector of `R` (towards level and north).
    #[default]
    RotationVector,
    /// The tilt alone, no yaw part (for the roll/pitch-only PD of a
    /// vehicle that has lost a rotor and spins).
    Tilt,
}

impl AttitudeError {
    /// The name in policy metadata and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            AttitudeError::RotationVector => "rotation_vector",
            AttitudeError::Tilt => "tilt",
        }
    }

    /// The policy-metadata key that names a model's error; written only
    /// when it is not the paper's, so older models have none.
    pub const METADATA_KEY: &'static str = "pd_attitude_error";

    /// The error a model's metadata value under [`Self::METADATA_KEY`]
    /// names: none is the paper's; a value that names none is `None`.
    pub fn from_metadata(value: Option<&str>) -> Option<AttitudeError> {
        value.map_or(Some(AttitudeError::RotationVector), AttitudeError::from_name)
    }

    /// The error of `name` ([`Self::name`]), if it is one.
    pub fn from_name(name: &str) -> Option<AttitudeError> {
        [AttitudeError::RotationVector, AttitudeError::Tilt]
            .into_iter()
            .find(|e| e.name() == name)
    }

    /// This error of `r_body_to_world`, in the body frame (rad).
    pub fn body_rad(self, r_body_to_world: &Matrix3<f64>) -> Vector3<f64> {
        match self {
            AttitudeError::RotationVector => {
                r_body_to_world.transpose() * rotation_vector_rad(r_body_to_world)
            }
            AttitudeError::Tilt => tilt_vector_body_rad(r_body_to_world),
        }
    }
}

/// The smallest rotation taking world down onto the body's z axis, as a
/// rotation vector in the body frame (rad): no yaw part, and the same at
/// every heading. Upside down, about the body x axis.
pub fn tilt_vector_body_rad(r_body_to_world: &Matrix3<f64>) -> Vector3<f64> {
    let down = Vector3::z();
    let body_z_world = r_body_to_world.column(2).into_owned();
    let axis = down.cross(&body_z_world);
    let angle = down.dot(&body_z_world).clamp(-1.0, 1.0).acos();
    let axis_world = match axis.try_normalize(1e-12) {
        Some(a) => a,
        None if angle > 1.0 => r_body_to_world.column(0).into_owned(),
        None => return Vector3::zeros(),
    };
    r_body_to_world.transpose() * (axis_world * angle)
}

/// The PD torque in the body frame (N·m): `kp ⊙ e + kd ⊙ Rᵀω`, with `e` the
/// attitude error of `error` in the body frame (the paper's: `Rᵀq`, `q` the
/// rotation vector of `R`) and `ω` the world-frame angular velocity.
pub fn pd_torque_body_n_m(
    r_body_to_world: &Matrix3<f64>,
    omega_world_rad_s: &Vector3<f64>,
    gains: &PdGains,
    error: AttitudeError,
) -> Vector3<f64> {
    let q_body = error.body_rad(r_body_to_world);
    let w_body = r_body_to_world.transpose() * omega_world_rad_s;
    Vector3::from_fn(|i, _| gains.kp[i] * q_body[i] + gains.kd[i] * w_body[i])
}

/// Errors of the control path. A non-finite number never becomes a motor command.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ControlError {
    /// A NaN or infinity reached the allocation.
    #[error("non-finite {what}")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// A policy produced the wrong number of outputs for the working motors.
    #[error("policy has {outputs} outputs but {working} motors work")]
    OutputCount {
        /// Outputs given.
        outputs: usize,
        /// Working motors.
        working: usize,
    },
}

/// Maps a body torque onto thrust changes of the working motors.
///
/// Built once per motor health: the minimum-norm least-squares inverse of the
/// working motors' torque effectiveness on the chosen axes. Where the working
/// motors cannot make a torque (two opposing motors cannot roll about their
/// own diagonal), the least-squares solution delivers the reachable part.
#[derive(Debug, Clone)]
pub struct TorqueAllocator {
    health: MotorHealth,
    /// Δthrust (N) of each motor per unit torque (N·m) on x, y, z.
    pinv: SMatrix<f64, MOTOR_COUNT, 3>,
}

impl TorqueAllocator {
    /// Allocator for `health` using the torque axes marked in `axes` (x, y, z).
    pub fn new(airframe: &Airframe, health: MotorHealth, axes: [bool; 3]) -> TorqueAllocator {
        let b = airframe.effectiveness(health);
        let mut m = SMatrix::<f64, 3, MOTOR_COUNT>::zeros();
        for (axis, used) in axes.iter().enumerate() {
            if *used {
                for motor in 0..MOTOR_COUNT {
                    m[(axis, motor)] = b[axis + 1][motor];
                }
            }
        }
        // SVD pseudo-inverse of a 3×4: exact for these small, well-conditioned matrices.
        let pinv = m.pseudo_inverse(1e-12).unwrap_or_else(|_| SMatrix::zeros());
        TorqueAllocator { health, pinv }
    }

    /// The motor health this allocator was built for.
    pub fn health(&self) -> MotorHealth {
        self.health
    }

    /// Thrust changes (N) of each motor for a body torque (N·m); zero for failed motors.
    pub fn thrust_delta_n(&self, torque_body_n_m: &Vector3<f64>) -> [f64; MOTOR_COUNT] {
        let d = self.pinv * torque_body_n_m;
        let mut out = [0.0; MOTOR_COUNT];
        for m in self.health.working() {
            out[m.index()] = d[m.index()];
        }
        out
    }
}

/// Normalized motor commands in [0, 1] (thrust / max thrust), M1..M4.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCommands(pub [f64; MOTOR_COUNT]);

/// Base thrusts plus the allocated torque, clamped into each working motor's
/// range, as normalized commands. Failed motors get 0.
pub fn compose_motor_commands(
    airframe: &Airframe,
    base_thrust_n: &[f64; MOTOR_COUNT],
    torque_body_n_m: &Vector3<f64>,
    allocator: &TorqueAllocator,
) -> Result<MotorCommands, ControlError> {
    if base_thrust_n.iter().any(|f| !f.is_finite()) {
        return Err(ControlError::NonFinite { what: "base thrust" });
    }
    if torque_body_n_m.iter().any(|t| !t.is_finite()) {
        return Err(ControlError::NonFinite { what: "torque" });
    }
    let delta = allocator.thrust_delta_n(torque_body_n_m);
    let max = airframe.motor_max_thrust_n;
    let mut out = [0.0; MOTOR_COUNT];
    for m in allocator.health().working() {
        let i = m.index();
        out[i] = ((base_thrust_n[i] + delta[i]) / max).clamp(0.0, 1.0);
    }
    Ok(MotorCommands(out))
}

/// The paper's cyclic output allotment: policy output k goes to the k-th
/// working motor in ascending PX4 order (M3 failed: outputs 1, 2, 3 → M1, M2, M4).
/// Failed motors get `T::default()`.
pub fn allot<T: Copy + Default>(
    outputs: &[T],
    health: MotorHealth,
) -> Result<[T; MOTOR_COUNT], ControlError> {
    if outputs.len() != health.working_count() {
        return Err(ControlError::OutputCount {
            outputs: outputs.len(),
            working: health.working_count(),
        });
    }
    let mut out = [T::default(); MOTOR_COUNT];
    for (value, motor) in outputs.iter().zip(health.working()) {
        out[motor.index()] = *value;
    }
    Ok(out)
}

/// The inverse of [`allot`]: the working motors' values in allotment order.
pub fn gather<T: Copy>(values: &[T; MOTOR_COUNT], health: MotorHealth) -> Vec<T> {
    health.working().map(|m: Motor| values[m.index()]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn torque_of(airframe: &Airframe, thrust_n: &[f64; 4]) -> Vector3<f64> {
        let b = airframe.effectiveness(MotorHealth::ALL_WORKING);
        Vector3::from_fn(|axis, _| (0..4).map(|m| b[axis + 1][m] * thrust_n[m]).sum())
    }

    #[test]
    fn the_tilt_error_is_the_same_at_every_heading_and_the_rotation_vector_is_not() {
        let tilt = UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0);
        let mut paper = Vec::new();
        for deg in [0.0f64, 45.0, 90.0, 135.0, 170.0, -170.0] {
            let yaw = UnitQuaternion::from_euler_angles(0.0, 0.0, deg.to_radians());
            let r = *(yaw * tilt).to_rotation_matrix().matrix();
            let e = AttitudeError::Tilt.body_rad(&r);
            assert!((e - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-12, "{deg}°: {e}");
            paper.push(AttitudeError::RotationVector.body_rad(&r));
        }
        // Facing north the two agree; facing south the paper's has turned by ≈ 90°.
        assert!((paper[0] - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
        assert!(paper[4].x.abs() < 0.02 && paper[4].y > 0.14, "{}", paper[4]);
        // and it flips across 180°.
        assert!(paper[5].y < -0.14, "{}", paper[5]);
        // Level is no error; upside down is π about a horizontal body axis.
        assert_eq!(
            AttitudeError::Tilt.body_rad(&Matrix3::identity()),
            Vector3::zeros()
        );
        let flipped = *UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.7)
            .to_rotation_matrix()
            .matrix();
        let e = AttitudeError::Tilt.body_rad(&flipped);
        assert!(
            (e.norm() - std::f64::consts::PI).abs() < 1e-9 && e.z.abs() < 1e-9,
            "{e}"
        );
        for e in [AttitudeError::RotationVector, AttitudeError::Tilt] {
            assert_eq!(AttitudeError::from_name(e.name()), Some(e));
        }
        assert_eq!(AttitudeError::from_name("quaternion"), None);
        assert_eq!(
            AttitudeError::from_metadata(None),
            Some(AttitudeError::RotationVector)
        );
        assert_eq!(
            AttitudeError::from_metadata(Some("tilt")),
            Some(AttitudeError::Tilt)
        );
        assert_eq!(AttitudeError::from_metadata(Some("quaternion")), None);
    }

    #[test]
    fn pd_pushes_back_towards_level() {
        let q = UnitQuaternion::from_euler_angles(0.2, 0.0, 0.0);
        let r = *q.to_rotation_matrix().matrix();
        let t = pd_torque_body_n_m(
            &r,
            &Vector3::zeros(),
            &PdGains::PAPER,
            AttitudeError::RotationVector,
        );
        assert!(t.x < 0.0 && t.y.abs() < 1e-12);
        let t = pd_torque_body_n_m(
            &Matrix3::identity(),
            &Vector3::new(0.0, 1.0, 0.0),
            &PdGains::PAPER,
            AttitudeError::RotationVector,
        );
        assert!(t.y < 0.0);
    }

    #[test]
    fn allocated_torque_is_delivered_by_four_motors() {
        let a = Airframe::paper();
        let alloc = TorqueAllocator::new(&a, MotorHealth::ALL_WORKING, [true; 3]);
        let want = Vector3::new(0.05, -0.03, 0.01);
        let d = alloc.thrust_delta_n(&want);
        assert!((torque_of(&a, &d) - want).norm() < 1e-12);
        // Pure torque: no change of collective thrust.
        assert!(d.iter().sum::<f64>().abs() < 1e-12);
    }

    #[test]
    fn failed_motors_get_nothing() {
        let a = Airframe::paper();
        let health = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
        let alloc = TorqueAllocator::new(&a, health, [true, true, false]);
        let want = Vector3::new(0.05, -0.03, 0.0);
        let d = alloc.thrust_delta_n(&want);
        assert_eq!(d[0], 0.0);
        let got = torque_of(&a, &d);
        assert!((got.x - want.x).abs() < 1e-12 && (got.y - want.y).abs() < 1e-12);
        let c = compose_motor_commands(&a, &[1.0; 4], &want, &alloc).unwrap();
        assert_eq!(c.0[0], 0.0);
        assert!(c.0.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn commands_are_clamped_and_nan_rejected() {
        let a = Airframe::paper();
        let alloc = TorqueAllocator::new(&a, MotorHealth::ALL_WORKING, [true; 3]);
        let c = compose_motor_commands(&a, &[10.0; 4], &Vector3::new(5.0, 0.0, 0.0), &alloc).unwrap();
        assert!(c.0.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_eq!(
            compose_motor_commands(&a, &[f64::NAN; 4], &Vector3::zeros(), &alloc),
            Err(ControlError::NonFinite { what: "base thrust" })
        );
    }

    #[test]
    fn cyclic_allotment_matches_the_paper_example() {
        let health = MotorHealth::ALL_WORKING.with_failed(Motor::M3);
        assert_eq!(allot(&[1.0, 2.0, 3.0], health).unwrap(), [1.0, 2.0, 0.0, 3.0]);
        let pair = MotorHealth::ALL_WORKING
            .with_failed(Motor::M1)
            .with_failed(Motor::M2);
        assert_eq!(allot(&[7.0, 8.0], pair).unwrap(), [0.0, 0.0, 7.0, 8.0]);
        assert_eq!(gather(&[0.0, 0.0, 7.0, 8.0], pair), vec![7.0, 8.0]);
        assert!(allot(&[1.0; 4], health).is_err());
    }
}
