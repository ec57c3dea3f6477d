//! The device's end of the link: receive counters, the queue of replies and events,
//! and telemetry batching.
//!
//! Replies and events wait in a queue of [`PENDING_MAX`] messages and are retried
//! every tick until the transmitter has room; they are never dropped unless that
//! queue overflows (counted by [`Link::messages_dropped`]). Telemetry samples are
//! batched, up to [`TELEMETRY_BATCH_MAX`] per frame; a batch is sent when it is full,
//! when the next sample would make it span more than [`TELEMETRY_FLUSH_TICKS`] ticks,
//! and before every event (so a phase change and the samples stay in order). A batch
//! that does not fit the transmitter, or that would overtake a waiting reply or event,
//! is dropped and its samples are counted in `telemetry_dropped`: the control loop
//! never waits for the link. Every frame sent carries the next device sequence number.

use heapless::Deque;
use hopbench_protocol::{
    encode_frame, DeviceMessage, Event, FrameError, HelloAck, LinkCounters, NackReason, Sample,
    SeqTracker, Status, TelemetryBatch, MAX_FRAME_LEN, TELEMETRY_BATCH_MAX,
};

use crate::hardware::Transmit;

/// Replies and events that may wait for the transmitter.
pub const PENDING_MAX: usize = 16;
/// Longest span of one telemetry batch, ticks (20 ms at 0.5 ms).
pub const TELEMETRY_FLUSH_TICKS: u32 = 40;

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

impl Outgoing {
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

/// Link state; see the module docs.
#[derive(Debug, Clone)]
pub struct Link {
    /// Frame decoder for the host's bytes.
    pub decoder: hopbench_protocol::Decoder,
    rx_seq: SeqTracker,
    tx_seq: u32,
    counters: LinkCounters,
    pending: Deque<Outgoing, PENDING_MAX>,
    batch: TelemetryBatch,
    messages_dropped: u32,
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
            rx_seq: SeqTracker::default(),
            tx_seq: 0,
            counters: LinkCounters::default(),
            pending: Deque::new(),
            batch: TelemetryBatch::default(),
            messages_dropped: 0,
        }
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
        if self.pending.push_back(message).is_err() {
            self.messages_dropped = self.messages_dropped.wrapping_add(1);
        }
    }

    fn send(&mut self, message: &DeviceMessage, tx: &mut impl Transmit) -> Result<(), ()> {
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(self.tx_seq, message, &mut buf).map_err(|_| ())?;
        let frame = buf.get(..n).ok_or(())?;
        if n > tx.free() || !tx.send(frame) {
            return Err(());
        }
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.counters.frames_sent = self.counters.frames_sent.wrapping_add(1);
        Ok(())
    }

    /// Sends waiting replies and events, oldest first, while they fit.
    pub fn flush_pending(&mut self, tx: &mut impl Transmit) {
        while let Some(next) = self.pending.front() {
            let message = next.clone().into_message();
            if self.send(&message, tx).is_err() {
                return;
            }
            self.pending.pop_front();
        }
    }

    /// Sends the telemetry batch now (or drops and counts it; see the module docs).
    pub fn flush_telemetry(&mut self, tx: &mut impl Transmit) {
        if self.batch.samples.is_empty() {
            return;
        }
        let batch = core::mem::take(&mut self.batch);
        let n = batch.samples.len() as u32;
        if !self.pending.is_empty() || self.send(&DeviceMessage::Telemetry(batch), tx).is_err() {
            self.counters.telemetry_dropped = self.counters.telemetry_dropped.wrapping_add(n);
        }
    }

    /// Adds one sample to the batch, sending the batch when due. `decimation` is the
    /// tick distance to the next sample.
    pub fn push_sample(&mut self, sample: Sample, decimation: u16, tx: &mut impl Transmit) {
        if self.batch.samples.push(sample).is_err() {
            // Cannot happen (the batch is sent when full); keep the sample anyway.
            self.flush_telemetry(tx);
            let _ = self.batch.samples.push(sample);
        }
        let first = self.batch.samples.first().map_or(sample.index, |s| s.index);
        let span = sample.index.wrapping_sub(first);
        let full = self.batch.samples.len() >= TELEMETRY_BATCH_MAX;
        if full || span.saturating_add(u32::from(decimation)) > TELEMETRY_FLUSH_TICKS {
            self.flush_telemetry(tx);
        }
    }
}
