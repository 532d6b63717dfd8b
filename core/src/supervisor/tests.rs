//! The decision core driven directly with injected vehicle time: a scripted
//! detector and a constant policy stand in for the models (the real ONNX
//! policies fly in tests/daemon_sitl.rs), so that each transition, guard
//! and staleness rule is checked exactly.

use crate::detect::{Fault, Stage, VehicleTime, Verdict};
use crate::motors::{Motor, MotorHealth};
use crate::Airframe;

use super::{AfterFault, EngageMode, Event, Mode, Supervisor, SupervisorParams};
use crate::detector::{DetectorInput, FaultDetector};
use crate::policy::{InferenceError, Policies, PolicyInfo, PolicyModel};
use crate::shown_target::TargetShaping;
use crate::state::Telemetry;

/// Confirms `fault` from vehicle time `at` on; counts the inputs it saw.
#[derive(Debug)]
struct Scripted {
    script: Vec<(VehicleTime, Fault)>,
    stage: Stage,
    seen: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl FaultDetector for Scripted {
    fn name(&self) -> &'static str {
        "scripted"
    }
    fn stage(&self) -> Stage {
        self.stage
    }
    fn update(&mut self, _input: &DetectorInput, now: VehicleTime) -> Verdict {
        self.seen.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut v = Verdict::idle(self.stage, 40.0, 3);
        v.evaluated = true;
        if let Some((at, f)) = self.script.iter().rev().find(|(at, _)| *at <= now) {
            v.fault = *f;
            v.candidate = *f;
            v.probability = 0.99;
            v.confirmed_at = Some(*at);
            v.first_exceeded = Some(VehicleTime::from_us(at.as_us() - 20_000));
        }
        v
    }
    fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.stage = Stage::ThreeToTwo { first_failed };
    }
}

/// Always the same action (or NaN).
#[derive(Debug)]
struct Constant {
    info: PolicyInfo,
    value: f32,
}

impl PolicyModel for Constant {
    fn info(&self) -> &PolicyInfo {
        &self.info
    }
    fn act(&mut self, _obs: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        out.fill(self.value);
        Ok(())
    }
}

/// What a test policy for `canonical` says of itself.
fn info(canonical: MotorHealth) -> PolicyInfo {
    PolicyInfo {
        path: "test".into(),
        motors: canonical.working_count(),
        canonical,
        action_scale_n: 2.25,
        action_delay_steps: 0,
        attitude_error: crate::control::AttitudeError::RotationVector,
        dt_s: 0.01,
        history_steps: 0,
        airframe: "paper".into(),
        commit: None,
        shaping: None,
    }
}

fn policy(canonical: MotorHealth, value: f32) -> Box<dyn PolicyModel> {
    Box::new(Constant {
        info: info(canonical),
        value,
    })
}

fn m1() -> MotorHealth {
    MotorHealth::ALL_WORKING.with_failed(Motor::M1)
}

fn core(
    engage: EngageMode,
    script: Vec<(VehicleTime, Fault)>,
    value: f32,
) -> (Supervisor, std::sync::Arc<std::sync::atomic::AtomicU64>) {
    let config = SupervisorParams {
        engage,
        ..SupervisorParams::default()
    };
    core_with(config, script, value)
}

fn core_with(
    config: SupervisorParams,
    script: Vec<(VehicleTime, Fault)>,
    value: f32,
) -> (Supervisor, std::sync::Arc<std::sync::atomic::AtomicU64>) {
    let policies = Policies {
        four: Some(policy(MotorHealth::ALL_WORKING, value)),
        three: Some(policy(m1(), value)),
        two: Some(policy(m1().with_failed(Motor::M2), value)),
    };
    core_with_policies(config, script, policies)
}

