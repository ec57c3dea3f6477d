#!/bin/sh
# Fails when double-precision arithmetic is reachable from the tick path of a linked
# thumbv6m binary: follows every direct call and tail branch (bl, b, b<cond>) from
# ROOT through the disassembly and looks for the soft-double routines of
# compiler-builtins (__aeabi_d*, __adddf3, __extendsfdf2, ...), which is where any f64
# operation, libm's f64 functions included, ends up on a core without an FPU.
# Usage: check-no-f64.sh ELF [ROOT]   (ROOT defaults to hopbench_tick_path)
set -eu
ELF=$1
ROOT=${2:-hopbench_tick_path}
OBJDUMP=""
for tool in llvm-objdump arm-none-eabi-objdump; do
    if command -v "$tool" >/dev/null 2>&1; then OBJDUMP=$tool; break; fi
done
if [ -z "$OBJDUMP" ]; then
    for f in "$(rustc --print sysroot)"/lib/rustlib/*/bin/llvm-objdump; do
        if [ -x "$f" ]; then OBJDUMP=$f; fi
    done
fi
if [ -z "$OBJDUMP" ]; then
    echo "check-no-f64: no llvm-objdump (rustup component add llvm-tools) or arm-none-eabi-objdump" >&2
    exit 2
fi
"$OBJDUMP" -d --no-show-raw-insn "$ELF" | awk -v root="$ROOT" '
    # Function headers: "0000abcd <name>:"; the ARM mapping symbols ($t, $d) that
    # mark code and literal pools inside functions are not functions.
    /^[0-9a-f]+ <.*>:$/ {
        name = $2; sub(/^</, "", name); sub(/>:$/, "", name)
        if (name ~ /^\$/) next
        fn = name; seen[fn] = 1
        addr = $1; sub(/^0+/, "", addr); start[addr] = fn
        next
    }
    # Direct calls and branches: "bl 0x933c <...>", resolved by address at the end
    # (to the start of another function: a call or a tail call).
    /\t(bl|b|b[a-z][a-z])\t0x[0-9a-f]+( |$)/ {
        t = $0; sub(/.*\t0x/, "", t); sub(/ .*/, "", t); sub(/^0+/, "", t)
        edges[fn] = edges[fn] " " t
        next
    }
    /\tblx\tr[0-9]+/ { indirect[fn]++ }
    END {
        if (!(root in seen)) { print "check-no-f64: no function " root " in the binary" > "/dev/stderr"; exit 2 }
        reach[root] = 1; queue[0] = root; n = 1
        for (i = 0; i < n; i++) {
            f = queue[i]
            m = split(edges[f], to, " ")
            for (j = 1; j <= m; j++) {
                if (!(to[j] in start)) continue
                g = start[to[j]]
                if (g != f && !(g in reach)) { reach[g] = 1; queue[n++] = g }
            }
        }
        double = "__aeabi_(d[a-z0-9]+|f2d|i2d|ui2d|l2d|ul2d)$|__(add|sub|mul|div|neg)df3|__extendsfdf2|__truncdfsf2|__fix(uns)?df[sdt]i|__float(un)?[sdt]idf|__(eq|ne|lt|le|gt|ge|unord|cmp)df2"
        bad = 0; soft = ""; blx = 0; via = ""
        for (f in reach) {
            if (f ~ double) { print "check-no-f64: f64 on the tick path: " f > "/dev/stderr"; bad = 1 }
            if (f ~ /^__aeabi_[a-z0-9]+$|^__(add|sub|mul|div)sf3|^__(lt|le|gt|ge|eq|ne|unord)sf2|^__float|^__fix/) soft = soft " " f
            if (indirect[f]) { blx += indirect[f]; via = via " " f }
        }
        printf "check-no-f64: %d functions reachable from %s; soft arithmetic:%s\n", n, root, soft
        if (blx > 0) printf "check-no-f64: note: %d indirect calls (blx) not followed, in:%s\n", blx, via
        if (bad) exit 1
        print "check-no-f64: no f64 on the tick path"
    }'
