//! Frames built byte by byte as their content arrives: a streaming COBS encoder, the
//! frame CRC's register, and [`TelemetryFrame`], a telemetry batch encoded one sample
//! at a time so that closing the batch costs a few dozen bytes of work, not the
//! whole frame.
//!
//! The bytes are exactly those of [`crate::encode_frame`] (the tests compare them),
//! so the wire format does not depend on which path built a frame.
//!
//! A telemetry frame's raw bytes start with a prefix that is only known when the batch
//! is sent: the version byte, the sequence number (a varint), the message tag and the
//! number of samples. The samples are encoded, CRC'd and COBS'd as they come, after a
//! prefix *assumed* at the first sample (the transmitter's next sequence number then,
//! a full batch). When the batch closes with another prefix:
//!
//! - the CRC is corrected without reading the samples again: the CRC register is
//!   linear, so the register after `prefix | samples` is that after the assumed prefix
//!   and the samples, XOR the difference of the two prefixes' registers advanced over
//!   as many zero bytes as there are sample bytes (one table step per byte);
//! - the COBS output is written with the prefix right-aligned before the samples, at
//!   the same place in the output as in the raw bytes, with room before it for the
//!   longest prefix: the samples' encoded bytes do not move when the prefix changes
//!   length. Only the prefix's bytes and codes, and the code of its last block (whose
//!   length is the distance to the samples' first zero, read from the code written
//!   there), are rewritten: a dozen bytes, whatever the prefix (another varint length
//!   of the sequence number, or to or from 0, because a reply was sent while the batch
//!   was open). A frame long enough for a full COBS block (254 non-zero bytes) could
//!   have its blocks' boundaries moved by another prefix length: it is re-encoded.

use crate::fingerprint::SCHEMA_FINGERPRINT;
use crate::frame::{EncodeError, CRC_LEN, MAX_FRAME_LEN, MAX_RAW_LEN, PROTOCOL_VERSION};
use crate::message::{Sample, TELEMETRY_BATCH_MAX};

/// CRC-32/ISO-HDLC's polynomial, reflected.
const POLY_REFLECTED: u32 = 0xEDB8_8320;

const fn crc_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut r = i as u32;
        let mut bit = 0;
        while bit < 8 {
            r = if r & 1 != 0 {
                (r >> 1) ^ POLY_REFLECTED
            } else {
                r >> 1
            };
            bit += 1;
        }
        table[i] = r;
        i += 1;
    }
    table
}

/// The byte-wise table of [`crate::frame::CRC`] (1 KiB, in flash on the device).
static CRC_TABLE: [u32; 256] = crc_table();

/// The tables of four bytes at a time ("slicing by 4"): `crc_word_tables()[k][b]` is
/// the register `b` leaves after it and `k` zero bytes (4 KiB of flash on the
/// device). A word costs four table loads instead of four dependent byte steps:
/// about half the instructions on the M0.
const fn crc_word_tables() -> [[u32; 256]; 4] {
    let t0 = crc_table();
    let mut t = [t0; 4];
    let mut k = 1;
    while k < 4 {
        let mut i = 0;
        while i < 256 {
            let prev = t[k - 1][i];
            t[k][i] = (prev >> 8) ^ t0[(prev & 0xff) as usize];
            i += 1;
        }
        k += 1;
    }
    t
}

/// [`crc_word_tables`], one static each: each table's address is then one literal
/// load on the M0, not an offset built in registers it has few of.
static CRC_WORD_0: [u32; 256] = crc_word_tables()[0];
static CRC_WORD_1: [u32; 256] = crc_word_tables()[1];
static CRC_WORD_2: [u32; 256] = crc_word_tables()[2];
static CRC_WORD_3: [u32; 256] = crc_word_tables()[3];

/// One byte into a CRC-32/ISO-HDLC register (reflected, no final XOR).
#[inline(always)]
fn crc_step(reg: u32, byte: u8) -> u32 {
    (reg >> 8) ^ CRC_TABLE[((reg ^ u32::from(byte)) & 0xff) as usize]
}

/// Four bytes, `word`'s little-endian bytes, into a CRC register.
#[inline(always)]
fn crc_word(reg: u32, word: u32) -> u32 {
    let x = reg ^ word;
    CRC_WORD_3[(x & 0xff) as usize]
        ^ CRC_WORD_2[((x >> 8) & 0xff) as usize]
        ^ CRC_WORD_1[((x >> 16) & 0xff) as usize]
        ^ CRC_WORD_0[(x >> 24) as usize]
}

/// `bytes` into a CRC register, four at a time where it can.
#[inline]
pub(crate) fn crc_update(mut reg: u32, bytes: &[u8]) -> u32 {
    let mut words = bytes.chunks_exact(4);
    for w in &mut words {
        reg = crc_word(reg, u32::from_le_bytes([w[0], w[1], w[2], w[3]]));
    }
    for &b in words.remainder() {
        reg = crc_step(reg, b);
    }
    reg
}

/// The register advanced over `n` zero bytes, one table step a byte (the reference
/// [`crc_zeros`] is tested against).
#[cfg(test)]
fn crc_zeros_bytewise(mut reg: u32, n: usize) -> u32 {
    for _ in 0..n {
        reg = (reg >> 8) ^ CRC_TABLE[(reg & 0xff) as usize];
    }
    reg
}

/// `a * b` modulo the CRC polynomial, both in the register's reflected bit order
/// (bit 31 is x^0), as zlib's `multmodp` computes it.
const fn mul_mod_poly(a: u32, mut b: u32) -> u32 {
    let mut m = 1u32 << 31;
    let mut p = 0u32;
    loop {
        if a & m != 0 {
            p ^= b;
            if a & (m - 1) == 0 {
                return p;
            }
        }
        m >>= 1;
        if m == 0 {
            return p;
        }
        b = if b & 1 != 0 {
            (b >> 1) ^ POLY_REFLECTED
        } else {
            b >> 1
        };
    }
}

