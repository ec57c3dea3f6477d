//! MCAP recorder: one file per experiment, in the format of
//! [`crate::schema`].
//!
//! A file is written as `NAME.mcap.partial` and becomes `NAME.mcap` only after
//! [`Recorder::finish`]: the MCAP summary is written (its error checked, not left to
//! `Drop`), the buffer flushed, the file synced and then renamed. An interrupted run
//! leaves at most the experiment in progress as a `.partial` file, readable up to its
//! last flushed chunk. Chunks are compressed on the writing thread, each once, whole,
//! when it closes (`writer/mcap_file.rs`, the file written record by record;
//! [`RecorderOptions`]; lz4 by default, which every MCAP reader handles: the Python
//! `mcap` package installs its decoder, and Foxglove reads it). Recordings of earlier
//! versions were zstd-compressed; the reader takes both.
//!
//! Every channel carries JSON messages with a JSON Schema (the constants below), so
//! Foxglove plots them and the Python `mcap` package reads them unaided. Log and
//! publish times are device time on the host-aligned epoch:
//! `log_time_ns = epoch_ns + time_us * 1000`.
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use hopbench_protocol::Sample;
use serde::Serialize;

use mcap_file::McapFile;

use crate::measurement::{ExperimentData, RecordingSplit};
use crate::reader::{decode_message, ReadStats, RecordItem, Topic};
use crate::telemetry_json::{write_telemetry, ReplaySample};
use crate::{
    EventRecord, ExperimentRecord, LinkRecord, RunMetadata, TelemetryRecord, METADATA_ROBOT,
    METADATA_RUN, SCHEMA_EVENT, SCHEMA_EXPERIMENT, SCHEMA_LINK, SCHEMA_TELEMETRY, TOPIC_EVENTS,
    TOPIC_EXPERIMENT, TOPIC_LINK, TOPIC_TELEMETRY,
};

/// JSON Schema of `/telemetry` ([`TelemetryRecord`]).
pub const JSON_SCHEMA_TELEMETRY: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "hopbench.Telemetry",
  "description": "One control-tick sample as the device sent it.",
  "type": "object",
  "properties": {
    "index": {"type": "integer", "minimum": 0, "description": "device tick index; consecutive samples differ by the decimation"},
    "time_us": {"type": "integer", "minimum": 0, "description": "device time, microseconds since boot"},
    "speed_rad_s": {"type": "number", "description": "estimated flywheel speed, rad/s"},
    "current_a": {"type": "number", "description": "measured motor current, A"},
    "voltage_v": {"type": "number", "description": "voltage applied to the motor, V (negative when braking by inversion)"},
    "reference_rad_s": {"type": "number", "description": "speed reference, rad/s"},
    "phase": {"type": "string", "enum": ["idle", "spin_up", "hold", "brake", "stopping", "fault", "open_loop"], "description": "phase at the tick"}
  },
  "required": ["index", "time_us", "speed_rad_s", "current_a", "voltage_v", "reference_rad_s", "phase"]
}"#;

/// JSON Schema of `/events` ([`EventRecord`]).
pub const JSON_SCHEMA_EVENT: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "hopbench.Event",
  "description": "A phase change, a fault, a settle, a brake on the settle timeout, a watchdog expiry, a cleared fault or a refused request; the fields present depend on kind.",
  "type": "object",
  "properties": {
    "index": {"type": "integer", "minimum": 0, "description": "device tick index (0 for host-side events)"},
    "time_us": {"type": "integer", "minimum": 0, "description": "device time, microseconds since boot"},
    "kind": {"type": "string", "enum": ["phase_change", "fault", "settled", "settle_timeout", "watchdog_expired", "fault_cleared", "nack"]},
    "from": {"type": "string", "description": "phase_change: phase left"},
    "to": {"type": "string", "description": "phase_change: phase entered"},
    "code": {"type": "string", "enum": ["overspeed", "overcurrent", "stall", "supply", "sensor", "emergency_stop", "reverse_motion"], "description": "fault: which check tripped"},
    "value": {"type": "number", "description": "fault: the offending measurement (rad/s, A or V per code)"},
    "speed_rad_s": {"type": "number", "description": "settled: speed when settled; settle_timeout: last speed before the brake; rad/s"},
    "waited_s": {"type": "number", "description": "settle_timeout: device time from the spin-up command to the brake, s"},
    "request": {"type": "string", "description": "nack: the refused request"},
    "reason": {"type": "string", "description": "nack: why it was refused"}
  },
  "required": ["index", "time_us", "kind"]
}"#;

