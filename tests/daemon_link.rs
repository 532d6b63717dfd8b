//! The daemon's link edge against real peers on this machine, without models:
//! a serial exchange over a pseudo-terminal pair, signing over loopback UDP
//! (a raw sender and propguard-sitl), the service loop against a scripted
//! autopilot (stale telemetry → no commands; wrong senders and garbage
//! ignored), systemd notification from the loop, and the binary's start-up
//! refusals. The policies here are constant stand-ins (the real ONNX
//! policies fly in daemon_sitl.rs), so none of this needs ONNX Runtime.

mod common;
#[path = "common/scripted.rs"]
mod scripted;

use scripted::{
    decode_all, frame, hover_step, loop_config, rt, spawn_loop, stand_in_core, RawAutopilot, AUTOPILOT,
};

use std::path::{Path, PathBuf};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MavHeader, MessageData};
use propguard::autopilot::Autopilot;
use propguard::config::EngageMode;
use propguard::daemon::{run_loop, LoopConfig};
use propguard::link::{self, MavLink, SerialTransport, SigningKey, UdpTransport};
use propguard::notify::Notifier;
use propguard::protocol;
use propguard_core::supervisor::Event;
use propguard_core::Airframe;
use tokio_util::sync::CancellationToken;

const KEY: [u8; 32] = [0x5a; 32];
fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("propguard-link-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn signing(key: [u8; 32]) -> mavlink::SigningData {
    mavlink::SigningData::from_config(mavlink::SigningConfig::new(key, 0, true, false))
}

// ---------------------------------------------------------------- serial

#[test]
fn a_real_exchange_over_a_pseudo_terminal() {
    rt().block_on(async {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        use tokio_serial::SerialPort;
        // The autopilot holds the master side; the daemon opens the slave by its path.
        let (mut master, slave) = tokio_serial::SerialStream::pair().expect("pseudo-terminal pair");
        let path = PathBuf::from(slave.name().expect("slave pty name"));
        let transport = SerialTransport::open(&path, 921_600).expect("open the pty by path");
        let key = SigningKey::from_bytes(KEY);
        let mut daemon =
            MavLink::new(transport, (1, 191), (1, 1), Duration::from_millis(200)).with_signing(Some(&key));

        // Daemon → autopilot: a signed HEARTBEAT, read off the master.
        daemon.send(&protocol::heartbeat(false)).await.unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        let sig = signing(KEY);
        let heard = tokio::time::timeout(Duration::from_secs(2), async {
            loop {
                let n = master.read(&mut buf).await.unwrap();
                got.extend_from_slice(&buf[..n]);
                let msgs = decode_all(&got, Some(&sig));
                if !msgs.is_empty() {
                    return msgs;
                }
            }
        })
        .await
        .expect("the daemon's HEARTBEAT on the wire");
        assert_eq!(heard[0].0.component_id, 191);
        assert!(matches!(heard[0].1, MavMessage::HEARTBEAT(_)));

        // Autopilot → daemon: 20 signed packets written in 7-byte pieces with line noise between.
        let sig_ap = signing(KEY);
        let mut wire = b"\x00\xfd noise".to_vec();
        for i in 0..20u32 {
            let m = MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: 10 * i,
                q1: 1.0,
                ..Default::default()
            });
            wire.extend(frame(AUTOPILOT, &m, Some(&sig_ap)));
        }
        for piece in wire.chunks(7) {
            master.write_all(piece).await.unwrap();
            master.flush().await.unwrap();
        }
        let mut times = Vec::new();
        while let Some(m) = daemon.recv().await.unwrap() {
            if let MavMessage::ATTITUDE_QUATERNION(d) = m {
                times.push(d.time_boot_ms);
            }
        }
        assert_eq!(
            times,
            (0..20).map(|i| 10 * i).collect::<Vec<_>>(),
            "{:?}",
            daemon.counts
        );
        drop(slave);
    });
}

// ---------------------------------------------------------------- signing over UDP

