#!/bin/sh
# The target tests: hopbench-firmware on an emulated Cortex-M0 (qemu-system-arm -M
# microbit). Builds the host reference and the target binary, checks that no f64 is
# reachable from the tick path, runs the emulator with a timeout, compares the
# experiment with the host's f64 test bench, prints every verdict, the tick's cost and
# the stack's depth, and exits non-zero on any failure (2: could not run at all).
#
# Usage: firmware/qemu/run.sh [--broken-gain] [--f64-on-tick]
#   --broken-gain       the speed gain with the wrong sign: the run must fail
#   --f64-on-tick       an f64 multiply on the tick path: the f64 check must fail
# QEMU_TIMEOUT (seconds, default 300) bounds the emulator.
set -eu
cd "$(dirname "$0")"
HERE=$(pwd)
FEATURES=""
for arg in "$@"; do
    case $arg in
        --broken-gain) FEATURES="$FEATURES broken-gain" ;;
        --f64-on-tick) FEATURES="$FEATURES f64-on-tick" ;;
        *) echo "usage: $0 [--broken-gain] [--f64-on-tick]" >&2; exit 2 ;;
    esac
done
FEATURES=$(echo $FEATURES)
# One target directory per feature set, so that switching does not rebuild.
OUT=target
if [ -n "$FEATURES" ]; then OUT=target/$(echo "$FEATURES" | tr ' ' '+'); fi
mkdir -p "$OUT"
ELF=$OUT/thumbv6m-none-eabi/release/hopbench-qemu

