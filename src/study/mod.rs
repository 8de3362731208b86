//! Energy studies in one command: every configuration of a sweep (the ANN,
//! the SNN at T = 1, the SNN with BTI at each (T, r) and readout) run once
//! per frame, the exact integer counts stored per frame, layer and step, and
//! every table, CSV and plot priced from those stored counts.
//!
//! Stages: `config` (settings, configurations, content keys) -> `runner`
//! (lock, manifest, shards, resume; writes `frames/...` records) ->
//! `tables` (AP, energy, the tools' conventions; `study.json`, `study.md`,
//! `study.csv`, `layers.csv`) -> `plots` (PNGs). `merge` combines shard
//! directories into exactly what one process writes. `conditions` gives
//! each frame its weather; `paper` holds the paper's printed figures.

pub mod conditions;
pub mod config;
pub mod merge;
pub mod paper;
pub mod plots;
pub mod record;
pub mod runner;
pub mod tables;

pub use config::{Configuration, Shard, StudySpec};
pub use runner::{run_study, StudyProgress};