#[test]
fn over_udp_only_validly_signed_packets_from_the_autopilot_are_heard() {
    rt().block_on(async {
        let ap = RawAutopilot::bind().await;
        let transport = UdpTransport::connect(ap.addr()).await.unwrap();
        let key = SigningKey::from_bytes(KEY);
        let mut daemon =
            MavLink::new(transport, (1, 191), (1, 1), Duration::from_millis(50)).with_signing(Some(&key));
        daemon.send(&protocol::heartbeat(false)).await.unwrap();
        let first = ap.accept().await;
        let sig = signing(KEY);
        assert_eq!(decode_all(&first, Some(&sig)).len(), 1, "the daemon signs");
        assert!(
            decode_all(&first, Some(&signing([1; 32]))).is_empty(),
            "...with its key"
        );

        let hb = protocol::heartbeat(false);
        let stranger = MavHeader {
            system_id: 7,
            ..AUTOPILOT
        };
        ap.send(&frame(AUTOPILOT, &hb, None)).await; // unsigned
        ap.send(&frame(AUTOPILOT, &hb, Some(&signing([1; 32])))).await; // another key
        ap.send(&frame(stranger, &hb, Some(&sig))).await; // signed, wrong system
        ap.send(b"\xfd\x01\x02 not mavlink").await; // garbage
        ap.send(&frame(AUTOPILOT, &protocol::statustext(6, "signed"), Some(&sig)))
            .await;
        let mut heard = Vec::new();
        while let Some(m) = daemon.recv().await.unwrap() {
            heard.push(m);
        }
        assert_eq!(heard.len(), 1, "{heard:?}");
        assert!(matches!(heard[0], MavMessage::STATUSTEXT(_)));
        let c = daemon.counts;
        assert_eq!(
            (c.accepted, c.unsigned, c.bad_signature, c.wrong_sender, c.garbage),
            (1, 1, 1, 1, 1),
            "{c:?}"
        );
    });
}

// ---------------------------------------------------------------- the loop against peers

/// The loop's settings with the autopilot named PX4 (the scripted one speaks PX4's modes).
fn px4_loop() -> LoopConfig {
    loop_config(Some(Autopilot::Px4))
}

/// Overrides the autopilot got while it played `steps` 10 ms steps; `position(step)`
/// says whether that step has LOCAL_POSITION_NED; every step also carries a
/// packet from another system and a garbage datagram.
async fn play(ap: &RawAutopilot, steps: u32, position: impl Fn(u32) -> bool) -> Vec<u32> {
    let stranger = MavHeader {
        system_id: 42,
        component_id: 1,
        sequence: 0,
    };
    let mut overrides_at = Vec::new();
    let start = tokio::time::Instant::now();
    for step in 0..steps {
        let ms = 10 * (step + 1);
        // A stranger's takeover attempt and line noise: both must be ignored.
        ap.send(&frame(stranger, &protocol::heartbeat(false), None)).await;
        ap.send(&[0xfd, 0x09, 0x00, 0x00, 0x00, 0x01, 0x01, 0x1e]).await;
        let next = start + Duration::from_millis(u64::from(ms));
        for m in ap.step(&hover_step(ms, position(step)), next).await {
            if matches!(m, MavMessage::SET_ACTUATOR_CONTROL_TARGET(_)) {
                overrides_at.push(step);
            }
        }
    }
    overrides_at
}

#[test]
fn stale_telemetry_stops_the_commands_and_strangers_and_garbage_are_ignored() {
    rt().block_on(async {
        let ap = RawAutopilot::bind().await;
        let (token, handle) = spawn_loop(
            ap.addr(),
            stand_in_core(EngageMode::Always),
            None,
            None,
            None,
            px4_loop(),
        );
        ap.accept().await;
        // 1 s fresh, 1 s without position (stale after 50 ms), 1 s fresh again.
        let overrides = play(&ap, 300, |step| !(100..200).contains(&step)).await;
        token.cancel();
        let report = handle.await.unwrap();
        let count = |r: std::ops::Range<u32>| overrides.iter().filter(|s| r.contains(s)).count();
        eprintln!(
            "overrides: fresh {} / stale {} / fresh again {}; stale ticks {}; link {:?}; events {:?}",
            count(0..100),
            count(110..200),
            count(200..300),
            report.stale_ticks,
            report.link,
            report.events
        );
        assert!(count(10..100) > 70, "no commands while fresh: {}", count(10..100));
        assert_eq!(count(110..200), 0, "commands from stale state");
        assert!(
            count(210..300) > 70,
            "commands did not resume: {}",
            count(210..300)
        );
        assert!(report.events.iter().any(|e| matches!(e, Event::Stale { .. })));
        assert!(report.stale_ticks >= 80, "stale ticks {}", report.stale_ticks);
        assert!(report.link.wrong_sender >= 290, "{:?}", report.link);
        assert!(report.link.garbage >= 290, "{:?}", report.link);
        assert!(
            !report
                .events
                .iter()
                .any(|e| matches!(e, Event::Released { reason, .. } if reason != "daemon shutting down")),
            "{:?}",
            report.events
        );
    });
}

