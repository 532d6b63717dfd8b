//! PX4's motor order, read from its control-allocation parameters: which
//! `ActuatorMotors.control` slot drives each of PropGuard's motors.
//!
//! PX4 numbers its rotors `CA_ROTOR0..`; each has a position (`_PX` forward,
//! `_PY` right, m) and a moment coefficient (`_KM`, positive for a rotor
//! turning counter-clockwise seen from above). PropGuard's motors are PX4's
//! default Quad-X ([`Motor`]); a PX4 rotor is the motor whose arm points into
//! its quadrant and turns the same way. Anything else (another airframe type,
//! a plus frame, a rotor count other than four, a spin that disagrees) is
//! refused with the parameter that says so: a wrong map would fly a healthy
//! vehicle into the ground.

use propguard_core::motors::{Motor, Spin, MOTOR_COUNT};

/// Which `ActuatorMotors.control` slot drives each motor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotorMap {
    slot: [usize; MOTOR_COUNT],
}

/// PX4's actuator configuration cannot be mapped onto the Quad-X motors.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotorMapError {
    /// A parameter was not reported.
    #[error("PX4 parameter {0} is missing")]
    Missing(String),
    /// `CA_AIRFRAME` is not a multicopter.
    #[error("CA_AIRFRAME = {0}: only a multicopter (0) can be taken over")]
    Airframe(f32),
    /// Not four rotors.
    #[error("CA_ROTOR_COUNT = {0}: PropGuard flies four rotors")]
    RotorCount(f32),
    /// A rotor on an axis, not in a quadrant (a plus frame).
    #[error(
        "CA_ROTOR{rotor}_PX/PY = {px}, {py}: the rotor is not on a diagonal (a plus frame is not supported)"
    )]
    NotDiagonal {
        /// PX4 rotor index.
        rotor: usize,
        /// Forward position (m).
        px: f32,
        /// Right position (m).
        py: f32,
    },
    /// Two rotors in the same quadrant.
    #[error("CA_ROTOR{rotor}: a second rotor where {motor} already is")]
    Duplicate {
        /// PX4 rotor index.
        rotor: usize,
        /// The motor of that quadrant.
        motor: Motor,
    },
    /// The spin disagrees with the Quad-X layout.
    #[error("CA_ROTOR{rotor}_KM = {km}: {motor} turns {expected} seen from above in the Quad-X layout")]
    Spin {
        /// PX4 rotor index.
        rotor: usize,
        /// Moment coefficient.
        km: f32,
        /// The motor of that quadrant.
        motor: Motor,
        /// Its spin.
        expected: &'static str,
    },
}

impl MotorMap {
    /// PX4's default Quad-X: rotor n drives motor M(n+1).
    pub const QUAD_X: MotorMap = MotorMap { slot: [0, 1, 2, 3] };

    /// The map from PX4's parameters (`param(name)`: the value PX4 reported).
    pub fn from_params(param: impl Fn(&str) -> Option<f32>) -> Result<MotorMap, MotorMapError> {
        let get = |name: String| param(&name).ok_or(MotorMapError::Missing(name));
        let airframe = get("CA_AIRFRAME".into())?;
        if airframe != 0.0 {
            return Err(MotorMapError::Airframe(airframe));
        }
        let count = get("CA_ROTOR_COUNT".into())?;
        if count != MOTOR_COUNT as f32 {
            return Err(MotorMapError::RotorCount(count));
        }
        let mut slot = [None; MOTOR_COUNT];
        for rotor in 0..MOTOR_COUNT {
            let px = get(format!("CA_ROTOR{rotor}_PX"))?;
            let py = get(format!("CA_ROTOR{rotor}_PY"))?;
            let km = get(format!("CA_ROTOR{rotor}_KM"))?;
            // On a diagonal: neither coordinate near zero against the other.
            let small = 0.2 * px.abs().max(py.abs());
            let diagonal = px.is_finite() && py.is_finite() && px.abs() > small && py.abs() > small;
            if !diagonal {
                return Err(MotorMapError::NotDiagonal { rotor, px, py });
            }
            let motor = Motor::ALL
                .into_iter()
                .find(|m| {
                    let [f, r] = m.arm_direction();
                    f.signum() == f64::from(px.signum()) && r.signum() == f64::from(py.signum())
                })
                .ok_or(MotorMapError::NotDiagonal { rotor, px, py })?;
            let turns_ccw = km > 0.0;
            if turns_ccw != (motor.spin() == Spin::Ccw) || km == 0.0 || !km.is_finite() {
                let expected = match motor.spin() {
                    Spin::Ccw => "counter-clockwise",
                    Spin::Cw => "clockwise",
                };
                return Err(MotorMapError::Spin {
                    rotor,
                    km,
                    motor,
                    expected,
                });
            }
            if slot[motor.index()].is_some() {
                return Err(MotorMapError::Duplicate { rotor, motor });
            }
            slot[motor.index()] = Some(rotor);
        }
        // Four rotors, four distinct quadrants: every motor has its slot.
        let slot = slot.map(|s| s.unwrap_or_default());
        Ok(MotorMap { slot })
    }

