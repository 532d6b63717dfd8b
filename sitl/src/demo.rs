//! The demo flight (filled in below).

/// Demo options.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {}

/// Run the demo.
pub fn run(_args: &DemoArgs) -> anyhow::Result<()> {
    Ok(())
}
