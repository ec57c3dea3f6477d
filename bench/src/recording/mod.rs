//! The recording format (channels, messages, metadata) shared by the recorder,
//! replay, identification and campaigns.
pub mod schema;

pub use schema::*;
