//! The firmware library on an emulated Cortex-M0 (`qemu-system-arm -M microbit`, the
//! ARMv6-M instruction set of the MKR1000's Cortex-M0+), with semihosting for output
//! and the exit status. It links the unchanged `hopbench-firmware` against simulated
//! hardware (`scenario.rs`, shared with the host reference test) and:
//!
//! - runs every scenario and prints `SCENARIO name PASS|FAIL detail`;
//! - measures the whole tick path as the board's timer interrupt runs it
//!   (`hopbench_tick_path`: the received bytes from the board's receive queue, then
//!   `Firmware::tick`, its frames into the board's transmit queue) in instructions,
//!   per tick of the full experiment,
//!   with SysTick under `-icount` (virtual time advances by 2^shift ns per executed
//!   instruction, SysTick counts that time), calibrated against a loop of a known
//!   instruction count; converts worst case and median to microseconds at 48 MHz with
//!   [`CPI_X100`]; fails above [`BUDGET_PERCENT`] of the 500 µs period;
//! - paints the stack (at start and before every tick) and reports its deepest use
//!   against the MKR1000's RAM less the board binary's statics; fails when less than
//!   [`STACK_MARGIN_MIN`] would be left.
//!
//! `run.sh` builds it, runs the emulator with a timeout, compares the experiment's
//! trace with the host's and exits non-zero on any failure.
#![no_std]
#![no_main]

// Shared with the host reference test, which uses other parts of it.
#[allow(dead_code)]
mod scenario;

use core::fmt::{self, Write};
use core::hint::black_box;
use core::mem::MaybeUninit;
use core::ptr::{addr_of, addr_of_mut};

use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::SYST;
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hio};
use hopbench_firmware::estimator::SpeedEstimator;
use hopbench_firmware::safety::{SafetyInputs, SafetyLimits, SafetyMonitor};
use hopbench_firmware::step::{control, control_in_place, Core, Inputs, StepContext};
use hopbench_firmware::watchdog::Watchdog;
use hopbench_firmware::{controller, soft_f32, DeviceParams, Firmware};
use hopbench_protocol::{
    encode_frame, CobsWriter, Decoder, DeviceMessage, FeedResult, HostMessage, Phase, Sample,
    TelemetryFrame, MAX_FRAME_LEN,
};
use scenario::{Io, MotorF32, Options, Run, RxQueue, Stepper, TickKind, TxBuf};

/// Cycles per instruction for the board: a Cortex-M0+ (SAMD21G18A) at 48 MHz with one
/// flash wait state (NVMCTRL RWS = 1, required above 24 MHz) and the NVM controller's
/// cache as reset leaves it (enabled, NO_MISS_PENALTY read mode; the board does not
/// change it). Derived, not measured on a board: `cycles.sh` replays the instructions
/// this binary executes through the M0+'s cycle counts (1 for data processing and
/// MULS, 2 for loads, stores and taken branches, 1 + N for PUSH/POP/LDM/STM of N
/// registers, 3 + N for a POP into the PC, 3 for BL) and a simulation of the 8 x 64-bit
/// cache, one wait state per miss. Over the experiment's tick path it gives 1.53 cycles
/// per instruction without wait states (a fifth of the instructions are loads and
/// stores, an eighth conditional branches), 1.79 with the cache's misses, 1.85 if every
/// load through a register (the CRC table among them) also missed; the worst tick 1.81
/// to 1.89, no tick above 1.92. 1.95 is that with a margin for what the model leaves
/// out (fetches waiting behind data accesses on the one AHB bus).
pub const CPI_X100: u32 = 195;
/// Core clock of the board, MHz.
pub const CLOCK_MHZ: u32 = 48;
/// Control period, µs.
pub const PERIOD_US: u32 = 500;
/// The tick path's worst case may take at most this share of the period, %.
pub const BUDGET_PERCENT: u32 = 25;
/// RAM of the SAMD21G18A, bytes.
pub const BOARD_RAM: usize = 32 * 1024;
/// Static RAM (data + bss) the board binary may use (`firmware/mkr1000/size-check.sh`).
pub const BOARD_STATIC_MAX: usize = 24 * 1024;
/// The deepest stack use must leave at least this much of the board's RAM free.
pub const STACK_MARGIN_MIN: usize = 4 * 1024;

/// Static RAM (data + bss) of the board binary, bytes, and where the figure comes
/// from: `run.sh` passes that of the built `firmware/mkr1000` binary; without it,
/// size-check's ceiling.
fn board_static() -> (usize, &'static str) {
    match option_env!("HOPBENCH_BOARD_STATIC_RAM").and_then(|s| s.parse().ok()) {
        Some(n) => (n, "the board binary's data + bss"),
        None => (BOARD_STATIC_MAX, "size-check's ceiling"),
    }
}

const SYST_MASK: u32 = 0x00FF_FFFF;
const PAINT: u32 = 0xA5C3_5A3C;

/// Semihosting stdout, one host call per line.
struct Out {
    host: Option<hio::HostStream>,
    line: heapless::String<200>,
}

impl Out {
    fn flush(&mut self) {
        if let Some(h) = self.host.as_mut() {
            let _ = h.write_all(self.line.as_bytes());
        }
        self.line.clear();
    }
}

