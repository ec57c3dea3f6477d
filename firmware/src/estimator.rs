//! Flywheel speed from encoder counts.
//!
//! The speed is the count difference over a sliding window of [`WINDOW`] ticks:
//! `omega = (c[k] - c[k - N]) * 2 pi / (cpr * N * Ts)`. One count over the window is
//! the resolution, `2 pi / (cpr * N * Ts)` rad/s (0.77 rad/s with 1024 counts per
//! revolution, N = 16 and Ts = 0.5 ms), and the estimate is the mean speed over the
//! window, so it lags the true speed by `N * Ts / 2` (4 ms). The acceleration is the
//! change of that mean over the last window; the reported speed is the mean
//! extrapolated over the lag, `omega_mean + a * N * Ts / 2`, which keeps the speed
//! feedback from being delayed (a lagged speed in the loop slows the designed 0.146 s
//! 2 % settling to about 0.2 s; compensated it is about 0.13 s). Counts wrap as `i32`;
//! the differences use wrapping arithmetic. The braking logic uses the acceleration to
//! predict the zero crossing.
//!
//! The tick keeps the window's counts in integers until one conversion: the count
//! difference `d` over the window and its change `c` over the last window are
//! integers, so the extrapolated speed `(d + c / 2) * res` is
//! `(2 d + c) * (res / 2)`, one conversion and one product (the half of the
//! resolution is exact); the mean `d * res` and the extrapolation
//! over a lead `t` ahead, `speed + c * res / (N Ts) * t` (summed in integers with
//! `t` in 256ths of a half-window, then converted once), are computed only where a
//! tick uses them ([`SpeedEstimator::mean_rad_s`], [`Estimate::ahead_rad_s`]),
//! and whether the speed falls is the sign of `c`.

use core::f32::consts::PI;

use crate::soft_f32::{from_i32, mul};

/// Ticks in the counting window (N).
pub const WINDOW: usize = 16;

/// What the estimator knows after one tick, in counts where it can: the speed is
/// converted once, the mean and the extrapolation ahead only when asked for.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// Speed now: the window mean extrapolated over the lag, rad/s.
    pub speed_rad_s: f32,
    /// Counts over the window (`d`): the mean speed is this many resolutions
    /// ([`SpeedEstimator::mean_rad_s`]).
    pub window_counts: i32,
    /// Change of the window's counts since the window before (`c`): the acceleration
    /// is this many resolutions per window length, and its sign is the
    /// acceleration's.
    pub window_change: i32,
    /// Counts since the previous tick (for the encoder plausibility check).
    pub step_counts: i32,
}

impl Estimate {
    /// Whether the speed falls over the last window (the acceleration is negative).
    pub fn decelerating(&self) -> bool {
        self.window_change < 0
    }

    /// The speed extrapolated over a time ahead given as `lead`
    /// ([`SpeedEstimator::lead`]): `(2 d + c + c l) half-resolutions` with `l` the
    /// time ahead in half-windows, summed in integers (`l` in 256ths) and converted
    /// once, rad/s. An extrapolation that is zero in exact arithmetic (the flywheel
    /// predicted to stop on the tick) is exactly zero, whatever the rounding.
    pub fn ahead_rad_s(&self, lead: Lead) -> f32 {
        // Bounded so that the sum fits 31 bits without a 64-bit multiply (past
        // 2^21 counts over the window or 2^14 of change, far beyond a sensor that
        // passes the encoder check, it saturates).
        let d = self.window_counts.clamp(-(1 << 21), 1 << 21);
        let c = self.window_change.clamp(-(1 << 14), 1 << 14);
        let q8 = ((2 * d + c) << 8) + c * lead.half_windows_q8;
        mul(from_i32(q8), lead.scale)
    }
}

/// A time ahead for [`Estimate::ahead_rad_s`], taken once
/// ([`SpeedEstimator::lead`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Lead {
    /// The time ahead in half-windows (how many half-resolutions one count of change
    /// adds), in 256ths, rounded (at most 2^15: 128 half-windows).
    pub half_windows_q8: i32,
    /// A 256th of a half-resolution, rad/s (exact: a power of two times it).
    pub scale: f32,
}

