//! Streaming reader of one recording, in bounded memory.
//!
//! The file is read front to back with the sans-io `mcap::sans_io::LinearReader` over a
//! buffered file, which hands out each file-level record whole; chunks are decompressed
//! and walked here ([`ChunkBuffer`]), so memory is bounded by the largest chunk, not by
//! the file, and each message is used where it lies in the decompressed chunk (no copy
//! per message). The summary and footer are never needed: reading stops at the data end
//! record, so a recording whose writer was killed (no summary, no footer, a cut last
//! chunk) still yields every complete chunk, and [`ReadStats::truncation`] says where
//! reading stopped and how many bytes after the last complete record were skipped.
//!
//! # Damaged files
//! No length read from the file decides an allocation on its own: a file-level record
//! may not be longer than the file (the mcap reader's record length limit is the file
//! size), a chunk's decompressed buffer grows only with the bytes its compressed data
//! actually yields (for lz4, one block ahead, no more than that block's compressed
//! bytes can yield) and stops at the size the chunk declares, at most
//! [`MAX_CHUNK_BYTES`], and every record length inside a chunk is checked against the
//! bytes left in it. A chunk is used only whole: it must decompress to exactly its
//! declared size, match its CRC and hold well-formed records; otherwise none of its
//! messages (nor its channel records) are used and it is listed in
//! [`ReadStats::excluded_chunks`], with the messages it held when they could be counted,
//! and handed to the visitor in file order as [`RecordItem::ChunkExcluded`], so that a
//! measurement can tell which samples are missing and why. Reading then goes on with
//! the next record.
//!
//! Telemetry payloads are decoded by [`super::telemetry_json::parse_telemetry`] (a
//! fast path for the recorder's layout, `serde_json` otherwise) into
//! [`ReplaySample`](super::telemetry_json::ReplaySample), nothing allocated per sample.
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::op;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::{
    EventRecord, ExperimentRecord, LinkRecord, TelemetryRecord, TOPIC_EVENTS, TOPIC_EXPERIMENT,
    TOPIC_LINK, TOPIC_TELEMETRY,
};

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// A file does not start with the MCAP magic.
    #[error("{path} is not an MCAP file (it does not start with the MCAP magic)")]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file's MCAP structure is broken where the caller needed it whole.
    #[error("{path}: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What the MCAP reader reported.
        message: String,
    },
}

use super::telemetry_json::TelemetryDecode;

/// The MCAP magic every recording starts with.
const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Read buffer size: large enough to pull a chunk in few system calls.
const READ_BUFFER: usize = 256 * 1024;

/// Largest decompressed chunk the reader accepts, bytes (the recorder writes 4 MiB
/// chunks, earlier versions 1 MiB). A chunk declaring more is excluded, not allocated.
pub const MAX_CHUNK_BYTES: u64 = 256 * 1024 * 1024;

/// One decoded message of a recording, in file order; telemetry decoded as `T` (the
/// full [`TelemetryRecord`] by default, [`ReplaySample`](super::telemetry_json::ReplaySample) for replay).
#[derive(Debug, Clone, PartialEq)]
pub enum RecordItem<T = TelemetryRecord> {
    /// A `/telemetry` sample.
    Telemetry(T),
    /// An `/events` message.
    Event(EventRecord),
    /// An `/experiment` start or end.
    Experiment(ExperimentRecord),
    /// A `/link` counter snapshot.
    Link(LinkRecord),
    /// A chunk whose messages were not used (see the module documentation), where it
    /// lay between the messages.
    ChunkExcluded(ExcludedChunk),
}

/// A chunk of a recording that could not be used: none of its messages were read.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ExcludedChunk {
    /// Byte offset of the chunk record in the file.
    pub offset: u64,
    /// What was wrong with it (CRC mismatch, decompression error, bad record length).
    pub error: String,
    /// Messages it held, when its records could still be walked.
    pub messages: Option<u64>,
    /// Telemetry samples among them, when known.
    pub telemetry_samples: Option<u64>,
}

