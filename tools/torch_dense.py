#!/usr/bin/env python3
"""A dense PyTorch CPU version of a spikingrtnh model file, for timing the
event engine against a conventional dense run of the same network on the
same frame (outside the test path: the simulator never needs Python).

It reads the same model TOML and the same safetensors weights (the authors'
tensor names), crops and voxelises the same points the way the simulator
does (strictly inside the ROI, floor((c - min) / voxel) in f32, first point
per voxel wins), builds the BTI subsets (step t >= 2 keeps the points whose
power is above the 1 - r^(t-1) quantile, torch.quantile's linear rule), and
runs every layer densely: Conv3d / toBEV (Conv3d over the whole height) /
ConvTranspose2d / Conv2d, BatchNorm in eval mode, the LIF rule
(u = decay * u + x; spike if u > threshold; reset), the heads averaged over
the steps. It prints the wall and CPU time of the forward pass and the
spikes per layer, and writes them as JSON (--out) so that they can be set
beside `spikingrtnh run --report`.

Usage:
  tools/torch_dense.py --model models/spikingrtnh-wide.toml --weights W.safetensors \
      --points F.npy --steps 3 --ratio 0.9 --threads 2 [--repeat 1] [--out torch.json]
"""

import argparse
import json
import math
import os
import resource
import sys
import time

try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file


def voxelise(geom, pts, idx):
    """Dense [1, C, Z, Y, X] input of the points `idx` (in that order)."""
    vs = np.float32(geom["voxel_size"])
    mins = [np.float32(geom["roi_x"][0]), np.float32(geom["roi_y"][0]), np.float32(geom["roi_z"][0])]
    grid = [round((geom[f"roi_{a}"][1] - geom[f"roi_{a}"][0]) / geom["voxel_size"]) for a in "zyx"]
    c = geom["input_dim"]
    x = torch.zeros((1, c, *grid), dtype=torch.float32)
    p = pts[idx]
    ix = np.floor((p[:, 0] - mins[0]) / vs)
    iy = np.floor((p[:, 1] - mins[1]) / vs)
    iz = np.floor((p[:, 2] - mins[2]) / vs)
    ok = (ix >= 0) & (iy >= 0) & (iz >= 0) & (ix < grid[2]) & (iy < grid[1]) & (iz < grid[0])
    site = (iz * grid[1] + iy) * grid[2] + ix
    seen = set()
    occupied = 0
    flat = x.view(c, -1)
    for k in np.nonzero(ok)[0]:
        s = int(site[k])
        if s in seen:
            continue
        seen.add(s)
        flat[:, s] = torch.from_numpy(p[k, :c].copy())
        occupied += 1
    return x, occupied


def quantile_linear(sorted_pw, q):
    n = len(sorted_pw)
    pos = min(max(q, 0.0), 1.0) * (n - 1)
    lo, hi = math.floor(pos), min(math.ceil(pos), n - 1)
    w = np.float32(pos - lo)
    a, b = sorted_pw[lo], sorted_pw[hi]
    return a + w * (b - a) if w < 0.5 else b - (b - a) * (np.float32(1.0) - w)


def step_inputs(geom, pts, steps, ratio):
    def inside(v, r):
        return (v.astype(np.float64) > r[0]) & (v.astype(np.float64) < r[1])

    kept = np.nonzero(inside(pts[:, 0], geom["roi_x"]) & inside(pts[:, 1], geom["roi_y"]) & inside(pts[:, 2], geom["roi_z"]))[0]
    subsets = []
    pw = np.sort(pts[kept, 3])
    for t in range(1, steps + 1):
        if ratio is None or t == 1:
            subsets.append(kept)
        else:
            th = quantile_linear(pw, 1.0 - ratio ** (t - 1))
            subsets.append(kept[pts[kept, 3] > th])
    return [voxelise(geom, pts, s) for s in subsets]


