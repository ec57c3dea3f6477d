//! The recording format of hopbench and everything that reads or writes it.
//!
//! - [`schema`]: channels, message records and their JSON Schemas (the contract
//!   Foxglove, Python and replay read);
//! - [`writer`]: the MCAP writer of one experiment;
//! - [`reader`]: the streaming reader, with [`telemetry_json`] its fast sample parser;
//! - [`measurement`]: the one measurement of omega_f and braking time from samples;
//! - [`metadata`]: the metadata records a recording says about itself;
//! - [`synthetic`]: recordings made from formulas, for tests and benchmarks.
#![warn(missing_docs)]

pub mod measurement;
pub mod metadata;
pub mod reader;
pub mod schema;
pub mod synthetic;
pub mod telemetry_json;
pub mod writer;

pub use schema::*;