/// Where and why reading a recording stopped before its data end.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Truncation {
    /// What the MCAP reader reported (e.g. unexpected end of file).
    pub error: String,
    /// Byte offset just after the last complete message read.
    pub last_good_offset: u64,
    /// Bytes from there to the end of the file that could not be used (a cut chunk or
    /// record, and whatever followed it).
    pub skipped_bytes: u64,
}

/// What reading one recording found, besides the messages.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ReadStats {
    /// The recording.
    pub path: PathBuf,
    /// File size, bytes.
    pub file_bytes: u64,
    /// Messages read, all channels.
    pub messages: u64,
    /// Telemetry samples decoded.
    pub telemetry_samples: u64,
    /// Messages on unknown topics (ignored).
    pub other_messages: u64,
    /// Messages whose JSON payload did not decode as its channel's type (skipped).
    pub undecodable: u64,
    /// The first undecodable payload's error, with its topic.
    pub first_undecodable: Option<String>,
    /// Set when the file ended early or a record was corrupt.
    pub truncation: Option<Truncation>,
    /// Chunks not used because they failed a check, in file order.
    pub excluded_chunks: Vec<ExcludedChunk>,
}

impl ReadStats {
    /// Telemetry samples in excluded chunks, as far as they could be counted; the
    /// second value is false when some excluded chunk could not be counted at all.
    pub fn excluded_telemetry(&self) -> (u64, bool) {
        let counted = self
            .excluded_chunks
            .iter()
            .filter_map(|c| c.telemetry_samples);
        let all = self
            .excluded_chunks
            .iter()
            .all(|c| c.telemetry_samples.is_some());
        (counted.sum(), all)
    }
}

/// Which of the schema's channels a channel id is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Topic {
    Telemetry,
    Events,
    Experiment,
    Link,
    Other,
}

fn topic_of(name: &str) -> Topic {
    match name {
        TOPIC_TELEMETRY => Topic::Telemetry,
        TOPIC_EVENTS => Topic::Events,
        TOPIC_EXPERIMENT => Topic::Experiment,
        TOPIC_LINK => Topic::Link,
        _ => Topic::Other,
    }
}

/// Opens `path` and checks that it is an MCAP file, with clear errors for a missing
/// file and for anything else.
fn open_checked(path: &Path) -> Result<(File, u64), ReadError> {
    let io_err = |source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let mut magic = [0u8; 8];
    let mut got = 0;
    while got < magic.len() {
        match file.read(&mut magic[got..]).map_err(io_err)? {
            0 => break,
            n => got += n,
        }
    }
    if got < magic.len() || &magic != MCAP_MAGIC {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    Ok((file, len))
}

/// A message record's fixed header: channel id u16, sequence u32, log time u64,
/// publish time u64 (little endian), then the payload.
const MESSAGE_HEADER: usize = 2 + 4 + 8 + 8;

/// A record's opcode and length prefix.
const OPCODE_LEN: usize = 1 + 8;

/// The mcap reader's options for `file_bytes`: no record may claim more than the file.
fn reader_options(file_bytes: u64) -> LinearReaderOptions {
    LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_record_length_limit(usize::try_from(file_bytes).unwrap_or(usize::MAX))
}

/// Reads into the linear reader what it asked for.
fn feed(
    reader: &mut LinearReader,
    source: &mut impl Read,
    need: usize,
    path: &Path,
) -> Result<usize, ReadError> {
    let buf = reader.insert(need);
    let n = loop {
        match source.read(buf) {
            Ok(n) => break n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => {
                return Err(ReadError::Io {
                    path: path.to_path_buf(),
                    source: e,
                })
            }
        }
    };
    reader.notify_read(n);
    Ok(n)
}

/// Little-endian readers over a record body that fail instead of panicking.
struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self { data, pos: 0 }
    }

    fn take(&mut self, n: u64, what: &str) -> Result<&'a [u8], String> {
        let left = self.data.len() - self.pos;
        match usize::try_from(n) {
            Ok(n) if n <= left => {
                let out = &self.data[self.pos..self.pos + n];
                self.pos += n;
                Ok(out)
            }
            _ => Err(format!(
                "{what} of {n} bytes runs past its record ({left} bytes left)"
            )),
        }
    }

    fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.take(1, what)?[0])
    }

    fn u16(&mut self, what: &str) -> Result<u16, String> {
        let b = self.take(2, what)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    fn string(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)?;
        self.take(u64::from(n), what)
    }
}

