//! The simulated vehicle as a MAVLink system: simulation + built-in flight
//! controller + the autopilot's MAVLink behaviour, with no I/O and no clock.
//!
//! [`Vehicle::handle`] takes one decoded message and appends its answers to
//! an outbox; [`Vehicle::tick`] advances one control period (10 ms of vehicle
//! time) and appends the telemetry that was due. The socket edge
//! ([`super::Server`]) only moves messages between the link and these two
//! calls and paces them in wall-clock time, so everything here is
//! deterministic under a seed and testable without a network.
//!
//! One control period (`tick`), at vehicle time `t`:
//! 1. measure (noisy when `--noise`), run the flight controller;
//! 2. an actuator override in force replaces the controller's command; one
//!    that expired hands the motors back (STATUSTEXT);
//! 3. telemetry due at `t` is emitted, stamped `t`, with the command just
//!    decided (so attitude and motor outputs line up in time);
//! 4. the physics runs its substeps (400 Hz) holding that command, one truth
//!    log row per substep; applied failures are announced;
//! 5. a crash is announced once (STATUSTEXT CRITICAL, landed state), the
//!    vehicle disarmed, and overrides refused from then on.

use std::io::{self, Write};

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::MavHeader;
use propguard_core::motors::MOTOR_COUNT;

use super::link::{COMPONENT_ID, SYSTEM_ID};
use super::overrides::{ActuatorOverride, OverrideCounts, Transition};
use super::params::Params;
use super::streams::StreamTable;
use super::telemetry::{self, Snapshot};
use crate::fc::{Autopilot, FlightMode};
use crate::physics::Contact;
use crate::sim::Measurement;
use crate::truth_log::{CommandSource, TruthLog};
use crate::{Sim, SimConfig, SimError};

/// Offboard position setpoints farther than this from the origin (m) are refused.
pub const MAX_SETPOINT_M: f32 = 10_000.0;

/// How to build a vehicle.
#[derive(Debug, Clone)]
pub struct VehicleConfig {
    /// The simulation (airframe, seed, noise, wind, scheduled failures).
    pub sim: SimConfig,
    /// Vehicle time (s) after the last actuator override before the FC takes the motors back.
    pub override_timeout_s: f64,
    /// Accept MAV_CMD_INJECT_FAILURE (PX4 refuses it unless SYS_FAILURE_EN = 1).
    pub allow_failure_injection: bool,
}

/// The impact, as reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrashReport {
    /// Vehicle time of the impact (s).
    pub t_s: f64,
    /// Speed at impact (m/s).
    pub speed_m_s: f64,
    /// Tilt at impact (rad).
    pub tilt_rad: f64,
}

/// Counters of the vehicle's message handling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VehicleCounts {
    /// COMMAND_LONG / COMMAND_INT handled (ACKed).
    pub commands: u64,
    /// … of which were answered MAV_RESULT_UNSUPPORTED.
    pub commands_unsupported: u64,
    /// Offboard setpoints applied.
    pub position_targets: u64,
    /// Offboard setpoints refused (frame, type mask, mode, NaN).
    pub position_targets_rejected: u64,
    /// Messages addressed to another system or component.
    pub not_for_us: u64,
    /// Ground-station heartbeats received.
    pub gcs_heartbeats: u64,
}

/// What the vehicle reports at the end of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleReport {
    /// Vehicle time (s).
    pub t_s: f64,
    /// The crash, if it crashed.
    pub crash: Option<CrashReport>,
    /// Bitmask of working motors (bit i = motor i+1).
    pub health_mask: u8,
    /// Autopilot mode.
    pub mode: FlightMode,
    /// True position NED (m).
    pub position_ned_m: [f64; 3],
    /// Override counters.
    pub overrides: OverrideCounts,
    /// Pauses between overrides ([`ActuatorOverride::gaps`]).
    pub override_gaps: Vec<[f64; 2]>,
    /// Message-handling counters.
    pub counts: VehicleCounts,
    /// Control periods run.
    pub control_steps: u64,
}

