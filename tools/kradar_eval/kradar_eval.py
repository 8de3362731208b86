#!/usr/bin/env python3
"""Scores a project data set and prediction rows with K-Radar's own code.

This is a cross-check tool, not part of the simulator: it makes the fixtures
under tests/data/kradar_eval/ that the Rust tests compare against. It imports
K-Radar's code at run time from a checkout given with --kradar (nothing of it
is copied into this repository):

- ground truth: `KRadarDetection_v2_0.get_label` (datasets/kradar_detection_v2_0.py:
  label parsing, class / onlyR / calibration / ROI-and-azimuth filters) and
  `dict_datum_to_kitti` (utils/util_pipeline.py: the rows, rounded to 2
  decimals), with the label and ROI settings of configs/cfg_SpikingRTNH.yml;
- AP: `get_official_eval_result_revised` (utils/kitti_eval/eval_revised.py) and
  `get_official_eval_result` (utils/kitti_eval/eval.py), reading the rows with
  `kitti_common.get_label_annos`, as `validate_kitti` in
  pipelines/pipeline_detection_v1_0.py does.

The two functions above are methods or helpers of modules that import torch,
open3d and cv2 at the top; they are taken out of the source files with `ast`
and run unchanged on stand-ins of `self`. K-Radar's rotated IoU is a
numba.cuda kernel: it runs here on numba's CUDA simulator
(NUMBA_ENABLE_CUDASIM=1), i.e. on the CPU with numpy float32 arithmetic.

Usage:
  python kradar_eval.py --kradar K --data DATA --split test --pred PDIR \
      --roi 0,-16,-2,64,16,7.6 --out OUT [--label-version v2_0]
  python kradar_eval.py --kradar K --iou-cases N --seed S --out OUT

Outputs (OUT/): expected.json (AP per protocol/class/metric/IoU), and
gt_rows/{seq}/{name} (K-Radar's ground-truth rows per frame); with
--iou-cases, iou_cases.json (box pairs and K-Radar's BEV and 3D IoUs).
Requires numpy, numba, scipy and pyyaml in the venv that runs it.
"""

import argparse
import ast
import json
import os
import os.path as osp
import subprocess
import sys
import tempfile
import types

os.environ["NUMBA_ENABLE_CUDASIM"] = "1"

import numpy as np  # noqa: E402
import yaml  # noqa: E402


class AttrDict(dict):
    """The attribute access of EasyDict, which K-Radar's config objects are."""

    def __getattr__(self, k):
        try:
            return self[k]
        except KeyError as e:
            raise AttributeError(k) from e


def to_attr(v):
    if isinstance(v, dict):
        return AttrDict({k: to_attr(x) for k, x in v.items()})
    return v


def load_defs(path, names, cls=None):
    """Executes the named top-level functions (or methods of class `cls`)
    of a K-Radar source file and returns them."""
    with open(path) as f:
        tree = ast.parse(f.read(), path)
    body = tree.body
    if cls is not None:
        body = next(n for n in body if isinstance(n, ast.ClassDef) and n.name == cls).body
    nodes = [n for n in body if isinstance(n, ast.FunctionDef) and n.name in names]
    missing = set(names) - {n.name for n in nodes}
    if missing:
        sys.exit(f"{path}: no {', '.join(sorted(missing))}")
    ns = {"np": np, "os": os, "osp": osp}
    exec(compile(ast.Module(body=nodes, type_ignores=[]), path, "exec"), ns)
    return {n: ns[n] for n in names}


def import_kitti_eval(kradar):
    d = osp.join(kradar, "utils", "kitti_eval")
    sys.path.insert(0, d)
    try:
        import skimage  # noqa: F401
    except ImportError:
        # kitti_common imports skimage.io for image helpers the evaluation
        # never calls.
        m = types.ModuleType("skimage")
        m.io = types.ModuleType("skimage.io")
        sys.modules["skimage"] = m
        sys.modules["skimage.io"] = m.io
    import kitti_common  # noqa: E402
    import eval as legacy  # noqa: E402
    import eval_revised  # noqa: E402
    return kitti_common, legacy, eval_revised


