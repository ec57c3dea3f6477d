//! What the board binary relies on from the library, tested on the host with fakes:
//! the safe-state sequence, the tick-overrun monitor, the hardware-watchdog feed rule,
//! the refused link-watchdog timeout of 0, quadrature decoding from the pins' state,
//! the 1200-baud touch, the bridge's duty counts and the queues between USB and tick.
mod common;

use common::*;
use hopbench_firmware::bootloader::{
    touch_requested, DOUBLE_TAP_ADDRESS, DOUBLE_TAP_MAGIC, TOUCH_BAUD,
};
use hopbench_firmware::hw_watchdog::FeedRule;
use hopbench_firmware::pwm::bridge_duty;
use hopbench_firmware::quadrature::{ab, QuadDecoder};
use hopbench_firmware::queues::{ByteQueue, Consumer};
use hopbench_firmware::safe_state::{
    apply, enter_safe_state, SafeStateOutputs, SafeStep, SAFE_STATE_SEQUENCE,
};
use hopbench_firmware::{Firmware, TickClock, TickMonitor, TickTiming, Transmit};
use hopbench_protocol::{
    frame::encode_frame_vec, Decoder, DeviceMessage, EventKind, HostMessage, NackReason, Phase,
};

// ---------------------------------------------------------------- safe state

/// A model of the bridge's pins and the PWM timer that logs every step.
#[derive(Debug, Default)]
struct FakeBridge {
    r_en: bool,
    l_en: bool,
    /// Pin driven by the timer (true) or a plain low output (false).
    rpwm_on_timer: bool,
    lpwm_on_timer: bool,
    timer_running: bool,
    log: Vec<SafeStep>,
}

impl FakeBridge {
    fn running() -> Self {
        Self {
            r_en: true,
            l_en: true,
            rpwm_on_timer: true,
            lpwm_on_timer: true,
            timer_running: true,
            log: Vec::new(),
        }
    }
    /// The bridge can drive the motor only with an enable high.
    fn can_drive(&self) -> bool {
        self.r_en || self.l_en
    }
}

impl SafeStateOutputs for FakeBridge {
    fn disable_bridge(&mut self) {
        self.r_en = false;
        self.l_en = false;
        self.log.push(SafeStep::DisableBridge);
    }
    fn pwm_pins_low(&mut self) {
        self.rpwm_on_timer = false;
        self.lpwm_on_timer = false;
        self.log.push(SafeStep::PwmPinsLow);
    }
    fn stop_pwm_timer(&mut self) {
        self.timer_running = false;
        self.log.push(SafeStep::StopPwmTimer);
    }
}

#[test]
fn safe_state_disables_the_bridge_first_then_the_pwm_pins_then_the_timer() {
    let mut b = FakeBridge::running();
    enter_safe_state(&mut b);
    assert_eq!(
        b.log,
        [
            SafeStep::DisableBridge,
            SafeStep::PwmPinsLow,
            SafeStep::StopPwmTimer
        ]
    );
    assert!(!b.can_drive());
    assert!(!b.rpwm_on_timer && !b.lpwm_on_timer && !b.timer_running);
}

#[test]
fn safe_state_is_off_after_its_first_step_and_idempotent() {
    // A second fault may interrupt the sequence after any step: the bridge must be
    // off from the first one on.
    for done in 1..=SAFE_STATE_SEQUENCE.len() {
        let mut b = FakeBridge::running();
        for &step in &SAFE_STATE_SEQUENCE[..done] {
            apply(&mut b, step);
        }
        assert!(!b.can_drive(), "still driving after {:?}", b.log);
    }
    // Entered twice (a fault inside the fault handler, or at boot and again later).
    let mut b = FakeBridge::running();
    enter_safe_state(&mut b);
    enter_safe_state(&mut b);
    assert!(!b.can_drive() && !b.timer_running);
    assert_eq!(b.log.len(), 2 * SAFE_STATE_SEQUENCE.len());
}

// ---------------------------------------------------------------- tick timing

/// A period timer scripted by the test: the count each read returns and the state of
/// the overflow flag before and after that read.
struct FakeTimer {
    /// (overflowed flag, elapsed µs) per read, in order.
    reads: Vec<(bool, u32)>,
    at: usize,
    flag: bool,
}

