//! f32 arithmetic for the tick on a core without an FPU, exactly IEEE 754 (round to
//! nearest, ties to even): multiply, add, subtract, halve and convert from i32 with
//! the common case (normal operands or a zero, a normal result) in 32-bit integer
//! arithmetic, and every other case (subnormals, infinities, NaN, overflow and
//! underflow of the result, two zeros) through the compiler's own operation, so the
//! result is the operator's bit for bit; and comparisons ([`lt`], [`le`], [`is_nan`],
//! and of a magnitude with a bound: [`abs_above`], [`abs_below`], [`abs_at_least`])
//! as integer compares of the bits, exact for every input.
//!
//! compiler-builtins' multiply is generic over the float width and forms its 48-bit
//! product through a 64-bit multiply (`__aeabi_lmul`, four 32-bit multiplies and the
//! carries). Here the 24-bit significands are split into 12-bit halves, whose four
//! products the M0's 32-bit `MULS` gives exactly, and the special cases are one range
//! check of the exponents. Measured alone on the emulated M0 the Rust versions were a
//! multiply of 101 instructions against compiler-builtins' 128 and an add of 113
//! against 121; halving, the i32 conversion and the comparisons save more, being a
//! few integer instructions where compiler-builtins makes a call.
//!
//! On bare-metal ARM without an FPU (the board's ARMv6-M) the multiply and the add
//! are Thumb routines, `hopbench_fmul` and `hopbench_fadd` (`global_asm!` below; a
//! subtraction adds the negated operand): the same algorithms as [`mul_soft`] and
//! [`add_soft`] with the operands, the partial products or aligned significands and
//! the rounding bits in the eight low registers, where the compiled Rust spills
//! several of them to the stack; exact IEEE round-to-nearest-even, a zero times a
//! finite number or a zero added to a normal number answered in place, and every
//! other special case (a subnormal, infinite or NaN operand, two zeros, a result
//! outside the normal range) through compiler-builtins' `__aeabi_fmul` and
//! `__aeabi_fadd`, the operators. Measured alone on the emulated M0 (the target
//! tests' `COMPONENT` lines) a multiply is 69 instructions against the Rust
//! version's 101 (32 % fewer), an add 70 against 113 (38 % fewer). The target tests
//! compare them with compiler-builtins' multiply, add and subtract on 1 200 000
//! random pairs of every class and every pair of 160 edge values
//! (`thumb_arithmetic_exact`, which also requires subnormal and zero results,
//! overflows, ties of products and of sums, exact cancellations and sums losing
//! more than 8 leading bits to have been reached); the host tests keep testing the
//! Rust integer versions against the hardware.
//!
//! [`mul`], [`add`], [`sub`], [`half`] and [`from_i32`] use these on a core without an
//! FPU and the operators elsewhere (the host, where the hardware is faster); the tick
//! path calls them where it has an f32 product or sum. The tests compare the integer
//! versions ([`mul_soft`], [`add_soft`], [`sub_soft`], [`half_soft`],
//! [`from_i32_soft`]) and the comparisons with the host's hardware on millions of
//! operands; the target tests compare them with compiler-builtins on the emulated core.

const SIGN: u32 = 0x8000_0000;
const ABS: u32 = 0x7fff_ffff;
const FRAC: u32 = 0x007f_ffff;
const HIDDEN: u32 = 0x0080_0000;
/// What the integer paths return for "use the operator": a NaN, which they never give.
const OPERATOR: u32 = u32::MAX;

/// Whether this target has no floating-point unit (the operations are soft-float).
const SOFT: bool = cfg!(all(
    target_arch = "arm",
    not(any(target_feature = "vfp2", target_feature = "fp-armv8"))
));

/// Whether the multiply is the Thumb routine `hopbench_fmul` (bare-metal ARM without
/// an FPU: the ARMv6-M of the board, and every Thumb core, which runs its 16-bit
/// instructions).
const THUMB_MUL: bool = cfg!(thumb_routines);

/// `a * b`, exactly; see the module docs.
#[inline(always)]
pub fn mul(a: f32, b: f32) -> f32 {
    if THUMB_MUL {
        mul_thumb(a, b)
    } else if SOFT {
        mul_soft(a, b)
    } else {
        a * b
    }
}

