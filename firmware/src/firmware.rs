//! The [`Firmware`]: profile, controller, safety and link behind one `tick()` and one
//! `receive()`, without allocation and without panicking on any input.

use heapless::String;
use hopbench_protocol::{
    Config, Decoded, Event, EventKind, FaultCode, FeedResult, HelloAck, HostMessage, LinkCounters,
    NackReason, Phase, Sample, Stage, Status, PROTOCOL_VERSION, SCHEMA_FINGERPRINT,
    VERSION_STR_MAX,
};

use crate::hardware::{CurrentSensor, Encoder, MotorDriver, Transmit};
use crate::link::{Link, Outgoing, CONFIGURE_WORK, RX_WORK_PER_TICK, STAGED_REPLY_WORK};
use crate::params::{validate_config, DeviceParams};
use crate::profile::{validate_brake, validate_open_loop, validate_spin_up, Events};
use crate::queues::{ByteSource, RECEIVE_CHUNK};
use crate::safety::SafetyLimits;
use crate::step::{control_into, Core, Inputs, StepContext};
use crate::tick_timing::{TickClock, TickMonitor, TickTiming};
use crate::watchdog::Watchdog;

/// The flywheel controller; see the crate docs.
#[derive(Debug, Clone)]
pub struct Firmware {
    params: DeviceParams,
    ctx: StepContext,
    configured: bool,
    core: Core,
    link: Link,
    ticks: u64,
    /// `ticks` times the sample time, µs, kept as a sum so that the tick needs no
    /// 64-bit multiply.
    time_us: u64,
    timing: TickMonitor,
    /// Ticks until the next telemetry sample (taken on the ticks whose number is a
    /// multiple of the decimation): a countdown, so the tick needs no 64-bit division.
    until_sample: u16,
}

/// Ticks from the tick after `ticks` to the next one whose number is a multiple of
/// `decimation` (0 taken as 1). In 32 bits while the tick count fits them (24 days at
/// 2 kHz): a 64-bit remainder costs the M0 about 300 instructions, a 32-bit one a
/// fraction of that.
fn ticks_to_multiple(ticks: u64, decimation: u16) -> u16 {
    let d = u32::from(decimation.max(1));
    let r = match u32::try_from(ticks) {
        Ok(t) => t % d,
        Err(_) => (ticks % u64::from(d)) as u32,
    };
    if r == 0 {
        0
    } else {
        (d - r) as u16
    }
}

/// [`HostMessage::EmergencyStop`]'s variant index in postcard (the first byte of its
/// message; the tests compare with postcard's).
pub const EMERGENCY_STOP_TAG: u8 = 6;

fn truncated(s: &str) -> String<VERSION_STR_MAX> {
    let mut out = String::new();
    for ch in s.chars() {
        if out.push(ch).is_err() {
            break;
        }
    }
    out
}

impl Firmware {
    /// A controller in Idle with `params.default_config` in force (not yet
    /// "configured": a SpinUp needs a Configure first).
    pub fn new(params: DeviceParams) -> Self {
        let ts_s = params.sample_time_s();
        let config = params.default_config;
        let core = Core::new(
            params.counts_per_rev,
            ts_s,
            Watchdog::new(config.watchdog_timeout_ms, params.sample_time_us),
        );
        let resolution = core.estimator.resolution_rad_s();
        let safety = SafetyLimits::new(&params.limits, params.counts_per_rev, ts_s, resolution);
        let ctx = StepContext::new(config, params.limits, ts_s, safety);
        let timing = TickMonitor::new(params.sample_time_us);
        Self {
            params,
            ctx,
            configured: false,
            core,
            link: Link::new(),
            ticks: 0,
            time_us: 0,
            timing,
            until_sample: 0,
        }
    }

    /// The device parameters it was built with.
    pub fn params(&self) -> &DeviceParams {
        &self.params
    }

    /// The configuration in force.
    pub fn config(&self) -> &Config {
        &self.ctx.config
    }

