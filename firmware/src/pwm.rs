//! The bridge's PWM: a signed voltage as duty counts on the BTS7960's two inputs.
//!
//! Positive voltage drives RPWM, negative LPWM, the other input held at 0. The duty
//! is the voltage over the supply, clamped to full, rounded to the nearest of the
//! timer's `steps` (the MKR1000's TCC0 has 2400 at 20 kHz); the mock's PWM
//! quantizes the same way. Anything that is not a finite voltage over a finite,
//! positive supply gives 0 on both inputs.

/// Duty counts (RPWM, LPWM), each 0 to `steps` (0 to 100 %), for `volts` on a
/// `supply_v` supply.
pub fn bridge_duty(volts: f32, supply_v: f32, steps: u32) -> (u32, u32) {
    if !volts.is_finite() || !supply_v.is_finite() || supply_v <= 0.0 {
        return (0, 0);
    }
    let frac = (volts / supply_v).clamp(-1.0, 1.0);
    let magnitude = if frac < 0.0 { -frac } else { frac };
    // The float to integer cast saturates; `min` keeps rounding inside the range.
    let duty = ((magnitude * steps as f32 + 0.5) as u32).min(steps);
    if frac >= 0.0 {
        (duty, 0)
    } else {
        (0, duty)
    }
}
