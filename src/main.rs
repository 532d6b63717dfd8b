//! Thin binary: parse flags, build the configuration, hand over to the library.

use clap::Parser;
use propguard::cli::{Cli, Command};

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Run(args) => {
            let config = args.to_config()?;
            propguard::cli::init_tracing(config.log.format);
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            runtime.block_on(async {
                let shutdown = propguard::cli::shutdown_on_signals();
                propguard::run(config, shutdown).await?;
                anyhow::Ok(())
            })
        }
        Command::Bench(args) => propguard::bench::main(&args),
        Command::Replay(args) => {
            let config = args.run.to_config()?;
            // Detect-only: no policy is loaded (nor ONNX Runtime, for the residual detector).
            propguard::cli::init_tracing(config.log.format);
            propguard::replay::main(&config, &args.log, config.log.record.as_deref())
        }
    }
}
