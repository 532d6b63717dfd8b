//! The airframe's symmetries, so that one 3-motor and one 2-motor policy
//! serve every failure case.
//!
//! A PX4 Quad-X with its spin directions is mapped onto itself by four
//! transformations of the whole scene (body and world together; gravity
//! along z is unchanged by each): the identity, a half turn about z
//! (M1↔M2, M3↔M4), and the reflections y → −y (M1↔M3, M2↔M4) and x → −x
//! (M1↔M4, M2↔M3). A reflection reverses every rotor's spin, which is why
//! it swaps a CCW motor with a CW one. Vectors transform as `W·v`; angular
//! velocity is a pseudo-vector and transforms as `det(W)·W·ω`; the attitude
//! as `W·R·Wᵀ`.
//!
//! A policy trained for the canonical failure (M1, or the pair M1+M2) flies
//! failure `k` by seeing the scene through the symmetry that maps `k` onto
//! the canonical motor, and by sending its outputs for virtual motor `j` to
//! real motor `perm[j]`.

use nalgebra::{Matrix3, Vector3};

use crate::motors::{Motor, MotorHealth, MOTOR_COUNT};
use crate::observation::{ObservationV1, V1_ANGULAR_VELOCITY, V1_POSITION_ERROR, V1_ROTATION, V1_VELOCITY};

/// One symmetry of the Quad-X.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Symmetry {
    /// Diagonal of `W` (each ±1).
    w: [f64; 3],
    /// `perm[j]` = the real motor that plays virtual motor `j` (zero-based).
    perm: [Motor; MOTOR_COUNT],
}

impl Symmetry {
    /// Do nothing.
    pub const IDENTITY: Symmetry = Symmetry {
        w: [1.0, 1.0, 1.0],
        perm: [Motor::M1, Motor::M2, Motor::M3, Motor::M4],
    };
    /// Half turn about z.
    pub const HALF_TURN: Symmetry = Symmetry {
        w: [-1.0, -1.0, 1.0],
        perm: [Motor::M2, Motor::M1, Motor::M4, Motor::M3],
    };
    /// Reflection y → −y.
    pub const MIRROR_Y: Symmetry = Symmetry {
        w: [1.0, -1.0, 1.0],
        perm: [Motor::M3, Motor::M4, Motor::M1, Motor::M2],
    };
    /// Reflection x → −x.
    pub const MIRROR_X: Symmetry = Symmetry {
        w: [-1.0, 1.0, 1.0],
        perm: [Motor::M4, Motor::M3, Motor::M2, Motor::M1],
    };
    /// All four.
    pub const ALL: [Symmetry; 4] = [Self::IDENTITY, Self::HALF_TURN, Self::MIRROR_Y, Self::MIRROR_X];

    /// The symmetry under which the real `health` looks like `canonical`
    /// (e.g. M3 failed → canonical M1 failed), if there is one.
    pub fn to_canonical(health: MotorHealth, canonical: MotorHealth) -> Option<Symmetry> {
        Self::ALL
            .into_iter()
            .find(|s| s.virtual_health(health) == canonical)
    }

    /// How the real `health` looks in the virtual frame.
    pub fn virtual_health(&self, health: MotorHealth) -> MotorHealth {
        let mut h = MotorHealth::ALL_WORKING;
        for j in Motor::ALL {
            if !health.is_working(self.perm[j.index()]) {
                h = h.with_failed(j);
            }
        }
        h
    }

    /// The real motor playing virtual motor `j`.
    pub fn real_motor(&self, j: Motor) -> Motor {
        self.perm[j.index()]
    }

    fn det(&self) -> f64 {
        self.w.iter().product()
    }

    /// `W` as a matrix.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::from(self.w))
    }

    /// A real observation as seen in the virtual frame.
    pub fn observation(&self, o: &ObservationV1) -> ObservationV1 {
        let w = self.matrix();
        let r = w * o.rotation() * w;
        let mut out = o.0;
        for row in 0..3 {
            for col in 0..3 {
                out[V1_ROTATION + 3 * row + col] = r[(row, col)];
            }
        }
        for i in 0..3 {
            out[V1_POSITION_ERROR + i] *= self.w[i];
            out[V1_VELOCITY + i] *= self.w[i];
            out[V1_ANGULAR_VELOCITY + i] *= self.det() * self.w[i];
        }
        ObservationV1(out)
    }

    /// Per-motor values of the virtual vehicle, sent to the real motors.
    pub fn to_real<T: Copy + Default>(&self, virtual_values: &[T; MOTOR_COUNT]) -> [T; MOTOR_COUNT] {
        let mut out = [T::default(); MOTOR_COUNT];
        for j in Motor::ALL {
            out[self.real_motor(j).index()] = virtual_values[j.index()];
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::airframe::Airframe;

    #[test]
    fn each_symmetry_maps_the_airframe_onto_itself_spins_included() {
        let a = Airframe::paper();
        for s in Symmetry::ALL {
            let w = s.matrix();
            for j in Motor::ALL {
                let real = s.real_motor(j);
                let p = Vector3::from(a.motor_position_body_m(real));
                let want = Vector3::from(a.motor_position_body_m(j));
                assert!((w * p - want).norm() < 1e-12, "{s:?} {j}");
                // Torque per thrust is a pseudo-vector.
                let t = Vector3::from(a.torque_per_thrust(real));
                let want = Vector3::from(a.torque_per_thrust(j));
                assert!((w * t * s.det() - want).norm() < 1e-12, "{s:?} {j} torque");
            }
        }
    }

    #[test]
    fn every_single_and_opposing_failure_has_a_canonical_view() {
        let m1 = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
        for m in Motor::ALL {
            let s = Symmetry::to_canonical(MotorHealth::ALL_WORKING.with_failed(m), m1).unwrap();
            assert_eq!(s.real_motor(Motor::M1), m);
        }
        let pair = m1.with_failed(Motor::M2);
        let other = MotorHealth::ALL_WORKING
            .with_failed(Motor::M3)
            .with_failed(Motor::M4);
        assert!(Symmetry::to_canonical(other, pair).is_some());
        // Adjacent pairs are not served (and are not controllable in the literature).
        let adjacent = MotorHealth::ALL_WORKING
            .with_failed(Motor::M1)
            .with_failed(Motor::M3);
        assert!(Symmetry::to_canonical(adjacent, pair).is_none());
    }

    #[test]
    fn transforming_twice_is_the_identity() {
        let r = nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0);
        let o = ObservationV1::new(
            r.to_rotation_matrix().matrix(),
            &Vector3::new(1.0, 2.0, 3.0),
            &Vector3::zeros(),
            &Vector3::new(-1.0, 0.5, 0.2),
            &Vector3::new(0.1, 0.2, 0.3),
        );
        for s in Symmetry::ALL {
            let back = s.observation(&s.observation(&o));
            for (a, b) in back.0.iter().zip(o.0.iter()) {
                assert!((a - b).abs() < 1e-12);
            }
        }
    }
}
