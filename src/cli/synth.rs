//! `spikingrtnh synth` (its owner replaces this file).

/// Arguments of `spikingrtnh synth`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`synth` is not built yet")
}