impl Write for Out {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        for ch in s.chars() {
            if self.line.push(ch).is_err() {
                self.flush();
                let _ = self.line.push(ch);
            }
            if ch == '\n' {
                self.flush();
            }
        }
        Ok(())
    }
}

#[inline(always)]
fn now() -> u32 {
    SYST::get_current()
}

/// SysTick counts elapsed while `f` runs (SysTick counts down).
#[inline(always)]
fn raw(f: impl FnOnce()) -> u32 {
    let start = now();
    f();
    let end = now();
    start.wrapping_sub(end) & SYST_MASK
}

/// SysTick's current value register.
const SYST_CVR: u32 = 0xE000_E018;

/// SysTick counts across a loop of exactly 2 `n` instructions (`subs`, `bne` per
/// iteration): both reads are in the same `asm!` block, so nothing else runs between.
#[inline(never)]
fn timed_loop(n: u32) -> u32 {
    let (start, end): (u32, u32);
    // SAFETY: two reads of SysTick's current value and a countdown in one register.
    unsafe {
        core::arch::asm!(
            "ldr {s}, [{cvr}]",
            "2:",
            "subs {n}, #1",
            "bne 2b",
            "ldr {e}, [{cvr}]",
            cvr = in(reg) SYST_CVR,
            n = inout(reg) n => _,
            s = out(reg) start,
            e = out(reg) end,
            options(nostack, readonly)
        );
    }
    start.wrapping_sub(end) & SYST_MASK
}

/// SysTick counts to instructions, from two loops of known length.
#[derive(Clone, Copy)]
struct Cal {
    /// Counts of an empty measurement (two back-to-back reads).
    empty: u32,
    /// Instructions per `counts` counts.
    instructions: u32,
    counts: u32,
}

impl Cal {
    fn instructions(&self, raw: u32) -> u32 {
        if self.counts == 0 {
            return 0;
        }
        let n = u64::from(raw.saturating_sub(self.empty)) * u64::from(self.instructions);
        ((n + u64::from(self.counts) / 2) / u64::from(self.counts)) as u32
    }

    fn measure(&self, f: impl FnOnce()) -> u32 {
        self.instructions(raw(f))
    }
}

const CAL_LO: u32 = 1_000;
const CAL_HI: u32 = 21_000;
const CAL_MID: u32 = 7_777;

#[inline(never)]
fn calibrate(out: &mut Out) -> (Cal, bool) {
    let empty = raw(|| {});
    let (lo, hi) = (timed_loop(CAL_LO), timed_loop(CAL_HI));
    let cal = Cal {
        empty: 0,
        instructions: 2 * (CAL_HI - CAL_LO),
        counts: hi.wrapping_sub(lo),
    };
    // The loop's fixed part (the second read), from the short loop; a third length
    // must then measure exactly.
    let fixed = cal.instructions(lo).wrapping_sub(2 * CAL_LO);
    let mid = cal.instructions(timed_loop(CAL_MID));
    let expected = 2 * CAL_MID + fixed;
    let ok = cal.counts > 0 && mid == expected && fixed <= 1;
    let cal = Cal { empty, ..cal };
    let _ = writeln!(
        out,
        "CAL {} SysTick counts per {} instructions ({}.{:03} per instruction); a loop of {} instructions measured {} (expected {}); an empty measurement is {} counts",
        cal.counts,
        cal.instructions,
        cal.counts / cal.instructions,
        (cal.counts % cal.instructions) * 1000 / cal.instructions.max(1),
        2 * CAL_MID,
        mid,
        expected,
        empty
    );
    (cal, ok)
}

extern "C" {
    static _stack_start: u32;
    static _stack_end: u32;
}

/// Top of the stack (cortex-m-rt's `_stack_start`, the end of RAM).
fn stack_top() -> usize {
    addr_of!(_stack_start) as usize
}

/// Bottom of the stack (cortex-m-rt's `_stack_end`, the end of the statics).
fn stack_bottom() -> usize {
    addr_of!(_stack_end) as usize
}

/// Fills the free stack below the caller with [`PAINT`].
#[inline(never)]
fn paint() {
    let sp = cortex_m::register::msp::read() as usize - 32;
    let mut p = stack_bottom();
    while p < sp {
        // SAFETY: between the end of the statics and below the live stack.
        unsafe { core::ptr::write_volatile(p as *mut u32, PAINT) };
        p += 4;
    }
}

/// The lowest stack address written since the last [`paint`].
#[inline(never)]
fn lowest_touched() -> usize {
    let mut p = stack_bottom();
    // SAFETY: reads of the stack region, word by word, below the live stack.
    while p < stack_top() && unsafe { core::ptr::read_volatile(p as *const u32) } == PAINT {
        p += 4;
    }
    p
}

/// The measured tick path: the bytes that arrived (one command at most), then the
/// tick. Its own symbol, so that `check-no-f64.sh` can follow every call from it.
#[no_mangle]
#[inline(never)]
pub fn hopbench_tick_path(fw: &mut Firmware, rx: &mut RxQueue, io: &mut Io, tx: &mut TxBuf) {
    scenario::tick_path(fw, rx, io, tx);
    #[cfg(feature = "f64-on-tick")]
    {
        io.driver.volts = (f64::from(io.driver.volts) * black_box(1.0f64)) as f32;
    }
}