fn core_with_policies(
    config: SupervisorParams,
    script: Vec<(VehicleTime, Fault)>,
    policies: Policies,
) -> (Supervisor, std::sync::Arc<std::sync::atomic::AtomicU64>) {
    let seen = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let detector = Scripted {
        script,
        stage: Stage::FourToThree,
        seen: seen.clone(),
    };
    let mut c = Supervisor::new(Airframe::paper(), config, Box::new(detector), policies);
    c.push(&Telemetry::Status {
        armed: Some(true),
        in_air: Some(true),
    });
    (c, seen)
}

/// Hover telemetry at `ms`.
fn feed(c: &mut Supervisor, ms: u64, with_position: bool) -> Option<VehicleTime> {
    let t = VehicleTime::from_ms(ms);
    let tick = c.push(&Telemetry::Attitude {
        t,
        q_wxyz: [1.0, 0.0, 0.0, 0.0],
        rate_body_rad_s: [0.0, 0.0, 0.0],
    });
    if with_position {
        c.push(&Telemetry::Position {
            t,
            position_ned_m: [0.0, 0.0, -5.0],
            velocity_ned_m_s: [0.0; 3],
        });
    }
    c.push(&Telemetry::MotorOutputs {
        t,
        command: [0.45; 4],
        stopped: [false; 4],
    });
    tick
}

#[test]
fn on_fault_mode_leaves_the_motors_to_the_autopilot_until_a_fault() {
    let (mut c, _) = core(EngageMode::OnFault, vec![], 0.0);
    for ms in (10..2000).step_by(10) {
        let t = feed(&mut c, ms, true).unwrap();
        let out = c.tick(t);
        assert!(out.command.is_none() && out.events.is_empty());
    }
    assert_eq!(c.mode(), Mode::Monitoring);
}

