//! Safety checks run on the device every tick, independent of the host.
//!
//! - Sensor: a non-finite current, or an encoder step implying more than
//!   [`SENSOR_SPEED_FACTOR`] times the device's maximum speed (a glitch).
//! - Overspeed: |speed| above the configured threshold.
//! - Overcurrent: |current| above the configured threshold.
//! - Supply: current drawn from the supply (voltage and current of the same sign)
//!   above the supply's rating for [`SUPPLY_WINDOW_S`]; short peaks, such as the start
//!   of a braking inversion, pass.
//! - Stall: at least [`STALL_VOLTAGE_FRACTION`] of the supply applied while the speed
//!   stays below [`STALL_SPEED_RAD_S`] (or two estimator resolutions) for
//!   [`STALL_WINDOW_S`].
//! - Reverse motion: more than [`REVERSE_VOLTAGE_V`] applied forward while the speed
//!   is backwards, below minus the stall check's speed, for [`REVERSE_WINDOW_S`]. The
//!   firmware never drives the flywheel backwards (braking inverts the voltage on a
//!   wheel that still turns forward, which this check leaves alone), so a wheel that
//!   turns against a forward voltage is a reversed encoder or motor: closed loop
//!   would answer it with more voltage and run away.

use hopbench_protocol::{Config, FaultCode, Limits};

use crate::soft_f32::{abs_above, abs_at_least, abs_below, lt, mul};

/// An encoder step above this multiple of the maximum speed is a sensor fault.
pub const SENSOR_SPEED_FACTOR: f32 = 4.0;
/// Sustained over-rating time before a supply fault, s.
pub const SUPPLY_WINDOW_S: f32 = 0.25;
/// Fraction of the supply voltage that counts as a large voltage for the stall check.
pub const STALL_VOLTAGE_FRACTION: f32 = 0.5;
/// Below this speed the flywheel counts as not moving for the stall check, rad/s.
pub const STALL_SPEED_RAD_S: f32 = 2.0;
/// How long a large voltage may produce no motion, s.
pub const STALL_WINDOW_S: f32 = 0.2;
/// A forward voltage above this counts for the reverse-motion check, V (a third of
/// the open-loop pulse's limit, well above the estimator's noise at rest).
pub const REVERSE_VOLTAGE_V: f32 = 1.0;
/// How long the speed may move against a forward voltage before the reverse-motion
/// trip, s (100 ticks at 2 kHz: long enough for a noisy estimate at rest, short
/// enough that full voltage on the paper's motor reaches about 150 rad/s).
pub const REVERSE_WINDOW_S: f32 = 0.05;

/// What the checks look at in one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyInputs {
    /// Estimated speed, rad/s.
    pub speed_rad_s: f32,
    /// Measured current, A.
    pub current_a: f32,
    /// Encoder counts since the previous tick.
    pub step_counts: i32,
    /// Voltage applied during the last period, V.
    pub applied_v: f32,
}

/// Fixed thresholds derived from the device parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyLimits {
    max_step_counts: f32,
    /// `max_step_counts` rounded down, when below 2^24 (where every count converts to
    /// f32 exactly): the encoder check then compares integers, with the same outcome.
    max_step_whole: Option<u32>,
    supply_ticks: u32,
    stall_ticks: u32,
    stall_speed: f32,
    /// The stall check's voltage threshold, [`STALL_VOLTAGE_FRACTION`] of the supply
    /// (the limits' `supply_voltage_v`): a product taken once, not on every tick at
    /// rest.
    stall_voltage_v: f32,
    /// `-stall_speed`: the reverse-motion check compares with it directly.
    reverse_speed: f32,
    reverse_ticks: u32,
}

impl SafetyLimits {
    /// Thresholds for `limits`, `counts_per_rev`, a tick of `ts_s` and an estimator
    /// resolution of `resolution_rad_s`.
    pub fn new(limits: &Limits, counts_per_rev: u32, ts_s: f32, resolution_rad_s: f32) -> Self {
        let counts_per_rad = counts_per_rev.max(1) as f32 / (2.0 * core::f32::consts::PI);
        let max_step = SENSOR_SPEED_FACTOR * limits.max_speed_rad_s * counts_per_rad * ts_s;
        let ticks = |s: f32| libm::ceilf(s / ts_s).clamp(1.0, u32::MAX as f32) as u32;
        let max_step_counts = if max_step.is_finite() {
            max_step.max(8.0)
        } else {
            8.0
        };
        let stall_speed = STALL_SPEED_RAD_S.max(2.0 * resolution_rad_s);
        Self {
            max_step_counts,
            max_step_whole: (max_step_counts < 16_777_216.0).then_some(max_step_counts as u32),
            supply_ticks: ticks(SUPPLY_WINDOW_S),
            stall_ticks: ticks(STALL_WINDOW_S),
            stall_speed,
            stall_voltage_v: mul(STALL_VOLTAGE_FRACTION, limits.supply_voltage_v),
            reverse_speed: -stall_speed,
            reverse_ticks: ticks(REVERSE_WINDOW_S),
        }
    }
}

