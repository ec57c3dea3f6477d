//! Feeds arbitrary bytes, cut into arbitrary chunks, to a host-side and a
//! device-side decoder and checks the decoder's invariants:
//! - it never panics and never buffers more than one frame;
//! - every accepted frame re-encodes, and that decodes to the same frame;
//! - chunking does not matter: the outcomes equal those of one whole feed;
//! - after a delimiter, a good frame always decodes (resynchronisation).
#![no_main]

use arbitrary::Arbitrary;
use hopbench_protocol::{
    encode_frame, Decoded, Decoder, DeviceMessage, FeedResult, FrameError, HostMessage,
    MAX_FRAME_LEN,
};
use libfuzzer_sys::fuzz_target;
use serde::{de::DeserializeOwned, Serialize};

#[derive(Arbitrary, Debug)]
struct Input {
    bytes: Vec<u8>,
    /// Chunk lengths, applied cyclically (0 is read as 1).
    chunks: Vec<u8>,
}

fuzz_target!(|input: Input| {
    check::<HostMessage>(&input, &HostMessage::Heartbeat);
    check::<DeviceMessage>(&input, &DeviceMessage::Ack { seq: 0xfeed });
});

fn check<M>(input: &Input, good: &M)
where
    M: Serialize + DeserializeOwned + PartialEq + core::fmt::Debug,
{
    let whole = feed_chunked::<M>(&input.bytes, &[]);
    let chunked = feed_chunked::<M>(&input.bytes, &input.chunks);
    assert_eq!(whole, chunked, "outcome depends on chunking");

    // Every accepted frame re-encodes, and the re-encoding decodes to the same
    // frame (postcard accepts over-long varints, so the bytes may differ).
    for frame in whole.iter().flatten() {
        let mut out = [0u8; MAX_FRAME_LEN];
        let n =
            encode_frame(frame.seq, &frame.message, &mut out).expect("decoded frames re-encode");
        let again = feed_chunked::<M>(&out[..n], &[]);
        assert_eq!(again.len(), 1);
        assert_eq!(again[0].as_ref().ok(), Some(frame), "re-encoding differs");
    }

    // A delimiter then a good frame always decodes.
    let mut stream = input.bytes.clone();
    stream.push(0);
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(42, good, &mut out).unwrap();
    stream.extend_from_slice(&out[..n]);
    let outcomes = feed_chunked::<M>(&stream, &input.chunks);
    match outcomes.last() {
        Some(Ok(Decoded { seq: 42, message })) if message == good => {}
        other => panic!("no resync: {other:?}"),
    }
}

fn feed_chunked<M: DeserializeOwned>(
    bytes: &[u8],
    chunks: &[u8],
) -> Vec<Result<Decoded<M>, FrameError>> {
    let mut decoder = Decoder::new();
    let mut outcomes = Vec::new();
    let mut rest = bytes;
    let mut i = 0;
    while !rest.is_empty() {
        let len = if chunks.is_empty() {
            rest.len()
        } else {
            usize::from(chunks[i % chunks.len()].max(1)).min(rest.len())
        };
        i += 1;
        let (mut piece, tail) = rest.split_at(len);
        rest = tail;
        loop {
            match decoder.feed::<M>(piece) {
                FeedResult::Consumed => break,
                FeedResult::Frame { frame, rest } => {
                    outcomes.push(Ok(frame));
                    piece = rest;
                }
                FeedResult::Error { error, rest } => {
                    outcomes.push(Err(error));
                    piece = rest;
                }
            }
            assert!(
                decoder.buffered() < MAX_FRAME_LEN,
                "buffer grew past a frame"
            );
        }
        assert!(
            decoder.buffered() < MAX_FRAME_LEN,
            "buffer grew past a frame"
        );
    }
    outcomes
}