/// Runs the tick path between two SysTick reads, and tracks the stack around it.
struct Metered {
    cal: Cal,
    /// Lowest stack address seen in use, by anything.
    lowest: usize,
    /// Deepest stack below the tick path's caller, bytes.
    tick_depth: usize,
    /// Deepest stack of the harness where it calls the tick path, bytes.
    base: usize,
}

impl Stepper for Metered {
    fn step(&mut self, fw: &mut Firmware, rx: &mut RxQueue, io: &mut Io, tx: &mut TxBuf) -> u32 {
        self.lowest = self.lowest.min(lowest_touched());
        paint();
        let sp = cortex_m::register::msp::read() as usize;
        let counts = raw(|| hopbench_tick_path(fw, rx, io, tx));
        let low = lowest_touched();
        self.tick_depth = self.tick_depth.max(sp - low);
        self.base = self.base.max(stack_top() - sp);
        self.lowest = self.lowest.min(low);
        self.cal.instructions(counts)
    }
}

static mut RUN: MaybeUninit<Run<MotorF32>> = MaybeUninit::uninit();
static mut COSTS: [u16; scenario::EXP_MAX_TICKS as usize] = [0; scenario::EXP_MAX_TICKS as usize];
static mut BURST: [u8; scenario::BURST_MAX] = [0; scenario::BURST_MAX];
static mut FRAME: TelemetryFrame = TelemetryFrame::new();

#[inline(never)]
fn fresh_run() -> &'static mut Run<MotorF32> {
    let p = DeviceParams::mkr1000_default();
    let motor = MotorF32::new(p.sample_time_s(), p.counts_per_rev);
    // SAFETY: one scenario at a time: the previous run is no longer referenced, and
    // nothing in it needs dropping (no heap, no handles).
    unsafe {
        let run = (*addr_of_mut!(RUN)).as_mut_ptr();
        Run::init(run, motor);
        &mut *run
    }
}

struct Tally {
    passed: u32,
    failed: u32,
}

impl Tally {
    fn report(&mut self, out: &mut Out, name: &str, outcome: &scenario::Outcome) {
        match outcome {
            Ok(()) => {
                self.passed += 1;
                let _ = writeln!(out, "SCENARIO {name} PASS");
            }
            Err(detail) => {
                self.failed += 1;
                let _ = writeln!(out, "SCENARIO {name} FAIL {detail}");
            }
        }
    }
}

/// Cost statistics of one kind of tick.
#[derive(Clone, Copy, Default)]
struct KindStats {
    n: u32,
    sum: u32,
    max: u32,
}

/// Microseconds x10 at [`CPI_X100`] and [`CLOCK_MHZ`].
fn us_x10(instructions: u32) -> u32 {
    instructions * CPI_X100 / (CLOCK_MHZ * 10)
}

fn tenths(x10: u32) -> impl fmt::Display {
    struct T(u32);
    impl fmt::Display for T {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "{}.{}", self.0 / 10, self.0 % 10)
        }
    }
    T(x10)
}