/// [`mul`] through the Thumb routine where it is built, else [`mul_soft`].
#[inline(always)]
fn mul_thumb(a: f32, b: f32) -> f32 {
    #[cfg(thumb_routines)]
    {
        // SAFETY: `hopbench_fmul` follows the AAPCS (soft-float: the operands in r0
        // and r1, the product in r0; r4 to r7 saved) and touches no memory but its
        // own stack frame.
        unsafe { hopbench_fmul(a, b) }
    }
    #[cfg(not(thumb_routines))]
    {
        mul_soft(a, b)
    }
}

#[cfg(thumb_routines)]
extern "C" {
    /// `a * b` in ARMv6-M Thumb code (below): `mul_bits`'s algorithm with the
    /// operands kept in registers; the cases `mul_bits` leaves to the operator
    /// (a subnormal, infinite or NaN operand other than a zero times a finite
    /// number, a result outside the normal range before rounding) call
    /// compiler-builtins' `__aeabi_fmul`, the operator itself.
    fn hopbench_fmul(a: f32, b: f32) -> f32;
    /// `a + b` in ARMv6-M Thumb code (below): `add_bits`'s algorithm with seven
    /// guard bits; the cases `add_bits` leaves to the operator (a subnormal,
    /// infinite or NaN operand other than a zero added to a normal number, two zeros,
    /// a result outside the normal range) call compiler-builtins' `__aeabi_fadd`.
    fn hopbench_fadd(a: f32, b: f32) -> f32;
}

// The sum of `hopbench_fadd`. The operands are pushed with the saved registers (the
// operator's call pops them back). r0 is the operand of the larger magnitude and r1
// the other, r2 the larger's biased exponent, r4 their difference d, r6 and r7 the
// significands with the hidden bit at bit 30 (seven guard bits below the 24), the
// smaller's shifted right by d with its lost bits kept as a sticky bit 0.
#[cfg(thumb_routines)]
core::arch::global_asm!(
    ".pushsection .text.hopbench_fadd,\"ax\",%progbits",
    ".global hopbench_fadd",
    ".type hopbench_fadd,%function",
    ".p2align 1",
    ".thumb",
    ".thumb_func",
    ".syntax unified",
    "hopbench_fadd:",
    "    push {{r0, r1, r4, r5, r6, r7, lr}}",
    // The larger magnitude first (r0): its sign is the result's.
    "    lsls r2, r0, #1",
    "    lsls r3, r1, #1",
    "    cmp r2, r3",
    "    bhs 1f",
    "    movs r4, r0",
    "    movs r0, r1",
    "    movs r1, r4",
    "    movs r4, r2",
    "    movs r2, r3",
    "    movs r3, r4",
    "1:",
    "    lsrs r2, r2, #24",
    "    beq 8f",
    "    cmp r2, #255",
    "    beq 8f",
    "    lsrs r4, r3, #24",
    "    beq 6f",
    // d > 25: the smaller is under a quarter of the larger's ulp, the sum rounds to
    // the larger.
    "    subs r4, r2, r4",
    "    cmp r4, #25",
    "    bhi 5f",
    "    movs r5, #1",
    "    lsls r5, r5, #31",
    "    lsls r6, r0, #8",
    "    orrs r6, r5",
    "    lsrs r6, r6, #1",
    "    lsls r7, r1, #8",
    "    orrs r7, r5",
    "    lsrs r7, r7, #1",
    // The bits the shift by d loses (a shift by 32 gives 0), as a sticky bit 0.
    "    movs r3, #32",
    "    subs r3, r3, r4",
    "    movs r5, r7",
    "    lsls r5, r3",
    "    lsrs r7, r4",
    "    cmp r5, #1",
    "    sbcs r5, r5",
    "    adds r5, #1",
    "    orrs r7, r5",
    "    movs r5, r0",
    "    eors r5, r1",
    "    bmi 3f",
    // Same signs: the sum is below 2^32; from 2^31 one bit down (sticky kept).
    "    adds r6, r6, r7",
    "    bpl 2f",
    "    movs r5, #1",
    "    ands r5, r6",
    "    lsrs r6, r6, #1",
    "    orrs r6, r5",
    "    adds r2, #1",
    "    cmp r2, #255",
    "    beq 8f",
    // Round and pack: the significand is bits 30..7, the half bit 6, sticky below.
    "2:",
    "    lsls r5, r6, #25",
    "    lsrs r6, r6, #7",
    "    subs r2, #1",
    "    lsls r2, r2, #23",
    "    adds r2, r2, r6",
    "    lsls r5, r5, #1",
    "    bcc 4f",
    "    bne 9f",
    "    lsrs r3, r2, #1",
    "    bcc 4f",
    "9:",
    "    adds r2, #1",
    "4:",
    "    lsrs r3, r0, #31",
    "    lsls r3, r3, #31",
    "    orrs r2, r3",
    "    movs r0, r2",
    "    add sp, #8",
    "    pop {{r4, r5, r6, r7, pc}}",
    // Opposite signs: the difference, normalized up to bit 30 (a result below the
    // smallest normal goes to the operator); an exact cancellation is +0.
    "3:",
    "    subs r6, r6, r7",
    "    beq 7f",
    "10:",
    "    lsls r5, r6, #1",
    "    bmi 11f",
    "    movs r6, r5",
    "    subs r2, #1",
    "    b 10b",
    "11:",
    "    cmp r2, #0",
    "    ble 8f",
    "    b 2b",
    // A zero or subnormal smaller operand: the larger itself if it is a zero.
    "6:",
    "    cmp r3, #0",
    "    bne 8f",
    "5:",
    "    add sp, #8",
    "    pop {{r4, r5, r6, r7, pc}}",
    "7:",
    "    movs r0, #0",
    "    add sp, #8",
    "    pop {{r4, r5, r6, r7, pc}}",
    "8:",
    "    pop {{r0, r1}}",
    "    bl __aeabi_fadd",
    "    pop {{r4, r5, r6, r7, pc}}",
    ".size hopbench_fadd, . - hopbench_fadd",
    ".popsection",
);