#[test]
fn single_then_opposite_failure_walks_four_three_two() {
    let script = vec![
        (VehicleTime::from_ms(1000), Fault::MotorLost(Motor::M3)),
        (VehicleTime::from_ms(2000), Fault::OppositeLost(Motor::M4)),
    ];
    let (mut c, _) = core(EngageMode::OnFault, script, 0.0);
    let mut events = vec![];
    let mut first_command_ms = None;
    for ms in (10..=3000).step_by(10) {
        let t = feed(&mut c, ms, true).unwrap();
        let out = c.tick(t);
        if let Some(cmd) = out.command {
            first_command_ms.get_or_insert(ms);
            let health = match c.mode() {
                Mode::Engaged { health, .. } => health,
                m => panic!("commands outside Engaged: {m:?}"),
            };
            for m in health.failed() {
                assert_eq!(cmd[m.index()], 0.0, "failed {m} commanded at {ms} ms");
            }
            assert!(cmd.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
        }
        events.extend(out.events);
    }
    assert_eq!(first_command_ms, Some(1000), "engages on the confirming tick");
    let kinds: Vec<String> = events
        .iter()
        .map(|e| match e {
            Event::Fault { motor, .. } => format!("fault {motor}"),
            Event::Engaged { health, .. } => format!("engaged {}", health.working_count()),
            other => format!("{other:?}"),
        })
        .collect();
    assert_eq!(kinds, ["fault M3", "engaged 3", "fault M4", "engaged 2"]);
    let pair = MotorHealth::ALL_WORKING
        .with_failed(Motor::M3)
        .with_failed(Motor::M4);
    assert!(matches!(c.mode(), Mode::Engaged { health, .. } if health == pair));
    match &events[0] {
        Event::Fault { latency_s, .. } => assert!((latency_s - 0.02).abs() < 1e-9),
        e => panic!("{e:?}"),
    }
}

#[test]
fn always_mode_flies_the_four_motor_policy_once_airborne() {
    let (mut c, _) = core(EngageMode::Always, vec![], 0.0);
    let t = feed(&mut c, 10, true).unwrap();
    let out = c.tick(t);
    assert!(matches!(c.mode(), Mode::Engaged { health, .. } if health == MotorHealth::ALL_WORKING));
    let cmd = out.command.expect("command");
    // Zero action, level and still: every motor at hover.
    let hover = (Airframe::paper().hover_thrust_per_motor_n() / Airframe::paper().motor_max_thrust_n) as f32;
    for v in cmd {
        assert!((v - hover).abs() < 1e-6, "{cmd:?} vs {hover}");
    }
}

#[test]
fn stale_state_feeds_nothing_and_commands_nothing() {
    let script = vec![(VehicleTime::from_ms(100), Fault::MotorLost(Motor::M1))];
    let (mut c, seen) = core(EngageMode::OnFault, script, 0.0);
    for ms in (10..=200).step_by(10) {
        let t = feed(&mut c, ms, true).unwrap();
        c.tick(t);
    }
    assert!(matches!(c.mode(), Mode::Engaged { .. }));
    let before = seen.load(std::sync::atomic::Ordering::Relaxed);
    // Position stops: after 50 ms it is stale.
    let mut stale_events = 0;
    for ms in (210..=400).step_by(10) {
        let t = feed(&mut c, ms, false).unwrap();
        let out = c.tick(t);
        stale_events += out
            .events
            .iter()
            .filter(|e| matches!(e, Event::Stale { .. }))
            .count();
        if ms > 250 {
            assert!(out.command.is_none(), "command from stale state at {ms} ms");
        }
    }
    assert_eq!(stale_events, 1, "stale is said once");
    let after = seen.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(after - before, 5, "detector fed only while fresh (210..=250 ms)");
    // Fresh again: commands resume.
    let t = feed(&mut c, 410, true).unwrap();
    assert!(c.tick(t).command.is_some());
}

#[test]
fn a_non_finite_policy_output_releases_the_motors() {
    let script = vec![(VehicleTime::from_ms(100), Fault::MotorLost(Motor::M2))];
    let (mut c, _) = core(EngageMode::OnFault, script, f32::NAN);
    let mut released = false;
    for ms in (10..=300).step_by(10) {
        let t = feed(&mut c, ms, true).unwrap();
        let out = c.tick(t);
        assert!(out.command.is_none(), "NaN reached a command at {ms} ms");
        released |= out.events.iter().any(|e| matches!(e, Event::Released { .. }));
    }
    assert!(released);
    assert_eq!(c.mode(), Mode::Released);
}

#[test]
fn non_finite_telemetry_never_becomes_state() {
    let (mut c, _) = core(EngageMode::Always, vec![], 0.0);
    c.push(&Telemetry::Attitude {
        t: VehicleTime::from_ms(10),
        q_wxyz: [f64::NAN, 0.0, 0.0, 0.0],
        rate_body_rad_s: [0.0; 3],
    });
    c.push(&Telemetry::Position {
        t: VehicleTime::from_ms(10),
        position_ned_m: [0.0, 0.0, -5.0],
        velocity_ned_m_s: [0.0; 3],
    });
    let out = c.tick(VehicleTime::from_ms(10));
    assert!(out.command.is_none());
    assert_eq!(c.assembler.rejected_non_finite, 1);
}

/// A state at `ms`: `height_m` up, tilted `tilt_rad` about x (and tilting at
/// `roll_rate` rad/s), moving at `speed_m_s` (north).
fn feed_at(
    c: &mut Supervisor,
    ms: u64,
    height_m: f64,
    (tilt_rad, roll_rate): (f64, f64),
    speed_m_s: f64,
) -> VehicleTime {
    let t = VehicleTime::from_ms(ms);
    let (s, co) = (tilt_rad / 2.0).sin_cos();
    let tick = c.push(&Telemetry::Attitude {
        t,
        q_wxyz: [co, s, 0.0, 0.0],
        rate_body_rad_s: [roll_rate, 0.0, 0.0],
    });
    c.push(&Telemetry::Position {
        t,
        position_ned_m: [0.0, 0.0, -height_m],
        velocity_ned_m_s: [speed_m_s, 0.0, 0.0],
    });
    c.push(&Telemetry::MotorOutputs {
        t,
        command: [0.45; 4],
        stopped: [false; 4],
    });
    tick.unwrap()
}

#[test]
fn landing_cuts_the_motors_only_low_level_and_slow_and_for_good() {
    let config = SupervisorParams {
        after_fault: AfterFault::Land,
        ..SupervisorParams::default()
    };
    let script = vec![(VehicleTime::from_ms(100), Fault::MotorLost(Motor::M1))];
    let (mut c, _) = core_with(config, script, 0.0);
    for ms in (10..=200).step_by(10) {
        let t = feed_at(&mut c, ms, 5.0, (0.0, 0.0), 0.0);
        c.tick(t);
    }
    assert!(matches!(c.mode(), Mode::Engaged { .. }));
    let mut ms = 200;
    let mut step = |c: &mut Supervisor, h: f64, tilt: (f64, f64), v: f64| {
        ms += 10;
        let t = feed_at(c, ms, h, tilt, v);
        c.tick(t).command.expect("engaged: a command every tick")
    };
    let flying = |cmd: [f32; 4]| cmd.iter().any(|&v| v > 0.0);
    // High up, or low but tilted, or tilting fast, or moving fast: keep flying.
    assert!(flying(step(&mut c, 1.0, (0.0, 0.0), 0.0)));
    assert!(
        flying(step(&mut c, 0.03, (0.45, 0.0), 0.0)),
        "cut while tilted 26°"
    );
    assert!(
        flying(step(&mut c, 0.03, (0.35, 5.0), 0.0)),
        "cut at 20° tilting 5 rad/s (≈ 40° at contact)"
    );
    assert!(
        flying(step(&mut c, 0.03, (0.0, 0.0), 0.8)),
        "cut while moving at 0.8 m/s"
    );
    assert!(
        flying(step(&mut c, 0.2, (0.0, 0.0), 0.0)),
        "cut 20 cm up (a 2 m/s drop)"
    );
    // Low, level and slow: motors off, and they stay off whatever follows.
    assert_eq!(step(&mut c, 0.03, (0.35, -2.0), 0.2), [0.0; 4]);
    assert_eq!(step(&mut c, 0.05, (0.5, 0.0), 0.5), [0.0; 4]);
    assert_eq!(step(&mut c, 0.0, (0.2, 0.0), 0.0), [0.0; 4]);
}

/// Hover telemetry at `ms` whose motor outputs report `stopped`.
fn feed_stopped(c: &mut Supervisor, ms: u64, stopped: [bool; 4]) -> VehicleTime {
    let t = VehicleTime::from_ms(ms);
    let tick = c.push(&Telemetry::Attitude {
        t,
        q_wxyz: [1.0, 0.0, 0.0, 0.0],
        rate_body_rad_s: [0.0; 3],
    });
    c.push(&Telemetry::Position {
        t,
        position_ned_m: [0.0, 0.0, -5.0],
        velocity_ned_m_s: [0.0; 3],
    });
    c.push(&Telemetry::MotorOutputs {
        t,
        command: stopped.map(|s| if s { 0.0 } else { 0.45 }),
        stopped,
    });
    tick.unwrap()
}

fn faults(events: &[Event]) -> Vec<(Motor, &'static str, f64)> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Fault {
                motor,
                detector,
                latency_s,
                ..
            } => Some((*motor, *detector, *latency_s)),
            _ => None,
        })
        .collect()
}

