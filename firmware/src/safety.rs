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

use hopbench_protocol::{Config, FaultCode, Limits};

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
    supply_ticks: u32,
    stall_ticks: u32,
    stall_speed: f32,
}

impl SafetyLimits {
    /// Thresholds for `limits`, `counts_per_rev`, a tick of `ts_s` and an estimator
    /// resolution of `resolution_rad_s`.
    pub fn new(limits: &Limits, counts_per_rev: u32, ts_s: f32, resolution_rad_s: f32) -> Self {
        let counts_per_rad = counts_per_rev.max(1) as f32 / (2.0 * core::f32::consts::PI);
        let max_step = SENSOR_SPEED_FACTOR * limits.max_speed_rad_s * counts_per_rad * ts_s;
        let ticks = |s: f32| libm::ceilf(s / ts_s).clamp(1.0, u32::MAX as f32) as u32;
        Self {
            max_step_counts: if max_step.is_finite() {
                max_step.max(8.0)
            } else {
                8.0
            },
            supply_ticks: ticks(SUPPLY_WINDOW_S),
            stall_ticks: ticks(STALL_WINDOW_S),
            stall_speed: STALL_SPEED_RAD_S.max(2.0 * resolution_rad_s),
        }
    }
}

/// The time-windowed part of the checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SafetyMonitor {
    supply_over: u32,
    stalled: u32,
}

impl SafetyMonitor {
    /// Runs every check in the order of the module docs; the first that trips is
    /// returned with the offending value (rad/s, A, counts or V).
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
        if (input.step_counts as f32).abs() > fixed.max_step_counts {
            return Some((FaultCode::Sensor, input.step_counts as f32));
        }
        if input.speed_rad_s.abs() > config.max_speed_rad_s {
            return Some((FaultCode::Overspeed, input.speed_rad_s));
        }
        if input.current_a.abs() > config.max_current_a {
            return Some((FaultCode::Overcurrent, input.current_a));
        }
        let drawing = input.applied_v * input.current_a > 0.0;
        if drawing && input.current_a.abs() > limits.supply_current_a {
            self.supply_over = self.supply_over.saturating_add(1);
        } else {
            self.supply_over = 0;
        }
        if self.supply_over >= fixed.supply_ticks {
            return Some((FaultCode::Supply, input.current_a));
        }
        let large = input.applied_v.abs() >= STALL_VOLTAGE_FRACTION * limits.supply_voltage_v;
        if large && input.speed_rad_s.abs() < fixed.stall_speed {
            self.stalled = self.stalled.saturating_add(1);
        } else {
            self.stalled = 0;
        }
        if self.stalled >= fixed.stall_ticks {
            return Some((FaultCode::Stall, input.applied_v));
        }
        None
    }

    /// Forgets the windows (after a fault is cleared).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}