/// Sliding-window speed estimator; see the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedEstimator {
    counts: [i32; WINDOW],
    /// The window's count difference at each of the last `WINDOW` ticks.
    diffs: [i32; WINDOW],
    pos: usize,
    primed: bool,
    rad_per_count_window: f32,
    /// Half the resolution (exact): the extrapolated speed is `(2 d + c)` of these.
    half_resolution: f32,
    window_s: f32,
    /// The acceleration of one count of change, `res / window_s`, rad/s^2.
    accel_per_change: f32,
    /// 1.5 resolutions: at most one count over the window, rad/s.
    at_rest_rad_s: f32,
}

impl SpeedEstimator {
    /// An estimator for `counts_per_rev` counts per revolution and a tick of `ts_s`.
    pub fn new(counts_per_rev: u32, ts_s: f32) -> Self {
        let window_s = WINDOW as f32 * ts_s;
        let rad_per_count_window = 2.0 * PI / (counts_per_rev.max(1) as f32 * window_s);
        Self {
            counts: [0; WINDOW],
            diffs: [0; WINDOW],
            pos: 0,
            primed: false,
            rad_per_count_window,
            half_resolution: rad_per_count_window * 0.5,
            window_s,
            accel_per_change: rad_per_count_window * (1.0 / window_s),
            at_rest_rad_s: 1.5 * rad_per_count_window,
        }
    }

    /// One count over the window, rad/s: the smallest non-zero speed it reports.
    pub fn resolution_rad_s(&self) -> f32 {
        self.rad_per_count_window
    }

    /// The largest mean speed that counts as at rest, rad/s: 1.5 resolutions (at most
    /// one count over the window, with room for rounding).
    pub fn at_rest_rad_s(&self) -> f32 {
        self.at_rest_rad_s
    }

    /// How far the estimate lags the true speed, s (half the window).
    pub fn delay_s(&self) -> f32 {
        self.window_s / 2.0
    }

    /// The speed change per second squared of one count of `window_change`, rad/s^2
    /// (the resolution over the window's length).
    pub fn accel_per_change(&self) -> f32 {
        self.accel_per_change
    }

    /// `ahead_s` as a [`Lead`] for [`Estimate::ahead_rad_s`]: in half-windows, to a
    /// 256th (exact for the default period's 2.5 ms: 0.625 half-windows).
    pub fn lead(&self, ahead_s: f32) -> Lead {
        let q8 = libm::roundf(2.0 * ahead_s / self.window_s * 256.0);
        Lead {
            half_windows_q8: q8.clamp(0.0, 32768.0) as i32,
            scale: self.half_resolution * (1.0 / 256.0),
        }
    }

    /// The mean speed over the window of `est`, rad/s: `window_counts` resolutions.
    pub fn mean_rad_s(&self, est: &Estimate) -> f32 {
        mul(from_i32(est.window_counts), self.rad_per_count_window)
    }

    /// The acceleration of `est`, rad/s^2: the change of the window mean over the last
    /// window, divided by the window's length.
    pub fn accel_rad_s2(&self, est: &Estimate) -> f32 {
        mul(from_i32(est.window_change), self.accel_per_change)
    }

