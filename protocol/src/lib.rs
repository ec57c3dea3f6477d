//! The hopbench wire protocol, shared by the firmware and the host.
//!
//! Every message exchanged between the bench host and the flywheel controller is
//! defined once, in [`message`]. A message travels in a [`frame`]: a version byte,
//! the sender's sequence number and the postcard-encoded message, followed by a
//! CRC-32 seeded with the [`SCHEMA_FINGERPRINT`], all COBS-encoded and closed by a
//! `0x00` delimiter. The streaming [`decoder`] turns arbitrary byte chunks back into
//! frames or typed errors and never panics. `PROTOCOL.md` documents every byte.
//!
//! The crate is `no_std` without allocation; the `std` feature adds host helpers.
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(missing_docs)]

pub mod counters;
pub mod decoder;
pub mod fingerprint;
pub mod frame;
pub mod message;
pub mod stream;
pub mod sync;

pub use counters::{LinkCounters, SeqTracker};
pub use decoder::{Collect, Decoded, Decoder, FeedResult, Stage};
pub use fingerprint::SCHEMA_FINGERPRINT;
pub use frame::{
    decode_raw, encode_frame, encode_frame_with, encode_raw_with, finish_raw_in_place, EncodeError,
    FrameError, MAX_FRAME_LEN, PROTOCOL_VERSION,
};
pub use message::*;
pub use stream::{CobsWriter, TelemetryFrame};
