//! The MCAP file of one recording, written record by record.
//!
//! The recorder's hot path is one small JSON message per control sample. The `mcap`
//! crate's writer fed each message record to its streaming compressor (for lz4: one
//! `LZ4F_compressUpdate` per record and an xxHash-32 content checksum over every byte,
//! which the chunk's own CRC-32 already covers). Here each message record is appended
//! to the open chunk's uncompressed bytes (its JSON written in place, no copy), and a
//! chunk is compressed once, whole, when it closes: at lz4's fast levels an lz4 frame
//! of independent blocks of up to 4 MiB, each one `LZ4_compress_default` call
//! ([`lz4_fast_frame`]; at its high-compression levels a frame of linked 64 KiB
//! blocks by liblz4's frame API), without content or block checksums (`lz4`, the same
//! liblz4 the `mcap` crate uses), or a zstd frame. The layout is the one the `mcap` crate writes: magic,
//! header and metadata in the data section, then chunks (the first opening with the
//! schemas and channels) each followed by its message indexes, data end with the data section's CRC-32, and a
//! summary (schemas, channels, statistics, chunk and metadata indexes, summary
//! offsets) with its CRC-32 in the footer. The writer's tests read every file back
//! with the `mcap` crate's readers, which check each CRC.
use std::fs::File;
use std::io::{self, BufWriter, Write};

use super::ChunkCompression;

/// The MCAP magic, at both ends of a file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Record opcodes (MCAP specification).
mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// Opcode, length and the message header's fields before its payload.
const MESSAGE_PREFIX: usize = 1 + 8 + 2 + 4 + 8 + 8;

/// Little-endian field encoders over a record being built.
trait Put {
    fn u8(&mut self, v: u8);
    fn u16(&mut self, v: u16);
    fn u32(&mut self, v: u32);
    fn u64(&mut self, v: u64);
    /// A string: u32 length, then its bytes.
    fn str(&mut self, s: &str);
    /// Starts a record: opcode and a length to patch with [`Put::end_record`].
    fn begin_record(&mut self, opcode: u8) -> usize;
    /// Patches the length of the record begun at `at`.
    fn end_record(&mut self, at: usize);
}

impl Put for Vec<u8> {
    fn u8(&mut self, v: u8) {
        self.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.extend_from_slice(s.as_bytes());
    }
    fn begin_record(&mut self, opcode: u8) -> usize {
        let at = self.len();
        self.push(opcode);
        self.u64(0);
        at
    }
    fn end_record(&mut self, at: usize) {
        let len = (self.len() - at - 9) as u64;
        self[at + 1..at + 9].copy_from_slice(&len.to_le_bytes());
    }
}

