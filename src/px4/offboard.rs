//! Taking over PX4's motors through offboard mode with direct actuator
//! control: what to send PX4, tick by tick (sans-IO; the transport sends).
//!
//! PX4 (≥ 1.15) lets a companion drive its motors in offboard mode with
//! `OffboardControlMode.direct_actuator` and `ActuatorMotors` setpoints, and
//! enters offboard only if `OffboardControlMode` has been arriving at 2 Hz or
//! more (its proof that the companion is alive). So:
//! - **Watching** (no takeover): `OffboardControlMode` every
//!   [`PROOF_OF_LIFE_PERIOD_US`], nothing else; PX4 keeps flying itself.
//! - **Taking over** (the core sends motor commands): every tick
//!   `OffboardControlMode` and `ActuatorMotors` (the core's thrust in PX4's
//!   motor slots, [`MotorMap`]; unused slots NaN = stopped), and
//!   `VEHICLE_CMD_DO_SET_MODE` offboard at once and again every
//!   [`MODE_RETRY_US`] until PX4 reports offboard (HEARTBEAT's custom mode,
//!   [`Px4Takeover::on_px4_mode`]). Setpoints go out from the first tick:
//!   PX4 applies them from the moment it switches.
//! - **Released** (the core stops commanding, or the daemon dies): nothing
//!   at all; PX4's offboard-loss failsafe (`COM_OF_LOSS_T`, `COM_OBL_RACT`)
//!   takes the vehicle back. Proof of life resumes after
//!   [`RELEASE_QUIET_US`], so that a later fault can be taken over again.

use propguard_core::motors::{Motor, MOTOR_COUNT};

use super::motor_map::MotorMap;
use super::msgs::{
    ActuatorMotors, OffboardControlMode, VehicleCommand, ACTUATOR_MOTORS_CONTROLS,
    PX4_CUSTOM_MAIN_MODE_OFFBOARD,
};

/// Proof of life while watching (µs): 10 Hz, five times PX4's 2 Hz floor.
pub const PROOF_OF_LIFE_PERIOD_US: u64 = 100_000;
/// The offboard mode command is repeated this often until PX4 is in offboard (µs).
pub const MODE_RETRY_US: u64 = 100_000;
/// After a release, silence this long before proof of life resumes (µs):
/// longer than PX4's default offboard-loss timeout (`COM_OF_LOSS_T` 1 s),
/// so that PX4 sees the loss.
pub const RELEASE_QUIET_US: u64 = 1_500_000;

/// One message for PX4's bridge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ToPx4 {
    /// `/fmu/in/offboard_control_mode`.
    ControlMode(OffboardControlMode),
    /// `/fmu/in/actuator_motors`.
    Motors(ActuatorMotors),
    /// `/fmu/in/vehicle_command`.
    Command(VehicleCommand),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Watching { last_proof_us: Option<u64> },
    TakingOver { last_mode_command_us: u64 },
    Released { at_us: u64 },
}

/// The PX4 takeover of one link.
#[derive(Debug, Clone)]
pub struct Px4Takeover {
    map: MotorMap,
    target: (u8, u8),
    source: (u8, u16),
    phase: Phase,
    px4_in_offboard: bool,
}

impl Px4Takeover {
    /// Take over `target` (PX4's system, component) as `source` with PX4's motor order `map`.
    pub fn new(map: MotorMap, target: (u8, u8), source: (u8, u16)) -> Px4Takeover {
        Px4Takeover {
            map,
            target,
            source,
            phase: Phase::Watching { last_proof_us: None },
            px4_in_offboard: false,
        }
    }

    /// PX4's main mode as it reports it (HEARTBEAT `custom_mode` bits 16–23).
    pub fn on_px4_mode(&mut self, main_mode: u8) {
        self.px4_in_offboard = main_mode == PX4_CUSTOM_MAIN_MODE_OFFBOARD;
    }

    /// Whether PX4 says it is in offboard mode.
    pub fn px4_in_offboard(&self) -> bool {
        self.px4_in_offboard
    }

    /// Whether the core's commands are being sent.
    pub fn taking_over(&self) -> bool {
        matches!(self.phase, Phase::TakingOver { .. })
    }