    /// Whether a Configure has been accepted.
    pub fn configured(&self) -> bool {
        self.configured
    }

    /// Current phase of the profile state machine.
    pub fn phase(&self) -> Phase {
        self.core.profile.phase()
    }

    /// Device time, microseconds: ticks run times the sample time.
    pub fn time_us(&self) -> u64 {
        self.time_us
    }

    /// Ticks run since start.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Link counters (as reported in Status).
    pub fn counters(&self) -> &LinkCounters {
        self.link.counters()
    }

    /// Tick overruns and the longest tick measured by [`Firmware::end_tick`].
    pub fn tick_timing(&self) -> &TickMonitor {
        &self.timing
    }

    /// Measures the tick just run with the control period's timer (call it after
    /// [`Firmware::tick`], last thing in the tick interrupt): counts an overrun when
    /// the tick ran into the next period and keeps the longest tick, both reported in
    /// `Status.link`. Without it (the mock, host tests) both stay 0.
    pub fn end_tick(&mut self, clock: &mut impl TickClock) -> TickTiming {
        let timing = self.timing.end_tick(clock);
        self.link
            .set_tick_figures(self.timing.overruns(), self.timing.longest_tick_us());
        timing
    }

    /// Replies or events lost because the pending queue overflowed (not on the wire).
    pub fn messages_dropped(&self) -> u32 {
        self.link.messages_dropped()
    }

    /// Requests refused with `Nack(Busy)` because too many replies were waiting for
    /// the transmitter (see [`crate::link::REPLIES_WAITING_MAX`]).
    pub fn requests_refused(&self) -> u32 {
        self.link.requests_refused()
    }

    /// Latched faults, one `FaultCode::bit` each.
    pub fn latched_faults(&self) -> u16 {
        self.core.latched_faults
    }

    /// Latest estimated speed, rad/s.
    pub fn speed_rad_s(&self) -> f32 {
        self.core.estimate.speed_rad_s
    }

    /// Current speed reference, rad/s.
    pub fn reference_rad_s(&self) -> f32 {
        self.core.profile.reference()
    }

    /// Speed estimator resolution, rad/s (one count over the window).
    pub fn speed_resolution_rad_s(&self) -> f32 {
        self.core.estimator.resolution_rad_s()
    }

    fn index(&self) -> u32 {
        self.ticks as u32
    }

    /// Ticks from the next tick to the next one whose number is a multiple of the
    /// decimation in force.
    fn ticks_to_next_sample(&self) -> u16 {
        ticks_to_multiple(self.ticks, self.ctx.config.telemetry_decimation)
    }

    fn status(&self, seq: u32) -> Status {
        Status {
            seq,
            phase: self.phase(),
            latched_faults: self.core.latched_faults,
            configured: self.configured,
            time_us: self.time_us(),
            link: *self.link.counters(),
        }
    }

    fn emit(&mut self, events: &Events, tx: &mut impl Transmit) {
        if events.is_empty() {
            return;
        }
        // Samples taken before the events go first.
        self.link.close_batch(tx);
        self.queue_events(events);
    }

    /// Queues `events`, stamped with this tick.
    fn queue_events(&mut self, events: &Events) {
        let (time_us, index) = (self.time_us(), self.index());
        for &kind in events {
            self.link.queue(Outgoing::Event(Event {
                time_us,
                index,
                kind,
            }));
        }
    }

    /// Spreads the link's work over ticks (see [`Link::spread_work`]), for a device
    /// whose tick has a time budget (the board): the received bytes are decoded by
    /// the ticks, a bounded share each ([`Firmware::receive`]), each request carried
    /// out as the first stage of the tick after its checks (an EmergencyStop at
    /// once), and the replies and events go out one frame per tick (a long reply over
    /// two), from the tick after, in the same order. Off by default: every request is
    /// decoded, carried out and answered in [`Firmware::receive`] itself.
    pub fn spread_link_work(&mut self, on: bool) {
        self.link.spread_work(on);
    }