/// One simulated PX4-like vehicle.
#[derive(Debug, Clone)]
pub struct Vehicle {
    pub(super) sim: Sim,
    pub(super) fc: Autopilot,
    pub(super) streams: StreamTable,
    pub(super) params: Params,
    pub(super) actuator: ActuatorOverride,
    pub(super) allow_failure_injection: bool,
    /// An offboard setpoint or mode was accepted since the last mode command.
    pub(super) offboard: bool,
    /// The command in force (sanitized) and who gave it.
    command: [f64; MOTOR_COUNT],
    source: CommandSource,
    /// The autopilot's latest measurement.
    pub(super) measurement: Measurement,
    crash: Option<CrashReport>,
    last_mode: FlightMode,
    pub(super) counts: VehicleCounts,
    next_text_id: u16,
    control_steps: u64,
    /// `time_usec` of the last accepted override (0 = unstamped).
    override_stamp_us: u64,
    /// Vehicle time of the last ATTITUDE_QUATERNION sent (µs).
    attitude_sent_us: Option<u64>,
}

impl Vehicle {
    /// A disarmed vehicle on the ground at the origin.
    pub fn new(config: VehicleConfig) -> Result<Vehicle, SimError> {
        let mut sim = Sim::new(config.sim)?;
        let fc = Autopilot::new(sim.airframe(), sim.control_dt_s());
        let params = Params::new(fc.gains(), config.allow_failure_injection);
        let measurement = sim.measure();
        Ok(Vehicle {
            sim,
            fc,
            streams: StreamTable::new(),
            params,
            actuator: ActuatorOverride::new(config.override_timeout_s),
            allow_failure_injection: config.allow_failure_injection,
            offboard: false,
            command: [0.0; MOTOR_COUNT],
            source: CommandSource::Fc,
            measurement,
            crash: None,
            last_mode: FlightMode::Disarmed,
            counts: VehicleCounts::default(),
            next_text_id: 1,
            control_steps: 0,
            override_stamp_us: 0,
            attitude_sent_us: None,
        })
    }

    /// The simulation (read-only).
    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    /// The flight controller (read-only).
    pub fn fc(&self) -> &Autopilot {
        &self.fc
    }

    /// Vehicle time (s).
    pub fn time_s(&self) -> f64 {
        self.sim.time_s()
    }

    /// Vehicle time (µs), the base of every MAVLink timestamp.
    pub fn time_us(&self) -> u64 {
        (self.sim.time_s() * 1e6).round() as u64
    }

    /// The crash, once it happened.
    pub fn crash(&self) -> Option<CrashReport> {
        self.crash
    }

    /// Who commands the motors now.
    pub fn command_source(&self) -> CommandSource {
        self.source
    }

    /// Whether an external controller has the motors and has not yet answered
    /// the latest attitude sample with an override stamped at its time (or
    /// later). Lock-step runs ([`super::ServerConfig::lockstep`]) wait on
    /// this before the next control period; an override stamped 0 (no time)
    /// never makes the vehicle wait.
    pub fn awaits_override(&self) -> bool {
        let stamped = self.override_stamp_us != 0;
        let behind = self
            .attitude_sent_us
            .is_some_and(|t| self.override_stamp_us / 1000 < t / 1000);
        self.actuator.active() && stamped && behind
    }

    /// End-of-run report.
    pub fn report(&self) -> VehicleReport {
        let p = self.sim.state().position_ned_m;
        VehicleReport {
            t_s: self.time_s(),
            crash: self.crash,
            health_mask: self.sim.health().mask(),
            mode: self.fc.mode(),
            position_ned_m: [p.x, p.y, p.z],
            overrides: self.actuator.counts(),
            override_gaps: self.actuator.gaps().to_vec(),
            counts: self.counts,
            control_steps: self.control_steps,
        }
    }

