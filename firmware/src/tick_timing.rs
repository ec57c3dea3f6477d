//! Tick overruns and the longest tick, measured with the control period's own timer.
//!
//! The board's tick interrupt fires when the period timer overflows; the timer then
//! counts the time since that period began. A tick that is still running when the
//! timer overflows again has overrun: the next period's tick starts late (or, after
//! more than one whole period, is lost). [`TickMonitor::end_tick`] reads the timer at
//! the end of every tick through [`TickClock`], counts overruns and keeps the longest
//! tick (from the start of its period, so the interrupt latency is included); the
//! [`crate::Firmware`] reports both in `Status.link`.

/// The control period's timer as the tick sees it.
pub trait TickClock {
    /// Microseconds since the current period began (the timer's count, converted).
    fn elapsed_us(&mut self) -> u32;
    /// Whether the timer has overflowed since the tick's own period began, that is a
    /// new period has started while the tick ran. Reading must not clear it (the
    /// pending overflow is the next tick).
    fn overflowed(&mut self) -> bool;
}

/// How long one tick took.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickTiming {
    /// From the start of the tick's period to its end, µs.
    pub duration_us: u32,
    /// The tick ran into the next period.
    pub overran: bool,
}

/// Overrun counter and longest tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickMonitor {
    period_us: u32,
    overruns: u32,
    longest_us: u32,
}

impl TickMonitor {
    /// A monitor for a control period of `period_us`, with nothing measured yet.
    pub const fn new(period_us: u32) -> Self {
        Self {
            period_us,
            overruns: 0,
            longest_us: 0,
        }
    }

    /// Measures the tick that is ending; call it last thing in the tick.
    ///
    /// The overflow flag is read before and after the count: when it changes between
    /// the two, the count may come from either side of the overflow, so it is read
    /// again (now after it). An overrun's duration is one period plus the count; a
    /// tick longer than two periods is counted once and measured short, which the
    /// overrun count still shows.
    pub fn end_tick(&mut self, clock: &mut impl TickClock) -> TickTiming {
        let before = clock.overflowed();
        let mut elapsed = clock.elapsed_us();
        let overran = before || {
            let after = clock.overflowed();
            if after {
                elapsed = clock.elapsed_us();
            }
            after
        };
        let duration_us = if overran {
            self.period_us.saturating_add(elapsed)
        } else {
            elapsed
        };
        if overran {
            self.overruns = self.overruns.wrapping_add(1);
        }
        self.longest_us = self.longest_us.max(duration_us);
        TickTiming {
            duration_us,
            overran,
        }
    }

    /// Ticks that ran into the next period since start.
    pub fn overruns(&self) -> u32 {
        self.overruns
    }

    /// Longest tick since start, µs (0 before the first measurement).
    pub fn longest_tick_us(&self) -> u32 {
        self.longest_us
    }

    /// The control period, µs.
    pub fn period_us(&self) -> u32 {
        self.period_us
    }
}
