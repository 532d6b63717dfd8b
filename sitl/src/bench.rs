//! Physics benchmark (filled in below).

/// Benchmark options.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {}

/// Run the benchmark.
pub fn run(_args: &BenchArgs) -> anyhow::Result<()> {
    Ok(())
}