/// The register times `x` modulo the polynomial (reflected: a shift right, and the
/// polynomial when a term left the top).
#[inline(always)]
const fn times_x(b: u32) -> u32 {
    (b >> 1) ^ (POLY_REFLECTED & 0u32.wrapping_sub(b & 1))
}

/// `REDUCE4[v]`: what the four low bits `v` of a register become, modulo the
/// polynomial, when it is multiplied by `x^4` (the rest is the register shifted right
/// by four).
static REDUCE4: [u32; 16] = {
    let mut t = [0u32; 16];
    let mut v = 0;
    while v < 16 {
        let mut r = v as u32;
        let mut k = 0;
        while k < 4 {
            r = times_x(r);
            k += 1;
        }
        t[v] = r;
        v += 1;
    }
    t
};

/// [`mul_mod_poly`] four bits of `a` at a time: the sixteen multiples of `b` by a
/// polynomial of degree under 4, then eight steps of Horner's rule (times `x^4`, one
/// table load, and the nibble's multiple). About half the instructions of the bitwise
/// loop on the M0; the tests compare the two.
fn mul_mod_poly_nibbles(a: u32, b: u32) -> u32 {
    // A nibble (a >> 28 - 4j) & 0xf holds x^4j in its bit 3 down to x^(4j+3) in bit 0.
    let b1 = times_x(b);
    let b2 = times_x(b1);
    let b3 = times_x(b2);
    let mut multiples = [0u32; 16];
    multiples[8] = b;
    multiples[4] = b1;
    multiples[2] = b2;
    multiples[1] = b3;
    let mut i: usize = 3;
    while i < 16 {
        if i & (i - 1) != 0 {
            // Not a power of two: its lowest set bit's multiple and the rest's.
            let low = i & i.wrapping_neg();
            multiples[i] = multiples[low] ^ multiples[i ^ low];
        }
        i += 1;
    }
    let mut p = 0u32;
    let mut shift = 0;
    while shift < 32 {
        // The highest terms first.
        p = (p >> 4) ^ REDUCE4[(p & 0xf) as usize];
        p ^= multiples[((a >> shift) & 0xf) as usize];
        shift += 4;
    }
    p
}

/// `x^(8n)` modulo the CRC polynomial for every `n` up to a raw frame's length: a
/// register advanced over `n` zero bytes is the register times `X8N[n]` (1.2 KiB of
/// flash on the device).
static X8N: [u32; RAW_CAP + 1] = {
    let mut t = [0u32; RAW_CAP + 1];
    t[0] = 1 << 31;
    let mut n = 1;
    while n <= RAW_CAP {
        // x^8 is bit 31 - 8.
        t[n] = mul_mod_poly(t[n - 1], 1 << 23);
        n += 1;
    }
    t
};

/// The register advanced over `n` zero bytes: one multiplication modulo the
/// polynomial (at most 32 shift-and-add steps) instead of `n` table steps, so that
/// closing a batch under another prefix than the one assumed costs the same whatever
/// the batch's length.
fn crc_zeros(reg: u32, n: usize) -> u32 {
    match X8N.get(n) {
        Some(&x) => mul_mod_poly_nibbles(x, reg),
        None => {
            // Longer than any frame: not reached; the long way.
            let mut reg = reg;
            for _ in 0..n {
                reg = (reg >> 8) ^ CRC_TABLE[(reg & 0xff) as usize];
            }
            reg
        }
    }
}

/// The frame CRC's register after its seed, the fingerprint (computed at compile time).
pub(crate) const SEEDED: u32 = {
    let table = crc_table();
    let fp = SCHEMA_FINGERPRINT.to_le_bytes();
    let mut reg = 0xFFFF_FFFFu32;
    let mut i = 0;
    while i < fp.len() {
        reg = (reg >> 8) ^ table[((reg ^ fp[i] as u32) & 0xff) as usize];
        i += 1;
    }
    reg
};

/// The CRC a frame carries, from its register.
#[inline]
pub(crate) fn crc_value(reg: u32) -> u32 {
    !reg
}

/// A COBS encoder writing into a caller's buffer, byte by byte; it writes exactly what
/// `cobs::try_encode` writes for the same input (a full run of 254 non-zero bytes
/// opens the next block only when another byte follows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CobsWriter {
    /// Where the open block's code byte goes; its non-zero bytes follow it.
    code_at: usize,
    /// Bytes written, the open block's code byte included.
    len: usize,
    /// The open block was opened by a full one (not by a zero): if it stays empty, it
    /// is not written.
    rolled: bool,
}

impl Default for CobsWriter {
    fn default() -> Self {
        Self::new()
    }
}

/// A block's code when full: 254 non-zero bytes.
const FULL_CODE: usize = 0xFF;

impl CobsWriter {
    /// Nothing written yet; the first block's code byte goes at 0.
    pub const fn new() -> Self {
        Self::starting_at(0)
    }

    /// Nothing written yet; the encoding starts at `out[at]` (its first code byte), so
    /// the encoded bytes are `out[at..len]`.
    pub(crate) const fn starting_at(at: usize) -> Self {
        Self {
            code_at: at,
            len: at + 1,
            rolled: false,
        }
    }

