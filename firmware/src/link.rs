//! The device's end of the link: receive counters, the queue of replies and events,
//! and telemetry batching.
//!
//! Replies and events wait in a queue of [`PENDING_MAX`] messages and are retried
//! every tick until the transmitter has room; they are never dropped unless that
//! queue overflows (counted by [`Link::messages_dropped`]). At most
//! [`REPLIES_WAITING_MAX`] of them are replies (the rest is kept for events): a
//! request that arrives while that many replies wait is not carried out but counted
//! ([`Link::requests_refused`]) and answered `Nack(Busy)` once the replies before it
//! are out ([`Link::refuse_if_busy`]), so every request gets exactly one answer. Telemetry samples are
//! batched, up to [`TELEMETRY_BATCH_MAX`] per frame; a batch is sent when it is full,
//! when the next sample would make it span more than [`TELEMETRY_FLUSH_TICKS`] ticks,
//! and before every event (so a phase change and the samples stay in order). A batch
//! that does not fit the transmitter, or that would overtake a waiting reply or event,
//! is dropped and its samples are counted in `telemetry_dropped`: the control loop
//! never waits for the link. Every frame sent carries the next device sequence number.
//!
//! A device whose tick has a time budget spreads this work over ticks
//! ([`Link::spread_work`]): the received bytes wait in a buffer and the ticks decode
//! them in stages, a bounded share each ([`RX_WORK_PER_TICK`]: a long command's decode
//! takes about three ticks, a short one's one); replies and events then go out one
//! frame a tick, from the tick after the request, and a batch due behind them waits
//! (until full) instead of being dropped; it goes after what waited before its first
//! sample.
//!
//! The batch is encoded as its samples are taken ([`TelemetryFrame`]: postcard, CRC
//! and COBS of each sample when it is pushed), so the tick that sends a batch only
//! closes its frame: the control tick's cost stays bounded whatever the batch size.

use heapless::Deque;
use hopbench_protocol::{
    encode_frame_with, encode_raw_with, finish_raw_in_place, Event, EventKind, FrameError,
    HelloAck, LinkCounters, NackReason, Sample, SeqTracker, Status, TelemetryFrame, MAX_FRAME_LEN,
};

// The messages the replies stand for (docs and tests; nothing builds one).
#[cfg(any(test, doc))]
use hopbench_protocol::DeviceMessage;

use crate::hardware::Transmit;
use crate::profile::EVENTS_MAX;

/// Replies that may wait for the transmitter; a request arriving while this many wait
/// is refused with `Nack(Busy)`.
pub const REPLIES_WAITING_MAX: usize = 16;
/// Replies and events that may wait for the transmitter: the replies' bound plus room
/// for the events of one tick or command.
pub const PENDING_MAX: usize = REPLIES_WAITING_MAX + EVENTS_MAX;
/// Largest jump in the host's sequence numbers that one run of refused requests
/// spans (the requests lost in between get their `Nack(Busy)` too: none was carried
/// out); a refused request further away is counted in [`Link::messages_dropped`].
pub const REFUSED_SPAN_MAX: u32 = 256;
/// Received bytes that may wait for the ticks' decoding when the link's work is spread
/// ([`Link::spread_work`]): three longest frames.
pub const RX_BUFFER_LEN: usize = 3 * MAX_FRAME_LEN;
/// Decoding work one tick may do when the link's work is spread, in bytes of its
/// stages: collecting the bytes up to a delimiter, the COBS step and checks of a
/// collected frame, the message of a checked one (each about its length in bytes).
/// A stage that does not fit what is left waits for the next tick, unless it is the
/// tick's first (so a long frame's decode takes about three ticks, a short one's
/// one; see [`crate::Firmware::receive`]).
pub const RX_WORK_PER_TICK: usize = 64;
/// The decoding work completing a staged reply stands for in its tick's share (its
/// COBS and hand-over: about 800 instructions on the M0 for a HelloAck), so that
/// tick decodes half as much ([`Link::completes_staged`]).
pub const STAGED_REPLY_WORK: usize = RX_WORK_PER_TICK / 2;
/// The decoding work carrying out a Configure stands for (its checks, the
/// controller's and the profile's precomputed terms: about 1300 instructions on the
/// M0): a whole share, so nothing more is decoded on its tick. Any other request
/// stands for its frame's length.
pub const CONFIGURE_WORK: usize = RX_WORK_PER_TICK;
/// Longest span of one telemetry batch, ticks (20 ms at 0.5 ms).
pub const TELEMETRY_FLUSH_TICKS: u32 = 40;

/// The front reply's frame, encoded over two ticks when the work is spread
/// ([`Link::flush_one`]): its raw frame (postcard and CRC) in the scratch buffer, then
/// its wire frame (COBS in place) once the next tick completes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Staged {
    /// The raw frame's length.
    Raw(usize),
    /// The wire frame's length (it did not fit the transmitter yet).
    Wire(usize),
}

/// A run of refused requests waiting for their `Nack(Busy)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Refused {
    /// The next sequence number to answer.
    next: u32,
    /// One past the last.
    end: u32,
    /// A request inside the run that was carried out (an EmergencyStop): no Nack.
    hole: Option<u32>,
}

