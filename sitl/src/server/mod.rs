//! The MAVLink 2 SITL server: the simulated vehicle speaking MAVLink on UDP
//! like a PX4 multicopter (system 1, component 1, MAV_AUTOPILOT_PX4,
//! MAV_TYPE_QUADROTOR), so that the PropGuard daemon, pymavlink, MAVProxy
//! and QGroundControl can fly it.
//!
//! Layout (the tokio mini-redis shape): [`run`] / [`Server`] own everything;
//! the binary only parses flags ([`args`]) and calls them.
//! - [`vehicle`]: the pure, synchronous part — simulation, built-in flight
//!   controller, MAVLink behaviour; decoded messages in, messages out, on
//!   vehicle time. [`commands`], [`params`], [`overrides`], [`streams`] and
//!   [`telemetry`] are its pieces.
//! - [`link`]: the UDP edge; [`clock`]: wall-clock pacing.
//! - [`client`]: a minimal ground station on the mavlink crate, for tests
//!   and [`linkbench`] (the timing measurement).
//!
//! Promises of the loop ([`Server::run`]): each iteration handles every
//! message that arrived, runs one control period ([`Vehicle::tick`]), sends
//! what came out, then waits for the wall-clock deadline of the next period
//! (`--speed` factor) or only yields to the socket (`--speed max`). All
//! timestamps are vehicle time, so a run at any speed is the same flight.
//! The run ends on the `shutdown` future, at `duration_s` of vehicle time,
//! or (with `exit_on_crash`) at a crash, and returns a [`Summary`].
//! STATUSTEXT received on one link is forwarded to every other link under
//! its sender's header, as PX4 forwards a companion's messages to the
//! ground station: the daemon's "motor lost" reaches QGroundControl.

pub mod args;
pub mod client;
pub mod clock;
pub mod commands;
pub mod link;
pub mod linkbench;
pub mod overrides;
pub mod params;
pub mod streams;
pub mod telemetry;
pub mod vehicle;

use std::fs::File;
use std::future::Future;
use std::io::BufWriter;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

pub use mavlink::dialects::ardupilotmega as dialect;
use mavlink::dialects::ardupilotmega::MavMessage;
use tokio::time::Instant;

pub use clock::Speed;
pub use link::{LinkAddress, LinkError};
pub use vehicle::{CrashReport, Vehicle, VehicleConfig, VehicleReport};

use crate::truth_log::{CommandSource, TruthLog};
use crate::{SimConfig, SimError};

/// Everything a server run needs.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Where to speak MAVLink.
    pub link: LinkAddress,
    /// The vehicle.
    pub vehicle: VehicleConfig,
    /// Vehicle time against wall-clock time.
    pub speed: Speed,
    /// MAVLink 2 signing key (then unsigned packets are ignored).
    pub signing_key: Option<[u8; 32]>,
    /// Truth log CSV, one row per physics step.
    pub truth_log: Option<PathBuf>,
    /// End the run at the first crash.
    pub exit_on_crash: bool,
    /// End the run at this vehicle time (s).
    pub duration_s: Option<f64>,
    /// More links (e.g. a ground-station port beside the daemon's); each gets every message.
    pub extra_links: Vec<LinkAddress>,
    /// Lock-step with the external controller: while an override has the
    /// motors, each control period waits (at most this long, wall time) for
    /// the override answering the latest attitude sample, as PX4's lockstep
    /// SITL waits for its simulator. A loaded machine then cannot make the
    /// controller late; the vehicle's own override timeout still applies
    /// when the controller goes quiet. `None`: never wait.
    pub lockstep: Option<Duration>,
}

impl ServerConfig {
    /// Real time, 100 ms override timeout, no failure injection, no signing, no log, no end.
    pub fn new(link: LinkAddress, sim: SimConfig) -> ServerConfig {
        ServerConfig {
            link,
            vehicle: VehicleConfig {
                sim,
                override_timeout_s: 0.1,
                allow_failure_injection: false,
            },
            speed: Speed::Factor(1.0),
            signing_key: None,
            truth_log: None,
            exit_on_crash: false,
            duration_s: None,
            extra_links: Vec::new(),
            lockstep: None,
        }
    }
}