    /// Encodes `bytes` into `out`, after what was written before.
    pub fn write(&mut self, out: &mut [u8], bytes: &[u8]) -> Result<(), EncodeError> {
        let n = bytes.len();
        if self.len - self.code_at + n < FULL_CODE {
            if let Some(window) = out.get_mut(..self.len + n) {
                self.write_in_block(window, bytes);
                return Ok(());
            }
        }
        let (mut code_at, mut len) = (self.code_at, self.len);
        for &b in bytes {
            if b == 0 {
                // The code: the block's non-zero bytes plus one.
                *out.get_mut(code_at).ok_or(EncodeError::BufferTooSmall)? = (len - code_at) as u8;
                code_at = len;
                len += 1;
            } else {
                *out.get_mut(len).ok_or(EncodeError::BufferTooSmall)? = b;
                len += 1;
                if len - code_at == FULL_CODE {
                    // The code slot is before `len`: in `out`.
                    out[code_at] = FULL_CODE as u8;
                    code_at = len;
                    len += 1;
                }
            }
        }
        if let Some(&last) = bytes.last() {
            // An empty open block after a non-zero byte was opened by a full one.
            self.rolled = last != 0 && len == code_at + 1;
        }
        self.code_at = code_at;
        self.len = len;
        Ok(())
    }

    /// [`CobsWriter::write`] when no block fills up on the way (the open block and
    /// `bytes` stay under 254 non-zero bytes) and `out` ends where the bytes will: then
    /// raw byte i lands at `len + i`, a zero as the code slot of the block it opens,
    /// so each byte is one store and a zero one more (its block's code). Most frames
    /// are written this way.
    fn write_in_block(&mut self, out: &mut [u8], bytes: &[u8]) {
        let start = self.len;
        let mut code_at = self.code_at;
        // The open block's code slot is before the bytes' window; the codes of the
        // blocks the bytes open are inside it. Every byte is stored (a zero too: its
        // slot gets its code when its block closes), so the loop is one load, one
        // store and one test a byte; a zero also writes the closed block's code.
        let n = bytes.len();
        let (head, window) = out.split_at_mut(start.min(out.len()));
        let Some(window) = window.get_mut(..n) else {
            // `out` ends where the bytes will (the caller's window): not reached.
            return;
        };
        for i in 0..n {
            let b = bytes[i];
            window[i] = b;
            if b == 0 {
                let at = start + i;
                let code = (at - code_at) as u8;
                if code_at < start {
                    if let Some(c) = head.get_mut(code_at) {
                        *c = code;
                    }
                } else if let Some(c) = window.get_mut(code_at - start) {
                    *c = code;
                }
                code_at = at;
            }
        }
        self.code_at = code_at;
        self.len = start + n;
        if n > 0 {
            // Its last byte is a zero, or follows the open block's code: not rolled.
            self.rolled = false;
        }
    }

    /// Closes the last block and returns the encoded length (no delimiter).
    pub fn finish(&mut self, out: &mut [u8]) -> Result<usize, EncodeError> {
        if self.rolled && self.len == self.code_at + 1 {
            // Nothing after a full block: no empty block.
            return Ok(self.len - 1);
        }
        *out.get_mut(self.code_at)
            .ok_or(EncodeError::BufferTooSmall)? = (self.len - self.code_at) as u8;
        Ok(self.len)
    }
}

/// COBS-encodes `buf[from..from + n]` into the front of `buf` and returns the encoded
/// length: the output never overtakes the input, since it runs at most one byte plus
/// one per full block ahead of it (`from` must cover those: at least 1 + n / 254).
pub(crate) fn cobs_in_place(buf: &mut [u8], from: usize, n: usize) -> Result<usize, EncodeError> {
    if from <= n / (FULL_CODE - 1) || from + n > buf.len() {
        return Err(EncodeError::BufferTooSmall);
    }
    if n < FULL_CODE - 1 {
        // No block fills up: raw byte k lands at 1 + k (a zero as the code slot of
        // the block it opens), so the output is the input moved to 1 with its zeros'
        // codes filled in: one load, one store and one test a byte.
        let mut w = CobsWriter::new();
        let buf = &mut buf[..from + n];
        let mut code = 0usize;
        for k in 0..n {
            let b = buf[from + k];
            buf[1 + k] = b;
            if b == 0 {
                buf[code] = (1 + k - code) as u8;
                code = 1 + k;
            }
        }
        w.code_at = code;
        w.len = 1 + n;
        return w.finish(buf);
    }
    // Read before the output may overwrite it.
    let last = if n > 0 { buf[from + n - 1] } else { 0 };
    let (mut code_at, mut len) = (0usize, 1usize);
    for i in from..from + n {
        let b = buf[i];
        if b == 0 {
            buf[code_at] = (len - code_at) as u8;
            code_at = len;
            len += 1;
        } else {
            buf[len] = b;
            len += 1;
            if len - code_at == FULL_CODE {
                buf[code_at] = FULL_CODE as u8;
                code_at = len;
                len += 1;
            }
        }
    }
    let mut st = CobsWriter {
        code_at,
        len,
        rolled: last != 0 && len == code_at + 1,
    };
    st.finish(buf)
}

/// Message tag of [`crate::DeviceMessage::Telemetry`] in postcard (its variant index).
pub const TELEMETRY_TAG: u8 = 4;

/// Longest frame prefix: version, a 5-byte varint sequence number, tag, sample count.
const PREFIX_MAX: usize = 1 + 5 + 1 + 1;

// The sample count is one varint byte.
const _: () = assert!(TELEMETRY_BATCH_MAX < 0x80);

/// The prefix of a telemetry frame, right-aligned in `PREFIX_MAX` bytes; returns where
/// it starts.
fn prefix(seq: u32, count: u8, into: &mut [u8; PREFIX_MAX]) -> usize {
    let mut varint = [0u8; 5];
    let mut n = 0;
    let mut v = seq;
    loop {
        let byte = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            varint[n] = byte;
            n += 1;
            break;
        }
        varint[n] = byte | 0x80;
        n += 1;
    }
    let start = PREFIX_MAX - (n + 3);
    into[start] = PROTOCOL_VERSION;
    into[start + 1..start + 1 + n].copy_from_slice(&varint[..n]);
    into[PREFIX_MAX - 2] = TELEMETRY_TAG;
    into[PREFIX_MAX - 1] = count;
    start
}

