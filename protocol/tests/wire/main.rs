//! Wire-format tests: round trips, golden bytes, worst-case sizes, error paths.

mod errors;
mod golden;
mod roundtrip;
mod size;
mod strategies;

use hopbench_protocol::*;

/// Every outcome of feeding `bytes` to a fresh decoder, in order.
pub fn decode_all<M: serde::de::DeserializeOwned>(
    bytes: &[u8],
) -> Vec<Result<Decoded<M>, FrameError>> {
    let mut decoder = Decoder::new();
    let mut out = Vec::new();
    decoder.feed_all(bytes, |r| out.push(r));
    out
}

/// Encodes one frame into a `Vec`.
pub fn wire_of<M: serde::Serialize>(seq: u32, message: &M) -> Vec<u8> {
    frame::encode_frame_vec(seq, message).expect("every message fits a frame")
}

/// Wraps an arbitrary raw body (version byte included) in a valid CRC, COBS and
/// the delimiter, as a sender would: the way to build frames encode_frame refuses.
pub fn wrap_raw(body: &[u8], fingerprint: u32) -> Vec<u8> {
    let mut digest = frame::CRC.digest();
    digest.update(&fingerprint.to_le_bytes());
    digest.update(body);
    let mut raw = body.to_vec();
    raw.extend_from_slice(&digest.finalize().to_le_bytes());
    let mut wire = vec![0u8; cobs::max_encoding_length(raw.len()) + 1];
    let n = cobs::encode(&raw, &mut wire);
    wire.truncate(n);
    wire.push(0);
    wire
}
