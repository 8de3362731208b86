//! Loihi-style deployment: the compiled network in the hardware's fixed
//! point, partitioned onto cores, run event by event with per-core counters,
//! network-on-chip routing, energy and latency. See `docs/deployment.md`.
//!
//! Files: `hw` (hardware files), `quant` (float -> fixed point), `lif_fixed`
//! (Lava's bit-accurate LIF), `mapping` (partition), `placement` (blocks
//! onto cores), `noc`
//! (routing and hops), `sim` (the fixed-point run with its delays: its
//! driver; `fixed_pop` and `fixed_delivery` the event-driven state,
//! `sim_reference` the per-neuron reference; `simd` the run-time SIMD
//! dispatch of its integer loops, `dot4` its VNNI accumulation,
//! `rows8` its AVX2 byte accumulation without VNNI), `timing` (simple and detailed latency), `report`, `sanafe` (export).

#[cfg(test)]
mod byte_rows_check;
pub(crate) mod dot4;
pub mod fixed_delivery;
pub mod fixed_pop;
pub mod frame;
pub mod host;
pub mod hw;
pub mod lif_fixed;
pub mod mapping;
pub mod noc;
pub mod placement;
pub mod quant;
pub mod report;
mod rows8;
pub mod sanafe;
pub mod sim;
pub mod sim_reference;
pub(crate) mod simd;
pub mod timing;
