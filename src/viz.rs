//! Bird's-eye-view pictures drawn with plotters.
