#!/usr/bin/env python3
"""Cycles of the tick path on the SAMD21 (Cortex-M0+ at 48 MHz, one flash wait state),
estimated from the instructions the emulator executed.

Reads QEMU's `-d in_asm,exec,nochain` log on stdin (the translated blocks, then every
block executed) and, for every call of the tick path (from the block at ENTRY to the
block at RETURN), adds up:

- the Cortex-M0+'s cycles per instruction (Cortex-M0+ Technical Reference Manual,
  instruction summary): 1 for data processing and MULS (the SAMD21 has the single-cycle
  multiplier), 2 for every load and store, 1 + N for PUSH, POP, LDM and STM of N
  registers, 3 + N for a POP that loads the PC, 2 for a taken branch and 1 for one not
  taken, 3 for BL, 2 for BX and BLX; the emulator's next block says whether a
  conditional branch was taken;
- one wait state for every flash read that misses the NVM controller's cache, which
  the board leaves as reset configures it (enabled, NO_MISS_PENALTY read mode): a
  direct-mapped cache of 8 lines of 64 bits, simulated here for every 32-bit
  instruction fetch and every literal-pool load (PC-relative: its address is known).
  A hit costs no wait state.

Loads through a register whose address the log does not show (the stack, the
firmware's state, but also the CRC table in flash) are counted two ways: `low` takes
them all as SRAM (no wait state), `high` as flash reads that miss the cache (one each).
Not modelled: the single AHB bus shared by fetches and data (a load can delay the next
fetch), which the cache and the M0+'s fetch of two instructions per word mostly hide.

Prints `CYCLES` lines: per tick path call over the first N calls (N = argv[3], the
experiment's ticks), the worst tick by instructions and by cycles, the median, and the
cycles per instruction of the whole and of the worst.

Usage: qemu-system-arm ... -d in_asm,exec,nochain -D FIFO & cycles.py ENTRY RETURN N < FIFO
"""
import re
import sys

ENTRY = int(sys.argv[1], 16)
RETURN = int(sys.argv[2], 16)
CALLS = int(sys.argv[3]) if len(sys.argv) > 3 else 10**9

INSN = re.compile(r"^0x([0-9a-f]+):\s+([0-9a-f]{4})(?: ([0-9a-f]{4}))?\s+(\S+)\s*(.*)$")
COND = {"eq", "ne", "cs", "hs", "cc", "lo", "mi", "pl", "vs", "vc", "hi", "ls", "ge", "lt", "gt", "le"}
ALWAYS_TAKEN = {"b", "bl", "bx", "blx"}
FLASH_END = 0x2000_0000


def regs(operands):
    body = operands[operands.find("{") + 1 : operands.find("}")]
    n = 0
    for part in body.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-")
            n += int(b.strip()[1:]) - int(a.strip()[1:]) + 1
        elif part:
            n += 1
    return n


class Block:
    """One translated block: its instructions' base cycles and what it reads."""

    __slots__ = ("symbol", "insns", "n", "base", "taken_extra", "kind", "fallthrough", "fetches", "literals", "unknown")

    def __init__(self, insns, symbol):
        self.symbol = symbol
        self.insns = insns
        self.n = len(insns)
        self.base = 0
        self.taken_extra = 0  # extra cycles when the last branch is taken
        self.kind = None  # "cond", "always" or None (falls through)
        self.fetches = []  # 32-bit words fetched, in order
        self.literals = []  # literal-pool word addresses loaded
        self.unknown = 0  # loads through a register (address not known)
        last_word = None
        for addr, size, mnem, ops in insns:
            for w in sorted({addr >> 2, (addr + size - 1) >> 2}):
                if w != last_word:
                    self.fetches.append(w)
                    last_word = w
            m = mnem
            if m in ("push",):
                c = 1 + regs(ops)
            elif m == "pop":
                n = regs(ops)
                c = (3 + n) if "pc" in ops else (1 + n)
            elif m.startswith("ldm") or m.startswith("stm"):
                n = regs(ops)
                c = 1 + n
                if m.startswith("ldm"):
                    self.unknown += n
            elif m.startswith("ldr") or m.startswith("str"):
                c = 2
                if m.startswith("ldr"):
                    lit = re.match(r"\S+, \[pc(?:, #(-?0x[0-9a-f]+|-?\d+))?\]", ops)
                    if lit:
                        off = int(lit.group(1), 0) if lit.group(1) else 0
                        self.literals.append((((addr + 4) & ~3) + off) >> 2)
                    elif "[sp" not in ops:
                        self.unknown += 1
            elif m == "bl":
                c = 3
            elif m in ("bx", "blx"):
                c = 2
            elif m == "b":
                c = 2
            elif m.startswith("b") and m[1:] in COND:
                c = 1
                self.taken_extra = 1
            elif m in ("mrs", "msr", "dmb", "dsb", "isb"):
                c = 3
            elif (m in ("mov", "add") and ops.startswith("pc")):
                c = 2
            else:
                c = 1
            self.base += c
        addr, size, mnem, ops = insns[-1]
        self.fallthrough = addr + size
        if mnem in ALWAYS_TAKEN or mnem == "pop" and "pc" in ops or (mnem in ("mov", "add") and ops.startswith("pc")):
            self.kind = "always"
        elif mnem.startswith("b") and mnem[1:] in COND:
            self.kind = "cond"