#[test]
fn a_motor_the_autopilot_reports_stopped_is_a_fault_after_two_reports() {
    let (mut c, _) = core(EngageMode::OnFault, vec![], 0.0);
    let mut events = Vec::new();
    for k in 0..10u64 {
        let t = feed_stopped(&mut c, 1000 + 10 * k, [false; 4]);
        events.extend(c.tick(t).events);
    }
    assert!(faults(&events).is_empty(), "all running: nothing");
    let t = feed_stopped(&mut c, 1100, [false, false, true, false]);
    assert!(faults(&c.tick(t).events).is_empty(), "one report is not enough");
    let t = feed_stopped(&mut c, 1110, [false, false, true, false]);
    let out = c.tick(t);
    let f = faults(&out.events);
    assert_eq!(f.len(), 1, "{:?}", out.events);
    assert_eq!((f[0].0, f[0].1), (Motor::M3, "autopilot-output"));
    assert!(
        (f[0].2 - 0.010).abs() < 1e-9,
        "latency from the first report: {}",
        f[0].2
    );
    assert!(matches!(c.mode(), Mode::Engaged { health, .. } if health.working_count() == 3));
    // Still reported stopped: not a second fault.
    let t = feed_stopped(&mut c, 1120, [false, false, true, false]);
    assert!(faults(&c.tick(t).events).is_empty());
}

