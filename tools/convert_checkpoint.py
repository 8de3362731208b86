#!/usr/bin/env python3
"""Convert a PyTorch SpikingRTNH / RTNH checkpoint to the safetensors file
that `spikingrtnh run --weights` reads.

Accepts a plain state_dict saved with torch.save, or a training checkpoint
dict holding `model_state_dict` (the K-Radar training code's format; `state_dict`
and `model` are accepted too). Tensor names are kept as they are (e.g.
`backbone.conv0_0.conv.weight`); a DataParallel `module.` prefix is removed.
Floating tensors are written as float32 (or kept as float16 / float64 with
--keep-dtype); `num_batches_tracked` is kept as int64.

The simulator checks every name and shape against the model file and reports
any missing, extra or mis-shaped tensor, so this script does not need to know
the model.

Usage:
    pip install torch safetensors
    python3 tools/convert_checkpoint.py model_29.pt out.safetensors
    python3 tools/convert_checkpoint.py ckpt.pt out.safetensors --strip-prefix backbone. --add-prefix backbone.
"""

import argparse
import os
import sys
import tempfile


def load_state_dict(path):
    import torch

    obj = torch.load(path, map_location="cpu", weights_only=False)
    if isinstance(obj, dict):
        for key in ("model_state_dict", "state_dict", "model"):
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(hasattr(v, "shape") for v in obj.values()):
        raise SystemExit(f"{path}: not a state_dict or a checkpoint dict with model_state_dict")
    return obj


def convert(state, keep_dtype, strip, add):
    import torch

    out = {}
    for name, t in state.items():
        if name.startswith("module."):
            name = name[len("module."):]
        if strip and name.startswith(strip):
            name = name[len(strip):]
        if add:
            name = add + name
        t = t.detach().cpu().contiguous()
        if t.is_floating_point() and not keep_dtype:
            t = t.to(torch.float32)
        out[name] = t
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--keep-dtype", action="store_true", help="keep float16/float64 tensors as they are")
    ap.add_argument("--strip-prefix", default="", help="remove this prefix from every name")
    ap.add_argument("--add-prefix", default="", help="add this prefix to every name")
    args = ap.parse_args()
    from safetensors.torch import save_file

    tensors = convert(load_state_dict(args.checkpoint), args.keep_dtype, args.strip_prefix, args.add_prefix)
    # Write next to the destination, then rename: no half-written output.
    d = os.path.dirname(os.path.abspath(args.out))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp)
        os.replace(tmp, args.out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    print(f"wrote {args.out}: {len(tensors)} tensors", file=sys.stderr)


if __name__ == "__main__":
    main()