impl FakeTimer {
    /// A tick ending `elapsed_us` into its period, with no overflow.
    fn on_time(elapsed_us: u32) -> Self {
        Self::script(false, &[(false, elapsed_us)])
    }
    /// `flag` is the overflow flag at the first look; each entry of `reads` is the
    /// count returned and the flag from then on.
    fn script(flag: bool, reads: &[(bool, u32)]) -> Self {
        Self {
            reads: reads.to_vec(),
            at: 0,
            flag,
        }
    }
}

impl TickClock for FakeTimer {
    fn elapsed_us(&mut self) -> u32 {
        let (flag, count) = self.reads[self.at.min(self.reads.len() - 1)];
        self.at += 1;
        self.flag = flag;
        count
    }
    fn overflowed(&mut self) -> bool {
        self.flag
    }
}

#[test]
fn a_tick_within_its_period_is_measured_and_not_an_overrun() {
    let mut m = TickMonitor::new(500);
    let t = m.end_tick(&mut FakeTimer::on_time(120));
    assert_eq!(
        t,
        TickTiming {
            duration_us: 120,
            overran: false
        }
    );
    m.end_tick(&mut FakeTimer::on_time(80));
    assert_eq!((m.overruns(), m.longest_tick_us()), (0, 120));
}

#[test]
fn a_tick_that_ran_into_the_next_period_counts_and_measures_past_the_wrap() {
    let mut m = TickMonitor::new(500);
    // The timer had already wrapped when the tick ended: 30 µs into the next period.
    let t = m.end_tick(&mut FakeTimer::script(true, &[(true, 30)]));
    assert_eq!(
        t,
        TickTiming {
            duration_us: 530,
            overran: true
        }
    );
    m.end_tick(&mut FakeTimer::on_time(200));
    assert_eq!((m.overruns(), m.longest_tick_us()), (1, 530));
}

#[test]
fn an_overflow_between_the_flag_and_the_count_rereads_the_count() {
    // The first count (499) was read just before the wrap, the flag is set right
    // after it; the count read again (2) is from after the wrap: 502 µs, not 999 or 2.
    let mut m = TickMonitor::new(500);
    let mut clock = FakeTimer::script(false, &[(true, 499), (true, 2)]);
    let t = m.end_tick(&mut clock);
    assert_eq!(
        t,
        TickTiming {
            duration_us: 502,
            overran: true
        }
    );
    assert_eq!(clock.at, 2, "the count was read twice");
    assert_eq!(m.overruns(), 1);
}

#[test]
fn overruns_and_the_longest_tick_reach_the_status_reply() {
    let mut b = Bench::new();
    let status = |b: &mut Bench| match b.send(HostMessage::GetStatus) {
        DeviceMessage::Status(s) => s.link,
        m => panic!("{m:?}"),
    };
    b.tick();
    let before = status(&mut b);
    assert_eq!((before.tick_overruns, before.longest_tick_us), (0, 0));
    for (i, (flag, elapsed)) in [(false, 150), (true, 40), (false, 90), (true, 10)]
        .into_iter()
        .enumerate()
    {
        b.tick();
        let t =
            b.fw.end_tick(&mut FakeTimer::script(flag, &[(flag, elapsed)]));
        assert_eq!(t.overran, flag, "tick {i}");
    }
    let after = status(&mut b);
    assert_eq!(after.tick_overruns, 2);
    assert_eq!(after.longest_tick_us, 540);
    assert_eq!(b.fw.counters().longest_tick_us, 540);
    assert_eq!(b.fw.tick_timing().overruns(), 2);
}

// ---------------------------------------------------------------- hardware watchdog

#[test]
fn the_watchdog_is_fed_only_when_the_tick_counter_advanced() {
    let mut rule = FeedRule::new(5);
    assert!(!rule.should_feed(5), "no tick since arming");
    assert!(rule.should_feed(6));
    assert!(!rule.should_feed(6), "the same count twice feeds once");
    assert!(rule.should_feed(9), "several ticks at once");
    assert_eq!(rule.last_fed_at(), 9);
    let mut wrap = FeedRule::new(u32::MAX);
    assert!(wrap.should_feed(0), "the counter wraps");
}

