//! Frame layout: how one message becomes bytes on the wire, and back.
//!
//! ```text
//! raw   = version (1 B) | postcard(seq: u32 varint, message) | crc32 (4 B, little endian)
//! crc32 = CRC-32/ISO-HDLC over fingerprint (4 B, little endian) | version | postcard bytes
//! wire  = COBS(raw) | 0x00
//! ```
//!
//! Seeding the CRC with the [`SCHEMA_FINGERPRINT`] means a peer built from other
//! message definitions fails every CRC instead of misreading fields. A wire frame,
//! delimiter included, is at most [`MAX_FRAME_LEN`] bytes.

use crc::{Crc, CRC_32_ISO_HDLC};
use serde::{de::DeserializeOwned, Serialize};

use crate::stream::{cobs_in_place, crc_update, crc_value, SEEDED};

/// Version of the frame layout and message set; bumped on every incompatible change.
pub const PROTOCOL_VERSION: u8 = 3;

/// Longest frame on the wire, COBS overhead and the `0x00` delimiter included.
pub const MAX_FRAME_LEN: usize = 320;

/// Longest raw (pre-COBS) frame that still fits [`MAX_FRAME_LEN`] once encoded.
pub const MAX_RAW_LEN: usize = MAX_FRAME_LEN - 1 - (MAX_FRAME_LEN / 254 + 1);

/// Shortest possible raw frame: version, a one-byte sequence number, a one-byte
/// message tag and the CRC.
pub const MIN_RAW_LEN: usize = 1 + 1 + 1 + CRC_LEN;

pub(crate) const CRC_LEN: usize = 4;

// The largest raw frame, COBS-encoded, plus its delimiter must fit MAX_FRAME_LEN.
const _: () = assert!(cobs::max_encoding_length(MAX_RAW_LEN) < MAX_FRAME_LEN);

/// Lookup table of [`CRC`]: slice-by-16 (16 KiB) on the host, where it makes the CRC
/// about twice as fast; one 1 KiB byte-wise table on the device, where flash counts.
/// Both compute the same CRC.
#[cfg(feature = "std")]
pub type CrcTable = crc::Table<16>;
/// Lookup table of [`CRC`]: slice-by-16 (16 KiB) on the host, where it makes the CRC
/// about twice as fast; one 1 KiB byte-wise table on the device, where flash counts.
/// Both compute the same CRC.
#[cfg(not(feature = "std"))]
pub type CrcTable = crc::Table<1>;

/// The CRC used by every frame: CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init
/// 0xFFFFFFFF, xorout 0xFFFFFFFF), as in Ethernet and zlib.
pub const CRC: Crc<u32, CrcTable> = Crc::<u32, CrcTable>::new(&CRC_32_ISO_HDLC);

/// Why received bytes did not yield a frame. Each has its counter in
/// [`crate::LinkCounters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The bytes between two delimiters are not valid COBS.
    #[error("invalid COBS encoding")]
    BadCobs,
    /// The CRC does not match the content (corruption, truncation, or a peer with a
    /// different schema fingerprint).
    #[error("CRC mismatch")]
    BadCrc,
    /// [`MAX_FRAME_LEN`] bytes or more without a delimiter (a frame longer than
    /// [`MAX_FRAME_LEN`] with it); skipped to the next delimiter.
    #[error("frame longer than {MAX_FRAME_LEN} bytes")]
    Oversize,
    /// The CRC matched but the payload is not a message of this protocol.
    #[error("payload does not decode as a message")]
    Undecodable,
    /// The frame was written by a peer speaking another protocol version.
    #[error("protocol version {got}, expected {PROTOCOL_VERSION}")]
    WrongVersion {
        /// The version byte the frame carried.
        got: u8,
    },
}

/// Why a message could not be framed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The message does not fit in [`MAX_RAW_LEN`] bytes.
    #[error("message longer than the maximum frame")]
    TooLong,
    /// The output buffer is shorter than the encoded frame.
    #[error("output buffer too small")]
    BufferTooSmall,
}

