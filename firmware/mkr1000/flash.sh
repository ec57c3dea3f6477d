#!/bin/sh
# Cargo runner: converts the ELF to a raw image and writes it with bossac through the
# SAM-BA bootloader (double-tap RESET first; the LED pulses). Port: $BOSSAC_PORT.
set -eu
ELF=$1
BIN=$ELF.bin
if command -v arm-none-eabi-objcopy >/dev/null 2>&1; then
    arm-none-eabi-objcopy -O binary "$ELF" "$BIN"
elif command -v llvm-objcopy >/dev/null 2>&1; then
    llvm-objcopy -O binary "$ELF" "$BIN"
else
    rust-objcopy -O binary "$ELF" "$BIN"
fi
# The application starts after the 8 KiB bootloader (memory.x).
bossac --port="${BOSSAC_PORT:-ttyACM0}" -U --offset=0x2000 --erase --write --verify --reset "$BIN"
