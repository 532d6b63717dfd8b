//! The daemon's PX4 takeover through its real loop (`daemon::run_loop`)
//! against a scripted PX4 over loopback MAVLink: it reads PX4's motor order
//! and failsafes as PARAM_VALUE (integers bytewise, as PX4 sends them),
//! then, once engaged, publishes the offboard switch, proof of life and
//! motor setpoints in PX4's motor slots on the DDS bridge (here a recorder
//! in place of the DDS participant), and never a MAVLink override. A PX4
//! whose failsafes would fight the takeover gets no setpoint at all.

#[path = "common/scripted.rs"]
mod scripted;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use propguard::config::EngageMode;
use propguard::daemon::RunReport;
use propguard::px4::bridge::Px4Bridge;
use propguard::px4::edge::PARAMS;
use propguard::px4::offboard::ToPx4;
use propguard_core::supervisor::Event;
use scripted::{frame, hover_step, loop_config, rt, spawn_loop, stand_in_core, RawAutopilot, AUTOPILOT};

/// The DDS participant's place: keeps what it was asked to publish.
#[derive(Debug, Clone, Default)]
struct Recorder(Arc<Mutex<Vec<ToPx4>>>);

impl Px4Bridge for Recorder {
    fn send(&mut self, message: &ToPx4) -> std::io::Result<()> {
        self.0.lock().unwrap().push(*message);
        Ok(())
    }
}

/// PX4's parameters as a PX4 with its motors in the order M3, M2, M1, M4
/// (rotor 0 front left) reports them; `fight` sets it up to terminate on tilt.
fn param(name: &str, fight: bool) -> (f32, dialect::MavParamType) {
    use dialect::MavParamType::{MAV_PARAM_TYPE_INT32 as INT, MAV_PARAM_TYPE_REAL32 as REAL};
    match name {
        "CA_AIRFRAME" | "FD_ACT_EN" | "COM_ACT_FAIL_ACT" => (0.0, INT),
        "CA_ROTOR_COUNT" => (4.0, INT),
        "CBRK_FLIGHTTERM" if fight => (0.0, INT),
        "CBRK_FLIGHTTERM" => (121_212.0, INT),
        "FD_FAIL_R" | "FD_FAIL_P" => (60.0, INT),
        // Rotor 0 front left (CW), 1 rear left (CCW), 2 front right (CCW), 3 rear right (CW).
        "CA_ROTOR0_PX" | "CA_ROTOR2_PX" | "CA_ROTOR2_PY" | "CA_ROTOR3_PY" => (0.15, REAL),
        "CA_ROTOR0_PY" | "CA_ROTOR1_PX" | "CA_ROTOR1_PY" | "CA_ROTOR3_PX" => (-0.15, REAL),
        "CA_ROTOR1_KM" | "CA_ROTOR2_KM" => (0.05, REAL),
        "CA_ROTOR0_KM" | "CA_ROTOR3_KM" => (-0.05, REAL),
        other => panic!("asked for {other}"),
    }
}

/// PARAM_VALUE as PX4 sends it: an INT32's bytes in the float.
fn param_value(name: &str, fight: bool) -> MavMessage {
    let (value, param_type) = param(name, fight);
    let param_value = match param_type {
        dialect::MavParamType::MAV_PARAM_TYPE_INT32 => f32::from_bits(value as i32 as u32),
        _ => value,
    };
    MavMessage::PARAM_VALUE(dialect::PARAM_VALUE_DATA {
        param_value,
        param_count: 1000,
        param_index: 0,
        param_id: name.into(),
        param_type,
    })
}

fn heartbeat(main_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
        mavtype: dialect::MavType::MAV_TYPE_QUADROTOR,
        autopilot: dialect::MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: dialect::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
        custom_mode: main_mode << 16,
    })
}

struct Flight {
    report: RunReport,
    published: Vec<ToPx4>,
    asked: std::collections::BTreeSet<String>,
    mavlink_overrides: usize,
}

