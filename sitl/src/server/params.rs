//! The parameter table: a handful of real PX4 parameters, enough for
//! ground stations to finish their parameter download and for scripts to
//! tune the built-in flight controller.
//!
//! Promises:
//! - names, types and units are PX4's, and so is the encoding: PX4 sends an
//!   INT32 parameter *bytewise* — the float field carries the integer's bits
//!   (`MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE`, advertised in
//!   AUTOPILOT_VERSION) — which is what MAVProxy and QGroundControl expect
//!   from a PX4 autopilot. In pymavlink, decode such a value with
//!   `struct.unpack('<i', struct.pack('<f', msg.param_value))[0]`;
//! - a PARAM_SET of an INT32 parameter is read bytewise when it says
//!   MAV_PARAM_TYPE_INT32 (as MAVProxy and QGroundControl send it), and as a
//!   plain number when it says REAL32 (pymavlink's `param_set_send` default);
//! - a rejected PARAM_SET (read-only, out of range, NaN, armed) changes
//!   nothing and is answered with the current value, as the parameter
//!   protocol prescribes;
//! - the `MPC_*` values *are* the built-in flight controller's limits
//!   ([`Gains`]); they can be changed only while disarmed, and take effect at
//!   once. `MIS_TAKEOFF_ALT` is the take-off altitude when NAV_TAKEOFF gives
//!   none. The others are read-only facts about the SITL, or (COM_RC_IN_MODE)
//!   stored for ground stations and otherwise without effect.

use crate::fc::Gains;

/// The type of a parameter on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// MAV_PARAM_TYPE_INT32 (whole numbers).
    Int32,
    /// MAV_PARAM_TYPE_REAL32.
    Real32,
}

/// Who may change a parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Nobody (a fact about this SITL).
    ReadOnly,
    /// Anybody, any time.
    Always,
    /// Only while disarmed (flight-controller limits).
    Disarmed,
}

/// One parameter's definition.
#[derive(Debug, Clone, Copy)]
pub struct ParamDef {
    /// PX4 name (≤ 16 characters).
    pub name: &'static str,
    /// Wire type.
    pub kind: ParamKind,
    /// Smallest accepted value.
    pub min: f64,
    /// Largest accepted value.
    pub max: f64,
    /// Who may change it.
    pub access: Access,
}

const fn def(name: &'static str, kind: ParamKind, min: f64, max: f64, access: Access) -> ParamDef {
    ParamDef {
        name,
        kind,
        min,
        max,
        access,
    }
}

use Access::{Always, Disarmed, ReadOnly};
use ParamKind::{Int32, Real32};

/// Every parameter, in index order.
pub const DEFS: [ParamDef; 12] = [
    def("SYS_AUTOSTART", Int32, 0.0, 1e7, ReadOnly),
    def("MAV_SYS_ID", Int32, 1.0, 255.0, ReadOnly),
    def("MAV_TYPE", Int32, 0.0, 255.0, ReadOnly),
    def("SYS_FAILURE_EN", Int32, 0.0, 1.0, ReadOnly),
    def("COM_RC_IN_MODE", Int32, 0.0, 4.0, Always),
    def("MIS_TAKEOFF_ALT", Real32, 0.1, 100.0, Always),
    def("MPC_XY_VEL_MAX", Real32, 0.5, 20.0, Disarmed),
    def("MPC_Z_VEL_MAX_UP", Real32, 0.5, 8.0, Disarmed),
    def("MPC_Z_VEL_MAX_DN", Real32, 0.5, 4.0, Disarmed),
    def("MPC_TKO_SPEED", Real32, 0.2, 5.0, Disarmed),
    def("MPC_LAND_SPEED", Real32, 0.2, 2.0, Disarmed),
    def("MPC_TILTMAX_AIR", Real32, 10.0, 89.0, Disarmed),
];

/// Index of `MIS_TAKEOFF_ALT`.
const TAKEOFF_ALT: usize = 5;
/// First of the flight-controller limits.
const FIRST_GAIN: usize = 6;

/// Why a PARAM_SET was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ParamRejection {
    /// The parameter cannot be changed.
    #[error("read-only")]
    ReadOnly,
    /// Only while disarmed.
    #[error("can only be changed while disarmed")]
    Armed,
    /// NaN, infinite, not whole for an integer, or outside [min, max].
    #[error("value out of range")]
    OutOfRange,
}

/// Current values, index-aligned with [`DEFS`].
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    values: [f64; DEFS.len()],
}

impl Params {
    /// Values for an FC with `gains`, with failure injection allowed or not.
    pub fn new(gains: &Gains, allow_failure_injection: bool) -> Params {
        Params {
            values: [
                4001.0, // PX4 "Generic Quadcopter"
                f64::from(super::link::SYSTEM_ID),
                2.0, // MAV_TYPE_QUADROTOR
                if allow_failure_injection { 1.0 } else { 0.0 },
                4.0, // RC not required
                2.5, // PX4's default take-off altitude
                gains.max_vel_xy_m_s,
                gains.max_vel_up_m_s,
                gains.max_vel_down_m_s,
                gains.takeoff_speed_m_s,
                gains.land_speed_m_s,
                gains.max_tilt_rad.to_degrees(),
            ],
        }
    }