/// A main loop that feeds a 32 ms watchdog through the rule, looking every 0.1 ms,
/// with the tick (every 0.5 ms) stopping at `stop_ms`: returns when the watchdog
/// fired, ms, or None within `run_ms`.
fn watchdog_fires_at(stop_ms: Option<u32>, run_ms: u32) -> Option<f64> {
    const STEP_US: u32 = 100;
    const TIMEOUT_US: u32 = 32_000;
    let mut ticks = 0u32;
    let mut rule = FeedRule::new(ticks);
    let mut since_feed_us = 0;
    for t in (0..run_ms * 1000).step_by(STEP_US as usize) {
        let tick_alive = stop_ms.is_none_or(|s| t < s * 1000);
        if tick_alive && t % 500 == 0 {
            ticks = ticks.wrapping_add(1);
        }
        if rule.should_feed(ticks) {
            since_feed_us = 0;
        } else {
            since_feed_us += STEP_US;
        }
        if since_feed_us >= TIMEOUT_US {
            return Some(f64::from(t) / 1000.0);
        }
    }
    None
}

#[test]
fn a_stopped_tick_ends_in_a_watchdog_reset_a_running_one_never() {
    assert_eq!(watchdog_fires_at(None, 2_000), None);
    // The last tick runs at 99.5 ms and is fed at once: 32 ms later the WDT fires.
    let fired = watchdog_fires_at(Some(100), 2_000).expect("the watchdog fires");
    assert_eq!(fired, 131.5);
}

// ---------------------------------------------------------------- link watchdog

#[test]
fn configure_refuses_a_link_watchdog_timeout_of_0() {
    let mut b = Bench::new();
    let mut c = b.default_config();
    c.watchdog_timeout_ms = 0;
    let r = b.send(HostMessage::Configure(c));
    assert!(
        matches!(
            r,
            DeviceMessage::Nack {
                reason: NackReason::BadParameter,
                ..
            }
        ),
        "{r:?}"
    );
    assert!(!b.fw.configured(), "a refused Configure changes nothing");
    assert_eq!(b.fw.config().watchdog_timeout_ms, 500);
    c.watchdog_timeout_ms = 1;
    b.configure(c);
    assert_eq!(b.fw.config().watchdog_timeout_ms, 1);
}

#[test]
fn the_refused_configure_leaves_the_previous_watchdog_running() {
    let mut b = Bench::new();
    let mut c = b.default_config();
    c.watchdog_timeout_ms = 20; // 40 ticks
    b.configure(c);
    c.watchdog_timeout_ms = 0;
    let r = b.send(HostMessage::Configure(c));
    assert!(matches!(r, DeviceMessage::Nack { .. }), "{r:?}");
    b.send(spin(120.0, 2000.0));
    b.ticks(39);
    assert_eq!(b.fw.phase(), Phase::SpinUp);
    b.tick();
    assert_eq!(b.fw.phase(), Phase::Stopping, "the 20 ms watchdog expired");
    assert!(b.events().contains(&EventKind::WatchdogExpired));
}

// ---------------------------------------------------------------- quadrature

#[test]
fn quadrature_counts_four_per_cycle_both_ways() {
    let forward = [
        ab(false, true),
        ab(true, true),
        ab(true, false),
        ab(false, false),
    ];
    let mut d = QuadDecoder::new(ab(false, false));
    for _ in 0..3 {
        for s in forward {
            assert_eq!(d.update(s), 1);
        }
    }
    assert_eq!(d.count(), 12);
    let backward = [
        ab(true, false),
        ab(true, true),
        ab(false, true),
        ab(false, false),
    ];
    for _ in 0..5 {
        for s in backward {
            assert_eq!(d.update(s), -1);
        }
    }
    assert_eq!((d.count(), d.illegal()), (-8, 0));
    // Repeated states (a bounce seen as no change) count nothing.
    let s = d.state();
    assert_eq!(d.update(s), 0);
    assert_eq!(d.count(), -8);
}

#[test]
fn quadrature_starts_from_the_pins_state() {
    // The pins read 11 at start, then B falls (10): a forward step.
    let mut d = QuadDecoder::new(ab(true, true));
    assert_eq!(d.update(ab(true, false)), 1);
    assert_eq!((d.count(), d.illegal()), (1, 0));
    // Assuming 00 instead would take the same edge as a backward step.
    let mut wrong = QuadDecoder::new(ab(false, false));
    assert_eq!(wrong.update(ab(true, false)), -1);
}

