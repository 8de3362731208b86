pub mod boxes;
pub mod data;
pub mod detect;
pub mod error;
pub mod eval;
pub mod model;
pub mod output;
pub mod viz;

pub use error::{Error, Result};
