//! The real `propguard` binary as a child process next to an in-process
//! SITL, and a ground station that flies the mission: shared by the tests
//! of the daemon's process faults and of its restart while engaged.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use propguard_core::Airframe;
use propguard_sitl::server::client::{status_text, GroundStation};
use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed, Summary};
use propguard_sitl::{Failure, SimConfig};

use super::flight;

/// The nominal SITL at `speed` (lock-step with the daemon's overrides when
/// `lockstep` is set) with a second port for the ground station.
pub fn sitl(speed: f64, lockstep: Option<Duration>, failures: Vec<Failure>, duration_s: f64) -> ServerThread {
    sitl_disturbed(speed, lockstep, failures, duration_s, None)
}

/// [`sitl`] in sensor noise and 2 m/s gusts drawn from `seed`, if given.
pub fn sitl_disturbed(
    speed: f64,
    lockstep: Option<Duration>,
    failures: Vec<Failure>,
    duration_s: f64,
    seed: Option<u64>,
) -> ServerThread {
    let mut sim = SimConfig::new(Airframe::paper());
    sim.failures = failures;
    if let Some(seed) = seed {
        sim.seed = seed;
        sim.noise = Some(propguard_sitl::disturbance::SensorNoise::default());
        sim.wind = Some(propguard_sitl::disturbance::WindConfig::default());
    }
    let mut config = ServerConfig::new(LinkAddress::Listen(([127, 0, 0, 1], 0).into()), sim);
    config.speed = Speed::Factor(speed);
    config.lockstep = lockstep;
    config.duration_s = Some(duration_s);
    config
        .extra_links
        .push(LinkAddress::Listen(([127, 0, 0, 1], 0).into()));
    ServerThread::spawn(config).expect("sitl")
}

/// The engagement record of the daemons started in `dir`.
pub fn engagement_file(dir: &Path) -> PathBuf {
    dir.join("engagement.json")
}

/// Start `propguard run` against `sitl`, recording its engagements in
/// [`engagement_file`] of `dir`; its log (JSON lines) goes to the returned file.
pub fn start_daemon(sitl: std::net::SocketAddr, dir: &Path, name: &str) -> (Child, PathBuf) {
    let config = dir.join(format!("{name}.toml"));
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("onnx");
    std::fs::write(
        &config,
        format!(
            "[link]\nconnect = \"udp:{sitl}\"\nreclaim_after_ms = 3\n[models]\ndir = {:?}\n\
             [resume]\nfile = {:?}\n[log]\nformat = \"json\"\n",
            models.display().to_string(),
            engagement_file(dir).display().to_string(),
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

pub fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{sig}"), &child.id().to_string()])
        .status()
        .expect("kill runs")
        .success();
    assert!(ok, "kill -{sig} failed");
}

/// The JSON lines of a daemon's log that carry an event (`fields.event`).
pub fn event_lines(log: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["fields"]["event"].is_string())
        .collect()
}

/// Events (`fields.event`) in a daemon's JSON log.
pub fn events(log: &Path) -> Vec<String> {
    event_lines(log)
        .iter()
        .filter_map(|v| v["fields"]["event"].as_str().map(str::to_string))
        .collect()
}

/// The ground station's side of a flight.
pub struct Mission {
    pub gcs: GroundStation,
    /// Wall-clock speed of the SITL (vehicle s per wall s).
    pub speed: f64,
    /// Every STATUSTEXT seen: (vehicle time of the newest telemetry, text).
    pub texts: Vec<(f64, String)>,
    /// Every position: (vehicle time, NED m).
    pub positions: Vec<(f64, [f64; 3])>,
    pub t_s: f64,
}

impl Mission {
    pub async fn take_off(addr: std::net::SocketAddr, speed: f64) -> Mission {
        let mut gcs = GroundStation::connect(addr).await.expect("gcs");
        flight::arm_and_take_off(&mut gcs).await;
        Mission {
            gcs,
            speed,
            texts: Vec::new(),
            positions: Vec::new(),
            t_s: 0.0,
        }
    }

    /// Read until vehicle time `t_s`, keeping the texts and positions.
    pub async fn until(&mut self, t_s: f64) {
        let wall_s = (t_s - self.t_s).max(0.0) / self.speed * 3.0 + 20.0;
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(wall_s);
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
                MavMessage::LOCAL_POSITION_NED(d) => {
                    self.t_s = f64::from(d.time_boot_ms) / 1e3;
                    let p = [d.x, d.y, d.z].map(f64::from);
                    self.positions.push((self.t_s, p));
                }
                _ => {
                    if let Some((_, text)) = status_text(&m) {
                        self.texts.push((self.t_s, text));
                    }
                }
            }
        }
    }

    pub fn text(&self, part: &str) -> Option<&(f64, String)> {
        self.texts.iter().find(|(_, t)| t.contains(part))
    }

    /// Largest distance (m) from `target_ned_m` over positions after `from_s`.
    pub fn max_error_m(&self, target_ned_m: [f64; 3], from_s: f64) -> f64 {
        self.positions
            .iter()
            .filter(|(t, _)| *t >= from_s)
            .map(|(_, p)| {
                p.iter()
                    .zip(target_ned_m)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max)
    }
}

pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

pub fn finish(server: ServerThread) -> Summary {
    server.stop().expect("sitl summary")
}

pub fn tempdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("propguard-process-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
