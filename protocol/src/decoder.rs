//! Streaming frame decoder for both ends of the link.
//!
//! Feed it byte chunks of any size; it returns one outcome at a time (a frame, an
//! error, or "need more bytes") together with the input it has not read yet, as
//! postcard-rpc's accumulator does. It buffers at most one frame ([`MAX_FRAME_LEN`]
//! bytes), resynchronises at the next `0x00` after garbage or an oversize run, and
//! never panics.

use serde::de::DeserializeOwned;

use crate::frame::{check_raw, parse_checked, FrameError, CRC_LEN, MAX_FRAME_LEN};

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

/// What [`Decoder::collect`] did with its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Collect {
    /// Every byte was buffered; no frame is complete yet.
    More,
    /// A frame is complete and held for [`Decoder::check`] (the bytes after its
    /// delimiter were not read).
    Frame,
    /// An oversize run ended (the bytes after its delimiter were not read); the
    /// decoder is empty again.
    Oversize,
}

/// Where the frame a [`Decoder`] holds stands, for a device that decodes it in
/// stages over several calls ([`Decoder::collect`], [`Decoder::check`],
/// [`Decoder::parse`]), each stage costing about its length in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Collecting bytes up to the next delimiter.
    Collecting,
    /// A complete frame of `len` COBS bytes waits for [`Decoder::check`].
    Collected {
        /// Its COBS length (no delimiter).
        len: usize,
    },
    /// A frame of `len` raw bytes passed its checks and waits for [`Decoder::parse`].
    Checked {
        /// Its raw length (version byte to CRC).
        len: usize,
    },
}

