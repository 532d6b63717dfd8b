//! PX4 Quad-X motor numbering, spin directions, opposing pairs and which
//! motors work.
//!
//! ```text
//!        front (+x body)
//!   M3 (CW)      M1 (CCW)
//!          \    /
//!           \  /
//!           /  \
//!          /    \
//!   M2 (CCW)     M4 (CW)        +y body = right
//! ```
//! Spin is seen from above. A rotor spinning counter-clockwise seen from
//! above pushes the body clockwise seen from above, which is +yaw about the
//! FRD body z (down) axis: M1 and M2 make +yaw torque, M3 and M4 −yaw.

use std::fmt;

/// Number of motors of a quadrotor.
pub const MOTOR_COUNT: usize = 4;

/// A motor of the PX4 Quad-X layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub enum Motor {
    /// Front right, counter-clockwise.
    M1,
    /// Rear left, counter-clockwise.
    M2,
    /// Front left, clockwise.
    M3,
    /// Rear right, clockwise.
    M4,
}

/// Rotor spin direction seen from above.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Spin {
    /// Counter-clockwise seen from above (angular velocity points up, −z body).
    Ccw,
    /// Clockwise seen from above (angular velocity points down, +z body).
    Cw,
}

impl Spin {
    /// Sign of the rotor's angular velocity along the body z (down) axis:
    /// −1 for CCW. The rotor's drag reaction on the body has the opposite sign
    /// (a CCW rotor yaws the body +).
    pub fn z_sign(self) -> f64 {
        match self {
            Spin::Ccw => -1.0,
            Spin::Cw => 1.0,
        }
    }
}

/// The two opposing (diagonal) pairs that can be lost while the vehicle stays controllable.
pub const OPPOSING_PAIRS: [(Motor, Motor); 2] = [(Motor::M1, Motor::M2), (Motor::M3, Motor::M4)];

impl Motor {
    /// All motors in PX4 order.
    pub const ALL: [Motor; MOTOR_COUNT] = [Motor::M1, Motor::M2, Motor::M3, Motor::M4];

    /// Zero-based index (M1 → 0).
    pub fn index(self) -> usize {
        self as usize
    }

    /// One-based PX4 motor number (M1 → 1).
    pub fn number(self) -> u8 {
        self as u8 + 1
    }

    /// The motor with a one-based PX4 number.
    pub fn from_number(number: u8) -> Option<Motor> {
        Motor::ALL.get(usize::from(number).checked_sub(1)?).copied()
    }

    /// The motor with a zero-based index.
    pub fn from_index(index: usize) -> Option<Motor> {
        Motor::ALL.get(index).copied()
    }

    /// Spin direction seen from above.
    pub fn spin(self) -> Spin {
        match self {
            Motor::M1 | Motor::M2 => Spin::Ccw,
            Motor::M3 | Motor::M4 => Spin::Cw,
        }
    }

    /// The diagonally opposite motor (same spin direction).
    pub fn opposite(self) -> Motor {
        match self {
            Motor::M1 => Motor::M2,
            Motor::M2 => Motor::M1,
            Motor::M3 => Motor::M4,
            Motor::M4 => Motor::M3,
        }
    }

    /// Unit direction of the arm in the body x–y plane (FRD): (forward, right).
    pub fn arm_direction(self) -> [f64; 2] {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        match self {
            Motor::M1 => [h, h],
            Motor::M2 => [-h, -h],
            Motor::M3 => [h, -h],
            Motor::M4 => [-h, h],
        }
    }
}

impl fmt::Display for Motor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "M{}", self.number())
    }
}

/// Which motors work. A bit per motor, bit 0 = M1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct MotorHealth(u8);

impl Default for MotorHealth {
    fn default() -> Self {
        Self::ALL_WORKING
    }
}

impl MotorHealth {
    /// Every motor works.
    pub const ALL_WORKING: MotorHealth = MotorHealth(0b1111);

    /// From a bitmask (bit 0 = M1); bits above 3 are an error.
    pub fn from_mask(mask: u8) -> Option<MotorHealth> {
        (mask <= 0b1111).then_some(MotorHealth(mask))
    }

    /// Bitmask of working motors (bit 0 = M1).
    pub fn mask(self) -> u8 {
        self.0
    }

    /// Whether `motor` works.
    pub fn is_working(self, motor: Motor) -> bool {
        self.0 & (1 << motor.index()) != 0
    }

    /// This health with `motor` failed.
    #[must_use]
    pub fn with_failed(self, motor: Motor) -> MotorHealth {
        MotorHealth(self.0 & !(1 << motor.index()))
    }

    /// Number of working motors.
    pub fn working_count(self) -> usize {
        self.0.count_ones() as usize
    }

    /// Working motors in ascending PX4 order.
    pub fn working(self) -> impl Iterator<Item = Motor> {
        Motor::ALL.into_iter().filter(move |m| self.is_working(*m))
    }

    /// Failed motors in ascending PX4 order.
    pub fn failed(self) -> impl Iterator<Item = Motor> {
        Motor::ALL.into_iter().filter(move |m| !self.is_working(*m))
    }
}

impl fmt::Display for MotorHealth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let failed: Vec<String> = self.failed().map(|m| m.to_string()).collect();
        if failed.is_empty() {
            write!(f, "all working")
        } else {
            write!(f, "failed: {}", failed.join(","))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbering_round_trips() {
        for m in Motor::ALL {
            assert_eq!(Motor::from_number(m.number()), Some(m));
            assert_eq!(Motor::from_index(m.index()), Some(m));
        }
        assert_eq!(Motor::from_number(0), None);
        assert_eq!(Motor::from_number(5), None);
    }

    #[test]
    fn opposing_motors_share_spin_and_sit_on_the_same_diagonal() {
        for m in Motor::ALL {
            let o = m.opposite();
            assert_eq!(o.opposite(), m);
            assert_eq!(m.spin(), o.spin());
            let (a, b) = (m.arm_direction(), o.arm_direction());
            assert!((a[0] + b[0]).abs() < 1e-15 && (a[1] + b[1]).abs() < 1e-15);
        }
    }

    #[test]
    fn health_tracks_failures() {
        let h = MotorHealth::ALL_WORKING.with_failed(Motor::M3);
        assert_eq!(h.working_count(), 3);
        assert!(!h.is_working(Motor::M3));
        assert_eq!(
            h.working().collect::<Vec<_>>(),
            vec![Motor::M1, Motor::M2, Motor::M4]
        );
        assert_eq!(h.to_string(), "failed: M3");
        assert_eq!(MotorHealth::from_mask(0x10), None);
    }
}