/// [`CRC`] of the fingerprint and `body`: the fingerprint's part is computed at
/// compile time, the rest byte by byte with the same table.
fn crc_of(body: &[u8]) -> u32 {
    crc_value(crc_update(SEEDED, body))
}

/// Where [`encode_frame`] builds the raw frame in `out` before COBS-encoding it in place
/// towards the front: one byte for the first COBS code, one for the code a full block
/// of 254 bytes adds (a raw frame has fewer than 2 x 254 bytes).
const IN_PLACE_AT: usize = 2;
const _: () = assert!(IN_PLACE_AT > MAX_RAW_LEN / 254);

/// Completes a frame whose body (sequence number and message, `body_len` bytes)
/// stands at `out[IN_PLACE_AT + 1..]`: the version byte before it, the CRC after it,
/// COBS in place and the trailing `0x00`; returns the frame's length.
#[inline(always)]
fn close_in_place(out: &mut [u8], body_len: usize) -> Result<usize, EncodeError> {
    let raw_len = raw_in_place(out, body_len);
    finish_raw_in_place(out, raw_len)
}

/// The version byte before the body at `out[IN_PLACE_AT + 1..]` and the CRC after
/// it; returns the raw frame's length.
#[inline(always)]
fn raw_in_place(out: &mut [u8], body_len: usize) -> usize {
    out[IN_PLACE_AT] = PROTOCOL_VERSION;
    let crc_at = IN_PLACE_AT + 1 + body_len;
    let crc = crc_of(&out[IN_PLACE_AT..crc_at]);
    out[crc_at..crc_at + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    1 + body_len + CRC_LEN
}

/// The second half of [`encode_frame_with`] after [`encode_raw_with`]: COBS-encodes
/// the raw frame of `raw_len` bytes that [`encode_raw_with`] left in `out`, in place,
/// and appends the `0x00` delimiter; returns the wire frame's length. So that a
/// device can spread a frame's encode over two calls (the same bytes: the tests
/// compare).
pub fn finish_raw_in_place(out: &mut [u8], raw_len: usize) -> Result<usize, EncodeError> {
    let n = cobs_in_place(out, IN_PLACE_AT, raw_len)?;
    let delim = out.get_mut(n).ok_or(EncodeError::BufferTooSmall)?;
    *delim = 0;
    Ok(n + 1)
}

/// Encodes `message` with sequence number `seq` into `out` as a complete wire frame
/// (COBS and the trailing `0x00` included) and returns its length. `out` of
/// [`MAX_FRAME_LEN`] bytes always suffices.
///
/// The raw frame is written into `out` itself and COBS-encoded in place: no other
/// buffer is filled or cleared.
pub fn encode_frame<M: Serialize>(
    seq: u32,
    message: &M,
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    let end = out.len().min(IN_PLACE_AT + MAX_RAW_LEN);
    let body = out
        .get_mut(IN_PLACE_AT + 1..end.saturating_sub(CRC_LEN))
        .and_then(|room| postcard::to_slice(&(seq, message), room).ok())
        .map(|b| b.len());
    let Some(body_len) = body else {
        // Too long for the frame, or for `out` alone: say which.
        return Err(
            if end == IN_PLACE_AT + MAX_RAW_LEN || !fits_raw(seq, message) {
                EncodeError::TooLong
            } else {
                EncodeError::BufferTooSmall
            },
        );
    };
    close_in_place(out, body_len)
}

/// Encodes a frame whose message's postcard bytes `body` writes, with sequence number
/// `seq`, into `out` (as [`encode_frame`]: COBS and the trailing `0x00` included) and
/// returns its length. `body` gets the room left for the message and returns the
/// length it wrote, or `None` if it did not fit; the frame is then
/// [`EncodeError::TooLong`] when `out` held a frame of the longest size, else
/// [`EncodeError::BufferTooSmall`]. For a device that writes its few messages field by
/// field instead of through serde's generic path (the same bytes, its tests compare).
pub fn encode_frame_with(
    seq: u32,
    out: &mut [u8],
    body: impl FnOnce(&mut [u8]) -> Option<usize>,
) -> Result<usize, EncodeError> {
    let raw_len = encode_raw_with(seq, out, body)?;
    finish_raw_in_place(out, raw_len)
}

/// The first half of [`encode_frame_with`]: the raw frame (version byte, sequence
/// number, the message `body` writes, CRC) in `out`, not yet COBS-encoded; returns
/// its length, for [`finish_raw_in_place`]. Errors as [`encode_frame_with`].
#[inline(always)]
pub fn encode_raw_with(
    seq: u32,
    out: &mut [u8],
    body: impl FnOnce(&mut [u8]) -> Option<usize>,
) -> Result<usize, EncodeError> {
    let end = out.len().min(IN_PLACE_AT + MAX_RAW_LEN);
    let too_short = if end == IN_PLACE_AT + MAX_RAW_LEN {
        EncodeError::TooLong
    } else {
        EncodeError::BufferTooSmall
    };
    let room = out
        .get_mut(IN_PLACE_AT + 1..end.saturating_sub(CRC_LEN))
        .ok_or(too_short)?;
    let seq_len = crate::stream::varint32_into(seq, room).ok_or(too_short)?;
    let msg_len = room
        .get_mut(seq_len..)
        .and_then(body)
        .filter(|&n| seq_len + n <= room.len())
        .ok_or(too_short)?;
    let body_len = seq_len + msg_len;
    Ok(raw_in_place(out, body_len))
}

/// Whether `(seq, message)` fits a raw frame (only asked when `out` was too short to
/// tell).
fn fits_raw<M: Serialize>(seq: u32, message: &M) -> bool {
    let mut raw = [0u8; MAX_RAW_LEN];
    postcard::to_slice(&(seq, message), &mut raw[1..MAX_RAW_LEN - CRC_LEN]).is_ok()
}

/// Encodes a frame into a new `Vec` (host convenience).
#[cfg(feature = "std")]
pub fn encode_frame_vec<M: Serialize>(
    seq: u32,
    message: &M,
) -> Result<std::vec::Vec<u8>, EncodeError> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(seq, message, &mut out)?;
    Ok(out[..n].to_vec())
}

