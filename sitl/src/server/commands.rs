//! Commands (COMMAND_LONG and COMMAND_INT, both answered with COMMAND_ACK)
//! and the parameter protocol, as methods of [`Vehicle`].
//!
//! Supported commands and their parameters:
//! - `MAV_CMD_COMPONENT_ARM_DISARM`: param1 1 = arm, 0 = disarm; param2
//!   21196 = force (disarm in flight). Arming is refused after a crash.
//! - `MAV_CMD_NAV_TAKEOFF`: param7 = take-off altitude in metres **above the
//!   local origin** (the ground, z = 0) — not AMSL as in PX4, since this SITL
//!   has no global position; NaN or ≤ 0 means `MIS_TAKEOFF_ALT`. The vehicle
//!   must be armed; an altitude below the vehicle is refused.
//! - `MAV_CMD_NAV_LAND`: land below the current position, disarm on touchdown.
//! - `MAV_CMD_DO_SET_MODE` (custom mode, PX4 encoding): AUTO.TAKEOFF,
//!   AUTO.LAND, AUTO.LOITER (hold), OFFBOARD.
//! - `MAV_CMD_SET_MESSAGE_INTERVAL`: param1 message id, param2 interval µs
//!   (−1 off, 0 default); `MAV_CMD_GET_MESSAGE_INTERVAL` answers MESSAGE_INTERVAL.
//! - `MAV_CMD_REQUEST_MESSAGE` (param1 id: AUTOPILOT_VERSION or any stream)
//!   and the older `MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES`.
//! - `MAV_CMD_INJECT_FAILURE`: param1 FAILURE_UNIT_SYSTEM_MOTOR, param2
//!   FAILURE_TYPE_OFF (thrust lost) or FAILURE_TYPE_SLOW (partial: param4 =
//!   fraction of thrust kept, in (0, 1), default 0.5), param3 instance = motor
//!   1..4 (0 = all). MAV_RESULT_DENIED unless `--allow-failure-injection`,
//!   as PX4 does unless SYS_FAILURE_EN = 1. Failures are permanent.
//!
//! Every other command that the dialect knows is answered
//! MAV_RESULT_UNSUPPORTED. (A command id the dialect does not know is dropped
//! by the mavlink crate's decoder before it reaches us, so it gets no ACK.)

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use mavlink::{MavHeader, MessageData};
use propguard_core::motors::Motor;

use super::params::{ParamKind, ParamRejection, DEFS};
use super::streams::Stream;
use super::telemetry::{self, px4_mode};
use super::vehicle::Vehicle;
use crate::fc::{Autopilot, FcError, FlightMode};
use crate::Failure;

/// param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight.
pub const FORCE_MAGIC: f32 = 21196.0;

/// Highest take-off altitude accepted (m).
pub const MAX_ALTITUDE_M: f64 = 500.0;

/// Default remaining thrust for FAILURE_TYPE_SLOW when param4 gives none.
const DEFAULT_SLOW_THRUST: f64 = 0.5;

fn whole(x: f32) -> Option<i64> {
    (x.is_finite() && x.fract() == 0.0 && x.abs() < 1e9).then_some(x as i64)
}