/// A server that cannot start or run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Bad simulation configuration.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The link.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The truth log.
    #[error("truth log {path}: {source}")]
    Log {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A bad option.
    #[error("{0}")]
    Config(String),
    /// The server thread could not run.
    #[error("server thread: {0}")]
    Thread(String),
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndReason {
    /// The shutdown future completed (Ctrl-C).
    Shutdown,
    /// The vehicle crashed and `exit_on_crash` was set.
    Crash,
    /// `duration_s` of vehicle time passed.
    Duration,
}

impl EndReason {
    /// Name in the JSON summary.
    pub fn as_str(self) -> &'static str {
        match self {
            EndReason::Shutdown => "shutdown",
            EndReason::Crash => "crash",
            EndReason::Duration => "duration",
        }
    }
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Summary {
    /// Why it ended.
    pub end: EndReason,
    /// The vehicle at the end.
    pub vehicle: VehicleReport,
    /// Wall-clock duration of the run (s).
    pub wall_s: f64,
    /// The speed asked for.
    pub speed: Speed,
    /// Control steps that started more than 100 ms late (real-time runs).
    pub late_steps: u64,
    /// Pacing quality of a speed-factor run: how late the control steps
    /// started, and the error of the interval between consecutive steps (ms,
    /// p50 / p99 / max); `None` at `max` speed.
    pub pacing: Option<PacingStats>,
    /// Messages sent.
    pub sent: u64,
    /// Send errors (e.g. nobody listening at `--connect`).
    pub send_errors: u64,
    /// Messages received.
    pub received: u64,
    /// Messages dropped because the vehicle did not keep up.
    pub inbox_dropped: u64,
    /// Lock-step waits that ran out before the controller answered.
    pub lockstep_timeouts: u64,
}

impl Summary {
    /// Whether the vehicle crashed.
    pub fn crashed(&self) -> bool {
        self.vehicle.crash.is_some()
    }

    /// Vehicle seconds per wall second.
    pub fn real_time_factor(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.vehicle.t_s / self.wall_s
        } else {
            0.0
        }
    }

    /// The one-line JSON summary the binary prints last.
    pub fn to_json(&self) -> serde_json::Value {
        let v = &self.vehicle;
        let o = &v.overrides;
        let c = &v.counts;
        serde_json::json!({
            "crashed": self.crashed(),
            "end": self.end.as_str(),
            "t_s": v.t_s,
            "crash": v.crash.map(|c| serde_json::json!({
                "t_s": c.t_s, "speed_m_s": c.speed_m_s, "tilt_deg": c.tilt_rad.to_degrees()
            })),
            "health_mask": v.health_mask,
            "mode": format!("{:?}", v.mode),
            "position_ned_m": v.position_ned_m,
            "wall_s": self.wall_s,
            "real_time_factor": self.real_time_factor(),
            "speed": self.speed.to_string(),
            "control_steps": v.control_steps,
            "late_steps": self.late_steps,
            "pacing": self.pacing.map(|p| serde_json::json!({
                "steps": p.steps,
                "late_ms": {"p50": p.late_ms[0], "p99": p.late_ms[1], "max": p.late_ms[2]},
                "interval_error_ms": {
                    "p50": p.interval_error_ms[0], "p99": p.interval_error_ms[1], "max": p.interval_error_ms[2]
                },
            })),
            "messages_sent": self.sent,
            "send_errors": self.send_errors,
            "messages_received": self.received,
            "inbox_dropped": self.inbox_dropped,
            "lockstep_timeouts": self.lockstep_timeouts,
            "commands": c.commands,
            "commands_unsupported": c.commands_unsupported,
            "position_targets": c.position_targets,
            "position_targets_rejected": c.position_targets_rejected,
            "overrides": {
                "accepted": o.accepted,
                "rejected_non_finite": o.rejected_non_finite,
                "rejected_not_armed": o.rejected_not_armed,
                "ignored_group": o.ignored_group,
                "clamped": o.clamped,
                "timeouts": o.timeouts,
                "gaps": v.override_gaps,
            },
        })
    }
}

/// Pacing quality, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PacingStats {
    /// Steps measured.
    pub steps: u64,
    /// Lateness of the step start: p50, p99, max (ms).
    pub late_ms: [f64; 3],
    /// |interval − nominal| between consecutive step starts: p50, p99, max (ms).
    pub interval_error_ms: [f64; 3],
}

impl PacingStats {
    fn from_pacer(p: &clock::Pacer) -> Option<PacingStats> {
        let ms = |h: &clock::Histogram| {
            let q = |x: f64| h.quantile(x).map_or(f64::NAN, |d| d.as_secs_f64() * 1e3);
            [q(0.5), q(0.99), h.max().as_secs_f64() * 1e3]
        };
        (p.lateness().count() > 1).then(|| PacingStats {
            steps: p.lateness().count(),
            late_ms: ms(p.lateness()),
            interval_error_ms: ms(p.interval_error()),
        })
    }
}