/// A channel record's id and topic (the rest of the record is not needed).
fn parse_channel(data: &[u8]) -> Result<(u16, String), String> {
    let mut c = Cursor::new(data);
    let id = c.u16("channel id")?;
    let _schema = c.u16("schema id")?;
    let topic = c.string("channel topic")?;
    Ok((id, String::from_utf8_lossy(topic).into_owned()))
}

/// Walks the records of a decompressed chunk, checking every length against the bytes
/// left, and hands each to `f`.
fn chunk_records(records: &[u8], mut f: impl FnMut(u8, &[u8])) -> Result<(), String> {
    let mut c = Cursor::new(records);
    while c.pos < records.len() {
        let at = c.pos;
        let head = c
            .take(OPCODE_LEN as u64, "record header")
            .map_err(|e| format!("at chunk byte {at}: {e}"))?;
        let opcode = head[0];
        let mut len = [0u8; 8];
        len.copy_from_slice(&head[1..]);
        let body = c
            .take(u64::from_le_bytes(len), "record")
            .map_err(|e| format!("at chunk byte {at}: record 0x{opcode:02x}: {e}"))?;
        if opcode == op::MESSAGE && body.len() < MESSAGE_HEADER {
            return Err(format!(
                "at chunk byte {at}: a message record of {} bytes, shorter than its header",
                body.len()
            ));
        }
        f(opcode, body);
    }
    Ok(())
}

/// The reusable buffer a chunk is decompressed into.
#[derive(Default)]
struct ChunkBuffer {
    buf: Vec<u8>,
}

/// Largest chunk buffer a thread keeps for its next file: bigger ones (a file with
/// unusually large chunks) are freed with the file.
const KEPT_CHUNK_BUFFER: usize = 8 << 20;

thread_local! {
    /// Each thread's chunk buffer between files, so that a replay reading file after
    /// file on a worker thread grows it once, not once per file.
    static CHUNK_BUFFER: std::cell::RefCell<ChunkBuffer> = Default::default();
}

/// The thread's chunk buffer, lent to one walk and given back when it ends.
struct ReusedChunkBuffer(ChunkBuffer);

impl ReusedChunkBuffer {
    fn take() -> Self {
        ReusedChunkBuffer(CHUNK_BUFFER.with(|b| std::mem::take(&mut *b.borrow_mut())))
    }
}

impl std::ops::Deref for ReusedChunkBuffer {
    type Target = ChunkBuffer;
    fn deref(&self) -> &ChunkBuffer {
        &self.0
    }
}

impl std::ops::DerefMut for ReusedChunkBuffer {
    fn deref_mut(&mut self) -> &mut ChunkBuffer {
        &mut self.0
    }
}

impl Drop for ReusedChunkBuffer {
    fn drop(&mut self) {
        let mut buf = std::mem::take(&mut self.0);
        if buf.buf.capacity() <= KEPT_CHUNK_BUFFER {
            buf.buf.clear();
            // Ignored when the thread is ending: the buffer is then freed.
            let _ = CHUNK_BUFFER.try_with(|b| *b.borrow_mut() = buf);
        }
    }
}

/// A chunk that did not check out: why, and its records when they are still
/// well-formed (a CRC mismatch), so that its messages can be counted.
struct ChunkFault<'a> {
    error: String,
    records: Option<&'a [u8]>,
}

