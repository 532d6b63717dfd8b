//! The actuator edge: how normalized motor commands reach the motors. The
//! decision core does not know which backend is in use.
//!
//! [`SetActuatorControlTarget`]: SET_ACTUATOR_CONTROL_TARGET, group 0,
//! `controls[0..4]` = M1..M4 thrust in [0, 1], sent once per tick (100 Hz);
//! PX4 ≤ 1.13 in offboard mode and propguard-sitl accept it, and give the
//! motors back to the flight controller when it stops arriving (override
//! timeout). Stopping is therefore how the daemon hands control back.

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use propguard_core::motors::MOTOR_COUNT;

/// Turns motor commands into the message that carries them.
pub trait ActuatorBackend: Send + std::fmt::Debug {
    /// Name for logs.
    fn name(&self) -> &'static str;
    /// The message for `command` (finite, in [0, 1]) to `target` (system, component),
    /// stamped with vehicle time `t_us`. `None` if the command is unusable.
    fn message(&mut self, command: &[f32; MOTOR_COUNT], target: (u8, u8), t_us: u64) -> Option<MavMessage>;
}

/// SET_ACTUATOR_CONTROL_TARGET group 0.
#[derive(Debug, Default)]
pub struct SetActuatorControlTarget;

impl ActuatorBackend for SetActuatorControlTarget {
    fn name(&self) -> &'static str {
        "set_actuator_control_target"
    }

    fn message(&mut self, command: &[f32; MOTOR_COUNT], target: (u8, u8), t_us: u64) -> Option<MavMessage> {
        if command.iter().any(|c| !c.is_finite() || !(0.0..=1.0).contains(c)) {
            return None;
        }
        let mut controls = [0.0f32; 8];
        controls[..MOTOR_COUNT].copy_from_slice(command);
        Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(
            dialect::SET_ACTUATOR_CONTROL_TARGET_DATA {
                time_usec: t_us,
                controls,
                group_mlx: 0,
                target_system: target.0,
                target_component: target.1,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_or_out_of_range_never_leaves() {
        let mut b = SetActuatorControlTarget;
        assert!(b.message(&[0.5, f32::NAN, 0.5, 0.5], (1, 1), 0).is_none());
        assert!(b.message(&[0.5, 1.5, 0.5, 0.5], (1, 1), 0).is_none());
        match b.message(&[0.0, 0.25, 0.5, 1.0], (1, 1), 7) {
            Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(d)) => {
                assert_eq!(d.controls[..4], [0.0, 0.25, 0.5, 1.0]);
                assert_eq!(d.group_mlx, 0);
            }
            other => panic!("{other:?}"),
        }
    }
}
