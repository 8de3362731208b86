//! The one integration-test binary. Modules are named by the behaviour they
//! check; regression tests are named after what broke.

mod detection;
mod evaluation;
mod labels;
mod radar_data;
