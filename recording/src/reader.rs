//! Streaming reader of one recording, in bounded memory.
//!
//! The file is read front to back with the sans-io `mcap::sans_io::LinearReader` over a
//! buffered file, so memory is bounded by the largest chunk, not by the file, and each
//! message is used where it lies in the decompressed chunk (no copy per message). The summary and
//! footer are never needed: reading stops at the data end record, so a recording whose
//! writer was killed (no summary, no footer, a cut last chunk) still yields every
//! complete chunk, and [`ReadStats::truncation`] says where reading stopped and how many
//! bytes after the last complete message were skipped. Chunk CRCs are checked.
//!
//! Telemetry payloads are decoded by [`super::telemetry_json::parse_telemetry`] (a
//! fast path for the recorder's layout, `serde_json` otherwise) into
//! [`ReplaySample`](super::telemetry_json::ReplaySample), nothing allocated per sample.
use std::cell::RefCell;
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::{op, Record};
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
}

/// Where and why reading a recording stopped before its data end.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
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
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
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
}

/// Which of the schema's channels a channel id is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Topic {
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

/// Walks the records of `path` with the sans-io linear reader, which hands out each
/// record borrowed from its (decompressed) chunk buffer: no copy, no allocation per
/// message. Calls `on_message(channel_id, sequence, payload)` for every message and
/// `on_channel(id, topic)` for every channel record, and stops at the data end record.
/// Returns the file size and, if the file ended early or was corrupt, the truncation.
fn walk_messages(
    path: &Path,
    mut on_channel: impl FnMut(u16, &str),
    mut on_message: impl FnMut(u16, u32, &[u8]),
) -> Result<(u64, Option<Truncation>), ReadError> {
    let (file, file_bytes) = open_checked(path)?;
    let mut source = BufReader::with_capacity(READ_BUFFER, file);
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(true);
    let mut reader = LinearReader::new_with_options(options);
    // The magic was consumed by the check.
    let mut consumed = MCAP_MAGIC.len() as u64;
    let mut last_good = consumed;
    let mut in_chunk_messages = false;
    let truncated = |error: String, last_good: u64| Truncation {
        error,
        last_good_offset: last_good,
        skipped_bytes: file_bytes.saturating_sub(last_good),
    };
    loop {
        let event = match reader.next_event() {
            None => {
                let t = truncated(
                    "no data end record: the writer did not finish the file".into(),
                    last_good,
                );
                return Ok((file_bytes, Some(t)));
            }
            Some(Err(e)) => return Ok((file_bytes, Some(truncated(e.to_string(), last_good)))),
            Some(Ok(event)) => event,
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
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
                consumed += n as u64;
                if in_chunk_messages {
                    // A read after messages: the chunk they came from was complete.
                    last_good = consumed - n as u64;
                    in_chunk_messages = false;
                }
            }
            LinearReadEvent::Record { opcode, data } => match opcode {
                op::MESSAGE if data.len() >= MESSAGE_HEADER => {
                    let channel = u16::from_le_bytes([data[0], data[1]]);
                    let sequence = u32::from_le_bytes([data[2], data[3], data[4], data[5]]);
                    on_message(channel, sequence, &data[MESSAGE_HEADER..]);
                    in_chunk_messages = true;
                }
                op::CHANNEL => {
                    if let Ok(Record::Channel(ch)) = mcap::parse_record(opcode, data) {
                        on_channel(ch.id, &ch.topic);
                    }
                }
                op::DATA_END => return Ok((file_bytes, None)),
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
    mut visit: impl FnMut(RecordItem<T>),
) -> Result<ReadStats, ReadError> {
    let mut stats = ReadStats {
        path: path.to_path_buf(),
        ..ReadStats::default()
    };
    // Channel ids are small; a dense table avoids a hash per message.
    let topics = RefCell::new(Vec::<(Topic, String)>::new());
    let (file_bytes, truncation) = walk_messages(
        path,
        |id, topic| {
            let mut t = topics.borrow_mut();
            let id = usize::from(id);
            if id >= t.len() {
                t.resize(id + 1, (Topic::Other, String::new()));
            }
            t[id] = (topic_of(topic), topic.to_string());
        },
        |channel, sequence, data| {
            stats.messages += 1;
            let t = topics.borrow();
            let topic = t
                .get(usize::from(channel))
                .map(|(k, _)| *k)
                .unwrap_or(Topic::Other);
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
                        let name = &t[usize::from(channel)].1;
                        stats.first_undecodable = Some(format!("{name} message {sequence}: {err}"));
                    }
                }
            }
        },
    )?;
    stats.file_bytes = file_bytes;
    stats.truncation = truncation;
    Ok(stats)
}

/// Iterates the messages of `path` without decoding any payload, the way replay walks
/// the file: the baseline of the replay benchmark. Returns the number of messages.
///
/// Errors: as [`read_recording`], plus a corrupt or cut file.
pub fn count_messages(path: &Path) -> Result<u64, ReadError> {
    let mut n = 0u64;
    let (_, truncation) = walk_messages(
        path,
        |_, _| {},
        |_, _, data| n += u64::from(!data.is_empty()),
    )?;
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
    let (file, _) = open_checked(path)?;
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(true);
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