/// A reply or event waiting to be sent.
#[derive(Debug, Clone, PartialEq)]
pub enum Outgoing {
    /// [`DeviceMessage::Ack`].
    Ack(u32),
    /// [`DeviceMessage::Nack`].
    Nack(u32, NackReason),
    /// [`DeviceMessage::Pong`] (seq, nonce).
    Pong(u32, u32),
    /// [`DeviceMessage::HelloAck`].
    HelloAck(HelloAck),
    /// [`DeviceMessage::Status`].
    Status(Status),
    /// [`DeviceMessage::Event`].
    Event(Event),
}

/// Postcard's bytes written field by field into a buffer, without serde's generic
/// path (a reply's encode through it cost the M0 about a thousand instructions more).
struct Postcard<'a> {
    out: &'a mut [u8],
    n: usize,
}

impl Postcard<'_> {
    fn byte(&mut self, b: u8) -> Option<()> {
        *self.out.get_mut(self.n)? = b;
        self.n += 1;
        Some(())
    }

    fn bytes(&mut self, b: &[u8]) -> Option<()> {
        self.out
            .get_mut(self.n..self.n + b.len())?
            .copy_from_slice(b);
        self.n += b.len();
        Some(())
    }

    /// An unsigned integer as postcard's varint: 7 bits a byte, least significant first.
    fn varint(&mut self, v: u32) -> Option<()> {
        let mut v = v;
        while v >= 0x80 {
            self.byte((v as u8) | 0x80)?;
            v >>= 7;
        }
        self.byte(v as u8)
    }

    /// A u64 as postcard's varint: the bytes above 32 bits in 64-bit arithmetic, the
    /// rest by [`Postcard::varint`] (a u64 shift is several instructions on a 32-bit
    /// core, and a tick's values fit 32 bits for 24 days).
    fn varint64(&mut self, v: u64) -> Option<()> {
        let mut v = v;
        while v > u64::from(u32::MAX) {
            self.byte((v as u8) | 0x80)?;
            v >>= 7;
        }
        self.varint(v as u32)
    }

    fn f32(&mut self, x: f32) -> Option<()> {
        self.bytes(&x.to_le_bytes())
    }

    /// A string: its length as a varint, then its bytes.
    fn str(&mut self, s: &str) -> Option<()> {
        self.varint(s.len() as u32)?;
        self.bytes(s.as_bytes())
    }
}

/// Variant indices of [`DeviceMessage`] in postcard (declaration order).
const HELLO_ACK_TAG: u8 = 0;
const PONG_TAG: u8 = 1;
const ACK_TAG: u8 = 2;
const NACK_TAG: u8 = 3;
const EVENT_TAG: u8 = 5;
const STATUS_TAG: u8 = 6;

/// Writes `message` as the postcard bytes of the [`DeviceMessage`] it stands for (a
/// variant's index, then its fields in order; the tests compare with postcard's), into
/// `out`; returns the length, or `None` if it does not fit.
fn outgoing_postcard(message: &Outgoing, out: &mut [u8]) -> Option<usize> {
    let mut w = Postcard { out, n: 0 };
    match message {
        Outgoing::HelloAck(h) => {
            w.byte(HELLO_ACK_TAG)?;
            w.varint(h.seq)?;
            w.varint(u32::from(h.protocol_version))?;
            w.varint(h.schema_fingerprint)?;
            w.str(&h.firmware_version)?;
            w.str(&h.build_id)?;
            w.bytes(&h.device_id)?;
            w.varint(h.sample_time_us)?;
            let l = &h.limits;
            for x in [
                l.supply_voltage_v,
                l.supply_current_a,
                l.max_speed_rad_s,
                l.max_current_a,
            ] {
                w.f32(x)?;
            }
        }
        Outgoing::Pong(seq, nonce) => {
            w.byte(PONG_TAG)?;
            w.varint(*seq)?;
            w.varint(*nonce)?;
        }
        Outgoing::Ack(seq) => {
            w.byte(ACK_TAG)?;
            w.varint(*seq)?;
        }
        Outgoing::Nack(seq, reason) => {
            w.byte(NACK_TAG)?;
            w.varint(*seq)?;
            w.byte(*reason as u8)?;
        }
        Outgoing::Event(e) => {
            w.byte(EVENT_TAG)?;
            w.varint64(e.time_us)?;
            w.varint(e.index)?;
            match e.kind {
                EventKind::PhaseChange { from, to } => {
                    w.byte(0)?;
                    w.byte(from as u8)?;
                    w.byte(to as u8)?;
                }
                EventKind::Fault { code, value } => {
                    w.byte(1)?;
                    w.byte(code as u8)?;
                    w.f32(value)?;
                }
                EventKind::Settled { speed_rad_s } => {
                    w.byte(2)?;
                    w.f32(speed_rad_s)?;
                }
                EventKind::WatchdogExpired => w.byte(3)?,
                EventKind::FaultCleared => w.byte(4)?,
            }
        }
        Outgoing::Status(st) => {
            w.byte(STATUS_TAG)?;
            w.varint(st.seq)?;
            w.byte(st.phase as u8)?;
            w.varint(u32::from(st.latched_faults))?;
            w.byte(u8::from(st.configured))?;
            w.varint64(st.time_us)?;
            let c = &st.link;
            for v in [
                c.frames_received,
                c.bad_crc,
                c.bad_cobs,
                c.undecodable,
                c.oversize,
                c.wrong_version,
                c.sequence_gaps,
                c.frames_sent,
                c.telemetry_dropped,
                c.tick_overruns,
                c.longest_tick_us,
            ] {
                w.varint(v)?;
            }
        }
    }
    Some(w.n)
}