/// The daemon engaged from the start against a PX4 that boots for 300 ms
/// (HEARTBEAT in position mode, parameters answered) and then hovers for
/// `steps` 10 ms steps, switching to offboard once the daemon asked for it.
async fn fly(steps: u32, fight: bool) -> Flight {
    let ap = RawAutopilot::bind().await;
    let recorder = Recorder::default();
    let (token, handle) = spawn_loop(
        ap.addr(),
        stand_in_core(EngageMode::Always),
        None,
        None,
        Some(Box::new(recorder.clone())),
        loop_config(None),
    );
    ap.accept().await;
    let mut f = Flight {
        report: RunReport::default(),
        published: Vec::new(),
        asked: Default::default(),
        mavlink_overrides: 0,
    };
    let mut main_mode = 3; // POSCTL
    let start = tokio::time::Instant::now();
    for step in 0..30 + steps {
        let ms = 10 * (step + 1);
        let mut out = Vec::new();
        if step < 30 {
            if step % 10 == 0 {
                out.push(heartbeat(main_mode));
            }
        } else {
            out.extend(hover_step(ms, true).into_iter().map(|m| match m {
                MavMessage::HEARTBEAT(_) => heartbeat(main_mode),
                m => m,
            }));
        }
        let next = start + Duration::from_millis(u64::from(ms));
        for m in ap.step(&out, next).await {
            match m {
                MavMessage::PARAM_REQUEST_READ(d) => {
                    let name = d.param_id.to_str().unwrap().trim_end_matches('\0').to_string();
                    ap.send(&frame(AUTOPILOT, &param_value(&name, fight), None)).await;
                    f.asked.insert(name);
                }
                MavMessage::SET_ACTUATOR_CONTROL_TARGET(_) => f.mavlink_overrides += 1,
                _ => {}
            }
        }
        let published = recorder.0.lock().unwrap();
        if published
            .iter()
            .any(|m| matches!(m, ToPx4::Command(c) if c.command == 176))
        {
            main_mode = 6; // OFFBOARD, as PX4 reports it after the switch
        }
    }
    token.cancel();
    f.report = handle.await.unwrap();
    f.published = recorder.0.lock().unwrap().clone();
    f
}

#[test]
fn an_engaged_daemon_takes_px4_over_in_its_motor_order_through_the_bridge() {
    let f = rt().block_on(fly(200, false));
    let motors: Vec<_> = f
        .published
        .iter()
        .filter_map(|m| match m {
            ToPx4::Motors(m) => Some(m.control),
            _ => None,
        })
        .collect();
    let mode_commands = f
        .published
        .iter()
        .filter(|m| matches!(m, ToPx4::Command(_)))
        .count();
    eprintln!(
        "asked {} parameters; published {} messages: {} setpoints, {mode_commands} mode commands; \
         {} commands counted; first setpoint {:?}; events {:?}",
        f.asked.len(),
        f.published.len(),
        motors.len(),
        f.report.commands_sent,
        motors.first(),
        f.report.events
    );
    assert_eq!(f.asked.len(), PARAMS.len(), "{:?}", f.asked);
    assert!(motors.len() > 150, "{} setpoints in 2 s", motors.len());
    assert_eq!(f.report.commands_sent, motors.len() as u64);
    assert_eq!(f.mavlink_overrides, 0, "PX4 takes no MAVLink override");
    assert!(
        (1..=3).contains(&mode_commands),
        "the switch to offboard until PX4 reports it: {mode_commands}"
    );
    // The stand-in policies fly all four motors alike (the order itself is
    // px4::offboard's unit test); PX4's other eight outputs stay stopped.
    for c in &motors {
        assert!(c[..4].iter().all(|v| (0.0..=1.0).contains(v)), "{c:?}");
        assert!(c[4..].iter().all(|v| v.is_nan()), "{c:?}");
    }
    assert!(
        !f.report
            .events
            .iter()
            .any(|e| matches!(e, Event::Released { reason, .. } if reason != "daemon shutting down")),
        "{:?}",
        f.report.events
    );
}

#[test]
fn a_px4_set_up_to_terminate_on_tilt_gets_no_setpoint_and_the_core_is_released() {
    let f = rt().block_on(fly(100, true));
    eprintln!("published {:?}; events {:?}", f.published.len(), f.report.events);
    assert_eq!(f.asked.len(), PARAMS.len());
    assert!(
        f.published.is_empty(),
        "{:?}",
        &f.published[..f.published.len().min(3)]
    );
    assert_eq!(f.mavlink_overrides, 0);
    assert_eq!(f.report.commands_sent, 0);
    assert!(
        f.report
            .events
            .iter()
            .any(|e| matches!(e, Event::Released { reason, .. } if reason == "PX4 cannot be taken over")),
        "{:?}",
        f.report.events
    );
}
