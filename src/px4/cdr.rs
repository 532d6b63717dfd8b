//! A PX4 message's body on the wire: plain CDR (XCDR1), little endian, the
//! encoding PX4's uXRCE-DDS client reads (Micro-CDR) and the Agent's Fast
//! DDS forwards. Written by hand from [`Px4Message::fields`], the list
//! `tests/px4_msgs.rs` holds to PX4's `msg/*.msg`, so that the fields a test
//! checks are the bytes that fly; a serde CDR serializer would need a second
//! copy of every struct in wire order.
//!
//! The rules, for the flat messages the daemon sends: each primitive is
//! aligned to its own size (8 for `uint64` and `float64`) from the start of
//! the body, a fixed array is its elements without a length, and nothing
//! pads the end. The 4-byte encapsulation header (`00 01 00 00`, CDR_LE) is
//! the DDS writer's ([`ENCAPSULATION_CDR_LE`]).

use super::msgs::{FieldValue, Px4Message};

/// RTPS's encapsulation identifier of plain CDR, little endian.
pub const ENCAPSULATION_CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// `message`'s CDR body.
pub fn encode<M: Px4Message>(message: &M) -> Vec<u8> {
    let mut body = Vec::with_capacity(96);
    for (_, value) in message.fields() {
        put(&mut body, &value);
    }
    body
}

/// One primitive: aligned to its own size, then its little-endian bytes.
fn put_primitive<const N: usize>(body: &mut Vec<u8>, bytes: [u8; N]) {
    while !body.len().is_multiple_of(N) {
        body.push(0);
    }
    body.extend_from_slice(&bytes);
}

fn put(body: &mut Vec<u8>, value: &FieldValue) {
    match value {
        FieldValue::Bool(v) => put_primitive(body, [u8::from(*v)]),
        FieldValue::U8(v) => put_primitive(body, [*v]),
        FieldValue::U16(v) => put_primitive(body, v.to_le_bytes()),
        FieldValue::U32(v) => put_primitive(body, v.to_le_bytes()),
        FieldValue::U64(v) => put_primitive(body, v.to_le_bytes()),
        FieldValue::F32(v) => put_primitive(body, v.to_le_bytes()),
        FieldValue::F64(v) => put_primitive(body, v.to_le_bytes()),
        FieldValue::F32Array(values) => {
            for v in values {
                put_primitive(body, v.to_le_bytes());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::px4::msgs::{ActuatorMotors, OffboardControlMode, VehicleCommand};

    #[test]
    fn offboard_control_mode_is_a_stamp_and_seven_flags() {
        let body = encode(&OffboardControlMode::direct_actuator(0x0102_0304_0506_0708));
        assert_eq!(
            body,
            [8, 7, 6, 5, 4, 3, 2, 1, 0, 0, 0, 0, 0, 0, 1],
            "direct_actuator last"
        );
    }

    #[test]
    fn actuator_motors_pads_two_bytes_after_its_flags() {
        let mut control = [f32::NAN; 12];
        control[0] = 0.25;
        let body = encode(&ActuatorMotors {
            timestamp_us: 0,
            timestamp_sample_us: 0,
            reversible_flags: 0xABCD,
            control,
        });
        assert_eq!(body.len(), 8 + 8 + 2 + 2 + 12 * 4);
        assert_eq!(body[16..20], [0xCD, 0xAB, 0, 0]);
        assert_eq!(body[20..24], 0.25f32.to_le_bytes());
        assert!(f32::from_le_bytes(body[24..28].try_into().unwrap()).is_nan());
    }

    #[test]
    fn vehicle_command_aligns_its_doubles_and_pads_before_source_component() {
        let mut c = VehicleCommand::offboard_mode(0, (1, 1), (42, 191));
        c.param5 = 1.5;
        let body = encode(&c);
        assert_eq!(body.len(), 56);
        assert_eq!(body[8..12], 1.0f32.to_le_bytes(), "param1: custom mode enabled");
        assert_eq!(body[12..16], 6.0f32.to_le_bytes(), "param2: offboard");
        assert_eq!(body[24..32], 1.5f64.to_le_bytes(), "param5 at 24, 8-aligned");
        assert_eq!(body[44..48], 176u32.to_le_bytes());
        assert_eq!(body[48..51], [1, 1, 42], "targets, source system");
        assert_eq!(body[51], 0, "padding");
        assert_eq!(body[52..54], 191u16.to_le_bytes());
        assert_eq!(body[54..56], [0, 1], "confirmation, from_external");
    }
}
