//! The `spikingrtnh` binary: a thin clap front end over the library.

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "spikingrtnh",
    version,
    about = "Event-driven SpikingRTNH simulator with an exact op ledger"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a seeded synthetic frame through seeded weights of the wide model (needs nothing).
    Demo(cli::demo::Args),
    /// Run one frame and print the exact op ledger.
    Run(cli::run::Args),
    /// Print the compiled synaptic graph of a model.
    Graph(cli::graph::Args),
    /// Write seeded random weights with calibrated BatchNorm statistics.
    InitWeights(cli::init_weights::Args),
    /// Write a synthetic K-Radar-style data set.
    Synth(cli::synth::Args),
    /// Draw a bird's-eye-view picture of a frame.
    Show(cli::show::Args),
    /// Run a split and score it by the K-Radar protocol.
    Eval(cli::eval::Args),
    /// Train SpikingRTNH (or with --ann its ANN) at T = 1 with surrogate gradients.
    Train(cli::train::Args),
    /// Energy study: the paper's tables over a sweep of configurations, sharded and resumable.
    Study(cli::study::Args),
    /// Deploy one frame on a Loihi-style chip: fixed point, mapping, energy, latency.
    Deploy(cli::deploy::Args),
}

fn main() {
    restore_sigpipe();
    tune_malloc();
    let cli = Cli::parse();
    // Errors are for users: the cause chain, no backtrace, exit code 1.
    if let Err(e) = dispatch(cli) {
        eprintln!("error: {}", cli::error_text(&e));
        std::process::exit(1);
    }
}

/// glibc's malloc gives large freed blocks back to the kernel (munmap, or a
/// trim of the heap top), and every page of the next block of that size is
/// faulted in and zeroed again. The runs here allocate and free spike lists
/// of megabytes every step, and on a virtual machine a fault costs several
/// microseconds: on the wide frame's `deploy` the kernel's page work was a
/// sixth of the CPU time. So blocks up to 32 MiB come from the heap, freed
/// memory stays in the process for the next block, and one arena serves
/// every thread (a block freed by one worker is reused by the others).
/// Results do not depend on it. A user's own `GLIBC_TUNABLES` wins.
fn tune_malloc() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("GLIBC_TUNABLES").is_none() {
        // SAFETY: called in main before any thread exists; mallopt only
        // sets allocator parameters.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_ARENA_MAX, 1);
        }
    }
}

/// Rust ignores SIGPIPE, so `println!` into a closed pipe (`... | head`)
/// panics. Restoring the default makes the binary end quietly, as `cat`
/// does; an interrupted output is a temp file the next run removes.
fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called first in main, before any thread exists; SIG_DFL is a
    // valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo(a) => cli::demo::run(a),
        Command::Run(a) => cli::run::run(a),
        Command::Graph(a) => cli::graph::run(a),
        Command::InitWeights(a) => cli::init_weights::run(a),
        Command::Synth(a) => cli::synth::run(a),
        Command::Show(a) => cli::show::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Train(a) => cli::train::run(a),
        Command::Study(a) => cli::study::run(a),
        Command::Deploy(a) => cli::deploy::run(a),
    }
}
