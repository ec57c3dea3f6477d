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

# bench_one NAME FILE RUNS [EXTRA ARGS...]: prints one result line and appends
# "NAME median_process_wall" to $work/medians.
bench_one() {
    local name=$1 file=$2 runs=$3
    shift 3
    local i
    : >"$work/$name.runs"
    for ((i = 0; i < runs; i++)); do
        local out="$work/$name-$i"
        local t0 t1
        t0=$(date +%s.%N)
        "$bin" campaign run "$file" --device mock --out "$out" --json "$@" >"$out.json"
        t1=$(date +%s.%N)
        python3 - "$out.json" "$t0" "$t1" >>"$work/$name.runs" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
print(float(sys.argv[3]) - float(sys.argv[2]), v["wall_s"], v["device_time_s"], v["flown"])
PY
        rm -rf "$out" "$out.json"
    done
    python3 - "$name" "$work/$name.runs" "$work/medians" <<'PY'
import statistics, sys
name, runs, medians = sys.argv[1], sys.argv[2], sys.argv[3]
rows = [tuple(float(x) for x in l.split()) for l in open(runs)]
proc = sorted(r[0] for r in rows)
fly = statistics.median(r[1] for r in rows)
device, flown = rows[0][2], int(rows[0][3])
med = statistics.median(proc)
print(f"{name:<16} runs {len(rows):>2}  process wall median {med:7.3f} s (min {proc[0]:.3f}, max {proc[-1]:.3f}),"
      f" flying {fly:7.3f} s, {flown} experiments, device time {device:8.1f} s,"
      f" device/process-wall {device / med:6.1f}x")
open(medians, "a").write(f"{name} {med}\n")
PY
}

cores=$(nproc)
echo "machine: $cores cores, load average $(cut -d' ' -f1-3 /proc/loadavg); $("$bin" --version)"
bench_one quick-1-worker bench/campaigns/quick.toml "$quick_runs" --workers 1
bench_one "quick-$cores-workers" bench/campaigns/quick.toml "$quick_runs"
if ((paper_runs > 0)); then
    bench_one paper-1-worker bench/campaigns/paper.toml "$paper_runs" --workers 1
    bench_one "paper-$cores-workers" bench/campaigns/paper.toml "$paper_runs"
fi
python3 - "$work/medians" <<'PY'
import sys
m = dict(l.split() for l in open(sys.argv[1]))
for c in ("quick", "paper"):
    one = [k for k in m if k.startswith(c + "-1-")]
    many = [k for k in m if k.startswith(c + "-") and not k.startswith(c + "-1-")]
    if one and many:
        print(f"{c}: {many[0]} vs {one[0]} (baseline): {float(m[one[0]]) / float(m[many[0]]):.2f}x faster")
PY