/// Accumulates bytes up to each `0x00` delimiter and decodes the frame before it.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: [u8; MAX_FRAME_LEN],
    len: usize,
    overflowed: bool,
    stage: Stage,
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
            stage: Stage::Collecting,
        }
    }

    /// Drops any partial or held frame (after a reconnect).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
        self.stage = Stage::Collecting;
    }

    /// Bytes of an unfinished frame currently buffered.
    pub fn buffered(&self) -> usize {
        self.len
    }

    /// Where the held frame stands (see [`Stage`]).
    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// Reads `input` up to and including the first delimiter that ends a non-empty
    /// frame and returns the outcome with the unread rest. Empty frames (repeated
    /// delimiters) are skipped silently: senders may use `0x00` as a sync filler.
    pub fn feed<'a, M: DeserializeOwned>(&mut self, input: &'a [u8]) -> FeedResult<'a, M> {
        let (collected, used) = self.collect(input);
        let rest = &input[used.min(input.len())..];
        let error = match collected {
            Collect::More => return FeedResult::Consumed,
            Collect::Oversize => FrameError::Oversize,
            Collect::Frame => match self.check() {
                Ok(()) => match self.parse::<M>() {
                    Some(Ok(frame)) => return FeedResult::Frame { frame, rest },
                    Some(Err(error)) => error,
                    None => FrameError::Undecodable,
                },
                Err(error) => error,
            },
        };
        FeedResult::Error { error, rest }
    }

    /// The first stage of [`Decoder::feed`]: buffers `input` up to and including the
    /// first delimiter that ends a non-empty frame (empty frames are skipped) and
    /// returns what happened and how many bytes it read. While a frame is held
    /// ([`Decoder::stage`] not `Collecting`) it reads nothing and returns
    /// [`Collect::Frame`].
    pub fn collect(&mut self, input: &[u8]) -> (Collect, usize) {
        if self.stage != Stage::Collecting {
            return (Collect::Frame, 0);
        }
        let mut used = 0;
        loop {
            let rest = &input[used.min(input.len())..];
            let Some(pos) = rest.iter().position(|&b| b == 0) else {
                self.push(rest);
                return (Collect::More, input.len());
            };
            self.push(&rest[..pos]);
            used += pos + 1;
            if self.overflowed {
                self.reset();
                return (Collect::Oversize, used);
            }
            if self.len == 0 {
                continue;
            }
            self.stage = Stage::Collected { len: self.len };
            self.len = 0;
            return (Collect::Frame, used);
        }
    }

    /// The second stage: COBS-decodes the collected frame in place and checks its
    /// length, CRC and version ([`crate::decode_raw`]'s checks, in its order). On an
    /// error the frame is dropped; nothing happens unless a frame was collected.
    pub fn check(&mut self) -> Result<(), FrameError> {
        let Stage::Collected { len } = self.stage else {
            return Ok(());
        };
        self.stage = Stage::Collecting;
        let buf = self.buf.get_mut(..len).ok_or(FrameError::Oversize)?;
        let n = cobs_decode_in_place(buf).ok_or(FrameError::BadCobs)?;
        let raw = buf.get(..n).ok_or(FrameError::BadCobs)?;
        check_raw(raw)?;
        self.stage = Stage::Checked { len: n };
        Ok(())
    }

    /// The first byte of the checked frame's message: its variant's index in postcard
    /// (one varint byte for an enum of fewer than 128 variants), read after the
    /// version byte and the sequence number without parsing the message, so a device
    /// can tell an urgent request from one that may wait for its next tick. `None`
    /// unless a frame passed [`Decoder::check`] (or it holds no message byte).
    pub fn checked_tag(&self) -> Option<u8> {
        let Stage::Checked { len } = self.stage else {
            return None;
        };
        let payload = self.buf.get(1..len.saturating_sub(CRC_LEN))?;
        // The sequence number: a varint of at most 5 bytes, each but the last with
        // its top bit set.
        let seq_len = payload.iter().take(5).position(|&b| b & 0x80 == 0)? + 1;
        payload.get(seq_len).copied()
    }

    /// The last stage: reads the checked frame's message (postcard) and empties the
    /// decoder; `None` unless a frame passed [`Decoder::check`].
    pub fn parse<M: DeserializeOwned>(&mut self) -> Option<Result<Decoded<M>, FrameError>> {
        let Stage::Checked { len } = self.stage else {
            return None;
        };
        self.stage = Stage::Collecting;
        let raw = self.buf.get(..len)?;
        Some(parse_checked(raw).map(|(seq, message)| Decoded { seq, message }))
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
pub(crate) fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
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

    /// The tag read from a checked frame is the first postcard byte of its message,
    /// whatever the sequence number's length; nothing before a frame is checked.
    #[test]
    fn the_checked_tag_is_the_messages_variant_index() {
        use crate::{encode_frame, HostMessage};
        let messages = [
            HostMessage::Hello {
                protocol_version: 3,
            },
            HostMessage::Ping { nonce: 0 },
            HostMessage::Stop,
            HostMessage::EmergencyStop,
            HostMessage::Heartbeat,
            HostMessage::GetStatus,
            HostMessage::ClearFault,
        ];
        for message in &messages {
            let mut body = [0u8; 16];
            let want = postcard::to_slice(message, &mut body).unwrap()[0];
            for seq in [0u32, 1, 127, 128, 16_384, u32::MAX] {
                let mut frame = [0u8; MAX_FRAME_LEN];
                let n = encode_frame(seq, message, &mut frame).unwrap();
                let mut d = Decoder::new();
                assert_eq!(d.checked_tag(), None);
                assert_eq!(d.collect(&frame[..n]), (Collect::Frame, n));
                assert_eq!(d.checked_tag(), None, "collected, not checked");
                d.check().unwrap();
                assert_eq!(d.checked_tag(), Some(want), "{message:?} seq {seq}");
                assert!(matches!(d.parse::<HostMessage>(), Some(Ok(_))));
                assert_eq!(d.checked_tag(), None, "parsed");
            }
        }
    }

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

    /// Decodes `input` in stages, handed over in pieces of `chunk` bytes, the way a
    /// device does over ticks: the outcomes in order.
    fn staged(
        input: &[u8],
        chunk: usize,
    ) -> std::vec::Vec<Result<Decoded<crate::HostMessage>, FrameError>> {
        let mut d = Decoder::new();
        let mut out = std::vec::Vec::new();
        let mut at = 0;
        loop {
            match d.stage() {
                Stage::Collecting => {
                    let end = (at + chunk).min(input.len());
                    if at == end {
                        return out;
                    }
                    let (what, used) = d.collect(&input[at..end]);
                    assert!(used > 0 && at + used <= end);
                    at += used;
                    match what {
                        Collect::More => assert_eq!(at, end),
                        Collect::Frame => assert_ne!(d.stage(), Stage::Collecting),
                        Collect::Oversize => out.push(Err(FrameError::Oversize)),
                    }
                }
                Stage::Collected { .. } => {
                    // Nothing is read while a frame is held.
                    assert_eq!(d.collect(&[1, 0]), (Collect::Frame, 0));
                    if let Err(e) = d.check() {
                        out.push(Err(e));
                    }
                }
                Stage::Checked { .. } => {
                    assert_eq!(d.collect(&[1, 0]), (Collect::Frame, 0));
                    out.push(d.parse().expect("a checked frame"));
                }
            }
        }
    }

    fn fed(input: &[u8]) -> std::vec::Vec<Result<Decoded<crate::HostMessage>, FrameError>> {
        let mut out = std::vec::Vec::new();
        Decoder::new().feed_all(input, |r| out.push(r));
        out
    }

    proptest! {
        /// Frames, garbage, extra delimiters, oversize runs and corrupted frames, in any
        /// order: decoding them in stages, in pieces of any size, gives what `feed`
        /// gives.
        #[test]
        fn staged_decoding_gives_what_feed_gives(
            parts in proptest::collection::vec((0u8..6, any::<u32>(), 1usize..400), 0..12),
            chunk in 1usize..80,
        ) {
            let mut input = std::vec::Vec::new();
            for (kind, x, n) in parts {
                let ping = crate::HostMessage::Ping { nonce: x };
                match kind {
                    0 | 1 => input.extend(crate::frame::encode_frame_vec(x, &ping).unwrap()),
                    2 => input.extend(crate::frame::encode_frame_vec(
                        x,
                        &crate::HostMessage::Configure(crate::Config {
                            k1: 0.05,
                            k2: 0.0,
                            g: x as f32,
                            ki: 0.0,
                            sample_time_us: 500,
                            max_speed_rad_s: 400.0,
                            max_voltage_v: 12.0,
                            max_current_a: 2.0,
                            telemetry_decimation: 1,
                            watchdog_timeout_ms: n as u32,
                        }),
                    ).unwrap()),
                    3 => {
                        let mut f = crate::frame::encode_frame_vec(x, &ping).unwrap();
                        let i = (x as usize) % (f.len() - 1);
                        f[i] = f[i].wrapping_add(1).max(1);
                        input.extend(f);
                    }
                    4 => input.extend(std::iter::repeat_n((x as u8) | 1, n)),
                    _ => input.push(0),
                }
            }
            prop_assert_eq!(staged(&input, chunk), fed(&input));
        }
    }
}