def kradar_commit(kradar):
    """The checkout's commit, or $KRADAR_COMMIT for an exported tree."""
    try:
        return subprocess.run(["git", "-C", kradar, "rev-parse", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except Exception:
        return os.environ.get("KRADAR_COMMIT")


def read_split(path):
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                seq, name = line.split(",")
                out.append((seq.strip(), name.strip()))
    return out


def ground_truth_rows(args, cfg):
    """K-Radar's ground-truth rows of every split frame with an object."""
    get_label = load_defs(osp.join(args.kradar, "datasets", "kradar_detection_v2_0.py"),
                          ["get_label", "get_calib_values"], cls="KRadarDetection_v2_0")
    to_kitti = load_defs(osp.join(args.kradar, "utils", "util_pipeline.py"),
                         ["dict_datum_to_kitti"])["dict_datum_to_kitti"]
    ds = cfg.DATASET
    roi = AttrDict(ds.roi)
    if args.roi:
        roi["xyz"] = [float(v) for v in args.roi.split(",")]
    this = AttrDict(label_version=args.label_version, label=ds.label, roi=roi,
                    item=ds.item, calib=ds.calib)
    this["get_calib_values"] = lambda p: get_label["get_calib_values"](this, p)
    class_names = [k for k, v in ds.label.items() if isinstance(v, list) and v[1] > 0]
    pline = AttrDict(val_keyword=cfg.VAL.CLASS_VAL_KEYWORD,
                     dict_cls_id_to_name={i + 1: n for i, n in enumerate(class_names)})
    frames = []
    for seq, name in read_split(osp.join(args.data, f"{args.split}.txt")):
        name = name if name.endswith(".txt") else name + ".txt"
        meta = {"header": args.data, "seq": seq,
                f"label_{args.label_version}": osp.join(args.data, seq, "info_label", name)}
        item = get_label["get_label"](this, {"meta": meta})
        if item["meta"]["num_obj"] == 0:  # remove_0_obj
            continue
        labels = [(c, ds.label[c][1], vals, trk) for c, vals, trk, _ in item["meta"]["label"]]
        d = to_kitti(pline, {"label": [labels], "pp_num_bbox": 0,
                             "pp_desc": {"capture_time": "", "road_type": "", "climate": ""}})
        frames.append((seq, name, d["kitti_gt"]))
    return frames


def evaluate(args):
    with open(osp.join(args.kradar, "configs", "cfg_SpikingRTNH.yml")) as f:
        cfg = to_attr(yaml.safe_load(f))
    kitti, legacy, revised = import_kitti_eval(args.kradar)
    frames = ground_truth_rows(args, cfg)
    expected = {"kradar_commit": kradar_commit(args.kradar), "frames": len(frames),
                "split": args.split, "roi": args.roi, "label_version": args.label_version}
    with tempfile.TemporaryDirectory() as tmp:
        gt_dir, pred_dir = osp.join(tmp, "gt"), osp.join(tmp, "pred")
        os.makedirs(gt_dir)
        os.makedirs(pred_dir)
        for i, (seq, name, rows) in enumerate(frames):
            idx = str(i).zfill(6)
            with open(osp.join(gt_dir, idx + ".txt"), "w") as f:
                f.write("".join(r + "\n" for r in rows))
            out = osp.join(args.out, "gt_rows", seq)
            os.makedirs(out, exist_ok=True)
            with open(osp.join(out, name), "w") as f:
                f.write("".join(r + "\n" for r in rows))
            with open(osp.join(args.pred, seq, name)) as f:
                pred = [ln.strip() for ln in f if ln.strip()]
            with open(osp.join(pred_dir, idx + ".txt"), "w") as f:
                f.write("".join(r + "\n" for r in pred))
        dt_annos = kitti.get_label_annos(pred_dir)
        gt_annos = kitti.get_label_annos(gt_dir, list(range(len(frames))))
        for proto, fn in [("kradar-revised", revised.get_official_eval_result_revised),
                          ("kradar-legacy", legacy.get_official_eval_result)]:
            res = {}
            for idx_cls in [0, 1]:
                m, log = fn(gt_annos, dt_annos, idx_cls, is_return_with_dict=True)
                print(f"--- {proto} ---\n{log}")
                res[m["cls"]] = {"iou": [float(v) for v in m["iou"]],
                                 "bev": [float(v) for v in m["bev"]],
                                 "3d": [float(v) for v in m["3d"]]}
            expected[proto] = res
    with open(osp.join(args.out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)


def iou_cases(args):
    """Random box pairs near each other, and bit-identical pairs, with
    K-Radar's BEV and 3D IoUs (revised z_center 0.5 and legacy 1.0)."""
    _, _, revised = import_kitti_eval(args.kradar)
    rng = np.random.default_rng(args.seed)
    cases = []
    for k in range(args.iou_cases):
        x, y, z = rng.uniform(2, 70), rng.uniform(-15, 15), rng.uniform(-1, 2)
        l, w, h = rng.uniform(1, 12), rng.uniform(1, 3), rng.uniform(1, 4)
        yaw = rng.uniform(-np.pi, np.pi)
        gt = [x, y, z, l, w, h, yaw]
        if k % 4 == 0:
            dt = list(gt)
        else:
            dt = [x + rng.normal(0, 0.6), y + rng.normal(0, 0.6), z + rng.normal(0, 0.3),
                  l * rng.uniform(0.7, 1.3), w * rng.uniform(0.7, 1.3), h * rng.uniform(0.7, 1.3),
                  yaw + rng.normal(0, 0.3)]
        # Two decimals on the ground truth half of the time, as K-Radar writes it.
        if k % 2 == 1:
            gt = [float(np.round(v, 2)) for v in gt]
        cases.append((gt, dt))

    def kitti_boxes(bs):
        # A row's location (y, z, x), dimensions read as (l, h, w), rotation_y.
        return np.array([[b[1], b[2], b[0], b[3], b[5], b[4], b[6]] for b in bs], dtype=np.float64)

    g = kitti_boxes([c[0] for c in cases])
    d = kitti_boxes([c[1] for c in cases])
    out = []
    for i in range(len(cases)):
        gi, di = g[i:i + 1], d[i:i + 1]
        # eval_class calls calculate_iou_partly(dt_annos, gt_annos): boxes = dt.
        bev = revised.bev_box_overlap(di[:, [0, 2, 3, 5, 6]], gi[:, [0, 2, 3, 5, 6]])[0, 0]
        d3r = revised.d3_box_overlap(di, gi, z_axis=1, z_center=0.5)[0, 0]
        d3l = revised.d3_box_overlap(di, gi, z_axis=1, z_center=1.0)[0, 0]
        out.append({"gt": cases[i][0], "dt": cases[i][1], "bev": float(bev),
                    "3d_revised": float(d3r), "3d_legacy": float(d3l)})
    with open(osp.join(args.out, "iou_cases.json"), "w") as f:
        json.dump({"kradar_commit": kradar_commit(args.kradar), "seed": args.seed,
                   "box": "[x, y, z, l, w, h, yaw] radar frame", "cases": out}, f, indent=0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kradar", required=True, help="a K-Radar checkout")
    p.add_argument("--data", help="K-Radar-layout data root (labels, calib, split)")
    p.add_argument("--split", default="test")
    p.add_argument("--pred", help="prediction rows {seq}/{name}")
    p.add_argument("--roi", help="x_min,y_min,z_min,x_max,y_max,z_max (default: the config's)")
    p.add_argument("--label-version", default="v2_0", choices=["v1_0", "v1_1", "v2_0", "v2_1"])
    p.add_argument("--iou-cases", type=int, help="write N IoU cases instead of evaluating")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    if args.iou_cases:
        iou_cases(args)
    else:
        if not (args.data and args.pred):
            p.error("--data and --pred are needed to evaluate")
        evaluate(args)


if __name__ == "__main__":
    main()
