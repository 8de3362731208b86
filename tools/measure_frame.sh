#!/usr/bin/env bash
# Times one full-size wide frame on the event and dense engines, as quoted in
# the README: a synthetic radar frame at 3% density (about 10k occupied
# voxels), seeded calibrated weights, T = 1, T = 3 with BTI r = 0.8, and T = 3
# without BTI. Each configuration runs REPEAT times (default 3); the script
# prints every run's wall time, peak RSS and synaptic ACs.
#
# Usage: tools/measure_frame.sh [OUTDIR] [REPEAT] [THREADS]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/measure}
repeat=${2:-3}
threads=${3:-$(nproc)}
bin=target/release/spikingrtnh
cargo build --release --quiet
mkdir -p "$out"
[ -f "$out/wide7.safetensors" ] || $bin init-weights --model models/spikingrtnh-wide.toml --seed 7 --density 0.03 --out "$out/wide7.safetensors"
[ -d "$out/frame" ] || $bin synth --out "$out/frame" --frames 1 --seed 7 --density 0.03 > /dev/null
points=$(find "$out/frame/rdr_sparse" -name '*.npy' | head -1)
echo "machine: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; threads $threads; frame $points"
run() {
    local label=$1; shift
    for i in $(seq "$repeat"); do
        /usr/bin/time -f "%e s wall, %M KB peak" -o "$out/time.txt" \
            $bin run --model models/spikingrtnh-wide.toml --weights "$out/wide7.safetensors" \
            --points "$points" --threads "$threads" --report "$out/report.json" "$@" > "$out/run.txt"
        ac=$(grep -o '"synaptic_ac": [0-9]*' "$out/report.json" | tail -1 | grep -o '[0-9]*$')
        engine_wall=$(sed -n 's/^wall time //p' "$out/run.txt")
        echo "$label run $i: engine $engine_wall, process $(cat "$out/time.txt"), synaptic AC $ac"
    done
}
run "event T=1      " --engine event --steps 1
run "event T=3 r=0.8" --engine event --steps 3 --ratio 0.8
run "event T=3      " --engine event --steps 3
if [ "${DENSE:-1}" = 1 ]; then
    run "dense T=1      " --engine dense --steps 1
    run "dense T=3 r=0.8" --engine dense --steps 3 --ratio 0.8
fi