impl ChunkBuffer {
    /// Decompresses and checks the chunk record `data`; returns its records.
    fn open<'a>(&'a mut self, data: &'a [u8]) -> Result<&'a [u8], ChunkFault<'a>> {
        let fault = |error: String| ChunkFault {
            error,
            records: None,
        };
        let mut c = Cursor::new(data);
        let header = (|| {
            let _start = c.u64("chunk start time")?;
            let _end = c.u64("chunk end time")?;
            let size = c.u64("chunk uncompressed size")?;
            let crc = c.u32("chunk CRC")?;
            let compression = c.string("chunk compression name")?;
            let compressed_size = c.u64("chunk compressed size")?;
            let compressed = c.take(compressed_size, "chunk data")?;
            Ok::<_, String>((size, crc, compression, compressed))
        })();
        let (size, crc, compression, compressed) = header.map_err(fault)?;
        if size > MAX_CHUNK_BYTES {
            return Err(fault(format!(
                "chunk declares {size} bytes uncompressed, more than the reader accepts \
                 ({MAX_CHUNK_BYTES})"
            )));
        }
        let records: &[u8] = match compression {
            b"" => compressed,
            b"zstd" => {
                self.buf.clear();
                let decoded = zstd::stream::read::Decoder::with_buffer(compressed)
                    .and_then(|d| d.take(size + 1).read_to_end(&mut self.buf));
                if let Err(e) = decoded {
                    return Err(fault(format!("zstd chunk does not decompress: {e}")));
                }
                &self.buf
            }
            b"lz4" => {
                // The chunk CRC covers the same bytes as the frame's xxHash checksums:
                // when the chunk has one (checked below), the frame's are redundant.
                let checksums = crc == 0;
                match lz4_frame_into(compressed, size as usize, checksums, &mut self.buf) {
                    Ok(()) => &self.buf,
                    Err(e) => return Err(fault(format!("lz4 chunk does not decompress: {e}"))),
                }
            }
            other => {
                return Err(fault(format!(
                    "chunk compression {:?} is not supported (only lz4, zstd or none)",
                    String::from_utf8_lossy(other)
                )))
            }
        };
        if records.len() as u64 != size {
            return Err(fault(format!(
                "chunk holds {} bytes uncompressed{}, its header declares {size}",
                records.len(),
                if records.len() as u64 > size {
                    " or more"
                } else {
                    ""
                }
            )));
        }
        let well_formed = chunk_records(records, |_, _| {});
        if crc != 0 {
            let calculated = crc32fast::hash(records);
            if calculated != crc {
                return Err(ChunkFault {
                    error: format!(
                        "chunk CRC mismatch (recorded {crc:08x}, calculated {calculated:08x})"
                    ),
                    records: well_formed.is_ok().then_some(records),
                });
            }
        }
        well_formed.map_err(fault)?;
        Ok(records)
    }
}