/// Instructions of the library's parts and of the soft-float primitives, each alone.
#[inline(never)]
fn components(cal: &Cal, out: &mut Out) {
    let p = DeviceParams::mkr1000_default();
    let c = p.default_config;
    let ts = p.sample_time_s();
    let (a, b) = (black_box(299.75f32), black_box(-3.125f32));
    let mut line = |name: &str, n: u32| {
        let _ = writeln!(out, "COMPONENT {name} {n}");
    };
    // Inputs pass through black_box inside each measurement, so that nothing is
    // computed before the first SysTick read.
    line(
        "f32_add",
        cal.measure(|| _ = black_box(black_box(a) + black_box(b))),
    );
    line(
        "f32_mul",
        cal.measure(|| _ = black_box(black_box(a) * black_box(b))),
    );
    line(
        "f32_div",
        cal.measure(|| _ = black_box(black_box(a) / black_box(b))),
    );
    line(
        "f32_compare",
        cal.measure(|| _ = black_box(black_box(a) < black_box(b))),
    );
    line(
        "i32_to_f32",
        cal.measure(|| _ = black_box(black_box(123_456i32) as f32)),
    );
    line(
        "u64_rem",
        cal.measure(|| _ = black_box(black_box(123_456_789u64) % black_box(7u64))),
    );
    line("empty", cal.measure(|| _ = black_box(black_box(a))));
    line(
        "soft_f32_add",
        cal.measure(|| _ = black_box(soft_f32::add(black_box(a), black_box(b)))),
    );
    line(
        "soft_f32_mul",
        cal.measure(|| _ = black_box(soft_f32::mul(black_box(a), black_box(b)))),
    );
    line(
        "soft_f32_compare",
        cal.measure(|| _ = black_box(soft_f32::lt(black_box(a), black_box(b)))),
    );
    let mut est = SpeedEstimator::new(p.counts_per_rev, ts);
    for k in 0..40 {
        est.update(k * 25);
    }
    line(
        "estimator_update",
        cal.measure(|| _ = black_box(est.update(black_box(1000)))),
    );
    let mut watchdog = Watchdog::new(c.watchdog_timeout_ms, p.sample_time_us);
    line(
        "watchdog_tick",
        cal.measure(|| _ = black_box(watchdog.tick())),
    );
    let limits = SafetyLimits::new(&p.limits, p.counts_per_rev, ts, est.resolution_rad_s());
    let mut monitor = SafetyMonitor::default();
    let input = black_box(SafetyInputs {
        speed_rad_s: 299.0,
        current_a: 0.4,
        step_counts: 25,
        applied_v: 15.0,
    });
    line(
        "safety_check",
        cal.measure(|| _ = black_box(monitor.check(black_box(&input), &c, &p.limits, &limits))),
    );
    line(
        "state_feedback",
        cal.measure(|| {
            let (w, i) = (black_box(a), black_box(0.4));
            _ = black_box(controller::state_feedback(black_box(&c), w, i, 300.0))
        }),
    );
    let mut core = Core::new(p.counts_per_rev, ts, Watchdog::new(500, p.sample_time_us));
    let ctx = StepContext::new(c, p.limits, ts, limits);
    let mut events = hopbench_firmware::profile::Events::new();
    core.profile.start_spin_up(
        &hopbench_protocol::SpinUp {
            target_rad_s: 300.0,
            ramp_rad_s2: 3000.0,
            settle_tolerance_rad_s: 2.0,
            hold_ms: 20,
        },
        0.0,
        ts,
        &mut events,
    );
    for k in 0..40 {
        core = control(
            &core,
            &Inputs {
                count: k,
                current_a: 0.5,
            },
            &ctx,
        )
        .0;
    }
    let inputs = black_box(Inputs {
        count: 41,
        current_a: 0.5,
    });
    line(
        "control_step",
        cal.measure(|| _ = black_box(control(black_box(&core), black_box(&inputs), &ctx))),
    );
    let mut state = core.clone();
    line(
        "control_step_in_place",
        cal.measure(|| {
            _ = black_box(control_in_place(
                black_box(&mut state),
                black_box(&inputs),
                &ctx,
            ))
        }),
    );
    let mut frame = [0u8; MAX_FRAME_LEN];
    let message = DeviceMessage::Telemetry(scenario::full_batch(4_000_000_000));
    let mut n = 0;
    line(
        "encode_full_batch",
        cal.measure(|| n = encode_frame(77, black_box(&message), &mut frame).unwrap_or(0)),
    );
    let _ = writeln!(out, "COMPONENT full_batch_frame_bytes {n}");
    let crc = &hopbench_protocol::frame::CRC;
    let bytes = &frame[..n];
    let mut line = |name: &str, n: u32| {
        let _ = writeln!(out, "COMPONENT {name} {n}");
    };
    line(
        "crc32_of_that_many_bytes",
        cal.measure(|| _ = black_box(crc.checksum(black_box(bytes)))),
    );
    let mut raw = [0u8; MAX_FRAME_LEN];
    let mut body = 0;
    line(
        "postcard_of_full_batch",
        cal.measure(|| {
            body =
                postcard::to_slice(black_box(&(77u32, &message)), &mut raw).map_or(0, |b| b.len())
        }),
    );
    let _ = writeln!(out, "COMPONENT postcard_bytes {body}");
    let mut line = |name: &str, n: u32| {
        let _ = writeln!(out, "COMPONENT {name} {n}");
    };
    let mut cobs_out = [0u8; MAX_FRAME_LEN];
    line(
        "cobs_of_that_many_bytes",
        cal.measure(|| {
            let mut w = CobsWriter::new();
            _ = black_box(w.write(&mut cobs_out, black_box(&raw[..body + 5])));
            _ = black_box(w.finish(&mut cobs_out));
        }),
    );
    // The link's path: one sample into the open frame, a full batch's frame closed
    // (with the sequence number assumed at its first sample, and with one of another
    // varint length, whose prefix is rewritten and its CRC corrected).
    // SAFETY: the only reference to FRAME.
    let open = unsafe { &mut *addr_of_mut!(FRAME) };
    let batch = scenario::full_batch(4_000_000_000);
    let (last, first) = batch
        .samples
        .split_last()
        .unwrap_or((&batch.samples[0], &[]));
    for close_as in [77, 300] {
        for s in first {
            let _ = open.push(s, 77);
        }
        line(
            "telemetry_sample_push",
            cal.measure(|| _ = black_box(open.push(black_box(last), 77))),
        );
        line(
            if close_as == 77 {
                "telemetry_batch_close"
            } else {
                "telemetry_batch_close_other_seq_length"
            },
            cal.measure(|| _ = black_box(open.finish(black_box(close_as)).map_or(0, |f| f.len()))),
        );
    }
    // A sample as the experiment's are (an index of four digits, a time in seconds),
    // the fourth into a batch.
    let typical = |i: u32| Sample {
        index: 1000 + i,
        time_us: 500_000 + 500 * u64::from(i),
        speed_rad_s: 123.45,
        current_a: 1.25,
        voltage_v: -3.5,
        reference_rad_s: 125.0,
        phase: Phase::Hold,
    };
    for i in 0..3 {
        let _ = open.push(&typical(i), 77);
    }
    line(
        "telemetry_sample_push_typical",
        cal.measure(|| _ = black_box(open.push(black_box(&typical(3)), 77))),
    );
    open.clear();
    line(
        "zero_frame_buffer",
        cal.measure(|| _ = black_box([0u8; MAX_FRAME_LEN])),
    );
    line(
        "encode_ack",
        cal.measure(|| _ = encode_frame(78, black_box(&DeviceMessage::Ack { seq: 5 }), &mut frame)),
    );
    let mut ping = [0u8; MAX_FRAME_LEN];
    let m = encode_frame(9, &HostMessage::Ping { nonce: 7 }, &mut ping).unwrap_or(0);
    let mut decoder = Decoder::new();
    line(
        "decode_ping",
        cal.measure(|| {
            let r = decoder.feed::<HostMessage>(black_box(&ping[..m]));
            _ = black_box(matches!(r, FeedResult::Frame { .. }));
        }),
    );
}

