//! Command-line flags of the SITL server and their translation into a
//! validated [`ServerConfig`]: every bad value is refused at start-up with a
//! message that names the flag.

use std::path::PathBuf;

use nalgebra::Vector3;
use propguard_core::Airframe;

use super::clock::Speed;
use super::link::{read_signing_key, LinkAddress};
use super::{ServerConfig, ServerError};
use crate::disturbance::{SensorNoise, WindConfig};
use crate::{Failure, SimConfig};

/// Flags of `propguard-sitl` (no subcommand): run the MAVLink SITL.
#[derive(Debug, Clone, clap::Args)]
pub struct ServerArgs {
    /// Listen for a ground station/daemon here (MAVLink udpin; answers the last peer).
    #[arg(long, value_name = "udp:HOST:PORT", conflicts_with = "connect")]
    pub listen: Option<String>,
    /// Send to a ground station listening here instead (udpout), e.g. MAVProxy's
    /// `--master udp:127.0.0.1:14550` or QGroundControl's default port.
    #[arg(long, value_name = "udp:HOST:PORT")]
    pub connect: Option<String>,
    /// One more port to listen on (repeatable), like PX4's separate links for
    /// the ground station (14550) and the offboard computer (14540): each
    /// peer gets its own link, and every link gets every message.
    #[arg(long = "also-listen", value_name = "udp:HOST:PORT")]
    pub also_listen: Vec<String>,
    /// Airframe preset (`paper`, `mueller2014`) or TOML file.
    #[arg(long, default_value = "paper")]
    pub airframe: String,
    /// Vehicle time per wall time: 1 = real time, a factor (e.g. 10), or `max`.
    #[arg(long, default_value = "1")]
    pub speed: String,
    /// Seed of the wind and sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scheduled failure `t=SECONDS,motor=1..4[,thrust=0..1)` (repeatable).
    #[arg(long = "fail", value_name = "SPEC")]
    pub failures: Vec<String>,
    /// Sensor noise on what the autopilot measures and streams (0.5°, 0.02 rad/s, 2 cm, 3 cm/s).
    #[arg(long)]
    pub noise: bool,
    /// Wind: alone = 2 m/s gusts (1 s correlation); or `n=1,e=0,d=0,gust=2,tau=1`
    /// (mean NED m/s, gust std m/s, gust correlation time s).
    #[arg(long, value_name = "SPEC", num_args = 0..=1, default_missing_value = "default")]
    pub wind: Option<String>,
    /// Truth log CSV (one row per physics step, the columns of DESIGN.md).
    #[arg(long, value_name = "FILE.csv")]
    pub log: Option<PathBuf>,
    /// Milliseconds of vehicle time without SET_ACTUATOR_CONTROL_TARGET before the FC takes the motors back.
    #[arg(long, default_value_t = 100)]
    pub override_timeout_ms: u64,
    /// Accept MAV_CMD_INJECT_FAILURE (refused otherwise, like PX4 with SYS_FAILURE_EN = 0).
    #[arg(long)]
    pub allow_failure_injection: bool,
    /// MAVLink 2 signing key: 32 raw bytes or 64 hex digits. Unsigned packets are then ignored.
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// End the run at the first crash (exit status 3).
    #[arg(long)]
    pub exit_on_crash: bool,
    /// Lock-step with the external controller: while it has the motors, each
    /// control period waits up to this many wall-clock milliseconds for its
    /// answer to the latest attitude (0 = off). Use it when the machine is
    /// too loaded to keep the controller on time at the chosen `--speed`.
    #[arg(long, value_name = "MS", default_value_t = 0)]
    pub lockstep_ms: u64,
    /// End the run after this many seconds of vehicle time (exit status 3 if it crashed).
    #[arg(long, value_name = "SECONDS")]
    pub duration_s: Option<f64>,
}

