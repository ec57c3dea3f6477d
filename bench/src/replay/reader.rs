//! Streaming reader of one recording, in bounded memory.
//!
//! The file is read front to back through `mcap::io::MessageReader` over a buffered
//! file, so memory is bounded by the largest chunk, not by the file. The summary and
//! footer are never needed: reading stops at the data end record, so a recording whose
//! writer was killed (no summary, no footer, a cut last chunk) still yields every
//! complete chunk, and [`ReadStats::truncation`] says where reading stopped and how many
//! bytes after the last complete message were skipped. Chunk CRCs are checked.
//!
//! Telemetry payloads are decoded with `serde_json::from_slice` straight into
//! [`TelemetryRecord`] (numbers and an enum tag, nothing allocated), which is the
//! per-sample fast path that keeps replay above a million samples per second.
use std::cell::Cell;
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use mcap::sans_io::LinearReaderOptions;

use crate::recording::{
    EventRecord, ExperimentRecord, LinkRecord, TelemetryRecord, TOPIC_EVENTS, TOPIC_EXPERIMENT,
    TOPIC_LINK, TOPIC_TELEMETRY,
};

use super::ReplayError;

/// The MCAP magic every recording starts with.
const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Read buffer size: large enough to pull a chunk in few system calls.
const READ_BUFFER: usize = 256 * 1024;

/// One decoded message of a recording, in file order.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordItem {
    /// A `/telemetry` sample.
    Telemetry(TelemetryRecord),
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

/// Counts the bytes handed to the MCAP reader, so a truncation can say where it was.
struct Counting<R> {
    inner: R,
    count: Rc<Cell<u64>>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count.set(self.count.get() + n as u64);
        Ok(n)
    }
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
fn open_checked(path: &Path) -> Result<(File, u64), ReplayError> {
    let io_err = |source| ReplayError::Io {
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
        return Err(ReplayError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    Ok((file, len))
}

/// Reads `path` front to back and hands every message of the schema's channels to
/// `visit`, in file order. A file that ends early is not an error: the complete part
/// is visited and the returned [`ReadStats::truncation`] says what was skipped.
///
/// Errors: the file cannot be opened, or it is not an MCAP file.
pub fn read_recording(
    path: &Path,
    mut visit: impl FnMut(RecordItem),
) -> Result<ReadStats, ReplayError> {
    let (file, file_bytes) = open_checked(path)?;
    // The magic was consumed by the check: let the reader skip it.
    let count = Rc::new(Cell::new(8u64));
    let source = Counting {
        inner: BufReader::with_capacity(READ_BUFFER, file),
        count: Rc::clone(&count),
    };
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(true);
    let reader = mcap::io::MessageReader::new_with_options(source, options);
    let mut stats = ReadStats {
        path: path.to_path_buf(),
        file_bytes,
        ..ReadStats::default()
    };
    // Channel ids are small; a dense table avoids a hash per message.
    let mut topics: Vec<Option<Topic>> = Vec::new();
    let mut last_good = count.get();
    for message in reader {
        let message = match message {
            Ok(m) => m,
            Err(err) => {
                stats.truncation = Some(Truncation {
                    error: err.to_string(),
                    last_good_offset: last_good,
                    skipped_bytes: file_bytes.saturating_sub(last_good),
                });
                break;
            }
        };
        stats.messages += 1;
        let id = usize::from(message.channel.id);
        if id >= topics.len() {
            topics.resize(id + 1, None);
        }
        let topic = *topics[id].get_or_insert_with(|| topic_of(&message.channel.topic));
        let data: &[u8] = &message.data;
        let item = match topic {
            Topic::Telemetry => serde_json::from_slice(data).map(|t| {
                stats.telemetry_samples += 1;
                RecordItem::Telemetry(t)
            }),
            Topic::Events => serde_json::from_slice(data).map(RecordItem::Event),
            Topic::Experiment => serde_json::from_slice(data).map(RecordItem::Experiment),
            Topic::Link => serde_json::from_slice(data).map(RecordItem::Link),
            Topic::Other => {
                stats.other_messages += 1;
                last_good = count.get();
                continue;
            }
        };
        match item {
            Ok(item) => visit(item),
            Err(err) => {
                stats.undecodable += 1;
                if stats.first_undecodable.is_none() {
                    stats.first_undecodable = Some(format!(
                        "{} message {}: {err}",
                        message.channel.topic, message.sequence
                    ));
                }
            }
        }
        last_good = count.get();
    }
    Ok(stats)
}

/// Iterates the messages of `path` without decoding any payload: the baseline the
/// replay benchmark compares against. Returns the number of messages.
///
/// Errors: as [`read_recording`], plus a corrupt or cut file.
pub fn count_messages(path: &Path) -> Result<u64, ReplayError> {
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
        let message = message.map_err(|e| ReplayError::Corrupt {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        n += u64::from(!message.data.is_empty());
    }
    Ok(n)
}