impl Outgoing {
    #[cfg(test)]
    fn into_message(self) -> DeviceMessage {
        match self {
            Outgoing::Ack(seq) => DeviceMessage::Ack { seq },
            Outgoing::Nack(seq, reason) => DeviceMessage::Nack { seq, reason },
            Outgoing::Pong(seq, nonce) => DeviceMessage::Pong { seq, nonce },
            Outgoing::HelloAck(h) => DeviceMessage::HelloAck(h),
            Outgoing::Status(s) => DeviceMessage::Status(s),
            Outgoing::Event(e) => DeviceMessage::Event(e),
        }
    }
}

/// The received bytes waiting for the ticks' decoding (when the link's work is
/// spread): a FIFO in one array, moved to its front when the free room is behind.
#[derive(Debug, Clone)]
pub struct RxBuffer {
    buf: [u8; RX_BUFFER_LEN],
    start: usize,
    end: usize,
}

impl RxBuffer {
    const fn new() -> Self {
        Self {
            buf: [0; RX_BUFFER_LEN],
            start: 0,
            end: 0,
        }
    }

    /// Bytes waiting.
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    /// Whether no byte waits.
    pub fn is_empty(&self) -> bool {
        self.start == self.end
    }

    /// Bytes it can still take.
    pub fn room(&self) -> usize {
        RX_BUFFER_LEN - self.len()
    }

    /// Appends as much of `bytes` as fits; returns how much.
    fn push(&mut self, bytes: &[u8]) -> usize {
        self.push_from(bytes.len(), |room| {
            room.copy_from_slice(&bytes[..room.len()]);
            room.len()
        })
    }

    /// Appends what `take` writes into the room it is given (at most `max` bytes);
    /// returns how much: the bytes go from their source straight into the buffer.
    fn push_from(&mut self, max: usize, take: impl FnOnce(&mut [u8]) -> usize) -> usize {
        let n = max.min(self.room());
        if self.end + n > RX_BUFFER_LEN {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let Some(room) = self.buf.get_mut(self.end..self.end + n) else {
            return 0;
        };
        let got = take(room).min(n);
        self.end += got;
        got
    }

    /// The waiting bytes, oldest first.
    fn waiting(&self) -> &[u8] {
        &self.buf[self.start..self.end]
    }

    /// Drops the oldest `n` waiting bytes.
    fn consume(&mut self, n: usize) {
        self.start = (self.start + n).min(self.end);
        if self.start == self.end {
            self.start = 0;
            self.end = 0;
        }
    }
}

/// Link state; see the module docs.
#[derive(Debug, Clone)]
pub struct Link {
    /// Frame decoder for the host's bytes.
    pub decoder: hopbench_protocol::Decoder,
    /// Received bytes waiting for the ticks' decoding (when the work is spread).
    rx: RxBuffer,
    /// Received bytes dropped for lack of room in `rx`.
    rx_dropped: u32,
    rx_seq: SeqTracker,
    tx_seq: u32,
    counters: LinkCounters,
    pending: Deque<Outgoing, PENDING_MAX>,
    batch: TelemetryFrame,
    /// Where replies and events are encoded (kept, so no frame buffer is cleared per send).
    scratch: [u8; MAX_FRAME_LEN],
    messages_dropped: u32,
    /// Replies (not events) in `pending`.
    replies_waiting: usize,
    /// Refused requests still to be answered, each with a `Nack(Busy)`.
    refused: Option<Refused>,
    requests_refused: u32,
    /// Link work spread over ticks (see [`Link::spread_work`]).
    spread: bool,
    /// A frame was sent, or a request carried out, since [`Link::end_tick`].
    busy_this_tick: bool,
    /// Replies and events at the front of `pending` that were waiting when the open
    /// batch took its first sample: they go before it (it may overtake the later
    /// ones, queued after its samples were taken).
    ahead: usize,
    /// The open batch is to be closed before the next tick's link work: a request
    /// carried out this tick had events, which must follow the batch's samples
    /// ([`Link::defer_close`]).
    close_due: bool,
    /// The sample taken on the tick whose batch close was deferred: it follows the
    /// request's events, so it waits for the batch before them to close.
    held: Option<(Sample, u16)>,
    /// A sample that goes into the batch before the next one pushed: the held one,
    /// once its deferred close happened, so that the tick that closes the batch
    /// takes one sample, not two ([`Link::settle_deferred`]).
    lag: Option<(Sample, u16)>,
    /// `lag` was set by the close of this tick: the tick's own sample then waits in
    /// its place (it goes in at the next sample).
    lag_waits: bool,
    /// The front of `pending`, half encoded in `scratch` with sequence number
    /// `tx_seq`: nothing else goes out before it.
    staged: Option<Staged>,
}

impl Default for Link {
    fn default() -> Self {
        Self::new()
    }
}

impl Link {
    /// A fresh link: counters at zero, device sequence numbers from 0.
    pub fn new() -> Self {
        Self {
            decoder: hopbench_protocol::Decoder::new(),
            rx: RxBuffer::new(),
            rx_dropped: 0,
            rx_seq: SeqTracker::default(),
            tx_seq: 0,
            counters: LinkCounters::default(),
            pending: Deque::new(),
            batch: TelemetryFrame::new(),
            scratch: [0; MAX_FRAME_LEN],
            messages_dropped: 0,
            replies_waiting: 0,
            refused: None,
            requests_refused: 0,
            spread: false,
            busy_this_tick: false,
            ahead: 0,
            close_due: false,
            held: None,
            lag: None,
            lag_waits: false,
            staged: None,
        }
    }

