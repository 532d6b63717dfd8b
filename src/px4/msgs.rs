//! The uORB messages the daemon sends to PX4 over its uXRCE-DDS bridge to
//! take over the motors (PX4 ≥ 1.15, offboard `direct_actuator`), as PX4
//! defines them in `msg/*.msg`. Copies of those definitions are in `px4/msg/`
//! and `tests/px4_msgs.rs` checks these types against them field by field.
//!
//! Field names carry units where PX4's do not (`timestamp_us`);
//! [`Px4Message::fields`] lists every field under PX4's own name and type,
//! in PX4's order, which is the order of the wire format and what the test
//! compares with the definitions.

/// A field's value, typed as PX4 types it.
#[derive(Debug, Clone, PartialEq)]
pub enum FieldValue {
    /// `bool`.
    Bool(bool),
    /// `uint8`.
    U8(u8),
    /// `uint16`.
    U16(u16),
    /// `uint32`.
    U32(u32),
    /// `uint64`.
    U64(u64),
    /// `float32`.
    F32(f32),
    /// `float64`.
    F64(f64),
    /// `float32[N]`.
    F32Array(Vec<f32>),
}

impl FieldValue {
    /// PX4's type name: `uint64`, `float32[12]`, …
    pub fn px4_type(&self) -> String {
        match self {
            FieldValue::Bool(_) => "bool".into(),
            FieldValue::U8(_) => "uint8".into(),
            FieldValue::U16(_) => "uint16".into(),
            FieldValue::U32(_) => "uint32".into(),
            FieldValue::U64(_) => "uint64".into(),
            FieldValue::F32(_) => "float32".into(),
            FieldValue::F64(_) => "float64".into(),
            FieldValue::F32Array(v) => format!("float32[{}]", v.len()),
        }
    }
}

/// A uORB message of the bridge.
pub trait Px4Message {
    /// uORB message name (`ActuatorMotors`), the file `msg/NAME.msg`.
    const NAME: &'static str;
    /// `MESSAGE_VERSION` of the definition (0 where it has none).
    const VERSION: u32;
    /// The bridge's topic as `dds_topics.yaml` names it.
    const TOPIC: &'static str;
    /// Every field, PX4's name and the value, in PX4's order.
    fn fields(&self) -> Vec<(&'static str, FieldValue)>;
}

/// `OffboardControlMode`: which setpoints the companion sends; streamed at
/// 2 Hz or more it is PX4's proof that the companion is alive, before and
/// during offboard mode.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OffboardControlMode {
    /// PX4 time (µs since its start).
    pub timestamp_us: u64,
    /// Position setpoints.
    pub position: bool,
    /// Velocity setpoints.
    pub velocity: bool,
    /// Acceleration setpoints.
    pub acceleration: bool,
    /// Attitude setpoints.
    pub attitude: bool,
    /// Body-rate setpoints.
    pub body_rate: bool,
    /// Thrust and torque setpoints.
    pub thrust_and_torque: bool,
    /// Motor and servo setpoints (`ActuatorMotors`): what PropGuard sends.
    pub direct_actuator: bool,
}

impl OffboardControlMode {
    /// Direct actuator control only, at `timestamp_us`.
    pub fn direct_actuator(timestamp_us: u64) -> OffboardControlMode {
        OffboardControlMode {
            timestamp_us,
            direct_actuator: true,
            ..OffboardControlMode::default()
        }
    }
}

impl Px4Message for OffboardControlMode {
    const NAME: &'static str = "OffboardControlMode";
    const VERSION: u32 = 0;
    const TOPIC: &'static str = "/fmu/in/offboard_control_mode";

    fn fields(&self) -> Vec<(&'static str, FieldValue)> {
        use FieldValue::{Bool, U64};
        vec![
            ("timestamp", U64(self.timestamp_us)),
            ("position", Bool(self.position)),
            ("velocity", Bool(self.velocity)),
            ("acceleration", Bool(self.acceleration)),
            ("attitude", Bool(self.attitude)),
            ("body_rate", Bool(self.body_rate)),
            ("thrust_and_torque", Bool(self.thrust_and_torque)),
            ("direct_actuator", Bool(self.direct_actuator)),
        ]
    }
}

/// Motor slots of `ActuatorMotors` (`NUM_CONTROLS`).
pub const ACTUATOR_MOTORS_CONTROLS: usize = 12;

