//! The training loop: batches of samples through `TrainNet` in training
//! mode, the head losses against assigned targets, backward, AdamW.
//!
//! Shape contract: an epoch visits every frame once in an order shuffled by
//! a ChaCha8 generator seeded by (seed, epoch), which also draws each
//! sample's flip; the last partial batch is kept. Results depend only on
//! the seed and the data (reductions are in sample order), so resuming from
//! an epoch checkpoint and its optimiser sidecar repeats the same run.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::act::Surrogate;
use super::assign::{Assigner, Targets};
use super::data::{load_sample, roi6, Sample};
use super::loss::{head_loss, HeadMaps, LossConfig, LossParts};
use super::net::{Mode, TrainNet};
use super::optim::{learning_rate, AdamW, Schedule};
use super::state;
use crate::data::layout::FrameRef;
use crate::detect::anchors::generate_anchors;
use crate::error::{Error, InputProblem, Place, Result, Setting};
use crate::model::init::random_tensors;
use crate::model::topology::Topology;
use crate::model::weights::{self, Tensor, TensorMap};
use crate::par::par_map;

/// Options of a training run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub schedule: Schedule,
    /// Random y-flip of each sample with probability 1/2.
    pub flip: bool,
    pub seed: u64,
    pub threads: usize,
    pub surrogate: Surrogate,
    pub loss: LossConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 10,
            batch: 4,
            lr: 1e-3,
            weight_decay: 0.01,
            schedule: Schedule::Constant,
            flip: true,
            seed: 0,
            threads: 1,
            surrogate: Surrogate::default(),
            loss: LossConfig::default(),
        }
    }
}

/// Initial tensors: PyTorch-default convs (`model::init::random_tensors`),
/// identity BatchNorm, and the box readout weights drawn N(0, 0.001) as
/// AnchorHeadSingle does.
pub fn initial_tensors(t: &Topology, seed: u64) -> TensorMap {
    let mut map = random_tensors(t, seed);
    if let Some(l) = t.nodes.iter().find(|l| l.name == t.head.box_) {
        if let Some(w) = &l.weight {
            let name = format!("{w}.weight");
            if let Some(ten) = map.get(&name) {
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb0c5_u64);
                let normal = Normal::new(0.0f32, 0.001).expect("valid normal");
                let data = (0..ten.data.len())
                    .map(|_| normal.sample(&mut rng))
                    .collect();
                let shape = ten.shape.clone();
                map.insert(name, Tensor::new(shape, data));
            }
        }
    }
    map
}

/// A network, its optimiser and its target assigner.
pub struct Trainer {
    pub net: TrainNet,
    pub opt: AdamW,
    pub assigner: Assigner,
    pub cfg: TrainConfig,
    readouts: [usize; 3],
}

/// What one optimiser step reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    pub epoch: usize,
    pub step: u64,
    pub lr: f64,
    pub loss: LossParts,
    pub frames: usize,
}

impl Trainer {
    pub fn new(topology: Topology, tensors: &TensorMap, cfg: TrainConfig) -> Result<Self> {
        let (ny, nx) = topology.head_grid()?;
        let anchors = generate_anchors(&topology.head, ny, nx, roi6(&topology.geometry))?;
        let assigner = Assigner::new(&topology.head, anchors)?;
        let find = |name: &str| {
            topology.node(name).map(|n| n.index()).ok_or_else(|| {
                Error::model(
                    &topology.source,
                    Place::key("head", ""),
                    format!("layer `{name}` does not exist"),
                )
            })
        };
        let readouts = [
            find(&topology.head.cls)?,
            find(&topology.head.box_)?,
            find(&topology.head.dir)?,
        ];
        let per_cell = assigner.anchors.per_cell();
        let want = [
            per_cell * assigner.anchors.classes,
            per_cell * crate::detect::coder::CODE_SIZE,
            per_cell * topology.head.dir_bins,
        ];
        for (&li, w) in readouts.iter().zip(want) {
            let l = &topology.nodes[li];
            if l.out_channels != w || (l.out_grid.y, l.out_grid.x) != (ny, nx) || l.out_grid.z != 1
            {
                return Err(Error::model(
                    &topology.source,
                    Place::Layer(l.name.clone()),
                    format!(
                        "a head map needs {w} channels on the {ny} x {nx} BEV grid; it has {} on {}",
                        l.out_channels, l.out_grid
                    ),
                ));
            }
        }
        if cfg.batch == 0 {
            return Err(Error::setting(Setting::Batch, 0, "must be at least 1"));
        }
        if !(cfg.lr.is_finite() && cfg.lr > 0.0) {
            return Err(Error::setting(
                Setting::LearningRate,
                cfg.lr,
                "must be a positive number",
            ));
        }
        let mut loss = cfg.loss;
        loss.dir_offset = topology.head.dir_offset;
        loss.dir_bins = topology.head.dir_bins;
        let net = TrainNet::from_tensors(topology, tensors, cfg.surrogate, cfg.threads)?;
        let opt = AdamW::new(&net.params, cfg.weight_decay);
        Ok(Trainer {
            net,
            opt,
            assigner,
            cfg: TrainConfig { loss, ..cfg },
            readouts,
        })
    }

    /// Forward pass and losses of a batch (no update). In `Mode::Train`
    /// the BatchNorm running statistics move.
    pub fn loss(
        &mut self,
        samples: &[&Sample],
        mode: Mode,
    ) -> Result<(LossParts, super::net::Forward, Vec<Targets>)> {
        let (parts, _, fwd, targets) = self.forward_loss(samples, mode)?;
        Ok((parts, fwd, targets))
    }