#[test]
fn a_two_channel_change_is_counted_as_lost_edges_not_as_motion() {
    let mut d = QuadDecoder::new(ab(false, false));
    assert_eq!(d.update(ab(true, true)), 0);
    assert_eq!(d.update(ab(false, false)), 0);
    assert_eq!(d.update(ab(true, false)), -1, "decoding goes on from 00");
    assert_eq!(d.update(ab(false, true)), 0);
    assert_eq!((d.count(), d.illegal()), (-1, 3));
}

// ---------------------------------------------------------------- bootloader

#[test]
fn only_a_closed_port_at_1200_baud_asks_for_the_bootloader() {
    assert!(touch_requested(TOUCH_BAUD, false));
    assert!(!touch_requested(1200, true), "open at 1200: not yet");
    assert!(!touch_requested(9600, false), "closed at another rate");
    assert!(!touch_requested(115_200, true));
    // The magic word is the last word of the SAMD21G18's 32 KiB RAM, which the
    // board's linker script keeps out of its stack.
    assert_eq!(DOUBLE_TAP_ADDRESS, 0x2000_0000 + 32 * 1024 - 4);
    assert_eq!(DOUBLE_TAP_MAGIC, 0x0773_8135);
}

// ---------------------------------------------------------------- PWM

#[test]
fn duty_is_the_voltage_over_the_supply_rounded_to_the_nearest_step() {
    assert_eq!(bridge_duty(12.0, 24.0, 2400), (1200, 0));
    assert_eq!(bridge_duty(-6.0, 24.0, 2400), (0, 600));
    assert_eq!(bridge_duty(0.0, 24.0, 2400), (0, 0));
    // One step is 10 mV at 24 V: 14 mV rounds to one step, 16 mV to two.
    assert_eq!(bridge_duty(0.014, 24.0, 2400), (1, 0));
    assert_eq!(bridge_duty(0.016, 24.0, 2400), (2, 0));
    assert_eq!(bridge_duty(-0.004, 24.0, 2400), (0, 0));
}

#[test]
fn duty_saturates_at_full_and_is_off_for_anything_not_a_number() {
    assert_eq!(bridge_duty(100.0, 24.0, 2400), (2400, 0));
    assert_eq!(bridge_duty(-24.0, 24.0, 2400), (0, 2400));
    assert_eq!(bridge_duty(f32::NAN, 24.0, 2400), (0, 0));
    assert_eq!(bridge_duty(f32::INFINITY, 24.0, 2400), (0, 0));
    assert_eq!(bridge_duty(f32::NEG_INFINITY, 24.0, 2400), (0, 0));
    // A broken supply figure never means full duty.
    assert_eq!(bridge_duty(12.0, 0.0, 2400), (0, 0));
    assert_eq!(bridge_duty(12.0, -24.0, 2400), (0, 0));
    assert_eq!(bridge_duty(12.0, f32::NAN, 2400), (0, 0));
}

// ---------------------------------------------------------------- queues

/// As the tick's transmitter, a queue takes a frame whole or not at all, after at most
/// three `0x00` fillers (which the decoder skips), and says it has room only for what
/// fits with them.
#[test]
fn a_queue_takes_whole_frames_or_nothing() {
    let mut q: ByteQueue<32> = ByteQueue::new();
    let (mut tx, mut cons) = q.split();
    assert_eq!(tx.free(), 29, "room kept for the longest filler");
    let a = [1u8; 10];
    assert!(tx.send(&a));
    let used = 32 - tx.room();
    assert!((10..=13).contains(&used), "{used}");
    assert!(!tx.send(&[2; 25]), "25 bytes and a filler do not fit");
    assert_eq!(32 - tx.room(), used, "a refused frame writes nothing");
    let b = [3u8; 7];
    assert!(tx.send(&b[1..]), "from an odd address");
    let mut got = [0u8; 64];
    let n = cons.pop_into(&mut got);
    let frames: Vec<&[u8]> = got[..n]
        .split(|&x| x == 0)
        .filter(|f| !f.is_empty())
        .collect();
    assert_eq!(frames, [&a[..], &b[1..]]);
    assert!(n - 16 <= 6, "{} fillers", n - 16);
    assert_eq!(cons.pop_into(&mut got), 0);
    // The replies decode as if no filler were there.
    let mut q: ByteQueue<256> = ByteQueue::new();
    let (mut tx, mut cons) = q.split();
    for nonce in 0..5u32 {
        let frame = encode_frame_vec(nonce, &DeviceMessage::Pong { seq: nonce, nonce }).unwrap();
        // From every place in a word.
        let off = nonce as usize % 4;
        let mut src = vec![0u8; off + frame.len()];
        src[off..].copy_from_slice(&frame);
        assert!(tx.send(&src[off..]));
    }
    let mut decoder = Decoder::new();
    let replies = drain_replies(&mut cons, &mut decoder);
    assert_eq!(replies.len(), 5, "{replies:?}");
}

