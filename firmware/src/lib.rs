//! The flywheel controller's logic, free of any HAL so that it runs unchanged on the
//! MKR1000, in host unit tests and inside the hopbench mock device.
//!
//! - [`hardware`]: the traits the board and the mock implement.
//! - [`params`]: device facts and the compiled-in default gains.
//! - [`estimator`]: speed from encoder counts over a sliding window.
//! - [`controller`]: `u = -K x + G r` with integral action and anti-windup,
//!   saturation, no reverse spin.
//! - [`profile`]: Idle -> SpinUp -> Hold -> Brake -> Idle, Stopping, Fault, and the
//!   open-loop pulse.
//! - [`safety`]: overspeed, overcurrent, stall, supply, sensor and reverse-motion
//!   checks.
//! - [`watchdog`]: host silence, in ticks.
//! - [`soft_f32`]: exact f32 multiply and add, fast on a core without an FPU.
//! - [`step`]: the pure control step `control(core, inputs, ctx)`.
//! - [`link`]: counters, replies, events and telemetry batching.
//! - [`firmware`]: [`Firmware`], which ties them together behind `tick()`/`receive()`.
//! - [`safe_state`]: the bridge's safe state for panic, fault and boot handlers.
//! - [`tick_timing`]: tick overruns and the longest tick, from the period timer.
//! - [`hw_watchdog`]: when the board may feed its hardware watchdog.
//! - [`quadrature`]: A/B decoding with lost-edge detection.
//! - [`pwm`]: a signed voltage as duty counts on the bridge's two inputs.
//! - [`queues`]: the lock-free byte queues between the board's USB and its tick.
//! - [`bootloader`]: the 1200-baud touch that asks for the SAM-BA bootloader.
#![no_std]
#![warn(missing_docs)]

pub mod bootloader;
pub mod controller;
pub mod estimator;
pub mod firmware;
pub mod hardware;
pub mod hw_watchdog;
pub mod link;
pub mod params;
pub mod profile;
pub mod pwm;
pub mod quadrature;
pub mod queues;
pub mod safe_state;
pub mod safety;
pub mod soft_f32;
pub mod step;
pub mod tick_timing;
pub mod watchdog;

pub use firmware::Firmware;
pub use hardware::{CurrentSensor, Encoder, MotorDriver, Transmit};
pub use params::DeviceParams;
pub use safe_state::{enter_safe_state, SafeStateOutputs};
pub use tick_timing::{TickClock, TickMonitor, TickTiming};
