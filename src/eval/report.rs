//! The printed AP table and the JSON report of an evaluation.
//!
//! Shape contract: the table has one row per (class, metric) and one column
//! per IoU threshold, AP in percent with two decimals (`-` when the class
//! has no ground truth and the protocol does not score it 0). The JSON
//! report is `EvalReport` serialised: the whole setup (protocol, rules, ROI,
//! data, mode, and in mode B model, weights, T, r, engine), the table, and
//! the energy in mode B.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::eval::ap::ApTable;
use crate::io::write_atomic;

/// Energy and op totals of a simulated split (mode B).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EnergySummary {
    /// Frames the totals cover.
    pub frames: usize,
    /// Op counts summed over frames (a map by op key in JSON).
    pub ops_total: crate::ledger::OpCounts,
    /// Joules summed over frames.
    pub joules_total: f64,
    /// `joules_total / frames`.
    pub joules_per_frame: f64,
    /// Mean per frame of the conventional estimate (rate x dense ops).
    pub estimate_per_frame: crate::eval::runner::FrameEstimate,
}

/// The whole configuration of an evaluation, as `eval.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSetup {
    /// `kradar-revised`, `kradar-legacy` or `exact`.
    pub protocol: String,
    /// False when `--recall` or `--matching` overrode the protocol's rule.
    pub pure_protocol: bool,
    /// Ground-truth visibility, object filter and rounding.
    pub ground_truth: crate::eval::split::GroundTruthRules,
    /// The evaluated region `[x_min, y_min, z_min, x_max, y_max, z_max]`.
    pub roi: [f64; 6],
    /// Where the ROI came from: `model`, `--roi` or `wide`.
    pub roi_source: String,
    pub data: String,
    pub split: String,
    /// `A` (prediction rows) or `B` (simulated).
    pub mode: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predictions: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_score: Option<f64>,
    /// Mode B: model, weights, steps T, BTI ratio r, engine, ANN.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub run: Option<crate::eval::runner::RunSettings>,
    /// Mode A with `--model`: the model file the ROI came from.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// Mode B with `--deploy`: the hardware file; the AP is the fixed-point
    /// deployment's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deploy: Option<String>,
}

/// Everything `spikingrtnh eval` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub setup: EvalSetup,
    pub table: ApTable,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub energy: Option<EnergySummary>,
}

/// The AP table as text.
pub fn format_table(t: &ApTable) -> String {
    let mut s = String::new();
    let c = &t.config;
    let _ = writeln!(
        s,
        "AP, protocol {}{} ({:?} recall points, {:?} matching, {:?} IoU), {} frames",
        c.protocol.name(),
        if c.is_pure_protocol() {
            ""
        } else {
            " with overrides (not a K-Radar protocol)"
        },
        c.recall,
        c.matching,
        c.convention,
        t.frames
    );
    let _ = write!(s, "{:<14} {:<4} {:>6} {:>6}", "class", "kind", "gt", "det");
    for iou in &t.config.iou_thresholds {
        let _ = write!(s, " {:>8}", format!("@{iou}"));
    }
    s.push('\n');
    for &class in &t.config.classes {
        for &metric in &t.config.metrics {
            let row: Vec<_> = t
                .entries
                .iter()
                .filter(|e| e.class == class && e.metric == metric)
                .collect();
            let (gt, det) = row.first().map_or((0, 0), |e| (e.num_gt, e.num_det));
            let _ = write!(
                s,
                "{:<14} {:<4} {:>6} {:>6}",
                class.kradar_name(),
                metric.label(),
                gt,
                det
            );
            for e in row {
                let v = e.ap.map_or("-".to_string(), |a| format!("{a:.2}"));
                let _ = write!(s, " {v:>8}");
            }
            s.push('\n');
        }
    }
    s
}

/// The energy totals as text.
pub fn format_energy(e: &EnergySummary) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "energy: {:.6e} J total over {} frames, {:.6e} J/frame",
        e.joules_total, e.frames, e.joules_per_frame
    );
    let est = &e.estimate_per_frame;
    let _ = writeln!(
        s,
        "estimate (first layer dense MAC, rate x dense AC), mean per frame: {:.4e} MAC + {:.4e} AC = {:.6e} J ({:.4e} J as the paper's tables print, x10)",
        est.mac, est.ac, est.joules, est.paper_table_joules
    );
    for kind in crate::ledger::OpKind::ALL {
        let (k, v) = (kind.key(), e.ops_total.get(kind));
        let per = if e.frames > 0 {
            v as f64 / e.frames as f64
        } else {
            0.0
        };
        let _ = writeln!(s, "  {k:<24} {v:>18} total {per:>18.1} /frame");
    }
    s
}

/// Writes any serialisable value as pretty JSON, atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::format(path, format!("cannot serialise: {e}")))?;
    write_atomic(path, text.as_bytes())
}