/// The producer and the consumer on two threads, as the tick and the USB interrupt:
/// every byte arrives once, in order, whatever the interleaving.
#[test]
fn a_byte_queue_between_two_threads_loses_and_reorders_nothing() {
    let q: &'static mut ByteQueue<64> = Box::leak(Box::new(ByteQueue::new()));
    let (mut prod, mut cons) = q.split();
    const TOTAL: usize = 200_000;
    std::thread::scope(|s| {
        s.spawn(move || {
            let mut sent = 0usize;
            while sent < TOTAL {
                let n = (sent % 23 + 1).min(TOTAL - sent);
                let frame: Vec<u8> = (sent..sent + n).map(|k| (k % 251) as u8).collect();
                if prod.push(&frame) {
                    sent += n;
                } else {
                    std::thread::yield_now();
                }
            }
        });
        let mut got = 0usize;
        let mut buf = [0u8; 17];
        while got < TOTAL {
            let n = cons.pop_into(&mut buf);
            for &b in &buf[..n] {
                assert_eq!(b, (got % 251) as u8, "byte {got}");
                got += 1;
            }
            if n == 0 {
                std::thread::yield_now();
            }
        }
        assert_eq!(cons.pop_into(&mut buf), 0);
    });
}

/// Frames the device sent into a queue, decoded.
fn drain_replies<const N: usize>(
    cons: &mut Consumer<'_, N>,
    decoder: &mut Decoder,
) -> Vec<DeviceMessage> {
    let mut bytes = vec![0u8; N];
    let n = cons.pop_into(&mut bytes);
    bytes.truncate(n);
    let mut out = Vec::new();
    decoder.feed_all::<DeviceMessage>(&bytes, |r| out.push(r.expect("a good frame").message));
    out
}

#[test]
fn queued_bytes_reach_the_firmware_within_the_bound_and_the_rest_waits() {
    let mut fw = Firmware::new(hopbench_firmware::DeviceParams::mkr1000_default());
    let mut rx_q: ByteQueue<512> = ByteQueue::new();
    let (mut rx_prod, mut rx_cons) = rx_q.split();
    let mut tx_q: ByteQueue<2048> = ByteQueue::new();
    let (mut tx_prod, mut tx_cons) = tx_q.split();
    // Ten Pings, 100 bytes or so in all, as the USB interrupt would queue them.
    let mut sent = 0;
    for nonce in 0..10 {
        let frame = encode_frame_vec(nonce, &HostMessage::Ping { nonce }).unwrap();
        assert!(rx_prod.push(&frame));
        sent += frame.len();
    }
    let handed = fw.receive_from(&mut rx_cons, 40, &mut tx_prod);
    assert_eq!(handed, 40, "at most the bound per call");
    assert_eq!(rx_cons.len(), sent - 40, "the rest waits in the queue");
    let mut decoder = Decoder::new();
    let first = drain_replies(&mut tx_cons, &mut decoder);
    assert!(!first.is_empty() && first.len() < 10, "{first:?}");
    let rest = fw.receive_from(&mut rx_cons, 1000, &mut tx_prod);
    assert_eq!(rest, sent - 40);
    assert_eq!(fw.receive_from(&mut rx_cons, 1000, &mut tx_prod), 0);
    let all: Vec<DeviceMessage> = first
        .into_iter()
        .chain(drain_replies(&mut tx_cons, &mut decoder))
        .collect();
    let nonces: Vec<u32> = all
        .iter()
        .map(|m| match m {
            DeviceMessage::Pong { nonce, .. } => *nonce,
            m => panic!("{m:?}"),
        })
        .collect();
    assert_eq!(
        nonces,
        (0..10).collect::<Vec<_>>(),
        "every Ping answered once, in order"
    );
    assert_eq!(fw.counters().frames_received, 10);
    assert_eq!(
        fw.counters().rejected(),
        0,
        "frames split across calls still decode"
    );
}