// The multiply of `hopbench_fmul`. Registers: r0, r1 the operands (kept until the
// result is known to be normal, for the operator's call), r2 the exponents' sum, r4
// and r5 the significands and their 12-bit low halves, r6 and r7 the high halves;
// the four products of halves (each under 2^24) give the 48-bit product as r6 (its
// top 24 bits, P >> 24) and r4 (the low 24 bits, shifted up by 8: the rounding bits
// start at bit 31).
#[cfg(thumb_routines)]
core::arch::global_asm!(
    ".pushsection .text.hopbench_fmul,\"ax\",%progbits",
    ".global hopbench_fmul",
    ".type hopbench_fmul,%function",
    ".p2align 1",
    ".thumb",
    ".thumb_func",
    ".syntax unified",
    "hopbench_fmul:",
    // The biased exponents; 0 (zero or subnormal) and 255 (infinity or NaN) leave.
    "    lsls r2, r0, #1",
    "    lsrs r2, r2, #24",
    "    beq 6f",
    "    cmp r2, #255",
    "    beq 6f",
    "    lsls r3, r1, #1",
    "    lsrs r3, r3, #24",
    "    beq 6f",
    "    cmp r3, #255",
    "    beq 6f",
    "    push {{r4, r5, r6, r7, lr}}",
    "    adds r2, r2, r3",
    // The 24-bit significands, the hidden bit set: (x << 8 | 2^31) >> 8.
    "    movs r6, #1",
    "    lsls r6, r6, #31",
    "    lsls r4, r0, #8",
    "    orrs r4, r6",
    "    lsrs r4, r4, #8",
    "    lsls r5, r1, #8",
    "    orrs r5, r6",
    "    lsrs r5, r5, #8",
    // Halves: r6 = xh, r4 = xl, r7 = yh, r5 = yl (12 bits each).
    "    lsrs r6, r4, #12",
    "    lsls r4, r4, #20",
    "    lsrs r4, r4, #20",
    "    lsrs r7, r5, #12",
    "    lsls r5, r5, #20",
    "    lsrs r5, r5, #20",
    // r3 = xh yl + xl yh (the middle), r6 = xh yh, r4 = xl yl.
    "    mov r3, r6",
    "    muls r3, r5, r3",
    "    muls r6, r7, r6",
    "    muls r7, r4, r7",
    "    muls r4, r5, r4",
    "    adds r3, r3, r7",
    // P = r6 2^24 + r3 2^12 + r4: the middle's low 12 bits join the low word (its
    // carry is one unit of the high part), its high bits the high part.
    "    lsrs r5, r3, #12",
    "    lsls r3, r3, #20",
    "    lsls r4, r4, #8",
    "    adds r4, r4, r3",
    "    adcs r6, r5",
    // P in [2^46, 2^48): below 2^47, one bit up (the exponent one less).
    "    lsls r5, r6, #8",
    "    bmi 2f",
    "    adds r4, r4, r4",
    "    adcs r6, r6",
    "    subs r2, #1",
    "2:",
    // The result's exponent field less one (the leading bit adds it back): in
    // 0..=253 for a normal result, else the operator (overflow, underflow).
    "    subs r2, #127",
    "    cmp r2, #253",
    "    bhi 3f",
    "    lsls r2, r2, #23",
    "    adds r2, r2, r6",
    // Round to nearest, ties to even: C = the half bit, Z = nothing below it. A
    // carry out of the significand raises the exponent (to infinity past 254).
    "    lsls r4, r4, #1",
    "    bcc 5f",
    "    bne 4f",
    "    lsrs r5, r2, #1",
    "    bcc 5f",
    "4:",
    "    adds r2, #1",
    "5:",
    "    eors r0, r1",
    "    lsrs r0, r0, #31",
    "    lsls r0, r0, #31",
    "    orrs r0, r2",
    "    pop {{r4, r5, r6, r7, pc}}",
    "3:",
    "    bl __aeabi_fmul",
    "    pop {{r4, r5, r6, r7, pc}}",
    // A zero times a finite number (zero, subnormal or normal) is a zero of the
    // product's sign; every other special case is the operator's.
    "6:",
    "    lsls r2, r0, #1",
    "    beq 7f",
    "    lsls r3, r1, #1",
    "    bne 8f",
    "    lsrs r2, r2, #24",
    "    cmp r2, #255",
    "    beq 8f",
    "    b 9f",
    "7:",
    "    lsls r3, r1, #1",
    "    lsrs r3, r3, #24",
    "    cmp r3, #255",
    "    beq 8f",
    "9:",
    "    eors r0, r1",
    "    lsrs r0, r0, #31",
    "    lsls r0, r0, #31",
    "    bx lr",
    "8:",
    "    push {{r7, lr}}",
    "    bl __aeabi_fmul",
    "    pop {{r7, pc}}",
    ".size hopbench_fmul, . - hopbench_fmul",
    ".popsection",
);

