//! End-to-end tests: one binary, a module per topic.
mod campaign;
mod common;
mod daemon;
mod decisions;
mod identify;
mod model;
mod recording;
mod replay;
mod sample;
mod traverse;
