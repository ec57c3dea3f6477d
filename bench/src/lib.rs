//! The bench layer of hopbench: everything between a device's bytes and a scored
//! campaign.
//!
//! - [`link`]: the framed codec, the session (handshake, requests, telemetry) and the
//!   transports (serial port, PTY, in-process mock);
//! - [`experiment`]: one spin-up, hold and brake on an open session, recorded;
//! - [`campaign`]: campaign files, plans, the journal and the runner; traverses;
//! - [`replay`]: scoring recordings through the ballistic and leverage models;
//! - [`identify`]: fitting the motor's parameters to recordings;
//! - [`selftest`]: commissioning checks of a bench, open loop first.
//!
//! It depends on the model, the recording format and the mock device, never on the
//! daemon or the command line.
#![warn(missing_docs)]

pub mod campaign;
pub mod closed_loop;
pub mod experiment;
pub mod identify;
pub mod link;
pub mod replay;
pub mod selftest;