/// `a + b`, exactly; see the module docs.
#[inline(always)]
pub fn add(a: f32, b: f32) -> f32 {
    if THUMB_MUL {
        add_thumb(a, b)
    } else if SOFT {
        add_soft(a, b)
    } else {
        a + b
    }
}

/// `a - b`, exactly; see the module docs: on the Thumb routine, `a + (-b)` (the
/// same result; a NaN's payload may differ, a NaN still).
#[inline(always)]
pub fn sub(a: f32, b: f32) -> f32 {
    if THUMB_MUL {
        add_thumb(a, f32::from_bits(b.to_bits() ^ SIGN))
    } else if SOFT {
        sub_soft(a, b)
    } else {
        a - b
    }
}

/// [`add`] through the Thumb routine where it is built, else [`add_soft`].
#[inline(always)]
fn add_thumb(a: f32, b: f32) -> f32 {
    #[cfg(thumb_routines)]
    {
        // SAFETY: `hopbench_fadd` follows the AAPCS (soft-float: the operands in r0
        // and r1, the sum in r0; r4 to r7 saved) and touches no memory but its own
        // stack frame.
        unsafe { hopbench_fadd(a, b) }
    }
    #[cfg(not(thumb_routines))]
    {
        add_soft(a, b)
    }
}

/// `x / 2`, exactly: one less in the exponent field for a normal `x` whose half is
/// normal too, `x` itself for a zero, the operator otherwise.
#[inline(always)]
pub fn half(x: f32) -> f32 {
    if !SOFT {
        return x * 0.5;
    }
    half_soft(x)
}

/// [`half`] in integer arithmetic (on any target).
#[inline(never)]
pub fn half_soft(x: f32) -> f32 {
    let b = bits(x);
    let e = exponent(b);
    if e > 1 && e < 255 {
        f32::from_bits(b - HIDDEN)
    } else if zero(b) {
        x
    } else {
        mul_operator(x, 0.5)
    }
}

/// `v as f32`, exactly as the cast rounds: for `|v| < 2^24`, which every such `v`
/// is exactly, the leading bit is found by halving steps (the M0 has no count of
/// leading zeros) instead of compiler-builtins' generic conversion; larger values go
/// to the cast.
#[inline(always)]
pub fn from_i32(v: i32) -> f32 {
    if !SOFT {
        return v as f32;
    }
    from_i32_soft(v)
}