/// JSON Schema of the link counters, shared by `/link` and `/experiment` ends.
const LINK_PROPERTIES: &str = r#"{
    "time_us": {"type": "integer", "minimum": 0, "description": "device time when read, microseconds"},
    "frames_received": {"type": "integer", "minimum": 0, "description": "frames that passed every check"},
    "bad_crc": {"type": "integer", "minimum": 0, "description": "frames with a bad CRC"},
    "bad_cobs": {"type": "integer", "minimum": 0, "description": "frames with invalid COBS"},
    "undecodable": {"type": "integer", "minimum": 0, "description": "frames whose message did not decode"},
    "oversize": {"type": "integer", "minimum": 0, "description": "frames longer than the maximum"},
    "wrong_version": {"type": "integer", "minimum": 0, "description": "frames of another protocol version"},
    "sequence_gaps": {"type": "integer", "minimum": 0, "description": "frames lost per the sequence numbers"},
    "frames_sent": {"type": "integer", "minimum": 0, "description": "frames sent"},
    "telemetry_dropped": {"type": "integer", "minimum": 0, "description": "telemetry samples dropped by a full transmit buffer"},
    "tick_overruns": {"type": "integer", "minimum": 0, "description": "device only (0 on the host): control ticks that ran into the next period"},
    "longest_tick_us": {"type": "integer", "minimum": 0, "description": "device only (0 on the host and the mock): longest control tick since boot, microseconds"},
    "duplicates": {"type": "integer", "minimum": 0, "description": "host only (0 on the device): frames received twice and dropped"}
  }"#;

/// The JSON Schema of `/link` ([`LinkRecord`]).
pub fn json_schema_link() -> String {
    format!(
        r#"{{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "hopbench.Link",
  "description": "Link counters of one end (the host's on /link; both inside /experiment end).",
  "type": "object",
  "properties": {LINK_PROPERTIES},
  "required": ["time_us", "frames_received", "bad_crc", "bad_cobs", "undecodable", "oversize", "wrong_version", "sequence_gaps", "frames_sent", "telemetry_dropped", "tick_overruns", "longest_tick_us"]
}}"#
    )
}

/// The JSON Schema of `/experiment` ([`ExperimentRecord`]).
pub fn json_schema_experiment() -> String {
    format!(
        r#"{{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "hopbench.Experiment",
  "description": "kind start: the parameters when the experiment begins; kind end: its outcome and link statistics.",
  "type": "object",
  "properties": {{
    "kind": {{"type": "string", "enum": ["start", "end"]}},
    "id": {{"type": "string", "description": "experiment identifier"}},
    "epoch_ns": {{"type": "integer", "description": "start: host wall clock (ns since the Unix epoch) at device time 0; log_time_ns = epoch_ns + time_us * 1000"}},
    "omega_target_rad_s": {{"type": "number", "description": "start: commanded flywheel speed omega_f, rad/s"}},
    "brake_time_s": {{"type": ["number", "null"], "description": "start: commanded braking time dt, s; null for maximum effort"}},
    "planned_brake_time_s": {{"type": ["number", "null"], "description": "start: braking time the plan expects when it is not the commanded ramp's, s; null otherwise (absent from older recordings)"}},
    "ramp_rad_s2": {{"type": "number", "description": "start: spin-up ramp rate, rad/s^2"}},
    "settle_tolerance_rad_s": {{"type": "number", "description": "start: settle tolerance, rad/s"}},
    "hold_s": {{"type": "number", "description": "start: hold time, s"}},
    "decimation": {{"type": "integer", "minimum": 1, "description": "start: telemetry decimation (1 = every tick)"}},
    "sample_time_s": {{"type": "number", "description": "start: control period, s"}},
    "slope_deg": {{"type": ["number", "null"], "description": "start: surface slope of the planned hop, deg"}},
    "target_m": {{"type": ["number", "null"], "description": "start: target distance of the planned hop, m"}},
    "outcome": {{"type": "string", "enum": ["completed", "aborted"], "description": "end: whether it ran to its end"}},
    "reason": {{"type": ["string", "null"], "description": "end: why it was aborted"}},
    "samples": {{"type": "integer", "minimum": 0, "description": "end: telemetry samples recorded"}},
    "samples_lost": {{"type": "integer", "minimum": 0, "description": "end: samples missing per the sample indices"}},
    "host_link": {{"type": "object", "properties": {LINK_PROPERTIES}, "description": "end: host-side link counters"}},
    "device_link": {{"type": ["object", "null"], "properties": {LINK_PROPERTIES}, "description": "end: device-side link counters, if read"}}
  }},
  "required": ["kind", "id"]
}}"#
    )
}

/// Why recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// Creating, writing, syncing or renaming the file failed.
    #[error("recording {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The output name does not end in `.mcap`.
    #[error("recording path {0} must end in .mcap")]
    BadName(PathBuf),
    /// A message did not serialize (a bug).
    #[error("recording: cannot serialize a message of channel {channel}: {source}")]
    Json {
        /// The message's channel.
        channel: &'static str,
        /// What the serializer said.
        #[source]
        source: serde_json::Error,
    },
}

/// What a recording says about itself (metadata records).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingInfo {
    /// Host, firmware, device and controller identity ([`METADATA_RUN`]).
    pub run: RunMetadata,
    /// The robot file in force, as TOML ([`METADATA_ROBOT`], key `toml`).
    pub robot_toml: String,
}

/// How chunks are compressed. Both kinds are read by the Python `mcap` package and
/// Foxglove with nothing else installed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCompression {
    /// No compression.
    None,
    /// LZ4 frames at this level (0: the library's fast default).
    Lz4 {
        /// Compression level.
        level: u32,
    },
    /// Zstandard at this level (0: the library's default, 3).
    Zstd {
        /// Compression level.
        level: u32,
    },
}

