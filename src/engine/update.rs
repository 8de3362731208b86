//! Neuron-update phase: integrate, fire and reset one chunk of a
//! population, and the one ledger rule for neuron updates that both engines
//! use.
//!
//! Ledger rule (per population, per step, with `c` channels):
//!
//! * a site is *tracked* from the first step in which it receives input (a
//!   spike or a voxel through an in-range synapse) to the end of the run;
//!   with `init = uniform` every site is tracked from the start, because its
//!   neurons do not share a trajectory;
//! * `updates_with_input` = c x sites with input this step;
//! * `updates_without_input` = c x tracked sites without input (the leak);
//! * `idle_neurons` = c x untracked sites: they follow their channel's
//!   shared bias-only trajectory, which costs `c` bias adds per step
//!   (computed whenever `init = zero`);
//! * `bias_adds` = c x tracked sites (+ c for the shared trajectory).
//!
//! Readouts (the head) compute every site: with input, without input, and a
//! bias add per neuron; no idle neurons. The dense engine, which computes
//! every neuron, applies the same rule so that energy under any cost table
//! does not depend on the engine.

use super::state::{merge_sorted, Chunk, ChunkKind, Part, Scratch, NO_SLOT};
use crate::ledger::{OpCounts, OpKind};
use crate::neuron::{InitMode, LifParams};

/// Whether a LIF population's never-stimulated neurons share one trajectory.
pub fn shares_trajectory(params: &LifParams) -> bool {
    params.init == InitMode::Zero
}

/// The neuron-update counts of one LIF population in one step.
pub fn lif_counts(
    params: &LifParams,
    c: usize,
    sites: usize,
    tracked: usize,
    with_input: usize,
) -> OpCounts {
    let (c, sites, tracked, with_input) =
        (c as u64, sites as u64, tracked as u64, with_input as u64);
    let mut k = OpCounts::default();
    k.add(OpKind::UpdatesWithInput, with_input * c);
    k.add(OpKind::UpdatesWithoutInput, (tracked - with_input) * c);
    k.add(OpKind::IdleNeurons, (sites - tracked) * c);
    let shared = if shares_trajectory(params) { c } else { 0 };
    k.add(OpKind::BiasAdds, tracked * c + shared);
    k
}

/// The counts of a readout (or ReLU) population: every neuron computed.
pub fn dense_counts(c: usize, sites: usize, with_input: usize) -> OpCounts {
    let (c, sites, with_input) = (c as u64, sites as u64, with_input as u64);
    let mut k = OpCounts::default();
    k.add(OpKind::UpdatesWithInput, with_input * c);
    k.add(OpKind::UpdatesWithoutInput, (sites - with_input) * c);
    k.add(OpKind::BiasAdds, sites * c);
    k
}

/// One step of the shared trajectory: returns the channels that fired.
pub fn step_background(params: &LifParams, background: &mut [f32], bias: &[f32]) -> Vec<u32> {
    let mut fired = Vec::new();
    for (ch, (u, b)) in background.iter_mut().zip(bias).enumerate() {
        // `0.0 + b` is the current of a neuron without input.
        if params.step(u, 0.0 + b) {
            fired.push(ch as u32);
        }
    }
    fired
}

/// What the update of one chunk reports.
#[derive(Debug, Default, Clone, Copy)]
pub struct ChunkReport {
    pub tracked: usize,
    pub with_input: usize,
}

/// The input current of a tracked neuron: `acc + bias`, or, when a
/// calibration rescales the summed input, `acc * scale + bias`.
#[derive(Debug, Clone, Copy)]
pub struct Current<'a> {
    pub bias: &'a [f32],
    pub scale: Option<&'a [f32]>,
}

/// Integrates and fires one LIF chunk, whose step input is in `scratch`.
/// `bg_before` is the shared trajectory before this step (the membrane a
/// newly tracked site starts from) and `bg_fired` the channels it fires
/// this step (every untracked neuron of those channels spikes). Returns the
/// chunk's spikes in (site, channel) order.
pub fn fire_lif(
    ch: &mut Chunk,
    scratch: &mut Scratch,
    x: Current<'_>,
    bg_before: &[f32],
    bg_fired: &[u32],
) -> (Part, ChunkReport) {
    let ChunkKind::Lif(params) = ch.kind else {
        unreachable!("fire_lif on a LIF chunk")
    };
    let c = ch.c;
    // Sites with their first input become tracked, starting from the
    // shared trajectory.
    let mut newly: Vec<u32> = ch
        .dirty
        .iter()
        .copied()
        .filter(|&l| ch.slot_of[l as usize] == NO_SLOT)
        .collect();
    if !newly.is_empty() {
        newly.sort_unstable();
        // Exact growth: a reallocation per step at most, and no unused
        // capacity (a quarter's headroom measured 20 MB more peak RSS on
        // the wide frame).
        ch.u.reserve_exact(newly.len() * c);
        for &l in &newly {
            ch.slot_of[l as usize] = (ch.u.len() / c) as u32;
            ch.u.extend_from_slice(bg_before);
        }
        ch.tracked = merge_sorted(&ch.tracked, &newly);
    }
    let mut part = Part::with_sites(ch.site0, ch.sites);
    part.ptr.push(0);
    let mut next = 0usize;
    let emit_idle = |part: &mut Part, from: usize, to: usize| {
        for _ in from..to {
            part.chans.extend_from_slice(bg_fired);
            part.ptr.push(part.chans.len() as u32);
        }
    };
    let zeros = vec![0.0f32; c];
    let fire = super::fire::select();
    for &l in &ch.tracked {
        let l = l as usize;
        emit_idle(&mut part, next, l);
        let s = ch.slot_of[l] as usize;
        let u = &mut ch.u[s * c..(s + 1) * c];
        let r = ch.in_slot[l];
        // A site without input this step adds `0.0 + bias`, as the dense engine.
        let a = if r == NO_SLOT {
            &zeros[..]
        } else {
            &scratch.acc[r as usize * c..(r as usize + 1) * c]
        };
        let input = super::fire::Input {
            acc: a,
            bias: x.bias,
            scale: x.scale,
        };
        fire(&params, u, input, &mut part.chans);
        part.ptr.push(part.chans.len() as u32);
        next = l + 1;
    }
    emit_idle(&mut part, next, ch.sites);
    let report = ChunkReport {
        tracked: ch.tracked.len(),
        with_input: ch.dirty.len(),
    };
    ch.clear_input(scratch);
    (part, report)
}

