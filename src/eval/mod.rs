//! K-Radar evaluation: AP_3D and AP_BEV, KITTI-style text rows, split
//! readers, the simulator run over a split, and reports.

pub mod ap;
pub mod deploy_runner;
pub mod kitti_rows;
pub mod report;
pub mod runner;
pub mod split;

pub use ap::{
    evaluate, ApEntry, ApTable, EvalConfig, IouConvention, Matching, Metric, Protocol, RecallPoints,
};