/// Decodes the LZ4 frame `frame` (the format the `mcap` crate's `lz4` encoder writes:
/// linked or independent blocks, optional checksums and content size) into `out`, which
/// ends up holding exactly the frame's content. `size` is the chunk's declared
/// uncompressed size: every block is decompressed in place behind the previous ones in
/// `out` (the earlier output is a linked block's dictionary), so nothing is copied
/// twice, and `out` keeps its capacity from chunk to chunk. It grows one block at a
/// time, never past what the block's compressed bytes can yield nor past `size`: more
/// content than `size` is an error.
///
/// The frame's header checksum is always checked; its block and content checksums
/// (xxHash32) only when `checksums` is set: the reader leaves them out when the chunk's
/// CRC-32, which covers the same decompressed bytes, is checked instead.
fn lz4_frame_into(
    frame: &[u8],
    size: usize,
    checksums: bool,
    out: &mut Vec<u8>,
) -> Result<(), String> {
    use twox_hash::XxHash32;
    const MAGIC: u32 = 0x184D_2204;
    let mut c = Cursor::new(frame);
    let magic = c.u32("lz4 frame magic")?;
    if magic != MAGIC {
        return Err(format!("not an lz4 frame (magic {magic:08x})"));
    }
    let descriptor_start = c.pos;
    let flags = c.u8("lz4 frame flags")?;
    let block_descriptor = c.u8("lz4 block descriptor")?;
    if flags >> 6 != 0b01 {
        return Err(format!("lz4 frame version {} is not 1", flags >> 6));
    }
    if flags & 0b11 != 0 || block_descriptor & 0x8F != 0 {
        return Err("lz4 frame sets reserved bits or a dictionary id".into());
    }
    let linked = flags & 0x20 == 0;
    let block_checksums = flags & 0x10 != 0;
    let content_size = if flags & 0x08 != 0 {
        Some(c.u64("lz4 content size")?)
    } else {
        None
    };
    let content_checksum = flags & 0x04 != 0;
    let max_block = match (block_descriptor >> 4) & 0x7 {
        4 => 64 << 10,
        5 => 256 << 10,
        6 => 1 << 20,
        7 => 4 << 20,
        other => return Err(format!("lz4 block size code {other} is not 4 to 7")),
    };
    let descriptor_end = c.pos;
    let header_checksum = c.u8("lz4 header checksum")?;
    let expected = (XxHash32::oneshot(0, &frame[descriptor_start..descriptor_end]) >> 8) as u8;
    if header_checksum != expected {
        return Err("lz4 frame header checksum mismatch".into());
    }
    if content_size.is_some_and(|n| n != size as u64) {
        return Err(format!(
            "lz4 frame declares {} bytes, the chunk {size}",
            content_size.unwrap_or(0)
        ));
    }
    out.clear();
    let mut len = 0usize;
    loop {
        let word = c.u32("lz4 block size")?;
        if word == 0 {
            break;
        }
        let stored = word & 0x8000_0000 != 0;
        let block_len = (word & 0x7FFF_FFFF) as usize;
        if block_len > max_block {
            return Err(format!(
                "lz4 block of {block_len} bytes, more than the frame's {max_block}"
            ));
        }
        let block = c.take(block_len as u64, "lz4 block")?;
        if block_checksums {
            let recorded = c.u32("lz4 block checksum")?;
            if checksums && XxHash32::oneshot(0, block) != recorded {
                return Err("lz4 block checksum mismatch".into());
            }
        }
        // Room for this block only, and no more than its bytes can yield (an LZ4
        // sequence encodes at most 255 bytes per input byte), so that a declared size
        // the data cannot fill is never allocated.
        let bound = if stored {
            block_len
        } else {
            block_len.saturating_mul(255).saturating_add(64)
        };
        let room = (size - len).min(max_block).min(bound);
        out.resize(len + room, 0);
        let (before, rest) = out.split_at_mut(len);
        let written = if stored {
            if block_len > rest.len() {
                return Err(format!("lz4 frame holds more than {size} bytes"));
            }
            rest[..block_len].copy_from_slice(block);
            block_len
        } else {
            let result = if linked && !before.is_empty() {
                let dict = &before[before.len().saturating_sub(64 << 10)..];
                lz4_flex::block::decompress_into_with_dict(block, rest, dict)
            } else {
                lz4_flex::block::decompress_into(block, rest)
            };
            result.map_err(|e| {
                if room == size - len {
                    format!("lz4 block does not decompress within the chunk's {size} bytes: {e}")
                } else {
                    format!("lz4 block does not decompress: {e}")
                }
            })?
        };
        out.truncate(len + written);
        len += written;
    }
    if content_checksum {
        let recorded = c.u32("lz4 content checksum")?;
        if checksums && XxHash32::oneshot(0, &out[..len]) != recorded {
            return Err("lz4 content checksum mismatch".into());
        }
    }
    if (frame.len() - c.pos) != 0 {
        return Err(format!(
            "{} bytes after the lz4 frame",
            (frame.len() - c.pos)
        ));
    }
    // Fewer bytes than declared are reported by the caller, as for every compression.
    out.truncate(len);
    Ok(())
}

/// The channel table of a walk: ids are small, so a dense table avoids a hash per message.
#[derive(Default)]
struct Channels {
    table: Vec<(Topic, String)>,
}

