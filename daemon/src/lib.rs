//! The bench daemon: one long-lived process that owns the board, runs a persistent
//! queue of jobs (campaigns, single brakes, traverses) through the same session and
//! campaign code as the one-shot commands, and serves a local API and live views.
//!
//! - [`api`]: the requests and replies (JSON lines over a Unix socket);
//! - [`paths`], [`lock`]: where things live, and one daemon per socket and device;
//! - [`queue`]: the job queue, stored atomically in the data folder;
//! - [`device`], [`tap`]: the hold on the device, and the tap on every link to it
//!   (live feed, link health, emergency stop);
//! - [`worker`], [`exec`]: the job loop, and the executor that hands the daemon's
//!   device (or per-experiment mocks, through the tap) to the campaign runner;
//! - [`state`], [`server`]: what the tasks share, and the API listeners;
//! - [`live`], [`foxglove`]: the lossy live feed, stamped with the recordings' log
//!   times, and the Foxglove WebSocket view;
//! - [`run`]: starting, and stopping on the caller's one shutdown token.

#![warn(missing_docs)]

pub mod api;
pub mod client;
pub mod device;
pub mod exec;
pub mod foxglove;
pub mod jobs;
pub mod live;
pub mod lock;
pub mod paths;
pub mod queue;
pub mod run;
pub mod server;
pub mod state;
pub mod tap;
pub mod worker;