    /// Spreads the link's work over ticks, for a device whose tick has a time budget:
    /// the received bytes wait in a buffer ([`Link::buffer_received`]) for the ticks'
    /// decoding, [`RX_WORK_PER_TICK`] bytes of its stages a tick ([`Link::decode_step`]);
    /// at most one reply or event frame per tick ([`Link::flush_one`]) and none on a
    /// tick that carried out a request or sent another frame; a telemetry batch that
    /// comes due while replies or events wait, or after a frame this tick, stays open
    /// (until it is full) instead of going out or being dropped. Off by default: every
    /// frame goes out as soon as it can (the simulated device, host tests).
    pub fn spread_work(&mut self, on: bool) {
        self.spread = on;
    }

    /// Whether link work is spread over ticks ([`Link::spread_work`]).
    pub fn spreads_work(&self) -> bool {
        self.spread
    }

    /// Keeps received bytes for the ticks' decoding ([`Link::decode_step`]); those
    /// beyond [`Link::rx_room`] are dropped and counted ([`Link::rx_dropped`]).
    pub fn buffer_received(&mut self, bytes: &[u8]) {
        let kept = self.rx.push(bytes);
        let lost = (bytes.len() - kept) as u32;
        self.rx_dropped = self.rx_dropped.wrapping_add(lost);
    }

    /// Keeps at most `max` received bytes (and no more than [`Link::rx_room`]) for
    /// the ticks' decoding, taken by `take` straight into the link's buffer; returns
    /// how many.
    pub fn buffer_received_from(
        &mut self,
        max: usize,
        take: impl FnOnce(&mut [u8]) -> usize,
    ) -> usize {
        self.rx.push_from(max, take)
    }

    /// Received bytes the link can still keep for decoding.
    pub fn rx_room(&self) -> usize {
        self.rx.room()
    }

    /// Received bytes waiting for decoding.
    pub fn rx_waiting(&self) -> usize {
        self.rx.len()
    }

    /// Received bytes dropped because [`Link::rx_room`] was exceeded.
    pub fn rx_dropped(&self) -> u32 {
        self.rx_dropped
    }

    /// One stage of decoding the kept bytes before a checked frame's message, if its
    /// cost (about its length in bytes) fits `budget` or `first` is set: collecting
    /// up to the next delimiter (at most `budget` bytes), or the COBS step and checks
    /// of a collected frame. Returns the cost: 0 when there is nothing to do, it does
    /// not fit, or a checked frame waits (its message is the caller's to read:
    /// [`hopbench_protocol::Decoder::parse`]). Rejected frames are counted.
    #[inline(always)]
    pub fn decode_step(&mut self, budget: usize, first: bool) -> usize {
        use hopbench_protocol::{Collect, Stage};
        match self.decoder.stage() {
            Stage::Collecting => {
                let waiting = self.rx.waiting();
                let n = waiting.len().min(budget);
                let Some(chunk) = waiting.get(..n).filter(|c| !c.is_empty()) else {
                    return 0;
                };
                let (what, used) = self.decoder.collect(chunk);
                self.rx.consume(used);
                if what == Collect::Oversize {
                    self.on_error(FrameError::Oversize);
                }
                used
            }
            Stage::Collected { len } => {
                if !first && len > budget {
                    return 0;
                }
                if let Err(error) = self.decoder.check() {
                    self.on_error(error);
                }
                len.max(1)
            }
            Stage::Checked { .. } => 0,
        }
    }

    /// Notes that this tick carried out a request (its reply waits for a later tick
    /// when the work is spread).
    pub fn note_request(&mut self) {
        self.busy_this_tick = true;
    }

    /// Defers closing the open batch to the next tick (when the work is spread): a
    /// request carried out now had events, and the samples before them go first;
    /// this tick's sample waits for that close. Closes it now otherwise, or when a
    /// close is already deferred.
    pub fn defer_close(&mut self, tx: &mut impl Transmit) {
        self.settle_deferred(tx);
        if self.spread && !self.batch.is_empty() {
            self.close_due = true;
        } else {
            self.close_batch(tx);
        }
    }

    /// Carries out a deferred close ([`Link::defer_close`]); nothing when none is
    /// due. The sample that waited for it goes into the next batch with the next
    /// sample pushed, in its place (that one waits for the sample after it): the
    /// closing tick encodes one sample, and the next one two, not the closing tick
    /// a close and two samples.
    pub fn settle_deferred(&mut self, tx: &mut impl Transmit) {
        if !self.close_due {
            return;
        }
        self.close_batch(tx);
        if let Some(held) = self.held.take() {
            self.lag = Some(held);
            self.lag_waits = true;
        }
    }

