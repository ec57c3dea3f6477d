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

use core::f32::consts::PI;

use crate::soft_f32::{add, from_i32, half, mul, sub};

/// Ticks in the counting window (N).
pub const WINDOW: usize = 16;

/// What the estimator knows after one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// Speed now: the window mean extrapolated over the lag, rad/s.
    pub speed_rad_s: f32,
    /// Mean speed over the window (a multiple of the resolution), rad/s.
    pub mean_rad_s: f32,
    /// Speed change over the window divided by its length, rad/s^2.
    pub accel_rad_s2: f32,
    /// Counts since the previous tick (for the encoder plausibility check).
    pub step_counts: i32,
}

/// Sliding-window speed estimator; see the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedEstimator {
    counts: [i32; WINDOW],
    speeds: [f32; WINDOW],
    pos: usize,
    primed: bool,
    rad_per_count_window: f32,
    window_s: f32,
    /// `1 / window_s`, so that the tick multiplies instead of dividing.
    per_window_s: f32,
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
            speeds: [0.0; WINDOW],
            pos: 0,
            primed: false,
            rad_per_count_window,
            window_s,
            per_window_s: 1.0 / window_s,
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
        let speed = mul(from_i32(diff), self.rad_per_count_window);
        let change = sub(speed, self.speeds[self.pos]);
        let accel = mul(change, self.per_window_s);
        self.counts[self.pos] = count;
        self.speeds[self.pos] = speed;
        self.pos = (self.pos + 1) % WINDOW;
        Estimate {
            // accel * delay_s() with the delay half the window: half the change.
            speed_rad_s: add(speed, half(change)),
            mean_rad_s: speed,
            accel_rad_s2: accel,
            step_counts,
        }
    }
}

#[cfg(test)]
mod tests {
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
        assert!((est.mean_rad_s - 3.0 * 16.0 * res).abs() < 1e-3);
        assert!(est.accel_rad_s2.abs() < 1e-3);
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
        let mean_lag = (now - est.mean_rad_s as f64).abs();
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
}