    /// One tick at PX4 time `now_us`: `motors` is the core's command (normalized
    /// thrust of M1..M4, finite and in [0, 1]) while it flies the vehicle,
    /// `None` while PX4 does. Appends what to send to `out`. A command that is
    /// not finite or not in [0, 1] sends no setpoint (PX4 keeps the last one
    /// for at most its loss timeout) and is reported as `false`.
    pub fn tick(&mut self, now_us: u64, motors: Option<&[f32; MOTOR_COUNT]>, out: &mut Vec<ToPx4>) -> bool {
        match (self.phase, motors) {
            (Phase::Watching { last_proof_us }, None) => {
                if last_proof_us.is_none_or(|t| now_us.saturating_sub(t) >= PROOF_OF_LIFE_PERIOD_US) {
                    out.push(ToPx4::ControlMode(OffboardControlMode::direct_actuator(now_us)));
                    self.phase = Phase::Watching {
                        last_proof_us: Some(now_us),
                    };
                }
                true
            }
            (Phase::Released { at_us }, None) => {
                if now_us.saturating_sub(at_us) >= RELEASE_QUIET_US {
                    self.phase = Phase::Watching { last_proof_us: None };
                    return self.tick(now_us, None, out);
                }
                true
            }
            (Phase::TakingOver { .. }, None) => {
                self.phase = Phase::Released { at_us: now_us };
                true
            }
            (phase, Some(motors)) => {
                // The mode command goes out on the first tick of a takeover,
                // then again every MODE_RETRY_US until PX4 reports offboard.
                let last = match phase {
                    Phase::TakingOver { last_mode_command_us } => Some(last_mode_command_us),
                    _ => None,
                };
                let mode_due =
                    last.is_none_or(|t| !self.px4_in_offboard && now_us.saturating_sub(t) >= MODE_RETRY_US);
                if mode_due {
                    out.push(ToPx4::Command(VehicleCommand::offboard_mode(
                        now_us,
                        self.target,
                        self.source,
                    )));
                }
                let last_mode_command_us = last.filter(|_| !mode_due).unwrap_or(now_us);
                self.phase = Phase::TakingOver { last_mode_command_us };
                out.push(ToPx4::ControlMode(OffboardControlMode::direct_actuator(now_us)));
                let usable = crate::actuator::usable(motors);
                if usable {
                    out.push(ToPx4::Motors(self.setpoint(now_us, motors)));
                }
                usable
            }
        }
    }