/// Every scenario after the experiment, one at a time.
#[inline(never)]
fn other_scenarios(stepper: &mut Metered, tally: &mut Tally, out: &mut Out) {
    for (which, name) in scenario::TRIPS.iter().enumerate() {
        let outcome = trip(which, stepper);
        tally.report(out, name, &outcome);
    }
    let outcome = watchdog(stepper);
    tally.report(out, "watchdog", &outcome);
    tally.report(out, "reverse_motion", &reverse_motion(stepper));
    let outcome = link_burst(stepper);
    tally.report(out, "link_burst", &outcome);
    let outcome = telemetry_encode();
    tally.report(out, "telemetry_encode", &outcome);
    let outcome = soft_f32_exact();
    tally.report(out, "soft_f32_exact", &outcome);
    let outcome = thumb_arithmetic_exact(out);
    tally.report(out, "thumb_arithmetic_exact", &outcome);
}

/// Random operand pairs [`thumb_arithmetic_exact`] compares, besides every pair of its edge
/// values.
const THUMB_PAIRS: u32 = 1_200_000;

/// Values at the edges of every class: zeros, subnormals, the smallest and largest
/// normals, infinities, NaNs, powers of two and their neighbours, both signs.
fn edge_values() -> heapless::Vec<u32, 160> {
    let mut v = heapless::Vec::new();
    let special = [
        0u32,
        1,
        0x007f_ffff,
        0x0040_0000,
        0x0080_0000,
        0x0080_0001,
        0x7f7f_ffff,
        0x7f80_0000,
        0x7fc0_0000,
        0x7f80_0001,
        0x3f80_0000,
        0x3f80_0001,
        0x3fc0_0000,
        0x3f7f_ffff,
    ];
    for x in special {
        let _ = v.push(x);
    }
    for e in [1u32, 2, 63, 64, 126, 127, 128, 190, 191, 253, 254] {
        for frac in [0, 1, 0x7f_ffff, 0x40_0000, 0x40_0001, 0x3f_ffff] {
            let _ = v.push((e << 23) | frac);
        }
    }
    let n = v.len();
    for k in 0..n {
        let x = v[k];
        let _ = v.push(x | 0x8000_0000);
    }
    v
}

/// Whether the exact sum of `a` and `b` (two normal f32, their exponents at most 29
/// apart: exact in f64) lies halfway between two f32 (a tie for the rounding).
fn sum_is_tie(a: f32, b: f32) -> bool {
    let s = f64::from(a) + f64::from(b);
    let r = s as f32;
    if f64::from(r) == s || !r.is_finite() || r == 0.0 {
        return false;
    }
    let toward = if s > f64::from(r) { 1i32 } else { -1 };
    let mag = if r > 0.0 { toward } else { -toward };
    let other = f32::from_bits((r.to_bits() as i32 + mag) as u32);
    (s - f64::from(r)).abs() == (f64::from(other) - s).abs()
}