impl Channels {
    fn add(&mut self, data: &[u8]) {
        if let Ok((id, topic)) = parse_channel(data) {
            let id = usize::from(id);
            if id >= self.table.len() {
                self.table.resize(id + 1, (Topic::Other, String::new()));
            }
            self.table[id] = (topic_of(&topic), topic);
        }
    }

    fn get(&self, id: u16) -> Option<&(Topic, String)> {
        self.table
            .get(usize::from(id))
            .filter(|(_, n)| !n.is_empty())
    }
}

/// What a walk hands out, in file order.
trait Visit {
    /// A message on a known or unknown channel (`None`).
    fn message(&mut self, channel: Option<&(Topic, String)>, sequence: u32, payload: &[u8]);
    /// A chunk none of whose messages were used.
    fn excluded(&mut self, chunk: ExcludedChunk);
}

fn message_fields(data: &[u8]) -> (u16, u32, &[u8]) {
    let channel = u16::from_le_bytes([data[0], data[1]]);
    let sequence = u32::from_le_bytes([data[2], data[3], data[4], data[5]]);
    (channel, sequence, &data[MESSAGE_HEADER..])
}

/// Walks the records of `path` (or of `bytes`, its content, when given): chunks are opened and checked ([`ChunkBuffer`]), each
/// message is handed to `visit` borrowed from its chunk, and reading stops at the data
/// end record. Returns the file size and, if the file ended early or a file-level
/// record was corrupt, the truncation.
fn walk_messages(
    path: &Path,
    bytes: Option<&[u8]>,
    visit: &mut impl Visit,
) -> Result<(u64, Option<Truncation>), ReadError> {
    let (mut source, file_bytes): (Box<dyn Read + '_>, u64) = match bytes {
        None => {
            let (file, len) = open_checked(path)?;
            (Box::new(BufReader::with_capacity(READ_BUFFER, file)), len)
        }
        Some(bytes) => {
            if !bytes.starts_with(MCAP_MAGIC) {
                return Err(ReadError::NotMcap {
                    path: path.to_path_buf(),
                });
            }
            (Box::new(&bytes[MCAP_MAGIC.len()..]), bytes.len() as u64)
        }
    };
    let mut reader =
        LinearReader::new_with_options(reader_options(file_bytes).with_emit_chunks(true));
    let mut channels = Channels::default();
    let mut chunk = ReusedChunkBuffer::take();
    // The magic was consumed by the check; `offset` is where the next record starts.
    let mut offset = MCAP_MAGIC.len() as u64;
    let truncated = |error: String, last_good: u64| Truncation {
        error,
        last_good_offset: last_good,
        skipped_bytes: file_bytes.saturating_sub(last_good),
    };
    loop {
        let (opcode, data) = match reader.next_event() {
            None => {
                let t = truncated(
                    "no data end record: the writer did not finish the file".into(),
                    offset,
                );
                return Ok((file_bytes, Some(t)));
            }
            Some(Err(e)) => return Ok((file_bytes, Some(truncated(e.to_string(), offset)))),
            Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                feed(&mut reader, &mut source, need, path)?;
                continue;
            }
            Some(Ok(LinearReadEvent::Record { opcode, data })) => (opcode, data),
        };
        let at = offset;
        offset += (OPCODE_LEN + data.len()) as u64;
        match opcode {
            op::CHUNK => match chunk.open(data) {
                Ok(records) => {
                    let walked = chunk_records(records, |opcode, body| match opcode {
                        op::MESSAGE => {
                            let (ch, seq, payload) = message_fields(body);
                            visit.message(channels.get(ch), seq, payload);
                        }
                        op::CHANNEL => channels.add(body),
                        _ => {}
                    });
                    debug_assert!(walked.is_ok(), "checked by ChunkBuffer::open");
                }
                Err(fault) => {
                    let counts = fault.records.map(|records| {
                        let (mut messages, mut telemetry, mut unknown) = (0u64, 0u64, false);
                        let _ = chunk_records(records, |opcode, body| {
                            if opcode == op::MESSAGE {
                                messages += 1;
                                match channels.get(message_fields(body).0) {
                                    Some((Topic::Telemetry, _)) => telemetry += 1,
                                    Some(_) => {}
                                    None => unknown = true,
                                }
                            }
                        });
                        (messages, (!unknown).then_some(telemetry))
                    });
                    visit.excluded(ExcludedChunk {
                        offset: at,
                        error: fault.error,
                        messages: counts.map(|c| c.0),
                        telemetry_samples: counts.and_then(|c| c.1),
                    });
                }
            },
            op::MESSAGE if data.len() >= MESSAGE_HEADER => {
                let (ch, seq, payload) = message_fields(data);
                visit.message(channels.get(ch), seq, payload);
            }
            op::CHANNEL => channels.add(data),
            op::DATA_END => return Ok((file_bytes, None)),
            _ => {}
        }
    }
}