    /// Starts the tick's link work: a close deferred by an earlier tick happens now.
    pub fn begin_tick(&mut self, tx: &mut impl Transmit) {
        if self.close_due && !self.busy_this_tick {
            self.settle_deferred(tx);
        }
    }

    /// Whether a reply is half encoded ([`Link::flush_one`]): this tick completes
    /// and sends it, so its other work is kept smaller.
    pub fn completes_staged(&self) -> bool {
        self.staged.is_some()
    }

    /// Ends the tick's link work: the next tick may send a frame again.
    pub fn end_tick(&mut self) {
        self.busy_this_tick = false;
    }

    /// The receive and transmit counters.
    pub fn counters(&self) -> &LinkCounters {
        &self.counters
    }

    /// Records the tick timing figures reported with the counters (`tick_overruns`,
    /// `longest_tick_us`).
    pub fn set_tick_figures(&mut self, overruns: u32, longest_tick_us: u32) {
        self.counters.tick_overruns = overruns;
        self.counters.longest_tick_us = longest_tick_us;
    }

    /// Replies or events lost because the pending queue overflowed.
    pub fn messages_dropped(&self) -> u32 {
        self.messages_dropped
    }

    /// Replies and events waiting for the transmitter.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Requests refused with `Nack(Busy)` because [`REPLIES_WAITING_MAX`] replies
    /// were waiting.
    pub fn requests_refused(&self) -> u32 {
        self.requests_refused
    }

    /// Refuses the request `seq` if [`REPLIES_WAITING_MAX`] replies wait (or refused
    /// ones are still to be answered, so answers keep their order): it is counted and
    /// its `Nack(Busy)` is sent after the replies before it. True if refused.
    pub fn refuse_if_busy(&mut self, seq: u32) -> bool {
        if self.refused.is_none() && self.replies_waiting < REPLIES_WAITING_MAX {
            return false;
        }
        self.requests_refused = self.requests_refused.wrapping_add(1);
        let next = seq.wrapping_add(1);
        match &mut self.refused {
            None => {
                self.refused = Some(Refused {
                    next: seq,
                    end: next,
                    hole: None,
                })
            }
            Some(run) if seq.wrapping_sub(run.end) < REFUSED_SPAN_MAX => run.end = next,
            Some(_) => self.messages_dropped = self.messages_dropped.wrapping_add(1),
        }
        true
    }

    /// Notes that the request `seq` was carried out while refused requests wait (an
    /// EmergencyStop): it gets its own reply and no `Nack(Busy)`.
    pub fn carried_out_while_busy(&mut self, seq: u32) {
        if let Some(run) = &mut self.refused {
            if seq.wrapping_sub(run.end) < REFUSED_SPAN_MAX {
                run.end = seq.wrapping_add(1);
                run.hole = Some(seq);
            }
        }
    }

    /// Counts a good frame and any gap in the host's sequence numbers.
    pub fn on_frame(&mut self, seq: u32) {
        self.counters.frames_received = self.counters.frames_received.wrapping_add(1);
        let gap = self.rx_seq.observe(seq);
        self.counters.sequence_gaps = self.counters.sequence_gaps.wrapping_add(gap);
    }

    /// Counts a rejected frame; one that passed its CRC but did not decode is answered
    /// with a Nack (sequence number 0: it could not be read).
    pub fn on_error(&mut self, error: FrameError) {
        self.counters.count_error(error);
        if error == FrameError::Undecodable {
            self.queue(Outgoing::Nack(0, NackReason::Undecodable));
        }
    }

    /// Queues a reply or event.
    pub fn queue(&mut self, message: Outgoing) {
        let reply = !matches!(message, Outgoing::Event(_));
        if self.pending.push_back(message).is_err() {
            self.messages_dropped = self.messages_dropped.wrapping_add(1);
        } else if reply {
            self.replies_waiting += 1;
        }
    }

    /// Sends waiting replies and events, oldest first, then the Nacks of refused
    /// requests, while they fit.
    pub fn flush_pending(&mut self, tx: &mut impl Transmit) {
        while self.send_next(tx) {}
    }

    /// Sends the oldest waiting reply or event, or else the next refused request's
    /// Nack, if any and if it fits; when the work is spread ([`Link::spread_work`]),
    /// only on a tick that has not yet sent a frame or carried out a request.
    /// A long reply (a HelloAck, a Status) takes two such ticks when the work is
    /// spread: its postcard and CRC on the first, its COBS and hand-over on the next.
    pub fn flush_one(&mut self, tx: &mut impl Transmit) {
        if self.spread && self.busy_this_tick || self.pending.is_empty() && self.refused.is_none() {
            // Nothing to send (a staged frame is in `pending`).
            return;
        }
        if self.spread && self.staged.is_none() {
            if let Some(next @ (Outgoing::HelloAck(_) | Outgoing::Status(_))) = self.pending.front()
            {
                let raw = encode_raw_with(self.tx_seq, &mut self.scratch, |room| {
                    outgoing_postcard(next, room)
                });
                if let Ok(n) = raw {
                    self.staged = Some(Staged::Raw(n));
                    self.busy_this_tick = true;
                    return;
                }
            }
        }
        self.send_next(tx);
    }

