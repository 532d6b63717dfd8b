//! Process faults of the daemon, with the real `propguard` binary as a child
//! process next to an in-process SITL (2x real time):
//! - SIGKILL while engaged: the daemon cannot say anything; the autopilot
//!   takes its motors back when its override timeout (100 ms of vehicle
//!   time) runs out — measured from the SITL's own "Override timed out"
//!   message;
//! - a restart after a SIGKILL while monitoring (what systemd's
//!   `Restart=on-failure` does): the new process hears the autopilot again
//!   and monitors, without a takeover;
//! - SIGTERM while engaged: the daemon stops overriding at once, logs and
//!   sends "released motors: daemon shutting down" (STATUSTEXT to the
//!   autopilot, which forwards it to the ground station on PX4/ArduPilot;
//!   the SITL does not route) and exits 0; the autopilot has the motors
//!   after its override timeout.

mod common;
#[path = "common/flight.rs"]
mod flight;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use propguard_core::motors::Motor;
use propguard_core::Airframe;
use propguard_sitl::server::client::{status_text, GroundStation};
use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed, Summary};
use propguard_sitl::{Failure, SimConfig};

const SPEED: f64 = 2.0;

fn sitl(failures: Vec<Failure>, duration_s: f64) -> ServerThread {
    let mut sim = SimConfig::new(Airframe::paper());
    sim.failures = failures;
    let mut config = ServerConfig::new(LinkAddress::Listen(([127, 0, 0, 1], 0).into()), sim);
    config.speed = Speed::Factor(SPEED);
    config.lockstep = Some(Duration::from_millis(50));
    config.duration_s = Some(duration_s);
    config
        .extra_links
        .push(LinkAddress::Listen(([127, 0, 0, 1], 0).into()));
    ServerThread::spawn(config).expect("sitl")
}

/// Start `propguard run` against `sitl`; its log (JSON lines) goes to `log`.
fn start_daemon(sitl: std::net::SocketAddr, dir: &Path, name: &str) -> (Child, PathBuf) {
    let config = dir.join(format!("{name}.toml"));
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("onnx");
    std::fs::write(
        &config,
        format!(
            "[link]\nconnect = \"udp:{sitl}\"\nreclaim_after_ms = 3\n[models]\ndir = {:?}\n[log]\nformat = \"json\"\n",
            models.display().to_string()
        ),
    )
    .unwrap();
    let log = dir.join(format!("{name}.log"));
    let child = Command::new(env!("CARGO_BIN_EXE_propguard"))
        .args(["run", "--config"])
        .arg(&config)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("propguard starts");
    (child, log)
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{sig}"), &child.id().to_string()])
        .status()
        .expect("kill runs")
        .success();
    assert!(ok, "kill -{sig} failed");
}

/// Events (`fields.event`) in a daemon's JSON log.
fn events(log: &Path) -> Vec<String> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["fields"]["event"].as_str().map(str::to_string))
        .collect()
}

struct Mission {
    gcs: GroundStation,
    /// Every STATUSTEXT seen: (vehicle time of the newest telemetry, text).
    texts: Vec<(f64, String)>,
    t_s: f64,
}

impl Mission {
    async fn take_off(addr: std::net::SocketAddr) -> Mission {
        let mut gcs = GroundStation::connect(addr).await.expect("gcs");
        flight::arm_and_take_off(&mut gcs).await;
        Mission {
            gcs,
            texts: Vec::new(),
            t_s: 0.0,
        }
    }

    /// Read until vehicle time `t_s`, keeping the texts.
    async fn until(&mut self, t_s: f64) {
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(t_s / SPEED * 3.0 + 20.0);
        while self.t_s < t_s {
            assert!(
                tokio::time::Instant::now() < deadline,
                "vehicle time stuck at {} s",
                self.t_s
            );
            let Some(m) = self
                .gcs
                .wait_for(Duration::from_millis(500), |m| Some(m.clone()))
                .await
            else {
                let _ = self.gcs.heartbeat().await;
                continue;
            };
            match &m {
                MavMessage::LOCAL_POSITION_NED(d) => self.t_s = f64::from(d.time_boot_ms) / 1e3,
                _ => {
                    if let Some((_, text)) = status_text(&m) {
                        self.texts.push((self.t_s, text));
                    }
                }
            }
        }
    }

