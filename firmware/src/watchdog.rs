//! Host-link watchdog, measured in control ticks: when the host stays silent for the
//! configured timeout, the firmware starts a controlled stop.

/// Counts ticks since the host last sent a valid frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Watchdog {
    silent_ticks: u32,
    timeout_ticks: u32,
    expired: bool,
}

impl Watchdog {
    /// A watchdog expiring after `timeout_ms` of silence with ticks of `sample_time_us`
    /// (rounded up to whole ticks); `timeout_ms == 0` disables it (a `Configure` never
    /// sets 0: [`crate::params::validate_config`] refuses it).
    pub fn new(timeout_ms: u32, sample_time_us: u32) -> Self {
        let ts = sample_time_us.max(1);
        // In 32 bits when the timeout fits them (any timeout up to 71 minutes): the
        // M0 has no divider, and a 64-bit division costs several times a 32-bit one.
        let ticks = match timeout_ms.checked_mul(1000) {
            Some(us) => us.div_ceil(ts),
            None => {
                let us = u64::from(timeout_ms) * 1000;
                us.div_ceil(u64::from(ts)).min(u64::from(u32::MAX)) as u32
            }
        };
        Self {
            silent_ticks: 0,
            timeout_ticks: ticks,
            expired: false,
        }
    }

    /// The host spoke: restart the count and re-arm.
    pub fn feed(&mut self) {
        self.silent_ticks = 0;
        self.expired = false;
    }

    /// Timeout in ticks (0 = disabled).
    pub fn timeout_ticks(&self) -> u32 {
        self.timeout_ticks
    }

    /// One control tick; true exactly once per silence, on the tick it expires.
    pub fn tick(&mut self) -> bool {
        if self.timeout_ticks == 0 {
            return false;
        }
        self.silent_ticks = self.silent_ticks.saturating_add(1);
        if !self.expired && self.silent_ticks >= self.timeout_ticks {
            self.expired = true;
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expires_once_after_the_timeout_and_rearms_when_fed() {
        let mut w = Watchdog::new(2, 500);
        assert_eq!(w.timeout_ticks(), 4);
        assert!(!w.tick() && !w.tick() && !w.tick());
        assert!(w.tick());
        assert!(!w.tick(), "reported once");
        w.feed();
        assert!(!w.tick() && !w.tick() && !w.tick());
        assert!(w.tick());
    }

    #[test]
    fn zero_disables_and_partial_ticks_round_up() {
        let mut w = Watchdog::new(0, 500);
        assert!((0..10_000).all(|_| !w.tick()));
        assert_eq!(Watchdog::new(1, 300).timeout_ticks(), 4);
    }

    /// The 32-bit path and the 64-bit one agree with the 64-bit formula on both sides
    /// of the boundary between them, and a timeout past u32 ticks saturates.
    #[test]
    fn timeout_ticks_match_the_64_bit_division_on_both_paths() {
        let boundary = u32::MAX / 1000;
        for ms in [1, 7, 1000, boundary - 1, boundary, boundary + 1, u32::MAX] {
            for ts in [0u32, 1, 3, 500, 999, 1 << 20, u32::MAX] {
                let want = (u64::from(ms) * 1000)
                    .div_ceil(u64::from(ts.max(1)))
                    .min(u64::from(u32::MAX)) as u32;
                assert_eq!(
                    Watchdog::new(ms, ts).timeout_ticks(),
                    want,
                    "{ms} ms, {ts} us"
                );
            }
        }
        assert_eq!(Watchdog::new(u32::MAX, 1).timeout_ticks(), u32::MAX);
    }
}