#[test]
fn all_motors_stopped_or_on_the_ground_is_no_fault() {
    let (mut c, _) = core(EngageMode::OnFault, vec![], 0.0);
    for k in 0..5u64 {
        let t = feed_stopped(&mut c, 1000 + 10 * k, [true; 4]);
        assert!(
            faults(&c.tick(t).events).is_empty(),
            "a disarm or kill, not a motor failure"
        );
    }
    c.push(&Telemetry::Status {
        armed: Some(false),
        in_air: Some(false),
    });
    for k in 0..5u64 {
        let t = feed_stopped(&mut c, 2000 + 10 * k, [true, false, false, false]);
        assert!(faults(&c.tick(t).events).is_empty(), "not airborne");
    }
}

#[test]
fn engage_never_reports_both_faults_and_never_commands() {
    let script = vec![
        (VehicleTime::from_ms(1100), Fault::MotorLost(Motor::M1)),
        (VehicleTime::from_ms(1300), Fault::OppositeLost(Motor::M2)),
    ];
    let config = SupervisorParams {
        engage: EngageMode::Never,
        ..SupervisorParams::default()
    };
    let (mut c, _) = core_with(config, script, 0.0);
    let mut events = Vec::new();
    for k in 0..50u64 {
        let t = feed_stopped(&mut c, 1000 + 10 * k, [false; 4]);
        let out = c.tick(t);
        assert_eq!(out.command, None, "never commands");
        events.extend(out.events);
    }
    let f: Vec<Motor> = faults(&events).iter().map(|f| f.0).collect();
    assert_eq!(f, [Motor::M1, Motor::M2], "{events:?}");
    assert!(!events.iter().any(|e| matches!(e, Event::Engaged { .. })));
    assert_eq!(c.mode(), Mode::Monitoring);
}

#[test]
fn a_second_fault_no_policy_serves_keeps_the_three_motor_policy_flying() {
    let script = vec![
        (VehicleTime::from_ms(1000), Fault::MotorLost(Motor::M3)),
        (VehicleTime::from_ms(2000), Fault::OppositeLost(Motor::M4)),
    ];
    let (mut c, _) = core(EngageMode::OnFault, script, 0.0);
    // No 2-motor policy, as for airframes with only a 3-motor one.
    let (mut events, mut commands_after) = (Vec::new(), 0);
    c.drop_policy(2);
    for ms in (10..=3000).step_by(10) {
        let t = feed(&mut c, ms, true).unwrap();
        let out = c.tick(t);
        if ms > 2000 && out.command.is_some() {
            commands_after += 1;
        }
        events.extend(out.events);
    }
    assert!(
        events.iter().any(|e| matches!(e, Event::Unserved { .. })),
        "{events:?}"
    );
    assert!(
        !events.iter().any(|e| matches!(e, Event::Released { .. })),
        "{events:?}"
    );
    assert!(matches!(c.mode(), Mode::Engaged { health, .. } if health.working_count() == 3));
    assert_eq!(commands_after, 100, "the 3-motor policy flies on");
}