tool() {
    if command -v "$1" >/dev/null 2>&1; then command -v "$1"; return; fi
    for f in "$(rustc --print sysroot)"/lib/rustlib/*/bin/"$1"; do
        if [ -x "$f" ]; then echo "$f"; return; fi
    done
    echo "run.sh: $1 not found (rustup component add llvm-tools)" >&2
    exit 2
}
SIZE=$(tool llvm-size)
PATH=$(dirname "$(tool llvm-objdump)"):$PATH
export PATH
command -v qemu-system-arm >/dev/null 2>&1 || {
    echo "run.sh: qemu-system-arm not found (apt-get install qemu-system-arm)" >&2
    exit 2
}

fail() { echo "run.sh: $*" >&2; exit 2; }
passed=0
failed=0
verdict() { # name status detail
    if [ "$2" = PASS ]; then passed=$((passed + 1)); else failed=$((failed + 1)); fi
    echo "SCENARIO $1 $2${3:+ $3}"
}

echo "== board binary's static RAM (firmware/mkr1000)"
BOARD=../mkr1000/target/thumbv6m-none-eabi/release/hopbench-mkr1000
# Built every time (a no-op when it is up to date), so the figure is never a stale build's.
(cd ../mkr1000 && cargo build --release -q) || fail "the board binary does not build"
set -- $("$SIZE" -B "$BOARD" | tail -n 1)
BOARD_STATIC=$(($2 + $3))
echo "hopbench-mkr1000: data + bss $BOARD_STATIC B"

echo "== host reference (cargo test -p hopbench-firmware --test target_reference)"
REF=$HERE/$OUT/reference.txt
rm -f "$REF"
if (cd ../.. && HOPBENCH_TARGET_REFERENCE="$REF" cargo test -q -p hopbench-firmware \
        --test target_reference >"$HERE/$OUT/host.log" 2>&1); then
    verdict host_reference PASS
else
    tail -n 30 "$OUT/host.log"
    verdict host_reference FAIL "see $OUT/host.log"
fi
[ -f "$REF" ] || fail "no host reference written"

echo "== target build${FEATURES:+ (features: $FEATURES)}"
HOPBENCH_BOARD_STATIC_RAM=$BOARD_STATIC cargo build --release -q --target-dir "$OUT" \
    ${FEATURES:+--features "$FEATURES"} || fail "the target binary does not build"
"$SIZE" -A "$ELF" | awk '$1 == ".text" || $1 == ".bss" || $1 == ".data" { printf "%s %d B  ", $1, $2 } END { print "" }'

echo "== no f64 on the tick path"
if ./check-no-f64.sh "$ELF"; then verdict no_f64_on_tick_path PASS; else verdict no_f64_on_tick_path FAIL; fi

echo "== emulator (qemu-system-arm -M microbit, -icount shift=8)"
LOG=$OUT/qemu.log
rc=0
timeout "${QEMU_TIMEOUT:-300}" qemu-system-arm -M microbit -global nrf51-soc.sram-size=32768 -cpu cortex-m0 -nographic \
    -monitor none -serial none -semihosting-config enable=on,target=native \
    -icount shift=8,align=off,sleep=off -kernel "$ELF" >"$LOG" 2>&1 || rc=$?
grep -Ev '^(Q [TE]|TARGET|COST|STACK) ' "$LOG" || true
case $rc in
    0 | 1) ;;
    124) verdict emulator FAIL "timed out after ${QEMU_TIMEOUT:-300} s" ;;
    *) verdict emulator FAIL "exit status $rc" ;;
esac
grep -q '^TARGET ' "$LOG" || verdict emulator FAIL "the target did not finish (see $LOG)"
passed=$((passed + $(grep -c '^SCENARIO .* PASS' "$LOG" || true)))
failed=$((failed + $(grep -c '^SCENARIO .* FAIL' "$LOG" || true)))
if [ "$rc" = 1 ] && ! grep -q '^SCENARIO .* FAIL' "$LOG"; then
    verdict emulator FAIL "exit status 1 without a failed scenario"
fi

echo "== experiment against the host (f64 test bench; tolerances from scenario.rs)"
# R: the host test bench's f64 run, H: the target's code on the host, Q: the target.
if awk -v want=Q '
    FNR == NR {
        if ($1 == "TOL") { tw = $2; ts = $3; tv = $4 }
        else if ($2 == "T") { key = $1 SUBSEP $3; w[key] = $5; s[key] = $6; v[key] = $7 }
        else if ($2 == "E") { n[$1]++; et[$1, n[$1]] = $3; ev[$1, n[$1]] = $5 " " $6 }
        next
    }
    $1 == want && $2 == "T" {
        for (r = 0; r < 2; r++) {
            ref = r ? "H" : "R"; key = ref SUBSEP $3
            if (!(key in w)) continue
            dw = $5 - w[key]; if (dw < 0) dw = -dw
            ds = $6 - s[key]; if (ds < 0) ds = -ds
            dv = $7 - v[key]; if (dv < 0) dv = -dv
            if (dw > mw[ref]) mw[ref] = dw
            if (ds > ms[ref]) ms[ref] = ds
            if (dv > mv[ref]) mv[ref] = dv
            matched[ref]++
        }
    }
    $1 == want && $2 == "E" {
        q++
        if (ev["R", q] != $5 " " $6) { print "event " q ": " $5 " " $6 ", host " ev["R", q]; bad = 1; next }
        d = $3 - et["R", q]; if (d < 0) d = -d
        printf "event %s %s at tick %d, host %d (within %d)\n", $5, $6, $3, et["R", q], $4
        if (d > $4) bad = 1
        if ($3 != et["H", q]) same = 1
    }
    END {
        if (q != n["R"]) { print "events: " q " on the target, " n["R"] " on the host"; bad = 1 }
        if (matched["R"] < 50) { print "only " matched["R"] " trace points in common"; bad = 1 }
        printf "largest difference to the f64 bench over %d trace points: speed %g rad/s (tolerance %g), estimate %g rad/s (%g), voltage %g V (%g)\n", matched["R"], mw["R"], tw, ms["R"], ts, mv["R"], tv
        if (mw["R"] > tw || ms["R"] > ts || mv["R"] > tv) bad = 1
        identical = (mw["H"] == 0 && ms["H"] == 0 && mv["H"] == 0 && !same)
        printf "against the same f32 code on the host: %s\n", identical ? "identical" : sprintf("speed %g, estimate %g, voltage %g", mw["H"], ms["H"], mv["H"])
        exit bad
    }' "$REF" "$LOG"; then
    verdict experiment_vs_host PASS
else
    verdict experiment_vs_host FAIL "outside the tolerances"
fi

echo "== result"
grep -E '^(COST|STACK) ' "$LOG" || true
echo "target tests: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
