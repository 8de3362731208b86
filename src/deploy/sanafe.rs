//! Export of a deployment to SANA-FE 2.2.9's YAML formats, so that SANA-FE
//! can re-run the same network, mapping and input spikes.
//!
//! Contract: `DIR/arch.yaml` is one mesh (SANA-FE models one chip) spanning
//! the tiles the mapping uses, `width` x `height` tiles, tile id `x * height
//! + y`, each tile `cores_per_tile` cores with the hardware file's costs in
//! SANA-FE's units (J, s): one `leaky_integrate_fire` soma, an `input` soma
//! per neuron slot (zero cost, for the sources), one synapse unit, the
//! message and hop costs and the barrier as a sync table (a linear barrier
//! is written as its table rows). Chip-to-chip costs are dropped.
//! `DIR/net.yaml` has one group per mapped layer (named as the layer), every
//! neuron, every stored (non-zero) synapse as an edge with its weight in
//! units of `2^-6` of the current (so potentials are Lava's v / 64), LIF
//! attributes (threshold = vth mantissa, leak and input decay, hard reset,
//! bias per neuron), the sources' spike trains, and one mapping line per
//! neuron. SANA-FE's LIF decays in floating point where Lava truncates, so
//! its potentials can differ in low bits; its cost rules are those of
//! `loihi1-sanafe.toml`.

use std::io::Write;
use std::path::Path;

use super::frame::{Deployment, FrameRun};
use super::noc;
use super::sim::Role;
use crate::engine::unpack;
use crate::error::{Error, Result, Setting};
use crate::graph::SynapticGraph;

