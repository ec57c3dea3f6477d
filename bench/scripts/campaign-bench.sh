#!/usr/bin/env bash
# Campaign benchmark against the mock device: wall time of whole `hopbench campaign
# run` processes (plan, fly, record, journal, final replay) next to the simulated
# device time they flew, as a ratio, with one worker (the baseline: a real board
# flies one experiment at a time) and with one worker per core.
#
# Usage: bench/scripts/campaign-bench.sh [QUICK_RUNS] [PAPER_RUNS]
#   QUICK_RUNS  repetitions of bench/campaigns/quick.toml (default 10)
#   PAPER_RUNS  repetitions of bench/campaigns/paper.toml (default 1; 0 skips it)
# Prints one line per configuration: median process wall time, device time, and
# device time / wall time. Builds hopbench in release first.
set -euo pipefail
cd "$(dirname "$0")/../.."
quick_runs=${1:-10}
paper_runs=${2:-1}

cargo build --release -p hopbench >&2
bin=target/release/hopbench
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# bench_one NAME FILE RUNS [EXTRA ARGS...]: prints "NAME median_wall device ratio".
bench_one() {
    local name=$1 file=$2 runs=$3
    shift 3
    local walls=() device=0 i
    for ((i = 0; i < runs; i++)); do
        local out="$work/$name-$i"
        local t0 t1
        t0=$(date +%s.%N)
        "$bin" campaign run "$file" --device mock --out "$out" --json "$@" >"$out.json"
        t1=$(date +%s.%N)
        walls+=("$(python3 -c "print($t1 - $t0)")")
        device=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['device_time_s'])" "$out.json")
        rm -rf "$out"
    done
    python3 - "$name" "$device" "${walls[@]}" <<'PY'
import statistics, sys
name, device = sys.argv[1], float(sys.argv[2])
walls = sorted(float(w) for w in sys.argv[3:])
med = statistics.median(walls)
print(f"{name:<22} runs {len(walls):>3}  wall median {med:8.3f} s (min {walls[0]:.3f}, max {walls[-1]:.3f})"
      f"  device time {device:9.1f} s  device/wall {device / med:8.1f}x")
PY
}

cores=$(nproc)
echo "machine: $cores cores; $("$bin" --version)"
bench_one quick-1-worker bench/campaigns/quick.toml "$quick_runs" --workers 1
bench_one "quick-$cores-workers" bench/campaigns/quick.toml "$quick_runs"
if ((paper_runs > 0)); then
    bench_one paper-1-worker bench/campaigns/paper.toml "$paper_runs" --workers 1
    bench_one "paper-$cores-workers" bench/campaigns/paper.toml "$paper_runs"
fi
