//! Fuzzing the decision core directly (issue #9, part 1), target
//! `core_telemetry`: any `Telemetry` sample (any f64, any time, back, a
//! jump) straight into `Supervisor::push` / `Supervisor::tick`, and ticks at any time.
//! Invariants: no panic, no hang, every command finite and in [0, 1]. The
//! core is fed wider values than MAVLink's f32 can carry, so that no
//! decoder upstream is what keeps it safe.
//!
//! Budget and regressions: see `tests/common/fuzz/mod.rs`; crashes found
//! so far are plain regression tests at the end of this file.

mod common;
#[path = "common/fuzz/mod.rs"]
mod fuzz;

use fuzz::cores::{core_choice, make_core, tick_checked, CoreChoice, Coverage};
use fuzz::{budget, fuzz, long_budget, wild_f64, wild_us, Outcome};
use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use propguard::autopilot::OutputDecoder;
use propguard::config::{AfterFault, DetectorKind, EngageMode};
use propguard_core::detect::VehicleTime;
use propguard_core::state::Telemetry;
use proptest::prelude::*;

/// Cases: (default run, long run).
const CORE_TELEMETRY: (u32, u32) = (512, 50_000);

// ================================================================ target: telemetry straight into the core

/// A sample's vehicle time: mostly a few ms after the previous one (so the
/// state is fresh and the core engages), sometimes back, a jump, or anything.
#[derive(Debug, Clone, Copy)]
enum When {
    After(u64),
    Back(u64),
    At(u64),
}

fn when() -> impl Strategy<Value = When> {
    prop_oneof![
        12 => (0u64..15_000).prop_map(When::After),
        1 => (0u64..200_000).prop_map(When::Back),
        1 => (0u64..10_000_000).prop_map(When::After),
        1 => wild_us().prop_map(When::At),
    ]
}

/// A sample (its time filled in from `When`), or a tick at a time (the
/// daemon ticks on attitude; a tick at any time must be safe too).
#[derive(Debug, Clone)]
enum CoreInput {
    Sample(When, Telemetry),
    Tick(When),
}

fn telemetry() -> impl Strategy<Value = Telemetry> {
    let t = VehicleTime::from_us(0);
    let v3 = || prop::array::uniform3(wild_f64());
    prop_oneof![
        3 => (prop::array::uniform4(wild_f64()), v3()).prop_map(move |(q_wxyz, rate_body_rad_s)| Telemetry::Attitude { t, q_wxyz, rate_body_rad_s }),
        3 => (v3(), v3()).prop_map(move |(position_ned_m, velocity_ned_m_s)| Telemetry::Position { t, position_ned_m, velocity_ned_m_s }),
        3 => prop::array::uniform4(prop_oneof![3 => 0.0f64..1.0, 1 => wild_f64()]).prop_flat_map(move |command| prop::array::uniform4(prop::bool::weighted(0.05)).prop_map(move |stopped| Telemetry::MotorOutputs { t, command, stopped })),
        1 => v3().prop_map(|position_ned_m| Telemetry::PositionTarget { position_ned_m }),
        1 => (prop::option::weighted(0.5, prop::bool::weighted(0.9)), any::<Option<bool>>()).prop_map(|(armed, in_air)| Telemetry::Status { armed, in_air }),
    ]
}

/// `sample` stamped at `t`.
fn stamped(sample: Telemetry, t: VehicleTime) -> Telemetry {
    match sample {
        Telemetry::Attitude {
            q_wxyz,
            rate_body_rad_s,
            ..
        } => Telemetry::Attitude {
            t,
            q_wxyz,
            rate_body_rad_s,
        },
        Telemetry::Position {
            position_ned_m,
            velocity_ned_m_s,
            ..
        } => Telemetry::Position {
            t,
            position_ned_m,
            velocity_ned_m_s,
        },
        Telemetry::MotorOutputs { command, stopped, .. } => Telemetry::MotorOutputs { t, command, stopped },
        other => other,
    }
}

