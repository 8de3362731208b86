//! `spikingrtnh show`: a bird's-eye-view PNG of a frame.

use std::path::PathBuf;

use anyhow::Context;
use spikingrtnh::data::calib::{read_calib, Calib};
use spikingrtnh::data::labels::read_labels;
use spikingrtnh::data::layout::sibling_calib;
use spikingrtnh::data::points::read_points;
use spikingrtnh::viz::{read_detections, write_bev_png, BevOptions};

/// Arguments of `spikingrtnh show`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Radar points (`sprdr_*.npy`, N x 4 or N x 5).
    #[arg(long)]
    pub points: PathBuf,
    /// K-Radar label file (LiDAR frame) for the ground-truth boxes.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Radar-LiDAR calibration; default: the sequence's own
    /// `info_calib/calib_radar_lidar.txt` if the label is in K-Radar's layout,
    /// else labels are taken as radar frame.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Detections JSON (`{"detections": [...]}`), radar frame.
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Only draw detections scoring above this.
    #[arg(long, default_value_t = 0.3)]
    pub min_score: f64,
    /// Pixels per metre.
    #[arg(long, default_value_t = 8)]
    pub scale: u32,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        (2..=40).contains(&args.scale),
        "--scale must be 2..=40 pixels per metre"
    );
    super::validate::in_range("--min-score", args.min_score, f64::MIN, f64::MAX)?;
    let points = read_points(&args.points)?;
    let mut gt = Vec::new();
    if let Some(lp) = &args.labels {
        let labels = read_labels(lp, None)?;
        let calib_path = args.calib.clone().or_else(|| sibling_calib(lp));
        let calib = match &calib_path {
            Some(p) => read_calib(p)?,
            None => {
                eprintln!("note: no calibration given or found; labels are drawn as radar frame");
                Calib::identity()
            }
        };
        gt = labels
            .objects
            .iter()
            .filter(|o| o.radar_visible())
            .filter_map(|o| o.bbox_lidar())
            .map(|b| calib.lidar_to_radar(&b))
            .collect();
    }
    let dets = match &args.detections {
        Some(p) => read_detections(p)?,
        None => Vec::new(),
    };
    let opts = BevOptions {
        scale: args.scale,
        min_score: args.min_score,
        ..Default::default()
    };
    write_bev_png(&args.out, &points, &gt, &dets, &opts)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}: {} points, {} boxes, {} detections above {}",
        args.out.display(),
        points.len(),
        gt.len(),
        dets.iter().filter(|d| d.score > args.min_score).count(),
        args.min_score
    );
    Ok(())
}