/// A bound server, ready to run.
#[derive(Debug)]
pub struct Server {
    config: ServerConfig,
    links: Vec<link::Link>,
    vehicle: Vehicle,
    log: Option<TruthLog<BufWriter<File>>>,
}

impl Server {
    /// Build the vehicle, open the truth log, bind the socket (in a tokio runtime).
    pub async fn bind(config: ServerConfig) -> Result<Server, ServerError> {
        if let Some(d) = config.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(ServerError::Config(format!(
                    "duration {d} s: must be a positive number"
                )));
            }
        }
        let t = config.vehicle.override_timeout_s;
        if !(t.is_finite() && t > 0.0) {
            return Err(ServerError::Config(format!(
                "override timeout {t} s: must be positive"
            )));
        }
        let vehicle = Vehicle::new(config.vehicle.clone())?;
        let log = match &config.truth_log {
            Some(path) => {
                let err = |source| ServerError::Log {
                    path: path.clone(),
                    source,
                };
                let file = File::create(path).map_err(err)?;
                let mut log = TruthLog::new(BufWriter::new(file)).map_err(err)?;
                log.record(vehicle.sim(), CommandSource::Fc).map_err(err)?;
                Some(log)
            }
            None => None,
        };
        let mut links = vec![link::Link::open(config.link, config.signing_key).await?];
        for address in &config.extra_links {
            links.push(link::Link::open(*address, config.signing_key).await?);
        }
        Ok(Server {
            config,
            links,
            vehicle,
            log,
        })
    }

    /// The bound local address (the real port when port 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.links[0].local_addr()
    }

    /// Bound local addresses of every link (the primary first).
    pub fn local_addrs(&self) -> Vec<SocketAddr> {
        self.links.iter().map(link::Link::local_addr).collect()
    }

    /// Run until `shutdown` completes, `duration_s` passes, or (with
    /// `exit_on_crash`) the vehicle crashes.
    pub async fn run(self, shutdown: impl Future<Output = ()>) -> Result<Summary, ServerError> {
        let Server {
            config,
            mut links,
            mut vehicle,
            mut log,
        } = self;
        let log_err = |source| ServerError::Log {
            path: config.truth_log.clone().unwrap_or_default(),
            source,
        };
        let started = Instant::now();
        let mut pacer = clock::Pacer::new(config.speed, vehicle.time_s());
        let ticker = clock::Ticker::new().map_err(|e| ServerError::Thread(e.to_string()))?;
        let mut out: Vec<MavMessage> = Vec::with_capacity(64);
        let mut lockstep_timeouts = 0u64;
        tokio::pin!(shutdown);
        let mut forward: Vec<(usize, link::Incoming)> = Vec::new();
        let end = 'run: loop {
            for (i, link) in links.iter_mut().enumerate() {
                while let Some(incoming) = link.try_recv() {
                    take(&mut vehicle, i, incoming, &mut out, &mut forward);
                }
            }
            for (from, incoming) in forward.drain(..) {
                for (j, link) in links.iter_mut().enumerate() {
                    if j != from {
                        link.send_as(&incoming.header, &incoming.message).await;
                    }
                }
            }
            vehicle.tick(log.as_mut(), &mut out).map_err(log_err)?;
            for message in out.drain(..) {
                for link in &mut links {
                    link.send(&message).await;
                }
            }
            if config.exit_on_crash && vehicle.crash().is_some() {
                break EndReason::Crash;
            }
            if config.duration_s.is_some_and(|d| vehicle.time_s() >= d - 1e-9) {
                break EndReason::Duration;
            }
            if let Some(wait) = config.lockstep.filter(|_| vehicle.awaits_override()) {
                let give_up = Instant::now() + wait;
                while vehicle.awaits_override() {
                    tokio::select! {
                        biased;
                        () = &mut shutdown => break 'run EndReason::Shutdown,
                        incoming = links[0].recv() => match incoming {
                            Some(m) => take(&mut vehicle, 0, m, &mut out, &mut forward),
                            None => break,
                        },
                        () = tokio::time::sleep_until(give_up) => {
                            lockstep_timeouts += 1;
                            break;
                        }
                    }
                }
            }
            match pacer.deadline(vehicle.time_s()) {
                Some(deadline) => tokio::select! {
                    biased;
                    () = &mut shutdown => break EndReason::Shutdown,
                    () = ticker.sleep_until(deadline) => pacer.woke(deadline),
                },
                None => tokio::select! {
                    biased;
                    () = &mut shutdown => break EndReason::Shutdown,
                    () = tokio::task::yield_now() => {}
                },
            }
        };
        if let Some(log) = log {
            log.finish().map_err(log_err)?;
        }
        let (mut sent, mut send_errors, mut received, mut inbox_dropped) = (0, 0, 0, 0);
        for link in &links {
            let (s, e, r, d) = link.counts();
            (sent, send_errors, received, inbox_dropped) =
                (sent + s, send_errors + e, received + r, inbox_dropped + d);
        }
        Ok(Summary {
            end,
            vehicle: vehicle.report(),
            wall_s: started.elapsed().as_secs_f64(),
            speed: config.speed,
            late_steps: pacer.late_steps(),
            pacing: PacingStats::from_pacer(&pacer),
            sent,
            send_errors,
            received,
            inbox_dropped,
            lockstep_timeouts,
        })
    }
}