    /// [`Firmware::receive`] of at most `max` bytes taken from `rx` (the board's
    /// receive queue), answering through `tx`; returns how many. When the link's work
    /// is spread they go from the queue straight into the link's buffer, one copy,
    /// never more than [`Firmware::receive_room`]: the rest waits in the queue, as
    /// what `max` bounds does, for a later tick.
    pub fn receive_from(
        &mut self,
        rx: &mut impl ByteSource,
        max: usize,
        tx: &mut impl Transmit,
    ) -> usize {
        if rx.is_empty() {
            // The tick's usual case.
            return 0;
        }
        if self.link.spreads_work() {
            return self
                .link
                .buffer_received_from(max, |room| rx.pop_into(room));
        }
        let mut handed = 0;
        let mut buf = [0u8; RECEIVE_CHUNK];
        while handed < max {
            let want = (max - handed).min(RECEIVE_CHUNK);
            let n = rx.pop_into(&mut buf[..want]);
            if n == 0 {
                break;
            }
            self.receive(&buf[..n], tx);
            handed += n;
        }
        handed
    }

    /// Feed bytes received from the host (any chunking). Decodes frames, dispatches
    /// commands, answers each request (Ack/Nack/HelloAck/Pong/Status) through `tx`.
    /// Every valid frame feeds the watchdog.
    ///
    /// By default all of it happens here, every reply going out at once. When the
    /// link's work is spread ([`Firmware::spread_link_work`], the board) the bytes
    /// are only kept (at most [`Firmware::receive_room`]; the rest is dropped and
    /// counted) and the ticks decode them, [`RX_WORK_PER_TICK`] bytes of decoding
    /// work a tick at the start of each tick, before its inputs are read, a request
    /// carried out only as its tick's first stage: a short request (a Ping) is
    /// collected and checked in the tick after its bytes arrive and carried out in
    /// the next, an EmergencyStop at once (in the tick after its bytes arrive), a
    /// long one (a Configure) in about the third, and one behind others after them,
    /// in order; replies go out one a tick from the tick after. So an
    /// EmergencyStop's outputs are off at the next tick unless other requests' bytes
    /// wait before it (then a tick per [`RX_WORK_PER_TICK`] bytes of their decoding,
    /// or per request before it, later).
    pub fn receive(&mut self, bytes: &[u8], tx: &mut impl Transmit) {
        if self.link.spreads_work() {
            self.link.buffer_received(bytes);
            return;
        }
        let mut input = bytes;
        loop {
            match self.link.decoder.feed::<HostMessage>(input) {
                FeedResult::Consumed => break,
                FeedResult::Frame { frame, rest } => {
                    self.on_request(frame, tx);
                    input = rest;
                }
                FeedResult::Error { error, rest } => {
                    self.link.on_error(error);
                    input = rest;
                }
            }
        }
        self.link.flush_pending(tx);
    }

    /// Received bytes [`Firmware::receive`] can still keep when the link's work is
    /// spread (the board hands it no more: the rest waits in its own queue);
    /// unbounded otherwise.
    pub fn receive_room(&self) -> usize {
        if self.link.spreads_work() {
            self.link.rx_room()
        } else {
            usize::MAX
        }
    }

    /// Received bytes dropped because they exceeded [`Firmware::receive_room`].
    pub fn received_bytes_dropped(&self) -> u32 {
        self.link.rx_dropped()
    }

    /// Whether no complete frame waits for its decoding stages (the link's work spread: see
    /// [`hopbench_protocol::Stage`]); with no byte waiting either
    /// ([`Firmware::received_bytes_waiting`]), everything received was decoded.
    pub fn link_decoder_idle(&self) -> bool {
        self.link.decoder.stage() == Stage::Collecting
    }

    /// Received bytes still waiting for the ticks' decoding (the link's work spread).
    pub fn received_bytes_waiting(&self) -> usize {
        self.link.rx_waiting()
    }