    fn text(&self, part: &str) -> Option<&(f64, String)> {
        self.texts.iter().find(|(_, t)| t.contains(part))
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn override_timeout_ms(text: &str) -> Option<f64> {
    let inner = text.split('(').nth(1)?.split(" ms").next()?;
    inner.trim().parse().ok()
}

fn finish(server: ServerThread) -> Summary {
    server.stop().expect("sitl summary")
}

/// `motor` fails at 10 s, the daemon takes over, and gets `sig` at 12 s:
/// what the ground station saw, the daemon's exit, the SITL's summary.
struct Signalled {
    mission: Mission,
    status: std::process::ExitStatus,
    summary: Summary,
    log: PathBuf,
    dir: PathBuf,
}

fn signal_while_engaged(motor: Motor, sig: &str) -> Signalled {
    let dir = tempdir(sig);
    let failure = Failure {
        t_s: 10.0,
        motor,
        thrust_scale: 0.0,
    };
    let server = sitl(vec![failure], 30.0);
    let (mut daemon, log) = start_daemon(server.local_addr(), &dir, "daemon");
    let mission = runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1]).await;
        m.until(12.0).await;
        signal(&daemon, sig);
        m.until(14.0).await;
        m
    });
    let status = daemon.wait().expect("daemon exits");
    Signalled {
        mission,
        status,
        summary: finish(server),
        log,
        dir,
    }
}

#[test]
fn sigkill_while_engaged_hands_the_motors_back_within_the_override_timeout() {
    if !common::ort_dylib_set() {
        return;
    }
    let Signalled {
        mission,
        status,
        summary,
        log,
        dir,
    } = signal_while_engaged(Motor::M2, "KILL");
    let takeover = mission.text("Actuator override");
    let timed_out = mission.text("Override timed out");
    eprintln!(
        "SIGKILL while engaged: exit {status:?}; takeover {takeover:?}; handback {timed_out:?}; events {:?}; overrides {:?}",
        events(&log),
        summary.vehicle.overrides
    );
    assert!(!status.success(), "killed, yet exit {status:?}");
    assert!(
        takeover.is_some_and(|t| t.0 < 11.0),
        "no takeover: {:?}",
        mission.texts
    );
    let age_ms = timed_out
        .and_then(|t| override_timeout_ms(&t.1))
        .expect("the autopilot took the motors back");
    assert!(
        age_ms <= 110.0 + 1e-9,
        "handback after {age_ms} ms (timeout 100 ms)"
    );
    assert_eq!(summary.vehicle.overrides.timeouts, 1);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_daemon_restarted_after_sigkill_monitors_again_without_a_takeover() {
    if !common::ort_dylib_set() {
        return;
    }
    let dir = tempdir("restart");
    let server = sitl(Vec::new(), 30.0);
    let (mut first, first_log) = start_daemon(server.local_addr(), &dir, "first");
    let mut second = None;
    let mission = runtime().block_on(async {
        let mut m = Mission::take_off(server.local_addrs()[1]).await;
        m.until(10.0).await;
        signal(&first, "KILL");
        m.until(12.0).await;
        second = Some(start_daemon(server.local_addr(), &dir, "second"));
        m.until(25.0).await;
        m
    });
    let _ = first.wait();
    let (mut second, second_log) = second.unwrap();
    signal(&second, "TERM");
    let status = second.wait().expect("second exits");
    let summary = finish(server);
    let (a, b) = (events(&first_log), events(&second_log));
    let b_text = std::fs::read_to_string(&second_log).unwrap_or_default();
    eprintln!("restart: first {a:?}; second {b:?}; texts {:?}", mission.texts);
    assert!(status.success(), "SIGTERM exit {status:?}");
    assert!(
        b_text.contains("link up"),
        "the restarted daemon never heard the autopilot"
    );
    assert!(
        !a.iter().chain(&b).any(|e| e == "fault" || e == "engaged"),
        "spurious takeover: {a:?} {b:?}"
    );
    assert_eq!(summary.vehicle.overrides.accepted, 0);
    assert!(!summary.crashed());
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn sigterm_while_engaged_releases_says_so_and_exits_cleanly() {
    if !common::ort_dylib_set() {
        return;
    }
    let Signalled {
        mission,
        status,
        summary,
        log,
        dir,
    } = signal_while_engaged(Motor::M4, "TERM");
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    let released = log_text
        .lines()
        .find(|l| l.contains("\"released\"") && l.contains("daemon shutting down"));
    let timed_out = mission.text("Override timed out");
    eprintln!(
        "SIGTERM while engaged: exit {status:?}; released {released:?}; handback {timed_out:?}; events {:?}",
        events(&log)
    );
    assert!(status.success(), "exit {status:?}");
    assert!(released.is_some(), "no release logged: {log_text}");
    let age_ms = timed_out
        .and_then(|t| override_timeout_ms(&t.1))
        .expect("the autopilot took the motors back");
    assert!(age_ms <= 110.0 + 1e-9, "handback after {age_ms} ms");
    assert_eq!(summary.vehicle.overrides.timeouts, 1);
    let _ = std::fs::remove_dir_all(dir);
}

fn tempdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("propguard-process-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