/// [`from_i32`] in integer arithmetic (on any target).
#[inline(never)]
pub fn from_i32_soft(v: i32) -> f32 {
    let mag = v.unsigned_abs();
    if mag == 0 {
        return 0.0;
    }
    if mag >= 1 << 24 {
        return cast_operator(v);
    }
    // Shift the leading bit up to bit 23, counting the steps.
    let mut m = mag;
    let mut shift = 0u32;
    if m < 1 << 12 {
        m <<= 12;
        shift += 12;
    }
    if m < 1 << 18 {
        m <<= 6;
        shift += 6;
    }
    if m < 1 << 21 {
        m <<= 3;
        shift += 3;
    }
    while m < HIDDEN {
        m <<= 1;
        shift += 1;
    }
    // 2^23 * 2^(e - 150) with e - 150 = -shift: e = 150 - shift; the leading bit
    // adds one to the field.
    let sign = (v as u32) & SIGN;
    f32::from_bits(sign | (((149 - shift) << 23) + m))
}

#[cold]
#[inline(never)]
fn cast_operator(v: i32) -> f32 {
    v as f32
}

/// `a < b`, exactly (false when either is NaN; -0 equals +0), in integer compares:
/// compiler-builtins' comparison is a call on thumbv6m.
#[inline(always)]
pub fn lt(a: f32, b: f32) -> bool {
    !unordered(a, b) && order_key(a) < order_key(b)
}

/// `a <= b`, exactly (false when either is NaN); see [`lt`].
#[inline(always)]
pub fn le(a: f32, b: f32) -> bool {
    !unordered(a, b) && order_key(a) <= order_key(b)
}

/// `c < |x|`, exactly as [`lt`]`(c, x.abs())`: for a non-negative `c` (not NaN) one
/// integer compare of the magnitude's bits after the NaN test of `x`; any other `c`
/// through [`lt`].
#[inline(always)]
pub fn abs_above(x: f32, c: f32) -> bool {
    let (m, cb) = (bits(x) & ABS, bits(c));
    if cb <= INF {
        m <= INF && m > cb
    } else {
        lt(c, f32::from_bits(m))
    }
}

/// `|x| < c`, exactly as [`lt`]`(x.abs(), c)`: for a non-negative `c` (not NaN) one
/// integer compare (a NaN `x`'s magnitude is above every such `c`'s bits, so it
/// compares false as it must); any other `c` through [`lt`].
#[inline(always)]
pub fn abs_below(x: f32, c: f32) -> bool {
    let (m, cb) = (bits(x) & ABS, bits(c));
    if cb <= INF {
        m < cb
    } else {
        lt(f32::from_bits(m), c)
    }
}

/// `c <= |x|`, exactly as [`le`]`(c, x.abs())`; see [`abs_above`].
#[inline(always)]
pub fn abs_at_least(x: f32, c: f32) -> bool {
    let (m, cb) = (bits(x) & ABS, bits(c));
    if cb <= INF {
        m <= INF && m >= cb
    } else {
        le(c, f32::from_bits(m))
    }
}

/// Whether `x` is NaN, in integer compares (`f32::is_nan` is a call on this core).
#[inline(always)]
pub fn is_nan(x: f32) -> bool {
    bits(x) << 1 > INF << 1
}

/// Whether `a` or `b` is NaN.
#[inline(always)]
fn unordered(a: f32, b: f32) -> bool {
    bits(a) << 1 > INF << 1 || bits(b) << 1 > INF << 1
}

const INF: u32 = 0x7f80_0000;

/// Whether `bits` are those of a zero of either sign.
#[inline(always)]
fn zero(bits: u32) -> bool {
    bits << 1 == 0
}

/// The bits of `x`, opaque to the optimizer on the target: it would otherwise turn
/// integer tests of a float's bits back into float comparisons, each a call on this
/// core. An empty `asm!` block: no instruction.
#[inline(always)]
fn bits(x: f32) -> u32 {
    #[allow(unused_mut)]
    let mut b = x.to_bits();
    #[cfg(target_arch = "arm")]
    // SAFETY: an empty block that only claims to change a register.
    unsafe {
        core::arch::asm!("/* {0} */", inout(reg) b, options(pure, nomem, nostack, preserves_flags));
    }
    b
}

/// The operators, out of line and cold: kept off the common path (the optimizer
/// would otherwise compute them alongside, a float operation being a plain
/// instruction to it).
#[cold]
#[inline(never)]
fn mul_operator(a: f32, b: f32) -> f32 {
    a * b
}

#[cold]
#[inline(never)]
fn add_operator(a: f32, b: f32) -> f32 {
    a + b
}

