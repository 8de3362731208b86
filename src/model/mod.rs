//! Model files, checkpoints and the weight-bound network.

pub mod head_spec;
pub mod init;
pub mod network;
pub mod topology;
pub mod weights;
