#!/usr/bin/env bash
# Resident memory over a 10 000-experiment campaign on the mock, run by
# `hopbench campaign run` and by the daemon, of `hopbench replay` of its folder, and
# the daemon's memory per queued job.
#
# Usage: bench/scripts/memory.sh [--baseline BIN] [EXPERIMENTS] [QUEUED_JOBS]
#   --baseline BIN  a `hopbench` binary to compare with (or HOPBENCH_BASELINE=BIN)
#   MEMORY_PARTS    (environment) which parts to run, of "campaign replay daemon queued"
#   EXPERIMENTS     repetitions of the one-point campaign (default 10000)
#   QUEUED_JOBS     brake jobs queued (paused) on a fresh daemon for the per-job
#                   figure (default 2000): a daemon that ran the campaign first reuses
#                   the memory its closing report freed
# The campaign is one grid point (slope 0, 5 m) repeated EXPERIMENTS times with a
# 20 ms hold: short brakes, so the run is about the per-experiment bookkeeping. RSS is
# sampled from /proc/PID/status every 0.2 s; each line gives RSS after each tenth of
# the experiments and the peak: for a command, its maximum resident set from wait4
# (exact, the closing report included, however short its peak); for the daemon, its
# VmHWM read once the job is done. The replay part replays the new binary's campaign
# folder (flown first if the campaign part did not run) with each binary, as a table
# and as --json (a binary that cannot read the folder's lz4 chunks, as fd3d0b6, reads
# no experiment: its figure is not comparable). Builds hopbench in release first.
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

# peak_of OUT PIDFILE CMD...: runs CMD, writes its pid to PIDFILE at once and, when it
# has ended, its maximum resident set (kB, from wait4) to OUT; exits with its status.
peak_of() {
    python3 -c '
import os, subprocess, sys
p = subprocess.Popen(sys.argv[3:])
open(sys.argv[2], "w").write(str(p.pid))
_, status, usage = os.wait4(p.pid, 0)
open(sys.argv[1], "w").write(str(usage.ru_maxrss))
sys.exit(os.waitstatus_to_exitcode(status))' "$@"
}

# summarize NAME RSS_FILE [PEAK_KB]: the RSS after each tenth and the peak (PEAK_KB,
# else the largest VmHWM sampled).
summarize() {
    python3 - "$1" "$2" "$experiments" "$(cut -d' ' -f1-3 /proc/loadavg)" "${3:-}" <<'PY'
import sys
name, path, total, load, exact = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5]
rows = [tuple(int(x) for x in l.split()) for l in open(path) if len(l.split()) == 3]
rows = [r for r in rows if r[1] > 0]
marks = []
for k in range(1, 11):
    at = [r for r in rows if r[0] >= total * k // 10]
    marks.append(f"{at[0][1] / 1024:.0f}" if at else "-")
peak = (int(exact) if exact else max(r[2] for r in rows)) / 1024
print(f"{name:<24} RSS MiB after each tenth of the experiments: {' '.join(marks)}; peak {peak:.0f} MiB"
      f" (load average at the end {load})", flush=True)
PY
}

campaign() {
    local name=$1 b=$2 out="$work/$1-run"
    rm -f "$work/$name.pid"
    peak_of "$work/$name.peak" "$work/$name.pid" \
        "$b" campaign run "$work/many.toml" --device mock --out "$out" --json >"$work/$name.json" &
    local runner=$! i
    for ((i = 0; i < 100; i++)); do [[ -s $work/$name.pid ]] && break; sleep 0.05; done
    sample "$(cat "$work/$name.pid")" "$work/$name.rss" "$out"
    wait "$runner"
    summarize "campaign $name" "$work/$name.rss" "$(cat "$work/$name.peak")"
    # The new binary's folder is what the replay part replays.
    if [[ $name != new ]]; then rm -rf "$out"; fi
}

replay() { # replay NAME BIN: peak RSS of `replay` of the new binary's campaign folder
    local name=$1 b=$2 dir="$work/new-run"
    if [[ ! -d $dir ]]; then
        "$bin" campaign run "$work/many.toml" --device mock --out "$dir" >/dev/null
    fi
    local n text json
    n=$(find "$dir" -name '*.mcap' | wc -l)
    peak_of "$work/$name-replay.peak" "$work/$name-replay.pid" "$b" replay "$dir" >/dev/null 2>&1 || true
    text=$(cat "$work/$name-replay.peak")
    peak_of "$work/$name-replay.peak" "$work/$name-replay.pid" "$b" replay "$dir" --json >/dev/null 2>&1 || true
    json=$(cat "$work/$name-replay.peak")
    python3 -c "import sys; t, j = (int(x) / 1024 for x in sys.argv[1:3]); print(f'replay $name of $n recordings: peak RSS {t:.0f} MiB (table), {j:.0f} MiB (--json) (load average at the end {sys.argv[3]})')" \
        "$text" "$json" "$(cut -d' ' -f1-3 /proc/loadavg)"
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

# start_daemon BIN DIR: a daemon on the mock with its data and socket in DIR, once its
# socket answers; its pid in daemon_pid (and in pids, for the exit trap).
start_daemon() {
    local b=$1 dir=$2 i
    mkdir -p "$dir"
    "$b" daemon --device mock --data "$dir/data" --socket "$dir/sock" >"$dir/log" 2>&1 &
    daemon_pid=$!
    pids+=("$daemon_pid")
    for ((i = 0; i < 200; i++)); do [[ -S $dir/sock ]] && break; sleep 0.05; done
    sleep 1
}

daemon() {
    local name=$1 b=$2 dir="$work/$1-daemon"
    start_daemon "$b" "$dir"
    local pid=$daemon_pid
    "$b" submit "$work/many.toml" --socket "$dir/sock" >/dev/null
    (sample "$pid" "$dir/rss" "$dir/data") &
    local sampler=$!
    while ! api "$dir/sock" '{"op":"jobs"}' | python3 -c 'import json,sys; j=json.load(sys.stdin)["jobs"]; sys.exit(0 if j and j[-1]["state"] in ("done","failed") else 1)'; do
        sleep 1
    done
    kill "$sampler" 2>/dev/null || true
    # The job is done (its closing report included): VmHWM now is its peak.
    summarize "daemon $name" "$dir/rss" "$(awk '/^VmHWM/ {print $2}' "/proc/$pid/status")"
    kill -TERM "$pid"
    wait "$pid" || true
    rm -rf "$dir"
}

queued() { # queued NAME BIN: RSS per job queued on a fresh daemon, its queue paused
    local name=$1 b=$2 dir="$work/$1-queued"
    start_daemon "$b" "$dir"
    local pid=$daemon_pid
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
for part in ${MEMORY_PARTS:-campaign replay daemon queued}; do
    "$part" new "$bin"
    if [[ -n $baseline ]]; then "$part" baseline "$baseline"; fi
done