    /// The tick's share of decoding the kept bytes (the link's work spread): stages
    /// of [`Link::decode_step`] while [`RX_WORK_PER_TICK`] allows; a checked request
    /// is carried out only as the tick's first stage (the next tick's, when this
    /// tick's stages checked it), an EmergencyStop at once.
    #[inline(never)]
    fn decode_received(&mut self, tx: &mut impl Transmit) {
        if self.link.rx_waiting() == 0 && self.link.decoder.stage() == Stage::Collecting {
            return;
        }
        // The tick's other link work comes out of the same share.
        let mut left = if self.link.completes_staged() {
            RX_WORK_PER_TICK - STAGED_REPLY_WORK
        } else {
            RX_WORK_PER_TICK
        };
        let mut first = true;
        while left > 0 {
            let cost = match self.link.decoder.stage() {
                Stage::Checked { len } => {
                    // A request is carried out as its tick's first stage, so that the
                    // stages before it and its dispatch never share a tick; an
                    // EmergencyStop does not wait for the next tick.
                    let urgent = self.link.decoder.checked_tag() == Some(EMERGENCY_STOP_TAG);
                    if !first && (len > left || !urgent) {
                        break;
                    }
                    match self.link.decoder.parse::<HostMessage>() {
                        Some(Ok(frame)) => {
                            let work = match frame.message {
                                HostMessage::Configure(_) => CONFIGURE_WORK,
                                _ => len.max(1),
                            };
                            self.on_request(frame, tx);
                            work
                        }
                        Some(Err(error)) => {
                            self.link.on_error(error);
                            len.max(1)
                        }
                        None => len.max(1),
                    }
                }
                _ => self.link.decode_step(left, first),
            };
            if cost == 0 {
                break;
            }
            first = false;
            left = left.saturating_sub(cost);
        }
    }

    /// Carries out one decoded request and queues its answer (see
    /// [`Firmware::receive`]).
    fn on_request(&mut self, frame: Decoded<HostMessage>, tx: &mut impl Transmit) {
        let spread = self.link.spreads_work();
        self.link.on_frame(frame.seq);
        self.core.watchdog.feed();
        self.link.note_request();
        // Earlier replies go first, making room; an EmergencyStop is carried out
        // however many wait.
        if !spread {
            self.link.flush_pending(tx);
        }
        if matches!(frame.message, HostMessage::EmergencyStop) {
            self.link.carried_out_while_busy(frame.seq);
        } else if self.link.refuse_if_busy(frame.seq) {
            return;
        }
        let mut events = Events::new();
        let reply = self.dispatch(frame.seq, frame.message, &mut events);
        if spread {
            // The samples before the events go first (the batch closes at the next
            // tick, before anything queued now is sent); before a reply alone the
            // batch may stay open.
            if events.is_empty() {
                self.link.settle_deferred(tx);
                self.link.flush_telemetry_when_clear(tx);
            } else {
                self.link.defer_close(tx);
            }
            self.link.queue(reply);
            self.queue_events(&events);
        } else {
            self.link.flush_telemetry(tx);
            self.link.queue(reply);
            self.emit(&events, tx);
        }
    }

    fn dispatch(&mut self, seq: u32, message: HostMessage, events: &mut Events) -> Outgoing {
        match self.command(seq, message, events) {
            Ok(reply) => reply,
            Err(reason) => Outgoing::Nack(seq, reason),
        }
    }