/// Zero action; keeps the position error (layout v1, m) of every input it sees.
#[derive(Debug)]
struct Recording {
    info: PolicyInfo,
    errors_m: std::sync::Arc<std::sync::Mutex<Vec<[f32; 3]>>>,
}

impl PolicyModel for Recording {
    fn info(&self) -> &PolicyInfo {
        &self.info
    }
    fn act(&mut self, obs: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        let i = crate::observation::V1_POSITION_ERROR;
        if let Ok(mut v) = self.errors_m.lock() {
            v.push([obs[i], obs[i + 1], obs[i + 2]]);
        }
        out.fill(0.0);
        Ok(())
    }
}

/// The position errors the 3-motor policy is shown over 3.1 s of a hover
/// at 5 m after M1 is lost at 0.1 s, the autopilot's target given by
/// `target_at(ms)`.
fn shown_errors(config: SupervisorParams, target_at: impl Fn(u64) -> [f64; 3]) -> Vec<[f32; 3]> {
    let script = vec![(VehicleTime::from_ms(100), Fault::MotorLost(Motor::M1))];
    let errors_m = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let policies = Policies {
        four: None,
        three: Some(Box::new(Recording {
            info: info(m1()),
            errors_m: errors_m.clone(),
        })),
        two: None,
    };
    let (mut c, _) = core_with_policies(config, script, policies);
    for ms in (10..=3100).step_by(10) {
        c.push(&Telemetry::PositionTarget {
            position_ned_m: target_at(ms),
        });
        let t = feed(&mut c, ms, true).unwrap();
        c.tick(t);
    }
    let v = errors_m.lock().map(|v| v.clone()).unwrap_or_default();
    v
}

/// The height errors the 3-motor policy is shown over 3 s of a hover 0.5 m
/// below the engaging target, with the trim gain `gain_per_s`.
fn shown_height_errors(gain_per_s: f64) -> Vec<f32> {
    let config = SupervisorParams {
        shaping: TargetShaping {
            vertical_trim_gain_per_s: gain_per_s,
            ..TargetShaping::DEFAULT
        },
        ..SupervisorParams::default()
    };
    shown_errors(config, |_| [0.0, 0.0, -5.5])
        .iter()
        .map(|e| e[2])
        .collect()
}

#[test]
fn a_jump_of_the_followed_target_is_shown_to_the_policy_as_a_ramp() {
    // The autopilot's target jumps 1 m east 1 s after the takeover.
    let target_at = |ms: u64| [0.0, if ms >= 1100 { 1.0 } else { 0.0 }, -5.0];
    let follow = SupervisorParams {
        after_fault: AfterFault::Follow,
        ..SupervisorParams::default()
    };
    let ramped: Vec<f32> = shown_errors(follow.clone(), target_at)
        .iter()
        .map(|e| e[1])
        .collect();
    // Commands from the confirming tick (0.1 s) on: the jump is seen at index 100.
    assert!(
        ramped[..100].iter().all(|&y| y.abs() < 1e-6),
        "{:?}",
        &ramped[..3]
    );
    let speed = follow.shaping.target_speed_m_s as f32;
    assert!(
        ramped
            .windows(2)
            .all(|w| (w[1] - w[0]).abs() <= speed * 0.01 + 1e-5),
        "no jump"
    );
    // 2 s into a 4 s ramp: half of the metre (the trim holds while it moves).
    assert!((ramped[300].abs() - 0.5).abs() < 0.01, "{}", ramped[300]);

    let unramped: Vec<f32> = shown_errors(
        SupervisorParams {
            shaping: TargetShaping {
                target_speed_m_s: 0.0,
                ..follow.shaping
            },
            ..follow
        },
        target_at,
    )
    .iter()
    .map(|e| e[1])
    .collect();
    assert!(
        (unramped[100].abs() - 1.0).abs() < 1e-6,
        "at once without the ramp: {}",
        unramped[100]
    );
}