/// Where a closed chunk and its message indexes are (a chunk index record).
struct ChunkIndex {
    start: u64,
    end: u64,
    offset: u64,
    length: u64,
    /// Channel id and the offset of its message index record.
    message_indexes: Vec<(u16, u64)>,
    message_index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

/// A metadata record's place (a metadata index record).
struct MetadataIndex {
    offset: u64,
    length: u64,
    name: String,
}

/// An MCAP file being written: channels with ids `1..=N`, messages in chunks.
pub(super) struct McapFile {
    out: BufWriter<File>,
    /// Bytes written so far.
    pos: u64,
    /// CRC-32 of every byte written so far (the data section until data end).
    crc: crc32fast::Hasher,
    /// SHA-256 of every byte written so far: the file's checksum once finished,
    /// without reading it back.
    sha256: sha2::Sha256,
    compression: ChunkCompression,
    chunk_bytes: usize,
    /// The open chunk's records, uncompressed.
    chunk: Vec<u8>,
    /// The open chunk's first and last log times.
    chunk_bounds: Option<(u64, u64)>,
    /// Per channel (index id - 1): (log time, offset in the chunk) of its messages
    /// in the open chunk.
    chunk_messages: Vec<Vec<(u64, u64)>>,
    /// The compressed chunk and the records built around it.
    scratch: Vec<u8>,
    /// The fast lz4 frame of the chunk ([`lz4_fast_frame`]): its length is kept
    /// (the bytes initialized), so that it is not zeroed again for each chunk.
    lz4_out: Vec<u8>,
    record: Vec<u8>,
    zstd: Option<zstd::bulk::Compressor<'static>>,
    /// Schema and channel records, repeated in the summary.
    schemas: Vec<u8>,
    channels: Vec<u8>,
    schema_count: u16,
    channel_count: u16,
    /// Messages per channel (index id - 1).
    message_counts: Vec<u64>,
    bounds: Option<(u64, u64)>,
    chunk_indexes: Vec<ChunkIndex>,
    metadata_indexes: Vec<MetadataIndex>,
    /// An earlier write failed: the file is left as it is.
    failed: bool,
}

impl McapFile {
    /// Starts the file: magic and header.
    pub(super) fn create(
        file: File,
        library: &str,
        compression: ChunkCompression,
        chunk_bytes: u64,
    ) -> io::Result<Self> {
        let (chunk, lz4_out) = spare::take();
        let mut f = McapFile {
            out: BufWriter::with_capacity(256 * 1024, file),
            pos: 0,
            crc: crc32fast::Hasher::new(),
            sha256: sha2::Sha256::default(),
            compression,
            chunk_bytes: usize::try_from(chunk_bytes).unwrap_or(usize::MAX),
            chunk,
            chunk_bounds: None,
            chunk_messages: Vec::new(),
            scratch: Vec::new(),
            lz4_out,
            record: Vec::new(),
            zstd: None,
            schemas: Vec::new(),
            channels: Vec::new(),
            schema_count: 0,
            channel_count: 0,
            message_counts: Vec::new(),
            bounds: None,
            chunk_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            failed: false,
        };
        let mut r = std::mem::take(&mut f.record);
        r.extend_from_slice(MAGIC);
        let at = r.begin_record(op::HEADER);
        r.str(""); // profile
        r.str(library);
        r.end_record(at);
        f.emit_record(r)?;
        Ok(f)
    }

