#!/usr/bin/env bash
# Regenerates tests/data/kradar_eval/ from K-Radar's own evaluation code.
#
#   tools/kradar_eval/make_fixtures.sh KRADAR_CHECKOUT PYTHON [WORK_DIR]
#
# KRADAR_CHECKOUT: a checkout of github.com/kaist-avelab/K-Radar (read, never
# copied; for an exported tree set KRADAR_COMMIT to its commit); PYTHON: an interpreter with numpy, numba, scipy and pyyaml. The
# simulator binary must be built (cargo build --release).
set -euo pipefail
kradar=$1
py=$2
work=${3:-$(mktemp -d)}
root=$(cd "$(dirname "$0")/../.." && pwd)
bin=$root/target/release/spikingrtnh
fix=$root/tests/data/kradar_eval
tiny=$root/models/spikingrtnh-tiny.toml
tiny_roi=0,-16,-2,64,16,7.6

# 1. Synthetic data: 500 frames, 100 in test; the tiny SNN and ANN predict.
"$bin" synth --out "$work/data" --frames 500 --seed 7 --test-fraction 0.2
"$bin" eval --model "$tiny" --weights "$root/models/spikingrtnh-tiny-snn.safetensors" \
    --data "$work/data" --split test --out "$work/run-snn"
"$bin" eval --model "$tiny" --weights "$root/models/spikingrtnh-tiny-ann.safetensors" --ann \
    --data "$work/data" --split test --out "$work/run-ann"
for m in snn ann; do
    "$py" "$root/tools/kradar_eval/kradar_eval.py" --kradar "$kradar" --data "$work/data" \
        --split test --pred "$work/run-$m/pred" --roi "$tiny_roi" --out "$work/kr-$m"
done
# 2. The hand-made rule cases (v2.1 tags, ROI bounds, rounding).
python3 "$root/tools/kradar_eval/make_rule_cases.py" --out "$work/rules"
"$py" "$root/tools/kradar_eval/kradar_eval.py" --kradar "$kradar" --data "$work/rules/data" \
    --pred "$work/rules/pred" --label-version v2_1 --out "$work/kr-rules"
# 3. IoU cases.
"$py" "$root/tools/kradar_eval/kradar_eval.py" --kradar "$kradar" --iou-cases 200 --seed 3 \
    --out "$work/kr-iou"

# Copy what the tests read: the test split's labels and calibrations, the
# prediction rows (not the per-frame JSON), K-Radar's rows and AP values.
rm -rf "$fix"
mkdir -p "$fix/synth/data" "$fix/rules"
cp "$work/data/test.txt" "$fix/synth/data/"
while IFS=, read -r seq name; do
    [ -n "$seq" ] || continue
    mkdir -p "$fix/synth/data/$seq/info_label" "$fix/synth/data/$seq/info_calib"
    cp "$work/data/$seq/info_label/$name" "$fix/synth/data/$seq/info_label/"
    cp "$work/data/$seq/info_calib/calib_radar_lidar.txt" "$fix/synth/data/$seq/info_calib/"
    for m in snn ann; do
        if [ -f "$work/run-$m/pred/$seq/$name" ]; then
            mkdir -p "$fix/synth/pred-$m/$seq"
            cp "$work/run-$m/pred/$seq/$name" "$fix/synth/pred-$m/$seq/"
        fi
    done
done < "$work/data/test.txt"
cp "$work/kr-snn/expected.json" "$fix/synth/kradar-snn.json"
cp "$work/kr-ann/expected.json" "$fix/synth/kradar-ann.json"
cp -r "$work/kr-snn/gt_rows" "$fix/synth/gt_rows"
cp -r "$work/rules/data" "$work/rules/pred" "$fix/rules/"
cp "$work/kr-rules/expected.json" "$fix/rules/kradar.json"
cp -r "$work/kr-rules/gt_rows" "$fix/rules/gt_rows"
cp "$work/kr-iou/iou_cases.json" "$fix/iou_cases.json"
echo "fixtures in $fix (work files in $work)"
