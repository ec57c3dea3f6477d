//! The link to a device: bytes (transports), frames (codec) and requests (session).
pub mod codec;
pub mod session;
pub mod transport;