    /// Writes `bytes` to the file, counting and checksumming them.
    fn emit(&mut self, bytes: &[u8]) -> io::Result<()> {
        if self.failed {
            return Err(io::Error::other(
                "an earlier write to this recording failed",
            ));
        }
        if let Err(e) = self.out.write_all(bytes) {
            self.failed = true;
            return Err(e);
        }
        self.crc.update(bytes);
        sha2::Digest::update(&mut self.sha256, bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Emits the record scratch buffer `r` and gives it back, emptied.
    fn emit_record(&mut self, mut r: Vec<u8>) -> io::Result<()> {
        let result = self.emit(&r);
        r.clear();
        self.record = r;
        result
    }

    /// Adds a schema (id `1..`, in order of addition) and returns its id. Schemas
    /// and channels go into the open chunk (compressed with the messages, as the
    /// `mcap` crate writes them) and again into the summary.
    pub(super) fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> u16 {
        self.schema_count += 1;
        let id = self.schema_count;
        let mut r = std::mem::take(&mut self.record);
        let at = r.begin_record(op::SCHEMA);
        r.u16(id);
        r.str(name);
        r.str(encoding);
        r.u32(data.len() as u32);
        r.extend_from_slice(data);
        r.end_record(at);
        self.schemas.extend_from_slice(&r);
        self.chunk.extend_from_slice(&r);
        r.clear();
        self.record = r;
        id
    }

    /// Adds a channel without metadata (id `1..`, in order of addition) and returns
    /// its id.
    pub(super) fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
    ) -> u16 {
        self.channel_count += 1;
        let id = self.channel_count;
        let mut r = std::mem::take(&mut self.record);
        let at = r.begin_record(op::CHANNEL);
        r.u16(id);
        r.u16(schema_id);
        r.str(topic);
        r.str(message_encoding);
        r.u32(0); // no metadata
        r.end_record(at);
        self.channels.extend_from_slice(&r);
        self.chunk.extend_from_slice(&r);
        r.clear();
        self.record = r;
        self.message_counts.push(0);
        self.chunk_messages.push(Vec::new());
        id
    }

    /// Writes a metadata record (outside chunks: the open chunk is closed first),
    /// its entries in the order given.
    pub(super) fn metadata(&mut self, name: &str, entries: &[(&str, &str)]) -> io::Result<()> {
        self.close_chunk()?;
        let mut r = std::mem::take(&mut self.record);
        let at = r.begin_record(op::METADATA);
        r.str(name);
        let map_at = r.len();
        r.u32(0);
        for (k, v) in entries {
            r.str(k);
            r.str(v);
        }
        let map_len = (r.len() - map_at - 4) as u32;
        r[map_at..map_at + 4].copy_from_slice(&map_len.to_le_bytes());
        r.end_record(at);
        self.metadata_indexes.push(MetadataIndex {
            offset: self.pos,
            length: r.len() as u64,
            name: name.to_string(),
        });
        self.emit_record(r)
    }

    /// Writes a message on `channel` at `log_time` (also its publish time), its
    /// payload appended by `payload` to the open chunk; closes the chunk once it
    /// holds the chunk size. An error of `payload` leaves the chunk as it was.
    pub(super) fn message<E>(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        payload: impl FnOnce(&mut Vec<u8>) -> Result<(), E>,
    ) -> Result<io::Result<()>, E> {
        let slot = usize::from(channel)
            .checked_sub(1)
            .filter(|&i| i < self.chunk_messages.len())
            .expect("a channel this file added");
        let at = self.chunk.len();
        let c = &mut self.chunk;
        c.reserve(MESSAGE_PREFIX + 160);
        c.push(op::MESSAGE);
        c.u64(0);
        c.u16(channel);
        c.u32(sequence);
        c.u64(log_time);
        c.u64(log_time);
        if let Err(e) = payload(c) {
            c.truncate(at);
            return Err(e);
        }
        c.end_record(at);
        self.chunk_messages[slot].push((log_time, at as u64));
        self.message_counts[slot] += 1;
        let widen = |b: Option<(u64, u64)>| match b {
            Some((s, e)) => Some((s.min(log_time), e.max(log_time))),
            None => Some((log_time, log_time)),
        };
        self.chunk_bounds = widen(self.chunk_bounds);
        self.bounds = widen(self.bounds);
        if self.chunk.len() >= self.chunk_bytes {
            return Ok(self.close_chunk());
        }
        Ok(Ok(()))
    }

    /// Compresses and writes the open chunk, if it holds anything, and its message
    /// indexes.
    pub(super) fn close_chunk(&mut self) -> io::Result<()> {
        if self.chunk.is_empty() {
            return Ok(());
        }
        let (start, end) = self.chunk_bounds.take().unwrap_or((0, 0));
        let chunk = std::mem::take(&mut self.chunk);
        let result = self.write_chunk(&chunk, start, end);
        // A chunk that failed to compress or to be written leaves the file short of
        // its messages: nothing more goes into it.
        self.failed |= result.is_err();
        self.chunk = chunk;
        self.chunk.clear();
        for m in &mut self.chunk_messages {
            m.clear();
        }
        result
    }

    fn write_chunk(&mut self, chunk: &[u8], start: u64, end: u64) -> io::Result<()> {
        let uncompressed_crc = crc32fast::hash(chunk);
        let mut scratch = std::mem::take(&mut self.scratch);
        scratch.clear();
        let mut lz4_out = std::mem::take(&mut self.lz4_out);
        let compressed: &[u8] = match self.compression {
            ChunkCompression::None => chunk,
            ChunkCompression::Lz4 { level } if level < LZ4HC_MIN_LEVEL => {
                let len = lz4_fast_frame(chunk, &mut lz4_out)?;
                &lz4_out[..len]
            }
            ChunkCompression::Lz4 { level } => {
                let mut enc = lz4::EncoderBuilder::new()
                    .level(level)
                    .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
                    .checksum(lz4::ContentChecksum::NoChecksum)
                    .build(scratch)?;
                enc.write_all(chunk)?;
                let (back, r) = enc.finish();
                scratch = back;
                r?;
                &scratch
            }
            ChunkCompression::Zstd { level } => {
                let zstd = match &mut self.zstd {
                    Some(z) => z,
                    None => self.zstd.insert(zstd::bulk::Compressor::new(level as i32)?),
                };
                scratch.reserve(zstd::zstd_safe::compress_bound(chunk.len()));
                zstd.compress_to_buffer(chunk, &mut scratch)?;
                &scratch
            }
        };
        let name = self.compression.name();
        let mut r = std::mem::take(&mut self.record);
        let offset = self.pos;
        let at = r.begin_record(op::CHUNK);
        r.u64(start);
        r.u64(end);
        r.u64(chunk.len() as u64);
        r.u32(uncompressed_crc);
        r.str(name);
        r.u64(compressed.len() as u64);
        let len = (r.len() - at - 9 + compressed.len()) as u64;
        r[at + 1..at + 9].copy_from_slice(&len.to_le_bytes());
        let mut result = self.emit(&r).and_then(|()| self.emit(compressed));
        let length = self.pos - offset;
        r.clear();
        // The message indexes, one record per channel with messages in the chunk.
        let index_start = offset + length;
        let mut message_indexes = Vec::new();
        for (i, entries) in self.chunk_messages.iter().enumerate() {
            if entries.is_empty() {
                continue;
            }
            let id = i as u16 + 1;
            message_indexes.push((id, index_start + r.len() as u64));
            let at = r.begin_record(op::MESSAGE_INDEX);
            r.u16(id);
            r.u32((entries.len() * 16) as u32);
            for &(t, o) in entries {
                r.u64(t);
                r.u64(o);
            }
            r.end_record(at);
        }
        let message_index_length = r.len() as u64;
        if result.is_ok() {
            result = self.emit(&r);
        }
        r.clear();
        self.record = r;
        self.chunk_indexes.push(ChunkIndex {
            start,
            end,
            offset,
            length,
            message_indexes,
            message_index_length,
            compressed_size: compressed.len() as u64,
            uncompressed_size: chunk.len() as u64,
        });
        self.scratch = scratch;
        self.lz4_out = lz4_out;
        result
    }

    /// Closes the open chunk and pushes everything written to the file.
    pub(super) fn flush(&mut self) -> io::Result<()> {
        self.close_chunk()?;
        if self.failed {
            return Err(io::Error::other(
                "an earlier write to this recording failed",
            ));
        }
        let r = self.out.flush();
        self.failed = r.is_err();
        r
    }

    /// Closes the open chunk and writes data end, the summary, the footer and the
    /// closing magic; returns the file, flushed (not synced), its size and the SHA-256
    /// of its bytes.
    pub(super) fn finish(mut self) -> io::Result<(File, u64, [u8; 32])> {
        self.close_chunk()?;
        let mut r = std::mem::take(&mut self.record);
        let at = r.begin_record(op::DATA_END);
        r.u32(self.crc.clone().finalize());
        r.end_record(at);
        self.emit(&r)?;
        r.clear();
        // The summary: its CRC-32 runs from here through the footer's offsets.
        let summary_start = self.pos;
        let mut groups: Vec<(u8, u64, u64)> = Vec::new();
        let mut group = |r: &mut Vec<u8>, opcode: u8, start: usize| {
            if r.len() > start {
                groups.push((
                    opcode,
                    summary_start + start as u64,
                    (r.len() - start) as u64,
                ));
            }
        };
        let s = r.len();
        r.extend_from_slice(&self.schemas);
        group(&mut r, op::SCHEMA, s);
        let s = r.len();
        r.extend_from_slice(&self.channels);
        group(&mut r, op::CHANNEL, s);
        let s = r.len();
        let at = r.begin_record(op::STATISTICS);
        r.u64(self.message_counts.iter().sum());
        r.u16(self.schema_count);
        r.u32(u32::from(self.channel_count));
        r.u32(0); // attachments
        r.u32(self.metadata_indexes.len() as u32);
        r.u32(self.chunk_indexes.len() as u32);
        let (first, last) = self.bounds.unwrap_or((0, 0));
        r.u64(first);
        r.u64(last);
        let counted = self.message_counts.iter().filter(|&&n| n > 0).count();
        r.u32((counted * 10) as u32);
        for (i, &n) in self.message_counts.iter().enumerate() {
            if n > 0 {
                r.u16(i as u16 + 1);
                r.u64(n);
            }
        }
        r.end_record(at);
        group(&mut r, op::STATISTICS, s);
        let s = r.len();
        for c in &self.chunk_indexes {
            let at = r.begin_record(op::CHUNK_INDEX);
            r.u64(c.start);
            r.u64(c.end);
            r.u64(c.offset);
            r.u64(c.length);
            r.u32((c.message_indexes.len() * 10) as u32);
            for &(id, offset) in &c.message_indexes {
                r.u16(id);
                r.u64(offset);
            }
            r.u64(c.message_index_length);
            r.str(self.compression.name());
            r.u64(c.compressed_size);
            r.u64(c.uncompressed_size);
            r.end_record(at);
        }
        group(&mut r, op::CHUNK_INDEX, s);
        let s = r.len();
        for m in &self.metadata_indexes {
            let at = r.begin_record(op::METADATA_INDEX);
            r.u64(m.offset);
            r.u64(m.length);
            r.str(&m.name);
            r.end_record(at);
        }
        group(&mut r, op::METADATA_INDEX, s);
        let summary_offset_start = summary_start + r.len() as u64;
        for (opcode, start, length) in groups {
            let at = r.begin_record(op::SUMMARY_OFFSET);
            r.u8(opcode);
            r.u64(start);
            r.u64(length);
            r.end_record(at);
        }
        r.u8(op::FOOTER);
        r.u64(8 + 8 + 4);
        r.u64(summary_start);
        r.u64(summary_offset_start);
        let summary_crc = crc32fast::hash(&r);
        r.u32(summary_crc);
        r.extend_from_slice(MAGIC);
        self.emit(&r)?;
        self.failed = true; // nothing more goes into this file
        spare::give(
            std::mem::take(&mut self.chunk),
            std::mem::take(&mut self.lz4_out),
        );
        let file = self.out.into_inner().map_err(|e| e.into_error())?;
        let sha256 = sha2::Digest::finalize(self.sha256);
        Ok((file, self.pos, sha256.into()))
    }

    /// Closes the open chunk and flushes, ignoring errors (an unfinished file stays
    /// readable up to here).
    pub(super) fn abandon(&mut self) {
        if !self.failed {
            let _ = self.flush();
        }
    }
}

/// The lowest level at which liblz4's frame API compresses with LZ4HC; below it, it
/// runs the fast compressor at its default acceleration, as [`lz4_fast_frame`] does.
const LZ4HC_MIN_LEVEL: u32 = 3;

/// Largest uncompressed block of the frames [`lz4_fast_frame`] writes (4 MiB, the
/// largest the LZ4 frame format allows).
const LZ4_BLOCK_MAX: usize = 4 << 20;

/// The frame header [`lz4_fast_frame`] writes: magic; FLG 0x60 (version 1,
/// independent blocks, no block or content checksum, no content size, no dictionary);
/// BD 0x70 (blocks of at most 4 MiB); the header checksum, the second byte of the
/// xxHash-32 of FLG and BD (checked against liblz4's own header by a test).
const LZ4_FAST_HEADER: [u8; 7] = [0x04, 0x22, 0x4d, 0x18, 0x60, 0x70, 0x73];

/// The most bytes [`lz4_fast_frame`] writes for `src` bytes.
fn lz4_frame_bound(src: usize) -> io::Result<usize> {
    let blocks = src.div_ceil(LZ4_BLOCK_MAX).max(1);
    let mut bound = LZ4_FAST_HEADER.len() + 4; // and the end mark
    for b in 0..blocks {
        let len = (src - b * LZ4_BLOCK_MAX).min(LZ4_BLOCK_MAX);
        bound += 4 + lz4::block::compress_bound(len)?.max(len);
    }
    Ok(bound)
}

/// Writes `src` as one LZ4 frame of independent blocks of up to 4 MiB (a chunk below
/// 4 MiB is one block), each compressed by `LZ4_compress_default` (or stored as it is
/// should it not shrink), into the start of `out`, and returns the frame's length.
/// `out` is only grown, never shortened, so its bytes are zeroed once, not per chunk.
/// The same compressor the frame API runs at levels 0 to 2, without its streaming
/// context: its blocks are not linked (a chunk's data compresses as well within one
/// 4 MiB block as in linked 64 KiB blocks), nothing is copied into a block buffer
/// first, and no context is allocated per chunk. Every lz4 reader decodes such frames
/// (the Python `lz4` package, Foxglove's `wasm-lz4`, the `mcap` crate, [`crate::reader`]).
fn lz4_fast_frame(src: &[u8], out: &mut Vec<u8>) -> io::Result<usize> {
    let bound = lz4_frame_bound(src.len())?;
    if out.len() < bound {
        out.resize(bound, 0);
    }
    out[..LZ4_FAST_HEADER.len()].copy_from_slice(&LZ4_FAST_HEADER);
    let mut n = LZ4_FAST_HEADER.len();
    for block in src.chunks(LZ4_BLOCK_MAX) {
        let len = lz4::block::compress_to_buffer(
            block,
            Some(lz4::block::CompressionMode::DEFAULT),
            false,
            &mut out[n + 4..],
        )?;
        let word = if len < block.len() {
            len as u32
        } else {
            // Incompressible: stored as it is, flagged by the size word's high bit.
            out[n + 4..n + 4 + block.len()].copy_from_slice(block);
            block.len() as u32 | 0x8000_0000
        };
        out[n..n + 4].copy_from_slice(&word.to_le_bytes());
        n += 4 + (word & 0x7FFF_FFFF) as usize;
    }
    out[n..n + 4].fill(0); // end mark
    Ok(n + 4)
}

/// Buffers of finished files handed to the next files created, so that each
/// recording's chunk buffer is not grown from empty again (copying what it held at
/// each doubling) nor its lz4 buffer zeroed again. At most [`spare::MAX`] pairs are
/// kept: as many as files were open at once, up to that.
mod spare {
    use std::sync::Mutex;