/// The bare walk of the replay benchmark's baseline: the mcap reader opens the chunks
/// itself (chunk CRCs checked), every message is handed to `on_message` unparsed.
fn walk_bare(
    path: &Path,
    mut on_message: impl FnMut(&[u8]),
) -> Result<Option<Truncation>, ReadError> {
    let (file, file_bytes) = open_checked(path)?;
    let mut source = BufReader::with_capacity(READ_BUFFER, file);
    let mut reader =
        LinearReader::new_with_options(reader_options(file_bytes).with_validate_chunk_crcs(true));
    loop {
        match reader.next_event() {
            None => {
                return Ok(Some(Truncation {
                    error: "no data end record: the writer did not finish the file".into(),
                    last_good_offset: 0,
                    skipped_bytes: 0,
                }))
            }
            Some(Err(e)) => {
                return Ok(Some(Truncation {
                    error: e.to_string(),
                    last_good_offset: 0,
                    skipped_bytes: 0,
                }))
            }
            Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                feed(&mut reader, &mut source, need, path)?;
            }
            Some(Ok(LinearReadEvent::Record { opcode, data })) => match opcode {
                op::MESSAGE if data.len() >= MESSAGE_HEADER => on_message(&data[MESSAGE_HEADER..]),
                op::DATA_END => return Ok(None),
                _ => {}
            },
        }
    }
}

/// Reads `path` front to back and hands every message of the schema's channels to
/// `visit`, in file order. A file that ends early is not an error: the complete part
/// is visited and the returned [`ReadStats::truncation`] says what was skipped.
///
/// Errors: the file cannot be opened or read, or it is not an MCAP file.
pub fn read_recording(path: &Path, visit: impl FnMut(RecordItem)) -> Result<ReadStats, ReadError> {
    read_recording_as::<TelemetryRecord>(path, visit)
}

/// [`read_recording`] with telemetry decoded as `T`: replay reads [`ReplaySample`](super::telemetry_json::ReplaySample)s,
/// which skip the voltage it does not use.
///
/// Errors: as [`read_recording`].
pub fn read_recording_as<T: TelemetryDecode>(
    path: &Path,
    visit: impl FnMut(RecordItem<T>),
) -> Result<ReadStats, ReadError> {
    read_from(path, None, visit)
}

/// [`read_recording`] of a recording held in memory (`bytes`, the whole file); the
/// statistics name it `<memory>`. For fuzzing and tests.
///
/// Errors: the bytes do not start with the MCAP magic.
pub fn read_recording_bytes(
    bytes: &[u8],
    visit: impl FnMut(RecordItem),
) -> Result<ReadStats, ReadError> {
    read_from::<TelemetryRecord>(Path::new("<memory>"), Some(bytes), visit)
}

