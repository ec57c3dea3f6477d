//! End-to-end tests: one binary, a module per topic.
mod brake_verdict;
mod campaign;
mod common;
mod controller_choice;
mod daemon;
mod decisions;
mod identify;
mod link_faults;
mod model;
mod recording;
mod replay;
mod replay_compare;
mod replay_damaged;
mod sample;
mod selftest;
mod traverse;