/// ArduCopter as it answers on its companion port: HEARTBEAT (ARDUPILOTMEGA,
/// armed), PARAM_VALUE for the motor parameters asked, and, per 10 ms step,
/// ATTITUDE_QUATERNION, LOCAL_POSITION_NED and SERVO_OUTPUT_RAW (PWM of a
/// hover at 40 % thrust through the SITL's curve).
#[test]
fn an_ardupilot_is_recognized_its_motor_curve_read_and_its_motors_commanded_in_pwm() {
    rt().block_on(async {
        let ap = RawAutopilot::bind().await;
        let config = loop_config(None);
        let (token, handle) = spawn_loop(ap.addr(), stand_in_core(EngageMode::Always), None, None, None, config);
        ap.accept().await;
        let params: [(&str, f32); 7] = [
            ("MOT_PWM_MIN", 0.0), // 0: the throttle channel's range, RC3_MIN..RC3_MAX
            ("MOT_PWM_MAX", 0.0),
            ("MOT_SPIN_MIN", 0.15),
            ("MOT_SPIN_MAX", 0.95),
            ("MOT_THST_EXPO", 0.65),
            ("RC3_MIN", 1000.0),
            ("RC3_MAX", 2000.0),
        ];
        let mut asked_params = std::collections::BTreeSet::new();
        let mut intervals = std::collections::BTreeMap::new();
        let mut pwm_commands: Vec<[f32; 4]> = Vec::new();
        let start = tokio::time::Instant::now();
        for step in 0..300u32 {
            let ms = 10 * (step + 1);
            let mut out = vec![
                MavMessage::ATTITUDE_QUATERNION(dialect::ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: ms,
                    q1: 1.0,
                    ..Default::default()
                }),
                MavMessage::LOCAL_POSITION_NED(dialect::LOCAL_POSITION_NED_DATA {
                    time_boot_ms: ms,
                    z: -5.0,
                    ..Default::default()
                }),
                MavMessage::SERVO_OUTPUT_RAW(dialect::SERVO_OUTPUT_RAW_DATA {
                    time_usec: ms * 1000,
                    servo1_raw: 1617,
                    servo2_raw: 1617,
                    servo3_raw: 1617,
                    servo4_raw: 1617,
                    ..Default::default()
                }),
            ];
            if ms.is_multiple_of(100) {
                out.push(MavMessage::HEARTBEAT(dialect::HEARTBEAT_DATA {
                    mavtype: dialect::MavType::MAV_TYPE_QUADROTOR,
                    autopilot: dialect::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                    base_mode: dialect::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                    system_status: dialect::MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                    custom_mode: 4,
                }));
            }
            let next = start + Duration::from_millis(u64::from(ms));
            for m in ap.step(&out, next).await {
                match m {
                    MavMessage::PARAM_REQUEST_READ(d) => {
                        let name = d.param_id.to_str().unwrap().trim_end_matches('\0').to_string();
                        let (_, v) = *params.iter().find(|(k, _)| *k == name).expect("a known parameter");
                        asked_params.insert(name.clone());
                        let answer = MavMessage::PARAM_VALUE(dialect::PARAM_VALUE_DATA {
                            param_value: v,
                            param_count: 1000,
                            param_index: 0,
                            param_id: name.as_str().into(),
                            param_type: dialect::MavParamType::MAV_PARAM_TYPE_REAL32,
                        });
                        ap.send(&frame(AUTOPILOT, &answer, None)).await;
                    }
                    MavMessage::COMMAND_LONG(d) if d.command == dialect::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                        intervals.insert(d.param1 as u32, d.param2);
                    }
                    MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) => {
                        pwm_commands.push(d.controls[..4].try_into().unwrap());
                    }
                    _ => {}
                }
            }
        }
        token.cancel();
        let report = handle.await.unwrap();
        eprintln!(
            "flavour {:?}; params asked {asked_params:?}; intervals {intervals:?}; {} commands, first {:?}; events {:?}",
            report.autopilot,
            pwm_commands.len(),
            pwm_commands.first(),
            report.events
        );
        assert_eq!(report.autopilot, Some(Autopilot::ArduPilot));
        assert_eq!(asked_params.len(), 7, "{asked_params:?}");
        assert!(intervals.contains_key(&dialect::SERVO_OUTPUT_RAW_DATA::ID), "{intervals:?}");
        assert!(!intervals.contains_key(&dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID), "{intervals:?}");
        // The position target at the attitude's rate: the learned detectors
        // see the autopilot's new target on the tick it flies to it.
        let every_us = |id| intervals.get(&id).copied();
        assert_eq!(
            every_us(dialect::POSITION_TARGET_LOCAL_NED_DATA::ID),
            every_us(dialect::ATTITUDE_QUATERNION_DATA::ID),
            "{intervals:?}"
        );
        assert!(every_us(dialect::ATTITUDE_QUATERNION_DATA::ID).is_some(), "{intervals:?}");
        // Once the curve is in, the motors are commanded in PWM inside MOT_SPIN_MIN..MAX.
        assert!(pwm_commands.len() > 150, "{} commands", pwm_commands.len());
        for c in &pwm_commands {
            assert!(c.iter().all(|&p| (1150.0..=1950.0).contains(&p)), "{c:?}");
        }
        // And the outputs were read through it: the residual saw a healthy hover, no fault.
        assert!(!report.events.iter().any(|e| matches!(e, Event::Fault { .. })), "{:?}", report.events);
    });
}