/// The Thumb multiply and add (`soft_f32::hopbench_fmul`, `hopbench_fadd`: what the
/// tick's `soft_f32::mul`, `add` and `sub` run on this core) against
/// compiler-builtins' `__aeabi_fmul`, `__aeabi_fadd` and `__aeabi_fsub`, bit for bit
/// (NaN as NaN): every pair of edge values and [`THUMB_PAIRS`] random pairs of every
/// class (random bits; normals whose exponents sum, or lie, near the range's ends:
/// overflow, results rounding up to infinity, subnormal and underflowing results;
/// nearby exponents: cancellation; significands of few bits: exact results and
/// ties). Fails as well when a class was not reached.
#[inline(never)]
fn thumb_arithmetic_exact(out: &mut Out) -> scenario::Outcome {
    let same = |x: f32, y: f32| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
    let differ = |x: u32, y: u32| -> Option<&'static str> {
        let (a, b) = (black_box(f32::from_bits(x)), black_box(f32::from_bits(y)));
        if !same(soft_f32::mul(a, b), black_box(a) * black_box(b)) {
            Some("*")
        } else if !same(soft_f32::add(a, b), black_box(a) + black_box(b)) {
            Some("+")
        } else if !same(soft_f32::sub(a, b), black_box(a) - black_box(b)) {
            Some("-")
        } else {
            None
        }
    };
    let fail = |x: u32, op: &str, y: u32| {
        let mut d = scenario::Detail::new();
        let _ = write!(d, "{x:#010x} {op} {y:#010x} differs from compiler-builtins");
        Err(d)
    };
    let edges = edge_values();
    for &x in &edges {
        for &y in &edges {
            if let Some(op) = differ(x, y) {
                return fail(x, op, y);
            }
        }
    }
    let mut next = xorshift32(0x9e37_79b9);
    // Results reached from normal operands: subnormal or zero products and sums,
    // infinite ones, exact ties (of the product and of the sum), sums cancelling to
    // zero and sums losing more than 8 leading bits.
    let (mut tiny, mut huge, mut ties, mut sum_ties) = (0u32, 0u32, 0u32, 0u32);
    let (mut zeros, mut cancelled) = (0u32, 0u32);
    for k in 0..THUMB_PAIRS {
        let (x, y) = match k % 5 {
            0 => (next(), next()),
            1 => {
                // Exponents summing near 127 + 1 (underflow) or 127 + 254 (overflow).
                let ex = next() % 256;
                let end = if next() & 1 == 0 { 128u32 } else { 381 };
                let ey = end
                    .wrapping_sub(ex)
                    .wrapping_add(next() % 5)
                    .wrapping_sub(2)
                    & 0xff;
                (
                    (next() & 0x807f_ffff) | (ex << 23),
                    (next() & 0x807f_ffff) | (ey << 23),
                )
            }
            2 => {
                // Nearby exponents, at either end of the range or anywhere:
                // cancellation, subnormal differences, overflowing sums.
                let e = match next() % 3 {
                    0 => 1 + next() % 4,
                    1 => 250 + next() % 5,
                    _ => 1 + next() % 254,
                };
                let x = (next() & 0x807f_ffff) | (e << 23);
                let ey = (e + 254 - 2 + next() % 5) % 254 + 1;
                let y = if next() % 4 == 0 {
                    // Equal or close magnitudes, opposite signs.
                    (x ^ 0x8000_0000) ^ (next() & 0xff)
                } else {
                    (next() & 0x807f_ffff) | (ey << 23)
                };
                (x, y)
            }
            3 => nearby_exponents(&mut next),
            _ => few_bits(&mut next),
        };
        if let Some(op) = differ(x, y) {
            return fail(x, op, y);
        }
        let (ex, ey) = ((x >> 23) & 0xff, (y >> 23) & 0xff);
        if ex.wrapping_sub(1) < 254 && ey.wrapping_sub(1) < 254 {
            let (a, b) = (f32::from_bits(x), f32::from_bits(y));
            let r = (a * b).to_bits() & 0x7fff_ffff;
            let s = (a + b).to_bits() & 0x7fff_ffff;
            tiny += u32::from(r < 0x0080_0000) + u32::from(s != 0 && s < 0x0080_0000);
            huge += u32::from(r == 0x7f80_0000) + u32::from(s == 0x7f80_0000);
            zeros += u32::from(s == 0);
            let larger = (x & 0x7fff_ffff).max(y & 0x7fff_ffff);
            cancelled += u32::from(s != 0 && (larger >> 23) > (s >> 23) + 8);
            let p = u64::from((x & 0x7f_ffff) | 0x80_0000) * u64::from((y & 0x7f_ffff) | 0x80_0000);
            let below = if p >> 47 != 0 { 24 } else { 23 };
            ties += u32::from(p & ((1 << below) - 1) == 1 << (below - 1));
            if ex.abs_diff(ey) <= 29 && sum_is_tie(a, b) {
                sum_ties += 1;
            }
        }
    }
    let _ = writeln!(
        out,
        "NOTE thumb_arithmetic_exact: {} edge pairs, {THUMB_PAIRS} random pairs: {tiny} subnormal or zero results, {huge} overflows, {ties} product ties, {sum_ties} sum ties, {zeros} exact cancellations, {cancelled} sums losing over 8 bits",
        edges.len() * edges.len()
    );
    if [tiny, huge, ties, sum_ties, zeros, cancelled].contains(&0) {
        let mut d = scenario::Detail::new();
        let _ = write!(d, "a class of result was not reached");
        return Err(d);
    }
    Ok(())
}

/// An operand pair of normals whose exponents differ by less than 28 (and random
/// signs and significands): sums that cancel and round.
fn nearby_exponents(next: &mut impl FnMut() -> u32) -> (u32, u32) {
    let x = next();
    let y = (x & 0xff80_0000).wrapping_sub((next() % 28) << 23);
    (x, y ^ (next() & 0x807f_ffff))
}

/// An operand pair whose significands have few bits set: exact results and ties.
fn few_bits(next: &mut impl FnMut() -> u32) -> (u32, u32) {
    (
        (next() & 0xffc0_0000) | (next() & 7),
        (next() & 0xffc0_0000) | ((next() & 3) << 20),
    )
}

/// Operand pairs [`soft_f32_exact`] compares (random bit patterns, normals of nearby
/// exponents, where sums cancel and round, and significands of few bits, where
/// results are exact or ties).
const SOFT_F32_PAIRS: u32 = 100_000;

/// Marsaglia's xorshift32 from `seed` (not 0): the operands' generator, the same on
/// every run.
fn xorshift32(seed: u32) -> impl FnMut() -> u32 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        state
    }
}

