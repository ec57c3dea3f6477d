#!/usr/bin/env bash
# The idle daemon on a real-time mock board: how much telemetry it loses and how much
# CPU it takes while it holds the device with no job.
#
# Usage: bench/scripts/daemon-idle.sh [--baseline BIN] [SECONDS] [RUNS]
#   --baseline BIN  a `hopbench` binary to compare with (or HOPBENCH_BASELINE=BIN)
#   SECONDS         idle time measured per run (default 60)
#   RUNS            runs per binary, alternating with the baseline (default 1)
# Each run serves `hopbench mock --pty --realtime` (2 kHz telemetry, the board's
# 1024-byte transmit buffer, which drops telemetry when nobody reads), starts
# `hopbench daemon --device <the PTY>` on it, waits 5 s, then measures for SECONDS:
# the daemon's CPU from /proc/PID/stat (utime + stime, in clock ticks); the samples
# the daemon's tap saw and missed over the window (`hopbench status --json` at its
# start and end); the samples the board dropped for a full transmit buffer over the
# window (the device's counters in that status, from its last Status reply; "-" for
# a daemon that does not report them); and the mock's own count at exit, which also
# holds what it dropped before the daemon opened the port. Builds hopbench in
# release first.
set -euo pipefail
cd "$(dirname "$0")/../.."
baseline=${HOPBENCH_BASELINE:-}
if [[ ${1:-} == --baseline ]]; then
    baseline=${2:?--baseline needs a binary}
    shift 2
fi
seconds=${1:-60}
runs=${2:-1}
cargo build --release -p hopbench >&2
bin=$PWD/target/release/hopbench
work=$(mktemp -d)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT

cpu_ticks() { awk '{print $14 + $15}' "/proc/$1/stat"; }

run_one() {
    local name=$1 b=$2 dir
    dir=$(mktemp -d "$work/run.XXXX")
    "$b" mock --pty --realtime --json >"$dir/pty" 2>"$dir/mock.json" &
    local mock=$!
    pids+=("$mock")
    local i
    for ((i = 0; i < 100; i++)); do [[ -s $dir/pty ]] && break; sleep 0.05; done
    local pty
    pty=$(head -n1 "$dir/pty")
    "$b" daemon --device "$pty" --data "$dir/data" --socket "$dir/sock" >"$dir/daemon.log" 2>&1 &
    local daemon=$!
    pids+=("$daemon")
    for ((i = 0; i < 200; i++)); do
        "$b" status --socket "$dir/sock" --json >/dev/null 2>&1 && break
        sleep 0.05
    done
    sleep 5
    local t0 c0 t1 c1
    "$b" status --socket "$dir/sock" --json >"$dir/status0.json"
    t0=$(date +%s.%N)
    c0=$(cpu_ticks "$daemon")
    sleep "$seconds"
    c1=$(cpu_ticks "$daemon")
    t1=$(date +%s.%N)
    "$b" status --socket "$dir/sock" --json >"$dir/status.json"
    kill -TERM "$daemon"
    wait "$daemon" || true
    kill -TERM "$mock"
    wait "$mock" || true
    python3 - "$name" "$dir/status0.json" "$dir/status.json" "$dir/mock.json" "$t0" "$t1" "$c0" "$c1" "$(getconf CLK_TCK)" <<'PY'
import json, sys
name, status0, status, mock, t0, t1, c0, c1, hz = sys.argv[1:10]
a = json.load(open(status0))["link"]
b = json.load(open(status))["link"]
m = json.loads(open(mock).read().strip().splitlines()[-1])
cpu = (float(c1) - float(c0)) / float(hz) / (float(t1) - float(t0)) * 100
if a.get("device") and b.get("device"):
    board = str(b["device"]["telemetry_dropped"] - a["device"]["telemetry_dropped"])
else:
    board = "-"
print(f"{name:<9} idle {float(t1) - float(t0):5.1f} s: daemon CPU {cpu:5.2f} % of a core;"
      f" over the window the tap saw {b['samples'] - a['samples']} samples and missed"
      f" {b['samples_lost'] - a['samples_lost']}, the board dropped {board};"
      f" since the mock started: {m['ticks']} ticks, {m['link']['telemetry_dropped']} samples"
      f" dropped for a full transmit buffer", flush=True)
PY
}

echo "machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
for ((r = 0; r < runs; r++)); do
    run_one new "$bin"
    if [[ -n $baseline ]]; then run_one baseline "$baseline"; fi
done
