//! K-Radar evaluation: AP_3D and AP_BEV, KITTI-style text rows and reports.

pub mod ap;
pub mod atomic;
pub mod kitti_rows;

pub use ap::{
    evaluate, ApEntry, ApTable, EvalConfig, IouConvention, Matching, Metric, RecallPoints,
};