/// The time-windowed part of the checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SafetyMonitor {
    supply_over: u32,
    stalled: u32,
    reversed: u32,
}

impl SafetyMonitor {
    /// Runs every check in the order of the module docs; the first that trips is
    /// returned with the offending value (rad/s, A, counts or V). The supply check
    /// reads `limits`; the stall's voltage threshold is `fixed`'s, taken from the
    /// limits it was made with (the same ones on the device).
    pub fn check(
        &mut self,
        input: &SafetyInputs,
        config: &Config,
        limits: &Limits,
        fixed: &SafetyLimits,
    ) -> Option<(FaultCode, f32)> {
        if !input.current_a.is_finite() {
            return Some((FaultCode::Sensor, input.current_a));
        }
        let jump = match fixed.max_step_whole {
            Some(whole) => input.step_counts.unsigned_abs() > whole,
            None => (input.step_counts as f32).abs() > fixed.max_step_counts,
        };
        if jump {
            return Some((FaultCode::Sensor, input.step_counts as f32));
        }
        if abs_above(input.speed_rad_s, config.max_speed_rad_s) {
            return Some((FaultCode::Overspeed, input.speed_rad_s));
        }
        if abs_above(input.current_a, config.max_current_a) {
            return Some((FaultCode::Overcurrent, input.current_a));
        }
        // Above the rating and drawing (voltage and current of the same sign); the
        // product only when the rating is passed.
        if abs_above(input.current_a, limits.supply_current_a)
            && lt(0.0, mul(input.applied_v, input.current_a))
        {
            self.supply_over = self.supply_over.saturating_add(1);
        } else {
            self.supply_over = 0;
        }
        if self.supply_over >= fixed.supply_ticks {
            return Some((FaultCode::Supply, input.current_a));
        }
        // Not moving under a large voltage; the voltage's threshold only when not moving.
        if abs_below(input.speed_rad_s, fixed.stall_speed)
            && abs_at_least(input.applied_v, fixed.stall_voltage_v)
        {
            self.stalled = self.stalled.saturating_add(1);
        } else {
            self.stalled = 0;
        }
        if self.stalled >= fixed.stall_ticks {
            return Some((FaultCode::Stall, input.applied_v));
        }
        // Turning backwards under a forward voltage: the speed first, which is not
        // backwards on a sound bench, so most ticks pay one compare.
        if lt(input.speed_rad_s, fixed.reverse_speed) && lt(REVERSE_VOLTAGE_V, input.applied_v) {
            self.reversed = self.reversed.saturating_add(1);
        } else {
            self.reversed = 0;
        }
        if self.reversed >= fixed.reverse_ticks {
            return Some((FaultCode::ReverseMotion, input.speed_rad_s));
        }
        None
    }

    /// Forgets the windows (after a fault is cleared).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DeviceParams;

    fn quiet(step_counts: i32) -> SafetyInputs {
        SafetyInputs {
            speed_rad_s: 10.0,
            current_a: 0.1,
            step_counts,
            applied_v: 1.0,
        }
    }

    /// The encoder check compares whole counts when it can, with the outcome of the
    /// f32 comparison, at and around the threshold and at the extremes.
    #[test]
    fn the_encoder_check_trips_exactly_where_the_f32_comparison_does() {
        let p = DeviceParams::mkr1000_default();
        let c = p.default_config;
        for max_speed in [p.limits.max_speed_rad_s, 1234.5, 3.0e9] {
            let limits = Limits {
                max_speed_rad_s: max_speed,
                ..p.limits
            };
            let fixed = SafetyLimits::new(&limits, p.counts_per_rev, p.sample_time_s(), 0.77);
            assert_eq!(fixed.max_step_whole.is_some(), max_speed < 1.0e6);
            let edge = fixed.max_step_counts.min(2.0e9) as i64;
            let near = (edge - 3..=edge + 3).chain(-edge - 3..=-edge + 3);
            let extremes = [
                0,
                1,
                -1,
                i32::MAX as i64,
                i32::MIN as i64,
                16_777_217,
                -16_777_217,
            ];
            for n in near.chain(extremes) {
                let Ok(n) = i32::try_from(n) else { continue };
                let want = (n as f32).abs() > fixed.max_step_counts;
                let got = SafetyMonitor::default().check(&quiet(n), &c, &limits, &fixed);
                assert_eq!(
                    got == Some((FaultCode::Sensor, n as f32)),
                    want,
                    "{n} counts against {}",
                    fixed.max_step_counts
                );
            }
        }
    }
}
