#!/usr/bin/env python3
"""Re-run a `spikingrtnh deploy --export-sanafe DIR` export in SANA-FE 2.2.9.

Usage: python tools/sanafe_check.py DIR STEPS [REPORT.json]

Loads DIR/arch.yaml and DIR/net.yaml with the `sanafe` package (pip install
sanafe==2.2.9, outside the repository), simulates STEPS time steps with the
simple timing model and prints SANA-FE's totals. With REPORT.json (the
deploy command's --report), it prints the simulator's figures beside them.
SANA-FE applies every bias from step 0 and decays in floating point, where
the deployment gates biases to each layer's window and truncates, so the
two agree on the network and mapping, not spike for spike.
"""
import json
import sys

import sanafe


def main():
    d, steps = sys.argv[1], int(sys.argv[2])
    arch = sanafe.load_arch(f"{d}/arch.yaml")
    net = sanafe.load_net(f"{d}/net.yaml", arch)
    chip = sanafe.SpikingChip(arch)
    chip.load(net)
    res = chip.sim(steps, timing_model="simple")
    e = res["energy"]
    print(f"SANA-FE: {steps} steps, energy {e['total']:.4e} J (synapse {e['synapse']:.4e}, "
          f"soma {e['soma']:.4e}, network {e['network']:.4e}), sim time {res['sim_time']:.4e} s, "
          f"spikes {res['spikes']}, messages {res['packets_sent']}, fired {res['neurons_fired']}")
    if len(sys.argv) > 3:
        r = json.load(open(sys.argv[3]))
        t = r["totals"]
        fired = sum(s["spikes"] + s["source_spikes"] for s in r["steps"])
        msgs = sum(s["messages"] for s in r["steps"])
        print(f"spikingrtnh: {len(r['steps'])} steps, chip energy {t['chip_energy_j']:.4e} J, "
              f"latency {t['latency_s']:.4e} s, messages {msgs}, fired {fired}")


if __name__ == "__main__":
    main()
