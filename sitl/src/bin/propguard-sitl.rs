//! propguard-sitl: the MAVLink SITL (default), the physics benchmark, and the demo flight.
//!
//! With no subcommand it runs the MAVLink 2 SITL server from the top-level
//! flags (`propguard-sitl --listen udp:127.0.0.1:14540 --speed 1 ...`), prints
//! `propguard-sitl: listening udpin:ADDR` (or `sending udpout:ADDR`) on stderr
//! once the socket is bound, and a one-line JSON summary on stdout at the end.
//! Exit status: 0, or 3 when the vehicle crashed, 1 on errors, 2 on bad flags.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use propguard_sitl::server::{self, args::ServerArgs, LinkAddress};

/// A PX4-like quadrotor simulator with honest motor-failure physics.
#[derive(Debug, Parser)]
#[command(version, about, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Time the physics step: one vehicle, and the vectorized batch on all cores. Prints JSON.
    Bench(propguard_sitl::bench::BenchArgs),
    /// Fly the built-in flight controller through a motor failure and report what happened.
    Demo(propguard_sitl::demo::DemoArgs),
    /// Time the MAVLink SITL: real-time factor at --speed max with 100 Hz streams, and the
    /// 100 Hz stream's jitter at real time. Prints JSON.
    LinkBench(server::linkbench::LinkBenchArgs),
}

/// Exit status when the vehicle crashed.
const EXIT_CRASHED: u8 = 3;

fn main() -> anyhow::Result<ExitCode> {
    match Cli::parse() {
        Cli {
            command: Some(Command::Bench(args)),
            ..
        } => propguard_sitl::bench::run(&args).map(|()| ExitCode::SUCCESS),
        Cli {
            command: Some(Command::Demo(args)),
            ..
        } => propguard_sitl::demo::run(&args).map(|()| ExitCode::SUCCESS),
        Cli {
            command: Some(Command::LinkBench(args)),
            ..
        } => server::linkbench::run(&args).map(|()| ExitCode::SUCCESS),
        Cli {
            command: None,
            server,
        } => run_server(&server),
    }
}

fn run_server(args: &ServerArgs) -> anyhow::Result<ExitCode> {
    let config = args.to_config()?;
    let link = config.link;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let summary = runtime.block_on(async {
        let server = server::Server::bind(config).await?;
        match link {
            LinkAddress::Connect(_) => {
                eprintln!("propguard-sitl: sending {link} from {}", server.local_addr())
            }
            LinkAddress::Listen(_) => eprintln!(
                "propguard-sitl: listening {}",
                LinkAddress::Listen(server.local_addr())
            ),
        }
        for addr in server.local_addrs().iter().skip(1) {
            eprintln!("propguard-sitl: also listening {}", LinkAddress::Listen(*addr));
        }
        let shutdown = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        anyhow::Ok(server.run(shutdown).await?)
    })?;
    println!("{}", summary.to_json());
    Ok(if summary.crashed() {
        ExitCode::from(EXIT_CRASHED)
    } else {
        ExitCode::SUCCESS
    })
}