fn target_core_telemetry(cases: u32, random: bool) -> Outcome {
    let cov = Coverage::default();
    let strategy = (
        core_choice(),
        prop::collection::vec(
            prop_oneof![
                12 => (when(), telemetry()).prop_map(|(w, s)| CoreInput::Sample(w, s)),
                1 => when().prop_map(CoreInput::Tick),
            ],
            1..300,
        ),
    );
    let out = fuzz(
        "core_telemetry",
        file!(),
        cases,
        random,
        strategy,
        |(choice, inputs)| {
            let mut core = make_core(choice, false);
            core.push(&Telemetry::Status {
                armed: Some(true),
                in_air: Some(true),
            });
            let mut clock = 1_000_000u64;
            let mut advance = |w: When| {
                clock = match w {
                    When::After(d) => clock.saturating_add(d),
                    When::Back(d) => clock.saturating_sub(d),
                    When::At(t) => t,
                };
                VehicleTime::from_us(clock)
            };
            for input in inputs {
                match input {
                    CoreInput::Sample(w, s) => {
                        if let Some(t) = core.push(&stamped(s, advance(w))) {
                            tick_checked(&mut core, t, &cov)?;
                        }
                    }
                    // The daemon ticks only at times the assembler took (≤ MAX_TIME_US).
                    CoreInput::Tick(w) => {
                        let t = advance(w);
                        if t.as_us() <= propguard_core::state::MAX_TIME_US {
                            tick_checked(&mut core, t, &cov)?;
                        }
                    }
                }
            }
            Ok(())
        },
    );
    cov.print("core_telemetry");
    out
}

#[test]
fn fuzz_core_telemetry() {
    let (cases, random) = budget(CORE_TELEMETRY);
    target_core_telemetry(cases, random).check();
}

/// The fixed long budget, with a random seed (scripts/robustness.sh):
/// `cargo test --test fuzz_core -- --ignored --nocapture`.
#[test]
#[ignore = "long: minutes; run by hand (see tests/common/fuzz/mod.rs)"]
fn fuzz_long_budget() {
    long_budget(|| vec![target_core_telemetry(CORE_TELEMETRY.1, true)]);
}

// ================================================================ reproducers of what the fuzzing found

/// A motor-output sample stamped past i64::MAX µs (ACTUATOR_OUTPUT_STATUS
/// carries any u64) made the residual detector's skew `g − c` overflow — a
/// panic with overflow checks, a wrapped time without (found by
/// `core_telemetry`). Samples stamped past `MAX_TIME_US` are now dropped at
/// the state assembler.
#[test]
fn a_time_beyond_i64_is_dropped_not_an_overflow() {
    for choice in [false, true] {
        let mut core = make_core(
            CoreChoice {
                engage: if choice {
                    EngageMode::Always
                } else {
                    EngageMode::OnFault
                },
                after_fault: AfterFault::Hold,
                detector: DetectorKind::Residual,
                residual_threshold: 40.0,
            },
            false,
        );
        core.push(&Telemetry::Status {
            armed: Some(true),
            in_air: Some(true),
        });
        let t_max = VehicleTime::from_us(propguard_core::state::MAX_TIME_US);
        core.push(&Telemetry::Position {
            t: t_max,
            position_ned_m: [0.0, 0.0, -2.0],
            velocity_ned_m_s: [0.0; 3],
        });
        let beyond = Telemetry::MotorOutputs {
            t: VehicleTime::from_us(1 << 63),
            command: [0.5; 4],
            stopped: [false; 4],
        };
        assert_eq!(core.push(&beyond), None);
        assert_eq!(core.assembler.rejected_bad_time, 1);
        let t = core
            .push(&Telemetry::Attitude {
                t: t_max,
                q_wxyz: [1.0, 0.0, 0.0, 0.0],
                rate_body_rad_s: [0.0; 3],
            })
            .expect("a new attitude");
        tick_checked(&mut core, t, &Coverage::default()).unwrap();
        // The same through the link: the sample never becomes telemetry the core takes.
        let m = MavMessage::ACTUATOR_OUTPUT_STATUS(dialect::ACTUATOR_OUTPUT_STATUS_DATA {
            time_usec: u64::MAX,
            active: 4,
            actuator: [0.5; 32],
        });
        let sample = OutputDecoder::new((1000.0, 2000.0))
            .telemetry(&m)
            .expect("telemetry");
        assert_eq!(core.push(&sample), None);
        assert_eq!(core.assembler.rejected_bad_time, 2);
    }
}
