#!/bin/sh
# Estimates the tick path's cycles on the SAMD21 from the instructions the emulator
# executes (cycles.py: the Cortex-M0+'s cycles per instruction and the NVM cache's
# wait states), to check the cycles per instruction run.sh converts with. Runs the
# target binary run.sh built (build it first) without -icount, logging every executed
# block through a FIFO into cycles.py; takes a few minutes.
# Usage: firmware/qemu/cycles.sh [TICKS]   (TICKS: the experiment's, default 1375)
set -eu
cd "$(dirname "$0")"
ELF=target/thumbv6m-none-eabi/release/hopbench-qemu
[ -f "$ELF" ] || { echo "cycles.sh: build it first (./run.sh)" >&2; exit 2; }
command -v python3 >/dev/null 2>&1 || { echo "cycles.sh: python3 not found" >&2; exit 2; }
OBJDUMP=$(command -v llvm-objdump || ls "$(rustc --print sysroot)"/lib/rustlib/*/bin/llvm-objdump | head -n 1)
DIS=target/cycles.dis
"$OBJDUMP" -d --no-show-raw-insn "$ELF" >"$DIS"
ENTRY=$(awk '/^[0-9a-f]+ <hopbench_tick_path>:$/ { print $1 }' "$DIS")
# The instruction after the harness's call of the tick path.
CALL=$(awk '/\tbl\t0x[0-9a-f]+ <hopbench_tick_path>/ { sub(":", "", $1); print $1; exit }' "$DIS")
[ -n "$ENTRY" ] && [ -n "$CALL" ] || { echo "cycles.sh: no call of hopbench_tick_path found" >&2; exit 2; }
RETURN=$(printf '%x' $((0x$CALL + 4)))
FIFO=target/cycles.fifo
rm -f "$FIFO"
mkfifo "$FIFO"
qemu-system-arm -M microbit -global nrf51-soc.sram-size=32768 -cpu cortex-m0 -nographic -monitor none -serial none \
    -semihosting-config enable=on,target=native -d in_asm,exec,nochain -D "$FIFO" \
    -kernel "$ELF" >target/cycles.qemu.log 2>&1 &
QEMU=$!
python3 cycles.py "$ENTRY" "$RETURN" "${1:-1375}" <"$FIFO"
# cycles.py stops reading after the experiment's ticks: the emulator's later
# scenarios (the arithmetic's million operand pairs among them) are not logged.
kill "$QEMU" 2>/dev/null || true
wait "$QEMU" 2>/dev/null || true
rm -f "$FIFO"
