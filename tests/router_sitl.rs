//! Sharing the flight controller's link through a MAVLink router
//! (mavlink-router, `MAVLINK_ROUTERD` = its `mavlink-routerd`; docs/router.md
//! builds it): the SITL stands for the flight controller on the router's one
//! link, and the daemon (component 191, MAV_COMP_ID_ONBOARD_COMPUTER) and a
//! ground station each have their own endpoint of the router. The daemon
//! must hear the autopilot through the router, name a motor loss and fly
//! the vehicle through it (its overrides routed to the autopilot), while the
//! ground station keeps flying the mission. Skipped with a message when
//! `MAVLINK_ROUTERD` is unset.

mod common;
#[path = "common/flight.rs"]
mod flight;

use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::time::Duration;

use propguard::config::DetectorKind;
use propguard_core::motors::Motor;
use propguard_sitl::server::client::vehicle_time_s;
use propguard_sitl::Failure;

/// A loopback UDP port free now (the router's config needs numbers).
fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn the_daemon_detects_and_recovers_through_a_router_it_shares_with_a_ground_station() {
    let Some(routerd) = std::env::var_os("MAVLINK_ROUTERD") else {
        eprintln!("SKIPPED: MAVLINK_ROUTERD is unset (docs/router.md builds mavlink-routerd)");
        return;
    };
    if !common::ort_dylib_set() {
        return;
    }
    let failure = Failure {
        t_s: 10.0,
        motor: Motor::M2,
        thrust_scale: 0.0,
    };
    let server = flight::sitl(21, 2.0, Some(Duration::from_millis(1000)), 20.0, vec![failure]);
    let (daemon_port, gcs_port) = (free_port(), free_port());
    let dir = std::env::temp_dir().join(format!("propguard-router-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let conf = dir.join("main.conf");
    std::fs::write(
        &conf,
        format!(
            "[General]\nTcpServerPort = 0\nReportStats = false\n\n\
             [UdpEndpoint autopilot]\nMode = Normal\nAddress = 127.0.0.1\nPort = {}\n\n\
             [UdpEndpoint propguard]\nMode = Server\nAddress = 127.0.0.1\nPort = {daemon_port}\n\n\
             [UdpEndpoint gcs]\nMode = Server\nAddress = 127.0.0.1\nPort = {gcs_port}\n",
            server.local_addr().port()
        ),
    )
    .unwrap();
    let mut router = Command::new(&routerd)
        .arg("-c")
        .arg(&conf)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("router.log")).unwrap())
        .spawn()
        .expect("mavlink-routerd starts");
    std::thread::sleep(Duration::from_millis(300));
    let (stop, daemon) = flight::daemon(([127, 0, 0, 1], daemon_port).into(), DetectorKind::Residual);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut gcs = flight::take_off(([127, 0, 0, 1], gcs_port).into()).await;
        let mut t_s = 0.0;
        while t_s < 18.0 {
            match gcs.next(Duration::from_millis(500)).await {
                Some(m) => t_s = vehicle_time_s(&m).map_or(t_s, |t| f64::max(t_s, t)),
                None => {
                    let _ = gcs.heartbeat().await;
                }
            }
        }
    });
    stop.cancel();
    let report = daemon.join().expect("daemon");
    let _ = router.kill();
    let _ = router.wait();
    let summary = server.stop().expect("sitl summary");
    let faults = flight::faults(&report);
    eprintln!(
        "through the router: faults {faults:?}, overrides {:?}, link {:?}",
        summary.vehicle.overrides, report.link
    );
    assert_eq!(faults.first().map(|f| f.1), Some(Motor::M2), "{faults:?}");
    assert!(
        faults[0].0 - 10.0 < 0.2,
        "named {} s after the loss",
        faults[0].0 - 10.0
    );
    assert_eq!(faults.len(), 1, "a verdict that did not happen: {faults:?}");
    assert!(
        summary.vehicle.overrides.accepted > 100,
        "the overrides were not routed"
    );
    assert!(!summary.crashed(), "crashed through the router");
    let _ = std::fs::remove_dir_all(dir);
}