/// Writes `dir/arch.yaml` and `dir/net.yaml`.
pub fn export(dir: &Path, g: &SynapticGraph, dep: &Deployment, run: &FrameRun) -> Result<()> {
    let hw = &dep.cfg.hw;
    let map = &dep.mapping;
    let m = &hw.mesh;
    if map.cores.is_empty() {
        return Err(Error::setting(
            Setting::ExportSanafe,
            dir.display(),
            "nothing is mapped",
        ));
    }
    let (mut w, mut h) = (1i64, 1i64);
    for a in &map.cores {
        let (x, y) = noc::tile_xy(m, *a);
        w = w.max(x + 1);
        h = h.max(y + 1);
    }
    let tiles = (w * h) as usize;
    let e = &hw.energy;
    let l = &hw.latency;
    let pj = |v: f64| format!("{:e}", v * 1e-12);
    let ns = |v: f64| format!("{:e}", v * 1e-9);
    let mut arch = String::new();
    use std::fmt::Write as _;
    let _ = writeln!(
        arch,
        "# Exported by spikingrtnh from hardware file `{}` ({}).",
        hw.name, hw.source
    );
    let _ = writeln!(
        arch,
        "architecture:\n  name: {}\n  attributes:\n    topology: mesh",
        hw.name
    );
    let _ = writeln!(
        arch,
        "    width: {w}\n    height: {h}\n    link_buffer_size: 16\n    sync_model: table"
    );
    let rows: Vec<String> = hw
        .barrier
        .table
        .iter()
        .map(|r| format!("{}: {:e}", r[0] as u64, r[1] * 1e-9))
        .collect();
    let _ = writeln!(arch, "    latency_sync: {{ {} }}", rows.join(", "));
    let _ = writeln!(
        arch,
        "  tile:\n    - name: tile[0..{}]\n      attributes:",
        tiles - 1
    );
    for (d, en, la) in [
        ("north", e.hop_ns, l.hop_ns),
        ("east", e.hop_ew, l.hop_ew),
        ("south", e.hop_ns, l.hop_ns),
        ("west", e.hop_ew, l.hop_ew),
    ] {
        let _ = writeln!(
            arch,
            "        energy_{d}_hop: {}\n        latency_{d}_hop: {}",
            pj(en),
            ns(la)
        );
    }
    let _ = writeln!(
        arch,
        "      core:\n        - name: core[0..{}]\n          attributes:",
        m.cores_per_tile - 1
    );
    let _ = writeln!(arch, "            buffer_position: soma\n            buffer_inside_unit: false\n            max_neurons_supported: {}", hw.core.neurons);
    let _ = writeln!(arch, "          axon_in:\n            - name: axon_in\n              attributes:\n                energy_message_in: {}\n                latency_message_in: {}", pj(e.message_in), ns(l.message_in));
    let _ = writeln!(arch, "          soma:\n            - name: lif\n              attributes:\n                model: leaky_integrate_fire");
    let _ = writeln!(
        arch,
        "                energy_access_neuron: {}\n                latency_access_neuron: {}\n                energy_update_neuron: {}\n                latency_update_neuron: {}\n                energy_spike_out: {}\n                latency_spike_out: {}",
        pj(e.neuron_access), ns(l.neuron_access), pj(e.neuron_update_active), ns(l.neuron_update_active), pj(e.spike), ns(l.spike)
    );
    let _ = writeln!(arch, "            - name: inputs[0..{}]\n              attributes:\n                model: input", hw.core.neurons - 1);
    for k in [
        "energy_access_neuron",
        "latency_access_neuron",
        "energy_update_neuron",
        "latency_update_neuron",
        "energy_spike_out",
        "latency_spike_out",
    ] {
        let _ = writeln!(arch, "                {k}: 0.0");
    }
    let _ = writeln!(arch, "          dendrite:\n            - name: dendrites\n              attributes:\n                model: accumulator\n                energy_update: 0.0\n                latency_update: 0.0");
    let _ = writeln!(arch, "          synapse:\n            - name: synapse\n              attributes:\n                model: current_based\n                energy_process_spike: {}\n                latency_process_spike: {}", pj(e.synaptic_op), ns(l.synaptic_op));
    let _ = writeln!(arch, "          axon_out:\n            - name: axon_out\n              attributes:\n                energy_message_out: {}\n                latency_message_out: {}", pj(e.message_out), ns(l.message_out));
    crate::io::write_atomic(&dir.join("arch.yaml"), arch.as_bytes())?;

    let shift = hw.format.threshold_shift as i32;
    let unit = (-shift as f64).exp2();
    let steps = run.sim.float_steps;
    let fill = |out: &mut dyn Write| -> std::io::Result<()> {
        writeln!(
            out,
            "# Exported by spikingrtnh: `{}` on `{}`, {} input steps.",
            g.name, hw.name, steps
        )?;
        writeln!(out, "network:\n  name: {}\n  groups:", g.name)?;
        for (p, role) in dep.roles.iter().enumerate() {
            let pop = &g.pops[p];
            match role {
                Role::Source => {
                    writeln!(
                        out,
                        "    - name: {}\n      attributes: [log_spikes: true]\n      neurons:",
                        pop.name
                    )?;
                    let src = run.float.spike_sets.as_ref().map(|r| &r[p]);
                    let mut trains = vec![vec![0u8; steps]; pop.neurons()];
                    if let Some(s) = src {
                        for (t, set) in s.iter().enumerate().take(steps) {
                            for k in set.to_packed() {
                                let (site, ch) = unpack(k);
                                trains[site * pop.channels + ch][t] = 1;
                            }
                        }
                    }
                    for (i, tr) in trains.iter().enumerate() {
                        let v: Vec<String> = tr.iter().map(|b| b.to_string()).collect();
                        writeln!(out, "        - {i}: [spikes: [{}]]", v.join(", "))?;
                    }
                }
                Role::Chip => {
                    let q = dep.quant.pops[p].as_ref().expect("quantised");
                    let unity = (1u64 << q.lif.decay_bits) as f64;
                    writeln!(
                        out,
                        "    - name: {}\n      attributes: [threshold: {:?}, leak_decay: {:?}, input_decay: {:?}, reset_mode: hard, reset: 0.0, log_spikes: true, log_potential: true]\n      neurons:",
                        pop.name,
                        q.lif.vth_mant as f64,
                        (unity - q.lif.dv as f64) / unity,
                        (unity - (q.lif.du as f64 + 1.0)).max(0.0) / unity
                    )?;
                    for i in 0..pop.neurons() {
                        writeln!(
                            out,
                            "        - {i}: [bias: {:?}]",
                            q.bias[i % pop.channels] as f64 * unit
                        )?;
                    }
                }
                _ => {}
            }
        }
        writeln!(out, "  edges:")?;
        for (j, pr) in g.projs.iter().enumerate() {
            if dep.roles[pr.dst.index()] != Role::Chip {
                continue;
            }
            let Some(qp) = dep.quant.projs[j].as_ref() else {
                continue;
            };
            let (sn, dn) = (&g.pops[pr.src].name, &g.pops[pr.dst].name);
            for site in 0..pr.src_grid.sites() {
                let [z, y, x] = pr.src_grid.coords(site);
                for ci in 0..pr.c_in {
                    for &(oz, kz) in pr.fwd[0].of(z) {
                        for &(oy, ky) in pr.fwd[1].of(y) {
                            for &(ox, kx) in pr.fwd[2].of(x) {
                                let o = pr.dst_grid.site(oz as usize, oy as usize, ox as usize);
                                let k = pr.k_index(kz, ky, kx);
                                for co in 0..pr.c_out {
                                    let wv = qp.weight((k * pr.c_in + ci) * pr.c_out + co);
                                    if wv != 0 {
                                        writeln!(
                                            out,
                                            "    - {sn}.{} -> {dn}.{}: [weight: {:?}]",
                                            site * pr.c_in + ci,
                                            o * pr.c_out + co,
                                            wv as f64 * unit
                                        )?;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        writeln!(out, "mappings:")?;
        let mut slot = vec![0usize; map.cores.len()];
        for (p, role) in dep.roles.iter().enumerate() {
            if !matches!(role, Role::Source | Role::Chip) {
                continue;
            }
            let pop = &g.pops[p];
            for i in 0..pop.neurons() {
                let c = map.core_of(p, i / pop.channels, i % pop.channels);
                let a = map.cores[c];
                let (x, y) = noc::tile_xy(m, a);
                let tile = x * h + y;
                if *role == Role::Source {
                    writeln!(
                        out,
                        "  - {}.{i}: [core: {tile}.{}, soma: \"inputs[{}]\"]",
                        pop.name, a.core, slot[c]
                    )?;
                    slot[c] += 1;
                } else {
                    writeln!(out, "  - {}.{i}: [core: {tile}.{}]", pop.name, a.core)?;
                }
            }
        }
        Ok(())
    };
    crate::io::write_atomic_with(&dir.join("net.yaml"), fill)
}