class Dense:
    def __init__(self, model, weights):
        self.m = model
        self.w = weights
        self.eps = model.get("bn_eps", 1e-5)
        n = model["neuron"]
        self.decay, self.th = n["decay"], n["threshold"]
        self.reset = n.get("reset", "zero")
        self.lif = n.get("activation", "lif") == "lif"
        if n.get("init", "zero") != "zero":
            sys.exit("torch_dense.py: only init = \"zero\" is implemented")

    def layer(self, l, inputs):
        op = l["op"]
        w = self.w[l["weight"] + ".weight"]
        b = self.w.get(l["weight"] + ".bias")
        k, s, p = l.get("kernel"), l.get("stride", 1), l.get("padding", 0)
        x = inputs[0]
        if op == "conv3d":
            y = F.conv3d(x, w, b, stride=s, padding=p)
        elif op == "to_bev":
            y = F.conv3d(x, w, b)[:, :, 0]
        elif op == "conv_transpose2d":
            y = F.conv_transpose2d(x, w, b, stride=s, padding=p)
        elif op == "conv2d":
            y = F.conv2d(x, w, b, stride=s, padding=p)
        else:
            sys.exit(f"torch_dense.py: op {op} not implemented")
        if "bn" in l:
            bn = l["bn"]
            y = F.batch_norm(y, self.w[bn + ".running_mean"], self.w[bn + ".running_var"],
                             self.w[bn + ".weight"], self.w[bn + ".bias"], False, 0.0, self.eps)
        return y

    @torch.no_grad()
    def run(self, frames):
        layers = self.m["layer"]
        heads = {}
        u = {}
        spikes = {l["name"]: [] for l in layers}
        for x0, _ in frames:
            out = {"voxels": x0}
            for l in layers:
                name = l["name"]
                if l["op"] == "concat":
                    out[name] = torch.cat([out[i] for i in l["inputs"]], dim=1)
                    continue
                y = self.layer(l, [out[l["input"]]])
                if l.get("activation") == "none":
                    heads[name] = heads.get(name, 0) + y
                    continue
                if not self.lif:
                    out[name] = torch.relu(y)
                    continue
                v = self.decay * u.get(name, torch.zeros_like(y)) + y
                fired = v > self.th
                if self.reset == "zero":
                    u[name] = torch.where(fired, torch.zeros_like(v), v)
                else:
                    u[name] = torch.where(fired, v - self.th, v)
                out[name] = fired.to(torch.float32)
                spikes[name].append(int(fired.sum()))
        steps = len(frames)
        return {k: v / steps for k, v in heads.items()}, spikes


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--points", required=True)
    ap.add_argument("--steps", type=int, default=1)
    ap.add_argument("--ratio", type=float)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out")
    ap.add_argument("--compare", help="a `spikingrtnh run --report` JSON of the same frame: compare spikes per layer and step")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    with open(a.model, "rb") as f:
        model = tomllib.load(f)
    weights = {k: v.to(torch.float32) for k, v in load_file(a.weights).items()}
    pts = np.load(a.points).astype(np.float32)
    frames = step_inputs(model["geometry"], pts, a.steps, a.ratio)
    net = Dense(model, weights)
    runs = []
    for _ in range(a.repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        heads, spikes = net.run(frames)
        runs.append({"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0})
    total = sum(sum(v) for v in spikes.values())
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report = {
        "torch": torch.__version__,
        "threads": a.threads,
        "steps": a.steps,
        "ratio": a.ratio,
        "voxels_per_step": [n for _, n in frames],
        "runs": runs,
        "spikes_per_layer": spikes,
        "spikes_total": total,
        "peak_rss_mb": rss_mb,
    }
    for r in runs:
        print(f"torch dense forward: {r['wall_s']:.3f} s wall, {r['cpu_s']:.3f} s CPU ({a.threads} threads)")
    print(f"voxels per step {report['voxels_per_step']}, spikes {total}, peak RSS {rss_mb:.0f} MB")
    if a.compare:
        with open(a.compare) as f:
            sim = {l["name"]: [s["spikes_out"] for s in l["per_step"]] for l in json.load(f)["layers"]}
        same = [n for n, v in spikes.items() if v and sim.get(n) == v]
        differ = [n for n, v in spikes.items() if v and sim.get(n) != v]
        report["compare"] = {"same": same, "differ": differ}
        print(f"spikes per layer and step equal to the simulator's in {len(same)} of {len(same) + len(differ)} layers"
              + (f"; differ: {', '.join(differ)}" if differ else ""))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