    /// Number of parameters.
    pub fn count(&self) -> u16 {
        DEFS.len() as u16
    }

    /// Index of `name`.
    pub fn find(&self, name: &str) -> Option<usize> {
        DEFS.iter().position(|d| d.name == name)
    }

    /// Value at `index`.
    pub fn value(&self, index: usize) -> Option<f64> {
        self.values.get(index).copied()
    }

    /// Take-off altitude when NAV_TAKEOFF names none (m).
    pub fn takeoff_altitude_m(&self) -> f64 {
        self.values[TAKEOFF_ALT]
    }

    /// Set `index` to `value`; `armed` says whether the vehicle is armed.
    /// Returns whether the flight-controller limits changed.
    pub fn set(&mut self, index: usize, value: f32, armed: bool) -> Result<bool, ParamRejection> {
        let d = DEFS.get(index).ok_or(ParamRejection::ReadOnly)?;
        let v = f64::from(value);
        match d.access {
            Access::ReadOnly => return Err(ParamRejection::ReadOnly),
            Access::Disarmed if armed => return Err(ParamRejection::Armed),
            _ => {}
        }
        if !(v.is_finite() && v >= d.min && v <= d.max) || (d.kind == ParamKind::Int32 && v.fract() != 0.0) {
            return Err(ParamRejection::OutOfRange);
        }
        self.values[index] = v;
        Ok(index >= FIRST_GAIN)
    }

    /// Write the flight-controller limits into `gains`.
    pub fn apply_to(&self, gains: &mut Gains) {
        let v = &self.values;
        gains.max_vel_xy_m_s = v[6];
        gains.max_vel_up_m_s = v[7];
        gains.max_vel_down_m_s = v[8];
        gains.takeoff_speed_m_s = v[9];
        gains.land_speed_m_s = v[10];
        gains.max_tilt_rad = v[11].to_radians();
    }
}

/// The `param_value` float of `value` for a parameter of `kind` (INT32 bytewise, like PX4).
pub fn encode(kind: ParamKind, value: f64) -> f32 {
    match kind {
        ParamKind::Int32 => f32::from_bits((value as i32) as u32),
        ParamKind::Real32 => value as f32,
    }
}

/// The number a PARAM_SET carries for a parameter of `kind`, given the type the sender named.
pub fn decode(kind: ParamKind, sent_as_int32: bool, param_value: f32) -> f32 {
    match kind {
        ParamKind::Int32 if sent_as_int32 => (param_value.to_bits() as i32) as f32,
        _ => param_value,
    }
}

/// A parameter name from a 16-byte MAVLink field (NUL-padded, maybe not NUL-terminated).
pub fn name_from_bytes(bytes: &[u8]) -> Option<&str> {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    std::str::from_utf8(&bytes[..end]).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use propguard_core::Airframe;

    #[test]
    fn names_fit_and_sets_are_checked() {
        assert!(DEFS.iter().all(|d| d.name.len() <= 16));
        let gains = Gains::for_airframe(&Airframe::paper());
        let mut p = Params::new(&gains, false);
        let i = p.find("MIS_TAKEOFF_ALT").unwrap();
        assert_eq!(p.set(i, 5.0, true), Ok(false));
        assert_eq!(p.takeoff_altitude_m(), 5.0);
        assert_eq!(p.set(i, f32::NAN, false), Err(ParamRejection::OutOfRange));
        assert_eq!(
            p.set(p.find("SYS_AUTOSTART").unwrap(), 1.0, false),
            Err(ParamRejection::ReadOnly)
        );
        let up = p.find("MPC_Z_VEL_MAX_UP").unwrap();
        assert_eq!(p.set(up, 2.0, true), Err(ParamRejection::Armed));
        assert_eq!(p.set(up, 2.0, false), Ok(true));
        assert_eq!(
            p.set(p.find("COM_RC_IN_MODE").unwrap(), 1.5, false),
            Err(ParamRejection::OutOfRange)
        );
        let mut g = gains.clone();
        p.apply_to(&mut g);
        assert_eq!(g.max_vel_up_m_s, 2.0);
        assert_eq!(g.max_vel_xy_m_s, gains.max_vel_xy_m_s);
        assert_eq!(name_from_bytes(b"MAV_SYS_ID\0\0\0\0\0\0"), Some("MAV_SYS_ID"));
        let bits = encode(ParamKind::Int32, 4001.0);
        assert_eq!(bits.to_bits(), 4001);
        assert_eq!(decode(ParamKind::Int32, true, bits), 4001.0);
        assert_eq!(decode(ParamKind::Int32, false, 3.0), 3.0);
        assert_eq!(encode(ParamKind::Real32, 2.5), 2.5);
        assert_eq!(name_from_bytes(b"MPC_Z_VEL_MAX_UP"), Some("MPC_Z_VEL_MAX_UP"));
    }
}
