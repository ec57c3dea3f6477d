//! The bridge's safe state: what the board applies when nothing else can be trusted
//! (a panic, a HardFault, an unexpected interrupt, the jump to the bootloader) and
//! first thing at boot, before any clock is set up.
//!
//! The board implements [`SafeStateOutputs`] with raw port and timer register writes,
//! because the handlers that call it cannot rely on any driver, lock or heap state;
//! [`enter_safe_state`] fixes the order, which host tests check through a fake.

/// The outputs the safe state acts on. Every method must work from any state of the
/// chip (drivers half set up, a lock held, interrupts masked) and be idempotent.
pub trait SafeStateOutputs {
    /// Drives both bridge enables (BTS7960 R_EN and L_EN) low: both half-bridges go
    /// high-impedance and the motor coasts, whatever the PWM inputs do.
    fn disable_bridge(&mut self);
    /// Takes both PWM pins (RPWM, LPWM) off the PWM timer and drives them low.
    fn pwm_pins_low(&mut self);
    /// Stops the PWM timer (a no-op if it is not clocked or not running).
    fn stop_pwm_timer(&mut self);
}

/// One step of the safe state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeStep {
    /// [`SafeStateOutputs::disable_bridge`].
    DisableBridge,
    /// [`SafeStateOutputs::pwm_pins_low`].
    PwmPinsLow,
    /// [`SafeStateOutputs::stop_pwm_timer`].
    StopPwmTimer,
}

/// The order [`enter_safe_state`] applies the steps in. The enables go first: they
/// alone turn the bridge off, so a second fault part-way through still leaves it off;
/// the PWM pins next, so the bridge inputs are low should an enable be re-asserted;
/// the timer last, since with its pins taken away it drives nothing.
pub const SAFE_STATE_SEQUENCE: [SafeStep; 3] = [
    SafeStep::DisableBridge,
    SafeStep::PwmPinsLow,
    SafeStep::StopPwmTimer,
];

/// Applies one step.
pub fn apply(out: &mut impl SafeStateOutputs, step: SafeStep) {
    match step {
        SafeStep::DisableBridge => out.disable_bridge(),
        SafeStep::PwmPinsLow => out.pwm_pins_low(),
        SafeStep::StopPwmTimer => out.stop_pwm_timer(),
    }
}

/// Puts the bridge in its safe state: every step of [`SAFE_STATE_SEQUENCE`], in order.
/// The caller then resets the chip (or, at boot, goes on with the set-up).
pub fn enter_safe_state(out: &mut impl SafeStateOutputs) {
    for step in SAFE_STATE_SEQUENCE {
        apply(out, step);
    }
}