/// Adds one step's output of a readout chunk to its running sum.
pub fn integrate_readout(ch: &mut Chunk, scratch: &mut Scratch, bias: &[f32]) -> ChunkReport {
    let c = ch.c;
    let zeros = vec![0.0f32; c];
    for l in 0..ch.sites {
        let r = ch.in_slot[l];
        let a = if r == NO_SLOT {
            &zeros[..]
        } else {
            &scratch.acc[r as usize * c..(r as usize + 1) * c]
        };
        let out = &mut ch.sum[l * c..(l + 1) * c];
        let last = &mut ch.last[l * c..(l + 1) * c];
        for k in 0..c {
            let v = a[k] + bias[k];
            out[k] += v;
            last[k] = v;
        }
    }
    let report = ChunkReport {
        tracked: ch.sites,
        with_input: ch.dirty.len(),
    };
    ch.clear_input(scratch);
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neuron::ResetMode;

    fn params(init: InitMode) -> LifParams {
        LifParams {
            decay: 0.25,
            threshold: 0.5,
            reset: ResetMode::Zero,
            init,
            init_high: 0.5,
            init_seed: 0,
        }
    }

    #[test]
    fn ledger_rule_partitions_every_neuron() {
        let p = params(InitMode::Zero);
        let k = lif_counts(&p, 4, 100, 30, 12);
        assert_eq!(k.get(OpKind::UpdatesWithInput), 48);
        assert_eq!(k.get(OpKind::UpdatesWithoutInput), 72);
        assert_eq!(k.get(OpKind::IdleNeurons), 280);
        assert_eq!(k.get(OpKind::BiasAdds), 124);
        let u = lif_counts(&params(InitMode::Uniform), 4, 100, 100, 12);
        assert_eq!(u.get(OpKind::IdleNeurons), 0);
        assert_eq!(u.get(OpKind::BiasAdds), 400);
        let d = dense_counts(3, 10, 4);
        assert_eq!(d.neuron_updates(), 30);
        assert_eq!(d.get(OpKind::BiasAdds), 30);
    }

    #[test]
    fn background_fires_on_bias_alone() {
        let p = params(InitMode::Zero);
        let mut bg = vec![0.0; 3];
        assert_eq!(step_background(&p, &mut bg, &[0.6, 0.1, -1.0]), [0]);
        assert_eq!(bg, [0.0, 0.1, -1.0]);
    }

    #[test]
    fn untracked_sites_emit_the_background_channels_in_site_order() {
        use crate::ops::Grid;
        let p = params(InitMode::Zero);
        let mut st =
            super::super::state::PopState::new(&test_pop(p, Grid::new(1, 1, 4), 2)).unwrap();
        let ch = st.chunks[0].get_mut().unwrap();
        let mut sc = Scratch::default();
        let r = ch.input_row(2, &mut sc);
        sc.acc[r * 2] = 1.0; // site 2, channel 0: fires
        let bias = [0.0, 0.0];
        let (part, rep) = fire_lif(
            ch,
            &mut sc,
            Current {
                bias: &bias,
                scale: None,
            },
            &[0.0, 0.0],
            &[1],
        );
        assert_eq!((rep.tracked, rep.with_input), (1, 1));
        assert_eq!(part.ptr, [0, 1, 2, 3, 4]);
        assert_eq!(part.chans, [1, 1, 0, 1]);
        assert!(sc.acc.is_empty(), "the step's accumulators are released");
        assert_eq!(ch.tracked, [2]);
    }

    fn test_pop(p: LifParams, grid: crate::ops::Grid, c: usize) -> crate::graph::Population {
        crate::graph::Population {
            name: "t".into(),
            node: crate::graph::NodeId::new(1),
            grid,
            channels: c,
            kind: crate::graph::PopKind::Lif(p),
            bias: vec![0.0; c],
            bn: false,
            incoming: vec![],
            outgoing: vec![],
        }
    }
}
