//! The bench daemon: one long-lived process that owns the board, runs a persistent
//! queue of jobs (campaigns, single brakes, traverses) through the same session and
//! campaign code as the one-shot commands, and serves a local API and live views.
//!
//! - [`api`]: the requests and replies (JSON lines over a Unix socket);
//! - [`paths`], [`lock`]: where things live, and one daemon per socket and device;
//! - [`queue`]: the job queue, stored atomically in the data folder;
//! - [`live`], [`foxglove`]: the lossy live feed and the Foxglove WebSocket view.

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