    pub(super) fn snapshot(&self) -> Snapshot {
        let contact = self.sim.contact();
        Snapshot {
            t_us: self.time_us(),
            measurement: self.measurement,
            command: self.command,
            mode: self.fc.mode(),
            offboard: self.offboard,
            on_ground: contact != Contact::Airborne,
            crashed: contact.is_crashed(),
            target: self.fc.position_target(),
            comm_errors: 0,
        }
    }

    /// Queue a STATUSTEXT (chunked when longer than 50 bytes).
    pub(super) fn text(&mut self, severity: dialect::MavSeverity, text: &str, out: &mut Vec<MavMessage>) {
        let id = self.next_text_id;
        self.next_text_id = self.next_text_id.checked_add(1).unwrap_or(1);
        out.extend(telemetry::statustext(severity, text, id));
    }

    /// Whether a message with these targets is for us (0 = broadcast).
    pub(super) fn for_us(&mut self, target_system: u8, target_component: u8) -> bool {
        let ok = (target_system == 0 || target_system == SYSTEM_ID)
            && (target_component == 0 || target_component == COMPONENT_ID);
        if !ok {
            self.counts.not_for_us += 1;
        }
        ok
    }

    /// Handle one decoded message from `from`; answers go to `out`.
    pub fn handle(&mut self, from: &MavHeader, message: &MavMessage, out: &mut Vec<MavMessage>) {
        use mavlink::Message;
        if let Some(system) = message.target_system_id() {
            if !self.for_us(system, message.target_component_id().unwrap_or(0)) {
                return;
            }
        }
        match message {
            MavMessage::COMMAND_LONG(c) => {
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.command(from, c.command, params, out);
            }
            MavMessage::COMMAND_INT(c) => {
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                self.command(from, c.command, params, out);
            }
            MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) => {
                self.offer_override(d.group_mlx, &d.controls, d.time_usec, out)
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => self.position_target(d),
            MavMessage::PARAM_REQUEST_LIST(_) => {
                for i in 0..usize::from(self.params.count()) {
                    out.extend(self.param_value(i));
                }
            }
            MavMessage::PARAM_REQUEST_READ(d) => {
                let index = match usize::try_from(d.param_index) {
                    Ok(i) => Some(i),
                    Err(_) => {
                        super::params::name_from_bytes(&d.param_id[..]).and_then(|n| self.params.find(n))
                    }
                };
                if let Some(i) = index {
                    out.extend(self.param_value(i));
                }
            }
            MavMessage::PARAM_SET(d) => self.param_set(d, out),
            MavMessage::MISSION_REQUEST_LIST(d) => {
                out.push(MavMessage::MISSION_COUNT(dialect::MISSION_COUNT_DATA {
                    count: 0,
                    target_system: sender_system(from),
                    target_component: from.component_id,
                    mission_type: d.mission_type,
                    opaque_id: 0,
                }));
            }
            MavMessage::MISSION_CLEAR_ALL(d) => {
                out.push(mission_ack(
                    from,
                    d.mission_type,
                    dialect::MavMissionResult::MAV_MISSION_ACCEPTED,
                ));
            }
            MavMessage::MISSION_COUNT(d) => {
                // Missions are not flown by this SITL: refuse uploads.
                out.push(mission_ack(
                    from,
                    d.mission_type,
                    dialect::MavMissionResult::MAV_MISSION_UNSUPPORTED,
                ));
            }
            MavMessage::TIMESYNC(d) if d.tc1 == 0 => {
                out.push(MavMessage::TIMESYNC(dialect::TIMESYNC_DATA {
                    tc1: i64::try_from(self.time_us().saturating_mul(1000)).unwrap_or(i64::MAX),
                    ts1: d.ts1,
                    target_system: sender_system(from),
                    target_component: from.component_id,
                }));
            }
            MavMessage::FILE_TRANSFER_PROTOCOL(d) => out.push(ftp_nak(from, &d.payload)),
            MavMessage::HEARTBEAT(_) => self.counts.gcs_heartbeats += 1,
            _ => {}
        }
    }

