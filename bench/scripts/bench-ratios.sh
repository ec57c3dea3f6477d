#!/usr/bin/env bash
# The recording path's figures, each as a ratio against its ceiling or peer measured
# in the same run (issue table "ceiling or peer"):
#   - replay on 1 thread against the bare MCAP iteration of the same files (goal >= 0.8)
#   - replay on 2 threads against replay on 1 thread (goal >= 1.8x)
#   - one experiment on the mock (firmware + plant + session + recorder) against the
#     firmware and the plant alone, samples/s per core, 1 and 2 experiments at once
#   - the recorder alone: samples/s on one core and bytes per sample on disk, against
#     the recorder of earlier versions (serde_json, zstd 3, 1 MiB chunks) and against
#     the `mcap` crate's writer fed each message (lz4, 4 MiB chunks)
#
# Usage: bench/scripts/bench-ratios.sh
# Runs `cargo bench` for the replay and experiment benches (criterion, short: 1 s
# warm-up, 3 s measurement, 10 samples) and the recorder bench, then reads criterion's
# estimates (target/criterion/<group>/<bench>/new/estimates.json, the mean) and prints
# one table of ratios. Each bench also prints its own interleaved rounds (the
# variants alternated round by round, medians), which a loaded machine disturbs less;
# those lines are repeated under the table. The load average is printed before each
# bench: on a shared machine absolute rates move with it, the ratios much less.
set -euo pipefail
cd "$(dirname "$0")/../.."
target=${CARGO_TARGET_DIR:-$PWD/target}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
criterion_args=(--warm-up-time 1 --measurement-time 3 --noplot)
load() { cut -d' ' -f1-3 /proc/loadavg; }

echo "machine: $(nproc) cores, $(uname -m); load average at the start: $(load)"
: >"$work/loads"
for b in replay experiment; do
    rm -rf "$target/criterion/$b"
    echo "load average before the $b bench: $(load)" | tee -a "$work/loads"
    cargo bench -p hopbench-bench --bench "$b" -- "${criterion_args[@]}" 2>&1 | tee "$work/$b.out"
done
echo "load average before the recorder bench: $(load)" | tee -a "$work/loads"
cargo bench -p hopbench-recording --bench recorder 2>&1 | tee "$work/recorder.out"
echo "load average at the end: $(load)" | tee -a "$work/loads"

python3 - "$target/criterion" "$work" <<'PY'
import json, os, re, sys
crit, work = sys.argv[1], sys.argv[2]

def est(group, name):
    """Mean time per iteration (s) and the elements (samples) per iteration."""
    d = os.path.join(crit, group, name, "new")
    mean = json.load(open(os.path.join(d, "estimates.json")))["mean"]["point_estimate"] / 1e9
    thr = json.load(open(os.path.join(d, "benchmark.json"))).get("throughput") or {}
    return mean, thr.get("Elements")

def rate(t, n):
    return n / t / 1e6

rows = []
bare, n = est("replay", "bare_iteration")
r1, _ = est("replay", "replay_1_cores")
r2, _ = est("replay", "replay_2_cores")
rows.append(("replay, 1 thread (M samples/s)", rate(r1, n),
             "bare MCAP iteration", rate(bare, n), bare / r1, ">= 0.8"))
rows.append(("replay, 2 threads (M samples/s)", rate(r2, n),
             "replay, 1 thread", rate(r1, n), r1 / r2, ">= 1.8"))
ticks, n = est("experiment", "mock_ticks")
one, _ = est("experiment", "mock_session")
two, n2 = est("experiment", "mock_session_2_parallel")
rows.append(("experiment, 1 at once (M samples/s per core)", rate(one, n),
             "firmware + plant alone", rate(ticks, n), ticks / one, ""))
rows.append(("experiment, 2 at once (M samples/s per core)", rate(two, n2) / 2,
             "firmware + plant alone", rate(ticks, n), rate(two, n2) / 2 / rate(ticks, n), ""))

rec = open(os.path.join(work, "recorder.out")).read()
def rec_row(name):
    for line in rec.splitlines():
        if line.startswith(name):
            # name, write M/s, ratio, bytes/sample, read M/s, ratio
            f = re.findall(r"[-+]?\d+\.\d+", line[len(name):])
            return [float(x) for x in f]
    raise SystemExit(f"no recorder line {name!r}")
before = rec_row("before: serde_json, zstd 3, 1 MiB")
default = rec_row("default")
rows.append(("recorder, default options (M samples/s, 1 core)", default[0],
             "recorder before (serde_json, zstd 3)", before[0], default[0] / before[0], ""))
crate = rec_row("mcap crate writer, lz4 0, 4 MiB")
rows.append(("recorder, default options (M samples/s, 1 core)", default[0],
             "the mcap crate's writer, lz4 (the recorder until it wrote its own chunks)",
             crate[0], default[0] / crate[0], ""))
rows.append(("recorder, bytes per sample on disk", default[2],
             "recorder before (serde_json, zstd 3)", before[2], default[2] / before[2], ""))

print()
print("figure | value | ceiling or peer | its value | ratio | goal")
print("--- | --- | --- | --- | --- | ---")
for what, v, peer, pv, ratio, goal in rows:
    print(f"{what} | {v:.2f} | {peer} | {pv:.2f} | {ratio:.2f} | {goal}")
print()
print("criterion means; the benches' own interleaved medians:")
for b in ("replay", "experiment"):
    for line in open(os.path.join(work, f"{b}.out")):
        if "interleaved median" in line:
            print("  " + line.strip())
print("".join("  " + l for l in open(os.path.join(work, "loads"))), end="")
PY