    /// Completes and sends the staged frame ([`Link::flush_one`]), if it fits; true
    /// if it went out.
    fn send_staged(&mut self, staged: Staged, tx: &mut impl Transmit) -> bool {
        let n = match staged {
            Staged::Raw(raw) => match finish_raw_in_place(&mut self.scratch, raw) {
                Ok(n) => n,
                Err(_) => {
                    // Cannot happen (it was encoded into this buffer); drop it.
                    self.staged = None;
                    self.messages_dropped = self.messages_dropped.wrapping_add(1);
                    self.pop_front();
                    return false;
                }
            },
            Staged::Wire(n) => n,
        };
        self.staged = Some(Staged::Wire(n));
        let sent = match self.scratch.get(..n) {
            Some(frame) => transmit(frame, tx, &mut self.tx_seq, &mut self.counters).is_ok(),
            None => false,
        };
        if sent {
            self.staged = None;
            self.busy_this_tick = true;
            self.ahead = self.ahead.saturating_sub(1);
            self.pop_front();
        }
        sent
    }

    /// Drops the front of `pending` (sent), counting the replies.
    fn pop_front(&mut self) {
        if !matches!(self.pending.pop_front(), Some(Outgoing::Event(_)) | None) {
            self.replies_waiting -= 1;
        }
    }

    /// Sends one waiting frame (see [`Link::flush_pending`]); true if one went out.
    fn send_next(&mut self, tx: &mut impl Transmit) -> bool {
        if let Some(staged) = self.staged {
            return self.send_staged(staged, tx);
        }
        if let Some(next) = self.pending.front() {
            let sent = send(
                next,
                &mut self.scratch,
                tx,
                &mut self.tx_seq,
                &mut self.counters,
            );
            if sent.is_err() {
                return false;
            }
            self.busy_this_tick = true;
            self.ahead = self.ahead.saturating_sub(1);
            if !matches!(self.pending.pop_front(), Some(Outgoing::Event(_))) {
                self.replies_waiting -= 1;
            }
            return true;
        }
        let Some(run) = self.refused else {
            return false;
        };
        let mut sent = false;
        if run.hole != Some(run.next) {
            let nack = Outgoing::Nack(run.next, NackReason::Busy);
            let sent_nack = send(
                &nack,
                &mut self.scratch,
                tx,
                &mut self.tx_seq,
                &mut self.counters,
            );
            if sent_nack.is_err() {
                return false;
            }
            self.busy_this_tick = true;
            sent = true;
        }
        let next = run.next.wrapping_add(1);
        self.refused = (next != run.end).then_some(Refused { next, ..run });
        // A hole (no Nack) moves on without a frame: try the next one.
        sent || self.refused.is_some()
    }

    /// Sends the telemetry batch unless replies or events wait (or, when the work is
    /// spread, a frame went out this tick) and it is not full: then it stays open, to
    /// go out on a later tick. For a batch due that no event follows (the samples'
    /// order against replies does not matter).
    pub fn flush_telemetry_when_clear(&mut self, tx: &mut impl Transmit) {
        let blocked = if self.spread {
            self.ahead > 0 || self.busy_this_tick
        } else {
            !self.pending.is_empty() || self.refused.is_some()
        };
        if blocked && !self.batch.is_full() {
            return;
        }
        self.close_batch(tx);
    }

    /// Sends the telemetry batch now, as [`Link::flush_telemetry`]; when the work is
    /// spread, the replies and events that were waiting before its first sample go
    /// first (they may wait a few ticks there), the later ones after it: a full batch
    /// or one that an event must follow does not wait.
    pub fn close_batch(&mut self, tx: &mut impl Transmit) {
        if let Some((sample, decimation)) = self.lag.take() {
            // Taken before what the close is for: it goes in first.
            self.lag_waits = false;
            self.push_one(sample, decimation, tx);
        }
        if self.spread && !self.batch.is_empty() {
            while self.ahead > 0 && self.send_next(tx) {}
        }
        self.flush_telemetry(tx);
        self.close_due = false;
    }

    /// Sends the telemetry batch now (or drops and counts it; see the module docs).
    pub fn flush_telemetry(&mut self, tx: &mut impl Transmit) {
        if self.batch.is_empty() {
            return;
        }
        let n = self.batch.len() as u32;
        // When the work is spread, the batch may overtake what was queued after its
        // first sample (see `ahead`); otherwise nothing waiting.
        if let Some(staged) = self.staged {
            // It carries the next sequence number: it goes first.
            self.send_staged(staged, tx);
        }
        let clear = if self.spread {
            self.ahead == 0 && self.staged.is_none()
        } else {
            self.pending.is_empty() && self.refused.is_none()
        };
        let sent = clear
            && match self.batch.finish(self.tx_seq) {
                Some(frame) => transmit(frame, tx, &mut self.tx_seq, &mut self.counters).is_ok(),
                None => false,
            };
        self.busy_this_tick |= sent;
        self.batch.clear();
        if !sent {
            self.counters.telemetry_dropped = self.counters.telemetry_dropped.wrapping_add(n);
        }
    }

