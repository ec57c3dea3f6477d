//! The flywheel controller's logic, free of any HAL so that it runs unchanged on the
//! MKR1000, in host unit tests and inside the hopbench mock device.
#![no_std]
