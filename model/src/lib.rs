//! The paper's physics: parameters, DC motor, speed controller design, hop model and
//! the jump planner. Pure computation, no I/O besides reading a parameter file.
#![warn(missing_docs)]

pub mod design;
pub mod experiment;
pub mod hop;
pub mod mock;
pub mod motor;
pub mod params;
pub mod planner;
