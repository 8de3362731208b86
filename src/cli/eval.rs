//! `spikingrtnh eval` (its owner replaces this file).

/// Arguments of `spikingrtnh eval`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`eval` is not built yet")
}