/// The tick's integer f32 arithmetic (`soft_f32`) against compiler-builtins' on this
/// core, bit for bit: the host tests compare it with the hardware on millions of
/// operands; this checks the code as compiled for thumbv6m.
#[inline(never)]
fn soft_f32_exact() -> scenario::Outcome {
    let mut next = xorshift32(0x2545_f491);
    let same = |x: f32, y: f32| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
    for k in 0..SOFT_F32_PAIRS {
        let (x, y) = match k % 3 {
            0 => (next(), next()),
            1 => nearby_exponents(&mut next),
            // Significands with few bits set: exact results and ties.
            _ => few_bits(&mut next),
        };
        let (a, b) = (black_box(f32::from_bits(x)), black_box(f32::from_bits(y)));
        let ok = same(soft_f32::mul(a, b), black_box(a) * black_box(b))
            && same(soft_f32::add(a, b), black_box(a) + black_box(b))
            && same(soft_f32::sub(a, b), black_box(a) - black_box(b))
            && same(soft_f32::half(a), black_box(a) * black_box(0.5))
            && soft_f32::lt(a, b) == (black_box(a) < black_box(b))
            && soft_f32::le(a, b) == (black_box(a) <= black_box(b))
            && soft_f32::is_nan(a) == black_box(a).is_nan();
        let v = (x as i32) >> (y % 32);
        if !ok || soft_f32::from_i32(v).to_bits() != (black_box(v) as f32).to_bits() {
            let mut d = scenario::Detail::new();
            let _ = write!(d, "{x:#010x} and {y:#010x} differ from compiler-builtins");
            return Err(d);
        }
    }
    Ok(())
}

#[inline(never)]
fn trip(which: usize, stepper: &mut Metered) -> scenario::Outcome {
    scenario::trip(fresh_run(), which, stepper)
}

#[inline(never)]
fn watchdog(stepper: &mut Metered) -> scenario::Outcome {
    scenario::watchdog(fresh_run(), stepper)
}

#[inline(never)]
fn reverse_motion(stepper: &mut Metered) -> scenario::Outcome {
    scenario::reverse_motion(fresh_run(), stepper)
}

#[inline(never)]
fn link_burst(stepper: &mut Metered) -> scenario::Outcome {
    // SAFETY: the only reference to BURST.
    let burst = unsafe { &mut *addr_of_mut!(BURST) };
    scenario::link_burst(fresh_run(), stepper, burst)
}

#[inline(never)]
fn telemetry_encode() -> scenario::Outcome {
    let mut frame = [0u8; MAX_FRAME_LEN];
    scenario::telemetry_encode(&mut frame)
}

/// The full experiment's per-tick costs.
struct Experiment {
    outcome: scenario::Outcome,
    ticks: usize,
    stats: [KindStats; 4],
    worst: (u32, u32, TickKind),
    /// The tick number of `COSTS[0]`.
    first_tick: u32,
}

/// How many of the costliest ticks [`top_ticks`] names.
const TOP_TICKS: usize = 6;

/// Names the experiment's costliest ticks (tick number and instructions), costliest
/// first: where to look when the worst case moves.
fn top_ticks(costs: &[u16], first_tick: u32, out: &mut Out) {
    let mut top: [(u16, u32); TOP_TICKS] = [(0, 0); TOP_TICKS];
    for (i, &c) in costs.iter().enumerate() {
        if c > top[TOP_TICKS - 1].0 {
            let mut k = TOP_TICKS - 1;
            while k > 0 && top[k - 1].0 < c {
                top[k] = top[k - 1];
                k -= 1;
            }
            top[k] = (c, first_tick + i as u32);
        }
    }
    if cfg!(feature = "dump-costs") {
        for (i, &c) in costs.iter().enumerate() {
            let _ = writeln!(out, "TICKCOST {} {c}", first_tick + i as u32);
        }
    }
    let _ = write!(out, "COST_TOP");
    for (c, t) in top {
        let _ = write!(out, " tick {t} {c}");
    }
    let _ = writeln!(out);
}

/// The full experiment, every tick measured.
#[inline(never)]
fn experiment(stepper: &mut Metered, opts: &Options, out: &mut Out) -> Experiment {
    // SAFETY: the only reference to COSTS while it runs.
    let costs = unsafe { &mut *addr_of_mut!(COSTS) };
    let mut exp = Experiment {
        outcome: Ok(()),
        ticks: 0,
        stats: [KindStats::default(); 4],
        worst: (0, 0, TickKind::Plain),
        first_tick: 0,
    };
    let run = fresh_run();
    exp.outcome = scenario::experiment(run, opts, stepper, "Q", out, &mut |tick, cost, kind| {
        if exp.ticks == 0 {
            exp.first_tick = tick;
        }
        if let Some(slot) = costs.get_mut(exp.ticks) {
            *slot = cost.min(u32::from(u16::MAX)) as u16;
            exp.ticks += 1;
        }
        let s = &mut exp.stats[kind as usize];
        s.n += 1;
        s.sum += cost;
        s.max = s.max.max(cost);
        if cost > exp.worst.0 {
            exp.worst = (cost, tick, kind);
        }
    });
    exp
}

