//! Fuzzing the service loop (issue #9, part 1), target `daemon_loop`:
//! structurally valid but adversarial MAVLink flights — NaN/inf/huge
//! fields, strangers' sysid/compid, time going backwards, jumping or
//! wrapping, drops, duplicates, reordering, bit flips — through the real
//! loop (`daemon::run_loop`) with the real actuator backend. Invariants: no
//! panic, no hang, and every command the backend is given and every
//! SET_ACTUATOR_CONTROL_TARGET on the wire finite and in [0, 1]. Plausible
//! flights get the core to engage, so the commanding paths are what is
//! fuzzed, not only the refusals.
//!
//! Budget and regressions: see `tests/common/fuzz/mod.rs`.

mod common;
#[path = "common/fuzz/mod.rs"]
mod fuzz;

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use fuzz::cores::{command_ok, core_choice, make_core, CoreChoice, Coverage};
use fuzz::frames::{chunks, frame, message, rt, sender32, Script, AUTOPILOT, KEY};
use fuzz::{budget, fuzz, long_budget, ort, wild_f32, wild_us, Outcome};
use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use propguard::actuator::{ActuatorBackend, SetActuatorControlTarget};
use propguard::autopilot::Autopilot;
use propguard::daemon::{run_loop, LoopConfig};
use propguard::link::{Framing, MavLink, SigningKey};
use propguard_core::motors::MOTOR_COUNT;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use tokio_util::sync::CancellationToken;

/// Cases: (default run, long run).
const DAEMON_LOOP: (u32, u32) = (128, 10_000);

// ================================================================ target: the daemon loop

/// How a step's vehicle clock misbehaves.
#[derive(Debug, Clone)]
enum Glitch {
    Repeat,
    Back(u32),
    Jump(u32),
    Wrap,
}

/// One adversarial change to a plausible flight.
#[derive(Debug, Clone)]
enum Mutation {
    Field {
        step: usize,
        msg: usize,
        field: usize,
        value: f32,
    },
    Time {
        step: usize,
        glitch: Glitch,
    },
    Usec {
        step: usize,
        value: u64,
    },
    Sender {
        step: usize,
        msg: usize,
        sender: (u32, u8),
    },
    Drop {
        step: usize,
        msg: usize,
    },
    Duplicate {
        step: usize,
        msg: usize,
    },
    Reverse {
        step: usize,
    },
    Noise {
        step: usize,
        bytes: Vec<u8>,
    },
    Flip {
        step: usize,
        msg: usize,
        at: usize,
        xor: u8,
    },
    Active {
        step: usize,
        value: u32,
    },
    Insert {
        step: usize,
        message: Box<MavMessage>,
        sender: (u32, u8),
    },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let step = || 0usize..400;
    let msg = || 0usize..6;
    prop_oneof![
        6 => (step(), msg(), 0usize..10, wild_f32()).prop_map(|(step, msg, field, value)| Mutation::Field { step, msg, field, value }),
        3 => (step(), prop_oneof![
            Just(Glitch::Repeat),
            Just(Glitch::Wrap),
            (1u32..100_000).prop_map(Glitch::Back),
            any::<u32>().prop_map(Glitch::Back),
            (1u32..10_000).prop_map(Glitch::Jump),
            any::<u32>().prop_map(Glitch::Jump),
        ]).prop_map(|(step, glitch)| Mutation::Time { step, glitch }),
        1 => (step(), wild_us()).prop_map(|(step, value)| Mutation::Usec { step, value }),
        1 => (step(), msg(), sender32()).prop_map(|(step, msg, sender)| Mutation::Sender { step, msg, sender }),
        1 => (step(), msg()).prop_map(|(step, msg)| Mutation::Drop { step, msg }),
        1 => (step(), msg()).prop_map(|(step, msg)| Mutation::Duplicate { step, msg }),
        1 => step().prop_map(|step| Mutation::Reverse { step }),
        1 => (step(), prop::collection::vec(any::<u8>(), 0..64)).prop_map(|(step, bytes)| Mutation::Noise { step, bytes }),
        1 => (step(), msg(), 0usize..300, 1u8..=255).prop_map(|(step, msg, at, xor)| Mutation::Flip { step, msg, at, xor }),
        1 => (step(), any::<u32>()).prop_map(|(step, value)| Mutation::Active { step, value }),
        2 => (step(), message(), sender32()).prop_map(|(step, message, sender)| Mutation::Insert { step, message: Box::new(message), sender }),
    ]
}