#[test]
fn the_loop_says_ready_once_it_hears_the_autopilot_and_pings_the_watchdog() {
    use std::os::unix::net::UnixDatagram;
    let dir = temp_dir("notify");
    let path = dir.join("notify.sock");
    let systemd = UnixDatagram::bind(&path).unwrap();
    systemd.set_nonblocking(true).unwrap();
    let drain = |systemd: &UnixDatagram| {
        let mut got = Vec::new();
        let mut buf = [0u8; 256];
        while let Ok(n) = systemd.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
        got
    };
    // WATCHDOG_USEC = 200 ms: a ping every 100 ms.
    let notifier = Notifier::from_vars(Some(path.into()), Some("200000".into()), None, std::process::id())
        .unwrap()
        .unwrap();
    let (silent, heard) = rt().block_on(async {
        let ap = RawAutopilot::bind().await;
        let (token, handle) = spawn_loop(
            ap.addr(),
            stand_in_core(EngageMode::OnFault),
            None,
            Some(notifier),
            None,
            px4_loop(),
        );
        ap.accept().await;
        tokio::time::sleep(Duration::from_millis(550)).await;
        let silent = drain(&systemd);
        play(&ap, 50, |_| true).await;
        token.cancel();
        handle.await.unwrap();
        (silent, drain(&systemd))
    });
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!("before telemetry: {silent:?}\nafter: {heard:?}");
    assert!(
        !silent.iter().any(|s| s.contains("READY=1")),
        "ready before the autopilot was heard"
    );
    let pings = silent.iter().filter(|s| *s == "WATCHDOG=1").count();
    assert!(
        (4..=7).contains(&pings),
        "{pings} watchdog pings in ~550 ms at a 100 ms interval"
    );
    assert!(
        heard.iter().any(|s| s.starts_with("READY=1\nSTATUS=")),
        "{heard:?}"
    );
    assert!(
        heard.iter().any(|s| s == "WATCHDOG=1"),
        "pings stopped: {heard:?}"
    );
    assert!(
        heard.last().is_some_and(|s| s.starts_with("STOPPING=1")),
        "{heard:?}"
    );
}