/// Raw bytes of a telemetry frame: the prefix area, then the samples, then the CRC;
/// samples end early enough that the frame fits [`MAX_RAW_LEN`] with the longest
/// prefix.
const RAW_CAP: usize = MAX_RAW_LEN;

/// The encoded frame's buffer: a frame starts up to `PREFIX_MAX + 3` bytes in.
const OUT_LEN: usize = PREFIX_MAX + 3 + MAX_FRAME_LEN;

/// Where [`TelemetryFrame`] encodes, word-aligned: a frame starts on a word when
/// sent with the prefix assumed, so the transmitter's copy of it moves words, not
/// bytes (a third of the instructions on the M0).
#[derive(Debug, Clone)]
#[repr(align(4))]
struct OutBuf([u8; OUT_LEN]);

/// A [`crate::DeviceMessage::Telemetry`] frame encoded one sample at a time; see the
/// module docs. [`TelemetryFrame::finish`] yields exactly the bytes
/// [`crate::encode_frame`] gives for the same sequence number and batch.
#[derive(Debug, Clone)]
pub struct TelemetryFrame {
    /// The COBS-encoded frame so far: raw byte `k` (or the code of the block a zero
    /// there opens) at `out[k + 1 + shift]`, the frame's first code at the prefix's
    /// start.
    out: OutBuf,
    /// 0 to 3: the assumed prefix's frame starts on a word.
    shift: usize,
    /// End of the samples in the raw frame, whose `PREFIX_MAX` bytes of prefix area
    /// hold the prefix right-aligned (the raw bytes themselves are not kept).
    raw_end: usize,
    samples: u8,
    first_index: u32,
    /// Sequence number assumed at the first sample.
    assumed_seq: u32,
    /// The prefix written for it (right-aligned), where it starts, and the CRC
    /// register over it alone: the close compares and corrects against them.
    assumed: [u8; PREFIX_MAX],
    assumed_start: usize,
    assumed_reg: u32,
    /// Where the prefix's last block's code is in `out`: once a sample byte is a
    /// zero, the code there is the distance to the first.
    prefix_code_at: usize,
    /// CRC register after the fingerprint, the assumed prefix and the samples.
    reg: u32,
    cobs: CobsWriter,
}

impl Default for TelemetryFrame {
    fn default() -> Self {
        Self::new()
    }
}

impl TelemetryFrame {
    /// No samples.
    pub const fn new() -> Self {
        Self {
            out: OutBuf([0; OUT_LEN]),
            shift: 0,
            raw_end: PREFIX_MAX,
            samples: 0,
            first_index: 0,
            assumed_seq: 0,
            assumed: [0; PREFIX_MAX],
            assumed_start: PREFIX_MAX,
            assumed_reg: SEEDED,
            prefix_code_at: PREFIX_MAX,
            reg: SEEDED,
            cobs: CobsWriter::starting_at(PREFIX_MAX),
        }
    }

    /// Samples in the batch.
    pub fn len(&self) -> usize {
        usize::from(self.samples)
    }

    /// Whether the batch has no sample.
    pub fn is_empty(&self) -> bool {
        self.samples == 0
    }

    /// Whether the batch holds [`TELEMETRY_BATCH_MAX`] samples.
    pub fn is_full(&self) -> bool {
        usize::from(self.samples) >= TELEMETRY_BATCH_MAX
    }

    /// The `index` of the batch's first sample, if any.
    pub fn first_index(&self) -> Option<u32> {
        (self.samples > 0).then_some(self.first_index)
    }

    /// Forgets the samples.
    pub fn clear(&mut self) {
        self.samples = 0;
        self.raw_end = PREFIX_MAX;
    }

    /// Appends `sample`: its postcard bytes, their CRC and COBS. `next_seq` is the
    /// sequence number the frame would carry if it were sent now (used as the assumed
    /// one at the first sample). [`EncodeError::TooLong`] when the batch is full.
    pub fn push(&mut self, sample: &Sample, next_seq: u32) -> Result<(), EncodeError> {
        if self.is_full() {
            return Err(EncodeError::TooLong);
        }
        if self.samples == 0 {
            self.start(next_seq);
        }
        let at = self.raw_end;
        if at + SAMPLE_MAX_LEN > RAW_CAP - CRC_LEN {
            return Err(EncodeError::TooLong);
        }
        let block = self.cobs.len - self.cobs.code_at;
        if block + SAMPLE_MAX_LEN < FULL_CODE {
            // No block fills up: the bytes go straight into the output.
            let n = self.push_in_block(sample);
            self.raw_end = at + n;
        } else {
            let mut bytes = [0u8; SAMPLE_MAX_LEN];
            let n = sample_postcard(sample, &mut bytes)?;
            let bytes = &bytes[..n];
            self.reg = crc_update(self.reg, bytes);
            self.cobs.write(&mut self.out.0, bytes)?;
            self.raw_end = at + n;
        }
        if self.samples == 0 {
            self.first_index = sample.index;
        }
        self.samples += 1;
        Ok(())
    }

