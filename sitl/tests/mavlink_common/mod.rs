//! Shared helpers of the MAVLink SITL tests: a server on its own thread and a
//! ground station (the mavlink crate) flying it over loopback UDP.

#![allow(dead_code)]

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use propguard_core::Airframe;
use propguard_sitl::server::client::{status_text, GroundStation};
use propguard_sitl::server::{LinkAddress, ServerConfig, ServerThread, Speed};
use propguard_sitl::SimConfig;

/// Generous wall-clock limit for one expectation (the machine is shared).
pub const T: Duration = Duration::from_secs(10);

/// A `paper` SITL on 127.0.0.1, port chosen by the OS, at `speed`.
pub fn config(speed: Speed) -> ServerConfig {
    let link = LinkAddress::Listen(([127, 0, 0, 1], 0).into());
    let mut c = ServerConfig::new(link, SimConfig::new(Airframe::paper()));
    c.speed = speed;
    c.duration_s = Some(600.0); // a stuck test still ends
    c
}

/// Start the server and connect a ground station to it.
pub async fn start(config: ServerConfig) -> (ServerThread, GroundStation) {
    let server = ServerThread::spawn(config).expect("server starts");
    let gcs = GroundStation::connect(server.local_addr())
        .await
        .expect("ground station connects");
    (server, gcs)
}

/// COMMAND_LONG with the given params, expecting an ACK.
pub async fn command(gcs: &mut GroundStation, cmd: MavCmd, params: [f32; 7]) -> MavResult {
    gcs.command(cmd, params, T)
        .await
        .unwrap_or_else(|| panic!("no COMMAND_ACK for {cmd:?}"))
}

pub async fn arm(gcs: &mut GroundStation) {
    let r = command(
        gcs,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0., 0., 0., 0., 0., 0.],
    )
    .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED, "arm");
}

/// Arm, take off to `altitude_m` and wait until the vehicle is within 0.3 m of it.
pub async fn take_off(gcs: &mut GroundStation, altitude_m: f32) {
    arm(gcs).await;
    let r = command(
        gcs,
        MavCmd::MAV_CMD_NAV_TAKEOFF,
        [0., 0., 0., 0., f32::NAN, f32::NAN, altitude_m],
    )
    .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED, "takeoff");
    let reached = gcs
        .wait_for(Duration::from_secs(30), |m| match m {
            MavMessage::LOCAL_POSITION_NED(p) if (-p.z - altitude_m).abs() < 0.3 && p.vz.abs() < 0.3 => {
                Some(())
            }
            _ => None,
        })
        .await;
    assert!(reached.is_some(), "did not reach {altitude_m} m");
}

/// Wait for a STATUSTEXT containing `needle`; returns its severity.
pub async fn wait_text(
    gcs: &mut GroundStation,
    needle: &str,
    timeout: Duration,
) -> Option<dialect::MavSeverity> {
    gcs.wait_for(timeout, |m| {
        status_text(m).filter(|(_, t)| t.contains(needle)).map(|(s, _)| s)
    })
    .await
}

/// A unique temporary file path.
pub fn temp_path(name: &str) -> std::path::PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    std::env::temp_dir().join(format!("propguard-{}-{nanos}-{name}", std::process::id()))
}
