#!/usr/bin/env bash
# Resident memory over a 10 000-experiment campaign on the mock, run by
# `hopbench campaign run` and by the daemon, and the daemon's memory per queued job.
#
# Usage: bench/scripts/memory.sh [--baseline BIN] [EXPERIMENTS] [QUEUED_JOBS]
#   --baseline BIN  a `hopbench` binary to compare with (or HOPBENCH_BASELINE=BIN)
#   MEMORY_PARTS    (environment) which parts to run, of "campaign daemon queued"
#   EXPERIMENTS     repetitions of the one-point campaign (default 10000)
#   QUEUED_JOBS     brake jobs queued (paused) on a fresh daemon for the per-job
#                   figure (default 2000): a daemon that ran the campaign first reuses
#                   the memory its closing report freed
# The campaign is one grid point (slope 0, 5 m) repeated EXPERIMENTS times with a
# 20 ms hold: short brakes, so the run is about the per-experiment bookkeeping. RSS is
# sampled from /proc/PID/status every 0.2 s; each line gives RSS after each tenth of
# the experiments and the peak (VmHWM). Builds hopbench in release first.
set -euo pipefail
cd "$(dirname "$0")/../.."
baseline=${HOPBENCH_BASELINE:-}
if [[ ${1:-} == --baseline ]]; then
    baseline=${2:?--baseline needs a binary}
    shift 2
fi
experiments=${1:-10000}
queued=${2:-2000}
cargo build --release -p hopbench >&2
bin=$PWD/target/release/hopbench
work=$(mktemp -d)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT
cat >"$work/many.toml" <<EOF
name = "many"
notes = "Memory benchmark: one point, many repetitions, short brakes."
slopes_deg = [0]
distances_m = [5]
repetitions = $experiments
order = "grid"
planner = "paper"
infeasible = "skip"
tolerance = 0.10

[spin_up]
ramp_rad_s2 = 4000
hold_s = 0.02
settle_tolerance_rad_s = 3

[retry]
max_attempts = 1
EOF

# sample PID OUT COUNT_DIR: RSS (kB) and the recordings in COUNT_DIR, until PID ends.
sample() {
    local pid=$1 out=$2 dir=$3
    : >"$out"
    while kill -0 "$pid" 2>/dev/null; do
        local rss hwm n
        rss=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
        hwm=$(awk '/^VmHWM/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
        n=$( (find "$dir" -name '*.mcap' 2>/dev/null || true) | wc -l)
        echo "$n $rss $hwm" >>"$out"
        sleep 0.2
    done
}

summarize() {
    python3 - "$1" "$2" "$experiments" "$(cut -d' ' -f1-3 /proc/loadavg)" <<'PY'
import sys
name, path, total, load = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
rows = [tuple(int(x) for x in l.split()) for l in open(path) if len(l.split()) == 3]
rows = [r for r in rows if r[1] > 0]
marks = []
for k in range(1, 11):
    at = [r for r in rows if r[0] >= total * k // 10]
    marks.append(f"{at[0][1] / 1024:.0f}" if at else "-")
peak = max(r[2] for r in rows) / 1024
print(f"{name:<24} RSS MiB after each tenth of the experiments: {' '.join(marks)}; peak {peak:.0f} MiB"
      f" (load average at the end {load})", flush=True)
PY
}

campaign() {
    local name=$1 b=$2 out="$work/$1-run"
    "$b" campaign run "$work/many.toml" --device mock --out "$out" --json >"$work/$name.json" &
    local pid=$!
    sample "$pid" "$work/$name.rss" "$out"
    wait "$pid"
    summarize "campaign $name" "$work/$name.rss"
    rm -rf "$out"
}

api() { # api SOCKET JSON: one request, prints the reply
    python3 - "$1" "$2" <<'PY'
import socket, sys
s = socket.socket(socket.AF_UNIX)
s.connect(sys.argv[1])
s.sendall(sys.argv[2].encode() + b"\n")
buf = b""
while not buf.endswith(b"\n"):
    buf += s.recv(65536)
print(buf.decode().strip())
PY
}

daemon() {
    local name=$1 b=$2 dir="$work/$1-daemon"
    mkdir -p "$dir"
    "$b" daemon --device mock --data "$dir/data" --socket "$dir/sock" >"$dir/log" 2>&1 &
    local pid=$!
    pids+=("$pid")
    local i
    for ((i = 0; i < 200; i++)); do [[ -S $dir/sock ]] && break; sleep 0.05; done
    sleep 1
    "$b" submit "$work/many.toml" --socket "$dir/sock" >/dev/null
    (sample "$pid" "$dir/rss" "$dir/data") &
    local sampler=$!
    while ! api "$dir/sock" '{"op":"jobs"}' | python3 -c 'import json,sys; j=json.load(sys.stdin)["jobs"]; sys.exit(0 if j and j[-1]["state"] in ("done","failed") else 1)'; do
        sleep 1
    done
    kill "$sampler" 2>/dev/null || true
    summarize "daemon $name" "$dir/rss"
    kill -TERM "$pid"
    wait "$pid" || true
    rm -rf "$dir"
}

queued() { # queued NAME BIN: RSS per job queued on a fresh daemon, its queue paused
    local name=$1 b=$2 dir="$work/$1-queued"
    mkdir -p "$dir"
    "$b" daemon --device mock --data "$dir/data" --socket "$dir/sock" >"$dir/log" 2>&1 &
    local pid=$!
    pids+=("$pid")
    local i
    for ((i = 0; i < 200; i++)); do [[ -S $dir/sock ]] && break; sleep 0.05; done
    sleep 1
    api "$dir/sock" '{"op":"pause"}' >/dev/null
    local before after
    before=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status")
    python3 - "$dir/sock" "$queued" <<'PY'
import socket, sys
s = socket.socket(socket.AF_UNIX)
s.connect(sys.argv[1])
f = s.makefile("rwb")
for _ in range(int(sys.argv[2])):
    f.write(b'{"op":"submit","job":{"kind":"brake","omega_rad_s":300.0,"brake_time_s":0.2,"slope_deg":null,"distance_m":null}}\n')
    f.flush()
    assert b"submitted" in f.readline()
PY
    after=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status")
    python3 -c "import sys; b, a, n = map(int, sys.argv[1:4]); print(f'daemon $name: {n} queued jobs on a fresh daemon: RSS {b/1024:.1f} -> {a/1024:.1f} MiB, {(a-b)*1024/n:.0f} bytes per queued job')" "$before" "$after" "$queued"
    kill -TERM "$pid"
    wait "$pid" || true
    rm -rf "$dir"
}

echo "machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
for part in ${MEMORY_PARTS:-campaign daemon queued}; do
    "$part" new "$bin"
    if [[ -n $baseline ]]; then "$part" baseline "$baseline"; fi
done
