//! The discrete state feedback `u = -K x + G r` (paper dC19) with x = [omega, i],
//! saturated at the configured maximum voltage.

use hopbench_protocol::Config;

use crate::soft_f32::{add, is_nan, le, lt, mul};

/// The voltage the state feedback asks for, saturated to `±config.max_voltage_v`.
/// A non-finite result (which validated gains and checked sensors cannot produce)
/// gives 0 V rather than an undefined PWM.
pub fn state_feedback(config: &Config, speed_rad_s: f32, current_a: f32, reference: f32) -> f32 {
    let x = add(mul(config.k1, speed_rad_s), mul(config.k2, current_a));
    let u = add(-x, mul(config.g, reference));
    saturate(u, config.max_voltage_v)
}

/// Clamps `volts` to `±limit`; NaN (in either) becomes 0 V.
pub fn saturate(volts: f32, limit: f32) -> f32 {
    // A NaN limit fails `limit > 0.0` too; clamp then has ordered bounds.
    let limit_ok = lt(0.0, limit);
    if is_nan(volts) || !limit_ok {
        return 0.0;
    }
    if lt(limit, volts.abs()) {
        limit.copysign(volts)
    } else {
        volts
    }
}

/// Voltage allowed when the flywheel must not turn backwards: a braking (negative)
/// voltage only while the predicted speed is still above zero; otherwise 0 V, which
/// with the bridge enabled shorts the winding and brakes without reversing.
pub fn no_reverse(volts: f32, predicted_speed_rad_s: f32) -> f32 {
    if lt(volts, 0.0) && le(predicted_speed_rad_s, 0.0) {
        0.0
    } else {
        volts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        crate::DeviceParams::mkr1000_default().default_config
    }

    #[test]
    fn law_is_minus_k_x_plus_g_r() {
        let c = Config {
            k1: 0.5,
            k2: 2.0,
            g: 1.0,
            ..cfg()
        };
        assert!((state_feedback(&c, 2.0, 0.5, 5.0) - 3.0).abs() < 1e-6);
    }

    #[test]
    fn saturates_and_rejects_nan() {
        let c = cfg();
        assert_eq!(state_feedback(&c, 0.0, 0.0, 1e6), c.max_voltage_v);
        assert_eq!(state_feedback(&c, 0.0, 0.0, -1e6), -c.max_voltage_v);
        assert_eq!(state_feedback(&c, f32::NAN, 0.0, 1.0), 0.0);
        assert_eq!(saturate(f32::INFINITY, 24.0), 24.0);
        assert_eq!(saturate(1.0, f32::NAN), 0.0);
    }

    #[test]
    fn no_negative_voltage_at_or_below_zero_speed() {
        assert_eq!(no_reverse(-5.0, 0.0), 0.0);
        assert_eq!(no_reverse(-5.0, 1.0), -5.0);
        assert_eq!(no_reverse(5.0, -1.0), 5.0);
    }
}