impl ServerArgs {
    /// The validated configuration.
    pub fn to_config(&self) -> Result<ServerConfig, ServerError> {
        let cfg = |flag: &str, e: &dyn std::fmt::Display| ServerError::Config(format!("--{flag}: {e}"));
        let link = match (&self.listen, &self.connect) {
            (_, Some(c)) => LinkAddress::connect(c).map_err(|e| cfg("connect", &e))?,
            (Some(l), None) => LinkAddress::listen(l).map_err(|e| cfg("listen", &e))?,
            (None, None) => LinkAddress::Listen(([127, 0, 0, 1], 14540).into()),
        };
        let airframe = Airframe::resolve(&self.airframe).map_err(|e| cfg("airframe", &e))?;
        let speed: Speed = self.speed.parse().map_err(|e| cfg("speed", &e))?;
        let failures = self
            .failures
            .iter()
            .map(|f| f.parse::<Failure>())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| cfg("fail", &e))?;
        let wind = self
            .wind
            .as_deref()
            .map(parse_wind)
            .transpose()
            .map_err(|e| cfg("wind", &e))?;
        if self.override_timeout_ms == 0 || self.override_timeout_ms > 60_000 {
            return Err(cfg("override-timeout-ms", &"must be 1..60000"));
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(cfg("duration-s", &"must be a positive number of seconds"));
            }
        }
        let signing_key = self.signing_key.as_deref().map(read_signing_key).transpose()?;
        let mut sim = SimConfig::new(airframe);
        sim.seed = self.seed;
        sim.noise = self.noise.then(SensorNoise::default);
        sim.wind = wind;
        sim.failures = failures;
        let mut config = ServerConfig::new(link, sim);
        config.speed = speed;
        config.vehicle.override_timeout_s = self.override_timeout_ms as f64 / 1000.0;
        config.vehicle.allow_failure_injection = self.allow_failure_injection;
        config.signing_key = signing_key;
        config.truth_log = self.log.clone();
        config.exit_on_crash = self.exit_on_crash;
        config.duration_s = self.duration_s;
        if self.lockstep_ms > 60_000 {
            return Err(cfg("lockstep-ms", &"must be 0..60000"));
        }
        config.lockstep = (self.lockstep_ms > 0).then(|| std::time::Duration::from_millis(self.lockstep_ms));
        config.extra_links = self
            .also_listen
            .iter()
            .map(|l| LinkAddress::listen(l).map_err(|e| cfg("also-listen", &e)))
            .collect::<Result<_, _>>()?;
        Ok(config)
    }
}

/// `default`, or `n=..,e=..,d=..,gust=..,tau=..` (any subset; the rest default).
pub fn parse_wind(spec: &str) -> Result<WindConfig, String> {
    let mut w = WindConfig::default();
    if spec.trim() == "default" {
        return Ok(w);
    }
    let mut mean = Vector3::zeros();
    for part in spec.split(',') {
        let (k, v) = part
            .split_once('=')
            .ok_or_else(|| format!("`{part}` is not key=value"))?;
        let x: f64 = v
            .trim()
            .parse()
            .map_err(|_| format!("`{}` is not a number", v.trim()))?;
        if !x.is_finite() {
            return Err(format!("`{}` is not finite", v.trim()));
        }
        match k.trim() {
            "n" => mean.x = x,
            "e" => mean.y = x,
            "d" => mean.z = x,
            "gust" if x >= 0.0 => w.gust_std_m_s = x,
            "tau" if x > 0.0 => w.gust_time_s = x,
            "gust" | "tau" => return Err(format!("{} must be positive", k.trim())),
            other => return Err(format!("unknown key `{other}` (expected n, e, d, gust, tau)")),
        }
    }
    w.mean_ned_m_s = mean;
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: ServerArgs,
    }

    fn config(argv: &[&str]) -> Result<ServerConfig, ServerError> {
        let mut all = vec!["sitl"];
        all.extend_from_slice(argv);
        Cli::try_parse_from(all)
            .map_err(|e| ServerError::Config(e.to_string()))?
            .args
            .to_config()
    }

    #[test]
    fn flags_become_a_config() {
        let c = config(&[
            "--listen",
            "udp:127.0.0.1:0",
            "--speed",
            "max",
            "--fail",
            "t=1,motor=2",
            "--fail",
            "t=2,motor=3,thrust=0.5",
            "--wind",
            "--noise",
            "--override-timeout-ms",
            "250",
        ])
        .unwrap();
        assert_eq!(c.speed, Speed::Max);
        assert_eq!(c.vehicle.sim.failures.len(), 2);
        assert!(c.vehicle.sim.wind.is_some() && c.vehicle.sim.noise.is_some());
        assert_eq!(c.vehicle.override_timeout_s, 0.25);
        assert_eq!(
            config(&[]).unwrap().link,
            LinkAddress::Listen(([127, 0, 0, 1], 14540).into())
        );
        let w = config(&["--wind", "n=1,gust=0.5"])
            .unwrap()
            .vehicle
            .sim
            .wind
            .unwrap();
        assert_eq!((w.mean_ned_m_s.x, w.gust_std_m_s), (1.0, 0.5));
    }

    #[test]
    fn bad_flags_are_named() {
        for (argv, flag) in [
            (&["--speed", "0"][..], "--speed"),
            (&["--airframe", "nope"][..], "--airframe"),
            (&["--fail", "t=1"][..], "--fail"),
            (&["--wind", "x=1"][..], "--wind"),
            (&["--listen", "tcp:1:2"][..], "--listen"),
            (&["--override-timeout-ms", "0"][..], "--override-timeout-ms"),
            (&["--duration-s=-1"][..], "--duration-s"),
        ] {
            let e = config(argv).unwrap_err().to_string();
            assert!(e.contains(flag), "{argv:?}: {e}");
        }
        assert!(config(&["--signing-key", "/nonexistent/key"])
            .unwrap_err()
            .to_string()
            .contains("signing key"));
    }
}