    fn offer_override(&mut self, group: u8, controls: &[f32; 8], time_usec: u64, out: &mut Vec<MavMessage>) {
        let armed = self.fc.armed() && self.crash.is_none();
        let offered = self.actuator.offer(self.time_s(), group, controls, armed);
        if offered.is_ok() {
            self.override_stamp_us = time_usec;
        }
        if let Ok(Some(Transition::Started)) = offered {
            self.text(
                dialect::MavSeverity::MAV_SEVERITY_INFO,
                "Actuator override: external motor control",
                out,
            );
        }
    }

    fn position_target(&mut self, d: &dialect::SET_POSITION_TARGET_LOCAL_NED_DATA) {
        use dialect::PositionTargetTypemask as T;
        let position_bits = T::POSITION_TARGET_TYPEMASK_X_IGNORE
            | T::POSITION_TARGET_TYPEMASK_Y_IGNORE
            | T::POSITION_TARGET_TYPEMASK_Z_IGNORE;
        let reasonable = [d.x, d.y, d.z]
            .iter()
            .all(|v| v.is_finite() && v.abs() <= MAX_SETPOINT_M);
        let usable = reasonable
            && d.coordinate_frame == dialect::MavFrame::MAV_FRAME_LOCAL_NED
            && !d.type_mask.intersects(position_bits);
        if !usable {
            self.counts.position_targets_rejected += 1;
            return;
        }
        let yaw_rad = if d.type_mask.contains(T::POSITION_TARGET_TYPEMASK_YAW_IGNORE) {
            self.fc.position_target().yaw_rad
        } else {
            f64::from(d.yaw)
        };
        let setpoint = crate::fc::PositionSetpoint {
            position_ned_m: nalgebra::Vector3::new(f64::from(d.x), f64::from(d.y), f64::from(d.z)),
            yaw_rad,
        };
        match self.fc.set_position_target(setpoint) {
            Ok(()) => {
                self.counts.position_targets += 1;
                self.offboard = true;
            }
            Err(_) => self.counts.position_targets_rejected += 1,
        }
    }

