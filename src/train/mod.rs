//! Training SpikingRTNH (LIF, surrogate gradients) and its ANN counterpart
//! (ReLU) at T = 1, as the paper does.
//!
//! Shape contract: `net::TrainNet` runs a batch of voxel frames through the
//! model file's layers, wired by the simulator's compiled `SynapticGraph`,
//! with unfolded BatchNorm (batch statistics in training mode; in eval mode
//! the running statistics folded by the simulator's `fold_bn`) and produces
//! readout maps in the `output::HeadOutput` layout; `assign` and `loss` turn them into
//! AnchorHeadTemplate losses and gradients; `trainer` runs AdamW epochs and
//! writes checkpoints with `model::weights::save`, which `pipeline::Plan`
//! loads.
//!
//! Files: `conv` (every weighted op over a `Projection`, forward and
//! backward, as gather + faer GEMM, or through `direct`), `direct`
//! (register kernels for small channel counts: pushes of the non-zero
//! inputs, and the input gradient without a gathered matrix), `shifted`
//! (stride-1 "same" convolutions of dense maps as GEMMs on shifted views of
//! the padded input), `lanes` (the element-wise passes with the channel
//! count a compile-time constant, compiled for AVX-512 when present), `bn`,
//! `act` (the simulator's LIF step,
//! surrogates, ReLU), `net`, `assign`, `loss`, `optim`,
//! `data` (samples and flip augmentation), `state` (optimiser sidecar),
//! `trainer`; the parallel phases run on `crate::par`'s pool.

pub mod act;
pub mod assign;
pub mod bn;
pub mod conv;
pub mod data;
pub mod direct;
pub(crate) mod lanes;
pub mod loss;
pub mod net;
pub mod optim;
pub mod shifted;
pub mod state;
pub mod trainer;

pub use act::Surrogate;
pub use net::{Mode, TrainNet};
pub use optim::Schedule;
pub use trainer::{TrainConfig, Trainer};