impl ChunkCompression {
    /// The mcap writer's compression and level.
    pub(crate) fn mcap(self) -> (Option<mcap::Compression>, u32) {
        match self {
            ChunkCompression::None => (None, 0),
            ChunkCompression::Lz4 { level } => (Some(mcap::Compression::Lz4), level),
            ChunkCompression::Zstd { level } => (Some(mcap::Compression::Zstd), level),
        }
    }

    /// The name the chunks carry (`compression` field).
    pub fn name(self) -> &'static str {
        match self {
            ChunkCompression::None => "",
            ChunkCompression::Lz4 { .. } => "lz4",
            ChunkCompression::Zstd { .. } => "zstd",
        }
    }
}

/// How a recording is written: chunk compression and size.
///
/// The default is what the recorder uses: lz4 at its fast level in 4 MiB chunks
/// (chosen by `cargo bench -p hopbench-recording --bench recorder`, which compares
/// lz4, zstd levels and chunk sizes: zstd's smaller files cost more time per sample
/// to write and to read than the whole rest of the recorder).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderOptions {
    /// Chunk compression.
    pub compression: ChunkCompression,
    /// Uncompressed bytes after which a chunk is closed.
    pub chunk_bytes: u64,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            compression: ChunkCompression::Lz4 { level: 0 },
            chunk_bytes: 4 * 1024 * 1024,
        }
    }
}

/// Channel ids and per-channel sequence counters.
#[derive(Debug, Clone, Copy)]
struct Channel {
    id: u16,
    sequence: u32,
}

/// Writes one experiment's MCAP file.
pub struct Recorder {
    writer: Option<McapFile>,
    path: PathBuf,
    partial: PathBuf,
    telemetry: Channel,
    events: Channel,
    experiment: Channel,
    link: Channel,
    epoch_ns: u64,
    samples: u64,
    /// Set by [`Recorder::measure`].
    measuring: Option<Box<Measuring>>,
}

/// What [`Recorder::measure`] keeps: a reader's statistics and split of the
/// messages written, each decoded as a reader decodes it.
struct Measuring {
    stats: ReadStats,
    split: RecordingSplit,
}

impl Measuring {
    /// Message `sequence` on `topic`, its payload `data` as written: decoded and
    /// counted as a reader of the file does.
    fn decoded(&mut self, topic: Topic, name: &str, sequence: u32, data: &[u8]) {
        let split = &mut self.split;
        decode_message::<ReplaySample>(&mut self.stats, topic, name, sequence, data, |item| {
            split.item(item)
        });
    }

    /// The telemetry sample `s`, written as `data`. A finite sample is taken as it
    /// is: its JSON holds each field in the shortest form that parses back to the
    /// same bits, and the reader's parser is exact (checked by this module's tests).
    /// A sample with a non-finite field (written as `null`) is decoded from its
    /// bytes, as the reader does.
    #[inline]
    fn telemetry(&mut self, s: &Sample, sequence: u32, data: &[u8]) {
        let finite = s.speed_rad_s.is_finite()
            && s.current_a.is_finite()
            && s.voltage_v.is_finite()
            && s.reference_rad_s.is_finite();
        if finite {
            self.stats.messages += 1;
            self.stats.telemetry_samples += 1;
            self.split
                .item(RecordItem::Telemetry(ReplaySample::from(s)));
        } else {
            self.decoded(Topic::Telemetry, TOPIC_TELEMETRY, sequence, data);
        }
    }
}

/// What a recorder measured of the messages it wrote ([`Recorder::measure`]): the
/// same as reading the finished file back, item for item
/// ([`crate::reader::read_recording_as`] of [`ReplaySample`]s into a
/// [`RecordingSplit`]), without reading it.
#[derive(Debug, Clone, PartialEq)]
pub struct Measured {
    /// The read statistics of the finished file: its path and size, the messages,
    /// telemetry samples and undecodable payloads; no truncation, no excluded chunk.
    pub stats: ReadStats,
    /// Its experiments, in file order ([`RecordingSplit::finish`]).
    pub experiments: Vec<ExperimentData>,
    /// Telemetry samples outside any experiment.
    pub orphan_samples: u64,
}

/// Whether [`Recorder::finish_measured`] syncs the recording's folder after renaming
/// the file into its final name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RenameSync {
    /// Synced before returning: the final name is durable.
    Now,
    /// Left to the caller ([`sync_folder`]), who can sync the folder once for the
    /// renames of several recordings.
    Caller,
}

/// Syncs the folder `dir` (an empty path: the current one), making durable the
/// renames into it done before.
///
/// Errors: the folder cannot be opened or synced.
pub fn sync_folder(dir: &Path) -> std::io::Result<()> {
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    File::open(dir)?.sync_all()
}

/// A finished recording ([`Recorder::finish_measured`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Finished {
    /// Its final path.
    pub path: PathBuf,
    /// Its size, bytes.
    pub bytes: u64,
    /// The SHA-256 of its bytes, computed as they were written.
    pub sha256: [u8; 32],
    /// What was measured of it, if [`Recorder::measure`] was called.
    pub measured: Option<Measured>,
}

/// The `.partial` name a recording is written under.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

impl Recorder {
    /// Creates `path` (as `path.partial` until finished) with schemas, channels and
    /// the metadata records, with the default [`RecorderOptions`].
    pub fn create(path: &Path, info: &RecordingInfo) -> Result<Self, RecorderError> {
        Self::create_with(path, info, RecorderOptions::default())
    }

