//! The pieces of a daemon ↔ SITL flight over loopback UDP shared by the soak
//! and the faulty-link tests: a gusty, noisy SITL with a ground-station port,
//! the daemon in-process, and the ground station's commands.

#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use propguard::config::{DetectorKind, EngageMode};
use propguard::RunReport;
use propguard_core::motors::Motor;
use propguard_core::supervisor::Event;
use propguard_core::Airframe;
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::server::client::GroundStation;
use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed};
use propguard_sitl::{Failure, SimConfig};
use tokio_util::sync::CancellationToken;

/// The (vehicle time, motor) of every Fault event of `report`, in order.
pub fn faults(report: &RunReport) -> Vec<(f64, Motor)> {
    report
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Fault { t, motor, .. } => Some((t.as_secs_f64(), *motor)),
            _ => None,
        })
        .collect()
}

pub fn models_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("onnx")
}

/// Resident set size of this process (MB), from /proc.
pub fn rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// A gusty, noisy SITL at `speed` with a second (ground-station) port;
/// lock-step with the daemon's overrides when `lockstep` is set.
pub fn sitl(
    seed: u64,
    speed: f64,
    lockstep: Option<Duration>,
    duration_s: f64,
    failures: Vec<Failure>,
) -> ServerThread {
    sitl_of(Airframe::paper(), seed, speed, lockstep, duration_s, failures)
}

/// [`sitl`] flying `airframe` (the SITL's own flight controller is tuned for it).
pub fn sitl_of(
    airframe: Airframe,
    seed: u64,
    speed: f64,
    lockstep: Option<Duration>,
    duration_s: f64,
    failures: Vec<Failure>,
) -> ServerThread {
    let mut sim = SimConfig::new(airframe);
    sim.seed = seed;
    sim.noise = Some(SensorNoise::default());
    sim.wind = Some(WindConfig::default());
    sim.failures = failures;
    let mut config = ServerConfig::new(LinkAddress::Listen(([127, 0, 0, 1], 0).into()), sim);
    config.speed = Speed::Factor(speed);
    config.lockstep = lockstep;
    config.duration_s = Some(duration_s);
    config.exit_on_crash = true;
    config
        .extra_links
        .push(LinkAddress::Listen(([127, 0, 0, 1], 0).into()));
    ServerThread::spawn(config).expect("sitl")
}

pub fn daemon(
    addr: std::net::SocketAddr,
    detector: DetectorKind,
) -> (CancellationToken, std::thread::JoinHandle<RunReport>) {
    daemon_with(addr, detector, |_| {})
}

/// [`daemon`] with `tweak` applied to its configuration.
pub fn daemon_with(
    addr: std::net::SocketAddr,
    detector: DetectorKind,
    tweak: impl FnOnce(&mut propguard::config::FileConfig),
) -> (CancellationToken, std::thread::JoinHandle<RunReport>) {
    let mut file = propguard::config::FileConfig::default();
    file.supervisor.engage = EngageMode::OnFault;
    file.supervisor.detector = detector;
    file.link.connect = format!("udp:{addr}");
    file.link.reclaim_after_ms = 3;
    // The SITL runs up to 100x real time: 100x the datagrams.
    file.link.max_inbound_per_s = 0;
    file.models.dir = models_dir();
    tweak(&mut file);
    let config = file.validate().expect("config");
    let token = CancellationToken::new();
    let stop = token.clone();
    let handle = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(propguard::run(config, stop)).expect("daemon run")
    });
    (token, handle)
}

pub async fn command(gcs: &mut GroundStation, cmd: MavCmd, params: [f32; 7]) -> Option<MavResult> {
    for _ in 0..5 {
        if let Some(r) = gcs.command(cmd, params, Duration::from_millis(500)).await {
            return Some(r);
        }
    }
    None
}

/// A ground station on `addr` that has armed the vehicle and sent it up to 5 m.
pub async fn take_off(addr: std::net::SocketAddr) -> GroundStation {
    let mut gcs = GroundStation::connect(addr).await.expect("gcs");
    arm_and_take_off(&mut gcs).await;
    gcs
}

/// After letting the daemon request its streams and settle (300 ms), arm
/// and take off to 5 m; both commands must be accepted.
pub async fn arm_and_take_off(gcs: &mut GroundStation) {
    tokio::time::sleep(Duration::from_millis(300)).await;
    let arm = command(
        gcs,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0., 0., 0., 0., 0., 0.],
    )
    .await;
    assert_eq!(arm, Some(MavResult::MAV_RESULT_ACCEPTED), "arm");
    let takeoff = command(gcs, MavCmd::MAV_CMD_NAV_TAKEOFF, [0., 0., 0., 0., 0., 0., 5.0]).await;
    assert_eq!(takeoff, Some(MavResult::MAV_RESULT_ACCEPTED), "takeoff");
}

/// Vehicle time (s) of the newest LOCAL_POSITION_NED on the ground station's link.
pub async fn vehicle_time(gcs: &mut GroundStation) -> Option<f64> {
    let position_t = |m: &MavMessage| match m {
        MavMessage::LOCAL_POSITION_NED(d) => Some(f64::from(d.time_boot_ms) / 1e3),
        _ => None,
    };
    match gcs.drain().iter().filter_map(position_t).reduce(f64::max) {
        Some(t) => Some(t),
        None => gcs.wait_for(Duration::from_millis(500), position_t).await,
    }
}

pub fn setpoint(x: f32, y: f32, z: f32) -> MavMessage {
    use dialect::PositionTargetTypemask as T;
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(dialect::SET_POSITION_TARGET_LOCAL_NED_DATA {
        x,
        y,
        z,
        coordinate_frame: dialect::MavFrame::MAV_FRAME_LOCAL_NED,
        type_mask: T::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | T::POSITION_TARGET_TYPEMASK_YAW_IGNORE
            | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    })
}