/// Checks and decodes one raw (already COBS-decoded) frame into its sequence number
/// and message.
///
/// The checks run in this order: a frame too short for a version byte and a CRC is
/// [`FrameError::BadCrc`] (or [`FrameError::WrongVersion`] if its first byte is not
/// [`PROTOCOL_VERSION`]); a CRC mismatch is [`FrameError::WrongVersion`] when the
/// version byte differs (a peer of another version seeds its CRC with another
/// fingerprint) and [`FrameError::BadCrc`] otherwise; a matching CRC with another
/// version byte is [`FrameError::WrongVersion`]; a payload that is not exactly one
/// `(u32, M)` in postcard, with no byte left over, is [`FrameError::Undecodable`].
pub fn decode_raw<M: DeserializeOwned>(raw: &[u8]) -> Result<(u32, M), FrameError> {
    check_raw(raw)?;
    parse_checked(raw)
}

/// The checks of [`decode_raw`] before its postcard step (length, CRC, version), in
/// its order and with its errors.
pub(crate) fn check_raw(raw: &[u8]) -> Result<(), FrameError> {
    // Too short to hold a version byte and a CRC: nothing to check.
    if raw.len() <= CRC_LEN {
        return Err(match raw.first() {
            Some(&v) if v != PROTOCOL_VERSION => FrameError::WrongVersion { got: v },
            _ => FrameError::BadCrc,
        });
    }
    let (body, crc_bytes) = raw.split_at(raw.len() - CRC_LEN);
    let mut crc = [0u8; CRC_LEN];
    crc.copy_from_slice(crc_bytes);
    if crc_of(body) != u32::from_le_bytes(crc) {
        // A peer of another version seeds its CRC with another fingerprint, so its
        // frames fail here; the version byte says which version it speaks.
        return Err(if body[0] != PROTOCOL_VERSION {
            FrameError::WrongVersion { got: body[0] }
        } else {
            FrameError::BadCrc
        });
    }
    if body[0] != PROTOCOL_VERSION {
        return Err(FrameError::WrongVersion { got: body[0] });
    }
    Ok(())
}

