//! `spikingrtnh show` (its owner replaces this file).

/// Arguments of `spikingrtnh show`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`show` is not built yet")
}