    /// Takes this tick's count and returns the new estimate. The first call only
    /// primes the window (speed 0).
    pub fn update(&mut self, count: i32) -> Estimate {
        if !self.primed {
            self.counts = [count; WINDOW];
            self.primed = true;
        }
        let last = (self.pos + WINDOW - 1) % WINDOW;
        let step_counts = count.wrapping_sub(self.counts[last]);
        // counts[pos] is the oldest entry: exactly WINDOW ticks ago.
        let diff = count.wrapping_sub(self.counts[self.pos]);
        let change = diff.saturating_sub(self.diffs[self.pos]);
        self.counts[self.pos] = count;
        self.diffs[self.pos] = diff;
        self.pos = (self.pos + 1) % WINDOW;
        // (d + c / 2) resolutions, the half of the lag's extrapolation
        // (accel * delay_s() with the delay half the window) in whole half-counts.
        let halves = diff.saturating_mul(2).saturating_add(change);
        Estimate {
            speed_rad_s: mul(from_i32(halves), self.half_resolution),
            window_counts: diff,
            window_change: change,
            step_counts,
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn constant_speed_is_measured_after_one_window_with_its_resolution() {
        let mut e = SpeedEstimator::new(1024, 0.0005);
        let res = 2.0 * PI / (1024.0 * WINDOW as f32 * 0.0005);
        assert!((e.resolution_rad_s() - res).abs() < 1e-6);
        assert!((e.delay_s() - 0.004).abs() < 1e-9);
        let mut est = Estimate::default();
        for k in 0..40 {
            est = e.update(k * 3);
        }
        assert!((est.speed_rad_s - 3.0 * 16.0 * res).abs() < 1e-3);
        assert!((e.mean_rad_s(&est) - 3.0 * 16.0 * res).abs() < 1e-3);
        assert_eq!(e.accel_rad_s2(&est), 0.0);
        assert!(!est.decelerating());
        assert_eq!(est.step_counts, 3);
    }

    #[test]
    fn counts_wrap_without_a_jump() {
        let mut e = SpeedEstimator::new(1024, 0.0005);
        let mut est = Estimate::default();
        for k in 0..40i32 {
            est = e.update(i32::MAX.wrapping_add(k.wrapping_mul(5) - 100));
        }
        assert_eq!(est.step_counts, 5);
        assert!((est.speed_rad_s - 80.0 * e.resolution_rad_s()).abs() < 1e-3);
    }

    #[test]
    fn a_ramp_is_extrapolated_over_the_lag() {
        let ts = 0.0005f64;
        let mut e = SpeedEstimator::new(1024, ts as f32);
        let a = 1000.0f64; // rad/s^2
        let mut est = Estimate::default();
        let mut t = 0.0;
        for _ in 0..100 {
            let angle = 0.5 * a * t * t;
            est = e.update((angle * 1024.0 / (2.0 * core::f64::consts::PI)) as i32);
            t += ts;
        }
        let now = a * (t - ts);
        let mean_lag = (now - e.mean_rad_s(&est) as f64).abs();
        let comp_err = (now - est.speed_rad_s as f64).abs();
        assert!(
            mean_lag > 3.0,
            "the mean lags by a * N * Ts / 2 = 4 rad/s: {mean_lag}"
        );
        assert!(
            comp_err < 1.5,
            "compensated within quantization: {comp_err}"
        );
    }

    /// The speed is `2 d + c` half-resolutions rounded once, the mean `d`
    /// resolutions, the acceleration `c` resolutions per window length, on a
    /// sequence with every sign of speed and change.
    #[test]
    fn the_speed_is_one_rounding_of_the_integer_counts() {
        let mut e = SpeedEstimator::new(1024, 0.0005);
        let res = e.resolution_rad_s();
        let mut count = 0i32;
        let mut history = std::vec::Vec::new();
        for k in 0..400i32 {
            count = count.wrapping_add((k % 37) - 14 + (k / 50));
            history.push(count);
            let est = e.update(count);
            let n = history.len();
            let at = |back: usize| history[n.saturating_sub(1 + back)];
            let d = count.wrapping_sub(at(WINDOW));
            let c = d - at(WINDOW).wrapping_sub(at(2 * WINDOW));
            if n <= 2 * WINDOW {
                continue;
            }
            assert_eq!((est.window_counts, est.window_change), (d, c), "tick {k}");
            let exact = f64::from(2 * d + c) * f64::from(res * 0.5);
            assert_eq!(est.speed_rad_s, exact as f32, "tick {k}");
            assert_eq!(e.mean_rad_s(&est), (f64::from(d) * f64::from(res)) as f32);
            let accel = e.accel_rad_s2(&est);
            assert_eq!(accel < 0.0, est.decelerating());
            let want = f64::from(c) * f64::from(res) / 0.008;
            assert!(
                (f64::from(accel) - want).abs() <= 1e-6 * want.abs(),
                "tick {k}"
            );
        }
    }

    /// The extrapolation ahead is the exact `(2 d + c + c l)` half-resolutions
    /// rounded once (the default lead, 2.5 ms, is 0.625 half-windows exactly), and
    /// exactly zero where that is.
    #[test]
    fn the_extrapolation_ahead_is_one_rounding_and_zero_where_exact() {
        let e = SpeedEstimator::new(1024, 0.0005);
        let lead = e.lead(0.0005 + 0.002);
        assert_eq!(lead.half_windows_q8, 160);
        let mut zeros = 0;
        for d in -40..=40 {
            for c in -40..=40 {
                let est = Estimate {
                    speed_rad_s: 0.0,
                    window_counts: d,
                    window_change: c,
                    step_counts: 0,
                };
                let exact = (f64::from(2 * d + c) + f64::from(c) * 0.625)
                    * f64::from(e.resolution_rad_s() * 0.5);
                assert_eq!(est.ahead_rad_s(lead), exact as f32, "{d} {c}");
                zeros += usize::from(exact == 0.0);
            }
        }
        assert!(zeros > 1, "exact zeros reached: {zeros}");
    }
}