#[test]
fn the_target_trim_shows_the_policy_its_integrated_height_error_and_is_off_at_zero_gain() {
    let off = shown_height_errors(0.0);
    assert_eq!(off.len(), 301, "commands from the confirming tick on");
    assert!(off.iter().all(|&z| (z - 0.5).abs() < 1e-6), "{:?}", &off[..3]);
    let on = shown_height_errors(0.3);
    assert!(
        (on[0] - 0.5).abs() < 1e-6,
        "nothing integrated on engaging: {}",
        on[0]
    );
    // 3 s of 0.5 m error at 0.3 /s: the target shown rises by 0.45 m.
    let last = *on.last().unwrap_or(&0.0);
    assert!((last - 0.95).abs() < 0.01, "{last}");
    assert!(
        on.windows(2).all(|w| w[1] >= w[0]),
        "the shift grows monotonically"
    );
}

/// Hover telemetry at `ms`, 5 m up, spinning at `yaw_rate_rad_s`.
fn feed_spinning(c: &mut Supervisor, ms: u64, yaw_rate_rad_s: f64) -> VehicleTime {
    let t = VehicleTime::from_ms(ms);
    let tick = c.push(&Telemetry::Attitude {
        t,
        q_wxyz: [1.0, 0.0, 0.0, 0.0],
        rate_body_rad_s: [0.0, 0.0, yaw_rate_rad_s],
    });
    c.push(&Telemetry::Position {
        t,
        position_ned_m: [0.0, 0.0, -5.0],
        velocity_ned_m_s: [0.0; 3],
    });
    tick.unwrap()
}

#[test]
fn a_restarted_core_flies_on_from_the_record_on_its_first_fresh_tick() {
    let script = vec![
        (VehicleTime::from_ms(1000), Fault::MotorLost(Motor::M3)),
        (VehicleTime::from_ms(1500), Fault::OppositeLost(Motor::M4)),
    ];
    let (mut first, _) = core(EngageMode::OnFault, script, 0.0);
    let mut record = None;
    for ms in (10..=1800).step_by(10) {
        let t = feed_spinning(&mut first, ms, -12.0);
        let out = first.tick(t);
        assert_eq!(out.engagement.is_some(), ms >= 1000, "at {ms} ms");
        record = out.engagement.or(record);
    }
    let record = record.expect("recorded while engaged");
    let pair = MotorHealth::ALL_WORKING
        .with_failed(Motor::M3)
        .with_failed(Motor::M4);
    assert_eq!((record.health, record.first_failed), (pair, Motor::M3));
    assert_eq!(record.t, VehicleTime::from_ms(1800));
    // The process dies; a new one (no detector verdicts at all) resumes.
    let (mut second, _) = core(EngageMode::OnFault, vec![], 0.0);
    second.resume(record);
    let out = {
        let t = feed_spinning(&mut second, 1950, -11.0);
        second.tick(t)
    };
    let cmd = out.command.expect("commands on the first fresh tick");
    assert!(
        cmd[Motor::M3.index()] == 0.0 && cmd[Motor::M4.index()] == 0.0,
        "{cmd:?}"
    );
    match &out.events[..] {
        [Event::Resumed { health, gap_s, .. }, Event::Engaged { target_ned_m, .. }] => {
            assert_eq!(*health, pair);
            assert!((gap_s - 0.15).abs() < 1e-9, "{gap_s}");
            assert_eq!(
                *target_ned_m, record.target_ned_m,
                "the recorded target, not a new one"
            );
        }
        e => panic!("{e:?}"),
    }
    assert!(matches!(second.mode(), Mode::Engaged { health, .. } if health == pair));
}

