//! The actuator edge: how normalized motor commands reach the motors. The
//! decision core does not know which backend is in use.
//!
//! [`SetActuatorControlTarget`]: SET_ACTUATOR_CONTROL_TARGET, group 0,
//! `controls[0..4]` = M1..M4 thrust in [0, 1], sent once per tick (100 Hz);
//! PX4 ≤ 1.13 in offboard mode and propguard-sitl accept it, and give the
//! motors back to the flight controller when it stops arriving (override
//! timeout). Stopping is therefore how the daemon hands control back.
//!
//! [`ArduPilotBridge`]: ArduPilot takes no actuator message from a
//! companion; `ardupilot/propguard_bridge.lua`, running on the autopilot,
//! receives the same SET_ACTUATOR_CONTROL_TARGET with `controls[0..4]` =
//! the PWM (µs) of Motor1..Motor4, computed here from normalized thrust with
//! the autopilot's own motor curve ([`MotorCurve`], read from its
//! parameters), and applies it with `SRV_Channels:set_output_pwm_chan_timeout`;
//! when the messages stop, the timeout gives the motors back to ArduPilot.

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use propguard_core::motors::MOTOR_COUNT;

use crate::autopilot::MotorCurve;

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
        usable(command).then(|| control_target(*command, target, t_us))
    }
}

/// Every command finite and in [0, 1].
pub(crate) fn usable(command: &[f32; MOTOR_COUNT]) -> bool {
    command.iter().all(|c| c.is_finite() && (0.0..=1.0).contains(c))
}

/// SET_ACTUATOR_CONTROL_TARGET group 0 with `motors` in `controls[0..4]`.
fn control_target(motors: [f32; MOTOR_COUNT], target: (u8, u8), t_us: u64) -> MavMessage {
    let mut controls = [0.0f32; 8];
    controls[..MOTOR_COUNT].copy_from_slice(&motors);
    MavMessage::SET_ACTUATOR_CONTROL_TARGET(dialect::SET_ACTUATOR_CONTROL_TARGET_DATA {
        time_usec: t_us,
        controls,
        group_mlx: 0,
        target_system: target.0,
        target_component: target.1,
    })
}

/// SET_ACTUATOR_CONTROL_TARGET group 0 carrying PWM µs, for ArduPilot's Lua bridge.
#[derive(Debug)]
pub struct ArduPilotBridge {
    curve: MotorCurve,
}

impl ArduPilotBridge {
    /// A bridge backend for the autopilot's motor curve.
    pub fn new(curve: MotorCurve) -> ArduPilotBridge {
        ArduPilotBridge { curve }
    }
}

impl ActuatorBackend for ArduPilotBridge {
    fn name(&self) -> &'static str {
        "ardupilot_lua_bridge"
    }

    fn message(&mut self, command: &[f32; MOTOR_COUNT], target: (u8, u8), t_us: u64) -> Option<MavMessage> {
        let pwm = command.map(|t| self.curve.thrust_to_pwm(f64::from(t)).round() as f32);
        usable(command).then(|| control_target(pwm, target, t_us))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bridge_sends_the_pwm_of_the_autopilots_curve() {
        let curve = MotorCurve {
            pwm_min_us: 1000.0,
            pwm_max_us: 2000.0,
            spin_min: 0.15,
            spin_max: 0.95,
            expo: 0.65,
        };
        let mut b = ArduPilotBridge::new(curve);
        assert!(b.message(&[0.5, f32::NAN, 0.5, 0.5], (1, 1), 0).is_none());
        match b.message(&[0.0, 0.4, 1.0, 0.5], (1, 1), 7) {
            Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(d)) => {
                assert_eq!(
                    d.controls[0], 1150.0,
                    "zero thrust = MOT_SPIN_MIN, still spinning"
                );
                assert_eq!(d.controls[2], 1950.0, "full thrust = MOT_SPIN_MAX");
                let back = curve.pwm_to_thrust(f64::from(d.controls[1]));
                assert!((back - 0.4).abs() < 2e-3, "{back}");
                assert_eq!(d.controls[4..], [0.0; 4]);
            }
            other => panic!("{other:?}"),
        }
    }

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