    /// Adds one sample to the batch, sending the batch when due. `decimation` is the
    /// tick distance to the next sample.
    pub fn push_sample(&mut self, sample: Sample, decimation: u16, tx: &mut impl Transmit) {
        if self.close_due {
            if self.held.is_none() {
                // After the deferred close (see `defer_close`).
                self.held = Some((sample, decimation));
                return;
            }
            self.settle_deferred(tx);
        }
        if let Some((lagged, lagged_decimation)) = self.lag.take() {
            self.push_one(lagged, lagged_decimation, tx);
            if core::mem::take(&mut self.lag_waits) {
                // The tick that closed the deferred batch: this sample goes in next.
                self.lag = Some((sample, decimation));
                return;
            }
        }
        self.push_one(sample, decimation, tx);
    }

    /// Adds `sample` to the batch now, sending the batch when due.
    #[inline(always)]
    fn push_one(&mut self, sample: Sample, decimation: u16, tx: &mut impl Transmit) {
        // The sequence number the batch will most likely carry: the waiting replies
        // and events go first, and so does the reply to a request checked but not yet
        // carried out (a batch sent with another one costs more to close: its prefix
        // rewritten and its CRC corrected).
        let decoding = self.decoder.stage() != hopbench_protocol::Stage::Collecting;
        let next_seq = self
            .tx_seq
            .wrapping_add(self.pending.len() as u32)
            .wrapping_add(u32::from(decoding));
        if self.batch.is_empty() {
            self.ahead = self.pending.len();
        }
        if self.batch.push(&sample, next_seq).is_err() {
            // Cannot happen (the batch is sent when full); keep the sample anyway.
            self.flush_telemetry(tx);
            let _ = self.batch.push(&sample, self.tx_seq);
        }
        let first = self.batch.first_index().unwrap_or(sample.index);
        let span = sample.index.wrapping_sub(first);
        let full = self.batch.is_full();
        if full || span.saturating_add(u32::from(decimation)) > TELEMETRY_FLUSH_TICKS {
            if self.spread {
                self.flush_telemetry_when_clear(tx);
            } else {
                self.flush_telemetry(tx);
            }
        }
    }
}

/// Hands one encoded frame, carrying `tx_seq`, to the transmitter, and counts it.
/// Encodes `message` as a frame in `scratch` and transmits it (see [`transmit`]); the
/// link's fields are passed apart so that a message still in its queue can be sent.
/// Inlined: as a call it cost the M0's worst tick 35 instructions (`firmware/qemu/run.sh`).
#[inline(always)]
fn send(
    message: &Outgoing,
    scratch: &mut [u8],
    tx: &mut impl Transmit,
    tx_seq: &mut u32,
    counters: &mut LinkCounters,
) -> Result<(), ()> {
    let n = encode_frame_with(*tx_seq, scratch, |room| outgoing_postcard(message, room))
        .map_err(|_| ())?;
    let frame = scratch.get(..n).ok_or(())?;
    transmit(frame, tx, tx_seq, counters)
}

fn transmit(
    frame: &[u8],
    tx: &mut impl Transmit,
    tx_seq: &mut u32,
    counters: &mut LinkCounters,
) -> Result<(), ()> {
    if frame.len() > tx.free() || !tx.send(frame) {
        return Err(());
    }
    *tx_seq = tx_seq.wrapping_add(1);
    counters.frames_sent = counters.frames_sent.wrapping_add(1);
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::vec::Vec;

    use super::*;
    use hopbench_protocol::{Decoder, FeedResult, Phase, TELEMETRY_BATCH_MAX};

    struct Wire(Vec<u8>);

    impl Transmit for Wire {
        fn free(&self) -> usize {
            usize::MAX
        }
        fn send(&mut self, frame: &[u8]) -> bool {
            self.0.extend_from_slice(frame);
            true
        }
    }

    fn frames(bytes: &[u8]) -> Vec<(u32, DeviceMessage)> {
        let mut decoder = Decoder::new();
        let mut input = bytes;
        let mut out = Vec::new();
        loop {
            match decoder.feed::<DeviceMessage>(input) {
                FeedResult::Consumed => return out,
                FeedResult::Frame { frame, rest } => {
                    out.push((frame.seq, frame.message));
                    input = rest;
                }
                FeedResult::Error { error, .. } => panic!("a bad frame: {error:?}"),
            }
        }
    }

    fn sample(index: u32) -> Sample {
        Sample {
            index,
            time_us: u64::from(index) * 500,
            speed_rad_s: index as f32,
            phase: Phase::Hold,
            ..Sample::default()
        }
    }

    /// Every kind of reply and event goes out as the bytes of the `DeviceMessage` it
    /// stands for.
    #[test]
    fn outgoing_messages_are_encoded_as_their_device_messages() {
        use hopbench_protocol::{
            frame::encode_frame_vec, EventKind, FaultCode, HelloAck, Limits, LinkCounters, Status,
        };
        let hello = HelloAck {
            seq: 3,
            protocol_version: 2,
            schema_fingerprint: 0xdead_beef,
            firmware_version: heapless::String::try_from("1.2.3").unwrap(),
            build_id: heapless::String::try_from("b").unwrap(),
            device_id: [7; 16],
            sample_time_us: 500,
            limits: Limits {
                supply_voltage_v: 24.0,
                supply_current_a: 2.0,
                max_speed_rad_s: 500.0,
                max_current_a: 5.0,
            },
        };
        let all = [
            Outgoing::Ack(0),
            Outgoing::Ack(u32::MAX),
            Outgoing::Nack(300, NackReason::Undecodable),
            Outgoing::Nack(1, NackReason::OutOfLimits),
            Outgoing::Pong(9, 0xffff_ffff),
            Outgoing::HelloAck(hello),
            Outgoing::Status(Status {
                seq: 17,
                phase: Phase::Brake,
                latched_faults: 0x21,
                configured: true,
                time_us: 1 << 40,
                link: LinkCounters {
                    frames_received: 12,
                    ..LinkCounters::default()
                },
            }),
            Outgoing::Event(Event {
                time_us: 123_456_789,
                index: 4321,
                kind: EventKind::Fault {
                    code: FaultCode::Overspeed,
                    value: 512.5,
                },
            }),
            Outgoing::Event(Event {
                time_us: 0,
                index: 0,
                kind: EventKind::PhaseChange {
                    from: Phase::Idle,
                    to: Phase::SpinUp,
                },
            }),
        ];
        let mut all = all.to_vec();
        all.extend(
            NackReason::ALL
                .iter()
                .map(|&r| Outgoing::Nack(u32::MAX - 1, r)),
        );
        let event = |kind| {
            Outgoing::Event(Event {
                time_us: u64::MAX,
                index: 1 << 31,
                kind,
            })
        };
        for &from in &Phase::ALL {
            for &to in &Phase::ALL {
                all.push(event(EventKind::PhaseChange { from, to }));
            }
            all.push(Outgoing::Status(Status {
                seq: u32::MAX,
                phase: from,
                latched_faults: u16::MAX,
                configured: false,
                time_us: u64::MAX,
                link: LinkCounters {
                    frames_received: u32::MAX,
                    bad_crc: 1,
                    bad_cobs: 127,
                    undecodable: 128,
                    oversize: 16_383,
                    wrong_version: 16_384,
                    sequence_gaps: 1 << 21,
                    frames_sent: 1 << 28,
                    telemetry_dropped: 3,
                    tick_overruns: 4,
                    longest_tick_us: 501,
                },
            }));
        }
        for &code in &FaultCode::ALL {
            all.push(event(EventKind::Fault { code, value: -0.0 }));
        }
        all.push(event(EventKind::Settled {
            speed_rad_s: f32::NAN,
        }));
        all.push(event(EventKind::WatchdogExpired));
        all.push(event(EventKind::FaultCleared));
        let long = "v".repeat(hopbench_protocol::VERSION_STR_MAX);
        all.push(Outgoing::HelloAck(HelloAck {
            seq: u32::MAX,
            protocol_version: u16::MAX,
            schema_fingerprint: 0,
            firmware_version: heapless::String::try_from(long.as_str()).unwrap(),
            build_id: heapless::String::new(),
            device_id: [0; 16],
            sample_time_us: u32::MAX,
            limits: Limits {
                supply_voltage_v: f32::INFINITY,
                supply_current_a: -1.5,
                max_speed_rad_s: 0.0,
                max_current_a: 1e-30,
            },
        }));
        for (k, o) in all.iter().enumerate() {
            let seq = 1000 * k as u32;
            let want = encode_frame_vec(seq, &o.clone().into_message()).unwrap();
            let mut out = [0u8; MAX_FRAME_LEN];
            let n = encode_frame_with(seq, &mut out, |room| outgoing_postcard(o, room)).unwrap();
            assert_eq!(&out[..n], &want[..], "{o:?}");
            // Encoded in two halves (a staged reply), into a buffer holding another
            // frame: the same bytes.
            let mut out = [0xA5u8; MAX_FRAME_LEN];
            let raw = encode_raw_with(seq, &mut out, |room| outgoing_postcard(o, room)).unwrap();
            let n = finish_raw_in_place(&mut out, raw).unwrap();
            assert_eq!(&out[..n], &want[..], "{o:?} in two halves");
        }
    }

    /// A reply sent while a batch is open moves the batch's sequence number (across a
    /// varint length, and not): the batch still goes out as a valid frame, after it.
    #[test]
    fn a_reply_sent_while_a_batch_is_open_goes_first_and_the_batch_stays_valid() {
        for before in [0u32, 5, 127, 16_383] {
            let mut link = Link::new();
            let mut wire = Wire(Vec::new());
            for k in 0..before {
                link.queue(Outgoing::Ack(k));
                link.flush_pending(&mut wire);
            }
            wire.0.clear();
            for i in 0..3 {
                link.push_sample(sample(i), 1, &mut wire);
            }
            link.on_error(FrameError::Undecodable);
            link.flush_pending(&mut wire);
            for i in 3..TELEMETRY_BATCH_MAX as u32 {
                link.push_sample(sample(i), 1, &mut wire);
            }
            let got = frames(&wire.0);
            let nack = DeviceMessage::Nack {
                seq: 0,
                reason: NackReason::Undecodable,
            };
            assert_eq!(got.len(), 2, "after {before} frames");
            assert_eq!(got[0], (before, nack));
            let DeviceMessage::Telemetry(batch) = &got[1].1 else {
                panic!("not telemetry: {:?}", got[1]);
            };
            assert_eq!(got[1].0, before + 1);
            let indices: Vec<u32> = batch.samples.iter().map(|s| s.index).collect();
            assert_eq!(indices, (0..TELEMETRY_BATCH_MAX as u32).collect::<Vec<_>>());
            assert_eq!(link.counters().telemetry_dropped, 0);
        }
    }
}