/// A plausible hover or wobble (so the core engages and commands), with mutations.
#[derive(Debug, Clone)]
struct Flight {
    start_ms: u32,
    steps: usize,
    height_m: f32,
    tilt_rad: f32,
    rate_rad_s: f32,
    outputs: [f32; 4],
    odometry: bool,
    mutations: Vec<Mutation>,
    signing: bool,
    stream: Option<Vec<usize>>,
    core: CoreChoice,
}

fn flight() -> impl Strategy<Value = Flight> {
    (
        (
            prop_oneof![3 => 0u32..100_000, 1 => Just(u32::MAX - 500), 1 => any::<u32>()],
            20usize..250,
            prop_oneof![3 => 1.0f32..10.0, 1 => -1.0f32..2.0],
            0.0f32..0.8,
            0.0f32..4.0,
            prop::array::uniform4(0.0f32..1.0),
            any::<bool>(),
        ),
        prop::collection::vec(mutation(), 0..24),
        prop::bool::weighted(0.2),
        prop::option::weighted(0.2, prop::collection::vec(1usize..200, 1..5)),
        core_choice(),
    )
        .prop_map(
            |(
                (start_ms, steps, height_m, tilt_rad, rate_rad_s, outputs, odometry),
                mutations,
                signing,
                stream,
                core,
            )| Flight {
                start_ms,
                steps,
                height_m,
                tilt_rad,
                rate_rad_s,
                outputs,
                odometry,
                mutations,
                signing,
                stream,
                core,
            },
        )
}

/// Set float field `field` of `m` (modulo its float fields).
fn set_field(m: &mut MavMessage, field: usize, v: f32) {
    match m {
        MavMessage::ATTITUDE_QUATERNION(d) => {
            let f = [
                &mut d.q1,
                &mut d.q2,
                &mut d.q3,
                &mut d.q4,
                &mut d.rollspeed,
                &mut d.pitchspeed,
                &mut d.yawspeed,
            ];
            *f.into_iter().nth(field % 7).unwrap() = v;
        }
        MavMessage::LOCAL_POSITION_NED(d) => {
            let f = [&mut d.x, &mut d.y, &mut d.z, &mut d.vx, &mut d.vy, &mut d.vz];
            *f.into_iter().nth(field % 6).unwrap() = v;
        }
        MavMessage::ODOMETRY(d) => match field % 10 {
            i @ 0..=3 => d.q[i] = v,
            4 => d.x = v,
            5 => d.y = v,
            6 => d.z = v,
            7 => d.vx = v,
            8 => d.vy = v,
            _ => d.vz = v,
        },
        MavMessage::ACTUATOR_OUTPUT_STATUS(d) => d.actuator[field % 4] = v,
        MavMessage::POSITION_TARGET_LOCAL_NED(d) => {
            let f = [&mut d.x, &mut d.y, &mut d.z];
            *f.into_iter().nth(field % 3).unwrap() = v;
        }
        _ => {}
    }
}

