//! Command-line front end: argument structs (clap derive) and thin handlers
//! over the library. Each subcommand lives in its own file.

pub mod eval;
pub mod show;
pub mod synth;