/// The postcard step of [`decode_raw`], for a frame [`check_raw`] passed.
pub(crate) fn parse_checked<M: DeserializeOwned>(raw: &[u8]) -> Result<(u32, M), FrameError> {
    let payload = raw
        .get(1..raw.len().saturating_sub(CRC_LEN))
        .ok_or(FrameError::Undecodable)?;
    match postcard::take_from_bytes::<(u32, M)>(payload) {
        Ok((decoded, [])) => Ok(decoded),
        _ => Err(FrameError::Undecodable),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fingerprint::SCHEMA_FINGERPRINT;

    /// COBS never grows a raw frame of up to MAX_RAW_LEN bytes past the room left
    /// for it, whatever its zeros: the worst case for each length is no zero at all.
    #[test]
    fn cobs_of_every_raw_length_fits_the_frame() {
        let mut out = [0u8; MAX_FRAME_LEN];
        for len in 0..=MAX_RAW_LEN {
            for fill in [0x00u8, 0x01, 0xff] {
                let raw = [fill; MAX_RAW_LEN];
                let n = cobs::try_encode(&raw[..len], &mut out[..MAX_FRAME_LEN - 1])
                    .unwrap_or_else(|_| panic!("raw length {len} of {fill:#04x} overflows"));
                assert!(n < MAX_FRAME_LEN, "raw length {len}: {n} B encoded");
            }
        }
    }

    /// The host's and the device's CRC tables compute the same CRC, and it is
    /// CRC-32/ISO-HDLC (check value of "123456789").
    #[test]
    fn crc_tables_agree() {
        let byte_wise = Crc::<u32, crc::Table<1>>::new(&CRC_32_ISO_HDLC);
        assert_eq!(CRC.checksum(b"123456789"), 0xcbf4_3926);
        let data: [u8; 300] = core::array::from_fn(|i| (i * 151 % 256) as u8);
        for len in 0..data.len() {
            assert_eq!(CRC.checksum(&data[..len]), byte_wise.checksum(&data[..len]));
        }
    }

    /// The frames' own CRC (seed register computed at compile time, slicing by 4)
    /// is the crc crate's CRC of the fingerprint and the body.
    #[test]
    fn frame_crc_is_the_crc_of_fingerprint_and_body() {
        let data: [u8; 300] = core::array::from_fn(|i| (i * 151 % 256) as u8);
        for len in 0..data.len() {
            let mut digest = CRC.digest();
            digest.update(&SCHEMA_FINGERPRINT.to_le_bytes());
            digest.update(&data[..len]);
            assert_eq!(crc_of(&data[..len]), digest.finalize(), "length {len}");
        }
    }

    #[test]
    fn short_raw_frames_are_rejected_by_version_then_crc() {
        assert_eq!(decode_raw::<u8>(&[]), Err(FrameError::BadCrc));
        assert_eq!(
            decode_raw::<u8>(&[PROTOCOL_VERSION, 0, 0]),
            Err(FrameError::BadCrc)
        );
        assert_eq!(
            decode_raw::<u8>(&[7, 0, 0]),
            Err(FrameError::WrongVersion { got: 7 })
        );
    }

    /// A body written by hand gives encode_frame's frame of the same bytes, and a body
    /// that does not fit is TooLong into a full-size buffer, BufferTooSmall into a
    /// shorter one.
    #[test]
    fn encode_frame_with_is_encode_frame_of_the_same_bytes() {
        for len in [0usize, 1, 7, 100, 250, 251, 260, 300] {
            let m: std::vec::Vec<u8> = (0..len).map(|i| (i % 7) as u8 * 40).collect();
            // postcard writes a byte slice as its varint length and its bytes.
            let mut pc = std::vec::Vec::new();
            pc.extend(postcard::to_stdvec(&m.as_slice()).unwrap());
            for seq in [0u32, 127, 128, 300, u32::MAX] {
                let mut want = [0u8; MAX_FRAME_LEN];
                let expected = encode_frame(seq, &m.as_slice(), &mut want);
                let mut got = [0u8; MAX_FRAME_LEN];
                let n = encode_frame_with(seq, &mut got, |room| {
                    let dst = room.get_mut(..pc.len())?;
                    dst.copy_from_slice(&pc);
                    Some(pc.len())
                });
                match expected {
                    Ok(k) => assert_eq!(&got[..n.unwrap()], &want[..k], "length {len}"),
                    Err(e) => assert_eq!(n, Err(e), "length {len}"),
                }
            }
        }
        let mut out = [0u8; MAX_FRAME_LEN];
        assert_eq!(
            encode_frame_with(1, &mut out, |_| None),
            Err(EncodeError::TooLong)
        );
        let mut short = [0u8; 10];
        assert_eq!(
            encode_frame_with(1, &mut short, |_| None),
            Err(EncodeError::BufferTooSmall)
        );
        // A body claiming more than its room is refused, not sliced past it.
        assert_eq!(
            encode_frame_with(1, &mut short, |room| Some(room.len() + 1)),
            Err(EncodeError::BufferTooSmall)
        );
    }

    /// encode_frame builds, in place, what postcard, the crc crate and the cobs crate
    /// give, for short and long messages and buffers of every length around the frame's.
    #[test]
    fn encode_frame_is_postcard_crc_and_cobs() {
        let reference = |seq: u32, m: &[u8]| -> std::vec::Vec<u8> {
            let mut raw = std::vec![PROTOCOL_VERSION];
            raw.extend(postcard::to_stdvec(&(seq, m)).unwrap());
            let mut digest = CRC.digest();
            digest.update(&SCHEMA_FINGERPRINT.to_le_bytes());
            digest.update(&raw);
            raw.extend(digest.finalize().to_le_bytes());
            let mut out = std::vec![0u8; cobs::max_encoding_length(raw.len())];
            let n = cobs::try_encode(&raw, &mut out).unwrap();
            out.truncate(n);
            out.push(0);
            out
        };
        for len in [0usize, 1, 7, 100, 240, 249, 250, 251, 260, 300, 305] {
            let m: std::vec::Vec<u8> = (0..len).map(|i| (i % 9) as u8 * 31).collect();
            let ones = std::vec![0xffu8; len];
            for msg in [&m, &ones] {
                for seq in [0u32, 300, u32::MAX] {
                    let want = reference(seq, msg);
                    let mut out = [0u8; MAX_FRAME_LEN];
                    let got = encode_frame(seq, &msg.as_slice(), &mut out);
                    if want.len() - 1 > cobs::max_encoding_length(MAX_RAW_LEN)
                        || 1 + postcard::to_stdvec(&(seq, msg.as_slice())).unwrap().len() + CRC_LEN
                            > MAX_RAW_LEN
                    {
                        assert_eq!(got, Err(EncodeError::TooLong), "length {len}");
                        continue;
                    }
                    assert_eq!(&out[..got.unwrap()], &want[..], "length {len}");
                    for short in want.len().saturating_sub(3)..want.len() {
                        let mut out = std::vec![0u8; short];
                        assert_eq!(
                            encode_frame(seq, &msg.as_slice(), &mut out),
                            Err(EncodeError::BufferTooSmall),
                            "length {len} into {short}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn encode_reports_a_short_output_buffer() {
        let mut out = [0u8; 8];
        assert_eq!(
            encode_frame(1, &[0u32; 4], &mut out),
            Err(EncodeError::BufferTooSmall)
        );
        let mut big = [0u8; MAX_FRAME_LEN];
        assert_eq!(
            encode_frame(1, &[[0xffu8; 32]; MAX_RAW_LEN / 32 + 1], &mut big),
            Err(EncodeError::TooLong)
        );
    }
}