/// One message received on link `from`: the vehicle handles it; a
/// STATUSTEXT is also queued for forwarding to the other links.
fn take(
    vehicle: &mut Vehicle,
    from: usize,
    incoming: link::Incoming,
    out: &mut Vec<MavMessage>,
    forward: &mut Vec<(usize, link::Incoming)>,
) {
    vehicle.handle(&incoming.header, &incoming.message, out);
    if matches!(incoming.message, MavMessage::STATUSTEXT(_)) {
        forward.push((from, incoming));
    }
}

/// Bind and run (see [`Server::run`]).
pub async fn run(config: ServerConfig, shutdown: impl Future<Output = ()>) -> Result<Summary, ServerError> {
    Server::bind(config).await?.run(shutdown).await
}

/// A server running on its own thread with its own single-threaded tokio
/// runtime, as a separate process would (tests and benchmarks).
#[derive(Debug)]
pub struct ServerThread {
    addrs: Vec<SocketAddr>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: Option<std::thread::JoinHandle<Result<Summary, ServerError>>>,
}

impl ServerThread {
    /// Start a server; returns once its socket is bound.
    pub fn spawn(config: ServerConfig) -> Result<ServerThread, ServerError> {
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let handle = std::thread::Builder::new()
            .name("propguard-sitl".into())
            .spawn(move || {
                let runtime = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .map_err(|e| ServerError::Thread(e.to_string()))?;
                runtime.block_on(async move {
                    let server = match Server::bind(config).await {
                        Ok(s) => s,
                        Err(e) => {
                            let _ = addr_tx.send(Err(e.to_string()));
                            return Err(e);
                        }
                    };
                    let _ = addr_tx.send(Ok(server.local_addrs()));
                    server
                        .run(async move {
                            let _ = stop_rx.await;
                        })
                        .await
                })
            })
            .map_err(|e| ServerError::Thread(e.to_string()))?;
        match addr_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(addrs)) => Ok(ServerThread {
                addrs,
                stop: Some(stop),
                handle: Some(handle),
            }),
            Ok(Err(_)) => Err(handle
                .join()
                .map_err(|_| ServerError::Thread("panicked".into()))?
                .err()
                .unwrap_or(ServerError::Thread("failed to start".into()))),
            Err(e) => Err(ServerError::Thread(format!("no address: {e}"))),
        }
    }

    /// The server's address (send to it from a `udpout` client).
    pub fn local_addr(&self) -> SocketAddr {
        self.addrs[0]
    }

    /// Every link's address, the primary first (see `ServerConfig::extra_links`).
    pub fn local_addrs(&self) -> &[SocketAddr] {
        &self.addrs
    }

    /// Whether the run has ended by itself (duration, crash).
    pub fn is_finished(&self) -> bool {
        self.handle.as_ref().is_none_or(|h| h.is_finished())
    }

    /// Stop the run (if still running) and return its summary.
    pub fn stop(mut self) -> Result<Summary, ServerError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.join_inner()
    }

    /// Wait for the run to end by itself, at most `timeout`; then stop it.
    pub fn join_timeout(self, timeout: Duration) -> Result<Summary, ServerError> {
        let until = std::time::Instant::now() + timeout;
        while !self.is_finished() && std::time::Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        self.stop()
    }

    fn join_inner(&mut self) -> Result<Summary, ServerError> {
        match self.handle.take() {
            Some(h) => h
                .join()
                .map_err(|_| ServerError::Thread("server thread panicked".into()))?,
            None => Err(ServerError::Thread("already joined".into())),
        }
    }
}

impl Drop for ServerThread {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