/// The flight's datagrams (one per message, noise as its own datagram).
fn flight_datagrams(f: &Flight) -> Vec<Vec<u8>> {
    let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new(KEY, 0, true, false));
    let at = |step: usize| step % f.steps;
    let mut clock = f.start_ms;
    let mut out = Vec::new();
    let mut seq = 0u8;
    for i in 0..f.steps {
        let mut usec: Option<u64> = None;
        clock = clock.wrapping_add(10);
        for m in &f.mutations {
            match m {
                Mutation::Time { step, glitch } if at(*step) == i => match glitch {
                    Glitch::Repeat => clock = clock.wrapping_sub(10),
                    Glitch::Back(d) => clock = clock.wrapping_sub(*d),
                    Glitch::Jump(d) => clock = clock.wrapping_add(*d),
                    Glitch::Wrap => clock = u32::MAX - 15,
                },
                Mutation::Usec { step, value } if at(*step) == i => usec = Some(*value),
                _ => {}
            }
        }
        let s = i as f32;
        let (roll, pitch, yaw) = (
            f.tilt_rad * (0.05 * s).sin(),
            f.tilt_rad * (0.07 * s).cos(),
            0.01 * s,
        );
        let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let w = [0.3, 0.5, 0.7].map(|k: f32| f.rate_rad_s * (k * s).sin());
        let usec = usec.unwrap_or(u64::from(clock) * 1000);
        let mut msgs: Vec<(u32, u8, MavMessage)> = Vec::new();
        let ap = |m| (1u32, 1u8, m);
        if i % 10 == 0 {
            msgs.push(ap(MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
                base_mode: dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                ..Default::default()
            })));
            msgs.push(ap(MavMessage::EXTENDED_SYS_STATE(
                dialect::EXTENDED_SYS_STATE_DATA {
                    landed_state: dialect::MavLandedState::MAV_LANDED_STATE_IN_AIR,
                    ..Default::default()
                },
            )));
            msgs.push(ap(MavMessage::POSITION_TARGET_LOCAL_NED(
                dialect::POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms: clock,
                    z: -f.height_m,
                    coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                    ..Default::default()
                },
            )));
        }
        msgs.push(ap(MavMessage::ATTITUDE_QUATERNION(
            dialect::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: clock,
                q1: q.w,
                q2: q.i,
                q3: q.j,
                q4: q.k,
                rollspeed: w[0],
                pitchspeed: w[1],
                yawspeed: w[2],
                ..Default::default()
            },
        )));
        let (x, vx) = (0.5 * (0.01 * s).sin(), 0.005 * (0.01 * s).cos());
        msgs.push(ap(if f.odometry {
            MavMessage::ODOMETRY(dialect::ODOMETRY_DATA {
                time_usec: usec,
                x,
                z: -f.height_m,
                q: [q.w, q.i, q.j, q.k],
                vx,
                frame_id: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: dialect::MavFrame::MAV_FRAME_BODY_FRD,
                ..Default::default()
            })
        } else {
            MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
                time_boot_ms: clock,
                x,
                z: -f.height_m,
                vx,
                ..Default::default()
            })
        }));
        let mut actuator = [0.0f32; 32];
        for k in 0..4 {
            actuator[k] = (f.outputs[k] + 0.05 * (0.1 * s + k as f32).sin()).clamp(0.0, 1.0);
        }
        msgs.push(ap(MavMessage::ACTUATOR_OUTPUT_STATUS(
            dialect::ACTUATOR_OUTPUT_STATUS_DATA {
                time_usec: usec,
                active: 4,
                actuator,
            },
        )));
        let mut noise = Vec::new();
        let mut flips = Vec::new();
        for m in &f.mutations {
            let n = msgs.len();
            match m {
                Mutation::Field {
                    step,
                    msg,
                    field,
                    value,
                } if at(*step) == i => set_field(&mut msgs[msg % n].2, *field, *value),
                Mutation::Sender { step, msg, sender } if at(*step) == i => {
                    (msgs[msg % n].0, msgs[msg % n].1) = *sender
                }
                Mutation::Drop { step, msg } if at(*step) == i && n > 1 => {
                    msgs.remove(msg % n);
                }
                Mutation::Duplicate { step, msg } if at(*step) == i => {
                    let d = msgs[msg % n].clone();
                    msgs.insert(msg % n, d);
                }
                Mutation::Reverse { step } if at(*step) == i => msgs.reverse(),
                Mutation::Noise { step, bytes } if at(*step) == i => noise.push(bytes.clone()),
                Mutation::Flip {
                    step,
                    msg,
                    at: b,
                    xor,
                } if at(*step) == i => flips.push((msg % n, *b, *xor)),
                Mutation::Active { step, value } if at(*step) == i => {
                    for (_, _, m) in msgs.iter_mut() {
                        if let MavMessage::ACTUATOR_OUTPUT_STATUS(d) = m {
                            d.active = *value;
                        }
                    }
                }
                Mutation::Insert {
                    step,
                    message,
                    sender,
                } if at(*step) == i => msgs.insert(0, (sender.0, sender.1, (**message).clone())),
                _ => {}
            }
        }
        for (k, (sys, comp, m)) in msgs.iter().enumerate() {
            let h = MavHeader {
                system_id: *sys,
                component_id: *comp,
                sequence: seq,
            };
            seq = seq.wrapping_add(1);
            let mut b = frame(h, m, f.signing.then_some(&signing));
            for &(_, at, xor) in flips.iter().filter(|(j, _, _)| *j == k) {
                let n = b.len();
                b[at % n] ^= xor;
            }
            out.push(b);
        }
        out.extend(noise);
    }
    out
}

/// Each command the backend was given, and the message it made of it.
type BackendLog = Arc<Mutex<Vec<([f32; MOTOR_COUNT], Option<MavMessage>)>>>;

/// The real backend, checked: what it is given and what it emits.
#[derive(Debug)]
struct Checked {
    log: BackendLog,
}

impl ActuatorBackend for Checked {
    fn name(&self) -> &'static str {
        "checked set_actuator_control_target"
    }

    fn message(&mut self, command: &[f32; MOTOR_COUNT], target: (u8, u8), t_us: u64) -> Option<MavMessage> {
        let m = SetActuatorControlTarget.message(command, target, t_us);
        self.log.lock().unwrap().push((*command, m.clone()));
        m
    }
}