impl Vehicle {
    /// Handle one command; always answers with a COMMAND_ACK (first), then
    /// any message the command asked for.
    pub(super) fn command(&mut self, from: &MavHeader, cmd: MavCmd, p: [f32; 7], out: &mut Vec<MavMessage>) {
        use MavResult::*;
        self.counts.commands += 1;
        let mut extra = Vec::new();
        #[allow(deprecated)] // MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MAVProxy still sends it
        let result = match cmd {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => self.arm_disarm(p, &mut extra),
            MavCmd::MAV_CMD_NAV_TAKEOFF => self.takeoff(p[6], &mut extra),
            MavCmd::MAV_CMD_NAV_LAND => self.land(&mut extra),
            MavCmd::MAV_CMD_DO_SET_MODE => self.set_mode(p, &mut extra),
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                match self.streams.set_interval(p[0], p[1], self.time_us()) {
                    Ok(()) => MAV_RESULT_ACCEPTED,
                    Err(super::streams::IntervalError::Unsupported(_)) => MAV_RESULT_UNSUPPORTED,
                    Err(super::streams::IntervalError::Invalid) => MAV_RESULT_DENIED,
                }
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => match whole(p[0]).and_then(|id| u16::try_from(id).ok()) {
                Some(id) => {
                    let interval_us =
                        Stream::from_message_id(u32::from(id)).map_or(0, |s| self.streams.interval_us(s));
                    extra.push(MavMessage::MESSAGE_INTERVAL(dialect::MESSAGE_INTERVAL_DATA {
                        interval_us,
                        message_id: id,
                    }));
                    MAV_RESULT_ACCEPTED
                }
                None => MAV_RESULT_DENIED,
            },
            MavCmd::MAV_CMD_REQUEST_MESSAGE => match whole(p[0]).and_then(|id| u32::try_from(id).ok()) {
                Some(id) if id == dialect::AUTOPILOT_VERSION_DATA::ID => {
                    extra.push(autopilot_version());
                    MAV_RESULT_ACCEPTED
                }
                Some(id) => match Stream::from_message_id(id) {
                    Some(s) => {
                        extra.push(telemetry::build(s, &self.snapshot()));
                        MAV_RESULT_ACCEPTED
                    }
                    None => MAV_RESULT_UNSUPPORTED,
                },
                None => MAV_RESULT_DENIED,
            },
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                extra.push(autopilot_version());
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_INJECT_FAILURE => self.inject_failure(p, &mut extra),
            _ => MAV_RESULT_UNSUPPORTED,
        };
        if result == MAV_RESULT_UNSUPPORTED {
            self.counts.commands_unsupported += 1;
        }
        out.push(MavMessage::COMMAND_ACK(dialect::COMMAND_ACK_DATA {
            command: cmd,
            result,
            progress: 0,
            result_param2: 0,
            target_system: super::vehicle::sender_system(from),
            target_component: from.component_id,
        }));
        out.append(&mut extra);
    }

    fn arm_disarm(&mut self, p: [f32; 7], out: &mut Vec<MavMessage>) -> MavResult {
        use dialect::MavSeverity::*;
        use MavResult::*;
        let force = p[1] == FORCE_MAGIC;
        if p[0] == 1.0 {
            if self.crash().is_some() {
                self.text(MAV_SEVERITY_CRITICAL, "Arming denied: vehicle crashed", out);
                return MAV_RESULT_DENIED;
            }
            let was_armed = self.fc.armed();
            match self.fc.arm(&self.measurement) {
                Ok(()) => {
                    if !was_armed {
                        self.text(MAV_SEVERITY_INFO, "Armed by external command", out);
                    }
                    MAV_RESULT_ACCEPTED
                }
                Err(e) => {
                    self.text(MAV_SEVERITY_CRITICAL, &format!("Arming denied: {e}"), out);
                    MAV_RESULT_DENIED
                }
            }
        } else if p[0] == 0.0 {
            let was_armed = self.fc.armed();
            match self.fc.disarm(force) {
                Ok(()) => {
                    self.actuator.cancel();
                    self.offboard = false;
                    if was_armed {
                        self.text(MAV_SEVERITY_INFO, "Disarmed by external command", out);
                    }
                    MAV_RESULT_ACCEPTED
                }
                Err(_) => {
                    self.text(
                        MAV_SEVERITY_CRITICAL,
                        "Disarming denied: not landed (force: 21196)",
                        out,
                    );
                    MAV_RESULT_DENIED
                }
            }
        } else {
            MAV_RESULT_DENIED
        }
    }

    fn takeoff(&mut self, altitude_m: f32, out: &mut Vec<MavMessage>) -> MavResult {
        use MavResult::*;
        let target_m = if altitude_m.is_finite() && altitude_m > 0.0 {
            f64::from(altitude_m)
        } else {
            self.params.takeoff_altitude_m()
        };
        let climb_m = target_m + self.measurement.position_ned_m.z;
        if target_m > MAX_ALTITUDE_M {
            return MAV_RESULT_DENIED;
        }
        if climb_m <= 0.0 {
            self.text(
                dialect::MavSeverity::MAV_SEVERITY_WARNING,
                &format!("Takeoff denied: {target_m:.1} m is below the vehicle"),
                out,
            );
            return MAV_RESULT_DENIED;
        }
        self.fc_result(Ok(()), |v| v.fc.takeoff(climb_m), out)
    }