    /// Forward, target assignment and losses with their head gradients.
    fn forward_loss(
        &mut self,
        samples: &[&Sample],
        mode: Mode,
    ) -> Result<(
        LossParts,
        Vec<super::loss::HeadGrads>,
        super::net::Forward,
        Vec<Targets>,
    )> {
        let inputs: Vec<_> = samples.iter().map(|s| &s.voxels).collect();
        let fwd = self.net.forward(&inputs, mode)?;
        let targets: Vec<Targets> = par_map(self.cfg.threads, samples.len(), |b| {
            self.assigner.assign(&samples[b].boxes)
        });
        let [c, bx, d] = self.readouts;
        let maps: Vec<HeadMaps> = (0..samples.len())
            .map(|b| HeadMaps {
                cls: &fwd.nodes[c].out[b],
                box_: &fwd.nodes[bx].out[b],
                dir: &fwd.nodes[d].out[b],
            })
            .collect();
        let (parts, grads) = head_loss(
            &maps,
            &targets,
            &self.assigner.anchors,
            &self.cfg.loss,
            self.cfg.threads,
        );
        Ok((parts, grads, fwd, targets))
    }

    /// One optimiser step on a batch; returns the batch's losses before it.
    pub fn step(&mut self, samples: &[&Sample], lr: f64) -> Result<LossParts> {
        let (parts, grads, fwd, _) = self.forward_loss(samples, Mode::Train)?;
        let [c, bx, d] = self.readouts;
        if !parts.total().is_finite() {
            return Err(Error::setting(
                Setting::LearningRate,
                lr,
                format!(
                    "the loss became non-finite (cls {}, box {}, dir {}); lower the learning rate",
                    parts.cls, parts.loc, parts.dir
                ),
            ));
        }
        let mut gc = Vec::new();
        let mut gb = Vec::new();
        let mut gd = Vec::new();
        for g in grads {
            gc.push(g.cls);
            gb.push(g.box_);
            gd.push(g.dir);
        }
        let pgrads = self.net.backward(&fwd, vec![(c, gc), (bx, gb), (d, gd)])?;
        drop(fwd);
        self.opt.step(&mut self.net.params, &pgrads, lr);
        Ok(parts)
    }
}

/// Where the loss log of checkpoint `out` goes: `{stem}.loss.csv` beside it.
pub fn loss_log_path(out: &Path) -> PathBuf {
    out.with_extension("loss.csv")
}

/// The frame order and flips of one epoch.
pub fn epoch_plan(n: usize, seed: u64, epoch: usize, flip: bool) -> Vec<(usize, bool)> {
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ epoch as u64);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    order
        .into_iter()
        .map(|i| (i, flip && rng.gen_bool(0.5)))
        .collect()
}

/// A whole run: trains `trainer` on `frames` for the configured epochs,
/// starting after `start_epoch` finished ones; after each epoch writes the
/// checkpoint `out` (and its optimiser sidecar) and appends to the loss log.
/// `on_step` sees every step.
pub fn run(
    trainer: &mut Trainer,
    frames: &[FrameRef],
    out: &Path,
    start_epoch: usize,
    on_step: &mut dyn FnMut(&StepReport, f64),
) -> Result<()> {
    if frames.is_empty() {
        return Err(Error::Input {
            at: "the training split".into(),
            problem: InputProblem::NoEvaluatedFrame,
        });
    }
    let cfg = trainer.cfg;
    let per_epoch = frames.len().div_ceil(cfg.batch) as u64;
    let total = per_epoch * cfg.epochs as u64;
    let log = loss_log_path(out);
    let mut csv = if start_epoch > 0 && log.exists() {
        std::fs::read_to_string(&log).map_err(|e| Error::io(&log, e))?
    } else {
        "epoch,step,lr,loss,cls,box,dir,positives,frames_per_s\n".to_string()
    };
    let geom = trainer.net.topology.geometry.clone();
    for epoch in start_epoch..cfg.epochs {
        let plan = epoch_plan(frames.len(), cfg.seed, epoch, cfg.flip);
        for (bi, chunk) in plan.chunks(cfg.batch).enumerate() {
            let t0 = Instant::now();
            let step = epoch as u64 * per_epoch + bi as u64;
            let lr = learning_rate(cfg.schedule, cfg.lr, step, total);
            let samples: Vec<Sample> = par_map(cfg.threads, chunk.len(), |k| {
                let (i, flip) = chunk[k];
                load_sample(&geom, &frames[i], flip)
            })
            .into_iter()
            .collect::<Result<_>>()?;
            let refs: Vec<&Sample> = samples.iter().collect();
            let loss = trainer.step(&refs, lr)?;
            let fps = chunk.len() as f64 / t0.elapsed().as_secs_f64().max(1e-9);
            let rep = StepReport {
                epoch,
                step,
                lr,
                loss,
                frames: chunk.len(),
            };
            csv.push_str(&format!(
                "{},{},{:.6e},{:.6},{:.6},{:.6},{:.6},{},{:.3}\n",
                epoch + 1,
                step + 1,
                lr,
                loss.total(),
                loss.cls,
                loss.loc,
                loss.dir,
                loss.positives,
                fps
            ));
            on_step(&rep, fps);
        }
        let bytes = weights::to_bytes(out, &trainer.net.topology, &trainer.net.to_tensors())?;
        state::commit(
            out,
            &bytes,
            &trainer.net.param_names,
            &trainer.opt,
            state::Progress {
                epoch: epoch + 1,
                seed: cfg.seed,
            },
        )?;
        crate::io::write_atomic(&log, csv.as_bytes())?;
    }
    Ok(())
}
