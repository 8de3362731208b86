//! `spikingrtnh synth`: write a synthetic data set in K-Radar's layout.

use std::path::PathBuf;

use anyhow::Context;
use spikingrtnh::data::synth::SynthConfig;
use spikingrtnh::data::weather::{Weather, WeatherChoice};
use spikingrtnh::data::writer::{write_dataset, DatasetOptions};

/// Arguments of `spikingrtnh synth`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output directory (created if missing; finished frames of the same
    /// settings are kept, other settings are refused).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of frames.
    #[arg(long)]
    pub frames: u64,
    /// Seed of the whole data set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Kept share q of the radar cube's cells (0.01 = 1%, K-Radar's default).
    #[arg(long, default_value_t = 0.01)]
    pub density: f64,
    /// clear, rain, sleet, snow, or mixed (drawn per frame).
    #[arg(long, default_value = "clear")]
    pub weather: String,
    /// Write N x 5 points with a Doppler column.
    #[arg(long)]
    pub doppler: bool,
    /// Share of frames in test.txt.
    #[arg(long, default_value_t = 0.5)]
    pub test_fraction: f64,
    /// Frames per sequence directory.
    #[arg(long, default_value_t = 50)]
    pub frames_per_seq: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let weather = WeatherChoice::from_name(&args.weather).with_context(|| {
        format!(
            "unknown weather `{}` (clear, rain, sleet, snow, mixed)",
            args.weather
        )
    })?;
    let cfg = SynthConfig {
        seed: args.seed,
        density: args.density,
        weather,
        doppler: args.doppler,
        ..Default::default()
    };
    let threads = super::validate::threads("--threads", args.threads)?;
    let opts = DatasetOptions {
        out: args.out.clone(),
        frames: args.frames,
        test_fraction: args.test_fraction,
        threads,
        frames_per_seq: args.frames_per_seq,
    };
    let bar = indicatif::ProgressBar::new(args.frames);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} frames [{elapsed_precise} < {eta_precise}] {per_sec}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let start = std::time::Instant::now();
    let summary = write_dataset(&cfg, &opts, &|| bar.inc(1))
        .with_context(|| format!("writing data set to {}", args.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let n = summary.written.len();
    println!(
        "{}: {} frames written, {} already complete, {:.1} s ({:.1} frames/s, {} threads)",
        args.out.display(),
        n,
        summary.skipped,
        secs,
        if secs > 0.0 { n as f64 / secs } else { 0.0 },
        threads
    );
    if n > 0 {
        let (all, _) = summary.mean_in_box(None);
        println!(
            "density {}: {:.0} points/frame, in-box share {:.3}",
            args.density,
            summary.mean_points(),
            all
        );
        for w in Weather::ALL {
            let (f, k) = summary.mean_in_box(Some(w));
            if k > 0 {
                println!("  {:5}: {k} frames, in-box share {f:.3}", w.name());
            }
        }
    }
    Ok(())
}