    fn land(&mut self, out: &mut Vec<MavMessage>) -> MavResult {
        self.fc_result(Ok(()), |v| v.fc.land(), out)
    }

    /// Run `apply` on the vehicle (unless `precheck` failed); map the FC's answer to a result.
    fn fc_result(
        &mut self,
        precheck: Result<(), FcError>,
        apply: impl FnOnce(&mut Vehicle) -> Result<(), FcError>,
        out: &mut Vec<MavMessage>,
    ) -> MavResult {
        match precheck.and_then(|()| apply(self)) {
            Ok(()) => {
                self.offboard = false;
                MavResult::MAV_RESULT_ACCEPTED
            }
            Err(e) => {
                self.text(
                    dialect::MavSeverity::MAV_SEVERITY_WARNING,
                    &format!("Command denied: {e}"),
                    out,
                );
                match e {
                    FcError::Refused { .. } => MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                    FcError::Invalid { .. } => MavResult::MAV_RESULT_DENIED,
                }
            }
        }
    }

    fn set_mode(&mut self, p: [f32; 7], out: &mut Vec<MavMessage>) -> MavResult {
        use MavResult::*;
        let (Some(base), Some(main), sub) = (whole(p[0]), whole(p[1]), whole(p[2]).unwrap_or(0)) else {
            return MAV_RESULT_DENIED;
        };
        if base & i64::from(dialect::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits()) == 0 {
            return MAV_RESULT_UNSUPPORTED;
        }
        match (main, sub) {
            (m, s) if m == i64::from(px4_mode::MAIN_AUTO) && s == i64::from(px4_mode::SUB_TAKEOFF) => {
                self.takeoff(f32::NAN, out)
            }
            (m, s) if m == i64::from(px4_mode::MAIN_AUTO) && s == i64::from(px4_mode::SUB_LAND) => {
                self.land(out)
            }
            (m, s) if m == i64::from(px4_mode::MAIN_AUTO) && s == i64::from(px4_mode::SUB_LOITER) => {
                match self.fc.mode() {
                    FlightMode::Disarmed | FlightMode::Idle | FlightMode::Hold => {
                        self.offboard = false;
                        MAV_RESULT_ACCEPTED
                    }
                    FlightMode::Takeoff => {
                        let here = crate::fc::PositionSetpoint {
                            position_ned_m: self.measurement.position_ned_m,
                            yaw_rad: self.fc.position_target().yaw_rad,
                        };
                        self.fc_result(Ok(()), |v| v.fc.set_position_target(here), out)
                    }
                    FlightMode::Land => MAV_RESULT_TEMPORARILY_REJECTED,
                }
            }
            (m, _) if m == i64::from(px4_mode::MAIN_OFFBOARD) => {
                self.offboard = true;
                MAV_RESULT_ACCEPTED
            }
            _ => MAV_RESULT_UNSUPPORTED,
        }
    }