#[test]
fn a_record_the_telemetry_contradicts_or_engage_never_is_not_resumed() {
    let (mut first, _) = core(
        EngageMode::OnFault,
        vec![(VehicleTime::from_ms(1000), Fault::MotorLost(Motor::M2))],
        0.0,
    );
    let mut record = None;
    for ms in (10..=1500).step_by(10) {
        let t = feed_spinning(&mut first, ms, 8.0);
        record = first.tick(t).engagement.or(record);
    }
    let record = record.unwrap();
    for (engage, yaw_rate, expected) in [
        (EngageMode::OnFault, 0.0, "SpinGone"),
        (EngageMode::Never, 8.0, "EngageNever"),
    ] {
        let (mut second, _) = core(engage, vec![], 0.0);
        second.resume(record);
        let out = {
            let t = feed_spinning(&mut second, 1600, yaw_rate);
            second.tick(t)
        };
        assert!(out.command.is_none());
        match &out.events[..] {
            [Event::ResumeRefused { reason, .. }] => {
                assert!(format!("{reason:?}").starts_with(expected), "{reason:?}")
            }
            e => panic!("{e:?}"),
        }
        assert_eq!(second.mode(), Mode::Monitoring);
        // Refused once: the next ticks only monitor.
        assert!({
            let t = feed_spinning(&mut second, 1610, yaw_rate);
            second.tick(t)
        }
        .events
        .is_empty());
    }
}

/// Action `0.01·n` on its n-th call (n from 1); keeps every input it sees.
#[derive(Debug)]
struct Counting {
    info: PolicyInfo,
    inputs: std::sync::Arc<std::sync::Mutex<Vec<Vec<f32>>>>,
}

impl PolicyModel for Counting {
    fn info(&self) -> &PolicyInfo {
        &self.info
    }
    fn act(&mut self, input: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        let n = self.inputs.lock().map(|mut v| {
            v.push(input.to_vec());
            v.len()
        });
        out.fill(0.01 * n.unwrap_or(0) as f32);
        Ok(())
    }
}

#[test]
fn a_policy_with_memory_is_shown_its_own_past_actions_and_rates_from_the_engagement_on() {
    let script = vec![(VehicleTime::from_ms(100), Fault::MotorLost(Motor::M1))];
    let inputs = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let policies = Policies {
        four: None,
        three: Some(Box::new(Counting {
            info: PolicyInfo {
                history_steps: 2,
                ..info(m1())
            },
            inputs: inputs.clone(),
        })),
        two: None,
    };
    let (mut c, _) = core_with_policies(SupervisorParams::default(), script, policies);
    for ms in (10..=500).step_by(10) {
        let t = feed(&mut c, ms, true).unwrap();
        c.tick(t);
    }
    let seen = inputs.lock().map(|v| v.clone()).unwrap_or_default();
    assert!(seen.len() > 10, "{} inputs", seen.len());
    let width = crate::observation::input_len(2, 3);
    assert!(seen.iter().all(|x| x.len() == width));
    let w = crate::observation::V1_ANGULAR_VELOCITY;
    let past = |x: &Vec<f32>, j: usize| x[18 + j * 6..18 + (j + 1) * 6].to_vec();
    // At the engagement: the present rate and no action, for every past step.
    let first = &seen[0];
    for j in 0..2 {
        assert_eq!(&past(first, j)[..3], &first[w..w + 3]);
        assert_eq!(&past(first, j)[3..], &[0.0; 3]);
    }
    // Later: the rate it was shown and the action it gave, newest first.
    for n in 2..seen.len() {
        let x = &seen[n];
        assert_eq!(&past(x, 0)[..3], &seen[n - 1][w..w + 3], "input {n}");
        assert_eq!(past(x, 0)[3..], [0.01 * n as f32; 3], "input {n}");
        assert_eq!(&past(x, 1)[..3], &seen[n - 2][w..w + 3], "input {n}");
        assert_eq!(past(x, 1)[3..], [0.01 * (n - 1) as f32; 3], "input {n}");
    }
}