    /// Most buffer pairs kept.
    pub(super) const MAX: usize = 4;

    static SPARE: Mutex<Vec<(Vec<u8>, Vec<u8>)>> = Mutex::new(Vec::new());

    /// A chunk buffer (empty) and an lz4 buffer, reused if any were given back.
    pub(super) fn take() -> (Vec<u8>, Vec<u8>) {
        SPARE
            .lock()
            .ok()
            .and_then(|mut s| s.pop())
            .unwrap_or_default()
    }

    /// Gives a finished file's buffers back for the next file.
    pub(super) fn give(mut chunk: Vec<u8>, lz4: Vec<u8>) {
        chunk.clear();
        if let Ok(mut s) = SPARE.lock() {
            if s.len() < MAX {
                s.push((chunk, lz4));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    #[test]
    fn a_failed_write_is_returned_and_every_later_write_refused() {
        // /dev/full accepts the open and fails every write with ENOSPC.
        let Ok(full) = File::options().write(true).open("/dev/full") else {
            return; // not on this system
        };
        let mut f = McapFile::create(full, "test", ChunkCompression::Lz4 { level: 0 }, 1024)
            .expect("the header is still buffered");
        f.add_schema("s", "jsonschema", b"{}");
        let ch = f.add_channel(1, "/t", "json");
        // The first chunk closes after 1 KiB, but its bytes are still buffered.
        let put = |f: &mut McapFile, i: u32| {
            f.message(ch, i, u64::from(i), |out| {
                out.extend_from_slice(b"{\"x\":1}");
                Ok::<(), ()>(())
            })
            .unwrap()
        };
        for i in 0..100 {
            put(&mut f, i).unwrap();
        }
        let e = f.flush().unwrap_err();
        assert_eq!(e.raw_os_error(), Some(28), "ENOSPC: {e}");
        let e = put(&mut f, 100).and_then(|()| f.flush()).unwrap_err();
        assert!(e.to_string().contains("an earlier write"), "{e}");
        assert!(f.finish().is_err());
    }

    #[test]
    fn fast_lz4_frames_carry_liblz4s_header_and_decode_to_their_input() {
        // The header: what liblz4's frame API writes for the same settings.
        let mut enc = lz4::EncoderBuilder::new()
            .block_size(lz4::BlockSize::Max4MB)
            .block_mode(lz4::BlockMode::Independent)
            .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
            .checksum(lz4::ContentChecksum::NoChecksum)
            .build(Vec::new())
            .unwrap();
        enc.write_all(b"x").unwrap();
        let (frame, r) = enc.finish();
        r.unwrap();
        assert_eq!(frame[..7], LZ4_FAST_HEADER);
        // Compressible, incompressible, empty, and over one block long: each decodes
        // to its input with liblz4's own frame decoder, into a reused buffer.
        let mut noise = Vec::with_capacity(300_000);
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        while noise.len() < 300_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            noise.extend_from_slice(&x.to_le_bytes());
        }
        let json: Vec<u8> = (0..160_000u32)
            .flat_map(|i| format!("{{\"index\":{i},\"speed\":{}}}", i % 977).into_bytes())
            .collect();
        assert!(json.len() > LZ4_BLOCK_MAX, "{}", json.len());
        let mut out = Vec::new();
        for input in [&json[..1000], &noise[..], &[][..], &json[..]] {
            let len = lz4_fast_frame(input, &mut out).unwrap();
            assert!(len <= lz4_frame_bound(input.len()).unwrap());
            let mut back = Vec::new();
            lz4::Decoder::new(&out[..len])
                .unwrap()
                .read_to_end(&mut back)
                .unwrap();
            assert_eq!(back, input);
        }
        // The incompressible input is stored as it is, flagged by the size word.
        let len = lz4_fast_frame(&noise, &mut out).unwrap();
        let word = u32::from_le_bytes(out[7..11].try_into().unwrap());
        assert_eq!(word, noise.len() as u32 | 0x8000_0000);
        assert_eq!(len, 7 + 4 + noise.len() + 4);
    }

    #[test]
    fn a_payload_error_leaves_the_chunk_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let file = File::create(dir.path().join("x.mcap")).unwrap();
        let mut f = McapFile::create(file, "test", ChunkCompression::None, 1 << 20).unwrap();
        let ch = f.add_channel(0, "/t", "json");
        f.message(ch, 0, 5, |out| {
            out.extend_from_slice(b"{}");
            Ok::<(), ()>(())
        })
        .unwrap()
        .unwrap();
        let before = f.chunk.clone();
        let r = f.message(ch, 1, 6, |out| {
            out.extend_from_slice(b"{\"half");
            Err("no")
        });
        assert_eq!(r.unwrap_err(), "no");
        assert_eq!(f.chunk, before);
        let channel_record = f.channels.len() as u64;
        assert_eq!(f.chunk_messages[0], vec![(5, channel_record)]);
        assert_eq!(f.message_counts[0], 1);
    }
}