/// Worst case and median of the experiment's ticks against the budget.
#[inline(never)]
fn cost_report(exp: &Experiment, out: &mut Out) -> scenario::Outcome {
    // SAFETY: the experiment is over; the only reference to COSTS.
    let costs = unsafe { &mut *addr_of_mut!(COSTS) };
    let ticks = exp.ticks;
    let costs = &mut costs[..ticks];
    top_ticks(costs, exp.first_tick, out);
    costs.sort_unstable();
    let median = u32::from(costs.get(ticks / 2).copied().unwrap_or(0));
    let (worst_n, worst_tick, worst_kind) = exp.worst;
    for kind in TickKind::ALL {
        let s = exp.stats[kind as usize];
        let mean = s.sum.checked_div(s.n).unwrap_or(0);
        let _ = writeln!(
            out,
            "COST_KIND {} ticks {} mean {} max {}",
            kind.name(),
            s.n,
            mean,
            s.max
        );
    }
    let worst_us = us_x10(worst_n);
    let median_us = us_x10(median);
    let permille = |us_x10: u32| us_x10 * 100 / PERIOD_US;
    // One cycle per instruction: the least the board can take.
    let floor_x10 = worst_n * 10 / CLOCK_MHZ;
    let _ = writeln!(
        out,
        "COST ticks {} worst {} instructions (tick {}, {}) median {} instructions; CPI {}.{:02} at {} MHz: worst {} us = {} % of {} us, median {} us = {} %; budget {} %; at 1 cycle per instruction the worst would be {} %",
        ticks,
        worst_n,
        worst_tick,
        worst_kind.name(),
        median,
        CPI_X100 / 100,
        CPI_X100 % 100,
        CLOCK_MHZ,
        tenths(worst_us),
        tenths(permille(worst_us)),
        PERIOD_US,
        tenths(median_us),
        tenths(permille(median_us)),
        BUDGET_PERCENT,
        tenths(permille(floor_x10))
    );
    let budget_ok = ticks > 0 && worst_us * 100 <= BUDGET_PERCENT * PERIOD_US * 10;
    if budget_ok {
        Ok(())
    } else {
        let mut d = scenario::Detail::new();
        let _ = write!(
            d,
            "worst tick {} us over {} %",
            tenths(worst_us),
            BUDGET_PERCENT
        );
        Err(d)
    }
}

/// The deepest stack use of the whole run against the board's budget.
#[inline(never)]
fn stack_report(stepper: &mut Metered, out: &mut Out) -> scenario::Outcome {
    stepper.lowest = stepper.lowest.min(lowest_touched());
    let deepest = stack_top() - stepper.lowest;
    let (statics, source) = board_static();
    let margin = BOARD_RAM as isize - statics as isize - deepest as isize;
    let at_ceiling = BOARD_RAM as isize - BOARD_STATIC_MAX as isize - deepest as isize;
    let _ = writeln!(
        out,
        "STACK deepest {} B (the tick path {} B below {} B of harness frames); MKR1000 RAM {} B less {} B static ({}) less the stack leaves {} B (at least {}); at size-check's {} B static ceiling it would leave {} B; emulator stack {} B",
        deepest,
        stepper.tick_depth,
        stepper.base,
        BOARD_RAM,
        statics,
        source,
        margin,
        STACK_MARGIN_MIN,
        BOARD_STATIC_MAX,
        at_ceiling,
        stack_top() - stack_bottom()
    );
    if stepper.lowest <= stack_bottom() {
        // The paint's last word was overwritten: the stack ran into the statics and
        // its depth (and whatever it overwrote) is unknown.
        let mut d = scenario::Detail::new();
        let _ = write!(
            d,
            "the stack reached the end of the statics: deeper than the emulator's {} B",
            stack_top() - stack_bottom()
        );
        Err(d)
    } else if margin >= STACK_MARGIN_MIN as isize {
        Ok(())
    } else {
        let mut d = scenario::Detail::new();
        let _ = write!(d, "margin {margin} B under {STACK_MARGIN_MIN} B");
        Err(d)
    }
}

#[entry]
fn main() -> ! {
    paint();
    let mut out = Out {
        host: hio::hstdout().ok(),
        line: heapless::String::new(),
    };
    let mut cp = cortex_m::Peripherals::take().unwrap();
    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(SYST_MASK);
    cp.SYST.clear_current();
    cp.SYST.enable_counter();

    let mut tally = Tally {
        passed: 0,
        failed: 0,
    };
    let _ = writeln!(
        out,
        "hopbench target tests: hopbench-firmware {} on an emulated Cortex-M0",
        env!("CARGO_PKG_VERSION")
    );
    let (cal, cal_ok) = calibrate(&mut out);
    let verdict = if cal_ok {
        Ok(())
    } else {
        Err(scenario::Detail::try_from("the known loop measured wrong").unwrap_or_default())
    };
    tally.report(&mut out, "calibration", &verdict);

    let mut stepper = Metered {
        cal,
        lowest: usize::MAX,
        tick_depth: 0,
        base: 0,
    };
    let opts = Options {
        broken_gain: cfg!(feature = "broken-gain"),
    };
    if opts.broken_gain {
        let _ = writeln!(
            out,
            "NOTE built with broken-gain: the speed gain has the wrong sign"
        );
    }

    let exp = experiment(&mut stepper, &opts, &mut out);
    tally.report(&mut out, "experiment", &exp.outcome);

    other_scenarios(&mut stepper, &mut tally, &mut out);

    components(&cal, &mut out);

    let verdict = cost_report(&exp, &mut out);
    tally.report(&mut out, "tick_budget", &verdict);

    let verdict = stack_report(&mut stepper, &mut out);
    tally.report(&mut out, "stack_margin", &verdict);

    let _ = writeln!(
        out,
        "TARGET {} passed, {} failed",
        tally.passed, tally.failed
    );
    debug::exit(if tally.failed == 0 {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    loop {
        cortex_m::asm::bkpt();
    }
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    let mut out = Out {
        host: hio::hstdout().ok(),
        line: heapless::String::new(),
    };
    let _ = writeln!(out, "PANIC {info}");
    debug::exit(debug::EXIT_FAILURE);
    loop {
        cortex_m::asm::bkpt();
    }
}
