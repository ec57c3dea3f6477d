//! Link health counters and sequence-gap detection, kept by both ends.

use postcard_schema::Schema;
use serde::{Deserialize, Serialize};

use crate::frame::FrameError;

/// Counts of what one end of the link received and sent, and the device's tick
/// timing (which decides whether its telemetry came at the period it claims).
///
/// Every frame that arrives (every non-empty run of bytes between `0x00`
/// delimiters) ends up in exactly one of `frames_received` or an error counter:
/// nothing is dropped silently.
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkCounters {
    /// Frames that decoded and passed their CRC.
    pub frames_received: u32,
    /// Frames whose CRC did not match (corruption or a schema mismatch).
    pub bad_crc: u32,
    /// Frames whose COBS encoding was invalid.
    pub bad_cobs: u32,
    /// Frames with a valid CRC whose message could not be decoded.
    pub undecodable: u32,
    /// Frames longer than [`crate::MAX_FRAME_LEN`], discarded up to the next delimiter.
    pub oversize: u32,
    /// Frames carrying a different protocol version.
    pub wrong_version: u32,
    /// Frames missing according to the peer's sequence numbers.
    pub sequence_gaps: u32,
    /// Frames sent.
    pub frames_sent: u32,
    /// Telemetry samples dropped because the transmit buffer was full.
    pub telemetry_dropped: u32,
    /// Device only (0 on the host): control ticks that ran into the next period.
    pub tick_overruns: u32,
    /// Device only (0 on the host, and where no period timer measures the tick):
    /// longest control tick since boot, µs, from the start of its period.
    pub longest_tick_us: u32,
}

impl LinkCounters {
    /// Counts one decoding error under its counter.
    pub fn count_error(&mut self, error: FrameError) {
        let c = match error {
            FrameError::BadCrc => &mut self.bad_crc,
            FrameError::BadCobs => &mut self.bad_cobs,
            FrameError::Undecodable => &mut self.undecodable,
            FrameError::Oversize => &mut self.oversize,
            FrameError::WrongVersion { .. } => &mut self.wrong_version,
        };
        *c = c.wrapping_add(1);
    }

    /// Frames that arrived but were rejected, all causes together.
    pub fn rejected(&self) -> u32 {
        self.bad_crc
            .wrapping_add(self.bad_cobs)
            .wrapping_add(self.undecodable)
            .wrapping_add(self.oversize)
            .wrapping_add(self.wrong_version)
    }
}

/// Detects lost frames from the peer's per-direction sequence numbers.
///
/// Sequence numbers start anywhere and increase by one per frame, wrapping at
/// `u32::MAX`. A jump forward counts the skipped frames; a repeat or a jump back
/// (the peer restarted) resynchronises without counting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqTracker {
    next: Option<u32>,
}

impl SeqTracker {
    /// Largest forward jump counted as loss; anything larger is taken as a restart.
    pub const MAX_GAP: u32 = 1 << 20;

    /// Observes one received sequence number and returns how many frames before it
    /// were lost.
    pub fn observe(&mut self, seq: u32) -> u32 {
        let gap = match self.next {
            Some(next) => {
                let d = seq.wrapping_sub(next);
                if d <= Self::MAX_GAP {
                    d
                } else {
                    0
                }
            }
            None => 0,
        };
        self.next = Some(seq.wrapping_add(1));
        gap
    }

    /// Forgets the peer's position (after a reconnect).
    pub fn reset(&mut self) {
        self.next = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seq_tracker_counts_forward_gaps_only() {
        let mut t = SeqTracker::default();
        assert_eq!(t.observe(10), 0);
        assert_eq!(t.observe(11), 0);
        assert_eq!(t.observe(14), 2);
        assert_eq!(t.observe(3), 0, "a jump back is a restart, not loss");
        assert_eq!(t.observe(4), 0);
        assert_eq!(t.observe(u32::MAX), 0, "a huge jump is a restart");
        assert_eq!(t.observe(0), 0, "wraps");
        assert_eq!(t.observe(2), 1);
    }

    #[test]
    fn every_error_has_its_counter() {
        let mut c = LinkCounters::default();
        c.count_error(FrameError::BadCrc);
        c.count_error(FrameError::BadCobs);
        c.count_error(FrameError::Undecodable);
        c.count_error(FrameError::Oversize);
        c.count_error(FrameError::WrongVersion { got: 9 });
        assert_eq!(
            (
                c.bad_crc,
                c.bad_cobs,
                c.undecodable,
                c.oversize,
                c.wrong_version
            ),
            (1, 1, 1, 1, 1)
        );
        assert_eq!(c.rejected(), 5);
    }
}
