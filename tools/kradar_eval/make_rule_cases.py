#!/usr/bin/env python3
"""Writes a small hand-made K-Radar-layout data set that exercises the
ground-truth rules: v2.1 labels with R / L / L1 tags, objects exactly on the
ROI bounds and just outside, outside the azimuth, another class, numbers
that round at 2 decimals, and prediction rows for every frame (one frame
without predictions, written as the dummy row).

  python make_rule_cases.py --out DIR
  python kradar_eval.py --kradar K --data DIR/data --pred DIR/pred \
      --label-version v2_1 --out OUT

Only the standard library is used; the numbers are fixed (no randomness).
"""

import argparse
import os

HEADER = "* idx(tesseract_os2-64_cam-front_os1-128_cam-lrr)={i}_{i}_{i}_{i}_{i}, timestamp=1.0"
# radar = label + (dx, dy), z + 0.7; dx = -2 and dy = 0.5 keep the bounds exact.
CALIB = "* calib radar to lidar\n0.0,-2.0,0.5\n"
DX, DY = -2.0, 0.5


def obj(tag, idx, cls, x, y, z, yaw_deg, l, w, h):
    """A v2.1 object line from radar-frame centre and full extents."""
    return (f"*, {tag}, {idx}, {cls}, {x - DX!r}, {y - DY!r}, {z - 0.7!r}, {yaw_deg!r}, "
            f"{l / 2!r}, {w / 2!r}, {h / 2!r}")


def pred(kw, x, y, z, yaw, l, w, h, score):
    return f"{kw} -1 -1 0 50 50 150 150 {h!r} {w!r} {l!r} {y!r} {z!r} {x!r} {yaw!r} {score!r}"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    a = p.parse_args()
    seq = "7"
    data = os.path.join(a.out, "data")
    os.makedirs(os.path.join(data, seq, "info_label"), exist_ok=True)
    os.makedirs(os.path.join(data, seq, "info_calib"), exist_ok=True)
    with open(os.path.join(data, seq, "info_calib", "calib_radar_lidar.txt"), "w") as f:
        f.write(CALIB)
    frames = []
    # Frame 1: an R sedan found; an L1 sedan (K-Radar evaluates it) missed.
    frames.append(([obj("R", 0, "Sedan", 20.123456, 1.2349, 0.004999, 3.0, 4.321, 1.876, 1.555),
                    obj("L1", 1, "Sedan", 35.5, -3.25, 0.2, -10.0, 4.5, 1.9, 1.6)],
                   [pred("sed", 20.2, 1.3, 0.05, 0.06, 4.3, 1.9, 1.5, 0.91)]))
    # Frame 2: a sedan exactly on x = 72 and a bus exactly on y = 16 (both
    # kept by K-Radar), a sedan just past x = 72 (dropped).
    frames.append(([obj("R", 0, "Sedan", 72.0, 0.0, 0.3, 0.0, 4.0, 2.0, 1.5),
                    obj("L", 1, "Bus or Truck", 40.0, 16.0, 0.5, 90.0, 10.0, 2.5, 3.0),
                    obj("R", 2, "Sedan", 72.25, 5.0, 0.3, 0.0, 4.0, 2.0, 1.5)],
                   [pred("sed", 71.8, 0.1, 0.35, 0.0, 4.1, 2.0, 1.5, 0.8),
                    pred("bus", 40.3, 15.6, 0.6, 1.5707963, 9.5, 2.5, 3.0, 0.7)]))
    # Frame 3: outside the azimuth (atan2(10, 5) = 63 degrees) and a
    # pedestrian: nothing evaluated, so K-Radar skips the frame.
    frames.append(([obj("R", 0, "Sedan", 5.0, 10.0, 0.0, 0.0, 4.0, 2.0, 1.5),
                    obj("R", 1, "Pedestrian", 10.0, 0.0, 0.0, 0.0, 0.6, 0.6, 1.7)],
                   []))
    # Frame 4: two sedans, one found with a box offset by 0.5 m along x, one
    # found twice (a false positive), plus a false-positive bus.
    frames.append(([obj("R", 0, "Sedan", 15.0, -2.0, 0.1, 0.0, 4.0, 2.0, 1.5),
                    obj("R", 1, "Sedan", 28.0, 4.0, 0.2, 30.0, 4.6, 1.95, 1.6)],
                   [pred("sed", 15.5, -2.0, 0.1, 0.0, 4.0, 2.0, 1.5, 0.88),
                    pred("sed", 28.1, 4.05, 0.25, 0.5236, 4.5, 1.9, 1.6, 0.77),
                    pred("sed", 28.3, 3.8, 0.2, 0.6, 4.4, 2.0, 1.5, 0.55),
                    pred("bus", 50.0, -5.0, 0.5, 0.0, 10.0, 2.5, 3.0, 0.6)]))
    # Frame 5: a bus found, a sedan without any prediction (dummy row).
    frames.append(([obj("L1", 0, "Bus or Truck", 45.006, -6.004, 0.995, 179.0, 11.115, 2.605, 3.325)],
                   [pred("bus", 45.0, -6.0, 1.0, 3.1241, 11.1, 2.6, 3.3, 0.65)]))
    frames.append(([obj("R", 0, "Sedan", 60.0, 8.0, 0.0, 45.0, 4.2, 1.8, 1.5)], []))
    # K-Radar's eval_class splits the frames into 10 parts and fails with
    # fewer than 10 evaluated frames: three copies give 15.
    frames = frames * 3
    split = []
    for i, (objs, preds) in enumerate(frames):
        name = f"{i + 1:05d}_{i + 1:05d}.txt"
        with open(os.path.join(data, seq, "info_label", name), "w") as f:
            f.write(HEADER.format(i=f"{i + 1:05d}") + "\n" + "\n".join(objs) + "\n")
        pdir = os.path.join(a.out, "pred", seq)
        os.makedirs(pdir, exist_ok=True)
        with open(os.path.join(pdir, name), "w") as f:
            f.write("\n".join(preds or ["dummy -1 -1 0 0 0 0 0 0 0 0 0 0 0 0 0"]) + "\n")
        split.append(f"{seq},{name}")
    with open(os.path.join(data, "test.txt"), "w") as f:
        f.write("\n".join(split) + "\n")


if __name__ == "__main__":
    main()