fn controls_ok(d: &dialect::SET_ACTUATOR_CONTROL_TARGET_DATA) -> bool {
    d.controls.iter().all(|v| v.is_finite())
        && d.controls[..MOTOR_COUNT].iter().all(|v| (0.0..=1.0).contains(v))
        && d.controls[MOTOR_COUNT..].iter().all(|v| *v == 0.0)
        && d.group_mlx == 0
}

fn target_daemon_loop(cases: u32, random: bool) -> Outcome {
    let cov = Coverage::default();
    let onnx = ort();
    let out = fuzz("daemon_loop", file!(), cases, random, flight(), |f| {
        let datagrams = flight_datagrams(&f);
        let (incoming, framing) = match &f.stream {
            Some(sizes) => (chunks(&datagrams.concat(), sizes), Framing::Stream),
            None => (datagrams.into(), Framing::Datagram),
        };
        let done = CancellationToken::new();
        let sent = Arc::new(Mutex::new(Vec::new()));
        let transport = Script {
            incoming,
            framing,
            sent: sent.clone(),
            done: Some(done.clone()),
            drained: false,
        };
        let key = SigningKey::from_bytes(KEY);
        let mav = MavLink::new(transport, (1, 191), AUTOPILOT, Duration::from_millis(2))
            .with_signing(f.signing.then_some(&key));
        let core = make_core(f.core, onnx);
        let log = Arc::new(Mutex::new(Vec::new()));
        let backend = Box::new(Checked { log: log.clone() });
        let config = LoopConfig {
            stream_hz: 100.0,
            reclaim_after: Duration::from_millis(15),
            link_timeout: Duration::from_millis(500),
            autopilot: Some(Autopilot::Px4),
            pwm_range_us: (1000.0, 2000.0),
            model_file: None,
            engagement_file: None,
            motor_curve: None,
            record_all_topics: false,
        };
        let report = rt().block_on(async {
            tokio::time::timeout(
                Duration::from_secs(15),
                run_loop(mav, core, backend, None, config, None, None, done),
            )
            .await
        });
        let report = report
            .map_err(|_| TestCaseError::fail("run_loop hangs"))?
            .map_err(|e| TestCaseError::fail(format!("run_loop: {e}")))?;
        let log = log.lock().unwrap();
        for (c, m) in log.iter() {
            prop_assert!(command_ok(c), "the backend was given {c:?}");
            match m {
                Some(MavMessage::SET_ACTUATOR_CONTROL_TARGET(d)) => {
                    prop_assert!(controls_ok(d), "emitted {d:?}");
                    prop_assert_eq!(&d.controls[..MOTOR_COUNT], &c[..]);
                    prop_assert_eq!((d.target_system, d.target_component), AUTOPILOT);
                }
                other => prop_assert!(false, "the backend refused {c:?}: {other:?}"),
            }
        }
        let mut on_wire = 0u64;
        for d in sent.lock().unwrap().iter() {
            let mut reader = MavlinkReader::new(&d[..]);
            while let Ok((_, m)) = reader.read_message_signed::<MavMessage>(MavlinkVersion::V2, None) {
                if let MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) = m {
                    on_wire += 1;
                    prop_assert!(controls_ok(&d), "on the wire: {d:?}");
                }
            }
        }
        prop_assert_eq!(on_wire, report.commands_sent);
        prop_assert_eq!(on_wire, log.len() as u64);
        cov.ticks.fetch_add(report.ticks, Ordering::Relaxed);
        cov.commands.fetch_add(on_wire, Ordering::Relaxed);
        cov.accepted.fetch_add(report.link.accepted, Ordering::Relaxed);
        cov.garbage.fetch_add(report.link.garbage, Ordering::Relaxed);
        cov.events(&report.events);
        Ok(())
    });
    cov.print("daemon_loop");
    out
}

#[test]
fn fuzz_daemon_loop() {
    let (cases, random) = budget(DAEMON_LOOP);
    target_daemon_loop(cases, random).check();
}

/// The fixed long budget, with a random seed (scripts/robustness.sh):
/// `cargo test --test fuzz_daemon_loop -- --ignored --nocapture`.
#[test]
#[ignore = "long: minutes; run by hand (see tests/common/fuzz/mod.rs)"]
fn fuzz_long_budget() {
    long_budget(|| vec![target_daemon_loop(DAEMON_LOOP.1, true)]);
}