/// Decodes the payload `data` of message `sequence` on `topic` (the channel named
/// `name`) as a reader of the file does, counts it in `stats` (a message, a telemetry
/// sample, one on an unknown topic or an undecodable one) and hands the item to
/// `visit`. The recorder's measurement ([`crate::writer::Recorder::measure`]) decodes
/// what it writes with this, so that its statistics and items are a reader's.
pub(crate) fn decode_message<T: TelemetryDecode>(
    stats: &mut ReadStats,
    topic: Topic,
    name: &str,
    sequence: u32,
    data: &[u8],
    visit: impl FnOnce(RecordItem<T>),
) {
    stats.messages += 1;
    let item = match topic {
        Topic::Telemetry => T::decode(data).map(|t| {
            stats.telemetry_samples += 1;
            RecordItem::Telemetry(t)
        }),
        Topic::Events => serde_json::from_slice(data).map(RecordItem::Event),
        Topic::Experiment => serde_json::from_slice(data).map(RecordItem::Experiment),
        Topic::Link => serde_json::from_slice(data).map(RecordItem::Link),
        Topic::Other => {
            stats.other_messages += 1;
            return;
        }
    };
    match item {
        Ok(item) => visit(item),
        Err(err) => {
            stats.undecodable += 1;
            if stats.first_undecodable.is_none() {
                stats.first_undecodable = Some(format!("{name} message {sequence}: {err}"));
            }
        }
    }
}

fn read_from<T: TelemetryDecode>(
    path: &Path,
    bytes: Option<&[u8]>,
    mut visit: impl FnMut(RecordItem<T>),
) -> Result<ReadStats, ReadError> {
    struct Decoding<'v, T, V> {
        stats: ReadStats,
        visit: &'v mut V,
        _t: std::marker::PhantomData<T>,
    }
    impl<T: TelemetryDecode, V: FnMut(RecordItem<T>)> Visit for Decoding<'_, T, V> {
        fn message(&mut self, channel: Option<&(Topic, String)>, sequence: u32, data: &[u8]) {
            let (topic, name) = match channel {
                Some((topic, name)) => (*topic, name.as_str()),
                None => (Topic::Other, ""),
            };
            decode_message(
                &mut self.stats,
                topic,
                name,
                sequence,
                data,
                &mut *self.visit,
            );
        }

        fn excluded(&mut self, chunk: ExcludedChunk) {
            self.stats.excluded_chunks.push(chunk.clone());
            (self.visit)(RecordItem::ChunkExcluded(chunk));
        }
    }
    let mut decoding = Decoding::<T, _> {
        stats: ReadStats {
            path: path.to_path_buf(),
            ..ReadStats::default()
        },
        visit: &mut visit,
        _t: std::marker::PhantomData,
    };
    let (file_bytes, truncation) = walk_messages(path, bytes, &mut decoding)?;
    let mut stats = decoding.stats;
    stats.file_bytes = file_bytes;
    stats.truncation = truncation;
    Ok(stats)
}

/// Iterates the messages of `path` without decoding any payload, the bare MCAP
/// iteration: the mcap crate's sans-io linear reader opens the chunks itself (chunk CRCs
/// checked, record lengths bounded by the file size), every message is visited in its
/// chunk. The baseline of the replay benchmark. Returns the number of messages.
///
/// Errors: as [`read_recording`], plus a corrupt or cut file.
pub fn count_messages(path: &Path) -> Result<u64, ReadError> {
    let mut n = 0u64;
    let truncation = walk_bare(path, |data| n += u64::from(!data.is_empty()))?;
    match truncation {
        Some(t) => Err(ReadError::Corrupt {
            path: path.to_path_buf(),
            message: t.error,
        }),
        None => Ok(n),
    }
}

/// Iterates the messages of `path` with the crate's own streaming reader,
/// `mcap::io::MessageReader` (each message copied out with its channel), without
/// decoding any payload: the second baseline of the replay benchmark.
///
/// Errors: as [`count_messages`].
pub fn count_messages_with_message_reader(path: &Path) -> Result<u64, ReadError> {
    let (file, file_bytes) = open_checked(path)?;
    let options = reader_options(file_bytes).with_validate_chunk_crcs(true);
    let reader = mcap::io::MessageReader::new_with_options(
        BufReader::with_capacity(READ_BUFFER, file),
        options,
    );
    let mut n = 0u64;
    for message in reader {
        let message = message.map_err(|e| ReadError::Corrupt {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        n += u64::from(!message.data.is_empty());
    }
    Ok(n)
}
