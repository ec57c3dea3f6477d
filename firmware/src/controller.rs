//! The discrete state feedback `u = -K x + G r` (paper dC19) with x = [omega, i],
//! saturated at the configured maximum voltage, and its integral action: the
//! integrator state `z` (in volts) adds `ki` times the integral of the speed error,
//! `u = -K x + G r + z`, `z' = z + ki Ts (r - omega)` ([`integrate`]).
//!
//! Anti-windup is conditional integration (clamping): the integrator holds its value
//! on a tick where the voltage actually applied differs from the law's (the
//! saturation at the configured maximum voltage, or the no-reverse rule) or where the
//! measured current is at the supply's current limit, and the error would push it
//! further the same way. It was chosen over back-calculation because it needs no
//! tuning gain of its own, stops the windup on the first clipped tick (the supply
//! limit is a hard wall here: beyond it more voltage gives no more torque), and costs
//! one multiply-add and a few comparisons, no division, on the Cortex-M0.

use hopbench_protocol::Config;

use crate::soft_f32::{add, is_nan, le, lt, mul};

/// The voltage the state feedback asks for, saturated to `±config.max_voltage_v`.
/// A non-finite result (which validated gains and checked sensors cannot produce)
/// gives 0 V rather than an undefined PWM.
pub fn state_feedback(config: &Config, speed_rad_s: f32, current_a: f32, reference: f32) -> f32 {
    let u = integral_law(config, 0.0, speed_rad_s, current_a, reference);
    saturate(u, config.max_voltage_v)
}

/// The law's voltage with integral action before any limit: `-(k1 omega + k2 i) +
/// g r + integral_v` (the tick's arithmetic, [`crate::soft_f32`]; [`state_feedback`]
/// is this law without integrator, saturated).
pub fn integral_law(
    config: &Config,
    integral_v: f32,
    speed_rad_s: f32,
    current_a: f32,
    reference: f32,
) -> f32 {
    law_with_reference_term(
        config,
        integral_v,
        speed_rad_s,
        current_a,
        mul(config.g, reference),
    )
}

/// [`integral_law`] with the reference's term `g r` given (`reference_v`, the same
/// product): the control step takes it once per reference instead of every tick
/// while the reference stays the same.
pub fn law_with_reference_term(
    config: &Config,
    integral_v: f32,
    speed_rad_s: f32,
    current_a: f32,
    reference_v: f32,
) -> f32 {
    let x = add(mul(config.k1, speed_rad_s), mul(config.k2, current_a));
    let law = add(-x, reference_v);
    // Adding +0 (an integrator that has not moved, or no integral gain) gives the
    // law itself, except for a NaN or a -0 (which the sum makes +0): those add.
    if integral_v.to_bits() == 0 && !is_nan(law) && law.to_bits() != 0x8000_0000 {
        law
    } else {
        add(law, integral_v)
    }
}

/// The integrator after one tick: `integral_v + per_tick (reference - speed)`, where
/// `per_tick` is `ki` times the control period, unless the actuator is at a limit in
/// the direction of the step (see the module docs): the `applied_v` differs from the
/// law's `wanted_v`, or the current is at `current_limit_a`. A non-finite step (no
/// finite sensor gives one) leaves the integrator as it was.
pub fn integrate(
    integral_v: f32,
    step: f32,
    wanted_v: f32,
    applied_v: f32,
    current_a: f32,
    current_limit_a: f32,
) -> f32 {
    let held = if lt(0.0, step) {
        lt(applied_v, wanted_v) || le(current_limit_a, current_a)
    } else if lt(step, 0.0) {
        lt(wanted_v, applied_v) || le(current_a, -current_limit_a)
    } else {
        // Zero or NaN: nothing to add.
        true
    };
    if held {
        integral_v
    } else {
        add(integral_v, step)
    }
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
    fn integral_law_adds_the_integrator() {
        let c = Config {
            k1: 0.5,
            k2: 2.0,
            g: 1.0,
            ..cfg()
        };
        assert!((integral_law(&c, 1.5, 2.0, 0.5, 5.0) - 4.5).abs() < 1e-6);
    }

    /// The law with a +0 integrator is the sum with it, bit for bit: a -0 law
    /// becomes +0, a -0 integrator is added.
    #[test]
    fn a_zero_integrator_is_added_as_the_sum_would() {
        let zero_law = Config {
            k1: 0.0,
            k2: 0.0,
            g: -1.0,
            ..cfg()
        };
        assert_eq!(integral_law(&zero_law, 0.0, 1.0, 1.0, 0.0).to_bits(), 0);
        assert_eq!(
            integral_law(&zero_law, -0.0, 1.0, 1.0, 0.0).to_bits(),
            0x8000_0000
        );
        let c = cfg();
        for (w, i, r) in [(100.0, 0.3, 120.0), (-3.0, -0.1, 0.0), (250.0, 1.5, 10.0)] {
            let sum = -(c.k1 * w + c.k2 * i) + c.g * r + 0.0;
            assert_eq!(integral_law(&c, 0.0, w, i, r).to_bits(), sum.to_bits());
        }
    }

    #[test]
    fn integrator_holds_at_a_limit_in_the_direction_of_the_step() {
        // Free: the step is added either way.
        assert_eq!(integrate(1.0, 0.25, 5.0, 5.0, 0.5, 2.0), 1.25);
        assert_eq!(integrate(1.0, -0.25, 5.0, 5.0, 0.5, 2.0), 0.75);
        // Voltage clipped high: rising is held, falling is not.
        assert_eq!(integrate(1.0, 0.25, 30.0, 24.0, 0.5, 2.0), 1.0);
        assert_eq!(integrate(1.0, -0.25, 30.0, 24.0, 0.5, 2.0), 0.75);
        // Voltage clipped low (or by the no-reverse rule): falling is held.
        assert_eq!(integrate(1.0, -0.25, -30.0, -24.0, -0.5, 2.0), 1.0);
        assert_eq!(integrate(1.0, -0.25, -3.0, 0.0, 0.0, 2.0), 1.0);
        assert_eq!(integrate(1.0, 0.25, -30.0, -24.0, -0.5, 2.0), 1.25);
        // Current at the supply's limit.
        assert_eq!(integrate(1.0, 0.25, 5.0, 5.0, 2.0, 2.0), 1.0);
        assert_eq!(integrate(1.0, -0.25, -5.0, -5.0, -2.1, 2.0), 1.0);
        assert_eq!(integrate(1.0, -0.25, 5.0, 5.0, 2.1, 2.0), 0.75);
        // NaN adds nothing.
        assert_eq!(integrate(1.0, f32::NAN, 5.0, 5.0, 0.5, 2.0), 1.0);
    }

    #[test]
    fn no_negative_voltage_at_or_below_zero_speed() {
        assert_eq!(no_reverse(-5.0, 0.0), 0.0);
        assert_eq!(no_reverse(-5.0, 1.0), -5.0);
        assert_eq!(no_reverse(5.0, -1.0), 5.0);
    }
}