    fn command(
        &mut self,
        seq: u32,
        message: HostMessage,
        events: &mut Events,
    ) -> Result<Outgoing, NackReason> {
        let phase = self.phase();
        let faulted = phase == Phase::Fault;
        let speed = self.core.estimate.speed_rad_s;
        match message {
            HostMessage::Hello { protocol_version } => {
                if protocol_version != u16::from(PROTOCOL_VERSION) {
                    return Err(NackReason::VersionMismatch);
                }
                Ok(Outgoing::HelloAck(HelloAck {
                    seq,
                    protocol_version: u16::from(PROTOCOL_VERSION),
                    schema_fingerprint: SCHEMA_FINGERPRINT,
                    firmware_version: truncated(self.params.firmware_version),
                    build_id: truncated(self.params.build_id),
                    device_id: self.params.device_id,
                    sample_time_us: self.params.sample_time_us,
                    limits: self.params.limits,
                }))
            }
            HostMessage::Ping { nonce } => Ok(Outgoing::Pong(seq, nonce)),
            HostMessage::Heartbeat => Ok(Outgoing::Ack(seq)),
            HostMessage::GetStatus => Ok(Outgoing::Status(self.status(seq))),
            HostMessage::Configure(config) => {
                if faulted {
                    return Err(NackReason::Faulted);
                }
                if phase != Phase::Idle {
                    return Err(NackReason::InvalidInState);
                }
                validate_config(&config, &self.params)?;
                self.ctx =
                    StepContext::new(config, self.ctx.limits, self.ctx.ts_s, self.ctx.safety);
                self.core.integral_v = 0.0;
                self.until_sample = self.ticks_to_next_sample();
                self.configured = true;
                self.core.watchdog =
                    Watchdog::new(config.watchdog_timeout_ms, self.params.sample_time_us);
                Ok(Outgoing::Ack(seq))
            }
            HostMessage::SpinUp(spin) => {
                if faulted {
                    return Err(NackReason::Faulted);
                }
                if phase != Phase::Idle {
                    return Err(NackReason::InvalidInState);
                }
                if !self.configured {
                    return Err(NackReason::NotConfigured);
                }
                let c = &self.ctx.config;
                validate_spin_up(&spin, self.params.limits.max_speed_rad_s, c.max_speed_rad_s)?;
                let ts_s = self.ctx.ts_s;
                self.core.profile.start_spin_up(&spin, speed, ts_s, events);
                Ok(Outgoing::Ack(seq))
            }
            HostMessage::Brake(brake) => {
                if faulted {
                    return Err(NackReason::Faulted);
                }
                if phase != Phase::Hold {
                    return Err(NackReason::InvalidInState);
                }
                validate_brake(&brake)?;
                let ts_us = self.params.sample_time_us;
                self.core.profile.start_brake(&brake, ts_us, events);
                Ok(Outgoing::Ack(seq))
            }
            HostMessage::Stop => {
                if matches!(phase, Phase::SpinUp | Phase::Hold | Phase::Brake) {
                    self.core.profile.stop(speed, events);
                }
                self.core.profile.end_open_loop(events);
                Ok(Outgoing::Ack(seq))
            }
            HostMessage::OpenLoop(pulse) => {
                if faulted {
                    return Err(NackReason::Faulted);
                }
                if phase != Phase::Idle {
                    return Err(NackReason::InvalidInState);
                }
                if !self.configured {
                    return Err(NackReason::NotConfigured);
                }
                validate_open_loop(&pulse, self.ctx.config.max_voltage_v)?;
                let ts_us = self.params.sample_time_us;
                self.core.profile.start_open_loop(&pulse, ts_us, events);
                Ok(Outgoing::Ack(seq))
            }
            HostMessage::EmergencyStop => {
                self.core.latched_faults |= FaultCode::EmergencyStop.bit();
                if !faulted {
                    let _ = events.push(EventKind::Fault {
                        code: FaultCode::EmergencyStop,
                        value: 0.0,
                    });
                    self.core.profile.fault(events);
                }
                Ok(Outgoing::Ack(seq))
            }
            HostMessage::ClearFault => {
                if !faulted || !self.core.stopped() {
                    return Err(NackReason::InvalidInState);
                }
                self.core.latched_faults = 0;
                self.core.safety.reset();
                let _ = events.push(EventKind::FaultCleared);
                self.core.profile.clear_fault(events);
                Ok(Outgoing::Ack(seq))
            }
        }
    }