    fn inject_failure(&mut self, p: [f32; 7], out: &mut Vec<MavMessage>) -> MavResult {
        use dialect::{FailureType, FailureUnit};
        use MavResult::*;
        if !self.allow_failure_injection {
            self.text(
                dialect::MavSeverity::MAV_SEVERITY_WARNING,
                "Failure injection disabled (--allow-failure-injection)",
                out,
            );
            return MAV_RESULT_DENIED;
        }
        if whole(p[0]) != Some(FailureUnit::FAILURE_UNIT_SYSTEM_MOTOR as i64) {
            return MAV_RESULT_UNSUPPORTED;
        }
        let thrust_scale = match whole(p[1]) {
            Some(t) if t == FailureType::FAILURE_TYPE_OFF as i64 => 0.0,
            Some(t) if t == FailureType::FAILURE_TYPE_SLOW as i64 => {
                let kept = f64::from(p[3]);
                if kept > 0.0 && kept < 1.0 {
                    kept
                } else {
                    DEFAULT_SLOW_THRUST
                }
            }
            Some(_) => return MAV_RESULT_UNSUPPORTED,
            None => return MAV_RESULT_DENIED,
        };
        let motors: Vec<Motor> = match whole(p[2]) {
            Some(0) => Motor::ALL.to_vec(),
            Some(n) => match u8::try_from(n).ok().and_then(Motor::from_number) {
                Some(m) => vec![m],
                None => return MAV_RESULT_DENIED,
            },
            None => return MAV_RESULT_DENIED,
        };
        let t_s = self.time_s();
        for motor in motors {
            self.sim.inject(Failure {
                t_s,
                motor,
                thrust_scale,
            });
        }
        MAV_RESULT_ACCEPTED
    }

    /// PARAM_VALUE for parameter `index` (none when out of range).
    pub(super) fn param_value(&self, index: usize) -> Option<MavMessage> {
        let def = DEFS.get(index)?;
        let value = self.params.value(index)?;
        let mut id = [0u8; 16];
        id[..def.name.len()].copy_from_slice(def.name.as_bytes());
        Some(MavMessage::PARAM_VALUE(dialect::PARAM_VALUE_DATA {
            param_value: super::params::encode(def.kind, value),
            param_count: self.params.count(),
            param_index: index as u16,
            param_id: id.into(),
            param_type: match def.kind {
                ParamKind::Int32 => dialect::MavParamType::MAV_PARAM_TYPE_INT32,
                ParamKind::Real32 => dialect::MavParamType::MAV_PARAM_TYPE_REAL32,
            },
        }))
    }

    pub(super) fn param_set(&mut self, d: &dialect::PARAM_SET_DATA, out: &mut Vec<MavMessage>) {
        let Some(index) = super::params::name_from_bytes(&d.param_id[..]).and_then(|n| self.params.find(n))
        else {
            return; // unknown parameter: no PARAM_VALUE, as PX4
        };
        let sent_as_int32 = d.param_type == dialect::MavParamType::MAV_PARAM_TYPE_INT32;
        let value = super::params::decode(DEFS[index].kind, sent_as_int32, d.param_value);
        match self.params.set(index, value, self.fc.armed()) {
            Ok(gains_changed) => {
                if gains_changed {
                    let mut gains = self.fc.gains().clone();
                    self.params.apply_to(&mut gains);
                    // Only while disarmed (Access::Disarmed): nothing of the FC's state is lost.
                    self.fc = Autopilot::with_gains(self.sim.airframe(), self.sim.control_dt_s(), gains);
                }
            }
            Err(e) => {
                let why = match e {
                    ParamRejection::ReadOnly => "read-only",
                    ParamRejection::Armed => "disarm first",
                    ParamRejection::OutOfRange => "out of range",
                };
                self.text(
                    dialect::MavSeverity::MAV_SEVERITY_WARNING,
                    &format!("Param {} not set: {why}", DEFS[index].name),
                    out,
                );
            }
        }
        out.extend(self.param_value(index));
    }
}

/// AUTOPILOT_VERSION: PX4 v1.13.0 (the last PX4 that accepted
/// SET_ACTUATOR_CONTROL_TARGET offboard), MAVLink 2, bytewise parameters like PX4.
pub fn autopilot_version() -> MavMessage {
    use dialect::MavProtocolCapability as C;
    MavMessage::AUTOPILOT_VERSION(dialect::AUTOPILOT_VERSION_DATA {
        capabilities: C::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        uid: 0x5052_4F50_4755_4152, // "PROPGUAR"
        flight_sw_version: (1 << 24) | (13 << 16) | 0xFF,
        middleware_sw_version: 0,
        os_sw_version: 0,
        board_version: 0,
        vendor_id: 0,
        product_id: 0,
        flight_custom_version: *b"propgrd\0",
        middleware_custom_version: [0; 8],
        os_custom_version: [0; 8],
        uid2: [0; 18],
    })
}
