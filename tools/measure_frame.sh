#!/usr/bin/env bash
# Times one full-size wide frame on the event and dense engines, as quoted in
# the README: a synthetic radar frame at 3% density (about 10k occupied
# voxels), seeded calibrated weights, T = 1, T = 3 with BTI r = 0.8 and 0.9,
# and T = 3 without BTI. Each configuration runs REPEAT times (default 3);
# the script prints every run's engine wall time, the process's CPU time
# (user + sys), peak RSS, synaptic ACs, synaptic events per second of engine
# wall time, and the share of the compute limit:
#
#   compute limit = ACs / (threads x f32 adds per cycle x clock)
#
# (two vector adds per cycle per core: 32 f32 adds with AVX-512, 16 with
# AVX2, 8 otherwise; the clock from /proc/cpuinfo), i.e. the time the ACs
# alone would take at peak.
#
# With TORCH=/path/to/python (a Python with torch, safetensors and numpy),
# tools/torch_dense.py also runs the same network densely in PyTorch on the
# same frame and weights, right after the event runs of each T = 3 case.
#
# Usage: [DENSE=0] [TORCH=python] tools/measure_frame.sh [OUTDIR] [REPEAT] [THREADS]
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
mhz=$(awk -F: '/^cpu MHz/ {print $2; exit}' /proc/cpuinfo | tr -d ' ')
lanes=8
grep -qw avx2 /proc/cpuinfo && lanes=16
grep -qw avx512f /proc/cpuinfo && lanes=32
echo "machine: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores at ${mhz} MHz; load $(cut -d' ' -f1-3 /proc/loadavg); threads $threads; frame $points"
run() {
    local label=$1; shift
    for i in $(seq "$repeat"); do
        /usr/bin/time -f "%U %S %M" -o "$out/time.txt" \
            $bin run --model models/spikingrtnh-wide.toml --weights "$out/wide7.safetensors" \
            --points "$points" --threads "$threads" --report "$out/report.json" "$@" > "$out/run.txt"
        ac=$(grep -o '"synaptic_ac": [0-9]*' "$out/report.json" | tail -1 | grep -o '[0-9]*$')
        wall=$(sed -n 's/^wall time \([0-9.]*\) s$/\1/p' "$out/run.txt")
        read -r user sys rss < "$out/time.txt"
        awk -v l="$label" -v i="$i" -v w="$wall" -v u="$user" -v s="$sys" -v r="$rss" -v ac="$ac" \
            -v th="$threads" -v mhz="$mhz" -v lanes="$lanes" -v load="$(cut -d' ' -f1 /proc/loadavg)" 'BEGIN {
            limit = ac / (th * lanes * mhz * 1e6);
            printf "%s run %d: engine %.3f s wall, process %.2f s CPU (user+sys), peak %.0f MB, synaptic AC %.0f, %.1f G events/s of wall (%.1f G per CPU-second), %.1f%% of the compute limit (%.3f s), load %s\n",
                l, i, w, u + s, r / 1024, ac, ac / w / 1e9, ac / (u + s) / 1e9, 100 * limit / w, limit, load }'
    done
}
torch() {
    [ -n "${TORCH:-}" ] || return 0
    "$TORCH" tools/torch_dense.py --model models/spikingrtnh-wide.toml --weights "$out/wide7.safetensors" \
        --points "$points" --threads "$threads" --repeat "$repeat" --out "$out/torch.json" "$@"
}
run "event T=1      " --engine event --steps 1
run "event T=3 r=0.8" --engine event --steps 3 --ratio 0.8
run "event T=3 r=0.9" --engine event --steps 3 --ratio 0.9
torch --steps 3 --ratio 0.9
run "event T=3      " --engine event --steps 3
if [ "${DENSE:-1}" = 1 ]; then
    run "dense T=1      " --engine dense --steps 1
    run "dense T=3 r=0.8" --engine dense --steps 3 --ratio 0.8
fi