    /// [`TelemetryFrame::push`]'s bytes when no COBS block can fill up on the way:
    /// then a byte's place in the output is the next one, and each field is written
    /// there from its register, CRC'd from it too (a float as one word, four table
    /// loads) and, when none of its bytes is zero (almost always for a float; a
    /// varint's bytes before its last never are), with no test per byte. Returns the
    /// raw length.
    #[inline(always)]
    fn push_in_block(&mut self, s: &Sample) -> usize {
        let start = self.cobs.len;
        let out = &mut self.out.0;
        if start + SAMPLE_MAX_LEN > out.len() {
            // The output has room for a full batch of the longest samples: not reached.
            return 0;
        }
        let mut reg = self.reg;
        let mut code_at = self.cobs.code_at;
        let mut p = start;
        // The two varints' loops are written out: as one helper (by reference or by
        // value) the M0's register allocation made the worst tick 8 to 31
        // instructions dearer (`firmware/qemu/run.sh`).
        let mut v = s.index;
        while v >= 0x80 {
            let b = (v as u8) | 0x80;
            out[p] = b;
            reg = crc_step(reg, b);
            p += 1;
            v >>= 7;
        }
        // A varint's bytes before its last are never zero: only its last, the
        // phase and a float's bytes can be. A zero's place takes the code of the
        // block it opens once that block ends; it closes the open one.
        out[p] = v as u8;
        reg = crc_step(reg, v as u8);
        if v == 0 {
            code_at = zero_at(out, code_at, p);
        }
        p += 1;
        // In 32 bits while it does not fit them (a u64 shift is several instructions).
        let mut t = s.time_us;
        while t > u64::from(u32::MAX) {
            let b = (t as u8) | 0x80;
            out[p] = b;
            reg = crc_step(reg, b);
            p += 1;
            t >>= 7;
        }
        let mut t = t as u32;
        while t >= 0x80 {
            let b = (t as u8) | 0x80;
            out[p] = b;
            reg = crc_step(reg, b);
            p += 1;
            t >>= 7;
        }
        out[p] = t as u8;
        reg = crc_step(reg, t as u8);
        if t == 0 {
            code_at = zero_at(out, code_at, p);
        }
        p += 1;
        for w in [
            s.speed_rad_s.to_bits(),
            s.current_a.to_bits(),
            s.voltage_v.to_bits(),
            s.reference_rad_s.to_bits(),
        ] {
            let bytes = w.to_le_bytes();
            out[p..p + 4].copy_from_slice(&bytes);
            reg = crc_word(reg, w);
            if w == 0 {
                // Four zeros (a float 0.0): three one-byte blocks, the fourth open.
                out[code_at] = (p - code_at) as u8;
                out[p] = 1;
                out[p + 1] = 1;
                out[p + 2] = 1;
                code_at = p + 3;
            } else if w.wrapping_sub(0x0101_0101) & !w & 0x8080_8080 != 0 {
                // Some zero bytes (a float such as -24.0, 0xc1c00000): each tested.
                let [b0, b1, b2, b3] = bytes;
                if b0 == 0 {
                    code_at = zero_at(out, code_at, p);
                }
                if b1 == 0 {
                    code_at = zero_at(out, code_at, p + 1);
                }
                if b2 == 0 {
                    code_at = zero_at(out, code_at, p + 2);
                }
                if b3 == 0 {
                    code_at = zero_at(out, code_at, p + 3);
                }
            }
            p += 4;
        }
        // A unit variant: its index, a one-byte varint (six phases).
        let phase = s.phase as u8;
        out[p] = phase;
        reg = crc_step(reg, phase);
        if phase == 0 {
            code_at = zero_at(out, code_at, p);
        }
        p += 1;
        self.reg = reg;
        self.cobs.code_at = code_at;
        self.cobs.len = p;
        self.cobs.rolled = false;
        p - start
    }

    fn start(&mut self, seq: u32) {
        let mut p = [0u8; PREFIX_MAX];
        let start = prefix(seq, TELEMETRY_BATCH_MAX as u8, &mut p);
        self.raw_end = PREFIX_MAX;
        self.assumed_seq = seq;
        self.reg = crc_update(SEEDED, &p[start..]);
        self.assumed = p;
        self.assumed_start = start;
        self.assumed_reg = self.reg;
        self.shift = (4 - start % 4) % 4;
        let o = self.shift;
        // The prefix is at most 8 bytes: no block fills up.
        let code_at = write_prefix(&mut self.out.0, &p, start, o);
        self.cobs = CobsWriter {
            code_at,
            len: PREFIX_MAX + 1 + o,
            rolled: false,
        };
        self.prefix_code_at = code_at;
    }

    /// Closes the frame with sequence number `seq` and returns its wire bytes (COBS and
    /// the `0x00` delimiter included); the batch is then empty. `None` when it had no
    /// sample.
    pub fn finish(&mut self, seq: u32) -> Option<&[u8]> {
        if self.samples == 0 {
            return None;
        }
        let count = self.samples;
        self.samples = 0;
        let body = self.raw_end - PREFIX_MAX;
        let a_start = self.assumed_start;
        let mut actual = [0u8; PREFIX_MAX];
        let start = prefix(seq, count, &mut actual);
        let mut reg = self.reg;
        let differs = actual != self.assumed;
        if differs {
            let delta = crc_update(SEEDED, &actual[start..]) ^ self.assumed_reg;
            reg ^= crc_zeros(delta, body);
        }
        // Raw byte k is at out[k + 1 + shift] (a zero's place holding a code) unless a
        // block filled up: then only the prefix's bytes and codes change.
        let longest = self.raw_end - start.min(a_start);
        let (out, o) = (&mut self.out.0, self.shift);
        if !differs {
            // The bytes encoded are the frame's.
        } else if longest < FULL_CODE - 1 {
            // The samples' first zero, if the prefix's last block was closed by one.
            let first_zero = (self.cobs.code_at != self.prefix_code_at)
                .then(|| self.prefix_code_at + usize::from(out[self.prefix_code_at]));
            let code_at = write_prefix(out, &actual, start, o);
            match first_zero {
                Some(z) => out[code_at] = (z - code_at) as u8,
                None => self.cobs.code_at = code_at,
            }
        } else {
            let assumed_len = PREFIX_MAX - a_start;
            self.cobs = reencode(
                out,
                self.cobs,
                a_start + o,
                assumed_len,
                start + o,
                &actual[start..],
            )?;
        }
        let crc = crc_value(reg);
        let block = self.cobs.len - self.cobs.code_at;
        if block + CRC_LEN < FULL_CODE && crc.wrapping_sub(0x0101_0101) & !crc & 0x8080_8080 == 0 {
            // No zero among its bytes and no block filling up: they go in as they are.
            let at = self.cobs.len;
            out.get_mut(at..at + CRC_LEN)?
                .copy_from_slice(&crc.to_le_bytes());
            self.cobs.len = at + CRC_LEN;
        } else {
            self.cobs.write(out, &crc.to_le_bytes()).ok()?;
        }
        let n = self.cobs.finish(out).ok()?;
        *out.get_mut(n)? = 0;
        self.raw_end = PREFIX_MAX;
        out.get(start + o..n + 1)
    }
}

