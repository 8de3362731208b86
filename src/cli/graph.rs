//! `spikingrtnh graph`: the compiled synaptic graph of a model.

use std::path::PathBuf;

use spikingrtnh::graph::SynapticGraph;
use spikingrtnh::model::{init, network::Network, topology::Topology};

/// Arguments of `spikingrtnh graph`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model file (TOML).
    #[arg(long)]
    pub model: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let topo = Topology::from_file(&a.model)?;
    // Connectivity does not depend on weight values; any tensors will do.
    let map = init::random_tensors(&topo, 0);
    let graph = SynapticGraph::compile(&Network::new(topo.clone(), &map)?)?;
    print!("{}", spikingrtnh::graph::describe(&graph, &topo));
    Ok(())
}