    /// One control period: see the module documentation. Truth-log rows go to `log`.
    pub fn tick<W: Write>(
        &mut self,
        log: Option<&mut TruthLog<W>>,
        out: &mut Vec<MavMessage>,
    ) -> io::Result<()> {
        use dialect::MavSeverity::*;
        let now_s = self.time_s();
        self.measurement = self.sim.measure();
        let on_ground = self.sim.contact() != Contact::Airborne;
        let fc_command = self.fc.update(&self.measurement, on_ground);
        let mode = self.fc.mode();
        if mode != self.last_mode {
            if self.last_mode == FlightMode::Land && mode == FlightMode::Disarmed {
                self.text(MAV_SEVERITY_INFO, "Landing detected, disarmed", out);
            }
            if mode == FlightMode::Disarmed {
                self.offboard = false;
            }
            self.last_mode = mode;
        }
        if !self.fc.armed() {
            self.actuator.cancel();
        }
        let (overridden, transition) = self.actuator.poll(now_s);
        if let Some(Transition::TimedOut { age_s }) = transition {
            self.fc.reset_integrators();
            let ms = (age_s * 1e3).round();
            self.text(
                MAV_SEVERITY_WARNING,
                &format!("Override timed out ({ms} ms): FC has the motors"),
                out,
            );
        }
        let (command, source) = match overridden {
            _ if self.sim.contact().is_crashed() => ([0.0; MOTOR_COUNT], CommandSource::Fc),
            Some(c) => (c, CommandSource::Override),
            None => (fc_command, CommandSource::Fc),
        };
        self.command = command.map(crate::physics::sanitize_command);
        self.source = source;

        let snapshot = self.snapshot();
        for stream in self.streams.due(snapshot.t_us) {
            let message = telemetry::build(stream, &snapshot);
            if matches!(message, MavMessage::ATTITUDE_QUATERNION(_)) {
                self.attitude_sent_us = Some(snapshot.t_us);
            }
            out.push(message);
        }

        let mut log = log;
        for _ in 0..self.sim.substeps() {
            if let Some(f) = self.sim.physics_step(&self.command) {
                let text = format!(
                    "SITL: motor {} lost thrust ({:.0}% left) t={:.2}s",
                    f.motor.number(),
                    f.thrust_scale * 100.0,
                    self.sim.time_s()
                );
                self.text(MAV_SEVERITY_NOTICE, &text, out);
            }
            if let Some(l) = log.as_deref_mut() {
                l.record(&self.sim, source)?;
            }
        }
        self.control_steps += 1;

        if let (
            Contact::Crashed {
                t_s,
                speed_m_s,
                tilt_rad,
            },
            None,
        ) = (self.sim.contact(), self.crash)
        {
            self.crash = Some(CrashReport {
                t_s,
                speed_m_s,
                tilt_rad,
            });
            let _ = self.fc.disarm(true);
            self.last_mode = self.fc.mode();
            self.actuator.cancel();
            self.offboard = false;
            let text = format!(
                "Crashed at {speed_m_s:.1} m/s, tilt {:.0} deg, t={t_s:.2}s",
                tilt_rad.to_degrees()
            );
            self.text(MAV_SEVERITY_CRITICAL, &text, out);
            let snapshot = Snapshot {
                command: [0.0; MOTOR_COUNT],
                ..self.snapshot()
            };
            out.push(telemetry::heartbeat(&snapshot));
            out.push(telemetry::extended_sys_state(&snapshot));
        }
        Ok(())
    }
}

/// The sender's system id as a MAVLink 2 target (0 = broadcast when out of range).
pub(super) fn sender_system(from: &MavHeader) -> u8 {
    u8::try_from(from.system_id).unwrap_or(0)
}

/// MAVLink FTP is not offered: every request gets a NAK at once (FileNotFound
/// for an open, UnknownCommand otherwise), so that ground stations that try
/// FTP first (MAVProxy's parameter download) fall back without a timeout.
fn ftp_nak(from: &MavHeader, request: &[u8; 251]) -> MavMessage {
    const OP_NAK: u8 = 129;
    const OP_OPEN_FILE_RO: u8 = 4;
    const ERR_UNKNOWN_COMMAND: u8 = 7;
    const ERR_FILE_NOT_FOUND: u8 = 10;
    let seq = u16::from_le_bytes([request[0], request[1]]).wrapping_add(1);
    let opcode = request[3];
    let mut payload = [0u8; 251];
    payload[..2].copy_from_slice(&seq.to_le_bytes());
    payload[2] = request[2]; // session
    payload[3] = OP_NAK;
    payload[4] = 1; // size of the data: one error code
    payload[5] = opcode;
    payload[12] = if opcode == OP_OPEN_FILE_RO {
        ERR_FILE_NOT_FOUND
    } else {
        ERR_UNKNOWN_COMMAND
    };
    MavMessage::FILE_TRANSFER_PROTOCOL(dialect::FILE_TRANSFER_PROTOCOL_DATA {
        target_network: 0,
        target_system: sender_system(from),
        target_component: from.component_id,
        payload,
    })
}

fn mission_ack(
    from: &MavHeader,
    mission_type: dialect::MavMissionType,
    result: dialect::MavMissionResult,
) -> MavMessage {
    MavMessage::MISSION_ACK(dialect::MISSION_ACK_DATA {
        target_system: sender_system(from),
        target_component: from.component_id,
        mavtype: result,
        mission_type,
        opaque_id: 0,
    })
}

#[cfg(test)]
#[path = "vehicle_tests.rs"]
mod tests;
