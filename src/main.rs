//! The `spikingrtnh` binary: a thin clap front end over the library.

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "spikingrtnh", version, about = "Event-driven SpikingRTNH simulator with an exact op ledger")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write a synthetic K-Radar-style data set.
    Synth(cli::synth::Args),
    /// Draw a bird's-eye-view picture of a frame.
    Show(cli::show::Args),
    /// Run a split and score it by the K-Radar protocol.
    Eval(cli::eval::Args),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Synth(a) => cli::synth::run(a),
        Command::Show(a) => cli::show::run(a),
        Command::Eval(a) => cli::eval::run(a),
    }
}