/// A zero at `out[at]`: the open block, whose code goes at `code_at`, ends there;
/// the block it opens has its code at `at` (written when that one ends). Returns the
/// new open block's code slot.
#[inline(always)]
fn zero_at(out: &mut [u8], code_at: usize, at: usize) -> usize {
    out[code_at] = (at - code_at) as u8;
    at
}

/// Writes the prefix `p[start..]` (right-aligned in `PREFIX_MAX` bytes) into the
/// output at `out[start + o]` on, its first code there and each zero's place holding
/// the code of the block it ends (at most 8 bytes: no block fills up); returns where
/// the open block's code goes.
#[inline(always)]
fn write_prefix(out: &mut [u8], p: &[u8; PREFIX_MAX], start: usize, o: usize) -> usize {
    let mut code_at = start + o;
    for (k, &b) in p.iter().enumerate().skip(start) {
        out[k + 1 + o] = b;
        if b == 0 {
            code_at = zero_at(out, code_at, k + 1 + o);
        }
    }
    code_at
}

/// A frame long enough for a full COBS block, closed under another prefix: its raw
/// bytes decoded from the output (the frame so far, at `out[from..]`, starts with the
/// assumed prefix of `assumed_len` bytes), the samples' encoded again at `out[to..]`
/// after `prefix`; returns the writer that continues it. Apart, so that its buffer is
/// on the stack only when it runs.
#[cold]
#[inline(never)]
fn reencode(
    out: &mut [u8],
    mut cobs: CobsWriter,
    from: usize,
    assumed_len: usize,
    to: usize,
    prefix: &[u8],
) -> Option<CobsWriter> {
    let end = cobs.finish(out).ok()?;
    let mut raw = [0u8; OUT_LEN];
    let encoded = out.get(from..end)?;
    raw.get_mut(..encoded.len())?.copy_from_slice(encoded);
    let decoded = crate::decoder::cobs_decode_in_place(raw.get_mut(..encoded.len())?)?;
    let samples = raw.get(assumed_len..decoded)?;
    let mut cobs = CobsWriter::starting_at(to);
    cobs.write(out, prefix).ok()?;
    cobs.write(out, samples).ok()?;
    Some(cobs)
}

/// Longest postcard encoding of a [`Sample`]: varints of a u32 (5 bytes) and a u64
/// (10), four f32 (16) and the phase's variant index (1).
pub const SAMPLE_MAX_LEN: usize = 5 + 10 + 16 + 1;

// A full batch of the longest samples fits, with the longest prefix and the CRC.
const _: () = assert!(PREFIX_MAX + TELEMETRY_BATCH_MAX * SAMPLE_MAX_LEN + CRC_LEN <= RAW_CAP);

/// `sample` in postcard, written field by field (what `postcard::to_slice` writes for
/// it, without serde's generic path: a fifth of the instructions on the M0; the tests
/// compare the two); returns its length.
fn sample_postcard(sample: &Sample, out: &mut [u8]) -> Result<usize, EncodeError> {
    let out = out.get_mut(..SAMPLE_MAX_LEN).ok_or(EncodeError::TooLong)?;
    let mut n = varint32(sample.index, out, 0);
    n = varint(sample.time_us, out, n);
    for x in [
        sample.speed_rad_s,
        sample.current_a,
        sample.voltage_v,
        sample.reference_rad_s,
    ] {
        out[n..n + 4].copy_from_slice(&x.to_le_bytes());
        n += 4;
    }
    // A unit variant: its index, a one-byte varint (six phases).
    out[n] = sample.phase as u8;
    Ok(n + 1)
}

/// `v` as a postcard varint (7 bits a byte, least significant first) at `out[at..]`;
/// returns the end. `out` has room for the longest (10 bytes).
#[inline]
fn varint(mut v: u64, out: &mut [u8], mut at: usize) -> usize {
    if let Ok(v) = u32::try_from(v) {
        // In 32 bits (a u64 shift is several instructions on a 32-bit core).
        return varint32(v, out, at);
    }
    while v >= 0x80 {
        out[at] = (v as u8) | 0x80;
        v >>= 7;
        at += 1;
    }
    out[at] = v as u8;
    at + 1
}

/// [`varint`] of a `u32`.
#[inline]
fn varint32(mut v: u32, out: &mut [u8], mut at: usize) -> usize {
    while v >= 0x80 {
        out[at] = (v as u8) | 0x80;
        v >>= 7;
        at += 1;
    }
    out[at] = v as u8;
    at + 1
}