    /// One control period, in ODrive order: read inputs, estimate speed, checks,
    /// watchdog, disarm on fault, controller, outputs; then telemetry/events via `tx`
    /// (a full tx drops telemetry and counts it; never blocks).
    pub fn tick(
        &mut self,
        motor: &mut impl MotorDriver,
        encoder: &mut impl Encoder,
        current: &mut impl CurrentSensor,
        tx: &mut impl Transmit,
    ) {
        if self.link.spreads_work() {
            // The bytes received since: their decoding's share, requests carried out.
            self.decode_received(tx);
        }
        let inputs = Inputs {
            count: encoder.count(),
            current_a: current.current_a(),
        };
        let mut events = Events::new();
        let out = control_into(&mut self.core, &inputs, &self.ctx, &mut events);
        if out.enabled {
            motor.set_enabled(true);
            motor.set_voltage(out.voltage_v);
        } else {
            motor.set_voltage(0.0);
            motor.set_enabled(false);
        }
        // The outputs are written: the link's work follows.
        self.link.begin_tick(tx);
        self.emit(&events, tx);
        if self.link.spreads_work() {
            self.link.flush_one(tx);
        } else {
            self.link.flush_pending(tx);
        }
        let decimation = self.ctx.config.telemetry_decimation.max(1);
        if let Some(left) = self.until_sample.checked_sub(1) {
            self.until_sample = left;
        } else {
            self.until_sample = decimation - 1;
            let sample = Sample {
                index: self.index(),
                time_us: self.time_us(),
                speed_rad_s: self.core.estimate.speed_rad_s,
                current_a: inputs.current_a,
                voltage_v: out.voltage_v,
                reference_rad_s: self.core.profile.reference(),
                phase: self.phase(),
            };
            self.link.push_sample(sample, decimation, tx);
        }
        self.link.end_tick();
        self.ticks = self.ticks.wrapping_add(1);
        self.time_us = self
            .time_us
            .wrapping_add(u64::from(self.params.sample_time_us));
    }
}

#[cfg(test)]
mod tests {
    use super::{ticks_to_multiple, EMERGENCY_STOP_TAG};
    use hopbench_protocol::{encode_frame, Decoder, HostMessage, MAX_FRAME_LEN};

    /// The tag the tick's decode treats as urgent is the EmergencyStop's, and no other
    /// request's.
    #[test]
    fn the_emergency_stop_tag_is_its_variant_index() {
        let tag = |m: &HostMessage| {
            let mut frame = [0u8; MAX_FRAME_LEN];
            let n = encode_frame(300, m, &mut frame).unwrap();
            let mut d = Decoder::new();
            d.collect(&frame[..n]);
            d.check().unwrap();
            d.checked_tag()
        };
        assert_eq!(tag(&HostMessage::EmergencyStop), Some(EMERGENCY_STOP_TAG));
        for other in [
            HostMessage::Stop,
            HostMessage::Heartbeat,
            HostMessage::GetStatus,
            HostMessage::ClearFault,
            HostMessage::Ping { nonce: 6 },
        ] {
            assert_ne!(tag(&other), Some(EMERGENCY_STOP_TAG), "{other:?}");
        }
    }

    /// The 32-bit path and the 64-bit one give the 64-bit formula's countdown, on both
    /// sides of 2^32 ticks and for every kind of decimation.
    #[test]
    fn ticks_to_the_next_multiple_match_the_64_bit_remainder() {
        let edge = 1u64 << 32;
        let ticks = [
            0,
            1,
            2,
            99,
            1000,
            edge - 3,
            edge - 1,
            edge,
            edge + 1,
            edge + 7,
            u64::MAX,
        ];
        for t in ticks {
            for d in [0u16, 1, 2, 3, 10, 7919, u16::MAX] {
                let dd = u64::from(d.max(1));
                let want = ((dd - t % dd) % dd) as u16;
                assert_eq!(ticks_to_multiple(t, d), want, "tick {t}, decimation {d}");
            }
        }
    }
}