    /// The `ActuatorMotors.control` slot of `motor`.
    pub fn slot(&self, motor: Motor) -> usize {
        self.slot[motor.index()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PX4's Quad-X (airframes 4001_quad_x and 10040_sihsim_quadx; rotors
    /// 0 and 1 keep the parameter default KM 0.05).
    fn quad_x(name: &str) -> Option<f32> {
        let rotor = |i: usize| -> [f32; 3] {
            [
                [1.0, 1.0, 0.05],
                [-1.0, -1.0, 0.05],
                [1.0, -1.0, -0.05],
                [-1.0, 1.0, -0.05],
            ][i]
        };
        Some(match name {
            "CA_AIRFRAME" => 0.0,
            "CA_ROTOR_COUNT" => 4.0,
            _ => {
                let rest = name.strip_prefix("CA_ROTOR")?;
                let (i, field) = rest.split_once('_')?;
                let r = rotor(i.parse().ok()?);
                match field {
                    "PX" => r[0],
                    "PY" => r[1],
                    "KM" => r[2],
                    _ => return None,
                }
            }
        })
    }

    #[test]
    fn px4_quad_x_maps_rotor_n_to_motor_n_plus_one() {
        assert_eq!(MotorMap::from_params(quad_x), Ok(MotorMap::QUAD_X));
    }

    #[test]
    fn rotors_listed_in_another_order_are_mapped_by_position_and_spin() {
        // Rotor 0 is front left (CW), rotor 2 front right (CCW).
        let swapped = |name: &str| {
            let name = name
                .replace("ROTOR0", "ROTORx")
                .replace("ROTOR2", "ROTOR0")
                .replace("ROTORx", "ROTOR2");
            quad_x(&name)
        };
        let map = MotorMap::from_params(swapped).unwrap();
        assert_eq!(map.slot(Motor::M1), 2);
        assert_eq!(map.slot(Motor::M3), 0);
        assert_eq!(map.slot(Motor::M2), 1);
        assert_eq!(map.slot(Motor::M4), 3);
    }

    #[test]
    fn what_cannot_be_mapped_is_refused_by_parameter() {
        let with =
            |key: &'static str, v: f32| move |name: &str| if name == key { Some(v) } else { quad_x(name) };
        assert_eq!(
            MotorMap::from_params(with("CA_AIRFRAME", 1.0)),
            Err(MotorMapError::Airframe(1.0))
        );
        assert_eq!(
            MotorMap::from_params(with("CA_ROTOR_COUNT", 6.0)),
            Err(MotorMapError::RotorCount(6.0))
        );
        assert!(matches!(
            MotorMap::from_params(with("CA_ROTOR1_PY", 0.0)),
            Err(MotorMapError::NotDiagonal { rotor: 1, .. })
        ));
        assert!(matches!(
            MotorMap::from_params(with("CA_ROTOR3_KM", 0.05)),
            Err(MotorMapError::Spin { rotor: 3, .. })
        ));
        // Rotor 1 moved to the front right, where rotor 0 is: spin agrees, quadrant taken.
        let dup = |name: &str| match name {
            "CA_ROTOR1_PX" => Some(0.9),
            "CA_ROTOR1_PY" => Some(1.1),
            _ => quad_x(name),
        };
        assert!(matches!(
            MotorMap::from_params(dup),
            Err(MotorMapError::Duplicate {
                rotor: 1,
                motor: Motor::M1
            })
        ));
        let missing = |name: &str| {
            if name == "CA_ROTOR2_KM" {
                None
            } else {
                quad_x(name)
            }
        };
        let err = MotorMap::from_params(missing).unwrap_err();
        assert_eq!(err.to_string(), "PX4 parameter CA_ROTOR2_KM is missing");
    }
}
