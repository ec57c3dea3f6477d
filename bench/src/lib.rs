//! The hopbench host library: physics model and planner, device sessions, recording,
//! replay and campaigns. The `hopbench` binary is a thin command line over it.
#![warn(missing_docs)]

pub mod campaign;
pub mod cli;
pub mod codec;
pub mod daemon;
pub mod experiment;
pub mod identify;
pub mod mock;
pub mod model;
pub mod recorder;
pub mod recording;
pub mod replay;
pub mod session;
pub mod transport;