#[cold]
#[inline(never)]
fn sub_operator(a: f32, b: f32) -> f32 {
    a - b
}

/// An integer in the order of the floats (for non-NaN values): the bits of a positive
/// float, and for a negative one the bits reflected below zero, so that -0 and +0 are
/// both 0.
#[inline(always)]
fn order_key(x: f32) -> i32 {
    let i = bits(x) as i32;
    if i < 0 {
        i32::MIN.wrapping_sub(i)
    } else {
        i
    }
}

/// The biased exponent field of `bits`.
#[inline(always)]
fn exponent(bits: u32) -> u32 {
    (bits >> 23) & 0xff
}

/// Whether the biased exponent is that of a normal number (1..=254).
#[inline(always)]
fn normal(e: u32) -> bool {
    e.wrapping_sub(1) < 254
}

/// `a * b` in integer arithmetic (on any target); the operator for the cases of the
/// module docs.
#[inline(never)]
pub fn mul_soft(a: f32, b: f32) -> f32 {
    let r = mul_bits(bits(a), bits(b));
    if r == OPERATOR {
        mul_operator(a, b)
    } else {
        f32::from_bits(r)
    }
}

/// The bits of `x * y` for the common case, [`OPERATOR`] for the others.
#[inline(always)]
fn mul_bits(x: u32, y: u32) -> u32 {
    let (ex, ey) = (exponent(x), exponent(y));
    let sign = (x ^ y) & SIGN;
    if !normal(ex) || !normal(ey) {
        // A zero times a normal number is a zero of the product's sign.
        let zero_normal = (zero(x) && normal(ey)) || (zero(y) && normal(ex));
        return if zero_normal { sign } else { OPERATOR };
    }
    let mx = (x & FRAC) | HIDDEN;
    let my = (y & FRAC) | HIDDEN;
    // 24 x 24 bits as 12-bit halves: every partial product fits 24 bits.
    let (xh, xl) = (mx >> 12, mx & 0xfff);
    let (yh, yl) = (my >> 12, my & 0xfff);
    let mid = xh * yl + xl * yh;
    let lo = xl * yl + ((mid & 0xfff) << 12);
    // The product is hi * 2^24 + (lo mod 2^24), in [2^46, 2^48).
    let hi = xh * yh + (mid >> 12) + (lo >> 24);
    let lo = lo & 0x00ff_ffff;
    // Significand (24 bits, its leading bit included), the half-ulp bit and the rest.
    let (m, half, rest, e) = if hi & HIDDEN != 0 {
        (hi, lo & HIDDEN, lo & FRAC, (ex + ey) as i32 - 126)
    } else {
        let m = (hi << 1) | (lo >> 23);
        (
            m,
            lo & 0x0040_0000,
            lo & 0x003f_ffff,
            (ex + ey) as i32 - 127,
        )
    };
    if !(1..=254).contains(&e) {
        return OPERATOR;
    }
    // The leading bit adds one to the exponent field: hence e - 1.
    let mut r = ((e as u32 - 1) << 23) + m;
    if half != 0 && (rest != 0 || m & 1 != 0) {
        // A carry out of the significand raises the exponent, to infinity past 254,
        // as rounding to nearest requires.
        r += 1;
    }
    sign | r
}

/// `a + b` in integer arithmetic (on any target); the operator for the cases of the
/// module docs.
#[inline(never)]
pub fn add_soft(a: f32, b: f32) -> f32 {
    let r = add_bits(bits(a), bits(b));
    if r == OPERATOR {
        add_operator(a, b)
    } else {
        f32::from_bits(r)
    }
}

/// `a - b` in integer arithmetic (on any target); the operator for the cases of the
/// module docs.
#[inline(never)]
pub fn sub_soft(a: f32, b: f32) -> f32 {
    let r = add_bits(bits(a), bits(b) ^ SIGN);
    if r == OPERATOR {
        sub_operator(a, b)
    } else {
        f32::from_bits(r)
    }
}