/// propguard-sitl as the peer: with the same key the loop hears it at the
/// full rate it asked for (so the SITL took the signed requests); against an
/// unsigned or wrongly keyed SITL it hears nothing and commands nothing (an
/// unsigned SITL's packets are dropped as unsigned; a wrongly keyed SITL
/// never answers it).
#[test]
fn signing_against_propguard_sitl() {
    use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed};
    let fly = |sitl_key: Option<[u8; 32]>| {
        let mut config = ServerConfig::new(
            LinkAddress::Listen(([127, 0, 0, 1], 0).into()),
            propguard_sitl::SimConfig::new(Airframe::paper()),
        );
        config.speed = Speed::Factor(2.0);
        config.duration_s = Some(4.0);
        config.signing_key = sitl_key;
        let server = ServerThread::spawn(config).expect("sitl");
        let addr = server.local_addr();
        let report = rt().block_on(async {
            let core = stand_in_core(EngageMode::OnFault);
            let (token, handle) = spawn_loop(
                addr,
                core,
                Some(SigningKey::from_bytes(KEY)),
                None,
                None,
                px4_loop(),
            );
            tokio::time::sleep(Duration::from_millis(1800)).await;
            token.cancel();
            handle.await.unwrap()
        });
        let summary = server
            .join_timeout(Duration::from_secs(20))
            .expect("sitl summary");
        (report, summary)
    };
    let (report, summary) = fly(Some(KEY));
    eprintln!(
        "same key: streams {:?} Hz, link {:?}, SITL heard {} daemon heartbeats",
        report.stream_hz, report.link, summary.vehicle.counts.gcs_heartbeats
    );
    assert!(
        report.stream_hz.iter().all(|&hz| hz > 90.0),
        "{:?}",
        report.stream_hz
    );
    assert_eq!((report.link.unsigned, report.link.bad_signature), (0, 0));
    assert!(
        summary.vehicle.counts.gcs_heartbeats >= 1,
        "the SITL ignored the signed daemon"
    );

    for (name, key) in [("unsigned", None), ("other key", Some([3u8; 32]))] {
        let (report, summary) = fly(key);
        eprintln!("{name} SITL: link {:?}, ticks {}", report.link, report.ticks);
        assert_eq!(report.link.accepted, 0, "{name}: {:?}", report.link);
        assert_eq!((report.ticks, report.commands_sent), (0, 0), "{name}");
        if key.is_some() {
            assert_eq!(
                summary.vehicle.counts.gcs_heartbeats, 0,
                "{name}: the SITL took a foreign signature"
            );
            // A signed SITL answers validly signed packets only: the daemon
            // with the wrong key never becomes its peer and hears nothing.
            assert_eq!(report.link.bad_signature, 0, "{name}: {:?}", report.link);
        } else {
            // An unsigned SITL answers anyone, unsigned: the daemon drops it all.
            assert!(report.link.unsigned > 50, "{name}: {:?}", report.link);
        }
    }
}

// ---------------------------------------------------------------- the binary's refusals

fn propguard(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_propguard"))
        .args(args)
        .env_remove("NOTIFY_SOCKET")
        .output()
        .unwrap()
}

