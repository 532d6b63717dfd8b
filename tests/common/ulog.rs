//! A PX4 ULog writer for tests: telemetry samples as PX4 logs them
//! (`vehicle_attitude`, `vehicle_angular_velocity`, `vehicle_local_position`,
//! `actuator_motors`, `vehicle_status`, `vehicle_land_detected`), to replay a
//! SITL flight as a ULog. Test code: PropGuard reads ULogs, it never writes them.

use propguard_core::state::Telemetry;

fn message(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut m = (payload.len() as u16).to_le_bytes().to_vec();
    m.push(kind);
    m.extend_from_slice(payload);
    m
}

const TOPICS: [(&str, &str); 6] = [
    ("vehicle_attitude", "uint64_t timestamp;float[4] q;"),
    (
        "vehicle_angular_velocity",
        "uint64_t timestamp;uint64_t timestamp_sample;float[3] xyz;",
    ),
    (
        "vehicle_local_position",
        "uint64_t timestamp;float x;float y;float z;float vx;float vy;float vz;",
    ),
    (
        "actuator_motors",
        "uint64_t timestamp;uint64_t timestamp_sample;float[12] control;",
    ),
    ("vehicle_status", "uint64_t timestamp;uint8_t arming_state;"),
    ("vehicle_land_detected", "uint64_t timestamp;bool landed;"),
];

/// A ULog of `samples`; a sample without a time of its own (status) is
/// stamped with the last time before it.
pub fn write_ulog(samples: &[Telemetry]) -> Vec<u8> {
    let mut b = b"ULog\x01\x12\x35\x01".to_vec();
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend(message(b'B', &[0u8; 40]));
    let mut info = vec![16u8];
    info.extend_from_slice(b"char[8] sys_name");
    info.extend_from_slice(b"PX4_TEST");
    b.extend(message(b'I', &info));
    for (name, fields) in TOPICS {
        b.extend(message(b'F', format!("{name}:{fields}").as_bytes()));
    }
    for (id, (name, _)) in TOPICS.iter().enumerate() {
        let mut a = vec![0u8];
        a.extend_from_slice(&(id as u16).to_le_bytes());
        a.extend_from_slice(name.as_bytes());
        b.extend(message(b'A', &a));
    }
    let mut last_us = 0u64;
    let data = |b: &mut Vec<u8>, id: u16, t_us: u64, values: &[f32], extra: &[u8]| {
        let mut d = id.to_le_bytes().to_vec();
        d.extend_from_slice(&t_us.to_le_bytes());
        for v in values {
            d.extend_from_slice(&v.to_le_bytes());
        }
        d.extend_from_slice(extra);
        b.extend(message(b'D', &d));
    };
    for s in samples {
        if let Some(t) = s.time() {
            last_us = t.as_us();
        }
        let t = last_us;
        let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        match *s {
            Telemetry::Attitude {
                q_wxyz,
                rate_body_rad_s,
                ..
            } => {
                // The angular velocity: timestamp_sample, then xyz.
                let mut extra = t.to_le_bytes().to_vec();
                for v in f(&rate_body_rad_s) {
                    extra.extend_from_slice(&v.to_le_bytes());
                }
                data(&mut b, 1, t, &[], &extra);
                data(&mut b, 0, t, &f(&q_wxyz), &[]);
            }
            Telemetry::Position {
                position_ned_m,
                velocity_ned_m_s,
                ..
            } => data(
                &mut b,
                2,
                t,
                &f(&[position_ned_m, velocity_ned_m_s].concat()),
                &[],
            ),
            Telemetry::MotorOutputs { command, stopped, .. } => {
                let mut control = [f32::NAN; 12];
                for i in 0..4 {
                    control[i] = if stopped[i] { f32::NAN } else { command[i] as f32 };
                }
                let mut extra = t.to_le_bytes().to_vec();
                for v in control {
                    extra.extend_from_slice(&v.to_le_bytes());
                }
                data(&mut b, 3, t, &[], &extra);
            }
            Telemetry::Status { armed, in_air } => {
                if let Some(a) = armed {
                    data(&mut b, 4, t, &[], &[if a { 2 } else { 1 }]);
                }
                if let Some(air) = in_air {
                    data(&mut b, 5, t, &[], &[u8::from(!air)]);
                }
            }
            Telemetry::PositionTarget { .. } => {}
        }
    }
    b
}