/// The bits of `x + y` for the common case, [`OPERATOR`] for the others.
#[inline(always)]
fn add_bits(x: u32, y: u32) -> u32 {
    // The larger magnitude first: its sign is the result's.
    let (big, small) = if x & ABS >= y & ABS { (x, y) } else { (y, x) };
    let (eb, es) = (exponent(big), exponent(small));
    if !normal(eb) {
        return OPERATOR;
    }
    if !normal(es) {
        // A normal number plus a zero is itself; a subnormal goes to the operator.
        return if zero(small) { big } else { OPERATOR };
    }
    let d = eb - es;
    if d > 25 {
        // The smaller is under a quarter of the larger's ulp (of the ulp below it when
        // the larger is a power of two): the sum rounds to the larger.
        return big;
    }
    // Significands with three bits below them: guard, round and sticky.
    let mb = ((big & FRAC) | HIDDEN) << 3;
    let ms = ((small & FRAC) | HIDDEN) << 3;
    let ms = if d == 0 {
        ms
    } else {
        (ms >> d) | u32::from(ms << (32 - d) != 0)
    };
    let mut e = eb;
    let mut m;
    if (x ^ y) & SIGN == 0 {
        m = mb + ms;
        if m & (HIDDEN << 4) != 0 {
            m = (m >> 1) | (m & 1);
            e += 1;
        }
    } else {
        m = mb - ms;
        if m == 0 {
            // Exact cancellation: +0 when rounding to nearest.
            return 0;
        }
        while m & (HIDDEN << 3) == 0 {
            m <<= 1;
            // Past the smallest normal it wraps, which the check below refuses.
            e = e.wrapping_sub(1);
        }
    }
    if !normal(e) {
        return OPERATOR;
    }
    let low = m & 7;
    let m = m >> 3;
    let mut r = ((e - 1) << 23) + m;
    if low > 4 || (low == 4 && m & 1 != 0) {
        r += 1;
    }
    (big & SIGN) | r
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use proptest::prelude::*;

    /// Same bits as the hardware, or both NaN (whose payloads the operator's fallback
    /// gives anyway).
    fn same(got: f32, want: f32) -> bool {
        got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan())
    }

    fn check(a: f32, b: f32) {
        assert!(
            same(mul_soft(a, b), a * b),
            "{a:e} * {b:e} ({:#x} * {:#x}): {:e}, want {:e}",
            a.to_bits(),
            b.to_bits(),
            mul_soft(a, b),
            a * b
        );
        assert!(
            same(add_soft(a, b), a + b),
            "{a:e} + {b:e} ({:#x} + {:#x}): {:e}, want {:e}",
            a.to_bits(),
            b.to_bits(),
            add_soft(a, b),
            a + b
        );
        assert_eq!(lt(a, b), a < b, "{a:e} < {b:e}");
        assert_eq!(is_nan(a), a.is_nan(), "{a:e} is NaN");
        assert_eq!(le(a, b), a <= b, "{a:e} <= {b:e}");
        assert_eq!(abs_above(a, b), b < a.abs(), "{b:e} < |{a:e}|");
        assert_eq!(abs_below(a, b), a.abs() < b, "|{a:e}| < {b:e}");
        assert_eq!(abs_at_least(a, b), b <= a.abs(), "{b:e} <= |{a:e}|");
        assert!(
            same(sub_soft(a, b), a - b),
            "{a:e} - {b:e} ({:#x} - {:#x}): {:e}, want {:e}",
            a.to_bits(),
            b.to_bits(),
            sub_soft(a, b),
            a - b
        );
    }

    /// A small deterministic generator (xorshift32), so that the millions of cases are
    /// the same on every run.
    struct Xorshift(u32);

    impl Xorshift {
        fn next(&mut self) -> u32 {
            let mut x = self.0;
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            self.0 = x;
            x
        }
    }

    /// Values at the edges: zeros, subnormals, the smallest and largest normals,
    /// infinities, NaNs, powers of two and their neighbours, and the firmware's own.
    fn edges() -> std::vec::Vec<f32> {
        let mut v = std::vec![
            0.0,
            f32::MIN_POSITIVE,
            f32::MIN_POSITIVE * 2.0,
            f32::from_bits(1),
            f32::from_bits(FRAC),
            f32::MAX,
            f32::INFINITY,
            f32::NAN,
            f32::EPSILON,
            0.5,
            1.0,
            1.5,
            2.0,
            3.0,
            0.1,
            24.0,
            300.0,
            0.0005,
            -0.036_110_87,
            -10.524_213,
            0.012_232_52,
            1.0e19,
            1.0e-19,
            1.8446744e19,
            5.421011e-20,
        ];
        for e in [1u32, 2, 25, 26, 27, 100, 126, 127, 128, 200, 252, 253, 254] {
            for frac in [0, 1, 2, FRAC - 1, FRAC, 0x40_0000, 0x40_0001, 0x3f_ffff] {
                v.push(f32::from_bits((e << 23) | frac));
            }
        }
        let neg: std::vec::Vec<f32> = v.iter().map(|x| -x).collect();
        v.extend(neg);
        v
    }

    #[test]
    fn every_pair_of_edge_values_is_exact() {
        let v = edges();
        for &a in &v {
            for &b in &v {
                check(a, b);
            }
        }
    }

    /// Random bit patterns (every class), and random normals of nearby exponents
    /// (where additions cancel and round), millions of each.
    #[test]
    fn millions_of_random_operands_are_exact() {
        let mut rng = Xorshift(0x1234_5678);
        for _ in 0..2_000_000 {
            check(f32::from_bits(rng.next()), f32::from_bits(rng.next()));
        }
        for _ in 0..2_000_000 {
            let x = rng.next();
            let shift = rng.next() % 28;
            let y = (x & 0xff80_0000).wrapping_sub(shift << 23) ^ (rng.next() & 0x807f_ffff);
            check(f32::from_bits(x), f32::from_bits(y));
        }
        for _ in 0..2_000_000 {
            // Significands with few bits set: exact products and sums, ties.
            let x = (rng.next() & 0xffc0_0000) | (rng.next() & 0x7);
            let y = (rng.next() & 0xffc0_0000) | ((rng.next() & 0x3) << 20);
            check(f32::from_bits(x), f32::from_bits(y));
        }
    }

    /// Results at the edges of the normal range: products and sums that overflow,
    /// round up to infinity, fall to the smallest normal or just under it.
    #[test]
    fn results_at_the_edges_of_the_range_are_exact() {
        let mut rng = Xorshift(0x9e37_79b9);
        for _ in 0..1_000_000 {
            let ex = rng.next() % 256;
            // Exponents summing near the limits of the result's (1 and 254).
            let ey = (if rng.next() & 1 == 0 {
                127u32 + 1
            } else {
                127 + 254
            })
            .wrapping_sub(ex)
            .wrapping_add(rng.next() % 5)
            .wrapping_sub(2)
                & 0xff;
            let x = (rng.next() & (SIGN | FRAC)) | (ex << 23);
            let y = (rng.next() & (SIGN | FRAC)) | (ey << 23);
            check(f32::from_bits(x), f32::from_bits(y));
        }
        check(f32::MAX, 1.0 + f32::EPSILON);
        check(f32::MAX, f32::MAX);
        check(f32::MIN_POSITIVE, 1.0 - f32::EPSILON / 2.0);
        check(f32::MIN_POSITIVE, -f32::MIN_POSITIVE);
        check(f32::from_bits(0x0080_0001), -f32::MIN_POSITIVE);
    }

    /// Halving and the conversion from i32 against the operator and the cast, on every
    /// exponent and the edges of both.
    #[test]
    fn halves_and_conversions_are_exact() {
        let mut rng = Xorshift(0x0bad_cafe);
        for x in edges() {
            assert!(same(half_soft(x), x * 0.5), "{x:e} / 2");
        }
        for _ in 0..1_000_000 {
            let x = f32::from_bits(rng.next());
            assert!(same(half_soft(x), x * 0.5), "{x:e} / 2");
        }
        let mut ints: std::vec::Vec<i32> =
            std::vec![0, 1, -1, i32::MAX, i32::MIN, 1 << 24, -(1 << 24)];
        for k in 0..31 {
            for d in -2i64..=2 {
                let v = (1i64 << k) + d;
                ints.extend([v, -v].iter().filter_map(|&v| i32::try_from(v).ok()));
            }
        }
        for v in ints {
            assert_eq!(from_i32_soft(v).to_bits(), (v as f32).to_bits(), "{v}");
        }
        for _ in 0..1_000_000 {
            let v = rng.next() as i32;
            let small = v >> (rng.next() % 32);
            for v in [v, small] {
                assert_eq!(from_i32_soft(v).to_bits(), (v as f32).to_bits(), "{v}");
            }
        }
    }

    proptest! {
        #[test]
        fn any_operands_are_exact(a in any::<f32>(), b in any::<f32>()) {
            check(a, b);
        }

        #[test]
        fn the_dispatching_operations_are_the_operators(a in any::<f32>(), b in any::<f32>()) {
            prop_assert!(same(mul(a, b), a * b));
            prop_assert!(same(add(a, b), a + b));
            prop_assert!(same(sub(a, b), a - b));
        }
    }
}
