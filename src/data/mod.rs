//! K-Radar data: synthetic radar frames, file formats and readers.
//!
//! File formats: [`points`] (`sprdr_*.npy`), [`labels`] (`info_label/*.txt`),
//! [`calib`] (`calib_radar_lidar.txt`), [`layout`] (directories and split
//! files), [`roi`] (ROI and evaluation filter).
//!
//! Simulator (see `docs/radar-data.md`): [`scene`] (objects, clutter, ghosts)
//! -> [`radar`] (polar measurement, noise) -> [`preprocess`] (K-Radar's
//! Cartesian resampling and top-q cells), driven by [`synth`] per frame, under
//! [`weather`]; [`writer`] writes a data set in K-Radar's layout.

pub mod calib;
pub mod labels;
pub mod layout;
pub mod points;
pub mod preprocess;
pub mod radar;
pub mod roi;
pub mod scene;
pub mod synth;
pub mod weather;
pub mod writer;

pub use points::{read_points, write_points, Points};
pub use synth::{generate_frame, SynthConfig, SynthFrame};
pub use weather::{Weather, WeatherChoice};