    fn setpoint(&self, now_us: u64, motors: &[f32; MOTOR_COUNT]) -> ActuatorMotors {
        let mut control = [f32::NAN; ACTUATOR_MOTORS_CONTROLS];
        for m in Motor::ALL {
            control[self.map.slot(m)] = motors[m.index()];
        }
        ActuatorMotors {
            timestamp_us: now_us,
            timestamp_sample_us: now_us,
            reversible_flags: 0,
            control,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn takeover() -> Px4Takeover {
        Px4Takeover::new(MotorMap::QUAD_X, (1, 1), (42, 191))
    }

    fn run(t: &mut Px4Takeover, now_us: u64, motors: Option<[f32; 4]>) -> Vec<ToPx4> {
        let mut out = Vec::new();
        t.tick(now_us, motors.as_ref(), &mut out);
        out
    }

    #[test]
    fn watching_sends_only_proof_of_life_at_ten_hertz() {
        let mut t = takeover();
        let sent: Vec<(u64, Vec<ToPx4>)> = (0..100)
            .map(|k| (k * 10_000, run(&mut t, k * 10_000, None)))
            .collect();
        let proofs: Vec<u64> = sent
            .iter()
            .filter(|(_, o)| !o.is_empty())
            .map(|(at, o)| {
                assert_eq!(
                    o,
                    &[ToPx4::ControlMode(OffboardControlMode::direct_actuator(*at))]
                );
                *at
            })
            .collect();
        assert_eq!(proofs, (0..10).map(|k| k * 100_000).collect::<Vec<_>>());
    }

    #[test]
    fn a_takeover_switches_to_offboard_and_sends_setpoints_from_its_first_tick_until_px4_confirms() {
        let mut t = takeover();
        run(&mut t, 0, None);
        let cmd = [0.1, 0.2, 0.3, 0.4];
        let first = run(&mut t, 10_000, Some(cmd));
        assert!(
            matches!(first[0], ToPx4::Command(c) if c.command == 176 && c.param2 == 6.0 && c.target_system == 1)
        );
        assert_eq!(
            first[1],
            ToPx4::ControlMode(OffboardControlMode::direct_actuator(10_000))
        );
        match first[2] {
            ToPx4::Motors(m) => {
                assert_eq!(m.control[..4], cmd);
                assert!(
                    m.control[4..].iter().all(|c| c.is_nan()),
                    "unused outputs stopped"
                );
            }
            other => panic!("{other:?}"),
        }
        // Not yet in offboard: the mode command again every 100 ms, setpoints every tick.
        let commands = |t: &mut Px4Takeover, from: u64, to: u64| -> usize {
            (from..to)
                .step_by(10_000)
                .map(|at| {
                    let o = run(t, at, Some(cmd));
                    assert!(o.iter().any(|m| matches!(m, ToPx4::Motors(_))));
                    o.iter().filter(|m| matches!(m, ToPx4::Command(_))).count()
                })
                .sum()
        };
        assert_eq!(commands(&mut t, 20_000, 220_000), 2);
        t.on_px4_mode(PX4_CUSTOM_MAIN_MODE_OFFBOARD);
        assert!(t.px4_in_offboard());
        assert_eq!(commands(&mut t, 220_000, 1_000_000), 0);
    }

    #[test]
    fn px4_motor_order_is_followed() {
        let params = |name: &str| -> Option<f32> {
            // Rotor 0 front left (CW), rotor 2 front right (CCW): M1 in slot 2, M3 in slot 0.
            Some(match name {
                "CA_AIRFRAME" => 0.0,
                "CA_ROTOR_COUNT" => 4.0,
                "CA_ROTOR0_PX" | "CA_ROTOR2_PX" | "CA_ROTOR2_PY" | "CA_ROTOR3_PY" => 1.0,
                "CA_ROTOR0_PY" | "CA_ROTOR1_PX" | "CA_ROTOR1_PY" | "CA_ROTOR3_PX" => -1.0,
                "CA_ROTOR0_KM" | "CA_ROTOR3_KM" => -0.05,
                "CA_ROTOR1_KM" | "CA_ROTOR2_KM" => 0.05,
                _ => return None,
            })
        };
        let mut t = Px4Takeover::new(MotorMap::from_params(params).unwrap(), (1, 1), (42, 191));
        let out = run(&mut t, 0, Some([0.1, 0.2, 0.3, 0.4]));
        let ToPx4::Motors(m) = out[2] else {
            panic!("{out:?}")
        };
        assert_eq!(m.control[..4], [0.3, 0.2, 0.1, 0.4]);
    }

    #[test]
    fn a_release_goes_quiet_so_px4_sees_the_loss_then_proof_of_life_resumes() {
        let mut t = takeover();
        run(&mut t, 0, Some([0.5; 4]));
        assert!(t.taking_over());
        let quiet: usize = (1..150).map(|k| run(&mut t, k * 10_000, None).len()).sum();
        assert_eq!(quiet, 0, "nothing for 1.5 s after the release");
        assert!(!t.taking_over());
        assert_eq!(
            run(&mut t, 1_510_000, None),
            [ToPx4::ControlMode(OffboardControlMode::direct_actuator(
                1_510_000
            ))]
        );
    }

    #[test]
    fn an_unusable_command_sends_no_setpoint() {
        let mut t = takeover();
        let mut out = Vec::new();
        assert!(!t.tick(0, Some(&[0.5, f32::NAN, 0.5, 0.5]), &mut out));
        assert!(!out.iter().any(|m| matches!(m, ToPx4::Motors(_))));
        out.clear();
        assert!(!t.tick(10_000, Some(&[0.5, 1.5, 0.5, 0.5]), &mut out));
        assert!(!out.iter().any(|m| matches!(m, ToPx4::Motors(_))));
    }
}
