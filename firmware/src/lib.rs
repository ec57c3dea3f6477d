//! The flywheel controller's logic, free of any HAL so that it runs unchanged on the
//! MKR1000, in host unit tests and inside the hopbench mock device.
//!
//! - [`hardware`]: the traits the board and the mock implement.
//! - [`params`]: device facts and the compiled-in default gains.
//! - [`estimator`]: speed from encoder counts over a sliding window.
//! - [`controller`]: `u = -K x + G r`, saturation, no reverse spin.
//! - [`profile`]: Idle -> SpinUp -> Hold -> Brake -> Idle, Stopping, Fault.
//! - [`safety`]: overspeed, overcurrent, stall, supply and sensor checks.
//! - [`watchdog`]: host silence, in ticks.
//! - [`step`]: the pure control step `control(core, inputs, ctx)`.
//! - [`link`]: counters, replies, events and telemetry batching.
//! - [`firmware`]: [`Firmware`], which ties them together behind `tick()`/`receive()`.
#![no_std]
#![warn(missing_docs)]

pub mod controller;
pub mod estimator;
pub mod firmware;
pub mod hardware;
pub mod link;
pub mod params;
pub mod profile;
pub mod safety;
pub mod step;
pub mod watchdog;

pub use firmware::Firmware;
pub use hardware::{CurrentSensor, Encoder, MotorDriver, Transmit};
pub use params::DeviceParams;
