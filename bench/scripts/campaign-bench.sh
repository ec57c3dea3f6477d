#!/usr/bin/env bash
# Campaign benchmark against the mock device: wall time of whole `hopbench campaign
# run` processes (plan, fly, record, journal, final replay) next to the simulated
# device time they flew, with one worker (a real board flies one experiment at a
# time) and with one worker per core, for this tree's build and, side by side, for a
# baseline build of another version.
#
# Usage: bench/scripts/campaign-bench.sh [--baseline BIN] [--remove-each] [QUICK_RUNS] [PAPER_RUNS]
#   --baseline BIN  a `hopbench` binary to compare with (or HOPBENCH_BASELINE=BIN);
#                   e.g. an older commit built apart:
#                     git archive fd3d0b6 | tar -x -C /tmp/base &&
#                     (cd /tmp/base && cargo build --release -p hopbench)
#                   and then --baseline /tmp/base/target/release/hopbench
#   QUICK_RUNS      runs of bench/campaigns/quick.toml per binary (default 10)
#   --remove-each   delete each run's folder right after it (before the next run)
#                   instead of keeping every run's folder until the script ends
#   PAPER_RUNS      runs of bench/campaigns/paper.toml per binary (default 3; 0 skips)
# Each run's folder (a paper campaign's is about 270 MB) is kept until the script
# ends: deleting a run's 1068 files right before the next run made the next run's
# file creations slow on this project's machine (ext4 without a journal skips every
# inode freed in the last minute, or five while its inode table is unwritten, on each
# inode it allocates: 11-18 % of a paper campaign's CPU time in `recently_deleted`
# under `openat`, by `perf record -g`), a cost of the benchmark, not of a campaign.
# The two binaries run alternately (new, baseline, new, ...), so that other jobs on a
# shared machine slow both alike; each line gives the median process wall time, the
# device time it flew and device time / wall time ("x real time"), and, with a
# baseline, the baseline's median and the ratio baseline / new (above 1: faster),
# and the load average when the line's runs ended.
# Every run checks that every sample was recorded (no experiment lost a sample) and
# that the final replay scored every experiment. Builds hopbench in release first.
set -euo pipefail
cd "$(dirname "$0")/../.."
baseline=${HOPBENCH_BASELINE:-}
remove_each=
while [[ ${1:-} == --* ]]; do
    case $1 in
    --baseline)
        baseline=${2:?--baseline needs a binary}
        shift 2
        ;;
    --remove-each)
        remove_each=1
        shift
        ;;
    *)
        echo "campaign-bench: unknown option $1" >&2
        exit 2
        ;;
    esac
done
quick_runs=${1:-10}
paper_runs=${2:-3}
if [[ -n $baseline && ! -x $baseline ]]; then
    echo "campaign-bench: baseline $baseline is not an executable" >&2
    exit 2
fi

cargo build --release -p hopbench >&2
bin=$PWD/target/release/hopbench
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# run_one BIN FILE OUT [EXTRA ARGS...]: one campaign; prints
# "process_wall flying_wall device_time experiments samples".
run_one() {
    local b=$1 file=$2 out=$3
    shift 3
    local t0 t1
    t0=$(date +%s.%N)
    "$b" campaign run "$file" --device mock --out "$out" --json "$@" >"$out.json"
    t1=$(date +%s.%N)
    python3 - "$out.json" "$t0" "$t1" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
report = v["report"]
rows, files = report["experiments"], report["files"]
# The final replay read every recording whole and has a row for each experiment.
assert len(rows) == len(v["attempts"]), (len(rows), len(v["attempts"]))
for f in files:
    assert not f["truncation"] and not f["excluded_chunks"] and f["undecodable"] == 0, f
samples = sum(f["telemetry_samples"] for f in files)
print(float(sys.argv[3]) - float(sys.argv[2]), v["wall_s"], v["device_time_s"], v["flown"], samples)
PY
    rm -f "$out.json"
    if [[ -n $remove_each ]]; then
        rm -rf "$out"
    fi
}

# bench_one NAME FILE RUNS [EXTRA ARGS...]: alternates this build and the baseline.
bench_one() {
    local name=$1 file=$2 runs=$3
    shift 3
    local i
    : >"$work/$name.new"
    : >"$work/$name.base"
    for ((i = 0; i < runs; i++)); do
        run_one "$bin" "$file" "$work/$name-new-$i" "$@" >>"$work/$name.new"
        if [[ -n $baseline ]]; then
            run_one "$baseline" "$file" "$work/$name-base-$i" "$@" >>"$work/$name.base"
        fi
    done
    python3 - "$name" "$work/$name.new" "$work/$name.base" "$(cut -d' ' -f1-3 /proc/loadavg)" <<'PY'
import statistics, sys
name, new, base, loadavg = sys.argv[1:5]
def load(path):
    rows = [tuple(float(x) for x in l.split()) for l in open(path)]
    return rows
n, b = load(new), load(base)
med = lambda rows: statistics.median(r[0] for r in rows)
device, flown, samples = n[0][2], int(n[0][3]), int(n[0][4])
# Same campaign, same seeds: each version records the same samples run after run
# (two versions may differ where the firmware's timing changed between them).
assert all(int(r[4]) == samples for r in n), "this build's sample counts differ between its runs"
base_samples = int(b[0][4]) if b else samples
assert all(int(r[4]) == base_samples for r in b), "the baseline's sample counts differ between its runs"
line = (f"{name:<16} {len(n)} runs: median {med(n):7.3f} s (min {min(r[0] for r in n):.3f},"
        f" max {max(r[0] for r in n):.3f}), {flown} experiments, {samples} samples,"
        f" device time {device:7.1f} s: {device / med(n):6.1f}x real time")
if b:
    line += (f"; baseline median {med(b):7.3f} s ({b[0][2] / med(b):6.1f}x),"
             f" baseline/new {med(b) / med(n):5.2f}x")
    if base_samples != samples:
        line += f" (the baseline records {base_samples} samples)"
print(line + f"; load average {loadavg}", flush=True)
PY
}

cores=$(nproc)
folders="kept until the end"
[[ -z $remove_each ]] || folders="removed after each run"
echo "machine: $cores cores, load average $(cut -d' ' -f1-3 /proc/loadavg); new: $("$bin" --version)${baseline:+; baseline: $baseline}; run folders $folders"
bench_one quick-1-worker bench/campaigns/quick.toml "$quick_runs" --workers 1
bench_one "quick-$cores-workers" bench/campaigns/quick.toml "$quick_runs"
if ((paper_runs > 0)); then
    bench_one paper-1-worker bench/campaigns/paper.toml "$paper_runs" --workers 1
    bench_one "paper-$cores-workers" bench/campaigns/paper.toml "$paper_runs"
fi
echo "load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
