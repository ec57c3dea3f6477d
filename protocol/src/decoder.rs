//! Streaming frame decoder for both ends of the link.
//!
//! Feed it byte chunks of any size; it returns one outcome at a time (a frame, an
//! error, or "need more bytes") together with the input it has not read yet, as
//! postcard-rpc's accumulator does. It buffers at most one frame ([`MAX_FRAME_LEN`]
//! bytes), resynchronises at the next `0x00` after garbage or an oversize run, and
//! never panics.

use serde::de::DeserializeOwned;

use crate::frame::{decode_raw, FrameError, MAX_FRAME_LEN};

/// A frame that passed every check.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded<M> {
    /// The sender's sequence number for this frame.
    pub seq: u32,
    /// The message.
    pub message: M,
}

/// The outcome of one [`Decoder::feed`] call.
#[derive(Debug, PartialEq)]
pub enum FeedResult<'a, M> {
    /// Every input byte was buffered; no frame is complete yet.
    Consumed,
    /// A frame completed; `rest` is the input after its delimiter.
    Frame {
        /// The decoded frame.
        frame: Decoded<M>,
        /// Unread input.
        rest: &'a [u8],
    },
    /// A frame completed but was rejected; `rest` is the input after its delimiter.
    Error {
        /// Why it was rejected.
        error: FrameError,
        /// Unread input.
        rest: &'a [u8],
    },
}

/// Accumulates bytes up to each `0x00` delimiter and decodes the frame before it.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: [u8; MAX_FRAME_LEN],
    len: usize,
    overflowed: bool,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_FRAME_LEN],
            len: 0,
            overflowed: false,
        }
    }

    /// Drops any partial frame (after a reconnect).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
    }

    /// Bytes of an unfinished frame currently buffered.
    pub fn buffered(&self) -> usize {
        self.len
    }

    /// Reads `input` up to and including the first delimiter that ends a non-empty
    /// frame and returns the outcome with the unread rest. Empty frames (repeated
    /// delimiters) are skipped silently: senders may use `0x00` as a sync filler.
    pub fn feed<'a, M: DeserializeOwned>(&mut self, mut input: &'a [u8]) -> FeedResult<'a, M> {
        loop {
            let Some(pos) = input.iter().position(|&b| b == 0) else {
                self.push(input);
                return FeedResult::Consumed;
            };
            let (chunk, after) = input.split_at(pos);
            let rest = &after[1..];
            self.push(chunk);
            if self.overflowed {
                self.reset();
                return FeedResult::Error {
                    error: FrameError::Oversize,
                    rest,
                };
            }
            if self.len == 0 {
                input = rest;
                continue;
            }
            let len = self.len;
            self.len = 0;
            let outcome = match cobs_decode_in_place(&mut self.buf[..len]) {
                Some(n) => decode_raw::<M>(&self.buf[..n]),
                None => Err(FrameError::BadCobs),
            };
            return match outcome {
                Ok((seq, message)) => FeedResult::Frame {
                    frame: Decoded { seq, message },
                    rest,
                },
                Err(error) => FeedResult::Error { error, rest },
            };
        }
    }

    /// Feeds all of `input`, calling `on_frame` once per outcome in order.
    pub fn feed_all<M: DeserializeOwned>(
        &mut self,
        mut input: &[u8],
        mut on_frame: impl FnMut(Result<Decoded<M>, FrameError>),
    ) {
        loop {
            match self.feed::<M>(input) {
                FeedResult::Consumed => return,
                FeedResult::Frame { frame, rest } => {
                    on_frame(Ok(frame));
                    input = rest;
                }
                FeedResult::Error { error, rest } => {
                    on_frame(Err(error));
                    input = rest;
                }
            }
        }
    }

    fn push(&mut self, bytes: &[u8]) {
        if self.overflowed {
            return;
        }
        // A frame must leave room for its delimiter within MAX_FRAME_LEN.
        if self.len + bytes.len() >= MAX_FRAME_LEN {
            self.overflowed = true;
            self.len = 0;
            return;
        }
        self.buf[self.len..self.len + bytes.len()].copy_from_slice(bytes);
        self.len += bytes.len();
    }
}

/// COBS-decodes `buf` in place and returns the decoded length, `None` where
/// `cobs::decode_in_place` fails: what that gives for a frame without its delimiter
/// (`buf` holds no zero: the decoder splits the input at them), without its search
/// for a terminator and its per-byte bounds checks (the output never overtakes
/// the input, being one byte behind it per block).
fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
    let end = buf.len();
    if end == 0 {
        return None;
    }
    let (mut src, mut dst) = (0usize, 0usize);
    while src < end {
        // `buf` holds no zero: every code is at least 1.
        let code = usize::from(buf[src]);
        let next = src + code;
        if next > end {
            return None;
        }
        src += 1;
        // A byte loop: runs are short, and a call to memmove costs more than it.
        // Forwards: the output is behind the input; `src < next <= end` needs no
        // check, `dst < src` one.
        while src < next {
            buf[dst] = buf[src];
            dst += 1;
            src += 1;
        }
        if code != 0xFF && src < end {
            buf[dst] = 0;
            dst += 1;
        }
    }
    Some(dst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(encoded: &[u8]) {
        let mut want = encoded.to_vec();
        let want_n = cobs::decode_in_place(&mut want).ok();
        let mut got = encoded.to_vec();
        let got_n = cobs_decode_in_place(&mut got);
        assert_eq!(got_n, want_n, "{encoded:?}");
        if let Some(n) = got_n {
            assert_eq!(got[..n], want[..n], "{encoded:?}");
        }
    }

    /// Valid encodings of every length around the block boundaries.
    #[test]
    fn decodes_what_the_cobs_crate_decodes() {
        for len in 0..=600usize {
            for pattern in 0..3 {
                let raw: std::vec::Vec<u8> = (0..len)
                    .map(|i| match pattern {
                        0 => 0x55,
                        1 => (i % 5 != 2) as u8 * (i as u8 | 1),
                        _ => 0,
                    })
                    .collect();
                let mut enc = std::vec![0u8; cobs::max_encoding_length(len)];
                let n = cobs::encode(&raw, &mut enc);
                check(&enc[..n]);
                let mut got = enc[..n].to_vec();
                let m = cobs_decode_in_place(&mut got).unwrap();
                assert_eq!(&got[..m], &raw[..], "length {len}, pattern {pattern}");
            }
        }
    }

    /// Empty input and codes that run past the end fail as the cobs crate fails.
    #[test]
    fn rejects_what_the_cobs_crate_rejects() {
        for bad in [&[][..], &[5, 1, 2], &[0xFF, 1], &[2, 7, 9, 3]] {
            check(bad);
            assert_eq!(cobs_decode_in_place(&mut bad.to_vec()), None, "{bad:?}");
        }
    }

    proptest! {
        /// Any input without a zero (what the decoder hands it): the same result.
        #[test]
        fn any_zero_free_input_decodes_as_the_cobs_crate_decodes(
            bytes in proptest::collection::vec(1u8..=255, 0..700)
        ) {
            check(&bytes);
        }
    }
}