/// `v` as a postcard varint at the front of `out`, if it fits; returns its length.
pub(crate) fn varint32_into(v: u32, out: &mut [u8]) -> Option<usize> {
    let mut tmp = [0u8; 5];
    let n = varint32(v, &mut tmp, 0);
    out.get_mut(..n)?.copy_from_slice(&tmp[..n]);
    Some(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{encode_frame, DeviceMessage, Phase, TelemetryBatch};
    use proptest::prelude::*;

    fn reference_cobs(raw: &[u8]) -> std::vec::Vec<u8> {
        let mut out = std::vec![0u8; cobs::max_encoding_length(raw.len())];
        let n = cobs::try_encode(raw, &mut out).unwrap();
        out.truncate(n);
        out
    }

    fn cobs_of(raw: &[u8], chunk: usize) -> std::vec::Vec<u8> {
        let mut out = std::vec![0u8; cobs::max_encoding_length(raw.len())];
        let mut w = CobsWriter::new();
        for part in raw.chunks(chunk.max(1)) {
            w.write(&mut out, part).unwrap();
        }
        let n = w.finish(&mut out).unwrap();
        out.truncate(n);
        out
    }

    /// Every length around the 254-byte block boundaries, with no zero, all zeros and
    /// zeros in between, written whole and in pieces.
    #[test]
    fn cobs_writer_writes_what_the_cobs_crate_writes() {
        for len in 1..=600 {
            for pattern in 0..4 {
                let raw: std::vec::Vec<u8> = (0..len)
                    .map(|i| match pattern {
                        0 => 0x55,
                        1 => 0,
                        2 => (i % 7 != 3) as u8 * 0x80,
                        _ => (i == len - 1 || i == 253 || i == 254) as u8 ^ 1,
                    })
                    .collect();
                let want = reference_cobs(&raw);
                for chunk in [1, 3, 254, len] {
                    assert_eq!(
                        cobs_of(&raw, chunk),
                        want,
                        "length {len}, pattern {pattern}"
                    );
                }
            }
        }
    }

    #[test]
    fn cobs_in_place_writes_what_the_cobs_crate_writes() {
        for (len, pattern) in (1..=600).flat_map(|len| [(len, 0), (len, 1)]) {
            let raw: std::vec::Vec<u8> = (0..len)
                .map(|i| match pattern {
                    0 => ((i * 37 + 11) % 5 != 0) as u8 * (i as u8 | 1),
                    // No zero, or one only at the end.
                    _ => (i + 1 != len || len % 3 != 0) as u8 * 0x55,
                })
                .collect();
            let least = 1 + len / 254;
            // The least room ahead of the input, and more (the frame encoders' 2).
            for from in [least, least + 1, least + 6] {
                let mut buf = std::vec![0xAAu8; from + len];
                buf[from..].copy_from_slice(&raw);
                let n = cobs_in_place(&mut buf, from, len).unwrap();
                assert_eq!(
                    &buf[..n],
                    &reference_cobs(&raw)[..],
                    "length {len}, at {from}"
                );
            }
            let mut buf = std::vec![0xAAu8; least + len];
            assert_eq!(
                cobs_in_place(&mut buf, least - 1, len),
                Err(EncodeError::BufferTooSmall)
            );
        }
    }

    /// The multiplication by `x^(8n)` is the register advanced byte by byte, for every
    /// length a frame can have and registers of every kind.
    #[test]
    fn crc_zeros_is_the_bytewise_advance() {
        let regs = [
            0u32,
            1,
            0x8000_0000,
            0xFFFF_FFFF,
            0x1234_5678,
            SEEDED,
            0xEDB8_8320,
        ];
        for n in 0..=RAW_CAP + 3 {
            for (k, &r) in regs.iter().enumerate() {
                let r = r.rotate_left((n + k) as u32);
                assert_eq!(
                    crc_zeros(r, n),
                    crc_zeros_bytewise(r, n),
                    "n {n}, reg {r:#x}"
                );
            }
        }
    }

    proptest! {
        #[test]
        fn crc_zeros_is_the_bytewise_advance_for_any_register(reg: u32, n in 0usize..400) {
            prop_assert_eq!(crc_zeros(reg, n), crc_zeros_bytewise(reg, n));
        }
    }

    #[test]
    fn cobs_writer_reports_a_short_buffer() {
        let mut out = [0u8; 4];
        let mut w = CobsWriter::new();
        assert_eq!(
            w.write(&mut out, &[1, 2, 3, 4, 5]),
            Err(EncodeError::BufferTooSmall)
        );
    }

    #[test]
    fn the_telemetry_tag_is_postcards() {
        let empty = DeviceMessage::Telemetry(TelemetryBatch::default());
        let mut buf = [0u8; 8];
        let bytes = postcard::to_slice(&empty, &mut buf).unwrap();
        assert_eq!(bytes, &[TELEMETRY_TAG, 0]);
    }

    fn sample(i: u32, x: [f32; 4], phase: Phase) -> Sample {
        Sample {
            index: i,
            time_us: u64::from(i) * 500,
            speed_rad_s: x[0],
            current_a: x[1],
            voltage_v: x[2],
            reference_rad_s: x[3],
            phase,
        }
    }

    fn check(samples: &[Sample], assumed: u32, seq: u32, frame: &mut TelemetryFrame) {
        for s in samples {
            frame.push(s, assumed).unwrap();
        }
        assert_eq!(frame.len(), samples.len());
        assert_eq!(frame.first_index(), samples.first().map(|s| s.index));
        let mut batch = TelemetryBatch::default();
        for s in samples {
            batch.samples.push(*s).unwrap();
        }
        let mut want = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(seq, &DeviceMessage::Telemetry(batch), &mut want).unwrap();
        let got = frame.finish(seq).expect("a frame");
        assert_eq!(got, &want[..n], "assumed seq {assumed}, sent as {seq}");
        assert!(frame.is_empty());
    }

    const SEQS: [u32; 10] = [0, 1, 5, 127, 128, 300, 16_383, 16_384, 2_000_000, u32::MAX];

    /// Full and partial batches, sent with the assumed sequence number and with every
    /// other one (another varint length, to and from 0), through one reused frame.
    #[test]
    fn a_telemetry_frame_is_the_encode_frame_of_its_batch() {
        let mut frame = TelemetryFrame::new();
        assert_eq!(frame.finish(3), None);
        let phases = [Phase::Idle, Phase::SpinUp, Phase::Hold, Phase::Brake];
        let all: std::vec::Vec<Sample> = (0..TELEMETRY_BATCH_MAX as u32)
            .map(|k| {
                let i = 199_990 + k * 3;
                let v = k as f32;
                let x = [
                    150.0 + v,
                    -0.25 * v,
                    if k % 3 == 0 { 0.0 } else { 24.0 },
                    300.0,
                ];
                sample(i, x, phases[k as usize % 4])
            })
            .collect();
        for n in 1..=all.len() {
            for &assumed in &SEQS {
                for &seq in &SEQS {
                    check(&all[..n], assumed, seq, &mut frame);
                }
            }
        }
    }

    #[test]
    fn a_full_batch_refuses_another_sample() {
        let mut frame = TelemetryFrame::new();
        let s = sample(1, [1.0; 4], Phase::Hold);
        for _ in 0..TELEMETRY_BATCH_MAX {
            frame.push(&s, 9).unwrap();
        }
        assert!(frame.is_full());
        assert_eq!(frame.push(&s, 9), Err(EncodeError::TooLong));
        frame.clear();
        assert!(frame.is_empty() && frame.finish(9).is_none());
    }

    fn any_sample() -> impl Strategy<Value = Sample> {
        (
            any::<u32>(),
            any::<u64>(),
            prop::array::uniform4(prop_oneof![any::<f32>(), Just(0.0f32), Just(24.0f32)]),
            0usize..Phase::ALL.len(),
        )
            .prop_map(|(index, time_us, x, p)| Sample {
                index,
                time_us,
                speed_rad_s: x[0],
                current_a: x[1],
                voltage_v: x[2],
                reference_rad_s: x[3],
                phase: Phase::ALL[p],
            })
    }

    /// The prefix rewritten in place whatever the samples' zeros: none at all (the
    /// prefix's last block still open at the close), a zero as the first sample byte
    /// (right after the prefix) and as the last; every pair of assumed and actual
    /// sequence numbers. A frame with a full COBS block is re-encoded instead.
    #[test]
    fn a_prefix_of_another_length_is_patched_whatever_the_samples_zeros() {
        // Index 0 and time 0 are zero bytes first; phase Idle a zero last; floats
        // with no zero byte.
        let x = [0x3fc1_2345, 0x4021_1111, 0xc0a1_0203, 0x3f01_0101].map(f32::from_bits);
        let no_zero = sample(1, x, Phase::Hold);
        let zero_first = sample(0, x, Phase::Hold);
        let zero_last = sample(1, x, Phase::Idle);
        let mut no_zero_bytes = [0u8; SAMPLE_MAX_LEN];
        let n = sample_postcard(&no_zero, &mut no_zero_bytes).unwrap();
        assert!(!no_zero_bytes[..n].contains(&0));
        let mut frame = TelemetryFrame::new();
        for samples in [
            std::vec![no_zero],
            std::vec![no_zero; 4],
            std::vec![zero_first, no_zero],
            std::vec![no_zero, zero_last],
            std::vec![zero_last, zero_first],
        ] {
            for assumed in SEQS {
                for seq in SEQS {
                    check(&samples, assumed, seq, &mut frame);
                }
            }
        }
        // 254 non-zero bytes and more: blocks fill up, the frame is re-encoded.
        let longest = Sample {
            index: u32::MAX,
            time_us: u64::MAX,
            ..sample(1, x, Phase::Hold)
        };
        let mut bytes = [0u8; SAMPLE_MAX_LEN];
        assert_eq!(sample_postcard(&longest, &mut bytes), Ok(SAMPLE_MAX_LEN));
        assert!(!bytes.contains(&0));
        let long = std::vec![longest; TELEMETRY_BATCH_MAX];
        const { assert!(TELEMETRY_BATCH_MAX * SAMPLE_MAX_LEN >= FULL_CODE) };
        for assumed in SEQS {
            for seq in SEQS {
                check(&long, assumed, seq, &mut frame);
            }
        }
    }

    proptest! {
        #[test]
        fn the_nibble_multiply_is_the_bitwise_one(a: u32, b: u32) {
            prop_assert_eq!(mul_mod_poly_nibbles(a, b), mul_mod_poly(a, b));
        }

        #[test]
        fn a_sample_is_written_as_postcard_writes_it(s in any_sample()) {
            let mut want = [0u8; 64];
            let want = postcard::to_slice(&s, &mut want).unwrap();
            let mut got = [0u8; SAMPLE_MAX_LEN];
            let n = sample_postcard(&s, &mut got).unwrap();
            prop_assert_eq!(&got[..n], &want[..]);
        }

        #[test]
        fn any_batch_and_sequence_numbers_give_encode_frames_bytes(
            samples in prop::collection::vec(any_sample(), 1..=TELEMETRY_BATCH_MAX),
            assumed in prop_oneof![any::<u32>(), 0u32..300],
            seq in prop_oneof![any::<u32>(), 0u32..300],
        ) {
            let mut frame = TelemetryFrame::new();
            check(&samples, assumed, seq, &mut frame);
            check(&samples, seq, seq, &mut frame);
        }

        #[test]
        fn cobs_writer_matches_on_any_bytes(
            raw in prop::collection::vec(prop_oneof![Just(0u8), any::<u8>(), 1u8..=255], 1..700),
            chunk in 1usize..300,
        ) {
            prop_assert_eq!(cobs_of(&raw, chunk), reference_cobs(&raw));
        }
    }
}