#[test]
fn a_bad_signing_key_file_is_refused_before_any_traffic_naming_the_file() {
    let dir = temp_dir("keys");
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx");
    let write = |name: &str, bytes: &[u8], mode: u32| {
        use std::os::unix::fs::PermissionsExt;
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
        p
    };
    let cases = [
        (write("open.key", &[1u8; 32], 0o644), "0644"),
        (write("short.key", &[1u8; 31], 0o600), "31 bytes"),
        (dir.join("missing.key"), "cannot read it"),
    ];
    for (key, says) in cases {
        let out = propguard(&[
            "run",
            "--connect",
            "udp:127.0.0.1:9",
            "--models",
            models.to_str().unwrap(),
            "--signing-key",
            key.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{key:?} accepted");
        assert!(
            err.contains(key.to_str().unwrap()) && err.contains(says) && err.contains("link.signing_key"),
            "{err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_connect_url_or_a_missing_serial_device_is_a_clear_error() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("onnx");
    let models = models.to_str().unwrap();
    let out = propguard(&["run", "--connect", "serial:/dev/ttyS0", "--models", models]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("link.connect") && err.contains("serial:DEVICE:BAUD"),
        "{err}"
    );
    // The serial port opens after the models load: that needs ONNX Runtime.
    if !common::ort_dylib_set() {
        return;
    }
    let out = propguard(&[
        "run",
        "--connect",
        "serial:/dev/propguard-no-such-tty:921600",
        "--models",
        models,
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started without its serial port");
    assert!(
        err.contains("/dev/propguard-no-such-tty") && err.contains("921600"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

/// UDP that stalls the whole daemon (a blocking sleep on its runtime's only
/// thread, as a descheduled process) once, at its `stall_at`-th send.
struct StallingUdp {
    inner: UdpTransport,
    sends: u32,
    stall_at: u32,
    stall: Duration,
}

impl link::Transport for StallingUdp {
    async fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.sends += 1;
        if self.sends == self.stall_at {
            std::thread::sleep(self.stall);
        }
        self.inner.send(bytes).await
    }

    async fn recv(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.inner.recv(buf).await
    }
}

/// A daemon descheduled for 700 ms (longer than `link_timeout_ms`) while the
/// autopilot streams on finds that telemetry waiting: the link is not lost,
/// and it keeps commanding.
#[test]
fn a_daemon_stalled_longer_than_the_link_timeout_does_not_call_the_link_lost() {
    let ap = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = ap.local_addr().unwrap();
    // The autopilot on its own thread: 3 s of hover at 100 Hz to whoever spoke first.
    let sender = std::thread::spawn(move || {
        let mut buf = [0u8; 2048];
        let (_, daemon) = ap.recv_from(&mut buf).unwrap();
        ap.set_nonblocking(true).unwrap();
        let start = std::time::Instant::now();
        let mut overrides = Vec::new();
        for step in 0..300u32 {
            let ms = 10 * (step + 1);
            for m in hover_step(ms, true) {
                ap.send_to(&frame(AUTOPILOT, &m, None), daemon).unwrap();
            }
            let next = start + Duration::from_millis(u64::from(ms));
            while std::time::Instant::now() < next {
                while let Ok(n) = ap.recv(&mut buf) {
                    if decode_all(&buf[..n], None)
                        .iter()
                        .any(|(_, m)| matches!(m, MavMessage::SET_ACTUATOR_CONTROL_TARGET(_)))
                    {
                        overrides.push(step);
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        overrides
    });
    let report = rt().block_on(async {
        let token = CancellationToken::new();
        let stop = token.clone();
        let handle = tokio::spawn(async move {
            let transport = StallingUdp {
                inner: UdpTransport::connect(addr).await.unwrap(),
                sends: 0,
                stall_at: 100, // a command about 1 s in: engaged by then
                stall: Duration::from_millis(700),
            };
            let mav = MavLink::new(transport, (1, 191), (1, 1), Duration::from_millis(20));
            let core = stand_in_core(EngageMode::Always);
            run_loop(
                mav,
                core,
                Box::new(propguard::actuator::SetActuatorControlTarget),
                None,
                px4_loop(),
                None,
                None,
                stop,
            )
            .await
            .expect("loop")
        });
        tokio::time::sleep(Duration::from_millis(3300)).await;
        token.cancel();
        handle.await.unwrap()
    });
    let overrides = sender.join().unwrap();
    let late = overrides.iter().filter(|&&s| s >= 250).count();
    eprintln!(
        "overrides {} (last 0.5 s: {late}); events {:?}",
        overrides.len(),
        report.events
    );
    assert!(
        !report
            .events
            .iter()
            .any(|e| matches!(e, Event::Released { reason, .. } if reason == "link lost")),
        "a stall of the daemon is not a link loss: {:?}",
        report.events
    );
    assert!(late > 30, "still commanding at the end: {late}");
}

/// An autopilot that heard the first stream requests too early (before a
/// relay was up, say) sends only HEARTBEAT: the daemon asks again each
/// second until attitude arrives, and no more once it does.
#[test]
fn stream_requests_are_repeated_while_no_attitude_arrives() {
    rt().block_on(async {
        let ap = RawAutopilot::bind().await;
        let (token, handle) = spawn_loop(
            ap.addr(),
            stand_in_core(EngageMode::OnFault),
            None,
            None,
            None,
            px4_loop(),
        );
        ap.accept().await;
        let mut asked_at = Vec::new();
        let start = tokio::time::Instant::now();
        for step in 0..600u32 {
            let ms = 10 * (step + 1);
            // Heartbeats only for 3 s, then a hovering vehicle's streams.
            let mut out = hover_step(ms, true);
            if step < 300 {
                out.retain(|m| matches!(m, MavMessage::HEARTBEAT(_)));
            }
            let next = start + Duration::from_millis(u64::from(ms));
            for m in ap.step(&out, next).await {
                if let MavMessage::COMMAND_LONG(d) = m {
                    if d.command == dialect::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                        && d.param1 as u32 == dialect::ATTITUDE_QUATERNION_DATA::ID
                    {
                        asked_at.push(step);
                    }
                }
            }
        }
        token.cancel();
        handle.await.unwrap();
        eprintln!("ATTITUDE_QUATERNION requested at steps {asked_at:?}");
        assert!(asked_at.iter().filter(|&&s| s < 300).count() >= 2, "{asked_at:?}");
        assert!(
            asked_at.iter().all(|&s| s < 350),
            "asked again while attitude flows: {asked_at:?}"
        );
    });
}