    /// [`Recorder::create`] with the given chunk compression and size.
    pub fn create_with(
        path: &Path,
        info: &RecordingInfo,
        options: RecorderOptions,
    ) -> Result<Self, RecorderError> {
        if path.extension().and_then(|e| e.to_str()) != Some("mcap") {
            return Err(RecorderError::BadName(path.to_path_buf()));
        }
        let partial = partial_path(path);
        let io = |source| RecorderError::Io {
            path: partial.clone(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let file = File::create(&partial).map_err(io)?;
        let mut w = McapFile::create(
            file,
            concat!("hopbench ", env!("CARGO_PKG_VERSION")),
            options.compression,
            options.chunk_bytes,
        )
        .map_err(io)?;
        let r = &info.run;
        // Sorted by key, as the `mcap` crate wrote metadata maps.
        let run: BTreeMap<&str, &str> = BTreeMap::from([
            ("host_version", r.host_version.as_str()),
            ("firmware_version", &r.firmware_version),
            ("build_id", &r.build_id),
            ("device_id", &r.device_id),
            ("protocol_version", &r.protocol_version),
            ("schema_fingerprint", &r.schema_fingerprint),
            ("controller", &r.controller),
            ("controller_kind", &r.controller_kind),
            ("controller_gains", &r.controller_gains),
        ]);
        let run: Vec<(&str, &str)> = run.into_iter().collect();
        w.metadata(METADATA_RUN, &run).map_err(io)?;
        w.metadata(METADATA_ROBOT, &[("toml", &info.robot_toml)])
            .map_err(io)?;
        let mut channel = |schema: &str, json: &str, topic: &str| -> Channel {
            let sid = w.add_schema(schema, "jsonschema", json.as_bytes());
            let id = w.add_channel(sid, topic, "json");
            Channel { id, sequence: 0 }
        };
        let telemetry = channel(SCHEMA_TELEMETRY, JSON_SCHEMA_TELEMETRY, TOPIC_TELEMETRY);
        let events = channel(SCHEMA_EVENT, JSON_SCHEMA_EVENT, TOPIC_EVENTS);
        let experiment = channel(
            SCHEMA_EXPERIMENT,
            &json_schema_experiment(),
            TOPIC_EXPERIMENT,
        );
        let link = channel(SCHEMA_LINK, &json_schema_link(), TOPIC_LINK);
        Ok(Self {
            writer: Some(w),
            path: path.to_path_buf(),
            partial,
            telemetry,
            events,
            experiment,
            link,
            epoch_ns: 0,
            samples: 0,
            measuring: None,
        })
    }

    /// Measures every message from here on as a replay of the finished file would
    /// read it ([`Measured`], handed back by [`Recorder::finish_measured`]), so that
    /// the file need not be read back to be scored. Only before the first message:
    /// once one is written this does nothing (the measurement would miss it).
    pub fn measure(&mut self) {
        let written = [self.telemetry, self.events, self.experiment, self.link]
            .iter()
            .any(|c| c.sequence != 0);
        if !written && self.measuring.is_none() {
            self.measuring = Some(Box::new(Measuring {
                stats: ReadStats::default(),
                split: RecordingSplit::default(),
            }));
        }
    }

    /// The final path (valid once finished).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Sets the host-aligned epoch of the log times (ns at device time 0).
    pub fn set_epoch(&mut self, epoch_ns: u64) {
        self.epoch_ns = epoch_ns;
    }

    /// Telemetry samples written so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    fn io_err(&self, source: std::io::Error) -> RecorderError {
        RecorderError::Io {
            path: self.partial.clone(),
            source,
        }
    }

    fn write<T: Serialize>(
        &mut self,
        which: fn(&mut Self) -> &mut Channel,
        (name, topic, topic_name): (&'static str, Topic, &'static str),
        time_us: u64,
        value: &T,
    ) -> Result<(), RecorderError> {
        self.write_with(which, time_us, |out, sequence, measuring| {
            let at = out.len();
            serde_json::to_writer(&mut *out, value).map_err(|source| RecorderError::Json {
                channel: name,
                source,
            })?;
            if let Some(m) = measuring {
                m.decoded(topic, topic_name, sequence, &out[at..]);
            }
            Ok(())
        })
    }

    /// Writes a message on the channel `which` at device time `time_us`, its JSON
    /// appended by `payload` straight into the open chunk (given the message's
    /// sequence number and the measurement, if any, to tell what it wrote).
    #[inline]
    fn write_with(
        &mut self,
        which: fn(&mut Self) -> &mut Channel,
        time_us: u64,
        payload: impl FnOnce(&mut Vec<u8>, u32, Option<&mut Measuring>) -> Result<(), RecorderError>,
    ) -> Result<(), RecorderError> {
        let t = self.epoch_ns.saturating_add(time_us.saturating_mul(1000));
        let ch = which(self);
        let (id, sequence) = (ch.id, ch.sequence);
        ch.sequence = ch.sequence.wrapping_add(1);
        let Some(w) = self.writer.as_mut() else {
            unreachable!("the writer lives until finish() consumes the recorder")
        };
        let measuring = self.measuring.as_deref_mut();
        let r = w.message(id, sequence, t, |out| payload(out, sequence, measuring))?;
        r.map_err(|e| self.io_err(e))
    }

    /// Writes one telemetry sample (its JSON by [`write_telemetry`], the same bytes
    /// as `serde_json`'s, without serde).
    pub fn telemetry(&mut self, sample: &Sample) -> Result<(), RecorderError> {
        self.samples += 1;
        self.write_with(
            |s| &mut s.telemetry,
            sample.time_us,
            |out, sequence, measuring| {
                let at = out.len();
                write_telemetry(out, &TelemetryRecord::from(sample));
                if let Some(m) = measuring {
                    m.telemetry(sample, sequence, &out[at..]);
                }
                Ok(())
            },
        )
    }

    /// Writes one event.
    pub fn event(&mut self, event: &EventRecord) -> Result<(), RecorderError> {
        self.write(
            |s| &mut s.events,
            ("event", Topic::Events, TOPIC_EVENTS),
            event.time_us,
            event,
        )
    }

    /// Writes an experiment start or end at device time `time_us`.
    pub fn experiment(
        &mut self,
        record: &ExperimentRecord,
        time_us: u64,
    ) -> Result<(), RecorderError> {
        self.write(
            |s| &mut s.experiment,
            ("experiment", Topic::Experiment, TOPIC_EXPERIMENT),
            time_us,
            record,
        )
    }

    /// Writes link counters.
    pub fn link(&mut self, record: &LinkRecord) -> Result<(), RecorderError> {
        self.write(
            |s| &mut s.link,
            ("link", Topic::Link, TOPIC_LINK),
            record.time_us,
            record,
        )
    }

    /// Closes the current chunk and pushes it to the file (an interruption after
    /// this loses nothing written before).
    pub fn flush(&mut self) -> Result<(), RecorderError> {
        let Some(w) = self.writer.as_mut() else {
            return Ok(());
        };
        let r = w.flush();
        r.map_err(|e| self.io_err(e))
    }

    /// Finishes the file: summary, flush, fsync, rename to the final name, and a sync
    /// of its folder (the rename durable).
    pub fn finish(self) -> Result<PathBuf, RecorderError> {
        self.finish_measured(RenameSync::Now).map(|f| f.path)
    }

    /// [`Recorder::finish`], handing back the file's size and SHA-256 (computed as it
    /// was written) and, after [`Recorder::measure`], what was measured of it. With
    /// [`RenameSync::Caller`] the folder is not synced: the file's contents are
    /// durable on return, its final name only once the caller has synced the folder
    /// ([`sync_folder`]), which it can do once for several files.
    pub fn finish_measured(self, rename: RenameSync) -> Result<Finished, RecorderError> {
        self.finish_syncing(File::sync_all, rename)
    }

    /// [`Recorder::finish_measured`] with `sync` making the file durable (tests make
    /// it fail).
    fn finish_syncing(
        mut self,
        sync: impl FnOnce(&File) -> std::io::Result<()>,
        rename: RenameSync,
    ) -> Result<Finished, RecorderError> {
        let w = self
            .writer
            .take()
            .expect("the writer lives until finish() consumes the recorder");
        let io = |source| RecorderError::Io {
            path: self.partial.clone(),
            source,
        };
        let (file, bytes, sha256) = w.finish().map_err(io)?;
        sync(&file).map_err(io)?;
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(|source| RecorderError::Io {
            path: self.path.clone(),
            source,
        })?;
        if rename == RenameSync::Now {
            if let Some(dir) = self.path.parent() {
                // Make the rename itself durable.
                let _ = sync_folder(dir);
            }
        }
        let measured = self.measuring.take().map(|m| {
            let Measuring { mut stats, split } = *m;
            stats.path = self.path.clone();
            stats.file_bytes = bytes;
            let (experiments, orphan_samples) = split.finish();
            Measured {
                stats,
                experiments,
                orphan_samples,
            }
        });
        Ok(Finished {
            path: self.path.clone(),
            bytes,
            sha256,
            measured,
        })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // Not finished (an error unwound past it): close the current chunk so the
        // .partial file is readable up to here; the summary is left out.
        if let Some(mut w) = self.writer.take() {
            w.abandon();
        }
    }
}

mod mcap_file;

#[cfg(test)]
mod failure_tests;
#[cfg(test)]
mod measure_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EventKindRecord;
    use hopbench_protocol::Phase;