/// `ActuatorMotors`: normalized thrust per motor output, in PX4's motor
/// order (`CA_ROTORn`); NaN stops (disarms) a motor, values below 0 mean
/// reverse thrust, which PropGuard never sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorMotors {
    /// PX4 time (µs since its start).
    pub timestamp_us: u64,
    /// PX4 time of the data the command answers (µs).
    pub timestamp_sample_us: u64,
    /// Which motors are reversible (a bit per motor).
    pub reversible_flags: u16,
    /// Normalized thrust in [0, 1] per motor output; NaN for unused outputs.
    pub control: [f32; ACTUATOR_MOTORS_CONTROLS],
}

impl Px4Message for ActuatorMotors {
    const NAME: &'static str = "ActuatorMotors";
    const VERSION: u32 = 0;
    const TOPIC: &'static str = "/fmu/in/actuator_motors";

    fn fields(&self) -> Vec<(&'static str, FieldValue)> {
        use FieldValue::{F32Array, U16, U64};
        vec![
            ("timestamp", U64(self.timestamp_us)),
            ("timestamp_sample", U64(self.timestamp_sample_us)),
            ("reversible_flags", U16(self.reversible_flags)),
            ("control", F32Array(self.control.to_vec())),
        ]
    }
}

/// `VehicleCommand`: a MAVLink-style command inside PX4.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VehicleCommand {
    /// PX4 time (µs since its start).
    pub timestamp_us: u64,
    /// Parameters 1–4.
    pub param1: f32,
    /// Parameter 2.
    pub param2: f32,
    /// Parameter 3.
    pub param3: f32,
    /// Parameter 4.
    pub param4: f32,
    /// Parameter 5.
    pub param5: f64,
    /// Parameter 6.
    pub param6: f64,
    /// Parameter 7.
    pub param7: f32,
    /// Command id (`VEHICLE_CMD_*`).
    pub command: u32,
    /// System that executes it.
    pub target_system: u8,
    /// Component that executes it (0: all).
    pub target_component: u8,
    /// Sending system.
    pub source_system: u8,
    /// Sending component.
    pub source_component: u16,
    /// 0 on first transmission.
    pub confirmation: u8,
    /// Sent from outside PX4.
    pub from_external: bool,
}

/// `VEHICLE_CMD_DO_SET_MODE`.
pub const VEHICLE_CMD_DO_SET_MODE: u32 = 176;
/// `MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`: param1 of DO_SET_MODE for a PX4 mode.
pub const MODE_FLAG_CUSTOM_MODE_ENABLED: f32 = 1.0;
/// PX4's custom main mode OFFBOARD (`PX4_CUSTOM_MAIN_MODE_OFFBOARD`).
pub const PX4_CUSTOM_MAIN_MODE_OFFBOARD: u8 = 6;

impl VehicleCommand {
    /// Switch `target` (system, component) to offboard mode, from `source`.
    pub fn offboard_mode(timestamp_us: u64, target: (u8, u8), source: (u8, u16)) -> VehicleCommand {
        VehicleCommand {
            timestamp_us,
            param1: MODE_FLAG_CUSTOM_MODE_ENABLED,
            param2: f32::from(PX4_CUSTOM_MAIN_MODE_OFFBOARD),
            command: VEHICLE_CMD_DO_SET_MODE,
            target_system: target.0,
            target_component: target.1,
            source_system: source.0,
            source_component: source.1,
            from_external: true,
            ..VehicleCommand::default()
        }
    }
}

impl Px4Message for VehicleCommand {
    const NAME: &'static str = "VehicleCommand";
    const VERSION: u32 = 0;
    const TOPIC: &'static str = "/fmu/in/vehicle_command";

    fn fields(&self) -> Vec<(&'static str, FieldValue)> {
        use FieldValue::{Bool, F32, F64, U16, U32, U64, U8};
        vec![
            ("timestamp", U64(self.timestamp_us)),
            ("param1", F32(self.param1)),
            ("param2", F32(self.param2)),
            ("param3", F32(self.param3)),
            ("param4", F32(self.param4)),
            ("param5", F64(self.param5)),
            ("param6", F64(self.param6)),
            ("param7", F32(self.param7)),
            ("command", U32(self.command)),
            ("target_system", U8(self.target_system)),
            ("target_component", U8(self.target_component)),
            ("source_system", U8(self.source_system)),
            ("source_component", U16(self.source_component)),
            ("confirmation", U8(self.confirmation)),
            ("from_external", Bool(self.from_external)),
        ]
    }
}
