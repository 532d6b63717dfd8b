//! `propguard-sitl link-bench`: the two timing numbers of the SITL, measured
//! over real loopback UDP with the server on its own thread (its own
//! single-threaded runtime, i.e. one core) and a ground station beside it.
//!
//! 1. Real-time factor at `--speed max` with ATTITUDE_QUATERNION, ODOMETRY and
//!    ACTUATOR_OUTPUT_STATUS at 100 Hz (plus the default streams), while the
//!    built-in FC hovers: vehicle seconds per wall second, and how many of
//!    the 100 Hz messages the client received.
//! 2. Jitter at `--speed 1`: the wall-clock interval between consecutive
//!    100 Hz ATTITUDE_QUATERNION arrivals (consecutive `time_boot_ms`, 10 ms
//!    apart in vehicle time) minus 10 ms; p50 / p99 / max of its magnitude.
//!
//! Prints one JSON object as its last line (DESIGN.md's contract for numbers).

use std::time::{Duration, Instant};

use anyhow::Context;
use mavlink::dialects::ardupilotmega::{self as dialect, MavCmd, MavMessage, MavResult};
use mavlink::MessageData;
use propguard_core::Airframe;

use super::client::GroundStation;
use super::{LinkAddress, ServerConfig, ServerThread, Speed};
use crate::SimConfig;

/// Options of the measurement.
#[derive(Debug, Clone, clap::Args)]
pub struct LinkBenchArgs {
    /// Vehicle seconds to run at `--speed max`.
    #[arg(long, default_value_t = 60.0)]
    pub max_vehicle_s: f64,
    /// Wall seconds to measure the 100 Hz stream at real time.
    #[arg(long, default_value_t = 10.0)]
    pub realtime_s: f64,
    /// Airframe preset or TOML file.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
}

const T: Duration = Duration::from_secs(5);

fn config(airframe: &Airframe, speed: Speed) -> ServerConfig {
    let mut c = ServerConfig::new(
        LinkAddress::Listen(([127, 0, 0, 1], 0).into()),
        SimConfig::new(airframe.clone()),
    );
    c.speed = speed;
    c
}

async fn fast_streams(gcs: &mut GroundStation) -> anyhow::Result<()> {
    for id in [
        dialect::ATTITUDE_QUATERNION_DATA::ID,
        dialect::ODOMETRY_DATA::ID,
        dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID,
    ] {
        let r = gcs.set_message_interval(id, 10_000.0, T).await;
        anyhow::ensure!(
            r == Some(MavResult::MAV_RESULT_ACCEPTED),
            "SET_MESSAGE_INTERVAL {id}: {r:?}"
        );
    }
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Run both measurements and print the JSON.
pub fn run(args: &LinkBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.max_vehicle_s > 1.0 && args.realtime_s > 0.5,
        "durations too short"
    );
    let airframe = Airframe::resolve(&args.airframe)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;

    // 1. --speed max, hovering, 100 Hz streams.
    let server = ServerThread::spawn(config(&airframe, Speed::Max))?;
    let (rtf_window, received, expected, t_window) = runtime.block_on(async {
        let mut gcs = GroundStation::connect(server.local_addr()).await?;
        fast_streams(&mut gcs).await?;
        let armed = gcs
            .command(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0., 0., 0., 0., 0., 0.],
                T,
            )
            .await;
        let took_off = gcs
            .command(MavCmd::MAV_CMD_NAV_TAKEOFF, [0., 0., 0., 0., 0., 0., 2.0], T)
            .await;
        eprintln!("link-bench: arm {armed:?}, takeoff {took_off:?}");
        let (mut first, mut last, mut n) = (None::<(Instant, f64)>, 0.0, 0u64);
        let deadline = Instant::now() + Duration::from_secs_f64(args.max_vehicle_s / 5.0 + 30.0);
        while Instant::now() < deadline {
            let Some(m) = gcs.next(T).await else { break };
            if let MavMessage::ATTITUDE_QUATERNION(d) = m {
                let t = f64::from(d.time_boot_ms) / 1e3;
                match first {
                    None => first = Some((Instant::now(), t)),
                    Some(_) => n += 1,
                }
                last = t;
                if first.is_some_and(|(_, t0)| t - t0 >= args.max_vehicle_s) {
                    break;
                }
            }
        }
        let (w0, t0) = first.context("no ATTITUDE_QUATERNION at --speed max")?;
        let span = last - t0;
        anyhow::Ok((
            span / w0.elapsed().as_secs_f64(),
            n,
            (span * 100.0).round() as u64,
            span,
        ))
    })?;
    let max_summary = server.stop()?;

    // 2. --speed 1, the 100 Hz stream's arrival intervals.
    let server = ServerThread::spawn(config(&airframe, Speed::Factor(1.0)))?;
    let (errors_ms, rate_hz) = runtime.block_on(async {
        let mut gcs = GroundStation::connect(server.local_addr()).await?;
        fast_streams(&mut gcs).await?;
        let mut arrivals: Vec<(Instant, u32)> = Vec::new();
        let start = Instant::now();
        while start.elapsed().as_secs_f64() < args.realtime_s {
            let Some(m) = gcs.next(T).await else { break };
            if let MavMessage::ATTITUDE_QUATERNION(d) = m {
                arrivals.push((Instant::now(), d.time_boot_ms));
            }
        }
        let mut errors: Vec<f64> = arrivals
            .windows(2)
            .filter(|w| w[1].1.wrapping_sub(w[0].1) == 10)
            .map(|w| ((w[1].0 - w[0].0).as_secs_f64() * 1e3 - 10.0).abs())
            .collect();
        errors.sort_by(f64::total_cmp);
        let span = arrivals
            .last()
            .zip(arrivals.first())
            .map_or(0.0, |(b, a)| f64::from(b.1 - a.1) / 1e3);
        let rate = if span > 0.0 {
            (arrivals.len() - 1) as f64 / span
        } else {
            0.0
        };
        anyhow::Ok((errors, rate))
    })?;
    let rt_summary = server.stop()?;

    let json = serde_json::json!({
        "real_time_factor": rtf_window,
        "real_time_factor_whole_run": max_summary.real_time_factor(),
        "max_speed_vehicle_s": t_window,
        "aq_100hz_received": received,
        "aq_100hz_expected": expected,
        "aq_loss_fraction": if expected > 0 { 1.0 - received as f64 / expected as f64 } else { f64::NAN },
        "max_speed_mode": format!("{:?}", max_summary.vehicle.mode),
        "jitter_ms": {
            "p50": percentile(&errors_ms, 0.5),
            "p99": percentile(&errors_ms, 0.99),
            "max": errors_ms.last().copied().unwrap_or(f64::NAN),
            "intervals": errors_ms.len(),
        },
        "realtime_rate_hz": rate_hz,
        "realtime_late_steps": rt_summary.late_steps,
        "server_pacing": rt_summary.to_json()["pacing"],
    });
    println!("{json}");
    Ok(())
}