    /// The recording identity the writer's tests use.
    pub(super) fn info() -> RecordingInfo {
        RecordingInfo {
            run: RunMetadata {
                host_version: "0.1.0".into(),
                firmware_version: "0.1.0".into(),
                build_id: "dev".into(),
                device_id: "00".into(),
                protocol_version: "1".into(),
                schema_fingerprint: "0x00000000".into(),
                controller: "{}".into(),
                controller_kind: "integral".into(),
                controller_gains: "{}".into(),
            },
            robot_toml: "[robot]\n".into(),
        }
    }

    /// Sample `i` of a hold at 2 kHz.
    pub(super) fn sample(i: u32) -> Sample {
        Sample {
            index: i,
            time_us: i as u64 * 500,
            speed_rad_s: i as f32,
            current_a: 0.5,
            voltage_v: 3.0,
            reference_rad_s: 10.0,
            phase: Phase::Hold,
        }
    }

    #[test]
    fn writes_partial_then_renames_with_every_message_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        let mut r = Recorder::create(&path, &info()).unwrap();
        r.set_epoch(1_000_000_000);
        assert!(partial_path(&path).exists());
        for i in 0..1000 {
            r.telemetry(&sample(i)).unwrap();
        }
        r.event(&EventRecord {
            index: 3,
            time_us: 1500,
            kind: EventKindRecord::PhaseChange {
                from: Phase::Idle,
                to: Phase::SpinUp,
            },
        })
        .unwrap();
        let out = r.finish().unwrap();
        assert_eq!(out, path);
        assert!(!partial_path(&path).exists());
        let bytes = std::fs::read(&path).unwrap();
        let mut n = 0;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == TOPIC_TELEMETRY {
                let rec: TelemetryRecord = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(rec.index, n);
                assert_eq!(m.log_time, 1_000_000_000 + n as u64 * 500_000);
                assert_eq!(m.channel.message_encoding, "json");
                let schema = m.channel.schema.as_ref().unwrap();
                assert_eq!(schema.encoding, "jsonschema");
                n += 1;
            }
        }
        assert_eq!(n, 1000);
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.metadata_indexes.len(), 2);
    }

    #[test]
    fn every_chunk_compression_reads_back_the_samples_it_was_given() {
        use crate::reader::{read_recording, RecordItem};
        let samples: Vec<Sample> = (0..5000)
            .map(|i| Sample {
                index: i,
                time_us: 1_000 + u64::from(i) * 500,
                speed_rad_s: (i as f32 * 0.37).sin() * 300.0,
                current_a: if i % 7 == 0 { -0.0 } else { i as f32 * -1e-4 },
                voltage_v: 24.0 - i as f32 * 1e-3,
                reference_rad_s: 1.0 / (1.0 + i as f32),
                phase: Phase::ALL[i as usize % Phase::ALL.len()],
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        for compression in [
            ChunkCompression::Lz4 { level: 0 },
            ChunkCompression::Lz4 { level: 9 },
            ChunkCompression::Zstd { level: 0 },
            ChunkCompression::Zstd { level: 19 },
            ChunkCompression::None,
        ] {
            let path = dir
                .path()
                .join(format!("{compression:?}.mcap").replace(' ', ""));
            // Small chunks, so that several are written and read.
            let options = RecorderOptions {
                compression,
                chunk_bytes: 64 * 1024,
            };
            let mut r = Recorder::create_with(&path, &info(), options).unwrap();
            for s in &samples {
                r.telemetry(s).unwrap();
            }
            r.finish().unwrap();
            // This crate's reader: every record as written, bit for bit.
            let mut back = Vec::new();
            let stats = read_recording(&path, |item| {
                if let RecordItem::Telemetry(t) = item {
                    back.push(t);
                }
            })
            .unwrap();
            assert!(stats.excluded_chunks.is_empty() && stats.truncation.is_none());
            assert_eq!(back.len(), samples.len(), "{compression:?}");
            for (b, s) in back.iter().zip(&samples) {
                let want = TelemetryRecord::from(s);
                let same = |a: f32, b: f32| a.to_bits() == b.to_bits();
                assert!(
                    b.index == want.index
                        && b.time_us == want.time_us
                        && same(b.speed_rad_s, want.speed_rad_s)
                        && same(b.current_a, want.current_a)
                        && same(b.voltage_v, want.voltage_v)
                        && same(b.reference_rad_s, want.reference_rad_s)
                        && b.phase == want.phase,
                    "{compression:?}: {b:?} vs {want:?}"
                );
            }
            // The mcap crate's own reader: the chunks carry the compression's name
            // and every payload is the bytes serde_json writes.
            let bytes = std::fs::read(&path).unwrap();
            let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
            assert!(summary.chunk_indexes.len() > 3, "{compression:?}");
            assert!(summary
                .chunk_indexes
                .iter()
                .all(|c| c.compression == compression.name()));
            let mut k = 0;
            for m in mcap::MessageStream::new(&bytes).unwrap() {
                let m = m.unwrap();
                let want = serde_json::to_vec(&TelemetryRecord::from(&samples[k])).unwrap();
                assert_eq!(&m.data[..], &want[..]);
                k += 1;
            }
            assert_eq!(k, samples.len());
        }
    }

    /// Every record of `bytes` through the `mcap` crate's linear reader with every
    /// CRC checked (chunks, data section, summary) and nothing allowed after the end
    /// magic: (opcode, record) in file order, chunks opened.
    fn every_record_checked(bytes: &[u8]) -> Vec<(u8, Vec<u8>)> {
        use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_prevalidate_chunk_crcs(true)
                .with_validate_data_section_crc(true)
                .with_validate_summary_section_crc(true)
                .with_check_finishes_after_end_magic(true),
        );
        let mut rest = bytes;
        let mut out = Vec::new();
        while let Some(event) = reader.next_event() {
            match event.unwrap() {
                LinearReadEvent::ReadRequest(need) => {
                    let n = need.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                }
                LinearReadEvent::Record { opcode, data } => out.push((opcode, data.to_vec())),
            }
        }
        out
    }

    #[test]
    fn every_crc_index_and_count_of_a_file_checks_with_the_mcap_crate() {
        use mcap::records::{op, Record};
        let dir = tempfile::tempdir().unwrap();
        for compression in [
            ChunkCompression::Lz4 { level: 0 },
            ChunkCompression::Zstd { level: 0 },
            ChunkCompression::None,
        ] {
            let path = dir.path().join(format!("c{}.mcap", compression.name()));
            let options = RecorderOptions {
                compression,
                chunk_bytes: 32 * 1024,
            };
            let mut r = Recorder::create_with(&path, &info(), options).unwrap();
            r.set_epoch(7_000);
            let mut events = 0u64;
            for i in 0..3000 {
                r.telemetry(&sample(i)).unwrap();
                if i % 250 == 0 {
                    r.event(&EventRecord {
                        index: i,
                        time_us: u64::from(i) * 500,
                        kind: EventKindRecord::Settled { speed_rad_s: 1.5 },
                    })
                    .unwrap();
                    events += 1;
                }
                if i == 1234 {
                    // A chunk closed early, as after a flush.
                    r.flush().unwrap();
                }
            }
            r.link(&LinkRecord {
                time_us: 3000 * 500,
                ..Default::default()
            })
            .unwrap();
            r.finish().unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let records = every_record_checked(&bytes);
            let opcodes: Vec<u8> = records.iter().map(|(o, _)| *o).collect();
            // Data section: header, 2 metadata, then chunks, the first opening with
            // the 4 schemas and channels.
            assert_eq!(opcodes[0], op::HEADER);
            assert_eq!(&opcodes[1..3], &[op::METADATA, op::METADATA]);
            assert_eq!(
                &opcodes[3..11],
                &[op::SCHEMA, op::CHANNEL].repeat(4)[..],
                "{compression:?}"
            );
            assert_eq!(opcodes[11], op::MESSAGE);
            let messages = opcodes.iter().filter(|&&o| o == op::MESSAGE).count();
            assert_eq!(messages as u64, 3000 + events + 1);
            assert!(opcodes.contains(&op::DATA_END) && opcodes.ends_with(&[op::FOOTER]));

            let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
            let stats = summary.stats.as_ref().unwrap();
            assert_eq!(stats.message_count, 3000 + events + 1);
            assert_eq!((stats.schema_count, stats.channel_count), (4, 4));
            assert_eq!(stats.metadata_count, 2);
            assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
            assert!(summary.chunk_indexes.len() > 4, "{compression:?}");
            assert_eq!(stats.message_start_time, 7_000);
            assert_eq!(
                stats.message_end_time,
                7_000 + 3000 * 500_000,
                "the link record"
            );
            assert_eq!(stats.channel_message_counts.get(&1), Some(&3000));
            assert_eq!(stats.channel_message_counts.get(&2), Some(&events));
            assert_eq!(stats.channel_message_counts.get(&3), None);
            assert_eq!(stats.channel_message_counts.get(&4), Some(&1));
            assert_eq!(summary.channels.len(), 4);
            assert_eq!(summary.channels[&1].topic, TOPIC_TELEMETRY);
            assert_eq!(
                summary.channels[&1].schema.as_ref().unwrap().name,
                SCHEMA_TELEMETRY
            );
            // Each chunk's message indexes point at its messages, in time order.
            let mut indexed = 0;
            for chunk in &summary.chunk_indexes {
                assert_eq!(chunk.compression, compression.name());
                let indexes = summary.read_message_indexes(&bytes, chunk).unwrap();
                for (channel, entries) in &indexes {
                    for e in entries {
                        let m = summary.seek_message(&bytes, chunk, e).unwrap();
                        assert_eq!((m.channel.id, m.log_time), (channel.id, e.log_time));
                        indexed += 1;
                    }
                }
                let streamed = summary.stream_chunk(&bytes, chunk).unwrap().count();
                let listed: usize = indexes.values().map(Vec::len).sum();
                assert_eq!(streamed, listed);
            }
            assert_eq!(indexed as u64, stats.message_count);
            // The metadata, by its index.
            for index in &summary.metadata_indexes {
                let m = mcap::read::metadata(&bytes, index).unwrap();
                match m.name.as_str() {
                    METADATA_RUN => assert_eq!(m.metadata["controller_kind"], "integral"),
                    METADATA_ROBOT => assert_eq!(m.metadata["toml"], "[robot]\n"),
                    other => panic!("{other}"),
                }
            }
            // lz4 chunks are frames without a content checksum (the chunk CRC covers
            // them).
            if let ChunkCompression::Lz4 { .. } = compression {
                let c = &summary.chunk_indexes[0];
                let at = c.chunk_start_offset as usize + 9 + 8 + 8 + 8 + 4 + 4 + 3 + 8;
                assert_eq!(&bytes[at..at + 4], &[0x04, 0x22, 0x4d, 0x18]);
                assert_eq!(bytes[at + 4] & 0x04, 0, "no content checksum");
                assert_eq!(bytes[at + 4] & 0x10, 0, "no block checksums");
            }
            assert!(records.iter().any(|(o, d)| *o == op::MESSAGE_INDEX
                && matches!(mcap::parse_record(*o, d), Ok(Record::MessageIndex(_)))));
        }
    }

    #[test]
    fn a_message_that_does_not_serialize_names_its_channel_and_keeps_the_cause() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Recorder::create(&dir.path().join("x.mcap"), &info()).unwrap();
        // JSON object keys must be strings.
        let bad = std::collections::BTreeMap::from([((1u8, 2u8), 3u8)]);
        let e = r
            .write(
                |s| &mut s.events,
                ("event", Topic::Events, TOPIC_EVENTS),
                0,
                &bad,
            )
            .unwrap_err();
        assert!(
            matches!(
                e,
                RecorderError::Json {
                    channel: "event",
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .starts_with("recording: cannot serialize a message of channel event: "),
            "{e}"
        );
        assert!(std::error::Error::source(&e).is_some());
    }

    #[test]
    fn refuses_a_name_without_mcap() {
        let e = Recorder::create(Path::new("/tmp/x.json"), &info())
            .err()
            .unwrap();
        assert!(e.to_string().contains("must end in .mcap"), "{e}");
    }

    #[test]
    fn unwritable_directory_is_named() {
        let e = Recorder::create(Path::new("/proc/hopbench/x.mcap"), &info())
            .err()
            .unwrap();
        assert!(e.to_string().contains("/proc/hopbench"), "{e}");
    }

    #[test]
    fn schema_enums_list_exactly_the_names_recordings_write() {
        let enum_of = |schema: &str, field: &str| -> Vec<String> {
            let s: serde_json::Value = serde_json::from_str(schema).unwrap();
            s["properties"][field]["enum"]
                .as_array()
                .unwrap_or_else(|| panic!("{field} has no enum"))
                .iter()
                .map(|v| v.as_str().unwrap().to_string())
                .collect()
        };
        // What the writer puts in a telemetry record for each phase.
        let phases: Vec<String> = hopbench_protocol::Phase::ALL
            .iter()
            .map(|&phase| {
                let sample = hopbench_protocol::Sample {
                    phase,
                    ..Default::default()
                };
                serde_json::to_value(crate::TelemetryRecord::from(&sample)).unwrap()["phase"]
                    .as_str()
                    .unwrap()
                    .to_string()
            })
            .collect();
        assert_eq!(enum_of(JSON_SCHEMA_TELEMETRY, "phase"), phases);
        let wire_names: Vec<&str> = hopbench_protocol::Phase::ALL
            .iter()
            .map(|p| p.name())
            .collect();
        assert_eq!(phases, wire_names, "recordings and logs name phases alike");
        let faults: Vec<String> = hopbench_protocol::FaultCode::ALL
            .iter()
            .map(|&c| c.name().to_string())
            .collect();
        assert_eq!(enum_of(JSON_SCHEMA_EVENT, "code"), faults);
    }

    #[test]
    fn schemas_are_json_and_list_every_serialized_field() {
        let check = |schema: &str, value: serde_json::Value| {
            let s: serde_json::Value = serde_json::from_str(schema).unwrap();
            let props = s["properties"].as_object().unwrap();
            for key in value.as_object().unwrap().keys() {
                assert!(props.contains_key(key), "{} lacks {key}", s["title"]);
            }
        };
        check(
            JSON_SCHEMA_TELEMETRY,
            serde_json::to_value(TelemetryRecord::from(&sample(1))).unwrap(),
        );
        for kind in [
            EventKindRecord::PhaseChange {
                from: Phase::Hold,
                to: Phase::Brake,
            },
            EventKindRecord::Fault {
                code: "stall".into(),
                value: 1.0,
            },
            EventKindRecord::Settled { speed_rad_s: 1.0 },
            EventKindRecord::SettleTimeout {
                speed_rad_s: 1.0,
                waited_s: 2.0,
            },
            EventKindRecord::Nack {
                request: "brake".into(),
                reason: "faulted".into(),
            },
        ] {
            check(
                JSON_SCHEMA_EVENT,
                serde_json::to_value(EventRecord {
                    index: 0,
                    time_us: 0,
                    kind,
                })
                .unwrap(),
            );
        }
        check(
            &json_schema_link(),
            serde_json::to_value(LinkRecord::default()).unwrap(),
        );
        let end = ExperimentRecord::End(crate::ExperimentEnd {
            id: "a".into(),
            outcome: crate::Outcome::Aborted,
            reason: Some("x".into()),
            samples: 1,
            samples_lost: 0,
            host_link: LinkRecord::default(),
            device_link: None,
        });
        check(
            &json_schema_experiment(),
            serde_json::to_value(end).unwrap(),
        );
        let start = ExperimentRecord::Start(crate::ExperimentStart {
            id: "a".into(),
            epoch_ns: 0,
            omega_target_rad_s: 100.0,
            brake_time_s: Some(0.1),
            planned_brake_time_s: Some(0.12),
            ramp_rad_s2: 1000.0,
            settle_tolerance_rad_s: 2.0,
            hold_s: 0.2,
            decimation: 1,
            sample_time_s: 0.0005,
            slope_deg: Some(0.0),
            target_m: Some(5.0),
        });
        check(
            &json_schema_experiment(),
            serde_json::to_value(start).unwrap(),
        );
    }
}
