//! Command-line front end: argument structs (clap derive) and thin handlers
//! over the library. Each subcommand lives in its own file.

pub mod demo;
pub mod deploy;
pub mod eval;
pub mod graph;
pub mod init_weights;
pub mod run;
pub mod show;
pub mod study;
pub mod synth;
pub mod train;
pub mod validate;