def demangled(symbol):
    """A Rust v0/legacy symbol's last path segments, roughly (enough to name it)."""
    if symbol.startswith("_ZN"):
        parts, rest = [], symbol[3:]
        while rest and rest[0].isdigit():
            k = 0
            while rest[k].isdigit():
                k += 1
            n = int(rest[:k])
            parts.append(rest[k : k + n])
            rest = rest[k + n :]
        parts = [p for p in parts if not (p.startswith("h") and len(p) == 17)]
        return "::".join(parts[-2:]) if parts else symbol
    if symbol.startswith("_R"):
        names = re.findall(r"\d+([A-Za-z_][A-Za-z0-9_]*)", symbol)
        return "::".join(names[-2:]) if names else symbol
    return symbol


def main():
    blocks = {}
    execs = {}
    cache = [None] * 8  # tag (64-bit line number) per line
    calls = []
    inside = False
    pending = None  # the previous block, to settle whether its branch was taken
    cur = None  # [instructions, cycles (low), loads of unknown address, cache misses]
    reading = None
    symbol = ""
    for line in sys.stdin:
        if reading is not None:
            m = INSN.match(line)
            if m:
                addr = int(m.group(1), 16)
                size = 4 if m.group(3) else 2
                reading.append((addr, size, m.group(4), m.group(5)))
                continue
            if reading:
                blocks[reading[0][0]] = Block(reading, symbol)
            reading = None
        if line.startswith("IN:"):
            reading = []
            symbol = line[3:].strip()
            continue
        if not line.startswith("Trace "):
            continue
        pc = int(line[line.index("[") + 1 :].split("/")[1], 16)
        if pending is not None:
            b = pending
            if b.kind == "cond" and pc != b.fallthrough:
                cur[1] += b.taken_extra
            pending = None
        if not inside:
            if pc != ENTRY or len(calls) >= CALLS:
                continue
            inside = True
            cur = [0, 0, 0, 0]
        elif pc == RETURN:
            inside = False
            calls.append(tuple(cur))
            if len(calls) >= CALLS:
                # The experiment is over; the scenarios after it are not measured.
                break
            continue
        b = blocks.get(pc)
        if b is None:
            sys.exit(f"cycles.py: no translation seen for a block at {pc:#x}")
        misses = 0
        for w in b.fetches:
            line_no = w >> 1
            i = line_no & 7
            if cache[i] != line_no:
                cache[i] = line_no
                misses += 1
        for w in b.literals:
            if (w << 2) < FLASH_END:
                line_no = w >> 1
                i = line_no & 7
                if cache[i] != line_no:
                    cache[i] = line_no
                    misses += 1
        execs[pc] = execs.get(pc, 0) + 1
        cur[0] += b.n
        cur[1] += b.base + misses
        cur[2] += b.unknown
        cur[3] += misses
        pending = b
    if not calls:
        sys.exit("cycles.py: the tick path never ran")
    n = len(calls)
    total_i = sum(c[0] for c in calls)
    total_lo = sum(c[1] for c in calls)
    total_hi = sum(c[1] + c[2] for c in calls)
    by_insn = max(range(n), key=lambda k: calls[k][0])
    by_hi = max(range(n), key=lambda k: calls[k][1] + calls[k][2])
    med = sorted(c[0] for c in calls)[n // 2]
    med_hi = sorted(c[1] + c[2] for c in calls)[n // 2]

    def cpi(i, c):
        return c / i if i else 0.0

    total_miss = sum(c[3] for c in calls)
    print(f"CYCLES calls {n} instructions {total_i} cycles low {total_lo} high {total_hi}: "
          f"CPI low {cpi(total_i, total_lo):.3f} high {cpi(total_i, total_hi):.3f}; "
          f"of it, per instruction: {cpi(total_i, total_lo - total_miss):.3f} without wait states, "
          f"{cpi(total_i, total_miss):.3f} for cache misses (fetch and literal), "
          f"{cpi(total_i, total_hi - total_lo):.3f} if every other load missed")
    w = calls[by_insn]
    print(f"CYCLES worst by instructions: call {by_insn}, {w[0]} instructions, cycles low {w[1]} "
          f"high {w[1] + w[2]} (CPI {cpi(w[0], w[1]):.3f} .. {cpi(w[0], w[1] + w[2]):.3f})")
    w = calls[by_hi]
    print(f"CYCLES worst by cycles: call {by_hi}, {w[0]} instructions, cycles low {w[1]} "
          f"high {w[1] + w[2]} (CPI {cpi(w[0], w[1]):.3f} .. {cpi(w[0], w[1] + w[2]):.3f})")
    mix = {}
    for pc, k in execs.items():
        for _, _, mnem, ops in blocks[pc].insns:
            if mnem.startswith("b") and mnem[1:] in COND:
                mnem = "b<cond>"
            elif mnem in ("push", "pop", "ldm", "stm") or mnem.startswith("ldm") or mnem.startswith("stm"):
                mnem = mnem[:3] + ("{pc}" if "pc" in ops else "")
            mix[mnem] = mix.get(mnem, 0) + k
    shown = sorted(mix.items(), key=lambda kv: -kv[1])[:16]
    print("CYCLES mix: " + ", ".join(f"{m} {100 * k / total_i:.1f} %" for m, k in shown))
    funcs = {}
    for pc, k in execs.items():
        b = blocks[pc]
        name = demangled(b.symbol)
        funcs[name] = funcs.get(name, 0) + k * b.n
    shown = sorted(funcs.items(), key=lambda kv: -kv[1])[:14]
    print("CYCLES instructions by function: " + ", ".join(f"{m} {100 * k / total_i:.1f} %" for m, k in shown))
    top = max(cpi(c[0], c[1] + c[2]) for c in calls)
    print(f"CYCLES median {med} instructions, {med_hi} cycles high; highest CPI of any call (high) {top:.3f}")


if __name__ == "__main__":
    main()
