//! End-to-end tests: one binary, a module per topic.
mod common;
mod daemon;
mod model;
