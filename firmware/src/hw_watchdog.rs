//! When the board may feed its hardware watchdog (the SAMD21 WDT).
//!
//! The board feeds the WDT from its main loop, and only when the control tick has
//! run since the last feed. A hang anywhere then ends in a watchdog reset: a stopped
//! or masked tick interrupt leaves the tick counter still, and a handler that never
//! returns (or a critical section that never ends) keeps the main loop from running.

/// The feed rule: feed only when the tick counter advanced since the last feed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeedRule {
    last_fed_at: u32,
}

impl FeedRule {
    /// A rule armed at tick count `ticks_now` (the count when the WDT was started):
    /// the first feed needs at least one tick after it.
    pub const fn new(ticks_now: u32) -> Self {
        Self {
            last_fed_at: ticks_now,
        }
    }

    /// Whether to feed now, given the tick counter `ticks_now` (wrapping, it only
    /// ever increases); a true answer records the count as the last feed.
    pub fn should_feed(&mut self, ticks_now: u32) -> bool {
        if ticks_now == self.last_fed_at {
            return false;
        }
        self.last_fed_at = ticks_now;
        true
    }

    /// Tick count at the last feed (or at arming).
    pub fn last_fed_at(&self) -> u32 {
        self.last_fed_at
    }
}
