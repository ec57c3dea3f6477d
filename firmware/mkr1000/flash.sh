#!/bin/sh
# Cargo runner: converts the ELF to a raw image and writes it with bossac through the
# SAM-BA bootloader. Port: $BOSSAC_PORT (default ttyACM0).
# A running hopbench firmware is first sent to its bootloader by the 1200-baud touch
# (open the port at 1200 baud, close it: the board turns the bridge off and resets
# into SAM-BA); HOPBENCH_TOUCH=0 skips it (after a manual double-tap of RESET).
set -eu
ELF=$1
BIN=$ELF.bin
PORT=${BOSSAC_PORT:-ttyACM0}
if command -v arm-none-eabi-objcopy >/dev/null 2>&1; then
    arm-none-eabi-objcopy -O binary "$ELF" "$BIN"
elif command -v llvm-objcopy >/dev/null 2>&1; then
    llvm-objcopy -O binary "$ELF" "$BIN"
else
    rust-objcopy -O binary "$ELF" "$BIN"
fi
if [ "${HOPBENCH_TOUCH:-1}" != 0 ]; then
    if [ ! -e "/dev/$PORT" ]; then
        echo "flash.sh: /dev/$PORT not found (set BOSSAC_PORT, or double-tap RESET and set HOPBENCH_TOUCH=0)" >&2
        exit 1
    fi
    echo "flash.sh: 1200-baud touch on /dev/$PORT"
    stty -F "/dev/$PORT" 1200 hupcl
    # The board resets (bootloader's USB comes up within about a second).
    sleep 2
    tries=0
    while [ ! -e "/dev/$PORT" ]; do
        tries=$((tries + 1))
        if [ "$tries" -gt 20 ]; then
            echo "flash.sh: /dev/$PORT did not come back after the touch; double-tap RESET and retry with HOPBENCH_TOUCH=0" >&2
            exit 1
        fi
        sleep 0.5
    done
fi
# The application starts after the 8 KiB bootloader (memory.x).
bossac --port="$PORT" -U --offset=0x2000 --erase --write --verify --reset "$BIN"
