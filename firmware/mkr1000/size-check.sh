#!/bin/sh
# Builds the board binary in release and checks its flash and RAM use.
# Flash = text + data, RAM = data + bss (Berkeley format of llvm-size).
# Needs one of: llvm-size (Debian `llvm`, or `rustup component add llvm-tools`),
# or arm-none-eabi-size (Debian `binutils-arm-none-eabi`).
set -eu
cd "$(dirname "$0")"
FLASH_MAX=$((128 * 1024))
RAM_MAX=$((24 * 1024))
cargo build --release
ELF=target/thumbv6m-none-eabi/release/hopbench-mkr1000
SIZE=""
for tool in llvm-size arm-none-eabi-size; do
    if command -v "$tool" >/dev/null 2>&1; then SIZE=$tool; break; fi
done
if [ -z "$SIZE" ]; then
    sysroot=$(rustc --print sysroot)
    for f in "$sysroot"/lib/rustlib/*/bin/llvm-size; do
        if [ -x "$f" ]; then SIZE=$f; fi
    done
fi
if [ -z "$SIZE" ]; then
    echo "size-check: no llvm-size or arm-none-eabi-size found" >&2
    echo "  install one: rustup component add llvm-tools  (or apt-get install binutils-arm-none-eabi)" >&2
    exit 2
fi
# Berkeley output: text data bss dec hex filename
set -- $("$SIZE" -B "$ELF" | tail -n 1)
text=$1; data=$2; bss=$3
flash=$((text + data)); ram=$((data + bss))
echo "hopbench-mkr1000: flash $flash B ($((flash * 100 / FLASH_MAX)) % of $FLASH_MAX), RAM $ram B ($((ram * 100 / RAM_MAX)) % of $RAM_MAX) [text $text, data $data, bss $bss; $SIZE]"
status=0
if [ "$flash" -gt "$FLASH_MAX" ]; then echo "size-check: flash $flash B exceeds $FLASH_MAX B" >&2; status=1; fi
if [ "$ram" -gt "$RAM_MAX" ]; then echo "size-check: RAM $ram B exceeds $RAM_MAX B" >&2; status=1; fi
exit $status
